"""Host sessions through the emulator's pty: a client that never sent HELLO cannot ARM or
command, after the previous client closed the port (the emulator reports it as a USB
board reports DTR), disarmed, let the watchdog trip or went silent.

Lockstep (deterministic): raw pyserial clients write frames, the test steps the emulator
and reads the answers. The pty's client tracking
(``sim_hil.firmware_backends.PtyClientWatch``) is tested on its own first.
"""
import subprocess
import sys
import time

import pytest
import serial

from protocol import schema, wire
from sim_hil.firmware_backends import HostStream, PtyClientWatch
from sim_hil.host_serial import PtyLink, QueueLink
from sim_hil.runner import Emulator


# ---- the pty's client tracking ----------------------------------------------------------

def test_pty_client_watch_follows_opens_and_closes_also_of_a_killed_process():
    link = PtyLink()
    try:
        w = PtyClientWatch(link.path)
        assert w.available
        assert w.connected() is False          # the emulator's own descriptor is no client
        a = serial.Serial(link.path, timeout=0)
        assert w.connected() is True
        a.close()
        assert w.connected() is False
        # closed and reopened between two questions: False once, then True
        b = serial.Serial(link.path, timeout=0)
        b.close()
        c = serial.Serial(link.path, timeout=0)
        assert w.connected() is False
        assert w.connected() is True
        c.close()
        assert w.connected() is False
        p = subprocess.Popen([sys.executable, "-c",
                              "import serial, time; s = serial.Serial(%r); print('open', "
                              "flush=True); time.sleep(60)" % link.path],
                             stdout=subprocess.PIPE, text=True)
        try:
            assert p.stdout.readline().strip() == "open"
            assert w.connected() is True
            p.kill()
            p.wait(10)
            end = time.monotonic() + 5.0
            while w.connected() is not False and time.monotonic() < end:
                time.sleep(0.01)
            assert w.connected() is False and w.opens == 4 and w.closes == 4
        finally:
            p.kill()
            p.wait(10)
            p.stdout.close()
        w.close()
        assert w.connected() is None
    finally:
        link.close()


def test_host_stream_reports_only_where_it_can():
    q = QueueLink()
    h = HostStream(q)
    assert h.connected is None and h.read == q.firmware.read and h.write == q.firmware.write
    p = PtyLink()
    try:
        h = HostStream(p)
        assert h.connected is not None and h.connected() is False
        s = serial.Serial(p.path, timeout=0)
        assert h.connected() is True
        s.close()
    finally:
        p.close()


# ---- sessions end to end (lockstep, CPython firmware, pty) --------------------------------

class RawClient:
    """A pyserial client speaking frames by hand (HELLO only when told to)."""

    def __init__(self, emu):
        self.emu = emu
        self.port = serial.Serial(emu.serial_path, timeout=0)
        self.port.reset_input_buffer()
        self.dec = wire.Decoder()
        self.seq = 100
        self.got = []

    def send(self, name, **fields):
        self.seq += 1
        self.port.write(wire.encode(name, self.seq, **fields))
        return self.seq

    def hello(self):
        """Send HELLO; returns the HELLO_ACK."""
        self.got = []
        self.send("HELLO", proto_major=schema.PROTOCOL_MAJOR,
                  proto_minor=schema.PROTOCOL_MINOR, session_id=0xC0FFEE,
                  schema_hash=schema.schema_hash())
        for _ in range(20):
            self.step(0.005)
            for m in self.got:
                if m.name == "HELLO_ACK" and m.session_id == 0xC0FFEE:
                    return m
        raise AssertionError("no HELLO_ACK")

    def step(self, seconds):
        self.emu.run_for(seconds)
        time.sleep(0.002)                    # (the pty hands the bytes over)
        self.got += self.dec.feed(self.port.read(1 << 20))

    def answer(self, seq, seconds=0.005):
        """The ACK / NACK for ``seq``, stepping the emulator for it."""
        for _ in range(20):
            self.step(seconds)
            for m in self.got:
                if m.name in ("ACK", "NACK") and m.ack_seq == seq:
                    return m
        raise AssertionError("no answer to seq %d" % seq)

    def torque(self):
        return self.send("TORQUE_COMMAND", tau=[0.05] * 12)

    def close(self):
        self.port.close()


@pytest.fixture
def emu():
    e = Emulator(link="pty", initial="suspended", seed=3)
    e.run_for(0.02)
    yield e
    e.close()


def _armed_client(emu):
    c = RawClient(emu)
    assert c.hello().result == 0
    assert c.answer(c.send("ARM")).name == "ACK"
    c.torque()
    c.step(0.005)
    assert emu.mode_name == "TORQUE" and emu.status & schema.STATUS_ARMED
    return c


def _refused(client, seq):
    m = client.answer(seq)
    assert m.name == "NACK" and m.code == schema.ERR_WRONG_STATE, m
    return m.detail


def _no_hello_client_is_refused(emu, reason):
    """A new client that never sends HELLO: ARM refused naming ``reason``, commands too."""
    b = RawClient(emu)
    try:
        assert _refused(b, b.send("ARM")) == reason
        assert _refused(b, b.torque()) == "not armed"
        assert not emu.status & schema.STATUS_ARMED and emu.mode_name in ("DAMPING", "IDLE")
        # the same client after a HELLO: it may
        assert b.hello().result == 0
        assert b.answer(b.send("ARM")).name == "ACK"
    finally:
        b.close()


def test_a_closed_port_ends_the_session_at_once(emu):
    a = _armed_client(emu)
    for _ in range(3):
        a.torque()
        a.step(0.004)
    a.close()                              # without DISARM, as a killed script
    t0 = emu.sim_time_s
    while emu.status & schema.STATUS_ARMED:
        emu.run_for(0.001)
        assert emu.sim_time_s - t0 < 0.0115     # every 10 ticks: well before the 50 ms watchdog
    assert not emu.status & schema.STATUS_WATCHDOG and emu.mode_name == "DAMPING"
    _no_hello_client_is_refused(emu, "no session (disconnect): HELLO")


def test_disarm_ends_the_session(emu):
    a = _armed_client(emu)
    assert a.answer(a.send("DISARM")).name == "ACK"
    a.close()
    _no_hello_client_is_refused(emu, "no session (DISARM): send HELLO")


def test_the_watchdog_trip_ends_the_session(emu):
    a = _armed_client(emu)
    for _ in range(8):                     # frames keep coming (PING), commands do not
        a.send("PING", nonce=1)
        a.step(0.01)
    assert emu.status & schema.STATUS_WATCHDOG and not emu.status & schema.STATUS_ARMED
    assert _refused(a, a.send("ARM")) == "no session (watchdog): HELLO"
    a.close()
    _no_hello_client_is_refused(emu, "no session (watchdog): HELLO")


def test_host_silence_ends_the_session(emu):
    a = RawClient(emu)
    assert a.hello().result == 0
    a.step(0.06)                           # disarmed, nothing sent for 60 ms > 50 ms
    assert _refused(a, a.send("ARM")) == "no session (host silent): HELLO"
    _no_hello_client_is_refused(emu, "no session (host silent): HELLO")
    a.close()
