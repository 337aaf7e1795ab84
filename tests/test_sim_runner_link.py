"""The emulator's host links (pty and queue) and their serial fault injection."""
import os
import stat
import termios
import time

import pytest
import serial

from protocol import wire
from sim_hil.errors import SimError
from sim_hil.host_serial import LinkError, PtyLink, QueueLink, SerialFaults


def _frames(n, seed=1):
    import random
    rnd = random.Random(seed)
    out = []
    for i in range(n):
        if i % 3:
            out.append(wire.encode("PING", i, nonce=rnd.getrandbits(32)))
        else:
            # floats chosen so that some payload bytes are 0x7E / 0x7D (stuffed)
            out.append(wire.encode("TORQUE_COMMAND", i,
                                   tau=[rnd.uniform(-2, 2) for _ in range(12)]))
    return out


def _read_until(ser, n, timeout_s=5.0):
    data = b""
    end = time.monotonic() + timeout_s
    while len(data) < n and time.monotonic() < end:
        data += ser.read(n - len(data))
    return data


def test_pty_is_private_and_raw():
    link = PtyLink()
    try:
        st = os.stat(link.path)
        assert stat.S_ISCHR(st.st_mode)
        assert stat.S_IMODE(st.st_mode) == 0o600
        assert st.st_uid == os.getuid()
        attrs = termios.tcgetattr(link._slave)
        lflag = attrs[3]
        assert not lflag & termios.ICANON
        assert not lflag & termios.ECHO
        assert not lflag & termios.ISIG
        assert not attrs[1] & termios.OPOST
    finally:
        link.close()


def test_pyserial_exchanges_bytes_through_the_pty():
    link = PtyLink()
    try:
        ser = serial.Serial(link.path, timeout=0.2)
        payload = bytes(range(256)) * 4          # every byte value, incl. ^C, ^D, \r, \n
        ser.write(payload)
        got = b""
        end = time.monotonic() + 5
        while len(got) < len(payload) and time.monotonic() < end:
            chunk = link.firmware.read()
            if chunk:
                got += chunk
            else:
                time.sleep(0.001)
        assert got == payload
        assert link.firmware.read() is None
        link.firmware.write(payload[::-1])
        assert _read_until(ser, len(payload)) == payload[::-1]
        ser.close()
        # a second client can open the same path after the first left
        ser = serial.Serial(link.path, timeout=0.2)
        link.firmware.write(b"again")
        assert _read_until(ser, 5) == b"again"
        ser.close()
        st = link.stats()
        assert st["bytes_to_firmware"] == len(payload)
        assert st["bytes_to_host"] == len(payload) + 5
    finally:
        link.close()


def test_frame_mode_corruption_costs_exactly_one_crc_error_per_hit_frame():
    frames = _frames(3000)
    stream = b"".join(frames)
    faults = SerialFaults(0.004, seed=11)
    dec = wire.Decoder()
    got = []
    k = 0
    step = 1
    while k < len(stream):       # uneven chunking, as a serial port delivers
        got += dec.feed(faults.apply(stream[k:k + step]))
        k += step
        step = step % 97 + 13
    s = faults.stats()
    assert s["bytes_seen"] == len(stream)
    assert s["frames_corrupted"] > 50
    assert s["bytes_corrupted"] >= s["frames_corrupted"]
    assert dec.stats["crc_errors"] == s["frames_corrupted"]
    assert dec.stats["malformed"] == 0 and dec.stats["oversize"] == 0
    assert len(got) == len(frames) - s["frames_corrupted"]


def test_corruption_is_deterministic_per_seed_and_raw_mode_counts_bytes():
    stream = b"".join(_frames(500))
    a = SerialFaults(0.01, seed=5, mode="raw").apply(stream)
    b = SerialFaults(0.01, seed=5, mode="raw").apply(stream)
    c = SerialFaults(0.01, seed=6, mode="raw").apply(stream)
    assert a == b and a != c
    f = SerialFaults(0.01, seed=5, mode="raw")
    out = f.apply(stream)
    diff = sum(1 for x, y in zip(out, stream) if x != y)
    assert diff == f.bytes_corrupted > 0
    assert SerialFaults(0.0).apply(stream) == stream


def test_blocked_direction_drops_and_counts():
    f = SerialFaults()
    f.blocked = True
    assert f.apply(b"12345") == b""
    assert f.bytes_blocked == 5
    f.blocked = False
    assert f.apply(b"ab") == b"ab"


def test_bad_fault_settings_are_refused_with_the_value():
    with pytest.raises(LinkError, match="rate"):
        SerialFaults(1.5)
    with pytest.raises(SimError, match="mode"):
        SerialFaults(0.1, mode="bits")


def test_queue_link_roundtrip_and_timeouts():
    link = QueueLink(timeout=0.05)
    host = link.host
    assert link.firmware.read() is None
    assert host.read(10) == b""                  # waits for the timeout, then nothing
    host.write(b"abc")
    host.write(b"def")
    assert link.firmware.read() == b"abcdef"
    link.firmware.write(b"xyz")
    assert host.in_waiting == 3
    assert host.read(2) == b"xy" and host.read(5) == b"z"
    link.to_host.set(1.0, mode="raw", seed=1)
    link.firmware.write(b"\x00" * 8)
    assert all(b != 0 for b in host.read(8))
    link.close()
    with pytest.raises(LinkError):
        host.write(b"x")


def test_queue_link_read_available_and_a_blocked_reader_is_woken():
    import threading
    link = QueueLink(timeout=30.0)
    host = link.host
    assert host.read_available() == b""
    link.firmware.write(b"abc")
    link.firmware.write(bytearray(b"de"))
    assert host.read_available() == b"abcde"
    assert host.read_available() == b"" and host.in_waiting == 0
    # a reader blocked in read() (timeout 30 s) returns as soon as the firmware writes: the
    # writer only notifies when someone waits, so this hangs 30 s if that count is wrong
    got = []
    t = threading.Thread(target=lambda: got.append((host.read(10),)))
    t.start()
    deadline = time.monotonic() + 2.0
    while link._waiting == 0 and time.monotonic() < deadline:
        time.sleep(0.001)
    assert link._waiting == 1
    link.firmware.write(b"xyz")
    t.join(15.0)
    assert not t.is_alive() and got[0][0] == b"xyz"
    assert link._waiting == 0
    link.close()
    with pytest.raises(LinkError):
        host.read_available()
