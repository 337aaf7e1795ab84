"""Transport registry: port strings, loopback backend, lazy providers, clear errors."""
import sys
import threading

import pytest

from host_sdk import Pupper
from host_sdk import transport as tr
from host_sdk.errors import ConnectionFailed, LinkLost, TransportError
from protocol import schema, wire


@pytest.mark.parametrize("port, scheme", [
    ("/dev/ttyACM0", "serial"), ("/dev/pts/7", "serial"), ("COM3", "serial"),
    ("socket://localhost:5000", "serial"), ("loop://", "serial"), ("spy:///dev/ttyUSB0", "serial"),
    ("rfc2217://host:1", "serial"), ("loopback://fw", "loopback"), ("sim", "sim"),
    ("sim://?seed=3", "sim"), ("sim:seed=3", "sim"),
])
def test_scheme_of(port, scheme):
    assert tr.scheme_of(port) == scheme


def test_loopback_pair_bytes_and_close():
    a, b = tr.loopback_pair(timeout_s=0.01)
    a.write(b"hello ")
    a.write(b"world")
    assert b.read(8) == b"hello wo"
    assert b.read() == b"rld"
    assert b.read() == b""                      # timeout, nothing pending
    b.close()
    with pytest.raises(LinkLost):
        a.write(b"x")
    with pytest.raises(LinkLost):
        a.read()
    assert not a.is_open


class _MiniFirmware(threading.Thread):
    """Answers HELLO and ARM on a loopback end and streams a few TELEMETRY frames."""

    def __init__(self, end):
        super().__init__(daemon=True)
        self.end = end
        self.seq = 0
        self.names = []

    def send(self, name, **fields):
        self.end.write(wire.encode(name, self.seq, **fields))
        self.seq += 1

    def run(self):
        dec = wire.Decoder()
        while True:
            try:
                data = self.end.read()
            except LinkLost:
                return
            for m in dec.feed(data):
                self.names.append(m.name)
                if m.name == "HELLO":
                    self.send("HELLO_ACK", proto_major=schema.PROTOCOL_MAJOR,
                              proto_minor=schema.PROTOCOL_MINOR,
                              schema_hash=schema.schema_hash(), firmware_version="mini",
                              board="loopback", joint_count=12, session_id=m.session_id,
                              result=0)
                elif m.name in schema.ACKED:
                    self.send("ACK", ack_seq=m.seq, msg_id=m.msg_id)
                if m.name == "ARM":
                    for k in range(5):
                        z = [0.0] * 12
                        self.send("TELEMETRY", tick=k, timestamp_us=k * 1000, mode=0, status=0,
                                  last_cmd_seq=0, q=[float(k)] * 12, dq=z, current=z, tau=z,
                                  quat=[1.0, 0, 0, 0], gyro=[0.0] * 3, accel=[0, 0, 9.81],
                                  rx_frames=0, rx_crc_errors=0, rx_malformed=0, rx_oversize=0,
                                  rx_unknown=0, rx_rejected=0, rx_seq_gaps=0, tick_us_max=0,
                                  turn_ambiguous=0, can_fb_received=[0, 0], can_fb_missing=[0, 0])


def test_client_over_loopback_listener():
    fws = []

    def on_connect(end):
        f = _MiniFirmware(end)
        fws.append(f)
        f.start()

    stop = tr.loopback_listen("mini", on_connect)
    try:
        with Pupper.connect("loopback://mini", handle_signals=False) as r:
            assert r.info.firmware_version == "mini" and r.info.board == "loopback"
            s = r.stream(max_frames=5)
            r.arm()                              # the mini firmware streams after ARM
            frames = list(s)
            assert [f.q[0] for f in frames] == [0.0, 1.0, 2.0, 3.0, 4.0]
        assert fws[0].names == ["HELLO", "ARM", "DISARM"]
    finally:
        stop()
    with pytest.raises(ConnectionFailed) as ei:
        tr.open_port("loopback://mini")
    assert "mini" in str(ei.value)


def test_register_custom_scheme_and_errors():
    calls = []

    def factory(port, baudrate=None, timeout_s=None, **options):
        calls.append((port, options))
        a, _b = tr.loopback_pair()
        return a

    tr.register_transport("custom", factory)
    try:
        t = tr.open_port("custom:abc", flavour="x")
        assert isinstance(t, tr.Transport) and calls == [("custom:abc", {"flavour": "x"})]
        assert "custom" in tr.registered_transports()
    finally:
        tr.unregister_transport("custom")
    assert tr.scheme_of("custom:abc") == "serial"

    def broken(port, **kw):
        raise RuntimeError("backend exploded")

    tr.register_transport("broken", broken)
    try:
        with pytest.raises(TransportError) as ei:
            tr.open_port("broken")
        assert "broken" in str(ei.value) and "backend exploded" in str(ei.value)
    finally:
        tr.unregister_transport("broken")
    with pytest.raises(TransportError):
        tr.register_transport("", factory)
    with pytest.raises(TransportError):
        tr.register_transport("x", 42)
    a, _ = tr.loopback_pair()
    assert tr.open_port(a) is a                  # an open Transport passes through


def test_lazy_provider_is_imported_on_first_use(tmp_path, monkeypatch):
    (tmp_path / "prov_ok_sdk.py").write_text(
        "from host_sdk import transport as tr\n"
        "def _f(port, **kw):\n"
        "    a, b = tr.loopback_pair(port)\n"
        "    return a\n"
        "tr.register_transport('provok', _f)\n")
    (tmp_path / "prov_silent_sdk.py").write_text("x = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(tr._PROVIDERS, "provok", "prov_ok_sdk")
    monkeypatch.setitem(tr._PROVIDERS, "provsilent", "prov_silent_sdk")
    monkeypatch.setitem(tr._PROVIDERS, "provmissing", "no_such_package_xyz.sdk_port")
    assert "prov_ok_sdk" not in sys.modules
    t = tr.open_port("provok")
    assert t.port == "provok" and "prov_ok_sdk" in sys.modules
    tr.unregister_transport("provok")
    with pytest.raises(TransportError) as ei:
        tr.open_port("provsilent")
    assert "did not register" in str(ei.value)
    with pytest.raises(TransportError) as ei:
        tr.open_port("provmissing")
    assert "no_such_package_xyz.sdk_port" in str(ei.value)


def test_sim_without_the_emulator_gives_a_clear_error(monkeypatch):
    monkeypatch.delitem(tr._REGISTRY, "sim", raising=False)
    monkeypatch.setitem(sys.modules, "sim_hil.sdk_port", None)   # as if not installed
    with pytest.raises(TransportError) as ei:
        Pupper.connect("sim", handle_signals=False)
    text = str(ei.value)
    assert "sim_hil.sdk_port" in text and "'sim'" in text
