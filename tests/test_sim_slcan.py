"""SLCAN ptys of the emulator (sim_hil.slcan): the codec against python-can's own slcan
parser and writer, the adapter's error replies, the wire between ports, and
``pupper sim serve --can slcan`` driven by python-can's slcan interface from this process."""
import os
import select
import signal
import struct
import subprocess
import sys
import time

import pytest
from hypothesis import given, strategies as st

can = pytest.importorskip("can")
serial = pytest.importorskip("serial")

from sim_hil import slcan  # noqa: E402
from sim_hil.slcan import BITRATES_BPS, ERROR, OK, SlcanDevice, SlcanError  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

frames = st.one_of(
    st.builds(lambda i, d: slcan.SlcanFrame(i, d), st.integers(0, 0x7FF),
              st.binary(max_size=8)),
    st.builds(lambda i, d: slcan.SlcanFrame(i, d, extended=True),
              st.integers(0, 0x1FFFFFFF), st.binary(max_size=8)),
    st.builds(lambda i, n, e: slcan.SlcanFrame(i, b"", extended=e, remote=True, dlc=n),
              st.integers(0, 0x7FF), st.integers(0, 8), st.booleans()))


def _line(frame, **kw):
    return slcan.encode_frame(frame.can_id, frame.data, frame.extended, frame.remote,
                              frame.dlc, **kw)


@given(frames)
def test_frame_ascii_round_trip(frame):
    line = _line(frame)
    assert line.endswith(b"\r") and line.count(b"\r") == 1
    assert slcan.parse_frame(line[:-1]) == frame


@given(frames, st.integers(0, 59999))
def test_frame_round_trip_with_timestamp(frame, ts):
    line = _line(frame, timestamp_ms=ts)
    assert line[-5:-1] == b"%04X" % ts
    assert slcan.parse_frame(line[:-1], timestamps=True) == (frame, ts)


def test_golden_lines():
    # written by hand from the Lawicel format
    assert slcan.encode_frame(0x201, bytes([0x1F, 0xFF, 0xFF, 0x9C, 0x01, 0xF4, 0, 0])) == \
        b"t20181FFFFF9C01F40000\r"
    assert slcan.encode_frame(0x1FF, b"", remote=True, dlc=8) == b"r1FF8\r"
    assert slcan.encode_frame(0x12345, b"\xab", extended=True) == b"T000123451AB\r"
    assert slcan.encode_frame(0x7FF, b"", timestamp_ms=59999) == b"t7FF0EA5F\r"


@pytest.fixture(scope="module")
def loop_bus():
    """python-can's slcan interface on pyserial's loop:// port: what it writes it reads."""
    bus = can.Bus(interface="slcan", channel="loop://", sleep_after_open=0)
    while bus.recv(0.05) is not None:      # (its own C/O lines come back: not frames)
        pass
    yield bus
    bus.shutdown()


def _same(msg, frame):
    assert msg.arbitration_id == frame.can_id
    assert msg.is_extended_id == frame.extended
    assert msg.is_remote_frame == frame.remote
    assert msg.dlc == frame.dlc
    if not frame.remote:
        assert bytes(msg.data) == frame.data


@given(frames)
def test_python_can_reads_our_lines(loop_bus, frame):
    loop_bus.serialPortOrig.write(_line(frame))
    _same(loop_bus.recv(1.0), frame)


@given(frames)
def test_we_read_python_cans_lines(loop_bus, frame):
    port = loop_bus.serialPortOrig
    loop_bus.send(can.Message(arbitration_id=frame.can_id, is_extended_id=frame.extended,
                              is_remote_frame=frame.remote, dlc=frame.dlc,
                              data=None if frame.remote else frame.data))
    written = b""
    while not written.endswith(b"\r"):
        written += port.read(64)
    assert slcan.parse_frame(written[:-1]) == frame


def _open_device():
    dev = SlcanDevice()
    assert dev.handle(b"O") == (OK, None)
    return dev


def _state(dev):
    return (dev.is_open, dev.listen_only, dev.bitrate_bps, dev.timestamps)


MALFORMED_FRAMES = [
    b"t", b"t20", b"t201", b"t2019", b"t201811", b"t2012ABC", b"t2012ABCDEF", b"t2012GG00",
    b"t8001AA", b"tX001AA", b"T2000000", b"T200000001", b"T2000000091122334455667788",
    b"T300000000", b"r2019", b"r20180", b"R1234567", b"t201-", b"t2011 A",
]


@pytest.mark.parametrize("line", MALFORMED_FRAMES)
def test_malformed_frames_get_bel_and_nothing(line):
    dev = _open_device()
    before = _state(dev)
    assert dev.handle(line) == (ERROR, None)
    assert _state(dev) == before and dev.errors == 1
    with pytest.raises(SlcanError):
        slcan.parse_frame(line)


@given(frames, st.data())
def test_a_broken_frame_line_is_refused(frame, data):
    line = _line(frame)[:-1]
    how = data.draw(st.sampled_from(["cut", "extra", "bad digit"]))
    if how == "cut":
        line = line[:data.draw(st.integers(1, len(line) - 1))]
    elif how == "extra":
        line += data.draw(st.binary(min_size=1, max_size=4).filter(lambda b: b"\r" not in b))
    else:
        k = data.draw(st.integers(1, len(line) - 1))
        bad = data.draw(st.sampled_from(b"GZz-x :\x00\xff"))
        line = line[:k] + bytes([bad]) + line[k + 1:]
    dev = _open_device()
    reply, got = dev.handle(line)
    assert (reply, got) == (ERROR, None), line


@given(st.binary(max_size=40).filter(lambda b: b"\r" not in b))
def test_any_line_gets_cr_or_bel_and_a_frame_only_with_cr(line):
    dev = _open_device()
    reply, frame = dev.handle(line)
    assert reply in (OK, ERROR) or (reply[:1] in b"VNF" and reply.endswith(OK))
    if frame is not None:                 # only a well-formed frame line transmits
        assert reply == OK and slcan.parse_frame(line) == frame
    if reply == ERROR:
        assert frame is None


def test_commands_as_a_canable_answers_them():
    dev = SlcanDevice()
    assert dev.handle(b"t2010") == (ERROR, None)          # closed: no transmit
    assert dev.handle(b"F") == (ERROR, None)              # status only when open
    assert dev.handle(b"") == (OK, None)                  # python-can's empty FD-bitrate line
    assert dev.handle(b"C") == (OK, None)
    for n, bps in enumerate(BITRATES_BPS):
        assert dev.handle(b"S%d" % n) == (OK, None) and dev.bitrate_bps == bps
    assert dev.handle(b"O") == (ERROR, None)              # 83.3k on a 1 Mbit/s bus
    assert not dev.is_open
    assert dev.handle(b"s0014") == (OK, None) and dev.bitrate_bps == 1000000   # BTR 1M @8MHz
    assert dev.handle(b"s031C") == (OK, None) and dev.bitrate_bps == 125000
    assert dev.handle(b"S8") == (OK, None)
    for bad in (b"SA", b"S", b"S10", b"s00", b"s00GG", b"Z2", b"Z", b"Y2", b"M00000000", b"X",
                b"O1", b"d2011AA", b"b2011AA", b"V1", b"N2"):
        assert dev.handle(bad) == (ERROR, None), bad
    assert dev.handle(b"Z1") == (OK, None) and dev.timestamps
    assert dev.handle(b"V") == (b"V0101\r", None)
    assert dev.handle(b"N") == (b"N0000\r", None)
    assert dev.handle(b"O") == (OK, None) and dev.is_open
    for locked in (b"S6", b"Z0", b"s0014", b"O", b"L"):   # no changes while open
        assert dev.handle(locked) == (ERROR, None), locked
    assert dev.bitrate_bps == 1000000 and dev.timestamps
    reply, frame = dev.handle(b"t2008000102030405060A")
    assert reply == OK and frame == slcan.SlcanFrame(0x200, bytes([0, 1, 2, 3, 4, 5, 6, 10]))
    assert dev.handle(b"F") == (b"F00\r", None)
    assert dev.receive_line(0x201, b"\x01", now_s=61.5) == b"t201101%04X\r" % 1500
    assert dev.handle(b"C") == (OK, None)
    assert dev.receive_line(0x201, b"\x01") is None       # closed: off the bus
    assert dev.handle(b"L") == (OK, None) and dev.listen_only
    assert dev.handle(b"t2010") == (ERROR, None)          # listen-only: never transmits
    assert dev.receive_line(0x201, b"") is not None


def test_line_splitter_overlong_lines_and_lf():
    sp = slcan.LineSplitter()
    assert sp.feed(b"O\r\nt20") == [b"O"]
    assert sp.feed(b"10\r") == [b"t2010"]
    assert sp.feed(b"t" + b"0" * 40) == [None]            # too long: BEL once ...
    assert sp.feed(b"0" * 10 + b"\rV\r") == [b"V"]        # ... discarded up to its CR


# ---- the wire: ports of one bus -----------------------------------------------------------

def _pyserial(path):
    return serial.Serial(path, timeout=0.5)


def _readline(port, timeout_s=2.0):
    end = time.monotonic() + timeout_s
    buf = b""
    while time.monotonic() < end:
        c = port.read(1)
        if c:
            buf += c
            if c in (b"\r", b"\a"):
                return buf
    raise AssertionError("no SLCAN line within %.1f s (got %r)" % (timeout_s, buf))


def test_wire_passes_frames_between_ports_and_to_the_motors():
    wire = slcan.SlcanWire(n_buses=2, ports_per_bus=3)
    try:
        a, b, c = (_pyserial(p) for p in wire.paths(0))
        other = _pyserial(wire.paths(1)[0])
        for port in (a, b, other):
            port.write(b"O\r")
            assert _readline(port) == b"\r"
        c.write(b"S6\rO\r")                                # the wrong bitrate: refused
        assert _readline(c) == b"\r" and _readline(c) == b"\a"
        b.write(b"C\rZ1\rO\r")
        assert [_readline(b) for _ in range(3)] == [b"\r"] * 3
        a.write(b"t2008000102030405060A\rT1234567820102\rr1FF8\rtXYZ\r")
        assert [_readline(a) for _ in range(4)] == [b"\r", b"\r", b"\r", b"\a"]
        got = [_readline(b) for _ in range(3)]             # with 4-digit timestamps
        assert [g[:-5] for g in got] == [b"t2008000102030405060A", b"T1234567820102",
                                         b"r1FF8"]
        time.sleep(0.1)
        assert other.in_waiting == 0 and c.in_waiting == 0  # other bus; closed port
        assert a.in_waiting == 0                             # no echo to the sender
        assert wire.take_sent(0) == [(0x200, bytes([0, 1, 2, 3, 4, 5, 6, 10]))]
        assert wire.take_sent(1) == []
        assert wire.frames_not_for_motors == [2, 0]
        wire.deliver_many(1, [(0x201, b"\x00\x01"), (0x202, b"")])
        assert _readline(other) == b"t201200" + b"01\r" and _readline(other) == b"t2020\r"
        st0 = wire.port_stats(0)["slcan_ports"]
        assert [p["frames_from_tool"] for p in st0] == [3, 0, 0]
        assert [p["frames_to_tool"] for p in st0] == [0, 3, 0]
        assert [p["error_replies"] for p in st0] == [1, 0, 1]
        for port in (a, b, c, other):
            port.close()
    finally:
        wire.close()


def test_a_port_nobody_reads_drops_whole_lines():
    wire = slcan.SlcanWire(n_buses=1, ports_per_bus=1, pending_limit=512)
    try:
        port = _pyserial(wire.paths(0)[0])
        port.write(b"O\r")
        assert _readline(port) == b"\r"
        fb = [(0x201 + k, bytes(8)) for k in range(6)]
        for _ in range(2000):                              # ~270 kB: far beyond the pty
            wire.deliver_many(0, fb)
        st0 = wire.port_stats(0)["slcan_ports"][0]
        assert st0["lines_dropped"] > 0
        assert st0["lines_dropped"] + st0["frames_to_tool"] == 12000
        data = b""
        while True:
            chunk = port.read(65536) if port.in_waiting else b""
            if not chunk:
                time.sleep(0.05)
                if not port.in_waiting:
                    break
            data += chunk
        lines = data.split(b"\r")
        assert lines[-1] == b""
        assert all(slcan.parse_frame(x).can_id in range(0x201, 0x207) for x in lines[:-1])
        port.write(b"F\r")
        assert _readline(port) == b"F08\r"                  # data overrun, then cleared
        port.write(b"F\r")
        assert _readline(port) == b"F00\r"
        port.close()
    finally:
        wire.close()


# ---- pupper sim serve --can slcan, from this process ----------------------------------------

def _serve(*extra):
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.Popen([sys.executable, "-m", "host_sdk.cli", "sim", "serve",
                             "--can", "slcan"] + list(extra), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, cwd=ROOT, env=env)


def _lines(proc, n, timeout_s=60.0):
    """The first ``n`` lines on the server's stdout (read unbuffered: select sees them)."""
    fd = proc.stdout.fileno()
    buf = b""
    end = time.monotonic() + timeout_s
    while buf.count(b"\n") < n:
        ready, _, _ = select.select([fd], [], [], max(0.0, end - time.monotonic()))
        assert ready, "pupper sim serve printed %r, then nothing" % buf
        chunk = os.read(fd, 4096)
        assert chunk, "pupper sim serve ended after %r: %s" % (buf, proc.stderr.read())
        buf += chunk
    return [ln.strip() for ln in buf.decode().split("\n")[:n]]


def _stop(proc):
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err.decode()
    return err.decode()


def _feedback(bus, seconds):
    """{feedback ID: [(rotor count, rpm, mA), ...]} read for ``seconds``."""
    seen = {}
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        m = bus.recv(0.05)
        if m is not None and 0x201 <= m.arbitration_id <= 0x208:
            seen.setdefault(m.arbitration_id, []).append(struct.unpack(">Hhh", m.data[:6]))
    return seen


def _raw_rate(path, seconds, settle_s=0.3):
    """Feedback lines per ID and the seconds they took, read fast (os.read, not python-can)
    from a freshly opened port; what arrives in the first ``settle_s`` is read and not
    counted (so nothing queued before the window is counted in it)."""
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
    try:
        os.write(fd, b"C\rO\r")
        counts = {}
        buf = b""
        t_open = time.monotonic()
        t0 = None
        while True:
            r, _, _ = select.select([fd], [], [], 1.0)
            assert r, "no data on %s" % path
            buf += os.read(fd, 65536)
            *lines, buf = buf.split(b"\r")
            now = time.monotonic()
            if t0 is None:
                if now - t_open >= settle_s:
                    t0 = now
                continue
            for ln in lines:
                if ln.startswith(b"t20"):
                    counts[int(ln[1:4], 16)] = counts.get(int(ln[1:4], 16), 0) + 1
            if now - t0 >= seconds:
                return counts, now - t0
    finally:
        os.close(fd)


def test_serve_slcan_with_python_can(tmp_path):
    pytest.importorskip("cantools")
    from host_sdk import candb
    db = candb.load()
    proc = _serve("--slcan-ports", "3", "--seed", "1")
    buses = []
    try:
        serial_line, can0, can1 = _lines(proc, 3)
        assert serial_line == "serial: none"                # no firmware of its own
        assert can0.startswith("can0: ") and can1.startswith("can1: ")
        ports0, ports1 = can0.split()[1:], can1.split()[1:]
        assert len(ports0) == len(ports1) == 3 and all(p.startswith("/dev/pts/")
                                                       for p in ports0 + ports1)
        b0 = can.Bus(interface="slcan", channel=ports0[0], bitrate=1000000)
        buses.append(b0)
        b0b = can.Bus(interface="slcan", channel=ports0[1], bitrate=1000000,
                      sleep_after_open=0)
        buses.append(b0b)
        b1 = can.Bus(interface="slcan", channel=ports1[0], bitrate=1000000,
                     sleep_after_open=0)
        buses.append(b1)
        assert b0.get_version(2.0) == (1, 1)
        # feedback from all 12 motors, decodable with the DBC
        fb0, fb1 = _feedback(b0, 0.5), _feedback(b1, 0.5)
        assert sorted(fb0) == sorted(fb1) == list(range(0x201, 0x207))
        for fid, vals in list(fb0.items()) + list(fb1.items()):
            angle, rpm, ma = vals[-1]
            decoded = db.decode_message(fid, struct.pack(">Hhhh", angle, rpm, ma, 0))
            assert decoded == {"rotor_angle": angle, "rotor_speed": rpm, "current": ma}
            assert 0 <= angle <= 8191
        # the rate, read fast from the third port of each bus: one frame per motor per ms
        for ports in (ports0, ports1):
            counts, seconds = _raw_rate(ports[2], 1.0)
            assert sorted(counts) == list(range(0x201, 0x207))
            assert max(counts.values()) - min(counts.values()) <= 1
            rate = min(counts.values()) / seconds
            print("feedback %s: %.0f frames/s per motor" % (ports[2], rate))
            assert rate < 1030          # never faster than the C610's 1 kHz
        # set-points the motors obey: ESC 1, 2, 4 on can0 (0x200), ESC 5, 6 on can1 (0x1FF)
        cmd0 = db.encode_message(0x200, {"setpoint_esc1": 600, "setpoint_esc2": -400,
                                         "setpoint_esc3": 0, "setpoint_esc4": 300})
        cmd1 = db.encode_message(0x1FF, {"setpoint_esc5": -500, "setpoint_esc6": 450,
                                         "setpoint_esc7": 0, "setpoint_esc8": 0})
        want = {(0, 0x201): 600, (0, 0x202): -400, (0, 0x203): 0, (0, 0x204): 300,
                (1, 0x205): -500, (1, 0x206): 450}
        last = {}

        def followed():
            return all(key in last and abs(last[key] - ma) <= 60 for key, ma in want.items())
        # commands every 10 ms while reading: python-can's reader lags behind the feedback
        # stream (by up to what the pty holds), so the currents show after that lag
        end = time.monotonic() + 10.0
        next_send = 0.0
        while time.monotonic() < end and not followed():
            if time.monotonic() >= next_send:
                b0.send(can.Message(arbitration_id=0x200, is_extended_id=False, data=cmd0))
                b1.send(can.Message(arbitration_id=0x1FF, is_extended_id=False, data=cmd1))
                next_send = time.monotonic() + 0.01
            for k, bus in enumerate((b0, b1)):
                m = bus.recv(0.002)
                if m is not None and (k, m.arbitration_id) in want:
                    last[(k, m.arbitration_id)] = db.decode_message(
                        m.arbitration_id, bytes(m.data))["current"]
        assert followed(), (last, want)
        # a frame on one port reaches the other port of its bus
        b0.send(can.Message(arbitration_id=0x7AB, is_extended_id=False, data=b"\x05\x06"))
        end = time.monotonic() + 3.0
        got = None
        while time.monotonic() < end and got is None:
            m = b0b.recv(0.1)
            if m is not None and m.arbitration_id == 0x7AB:
                got = m
        assert got is not None and bytes(got.data) == b"\x05\x06"
    finally:
        for bus in buses:
            bus.shutdown()
        if proc.poll() is None:
            err = _stop(proc)
        else:
            err = proc.stderr.read().decode()
    assert "none firmware" in err and "from the tool" in err, err


def test_serve_stop_feedback_fault_silences_one_motor():
    proc = _serve("--stop-feedback", "4@0.3")        # joint 4: bus 0, ESC 5 (0x205)
    try:
        _, can0, _ = _lines(proc, 3)
        path = can0.split()[1]
        time.sleep(1.0)
        counts, _ = _raw_rate(path, 0.3)
    finally:
        err = _stop(proc)
    assert sorted(counts) == [0x201, 0x202, 0x203, 0x204, 0x206]
    assert "fault: joint 4's C610 stopped its feedback" in err


def _stand(can, before_close=None):
    from sim_hil.runner import Emulator
    from sim_hil.scripts import StandController
    from sim_hil.sdk_port import lockstep_client
    emu = Emulator(can=can, firmware="cpython", link="queue", seed=2)
    with lockstep_client(emu) as robot:
        ctl = StandController(stand_s=0.5)
        ctl.run(robot, 1.2 - emu.sim_time_s)
        if before_close is not None:
            before_close()
        return ctl.phase, emu.plant.state().q.tolist(), emu.can_ports()


def test_own_firmware_on_the_wire_is_watched_from_a_port():
    """``--can slcan --firmware cpython``: the emulator's firmware is one more node; a port
    sees its commands and the feedback, and the run is bit for bit the one over direct CAN
    (the wire adds nothing to the modelled bus)."""
    wire = slcan.SlcanWire(ports_per_bus=1, with_firmware=True)
    watch = _pyserial(wire.paths(0)[0])
    try:
        watch.write(b"O\r")
        assert _readline(watch) == b"\r"
        got = []

        def read_port():
            time.sleep(0.1)
            while watch.in_waiting:
                got.append(watch.read(watch.in_waiting))
                time.sleep(0.02)
        paths = [wire.paths(0), wire.paths(1)]
        phase, q, ports = _stand(wire, read_port)
        assert ports == paths
        data = b"".join(got)
    finally:
        watch.close()
    assert (phase, q, None) == _stand("direct")
    seen = {}
    for ln in data.split(b"\r")[:-1]:
        f = slcan.parse_frame(ln)
        seen[f.can_id] = seen.get(f.can_id, 0) + 1
    assert set(seen) == {0x1FF, 0x200} | set(range(0x201, 0x207)), sorted(map(hex, seen))
    assert seen[0x200] > 100 and seen[0x201] > 100


@given(st.integers(0, 255), st.integers(0, 255))
def test_btr_bitrate_matches_python_cans_bit_timing(btr0, btr1):
    try:
        ref = can.BitTiming.from_registers(f_clock=8000000, btr0=btr0, btr1=btr1)
    except ValueError:      # a register pair python-can refuses (e.g. tseg out of range)
        return
    assert round(slcan.btr_bitrate_bps(btr0, btr1)) == ref.bitrate    # (an int there)


def test_serve_slcan_with_can_log(tmp_path):
    path = str(tmp_path / "bus.log")
    proc = _serve("--can-log", path)
    try:
        _, can0, _ = _lines(proc, 3)
        fd = os.open(can0.split()[1], os.O_RDWR | os.O_NOCTTY)
        try:
            os.write(fd, b"O\r")
            for k in range(3):
                os.write(fd, b"t20080%d00000000000000\r" % (k + 1))
                time.sleep(0.05)
        finally:
            os.close(fd)
        time.sleep(0.2)
    finally:
        _stop(proc)
    msgs = list(can.LogReader(path))
    cmds = [m for m in msgs if m.arbitration_id == 0x200]
    assert [bytes(m.data)[:2] for m in cmds] == [b"\x01\x00", b"\x02\x00", b"\x03\x00"]
    assert all(m.is_rx and m.channel == "can0" for m in cmds)
    fb = {(m.channel, m.arbitration_id) for m in msgs if not m.is_rx}
    assert fb == {(c, i) for c in ("can0", "can1") for i in range(0x201, 0x207)}
