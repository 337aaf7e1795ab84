"""The plant's asynchronous step (Plant.set_async; Emulator.run_for): MuJoCo's mj_step on the
physics worker thread, joined by every reader. Results must equal the synchronous step bit
for bit, every reader must see the finished step, and nothing may be left running."""
import hashlib
import os
import struct
import subprocess
import sys

import pytest

from host_sdk import Pupper
from sim_hil import accel
from sim_hil.plant import Plant
from sim_hil.runner import Emulator
from sim_hil.scripts import StandController
from sim_hil.sdk_port import LOCKSTEP_PORT, LockstepTransport

needs_async = pytest.mark.skipif(
    accel.async_step_address() is None,
    reason="no asynchronous step here: %s" % accel.ASYNC_ERROR)


@pytest.fixture(autouse=True)
def fresh_worker_window():
    """Each test starts without a contention backoff left by another (see PW_STEALS)."""
    if accel.native is not None:
        accel.native_module().async_reset()
    yield


def _plant_digest(p):
    d = p.physics.data
    h = hashlib.sha256()
    for a in (d.qpos, d.qvel, d.qacc, d.sensordata, d.ctrl):
        h.update(a.tobytes())
    h.update(repr(p.imu.sample).encode())
    h.update(repr(p._bank.current_a).encode())
    return h.hexdigest()


class _Torques:
    """A scripted firmware stand-in: constant-pattern currents on both buses."""

    def __init__(self, plant):
        self.buses = plant.firmware_buses

    def tick(self, k):
        for b, bus in enumerate(self.buses):
            while bus.recv() is not None:
                pass
            ma = [((k * 37 + 500 * j + 900 * b) % 4000) - 2000 for j in range(6)]
            bus.send(0x200, struct.pack(">hhhh", *ma[:4]))
            bus.send(0x1FF, struct.pack(">hhhh", ma[4], ma[5], 0, 0))


def _run_plant(async_on, ticks=400, read_every=0):
    p = Plant(initial="standing", seed=3)
    try:
        if async_on:
            assert p.set_async(True) is False
        fw = _Torques(p)
        seen = []
        for k in range(ticks):
            fw.tick(k)
            p.step()
            if read_every and k % read_every == 0:
                seen.append(p.state().q.tobytes())       # a reader in between
        p.set_async(False)
        return _plant_digest(p), seen, p.steps
    finally:
        p.close()


@needs_async
def test_the_asynchronous_step_equals_the_synchronous_one():
    ref = _run_plant(False, read_every=7)
    got = _run_plant(True, read_every=7)
    assert got == ref
    assert _run_plant(True)[0] == ref[0]


@needs_async
def test_each_reader_waits_for_the_step_in_flight():
    ref = Plant(initial="standing", seed=5)
    p = Plant(initial="standing", seed=5)
    try:
        p.set_async(True)
        fw_r, fw_p = _Torques(ref), _Torques(p)
        readers = [
            lambda q: q.physics.data.qpos.tobytes(),
            lambda q: q.physics.q.tobytes(),
            lambda q: q._robot.dq.tobytes(),
            lambda q: q._robot.base_pos().tobytes(),
            lambda q: repr(q.imu.sample),
            lambda q: q.state().base_lin_vel.tobytes(),
            lambda q: repr(q._robot.imu_sample_list()),
        ]
        for k in range(60):
            fw_r.tick(k)
            fw_p.tick(k)
            ref.step()
            p.step()
            read = readers[k % len(readers)]
            assert read(p) == read(ref), k
            assert not p._ds.pending                     # the reader joined it
        # the firmware's IMU read joins too, and sees the new sample
        fw_p.tick(60)
        fw_r.tick(60)
        p.step()
        ref.step()
        buf_p, buf_r = [0.0] * 6, [0.0] * 6
        p._imu.read(buf_p)
        ref._imu.read(buf_r)
        assert buf_p == buf_r and not p._ds.pending
    finally:
        ref.close()
        p.close()


@needs_async
def test_a_step_is_left_in_flight_and_close_joins_it():
    p = Plant(initial="standing", seed=1)
    p.set_async(True)
    fw = _Torques(p)
    pending = []
    for k in range(200):
        fw.tick(k)
        p.step()
        pending.append(p._ds.pending)
    # the step returns before MuJoCo is done at least sometimes (the worker takes it)
    assert any(pending)
    p.close()
    assert not p._ds.pending


@needs_async
def test_set_async_off_joins_and_reports_the_previous_setting():
    p = Plant(initial="standing", seed=1)
    try:
        assert p.set_async(True) is False
        p.step()
        assert p.set_async(False) is True
        assert not p._ds.pending
        assert p.set_async(False) is False
    finally:
        p.close()


def test_no_asynchronous_step_without_the_c_kernels_or_on_the_dyno():
    prev = accel.set_backend("python")
    try:
        p = Plant(initial="standing", seed=1)
        assert p.set_async(True) is False and p._ds is None
        p.step()
        p.close()
    finally:
        accel.set_backend(prev)
    d = Plant(scene="dyno")
    assert d.set_async(True) is False
    d.step()
    d.close()


@needs_async
def test_the_env_var_turns_it_off():
    code = ("from sim_hil import accel; print(accel.async_step_address(), accel.ASYNC_ERROR)")
    env = dict(os.environ, PUPPER_SIM_ASYNC="0")
    env.pop("PUPPER_SIM_ACCEL", None)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, check=True).stdout.strip()
    assert out == "None PUPPER_SIM_ASYNC=0"


def _emu_digest(async_on, controller, seconds=1.5, silent_s=0.3):
    """A stand-up through the SDK client (lockstep), then ``silent_s`` of ``run_for`` with
    ``controller`` and the host silent (the watchdog damps the joints): a digest of every
    byte the client read and of the plant's end state, the script's phase, the ticks."""
    emu = Emulator(scene="flat", seed=2, can="direct", firmware="cpython", link="queue",
                   initial="lying")
    emu.async_step = async_on
    h = hashlib.sha256()
    transport = LockstepTransport(LOCKSTEP_PORT, emu)
    read = transport.read

    def recording(max_bytes=65536):
        data = read(max_bytes)
        h.update(data)
        return data
    transport.read = recording
    with Pupper.connect(transport, session_id=0x5EED) as robot:
        script = StandController(stand_s=0.5)
        script.run(robot, seconds - emu.sim_time_s)
        emu.run_for(silent_s, controller)
        h.update(_plant_digest(emu.plant).encode())
        return h.hexdigest(), script.phase, emu.ticks


class _Heights:
    """A run_for controller that reads the base height through the plant's accessor each
    tick (async_safe)."""

    async_safe = True

    def __init__(self):
        self.heights = []

    def __call__(self, emu):
        self.heights.append(float(emu.plant.physics.base_pos()[2]))


@needs_async
def test_run_for_gives_the_same_bytes_and_state_with_and_without_it():
    ref_ctl, got_ctl = _Heights(), _Heights()
    ref = _emu_digest(False, ref_ctl)
    assert ref[1] == "hold"
    assert _emu_digest(True, got_ctl) == ref
    assert ref_ctl.heights == got_ctl.heights and len(ref_ctl.heights) == 300


class _Peeking:
    """A run_for controller that keeps a MuJoCo array from the first tick (not async_safe)."""

    def __init__(self):
        self.qpos = None
        self.heights = []

    def __call__(self, emu):
        if self.qpos is None:
            self.qpos = emu.plant.physics.data.qpos
        self.heights.append(float(self.qpos[2]))


@needs_async
def test_a_controller_not_marked_async_safe_sees_each_step_finished():
    ref, got = _Peeking(), _Peeking()
    assert not hasattr(got, "async_safe")
    a = _emu_digest(False, ref)
    b = _emu_digest(True, got)
    assert a == b and ref.heights == got.heights
    assert ref.heights[-1] < ref.heights[0]        # the damped robot sank: it moved


@needs_async
def test_a_forked_child_steps_with_its_own_worker():
    p = Plant(initial="standing", seed=7)
    try:
        p.set_async(True)
        for _ in range(20):
            p.step()
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:                       # the child: a copy of a whole step, a new worker
            try:
                os.close(r)
                for _ in range(50):
                    p.step()
                p.join()
                os.write(w, _plant_digest(p).encode())
            finally:
                os._exit(0)
        os.close(w)
        with os.fdopen(r) as f:
            child = f.read()
        os.waitpid(pid, 0)
        for _ in range(50):
            p.step()
        assert child == _plant_digest(p)
    finally:
        p.close()
