"""Unrolled tick code equals its loop form (portable: CPython and MicroPython)."""
from firmware_py import c610, robot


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
            want = m._command_frames_loop(bus, cur)
            assert got == want, (bus, cur, got, want)
            assert len(got[0]) == 8 and got[1][4:] == b"\x00\x00\x00\x00"
            n += 1
    assert n == 40
    # the set-points themselves (sign 1 joint 0): half away from zero, clamped
    signs = [1] * 12
    m = c610.MotorArray(signs=signs)
    lo, hi = m.command_frames(0, [0.0015, -0.0025, 9.9995, -20.0, 0.0, 0.0] + [0.0] * 6)
    assert lo == c610.pack_command(2, -3, 10000, -10000)
