"""Lockstep traces of whole emulator scenarios, tick by tick: every CAN frame the firmware
sent and received, what the host (``host_sdk.Pupper`` on the lockstep transport) sent and
decoded, qpos/qvel, the M2006 bank, the C610s' state and
the bus statistics. The same seed gives the same trace; the C kernels (sim_hil._kernels)
give the trace of the general Python path they stand in for.

The scenario runner also works on another tree of the emulator, to compare two versions:

    cd OTHER_TREE && python3 /path/to/tests/test_sim_traces.py --dump /tmp/x.pkl
    python3 tests/test_sim_traces.py --compare /tmp/x.pkl /tmp/y.pkl
"""
import hashlib
import math
import os
import pickle
import random
import struct
import sys

import pytest

SCENARIOS = ("stand_direct", "stand_virtual", "random_pd", "torque_saturating", "can_drop",
             "stuck_and_stopped", "dyno", "arbitration")


def _f64(xs):
    return struct.pack("<%dd" % len(xs), *[float(x) for x in xs])


class _Recorder:
    """Hooks a plant and digests everything per tick; ``watch(robot)`` adds what a
    ``host_sdk.Pupper`` sent and decoded (through the client's hooks, host times left out)."""

    def __init__(self, plant):
        self.plant = plant
        self.items = []
        self.digests = []
        transport = plant._transport
        ports = getattr(transport, "firmware_buses", None)
        if getattr(transport, "kind", None) == "direct":
            # The frames the firmware queued before each step and the firmware's rx queues
            # after it (what was delivered, in order, plus what the firmware left unread),
            # observed at the ports.
            step = plant.step

            def stepped():
                self.items.append(("tx", [[(i, bytes(d)) for i, d in p.tx] for p in ports]))
                step()
                self.items.append(("rx", [[(i, bytes(d)) for i, d in p.rx] for p in ports],
                                   [(p.rx_overflow, p.tx_rejected) for p in ports]))
            plant.step = stepped
        else:
            self._hook_calls(plant)
        self.host = []

    def watch(self, robot):
        """Record every frame ``robot`` sends, every TELEMETRY it decodes and its events."""
        def command(name, seq, fields, wall_ns):
            self.host.append(("cmd", name, seq, repr(sorted(fields.items()))))

        def telemetry(t):
            self.host.append(("tele", t.seq, t.tick, t.timestamp_us, int(t.mode), t.status,
                         t.last_cmd_seq, _f64(t.q), _f64(t.dq), _f64(t.current), _f64(t.tau),
                         _f64(t.quat), _f64(t.gyro), _f64(t.accel),
                         repr(sorted(t.link.items())),
                         t.tick_us_max, repr(t.feedback), t.dropped, t.nonfinite))

        def event(ev):
            self.host.append(("event", repr(sorted((k, v) for k, v in ev.items()
                                              if k != "rx_wall_ns"))))
        robot.on_command(command)
        robot.on_telemetry(telemetry)
        robot.on_event(event)

    def _hook_calls(self, plant):
        """Record the frames at the plant's take_sent/deliver_many calls (python-can)."""
        transport = plant._transport
        take = transport.take_sent

        def take_sent(bus):
            out = take(bus)
            self.items.append(("sent", bus, [(i, bytes(d)) for i, d in out]))
            return out
        transport.take_sent = take_sent
        deliver_many = plant._deliver_many

        def deliver(bus, frames):
            self.items.append(("fw", bus, [(i, bytes(d)) for i, d in frames]))
            return deliver_many(bus, frames)
        plant._deliver_many = deliver

    def tick(self):
        p = self.plant
        bank = p._bank
        phys = p.physics
        rec = [self.items, self.host, _f64(phys.data.qpos), _f64(phys.data.qvel),
               _f64(phys.data.ctrl)]
        for name in ("current_a", "setpoint_a", "mean_current_a", "drive_torque_nm",
                     "friction_level_nm", "power_w", "_td"):
            rec.append(_f64(getattr(bank, name)))
        rec.append(repr([None if (x is None or x != x) else x for x in bank._u1]))
        rec.append(repr([(c.setpoint_ma, c.commands, c._last_count, c._stuck_count)
                         for c in p._c610s]))
        rec.append(repr([{k: float(v) for k, v in st.items()} for st in p.can_stats()]))
        rec.append(repr((p.unknown_frames, p.imu.sample, p.imu.samples, p.time_us)))
        self.digests.append(hashlib.sha256(repr(rec).encode()).digest())
        self.items = []
        self.host = []


def _emulator(can="direct", initial="lying", seed=3):
    from sim_hil.runner import Emulator
    return Emulator(scene="flat", seed=seed, can=can, firmware="cpython", link="queue",
                    initial=initial)


def _run_emulator(emu, ticks, script, events=None):
    """Run ``script`` (a ``StandController``) on a lockstep ``host_sdk.Pupper`` over ``emu``
    until the emulator has run ``ticks`` ticks, the handshake included; ``events`` maps a
    tick to ``action(emu)``, done once the emulator reaches that tick. One digest per tick."""
    from sim_hil.sdk_port import lockstep_client
    rec = _Recorder(emu.plant)
    step = emu.step

    def stepped():
        step()
        rec.tick()
    emu.step = stepped          # every tick the client's reads and sleeps run
    pending = sorted((events or {}).items())

    def on_tick(robot, script):
        while pending and emu.ticks >= pending[0][0]:
            pending.pop(0)[1](emu)
        return None
    robot = lockstep_client(emu)
    try:
        rec.watch(robot)
        script.run(robot, (ticks - emu.ticks) * 1e-3, on_tick)
        assert script.phase != "failed", script.log
    finally:
        robot.close()
    return rec.digests


def _stand(after=None, stand_s=0.4):
    from sim_hil.scripts import StandController
    return StandController(stand_s=stand_s, hold_s=0.0 if after is not None else None,
                           after=after)


def _stand_direct(n):
    return _run_emulator(_emulator(), n(900), _stand())


def _stand_virtual(n):
    return _run_emulator(_emulator(can="virtual"), n(500), _stand())


def _random_pd(n):
    from host_sdk.commands import JointPDCommand
    rnd = random.Random(11)

    def after(robot, script):
        if script.ticks % 10 == 0:
            q = [v + rnd.uniform(-0.6, 0.6) for v in script.q_target]
            robot.send(JointPDCommand(q_ref=q, kp=[rnd.uniform(2.0, 14.0) for _ in q], kd=0.4))
    return _run_emulator(_emulator(initial="standing"), n(700), _stand(after, 0.05))


def _torque_saturating(n):
    from host_sdk.commands import TorqueCommand

    def after(robot, script):
        if script.ticks % 5 == 0:
            s = 1.0 if (script.ticks // 60) % 2 else -1.0
            robot.send(TorqueCommand(tau=[s * (3.0 if j % 3 else -2.5) for j in range(12)]))
    return _run_emulator(_emulator(initial="standing"), n(600), _stand(after, 0.05))


def _can_drop(n):
    def drop(emu):
        emu.plant.faults.set_can_drop_rate(0.08)

    def half(emu):
        emu.plant.faults.set_can_drop_rate(0.3, bus=1)
    return _run_emulator(_emulator(initial="standing"), n(800), _stand(stand_s=0.1),
                         {n(250): drop, n(500): half})


def _stuck_and_stopped(n):
    def stick(emu):
        emu.plant.faults.stick_encoder(7)

    def stop(emu):
        emu.plant.faults.stop_feedback(4)

    def clear(emu):
        emu.plant.faults.clear()
    return _run_emulator(_emulator(initial="standing"), n(800), _stand(stand_s=0.1),
                         {n(250): stick, n(350): stop, n(600): clear})


def _dyno(n):
    from sim_hil.plant import Plant
    p = Plant(scene="dyno", seed=5)
    rec = _Recorder(p)
    bus = p.firmware_buses[0]
    try:
        for k in range(n(800)):
            if k == n(200):
                p.set_load_speed(50.0)          # above ~43 rad/s the back-EMF binds
            elif k == n(350):
                p.set_load_speed(-3.0)
            elif k == n(500):
                p.set_load_torque(-0.4)
            ma = int(6000 * math.sin(k * 0.02)) if k % 3 else 12000
            bus.send(0x200, struct.pack(">hhhh", ma, 0, 0, 0))
            if k % 7 == 0:
                bus.send(0x1FF, struct.pack(">hhhh", 100, 0, 0, 0))
            while bus.recv() is not None:
                pass
            p.step()
            rec.tick()
    finally:
        p.close()
    return rec.digests


def _arbitration(n):
    """Overloaded buses, frames above the feedback IDs, odd lengths, bursts: the general
    arbitration path, pending and late frames."""
    from sim_hil.plant import Plant
    p = Plant(seed=9, initial="standing")
    rec = _Recorder(p)
    rnd = random.Random(5)
    try:
        for k in range(n(600)):
            for b, bus in enumerate(p.firmware_buses):
                m = k % 40
                for fid in (0x200, 0x1FF):
                    vals = [rnd.randrange(-12000, 12000) for _ in range(4)]
                    bus.send(fid, struct.pack(">hhhh", *vals))
                if 10 <= m < 16:
                    for _ in range(rnd.randrange(1, 6)):
                        bus.send(rnd.choice((0x100, 0x300, 0x7FF, 0x200)),
                                 bytes(rnd.randrange(256) for _ in range(rnd.randrange(9))))
                if m == 20:
                    bus.send(0x1FF, bytes(4))
                if m < 30:
                    while bus.recv() is not None:
                        pass
            p.step()
            rec.tick()
    finally:
        p.close()
    return rec.digests


_SCENARIOS = {"stand_direct": _stand_direct, "stand_virtual": _stand_virtual,
              "random_pd": _random_pd, "torque_saturating": _torque_saturating,
              "can_drop": _can_drop, "stuck_and_stopped": _stuck_and_stopped, "dyno": _dyno,
              "arbitration": _arbitration}


def scenario(name, scale=1.0):
    """Per-tick digests of scenario ``name`` (``scale`` shortens or lengthens it)."""
    if name not in _SCENARIOS:
        raise ValueError("unknown scenario %r" % (name,))
    return _SCENARIOS[name](lambda ticks: max(1, int(ticks * scale)))


def first_difference(a, b):
    """Index of the first differing tick (or length difference), None if equal."""
    for i, (x, y) in enumerate(zip(a, b)):
        if x != y:
            return i
    return None if len(a) == len(b) else min(len(a), len(b))


# ---- tests --------------------------------------------------------------------------------

def _need_native():
    from sim_hil import kernels
    if kernels.native is None:
        pytest.skip("C kernels not built: %s" % kernels.NATIVE_ERROR)
    return kernels


@pytest.mark.parametrize("name", SCENARIOS)
def test_c_kernels_give_the_general_paths_trace(name):
    kernels = _need_native()
    prev = kernels.BACKEND
    try:
        kernels.set_backend("python")
        ref = scenario(name, 0.5)
        kernels.set_backend("c")
        fast = scenario(name, 0.5)
    finally:
        kernels.set_backend(prev)
    assert len(ref) > 100
    assert first_difference(ref, fast) is None, "%s: traces differ from tick %s" % (
        name, first_difference(ref, fast))


@pytest.mark.parametrize("name", ["random_pd", "can_drop", "stuck_and_stopped"])
def test_the_same_seed_gives_the_same_trace(name):
    assert first_difference(scenario(name, 0.3), scenario(name, 0.3)) is None


def test_a_changed_trace_is_detected():
    """The recorder sees a one-ulp change of one motor current (and from that tick on)."""
    from sim_hil.plant import Plant
    digests = []
    for bump in (False, True):
        p = Plant(initial="standing", seed=1)
        rec = _Recorder(p)
        for k in range(20):
            if bump and k == 10:
                p._bank.current_a[3] = math.nextafter(p._bank.current_a[3], 1.0)
            p.step()
            rec.tick()
        p.close()
        digests.append(rec.digests)
    assert first_difference(*digests) == 10


def main(argv):
    if argv[:1] == ["--dump"]:
        sys.path.insert(0, os.getcwd())
        out = {name: scenario(name) for name in SCENARIOS}
        with open(argv[1], "wb") as f:
            pickle.dump(out, f)
        print("%s: %s" % (argv[1], ", ".join("%s %d ticks" % (k, len(v))
                                              for k, v in out.items())))
        return 0
    if argv[:1] == ["--compare"]:
        with open(argv[1], "rb") as f:
            a = pickle.load(f)
        with open(argv[2], "rb") as f:
            b = pickle.load(f)
        bad = 0
        for name in SCENARIOS:
            d = first_difference(a[name], b[name])
            print("%-18s %s" % (name, "identical (%d ticks)" % len(a[name]) if d is None
                                else "DIFFERS from tick %d" % d))
            bad += d is not None
        return 1 if bad else 0
    print(__doc__)
    return 2


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
