"""The trot planner in the emulator's lockstep loop (``pupper sim run``'s TrotAfterStand):
it is async_safe, and a run where Emulator.run_for calls it during the plant's asynchronous
step equals the synchronous run bit for bit (MuJoCo state, every TELEMETRY the host
decodes, every JOINT_PD the planner sends)."""
import hashlib

import pytest

from host_sdk.cli_cmds.sim import TrotAfterStand
from sim_hil import accel
from sim_hil.runner import Emulator, StandController


def test_trot_after_stand_is_async_safe():
    assert TrotAfterStand.async_safe is True
    assert StandController(stand_s=0.5, after=TrotAfterStand()).async_safe is True


def _ser(v):
    if isinstance(v, float):
        return v.hex()
    if isinstance(v, (list, tuple)):
        return "(" + ",".join(_ser(x) for x in v) + ")"
    return repr(v)


def _trot_run(async_step, seconds=1.2):
    emu = Emulator(scene="flat", seed=0, can="direct", firmware="cpython", link="queue",
                   initial="lying")
    try:
        emu.async_step = async_step
        ctl = StandController(stand_s=0.5, hold_s=0.2, after=TrotAfterStand(vx=0.3))
        sent = []
        jpd = emu.host.joint_pd

        def joint_pd(q_ref, kp, kd, dq_ref=None, tau_ff=None):
            sent.append(_ser((tuple(q_ref), kp, kd, tuple(dq_ref or ()))))
            return jpd(q_ref, kp, kd, dq_ref=dq_ref, tau_ff=tau_ff)
        emu.host.joint_pd = joint_pd
        tele = []

        def controller(e):
            ctl(e)
            t = e.host.telemetry
            if t is not None:
                tele.append(_ser([getattr(t, f) for f in sorted(vars(t))
                                  if not f.startswith("_")]))
        controller.async_safe = ctl.async_safe
        emu.run_for(seconds, controller)
        assert ctl.phase == "after"
        d = emu.plant.physics.data
        h = hashlib.sha256()
        for a in (d.qpos, d.qvel, d.qacc, d.sensordata, d.ctrl):
            h.update(a.tobytes())
        return h.hexdigest(), tele, sent
    finally:
        emu.close()


@pytest.mark.skipif(accel.async_step_address() is None,
                    reason="no asynchronous step here: %s" % accel.ASYNC_ERROR)
def test_trot_during_the_asynchronous_step_equals_the_synchronous_run():
    ref = _trot_run(False)
    got = _trot_run(True)
    assert len(ref[2]) > 50 and len(ref[1]) > 1000
    assert got[0] == ref[0]
    assert got[1] == ref[1]
    assert got[2] == ref[2]
