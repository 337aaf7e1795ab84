"""CPython reuses the work of a tick whose inputs did not change: repeated feedback frames are
not decoded again (``MotorArray``) and the control step (law, position limits, torque ->
current, command frames) keeps its outputs when mode, command, config, bad-joint mask, q,
dq and current limits are all as on the previous tick (``Core``). A robot holding still
hits both most ticks. The reference is the same core computing everything (what
MicroPython runs): the equivalence harness's scripted scenarios, made still - each motor
repeats its last frame (the same bytes, or an equal copy) most ticks and the host sends a
command now and then - must give byte-identical output streams, with every fault, mode
change, config change and e-stop of the script happening in between."""
import os
import struct
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "portable"))
import _fw_equiv  # noqa: E402

sys.path.pop(0)

from firmware_py import actuator, c610  # noqa: E402
from firmware_py.core import Core  # noqa: E402


class _StillMotors(_fw_equiv._Motors):
    """Each motor repeats its last frame (same object or an equal copy) most ticks."""

    def __init__(self, rng, zero_offset, q0):
        super().__init__(rng, zero_offset, q0)
        self.data = [None] * 12

    def frames(self, bus, out):
        rng = self.rng
        for k in range(6):
            j = 6 * bus + k
            if self.silent[j]:
                self.silent[j] -= 1
                continue
            if rng.chance(0.0005):
                self.silent[j] = 5 + rng.below(30)
            d = self.data[j]
            if d is None or rng.chance(0.02):
                step = rng.below(41) - 20
                if rng.chance(0.05):
                    step = rng.below(8192) - 4096
                self.count[j] += step
                rpm = 0 if rng.chance(0.5) else rng.below(41) - 20
                ma = 9500 if rng.chance(0.01) else rng.below(6001) - 3000
                d = struct.pack(">Hhhh", self.count[j] % 8192, rpm, ma, 0)
                self.data[j] = d
            elif rng.chance(0.3):
                d = bytes(bytearray(d))             # equal content, a new object
            out.append((0x201 + k, d))
        if rng.chance(0.002):
            out.append((0x201 + rng.below(6), b"\x01\x02\x03"))    # too short


def _quiet_host(orig):
    def host_bytes(rng, h, cfg, stance_r, tick, sfty):
        if tick > 20 and rng.chance(0.85):
            return None
        return orig(rng, h, cfg, stance_r, tick, sfty)
    return host_bytes


def _reference_core(*args, **kwargs):
    core = Core(*args, **kwargs)
    core._memo = False
    m = core.motors
    cls = c610.MotorArray
    m.drain = lambda bus, dev, limit: cls._drain_index(m, bus, dev, limit)
    m.apply_frames = lambda bus, frames: cls._apply_frames_index(m, bus, frames)
    return core


def _stream(seed, ticks, reference, recv_many):
    out = []
    calls = [0]
    orig = actuator.all_currents

    def counting(*a):
        calls[0] += 1
        return orig(*a)
    saved = (_fw_equiv._Motors, _fw_equiv._host_bytes, _fw_equiv.Core)
    _fw_equiv._Motors = _StillMotors
    _fw_equiv._host_bytes = _quiet_host(saved[1])
    _fw_equiv.Core = _reference_core if reference else Core
    actuator.all_currents = counting
    try:
        core = _fw_equiv.run(seed, ticks, out.append, recv_many)
    finally:
        _fw_equiv._Motors, _fw_equiv._host_bytes, _fw_equiv.Core = saved
        actuator.all_currents = orig
    return out, core, calls[0]


@pytest.mark.parametrize("seed,recv_many", [(1, False), (2, True), (3, True)])
def test_reused_tick_work_gives_the_outputs_of_computing_it(seed, recv_many):
    ticks = 3000
    want, ref, n_ref = _stream(seed, ticks, True, recv_many)
    got, core, n = _stream(seed, ticks, False, recv_many)
    assert len(got) == len(want)
    for k in range(len(want)):
        assert got[k] == want[k], k
    # the scenario did reach the reuse, and still left the core in every state it had
    assert n_ref > 1000 and n < 0.7 * n_ref, (n, n_ref)
    assert core.errors == ref.errors and core.status == ref.status
    assert core.safety.joint_masks == ref.safety.joint_masks


def test_memo_is_on_under_cpython_only_with_struct():
    assert c610._S_FB is not None
    assert Core([], None)._memo is True
    core = _reference_core([_fw_equiv.ScriptBus(0, None), _fw_equiv.ScriptBus(1, None)],
                           _fw_equiv.ScriptHost(None))
    assert core._memo is False


def _still_pair_run(perturb, ticks=60, torque=None):
    """Two cores (reuse on / off) on the same constant feedback, DAMPING after ARM (or
    TORQUE ``torque`` Nm, commanded every 10 ticks); the ``perturb(core, t)`` hook changes
    an input of the control step at some ticks."""
    from protocol import schema, wire
    outs = []
    calls = [0]
    orig = actuator.all_currents

    def counting(*a):
        calls[0] += 1
        return orig(*a)
    frames = [[(0x201 + k, c610.pack_feedback(1000 + 300 * k + 2000 * b, 40 - 9 * k, 100))
               for k in range(6)] for b in range(2)]
    for reference in (True, False):
        sent = []
        buses = [_fw_equiv.ScriptBusMany(0, sent.append), _fw_equiv.ScriptBus(1, sent.append)]
        host = _fw_equiv.ScriptHost(sent.append)
        core = (_reference_core if reference else Core)(buses, host)
        n0 = calls[0]
        actuator.all_currents = counting
        try:
            for t in range(ticks):
                for b in range(2):
                    buses[b].rx = list(frames[b])
                    buses[b].k = 0
                if t == 1:
                    host.pending = wire.encode("HELLO", 1, proto_major=schema.PROTOCOL_MAJOR,
                                               proto_minor=schema.PROTOCOL_MINOR, session_id=3,
                                               schema_hash=schema.schema_hash())
                elif t == 2:
                    host.pending = wire.encode("ARM", 2)
                elif torque is not None and t % 10 == 3:
                    host.pending = wire.encode("TORQUE_COMMAND", t, tau=[torque] * 12)
                perturb(core, t)
                core.tick(1000 * t)
                sent.append(struct.pack("<12d12d4d", *(core.tau + core.current_cmd
                                                       + core._scale)))
        finally:
            actuator.all_currents = orig
        outs.append((sent, calls[0] - n0, core))
    (want, n_ref, ref), (got, n, core) = outs
    assert got == want
    assert ref.mode == core.mode == (1 if torque is None else 2) and n < n_ref, (
        ref.mode, n, n_ref)
    return ref, core


def _with_config(core, **fields):
    cfg = core.config.copy()
    for k in fields:
        setattr(cfg, k, fields[k])
    core.apply_config(cfg)


def test_a_config_change_is_seen_by_the_next_tick():
    def perturb(core, t):
        if t == 20:
            _with_config(core, damping_kd=0.9 * core.config.damping_kd)
        if t == 30:
            _with_config(core, current_limit_a=0.1)
    _still_pair_run(perturb, 45)


def test_derating_and_zero_offsets_are_seen_by_the_next_tick():
    def perturb(core, t):
        if t == 25:                            # (sampled on tick 31, no command then)
            core.safety.i2t[4] = 50.0          # thermal derating of motor 4 (i_lim changes)
        if t == 40:
            _with_config(core, zero_offset=[0.01 * j for j in range(12)])
    ref, core = _still_pair_run(perturb, 60, torque=1.5)
    assert core.safety.derated == 1 << 4 and core.status & 512      # LEG_SATURATED
