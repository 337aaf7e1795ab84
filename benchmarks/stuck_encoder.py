"""Stuck-encoder detection times in the emulator (lockstep, deterministic): how many ms
after ``faults.stick_encoder`` the firmware latches ENCODER_STUCK, trotting at 0.5 m/s
(the fault on joints 2, 0, 7, 4 at 2.5, 2.7, 2.0, 2.2 s) and holding a stand (joint 7,
whose target the host moves by +0.4 rad 50 ms after the fault; counted from that step).

    python3 -m benchmarks.stuck_encoder [--firmware cpython|micropython] [--seed N] [--json FILE]

``tests/test_sim_feedback_faults.py`` runs the same scenarios (``stuck_run``).
"""
import argparse
import json
import platform

from firmware_py import c610
from host_sdk.cli_cmds.sim import TrotAfterStand
from protocol import schema
from sim_hil.runner import Emulator
from sim_hil.scripts import StandController
from sim_hil.sdk_port import lockstep_client

CODE = {name: k for k, (name, _) in enumerate(schema.STATUS_BITS)}
TROT_CASES = ((2, 2.5), (0, 2.7), (7, 2.0), (4, 2.2))     # (joint, time of the fault, s)


def trot_controller(vx=0.5):
    """Stand up (1 s), hold 0.2 s, then trot at ``vx`` m/s."""
    return StandController(stand_s=1.0, hold_s=0.2, after=TrotAfterStand(vx=vx))


def fault_joints(robot, name):
    """Joints named by the FAULT reports of status bit ``name`` the client received."""
    return [f["joint"] for f in robot.faults if f["code"] == CODE[name]]


def stuck_run(firmware, joint, t_stick, trot=True, seed=0, step_rad=0.0):
    """Stick ``joint``'s encoder at ``t_stick`` s (trotting, or holding a stand; with
    ``step_rad`` the host moves that joint's target 50 ms later and the time counts from
    then). Returns (ms to ENCODER_STUCK, 1000 if none, mode 10 ms later, status,
    ENCODER_STUCK joints, TURN_COUNT_LOST joints)."""
    emu = Emulator(firmware=firmware, link="queue", initial="lying", seed=seed)
    with lockstep_client(emu) as robot:
        ctl = trot_controller() if trot else StandController(stand_s=1.0)
        ctl.run(robot, t_stick - emu.sim_time_s)
        assert emu.status & schema.STATUS_ARMED
        target = list(ctl.q_target) if step_rad else None
        emu.faults.stick_encoder(joint)
        if step_rad:
            ctl.run(robot, 0.05)
            target[joint] += step_rad
            ctl.q_target = target
        t0 = emu.ticks
        ctl.run(robot, 1.0, lambda r, script: bool(emu.status & schema.STATUS_ENCODER_STUCK))
        latency_ms = emu.ticks - t0
        ctl.run(robot, 0.01)
        robot.telemetry()
        return (latency_ms, emu.mode_name, emu.status, fault_joints(robot, "ENCODER_STUCK"),
                fault_joints(robot, "TURN_COUNT_LOST"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--firmware", default="cpython", choices=("cpython", "micropython"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    rows = []
    for joint, t in TROT_CASES:
        ms, mode, _, stuck, _ = stuck_run(a.firmware, joint, t, seed=a.seed)
        rows.append({"case": "trot 0.5 m/s", "joint": joint, "fault_s": t, "ms": ms,
                     "mode": mode, "stuck": stuck})
    ms, mode, _, stuck, _ = stuck_run(a.firmware, 7, 1.5, trot=False, seed=a.seed,
                                      step_rad=0.4)
    rows.append({"case": "hold, +0.4 rad step", "joint": 7, "fault_s": 1.5, "ms": ms,
                 "mode": mode, "stuck": stuck})
    print("stuck encoder, %s firmware, seed %d, band %d mA + 0.556 |i|, confirm %d ms "
          "(%s, Python %s)" % (a.firmware, a.seed, c610.STUCK_BAND0_MA,
                               c610.STUCK_CONFIRM_US // 1000, platform.processor() or
                               platform.machine(), platform.python_version()))
    print("| case | joint | fault at | ENCODER_STUCK after | mode |")
    print("| --- | --- | --- | --- | --- |")
    for r in rows:
        print("| %s | %d | %.1f s | %s | %s |" % (
            r["case"], r["joint"], r["fault_s"],
            "%d ms" % r["ms"] if r["stuck"] else "not within 1 s", r["mode"]))
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"firmware": a.firmware, "seed": a.seed, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
