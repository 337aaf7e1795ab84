"""The gamepad path: a recorded DualShock 4 event stream (tests/fixtures/ps4_drive.json,
made by make_ps4_fixture.py from the evdev codes) replayed through the same
``GamepadState`` a live controller uses, driving the lockstep emulator: L1 stands it up,
R1 trots, the left stick drives forward (also while held still without events) and
sideways, the right stick turns, the D-pad raises the body; a centred stick trips the
dead-man rule (ramp to zero, stand) and so does unplugging the controller mid-turn."""
import os

import pytest

pytest.importorskip("evdev")

from host_sdk.locomotion import open_session  # noqa: E402
from host_sdk.teleop import StatusLine, TeleopDriver, TeleopSettings  # noqa: E402
from host_sdk.teleop.gamepad import ReplayGamepad, load_recording  # noqa: E402

FIXTURE = os.path.join(os.path.dirname(__file__), "fixtures", "ps4_drive.json")
CYCLE_S = 0.4


def at(trace, t):
    return min(trace, key=lambda r: abs(r["t_s"] - t))


def first(trace, pred, after=0.0):
    return next((r for r in trace if r["t_s"] >= after and pred(r)), None)


@pytest.fixture(scope="module")
def replay():
    settings = TeleopSettings(deadman_s=0.5)
    rec = load_recording(FIXTURE)
    with open_session("sim:seed=0") as session:
        src = ReplayGamepad(settings, rec)
        d = TeleopDriver(session, src, settings=settings, start_active=False,
                         status=StatusLine(enabled=False), record=True, max_seconds=20.0)
        s = d.run()
    return d, s, rec


def test_the_fixture_is_a_ds4_stream_with_valid_ranges(replay):
    from evdev import ecodes as E
    _, _, rec = replay
    ev = rec["events"]
    types = {e[1] for e in ev}
    assert types == {E.EV_SYN, E.EV_KEY, E.EV_ABS}
    for t, etype, code, value in ev:
        if etype == E.EV_ABS and code in (E.ABS_X, E.ABS_Y, E.ABS_RX, E.ABS_RY):
            assert 0 <= value <= 255
        elif etype == E.EV_ABS:
            assert code in (E.ABS_HAT0X, E.ABS_HAT0Y) and value in (-1, 0, 1)
        elif etype == E.EV_KEY:
            assert code in (E.BTN_TL, E.BTN_TR) and value in (0, 1)
    assert [e[0] for e in ev] == sorted(e[0] for e in ev)
    assert rec["unplugged_s"] == 10.0


def test_l1_activates_and_stands_up(replay):
    d, s, _ = replay
    tr = d.trace
    assert at(tr, 0.3)["phase"] == "inactive" and not at(tr, 0.3)["status"] & 1
    standing = first(tr, lambda r: r["phase"] == "stand")
    assert standing["t_s"] == pytest.approx(0.5 + 1.5, abs=0.03)    # L1 at 0.5 + stand-up
    assert standing["mode"] == "JOINT_PD"


def test_left_stick_forward_drives_forward_also_held_without_events(replay):
    d, _, _ = replay
    tr = d.trace
    assert at(tr, 2.6)["phase"] == "trot"                          # R1 at 2.5
    # full stick = the limit (the held stick wanders 0..2 counts off its end)
    assert at(tr, 3.5)["command"][0] == pytest.approx(0.6, abs=0.015)
    # 4.0..5.0: the stick is held at full forward and the controller sends no event
    quiet = [r for r in tr if 4.0 <= r["t_s"] <= 5.0]
    assert all(r["command"][0] == pytest.approx(0.6, abs=0.015) and not r["deadman"]
               for r in quiet)
    x0, x1 = at(tr, 2.7)["pose"][0], at(tr, 5.0)["pose"][0]
    assert x1 - x0 > 0.6
    assert at(tr, 4.5)["truth"][0] > 0.3


def test_centred_stick_trips_the_deadman_and_the_robot_stands(replay):
    d, _, _ = replay
    tr = d.trace
    released = 5.1                       # the stick is back at the centre
    trip = first(tr, lambda r: r["deadman"], after=5.0)
    assert trip["t_s"] == pytest.approx(released + 0.5, abs=0.03)
    stopped = first(tr, lambda r: r["command"] == (0.0, 0.0, 0.0), after=5.0)
    # the ramp began when the stick came back (its target is zero); at most the dead-man
    # time plus 0.6 m/s at 1 m/s^2 after it
    assert stopped["t_s"] <= released + 0.5 + 0.6
    stand = first(tr, lambda r: r["phase"] == "stand", after=5.0)
    assert stand["t_s"] <= stopped["t_s"] + CYCLE_S + 0.21 + 0.5
    assert abs(at(tr, 6.9)["truth"][0]) < 0.05


def test_dpad_height_sideways_and_turn(replay):
    d, _, _ = replay
    tr = d.trace
    assert at(tr, 6.9)["body_height_m"] == pytest.approx(0.14)
    assert at(tr, 7.2)["body_height_m"] == pytest.approx(0.15)     # D-pad up: +1 cm
    assert at(tr, 8.2)["command"][1] == pytest.approx(0.6, abs=0.015)   # stick left = +y
    y0, y1 = at(tr, 7.5)["pose"][1], at(tr, 9.0)["pose"][1]
    assert y1 - y0 > 0.15
    assert at(tr, 9.6)["command"][2] == pytest.approx(2.5, abs=0.05)    # right stick left
    yaw0, yaw1 = at(tr, 9.0)["pose"][2], at(tr, 10.4)["pose"][2]
    assert yaw1 - yaw0 > 0.2                                       # counter-clockwise


def test_unplugged_mid_turn_ramps_to_zero_stands_and_ends(replay):
    d, s, _ = replay
    tr = d.trace
    assert at(tr, 9.95)["command"][2] == pytest.approx(2.5, abs=0.05)
    lost = first(tr, lambda r: r["deadman"], after=9.5)
    assert lost["t_s"] == pytest.approx(10.0, abs=0.03)            # at once
    stopped = first(tr, lambda r: r["command"] == (0.0, 0.0, 0.0), after=10.0)
    yaw = at(tr, 10.0)["command"][2]
    assert stopped["t_s"] == pytest.approx(10.0 + yaw / 5.0, abs=0.03)   # 5 rad/s^2
    stand = first(tr, lambda r: r["phase"] == "stand", after=10.0)
    assert stopped["t_s"] + CYCLE_S <= stand["t_s"] <= stopped["t_s"] + CYCLE_S + 0.21
    assert s["input_lost"].startswith("gamepad read error")
    assert s["phase"] == "stand" and s["firmware_mode"] == "JOINT_PD" and s["fault"] is None
    assert s["seconds"] == pytest.approx(stand["t_s"] + 1.0, abs=0.03)  # lost_exit_s
    assert any("input lost" in e for _, e in s["events"])
