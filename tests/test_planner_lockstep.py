"""The trot planner in the emulator's lockstep loop (``pupper sim run``'s TrotAfterStand) is
deterministic: the same seed gives the same run bit for bit (MuJoCo state, every TELEMETRY
the host decodes, every JOINT_PD the planner sends), another seed another run."""
import hashlib

from host_sdk.cli_cmds.sim import TrotAfterStand
from sim_hil.runner import Emulator, StandController


def _ser(v):
    if isinstance(v, float):
        return v.hex()
    if isinstance(v, (list, tuple)):
        return "(" + ",".join(_ser(x) for x in v) + ")"
    return repr(v)


def _trot_run(seed, seconds=1.2):
    emu = Emulator(scene="flat", seed=seed, can="direct", firmware="cpython", link="queue",
                   initial="lying")
    try:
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
        emu.run_for(seconds, controller)
        assert ctl.phase == "after"
        d = emu.plant.physics.data
        h = hashlib.sha256()
        for a in (d.qpos, d.qvel, d.qacc, d.sensordata, d.ctrl):
            h.update(a.tobytes())
        return h.hexdigest(), tele, sent
    finally:
        emu.close()


def test_the_same_seed_gives_the_same_trot():
    ref = _trot_run(0)
    again = _trot_run(0)
    other = _trot_run(1)
    assert len(ref[2]) > 50 and len(ref[1]) > 1000
    assert again == ref
    assert other[0] != ref[0] and other[1] != ref[1]
