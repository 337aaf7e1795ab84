"""The trot planner in the emulator's lockstep loop (``pupper sim run``'s TrotAfterStand,
through the SDK client) is deterministic: the same seed gives the same run bit for bit
(MuJoCo state, every TELEMETRY the client decodes, every JOINT_PD the planner sends),
another seed another run."""
import hashlib

from host_sdk.cli_cmds.sim import TrotAfterStand
from sim_hil.runner import Emulator
from sim_hil.scripts import StandController
from sim_hil.sdk_port import lockstep_client


def _ser(v):
    if isinstance(v, float):
        return v.hex()
    if hasattr(v, "tolist"):
        v = v.tolist()
    if isinstance(v, (list, tuple)):
        return "(" + ",".join(_ser(x) for x in v) + ")"
    return repr(v)


_FIELDS = ("seq", "tick", "timestamp_us", "mode", "status", "last_cmd_seq", "q", "dq",
           "current", "tau", "quat", "gyro", "accel", "link", "tick_us_max", "feedback")


def _trot_run(seed, seconds=1.2):
    emu = Emulator(scene="flat", seed=seed, can="direct", firmware="cpython", link="queue",
                   initial="lying")
    with lockstep_client(emu) as robot:
        ctl = StandController(stand_s=0.5, hold_s=0.2, after=TrotAfterStand(vx=0.3))
        sent = []
        robot.on_command(lambda name, seq, fields, wall: sent.append(
            _ser([name, seq] + [fields[k] for k in sorted(fields)])))
        tele = []
        robot.on_telemetry(lambda t: tele.append(_ser([getattr(t, f) if f != "link" else
                                                       sorted(t.link.items())
                                                       for f in _FIELDS])))
        ctl.run(robot, seconds - emu.sim_time_s)
        assert ctl.phase == "after"
        d = emu.plant.physics.data
        h = hashlib.sha256()
        for a in (d.qpos, d.qvel, d.qacc, d.sensordata, d.ctrl):
            h.update(a.tobytes())
        return h.hexdigest(), tele, sent


def test_the_same_seed_gives_the_same_trot():
    ref = _trot_run(0)
    again = _trot_run(0)
    other = _trot_run(1)
    assert len(ref[2]) > 50 and len(ref[1]) > 1000
    assert again == ref
    assert other[0] != ref[0] and other[1] != ref[1]
