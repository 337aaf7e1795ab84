"""The trot planner in the emulator's lockstep loop (``pupper sim run``'s TrotAfterStand,
through the SDK client): a run with the plant's asynchronous step (MuJoCo's step of each
millisecond overlapping the firmware's next tick) equals the synchronous run bit for bit
(MuJoCo state, every TELEMETRY the client decodes, every JOINT_PD the planner sends)."""
import hashlib

import pytest

from host_sdk.cli_cmds.sim import TrotAfterStand
from sim_hil import accel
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


def _trot_run(async_step, seconds=1.2):
    emu = Emulator(scene="flat", seed=0, can="direct", firmware="cpython", link="queue",
                   initial="lying")
    emu.async_step = async_step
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


@pytest.mark.skipif(accel.async_step_address() is None,
                    reason="no asynchronous step here: %s" % accel.ASYNC_ERROR)
def test_trot_during_the_asynchronous_step_equals_the_synchronous_run():
    ref = _trot_run(False)
    got = _trot_run(True)
    assert len(ref[2]) > 50 and len(ref[1]) > 1000
    assert got[0] == ref[0]
    assert got[1] == ref[1]
    assert got[2] == ref[2]
