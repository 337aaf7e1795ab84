"""Unrolled tick code equals its loop form (portable: CPython and MicroPython)."""
import struct

from firmware_py import c610, robot


def command_frames_loop(m, bus, current_a):
    """Reference form of ``MotorArray.command_frames`` (the loop it was unrolled from)."""
    b = bus * 6
    km = m.k_ma
    sp = [0] * 6
    for k in range(6):
        v = current_a[b + k] * km[b + k]
        if v >= 0.0:
            sp[k] = int(v + 0.5) if v < 10000.0 else 10000
        else:
            sp[k] = -int(0.5 - v) if v > -10000.0 else -10000
    return (struct.pack(">hhhh", sp[0], sp[1], sp[2], sp[3]),
            struct.pack(">hhhh", sp[4], sp[5], 0, 0))


def test_unrolled_command_frames_equal_the_loop_form():
    m = c610.MotorArray(signs=robot.DIRECTION_SIGNS)
    values = (0.0, -0.0, 0.0004, 0.0005, -0.0005, 0.0015, -0.0025, 1.2345, -7.0, 9.9994,
              9.9995, 10.0, -10.0, 10.0004, -10.0006, 55.0, -1e9, float("nan"), float("inf"),
              float("-inf"))
    n = 0
    for r in range(len(values)):
        cur = [values[(r + 3 * j) % len(values)] for j in range(12)]
        for bus in (0, 1):
            got = m.command_frames(bus, cur)
            want = command_frames_loop(m, bus, cur)
            assert got == want, (bus, cur, got, want)
            assert len(got[0]) == 8 and got[1][4:] == b"\x00\x00\x00\x00"
            n += 1
    assert n == 40
    # the set-points themselves (sign 1 joint 0): half away from zero, clamped
    signs = [1] * 12
    m = c610.MotorArray(signs=signs)
    lo, hi = m.command_frames(0, [0.0015, -0.0025, 9.9995, -20.0, 0.0, 0.0] + [0.0] * 6)
    assert lo == c610.pack_command(2, -3, 10000, -10000)


class _Frames:
    def __init__(self, frames):
        self.frames = list(frames)

    def recv(self):
        return self.frames.pop(0) if self.frames else None


def _state(m):
    return (list(m.q), list(m.dq), list(m.current), list(m.total), list(m.last), list(m.seen),
            m.frames, m.fresh, m.unknown_frames)


def test_apply_frames_equals_drain():
    frames = []
    for r in range(60):
        k = r % 9                                   # ids 0x201..0x209 (7..9: not ours)
        count = (r * 2711) % 8192
        rpm = (r * 977) % 65536 - 32768
        ma = (r * 331) % 65536 - 32768
        data = bytes([count >> 8, count & 255, (rpm >> 8) & 255, rpm & 255,
                      (ma >> 8) & 255, ma & 255, 0, 0])
        if r % 13 == 5:
            data = data[:4]                         # too short
        frames.append((0x201 + k, data))
    frames.append((0x100, b"\x00" * 8))
    for bus in (0, 1):
        offs = [0.01 * j - 0.05 for j in range(12)]
        a = c610.MotorArray(zero_offset=list(offs))
        b = c610.MotorArray(zero_offset=list(offs))
        for lo in range(0, len(frames), 7):
            batch = frames[lo:lo + 7]
            a.now_us = b.now_us = 1000 * lo
            na = a.drain(bus, _Frames(batch), 64)
            nb = b.apply_frames(bus, batch, len(batch))
            assert na == nb == len(batch)
            assert _state(a) == _state(b)
        assert a.unknown_frames > 0 and a.fresh == 0x3F << (6 * bus)
