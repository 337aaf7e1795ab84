"""Typed commands and Config: shapes, broadcasting, validation errors, wire round trip."""
import math

import numpy as np
import pytest

from firmware_py import robot
from host_sdk import (CartesianImpedanceCommand, Config, InvalidCommand, JointPDCommand,
                      PupperError, TorqueCommand)
from protocol import wire

F32 = np.float32


def _roundtrip(cmd):
    name, fields = cmd.to_wire()
    msgs = wire.Decoder().feed(wire.encode(name, 9, **fields))
    assert len(msgs) == 1 and msgs[0].name == name and msgs[0].seq == 9
    return msgs[0]


def test_torque_scalar_broadcast_and_wire():
    c = TorqueCommand(0.25)
    assert c.tau.shape == (12,) and (c.tau == 0.25).all()
    m = _roundtrip(c)
    assert m.tau == (0.25,) * 12


def test_joint_pd_fields_and_defaults():
    q = np.linspace(-0.5, 0.5, 12)
    c = JointPDCommand(q, kp=5.0, kd=[0.2] * 12, tau_ff=0.1)
    assert np.array_equal(c.q_ref, q)
    assert (c.dq_ref == 0).all() and (c.kp == 5.0).all() and (c.kd == 0.2).all()
    m = _roundtrip(c)
    assert np.allclose(m.q_ref, q.astype(F32))
    assert m.kp == (5.0,) * 12 and np.allclose(m.tau_ff, F32(0.1))
    # positional order (q_ref, dq_ref, kp, kd, tau_ff)
    c2 = JointPDCommand([0.0] * 12, 1.0, 2.0, 0.5, -0.5)
    assert c2.dq_ref[0] == 1.0 and c2.kp[3] == 2.0 and c2.kd[7] == 0.5 and c2.tau_ff[11] == -0.5


def test_cartesian_accepts_4x3_flat_and_triple():
    stance = robot.default_stance()
    a = CartesianImpedanceCommand(stance, kp=(500.0, 600.0, 300.0), kd=10.0)
    b = CartesianImpedanceCommand(np.array(stance).reshape(12))
    assert np.array_equal(a.r_ref, b.r_ref)
    assert a.r_ref_legs.shape == (4, 3) and a.r_ref_legs[1, 1] == pytest.approx(0.10)
    assert a.kp.tolist() == [500.0, 600.0, 300.0] * 4
    assert (a.kd == 10.0).all()
    m = _roundtrip(a)
    assert np.allclose(m.r_ref, np.array(stance, dtype=F32).reshape(12))
    assert m.kp[:3] == (500.0, 600.0, 300.0)


def test_immutable():
    c = TorqueCommand(0.0)
    with pytest.raises(AttributeError):
        c.tau = np.ones(12)
    with pytest.raises(ValueError):
        c.tau[0] = 1.0


@pytest.mark.parametrize("make, field, index, value_text", [
    (lambda: TorqueCommand([0.0] * 11), "tau", None, "[0.0, 0.0"),
    (lambda: TorqueCommand([0.0] * 5 + [math.nan] + [0.0] * 6), "tau", 5, "nan"),
    (lambda: TorqueCommand([0.0] * 3 + [50.0] + [0.0] * 8), "tau", 3, "50.0"),
    (lambda: JointPDCommand([0.0] * 12, kp=[1.0] * 7 + [-2.0] + [1.0] * 4), "kp", 7, "-2.0"),
    (lambda: JointPDCommand([0.0] * 12, kd=-0.1), "kd", 0, "-0.1"),
    (lambda: JointPDCommand([0.0, 0.0, 3.0] + [0.0] * 9), "q_ref", 2, "3.0"),
    (lambda: JointPDCommand([0.0] * 12, dq_ref=math.inf), "dq_ref", 0, "inf"),
    (lambda: JointPDCommand("abc"), "q_ref", None, "abc"),
    (lambda: CartesianImpedanceCommand(np.zeros((3, 4))), "r_ref", None, ""),
    (lambda: CartesianImpedanceCommand(0.0, kp=[100.0, -1.0, 100.0]), "kp", 1, "-1.0"),
    (lambda: CartesianImpedanceCommand(0.0, f_ff=[0.0] * 11 + [math.nan]), "f_ff", 11, "nan"),
])
def test_validation_names_field_value_and_index(make, field, index, value_text):
    with pytest.raises(InvalidCommand) as ei:
        make()
    e = ei.value
    assert isinstance(e, PupperError) and isinstance(e, ValueError)
    assert e.field == field
    assert e.index == index
    text = str(e)
    assert field in text and value_text in text
    if index is not None:
        assert "[%d]" % index in text


def test_q_ref_at_joint_limit_read_back_as_float32_is_accepted():
    q = np.array(robot.Q_MAX_RAD, dtype=np.float32).astype(float)  # rounds up slightly
    assert (q > np.array(robot.Q_MAX_RAD)).any()
    JointPDCommand(q)


def test_q_ref_on_the_hard_stops_is_clamped_beyond_the_tolerance_refused():
    # the case: the robot lying with its knees on the stops, telemetry q read back
    tol = 4 * 2 * math.pi / (8192 * 36)                  # four encoder counts at the joint
    assert robot.Q_LIMIT_TOLERANCE_RAD == pytest.approx(tol, rel=1e-15)
    q = np.array([0.0, 0.5, -2.88000750541687] * 4)
    q[4] = 4.451 + 0.99 * tol
    c = JointPDCommand(q_ref=q, kp=2.0)
    want = q.copy()
    want[2::3] = -2.88
    want[4] = 4.451
    assert c.q_ref.tolist() == want.tolist()
    assert q[2] == -2.88000750541687                     # the caller's array is untouched
    assert not c.q_ref.flags.writeable
    _, fields = c.to_wire()
    assert fields["q_ref"][2] == -2.88
    for bad, text in ((-2.88 - 1.01 * tol, "below the limit -2.88"),
                      (2.88 + 1.01 * tol, "above the limit 2.88"), (-2.9, "below")):
        q2 = np.zeros(12)
        q2[8] = bad
        with pytest.raises(InvalidCommand) as e:
            JointPDCommand(q2)
        assert e.value.field == "q_ref" and e.value.index == 8 and text in str(e.value)
    # inside the limits nothing changes
    inside = np.array(robot.Q_MIN_RAD) + 1e-3
    assert JointPDCommand(inside).q_ref.tolist() == inside.tolist()


def test_config_defaults_equal_firmware():
    c = Config()
    assert c.watchdog_timeout_ms == 50
    assert c.damping_timeout_ms == 1000
    assert c.feedback_timeout_ms == 10
    assert c.telemetry_decimation == 1
    assert c.current_limit_a == 7.0
    assert c.q_min.tolist() == list(robot.Q_MIN_RAD)
    assert c.q_max.tolist() == list(robot.Q_MAX_RAD)
    assert (c.zero_offset == 0).all()
    try:
        from firmware_py import config as fwc
    except ImportError:
        return
    for name, v in fwc.DEFAULTS.items():
        mine = getattr(c, name)
        if isinstance(mine, np.ndarray):
            assert mine.tolist() == list(v), name
        else:
            assert mine == v, name


def test_config_wire_roundtrip_and_from_fields():
    c = Config(watchdog_timeout_ms=20, telemetry_decimation=2, current_limit_a=5.5,
               zero_offset=np.linspace(-1, 1, 12), kp_max=15.0)
    name, fields = c.to_wire(persist=True)
    assert name == "SET_CONFIG" and fields["persist"] == 1
    m = wire.Decoder().feed(wire.encode(name, 3, **fields))[0]
    back = Config.from_fields(m)
    assert back.watchdog_timeout_ms == 20 and back.telemetry_decimation == 2
    assert back.isclose(c) and back != Config()
    # CONFIG (firmware->host) carries the same fields plus ack_seq
    d = c.as_dict()
    cm = wire.Decoder().feed(wire.encode("CONFIG", 4, ack_seq=3, **d))[0]
    assert Config.from_fields(cm.as_dict()).isclose(c)


def test_config_persist_flag_validated():
    c = Config()
    for ok, wire_value in ((True, 1), (False, 0), (1, 1), (0, 0), (np.bool_(True), 1),
                           (np.int64(0), 0)):
        assert c.to_wire(persist=ok)[1]["persist"] == wire_value, ok
    for bad in (7, 2, -1, 0.5, 1.0, "yes", None):
        with pytest.raises(InvalidCommand) as e:
            c.to_wire(persist=bad)
        assert e.value.field == "persist" and "persist = %r" % (bad,) in str(e.value)


def test_config_replace_and_errors():
    c = Config()
    d = c.replace(current_limit_a=3.0)
    assert d.current_limit_a == 3.0 and c.current_limit_a == 7.0
    assert c == Config() and hash(c) == hash(Config())
    with pytest.raises(InvalidCommand) as ei:
        c.replace(no_such_field=1)
    assert ei.value.field == "no_such_field"
    for kw, field in [({"current_limit_a": 12.0}, "current_limit_a"),
                      ({"watchdog_timeout_ms": 2.5}, "watchdog_timeout_ms"),
                      ({"watchdog_timeout_ms": 1}, "watchdog_timeout_ms"),
                      ({"telemetry_decimation": 0}, "telemetry_decimation"),
                      ({"kd_max": -1.0}, "kd_max"),
                      ({"damping_kd": math.nan}, "damping_kd"),
                      ({"q_min": [0.0] * 12, "q_max": [0.0] * 12}, "q_max"),
                      ({"zero_offset": [0.0] * 3}, "zero_offset")]:
        with pytest.raises(InvalidCommand) as ei:
            Config(**kw)
        assert ei.value.field == field, kw
        assert field in str(ei.value)
