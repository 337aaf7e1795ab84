"""The emulator's kernels (sim_hil.kernels): the loader's contract, and each C kernel pinned
to its Python reference (frame lengths, the M2006 bank step) or, for the idle-bus
millisecond, to the plant's general path, on random and edge inputs; their buffer checks.
Whole scenarios: tests/test_sim_traces.py."""
import array
import math
import os
import random
import shutil
import struct
import subprocess
import sys
import sysconfig

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_hil import canbus, kernels, m2006
from sim_hil.errors import SimError
from sim_hil.plant import Plant

from _can_reference import reference_length

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
C = kernels.native
PY = kernels.reference
needs_c = pytest.mark.skipif(C is None, reason="C kernels not built: %s" % kernels.NATIVE_ERROR)


# ---- loader ---------------------------------------------------------------------------

def test_backend_names_and_selection():
    assert kernels.BACKEND in ("c", "python")
    assert kernels.active("python") is kernels.reference
    with pytest.raises(SimError, match="backend must be"):
        kernels.active("fortran")
    if C is None:
        with pytest.raises(SimError, match="not available"):
            kernels.active("c")
    else:
        assert kernels.active("c").name == "c"


def _probe(env):
    code = "from sim_hil import kernels; print(kernels.BACKEND)"
    e = dict(os.environ)
    e.update(env)
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=e, check=True,
                          capture_output=True, text=True).stdout.strip()


def test_env_var_selects_the_python_references():
    assert _probe({"PUPPER_SIM_KERNELS": "0"}) == "python"
    assert _probe({"PUPPER_SIM_KERNELS": "1"}) == ("c" if C is not None else "python")


def test_extension_built_when_required():
    """With PUPPER_REQUIRE_KERNELS=1 and a C compiler on PATH, the extension must be there."""
    if os.environ.get("PUPPER_REQUIRE_KERNELS") != "1":
        pytest.skip("PUPPER_REQUIRE_KERNELS is not 1")
    cc = (os.environ.get("CC") or sysconfig.get_config_var("CC") or "cc").split()[0]
    if shutil.which(cc) is None:
        pytest.skip("no C compiler (%s) on PATH" % cc)
    assert C is not None, "sim_hil._kernels missing although %s is on PATH: %s" % (
        cc, kernels.NATIVE_ERROR)


# ---- frame_bits ---------------------------------------------------------------------

@given(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8))
def test_frame_bits_equals_the_bit_by_bit_reference(can_id, data):
    want = reference_length(can_id, data)
    assert PY.frame_bits(can_id, data) == want
    if C is not None:
        assert C.frame_bits(can_id, data) == want


@pytest.mark.parametrize("ns", [PY, C], ids=["python", "c"])
def test_frame_bits_refuses_bad_frames(ns):
    if ns is None:
        pytest.skip("C kernels not built")
    with pytest.raises(ValueError, match="can_id"):
        ns.frame_bits(0x800, b"")
    with pytest.raises(ValueError, match="can_id"):
        ns.frame_bits(-1, b"")
    with pytest.raises(ValueError, match="at most 8 bytes"):
        ns.frame_bits(1, bytes(9))


# ---- bank_advance -------------------------------------------------------------------

def _random_bank(rnd, n):
    """A bank in a random state: set-points, currents, new set-points (some none), segment
    results (some), disabled motors, speeds around the back-EMF limit."""
    bank = m2006.M2006Bank(n)
    for k in range(n):
        bank.set_state(k, rnd.uniform(-12, 12), rnd.uniform(-10, 10))
        if rnd.random() < 0.6:
            bank.set_command(k, rnd.uniform(-10, 10), rnd.choice((0.0, 1e-3, rnd.random() * 1e-3)))
        if rnd.random() < 0.2:
            bank.set_command(k, rnd.uniform(-10, 10), rnd.random() * 1e-3)
        if rnd.random() < 0.1:
            bank.set_enabled(k, False)
    speeds = array.array("d", [rnd.choice((0.0, 1e-3, -1e-3, rnd.uniform(-70, 70)))
                               for _ in range(n)])
    signs = array.array("d", [rnd.choice((1.0, -1.0)) for _ in range(n)])
    return bank, speeds, signs


@needs_c
def test_bank_advance_equals_the_reference_bit_for_bit():
    rnd = random.Random(3)
    for trial in range(300):
        n = rnd.randint(1, 12)
        results = []
        for ns in (PY, C):
            r = random.Random(trial)
            bank, speeds, signs = _random_bank(r, n)
            bank._kernel = ns.bank_advance
            for _ in range(3):
                bank.advance(speeds, signs)
                bank.set_command(0, r.uniform(-10, 10), r.random() * 1e-3)
            results.append((bank.state.tobytes(), bank.outputs.tobytes()))
        assert results[0] == results[1], trial


@pytest.mark.parametrize("ns", [PY, C], ids=["python", "c"])
def test_bank_advance_golden_step(ns):
    """One step of a lag from rest to a new set-point 0.25 ms into the step, against the
    closed-form solution computed here."""
    if ns is None:
        pytest.skip("C kernels not built")
    bank = m2006.M2006Bank(1)
    bank._kernel = ns.bank_advance
    bank.set_command(0, 4.0, 0.25e-3)
    bank.advance([0.0])
    tau, h, td = m2006.CURRENT_LOOP_TAU_S, 1e-3, 0.25e-3
    i_end = 4.0 * (1.0 - math.exp(-(h - td) / tau))
    mean = 4.0 * ((h - td) - tau * (1.0 - math.exp(-(h - td) / tau))) / h
    assert bank.current_a[0] == pytest.approx(i_end, rel=1e-12)
    assert bank.mean_current_a[0] == pytest.approx(mean, rel=1e-12)
    assert bank.drive_torque_nm[0] == pytest.approx(36 * 0.0069 * mean, rel=1e-12)
    assert bank.setpoint_a[0] == 4.0 and math.isnan(bank._u1[0])


@needs_c
def test_bank_advance_refuses_wrong_buffers():
    bank = m2006.M2006Bank(2)
    with pytest.raises(TypeError, match="bank_advance state: need a buffer of float64"):
        C.bank_advance(bank.params, array.array("f", [0.0]) * 12, bank.outputs, bank.enabled,
                       bank._ones, bank._ones)
    with pytest.raises(ValueError, match="bank_advance outputs: need at least 10 values"):
        C.bank_advance(bank.params, bank.state, kernels.doubles(9), bank.enabled, bank._ones,
                       bank._ones)
    with pytest.raises(BufferError, match="not writable"):
        C.bank_advance(bank.params, bytes(96), bank.outputs, bank.enabled, bank._ones,
                       bank._ones)


# ---- bus_millisecond ----------------------------------------------------------------

def _counting_plant(seed=2, **kw):
    """A plant whose kernel calls are recorded: (applied?) per call."""
    p = Plant(initial="standing", seed=seed, **kw)
    calls = []
    kernel = p._bus_millisecond

    def counted(*args):
        res = kernel(*args)
        calls.append(res is not None)
        return res
    p._bus_millisecond = counted
    return p, calls


def _send_commands(p, values=(300, -200, 100, 0)):
    cmd = struct.pack(">hhhh", *values)
    for bus in p.firmware_buses:
        bus.send(0x200, cmd)
        bus.send(0x1FF, cmd)
        while bus.recv() is not None:
            pass


@needs_c
def test_the_kernel_applies_on_idle_clean_buses_and_declines_otherwise():
    prev = kernels.set_backend("c")
    try:
        p, calls = _counting_plant()
        for _ in range(20):
            _send_commands(p)
            p.step()
        assert calls == [True] * 40
        del calls[:]
        # A frame ID above the feedback IDs, or two set-points for one motor in a step:
        # the kernel declines (the general path runs), changing nothing.
        for bus in p.firmware_buses:
            bus.send(0x300, bytes(8))
        p.step()
        assert calls == [False, False]
        del calls[:]
        _send_commands(p)
        _send_commands(p)
        p.step()
        assert calls == [False, False]
        # (more than a millisecond of frames: the rest waits, the buses are busy)
        assert all(t.pending_count() for t in p._timing)
        for _ in range(100):           # the backlog drains by the bus's idle 4 % per ms
            _send_commands(p)
            p.step()
            if calls[-2:] == [True, True]:
                break
        assert calls[-2:] == [True, True]
        del calls[:]
        # A dropping bus and a faulted controller's bus take the general path uncalled.
        p.faults.set_can_drop_rate(0.5, bus=0)
        _send_commands(p)
        p.step()
        assert calls == [False, True]
        del calls[:]
        p.faults.clear()
        p.faults.stick_encoder(8)       # a joint on bus 1
        _send_commands(p)
        p.step()
        assert calls == [True]
        p.close()
    finally:
        kernels.set_backend(prev)


@needs_c
@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sampled_from((0x200, 0x1FF, 0x100, 0x1FE, 0x250, 0x7FF)),
                          st.binary(min_size=0, max_size=8)), max_size=10),
       st.integers(0, 3))
def test_the_kernel_equals_the_general_path_on_random_traffic(frames, seed):
    """Random command traffic (known and unknown IDs, odd lengths, overloads): with the
    kernel or with the general path alone, the same frames reach the firmware, the same
    set-points the bank, the same bus statistics."""
    outcomes = []
    for ns in (C, PY):
        prev = kernels.set_backend(ns.name)
        try:
            p = Plant(initial="standing", seed=seed)
        finally:
            kernels.set_backend(prev)
        try:
            got = []
            for ms in range(3):
                for bus in p.firmware_buses:
                    for can_id, data in frames[ms::3]:
                        bus.send(can_id, data)
                p.step()
                rx = [list(bus.rx) for bus in p.firmware_buses]
                for bus in p.firmware_buses:
                    bus.rx.clear()
                got.append((rx, p._bank.state.tobytes(), p._registers.tobytes(),
                            [t.clock.tobytes() for t in p._timing], p.unknown_frames,
                            [t.pending_count() for t in p._timing]))
            outcomes.append(got)
        finally:
            p.close()
    assert outcomes[0] == outcomes[1]


@needs_c
def test_the_kernel_refuses_wrong_buffers():
    p = Plant(initial="standing", seed=0)
    try:
        tb = p._timing[0]
        args = [0, 1000, [], tb.clock, p._layouts[0], p._motors, p._robot.q, p._robot.dq,
                p._registers, p._bank.state]
        bad = list(args)
        bad[4] = array.array("i", [0])
        with pytest.raises(TypeError, match="bus_millisecond layout: need a buffer of int64"):
            C.bus_millisecond(*bad)
        bad = list(args)
        bad[3] = kernels.doubles(3)
        with pytest.raises(ValueError, match="bus_millisecond clock: need at least"):
            C.bus_millisecond(*bad)
        with pytest.raises(TypeError, match="takes 10 arguments"):
            C.bus_millisecond(*args[:9])
        assert C.bus_millisecond(*args) is not None      # the good call applies
    finally:
        p.close()


def test_controller_registers_back_the_c610_attributes():
    p = Plant(initial="standing", seed=0)
    try:
        _send_commands(p, (1234, -20000, 0, 7))
        p.step()
        c = p._c610_by_joint[1]            # ESC 2: slot 1 of 0x200 on bus 0
        assert c.setpoint_ma == -10000 and c.commands == 1
        assert 0 <= c._last_count < 8192
        assert canbus.CanBusTiming().idle()
    finally:
        p.close()
