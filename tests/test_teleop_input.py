"""Teleop input layer: the controller's dead-man rule and rate limits, the terminal key
decoder, the key map, the keyboard on a real pty, the gamepad state and its mapping."""
import json
import os
import termios

import pytest
from hypothesis import given
from hypothesis import strategies as st

from host_sdk.errors import InvalidCommand
from host_sdk.teleop import control as C
from host_sdk.teleop.control import Intent, TeleopController, TeleopSettings
from host_sdk.teleop.keyboard import KeyboardInput, KeyDecoder, ScriptedKeys, key_intents

DT = 0.01


def run_controller(ctl, t0, t1):
    """Update every DT from t0 to t1; returns [(t, command)]."""
    out = []
    k = 0
    while t0 + k * DT < t1 - 1e-9:
        t = t0 + k * DT
        ctl.update(t, DT)
        out.append((t, ctl.command))
        k += 1
    return out


# -- controller ------------------------------------------------------------------------

def test_key_steps_add_up_and_clip_to_the_limits():
    ctl = TeleopController(TeleopSettings())
    ctl.handle(Intent(0.0, C.TROT_TOGGLE, None))
    for i in range(9):   # 9 presses of +0.1 m/s: clipped at 0.6
        ctl.handle(Intent(0.01 * i, C.VELOCITY_STEP, (0.1, -0.1, 0.25)))
    assert ctl.target == pytest.approx((0.6, -0.6, 2.25))
    for i in range(3):
        ctl.handle(Intent(0.1, C.VELOCITY_STEP, (0.0, 0.0, 0.25)))
    assert ctl.target[2] == 2.5


def test_command_ramps_to_target_at_the_acceleration_limit():
    s = TeleopSettings(accel_m_s2=1.0, yaw_accel_rad_s2=5.0, deadman_s=10.0)
    ctl = TeleopController(s)
    ctl.handle(Intent(0.0, C.TROT_TOGGLE, None))
    ctl.handle(Intent(0.0, C.VELOCITY_SET, (0.5, 0.0, 2.0)))
    trace = run_controller(ctl, 0.0, 1.0)
    # 1.0 m/s^2 * 0.01 s per tick: 0.5 m/s after 50 ticks; yaw 2.0 rad/s after 40
    assert trace[9][1][0] == pytest.approx(0.10)
    assert trace[48][1][0] == pytest.approx(0.49)
    assert trace[49][1][0] == pytest.approx(0.5)
    assert trace[38][1][2] == pytest.approx(1.95)
    assert trace[39][1][2] == pytest.approx(2.0)
    assert trace[-1][1] == pytest.approx((0.5, 0.0, 2.0))


def test_deadman_zeroes_the_target_after_the_documented_time_and_ramps_down():
    s = TeleopSettings(deadman_s=0.5, accel_m_s2=1.0)
    ctl = TeleopController(s)
    ctl.handle(Intent(0.0, C.TROT_TOGGLE, None))
    # key auto-repeat at 30 Hz for 1 s
    t = 0.0
    trace = []
    for k in range(100):
        t = k * DT
        if k % 3 == 0 and t < 1.0:
            ctl.handle(Intent(t, C.VELOCITY_STEP, (0.1, 0.0, 0.0)) if k < 9
                       else Intent(t, C.VELOCITY_STEP, (0.0, 0.0, 0.0)))
        ctl.update(t, DT)
        trace.append((t, ctl.command, ctl.deadman))
    last_input = 0.99
    assert ctl.last_input_s == pytest.approx(last_input)
    assert ctl.target == pytest.approx((0.3, 0.0, 0.0)) and not ctl.deadman
    assert not any(d for _, _, d in trace)          # the repeat keeps it alive
    tail = run_controller(ctl, 1.0, 1.6)
    assert ctl.target == (0.0, 0.0, 0.0) and ctl.deadman
    assert ctl.wants_walk          # still slowing down
    tail += run_controller(ctl, 1.6, 3.0)
    zero_at = next(t for t, c in tail if c == (0.0, 0.0, 0.0))
    # tripped at 0.99 + 0.5; 0.3 m/s at 1.0 m/s^2 takes 0.3 s
    assert 1.49 + 0.3 - 0.02 <= zero_at <= 1.49 + 0.3 + 0.02
    assert max(c[0] for t, c in tail if t < 1.49) == pytest.approx(0.3)
    assert not ctl.wants_walk and not ctl.moving


def test_deadman_trips_at_once_when_the_input_is_lost():
    ctl = TeleopController(TeleopSettings(deadman_s=5.0))
    ctl.handle(Intent(0.0, C.TROT_TOGGLE, None))
    ctl.handle(Intent(0.0, C.VELOCITY_SET, (0.4, 0.0, 0.0)))
    run_controller(ctl, 0.0, 1.0)
    assert ctl.command[0] == pytest.approx(0.4)
    ctl.handle(Intent(1.0, C.INPUT_LOST, "gamepad unplugged"))
    assert ctl.target == (0.0, 0.0, 0.0) and ctl.input_lost == "gamepad unplugged"
    ctl.handle(Intent(1.0, C.VELOCITY_SET, (0.4, 0.0, 0.0)))   # nothing after the loss
    assert ctl.target == (0.0, 0.0, 0.0)
    tail = run_controller(ctl, 1.0, 2.0)
    assert tail[39][1][0] == pytest.approx(0.0, abs=1e-9)
    assert tail[38][1][0] > 0


def test_trot_off_slows_down_instead_of_stopping_dead_and_deactivate_stops():
    ctl = TeleopController(TeleopSettings(deadman_s=5.0))
    ctl.handle(Intent(0.0, C.TROT_TOGGLE, None))
    ctl.handle(Intent(0.0, C.VELOCITY_SET, (0.5, 0.0, 0.0)))
    run_controller(ctl, 0.0, 1.0)
    ctl.handle(Intent(1.0, C.TROT_TOGGLE, None))
    ctl.update(1.0, DT)
    assert ctl.command[0] == pytest.approx(0.49) and ctl.wants_walk
    ctl.handle(Intent(1.0, C.ACTIVATE_TOGGLE, None))
    ctl.update(1.01, DT)
    assert ctl.command == (0.0, 0.0, 0.0) and not ctl.active and not ctl.wants_walk


def test_height_roll_pitch_within_limits_and_stop():
    s = TeleopSettings()
    ctl = TeleopController(s)
    for _ in range(10):
        ctl.handle(Intent(0.0, C.HEIGHT_STEP, 0.01))
    assert ctl.body_height_m == pytest.approx(s.max_body_height_m)
    ctl.handle(Intent(0.0, C.PITCH_SET, 5.0))
    assert ctl.pitch_rad == pytest.approx(s.max_pitch_rad)
    for _ in range(3):
        ctl.handle(Intent(0.0, C.ROLL_STEP, -0.05))
    assert ctl.roll_rad == pytest.approx(-0.15)
    ctl.handle(Intent(0.0, C.VELOCITY_SET, (0.3, 0.2, 1.0)))
    ctl.handle(Intent(0.0, C.STOP, None))
    assert ctl.target == (0.0, 0.0, 0.0)
    cmd = ctl.update(0.0, DT)
    assert (cmd.body_height, cmd.pitch, cmd.roll) == pytest.approx(
        (s.max_body_height_m, s.max_pitch_rad, -0.15))


def test_settings_and_script_reject_bad_values_naming_them():
    with pytest.raises(InvalidCommand, match="deadman_s"):
        TeleopSettings(deadman_s=0.0)
    with pytest.raises(InvalidCommand, match="accel_m_s2"):
        TeleopSettings(accel_m_s2=float("nan"))
    with pytest.raises(InvalidCommand, match="body_height_m"):
        TeleopSettings(body_height_m=0.3)
    with pytest.raises(InvalidCommand, match="'jump'"):
        C.ScriptedInput([(0.0, "jump", None)])


# -- keys ------------------------------------------------------------------------------

def test_decoder_keys_arrows_and_controls():
    d = KeyDecoder()
    assert d.feed(b"wW \x03") == ["w", "w", "space", "ctrl-c"]
    assert d.feed(b"\x1b[A\x1b[B\x1b[C\x1b[D") == ["up", "down", "right", "left"]
    assert d.feed(b"\x1bOA\x1bOD") == ["up", "left"]            # application cursor keys
    assert d.feed(b"\x1b[1;5A\x1b[15~x") == ["csi:1;5A", "csi:15~", "x"]


def test_decoder_split_sequences_and_lone_escape():
    d = KeyDecoder()
    assert d.feed(b"w\x1b") == ["w"] and d.pending
    assert d.feed(b"[") == [] and d.pending
    assert d.feed(b"A") == ["up"] and not d.pending
    assert d.feed(b"\x1b") == [] and d.pending
    assert d.flush() == ["esc"] and not d.pending
    assert d.feed(b"\x1b\x1b") == ["esc"] and d.flush() == ["esc"]


@given(st.lists(st.sampled_from([b"w", b"s", b" ", b"\x1b[A", b"\x1b[D", b"\x1bOB", b"q",
                                 b"\x03", b"\x1b[1;2C", b"t"]), max_size=30),
       st.lists(st.integers(0, 200), max_size=10))
def test_decoder_result_does_not_depend_on_how_the_bytes_are_split(tokens, cuts):
    data = b"".join(tokens)
    whole = KeyDecoder()
    expected = whole.feed(data) + whole.flush()
    split = KeyDecoder()
    got = []
    last = 0
    for c in sorted(set(min(c, len(data)) for c in cuts)):
        got += split.feed(data[last:c])
        last = c
    got += split.feed(data[last:]) + split.flush()
    assert got == expected
    assert len(expected) == len(tokens)


def test_key_map_steps_scaled_by_the_settings():
    s = TeleopSettings(key_step_m_s=0.1, key_yaw_step_rad_s=0.25, height_step_m=0.01)
    got = [(i.kind, i.value) for i in key_intents(
        ["w", "s", "a", "d", "q", "e", "up", "down", "left", "right", "t", "r", "f", "space",
         "esc", "ctrl-c", "x", "csi:15~"], 1.0, s)]
    assert got == [
        (C.VELOCITY_STEP, (0.1, 0.0, 0.0)), (C.VELOCITY_STEP, (-0.1, 0.0, 0.0)),
        (C.VELOCITY_STEP, (0.0, 0.1, 0.0)), (C.VELOCITY_STEP, (0.0, -0.1, 0.0)),
        (C.VELOCITY_STEP, (0.0, 0.0, 0.25)), (C.VELOCITY_STEP, (0.0, 0.0, -0.25)),
        (C.VELOCITY_STEP, (0.1, 0.0, 0.0)), (C.VELOCITY_STEP, (-0.1, 0.0, 0.0)),
        (C.VELOCITY_STEP, (0.0, 0.0, 0.25)), (C.VELOCITY_STEP, (0.0, 0.0, -0.25)),
        (C.TROT_TOGGLE, None), (C.HEIGHT_STEP, 0.01), (C.HEIGHT_STEP, -0.01),
        (C.STOP, None), (C.QUIT, None), (C.QUIT, None)]


def test_keyboard_on_a_pty_sets_and_restores_the_mode_and_reports_hangup():
    master, slave = os.openpty()
    try:
        before = termios.tcgetattr(slave)
        assert before[3] & termios.ECHO and before[3] & termios.ICANON
        kb = KeyboardInput(TeleopSettings(), fd=slave, watch_sighup=False)
        mode = termios.tcgetattr(slave)
        assert not mode[3] & (termios.ECHO | termios.ICANON | termios.ISIG)
        assert kb.poll(0.0) == []
        os.write(master, b"w\x1b[D\x03")       # Ctrl-C arrives as a byte (ISIG off)
        import time
        time.sleep(0.05)
        kinds = [(i.kind, i.value) for i in kb.poll(0.5)]
        assert kinds == [(C.VELOCITY_STEP, (0.1, 0.0, 0.0)),
                         (C.VELOCITY_STEP, (0.0, 0.0, 0.25)), (C.QUIT, None)]
        os.write(master, b"\x1b")              # a lone Esc, after the escape wait
        assert [i.kind for i in kb.poll(0.6)] == [C.QUIT]
        kb.close()
        assert termios.tcgetattr(slave) == before
        kb.close()                             # idempotent
        kb2 = KeyboardInput(TeleopSettings(), fd=slave, watch_sighup=False)
        os.close(master)                       # the terminal goes away
        master = None
        got = kb2.poll(1.0)
        assert [i.kind for i in got] == [C.INPUT_LOST] and kb2.lost
        assert kb2.poll(1.1) == []
        kb2.close()
    finally:
        if master is not None:
            os.close(master)
        os.close(slave)


def test_keyboard_on_a_pipe_end_of_file_is_input_lost():
    r, w = os.pipe()
    try:
        kb = KeyboardInput(TeleopSettings(), fd=r, watch_sighup=False)
        os.write(w, b"t")
        assert [i.kind for i in kb.poll(0.0)] == [C.TROT_TOGGLE]
        os.write(w, b"\x1b")                   # Esc, then the pipe closes at once
        os.close(w)
        w = None
        got = kb.poll(0.1)
        assert [i.kind for i in got] == [C.QUIT, C.INPUT_LOST]
        assert "end of file" in got[1].value
    finally:
        if w is not None:
            os.close(w)
        os.close(r)


def test_scripted_keys_go_through_the_decoder():
    src = ScriptedKeys(TeleopSettings(), [(0.0, b"\x1b[A"), (0.5, b"\x1b")], quit_at_end=False,
                       eof_at_s=1.0)
    assert [i.value for i in src.poll(10.0)] == [(0.1, 0.0, 0.0)]
    assert [i.kind for i in src.poll(10.5)] == [C.QUIT]
    assert [i.kind for i in src.poll(11.0)] == [C.INPUT_LOST]


# -- gamepad ---------------------------------------------------------------------------

evdev = pytest.importorskip("evdev")
from evdev import ecodes as E  # noqa: E402

from host_sdk.teleop.gamepad import GamepadMap, GamepadState  # noqa: E402


def test_gamepad_sticks_scale_signs_and_flat_zone():
    s = TeleopSettings()
    g = GamepadState(s, absinfo={E.ABS_Y: (0, 255, 0)})
    assert g.held(0.0) == []                                  # nothing moved
    g.event(E.EV_ABS, E.ABS_Y, 130, 0.0)                      # resting wander: centred
    assert g.axes["vx"] == 0.0
    g.event(E.EV_ABS, E.ABS_Y, 0, 0.0)                        # full up = full forward
    g.event(E.EV_ABS, E.ABS_X, 255, 0.0)                      # full right = -vy
    g.event(E.EV_ABS, E.ABS_RX, 0, 0.0)                       # right stick left = +yaw
    g.event(E.EV_ABS, E.ABS_RY, 0, 0.0)                       # right stick up = +pitch
    (vel, pitch) = g.held(0.1)
    assert vel.kind == C.VELOCITY_SET
    assert vel.value == pytest.approx((s.max_vx_m_s, -s.max_vy_m_s, s.max_yaw_rate_rad_s))
    assert pitch.value == pytest.approx(s.max_pitch_rad)
    assert len(g.held(0.2)) == 2                 # held off centre: live input every poll
    # half way beyond the flat zone (8 counts): (128 - 8 - 68) / (127.5 - 8)
    g.event(E.EV_ABS, E.ABS_Y, 52, 0.3)
    assert g.axes["vx"] == pytest.approx((127.5 - 52 - 8) / (127.5 - 8))
    for code in (E.ABS_X, E.ABS_Y, E.ABS_RX, E.ABS_RY):
        g.event(E.EV_ABS, code, 128, 0.4)
    assert [i.value for i in g.held(0.4)] == [(0.0, 0.0, 0.0), 0.0]   # the centring itself
    assert g.held(0.5) == []                                           # then silence


def test_gamepad_buttons_on_press_and_dpad_steps_once_per_press():
    s = TeleopSettings()
    g = GamepadState(s)
    assert [i.kind for i in g.event(E.EV_KEY, E.BTN_TL, 1, 0.0)] == [C.ACTIVATE_TOGGLE]
    assert g.event(E.EV_KEY, E.BTN_TL, 0, 0.1) == []
    assert g.event(E.EV_KEY, E.BTN_TL, 2, 0.1) == []                 # autorepeat value
    assert [i.kind for i in g.event(E.EV_KEY, E.BTN_TR, 1, 0.2)] == [C.TROT_TOGGLE]
    assert [i.kind for i in g.event(E.EV_KEY, E.BTN_MODE, 1, 0.2)] == [C.QUIT]
    up = g.event(E.EV_ABS, E.ABS_HAT0Y, -1, 0.3)
    assert [(i.kind, i.value) for i in up] == [(C.HEIGHT_STEP, s.height_step_m)]
    assert g.event(E.EV_ABS, E.ABS_HAT0Y, -1, 0.35) == []           # still held
    assert g.event(E.EV_ABS, E.ABS_HAT0Y, 0, 0.4) == []
    down = g.event(E.EV_ABS, E.ABS_HAT0Y, 1, 0.5)
    assert [(i.kind, i.value) for i in down] == [(C.HEIGHT_STEP, -s.height_step_m)]
    right = g.event(E.EV_ABS, E.ABS_HAT0X, 1, 0.6)
    assert [(i.kind, i.value) for i in right] == [(C.ROLL_STEP, s.roll_step_rad)]


def test_gamepad_map_override_from_json(tmp_path):
    p = tmp_path / "map.json"
    p.write_text(json.dumps({"buttons": {"activate": "BTN_SOUTH", "trot": E.BTN_EAST},
                             "axes": {"vx": ["ABS_RY", -1]}}))
    m = GamepadMap.load(str(p))
    assert m.buttons["activate"] == E.BTN_SOUTH and m.buttons["trot"] == E.BTN_EAST
    assert m.buttons["quit"] == E.BTN_MODE                      # default kept
    assert m.axes["vx"] == (E.ABS_RY, -1) and m.axes["vy"] == (E.ABS_X, -1)
    g = GamepadState(TeleopSettings(), m)
    assert g.event(E.EV_KEY, E.BTN_TL, 1, 0.0) == []            # L1 no longer mapped
    assert [i.kind for i in g.event(E.EV_KEY, E.BTN_SOUTH, 1, 0.0)] == [C.ACTIVATE_TOGGLE]
    for bad, field in (({"buttons": {"activate": "BTN_NOPE"}}, "buttons.activate"),
                       ({"axes": {"vx": ["ABS_Y", 2]}}, "axes.vx"),
                       ({"sticks": {}}, "sticks"),
                       ({"buttons": {"jump": "BTN_TL"}}, "buttons.jump")):
        p.write_text(json.dumps(bad))
        with pytest.raises(InvalidCommand) as e:
            GamepadMap.load(str(p))
        assert e.value.field == field and str(p) in str(e.value)


def test_a_lost_quit_only_terminal_does_not_stop_the_gamepad():
    r, w = os.pipe()
    try:
        term = KeyboardInput(TeleopSettings(), fd=r, watch_sighup=False, quit_only=True)
        drive = C.ScriptedInput([(0.0, C.VELOCITY_SET, (0.3, 0.0, 0.0)),
                                 (1.0, C.VELOCITY_SET, (0.2, 0.0, 0.0))], quit_at_end=False)
        both = C.CombinedInput([drive, term])
        os.write(w, b"w")                       # not a quit key: ignored
        assert [i.kind for i in both.poll(0.0)] == [C.VELOCITY_SET]
        os.close(w)
        w = None
        assert [i.kind for i in both.poll(1.0)] == [C.VELOCITY_SET]   # no INPUT_LOST
        assert term.lost and both.lost is None                        # the pad is alive
    finally:
        if w is not None:
            os.close(w)
        os.close(r)
