"""The plant's asynchronous step (Plant.set_async; Emulator.run_for): MuJoCo's mj_step on the
physics worker thread, joined by every reader. Results must equal the synchronous step bit
for bit, every reader must see the finished step, and nothing may be left running."""
import hashlib
import os
import struct
import subprocess
import sys

import pytest

from sim_hil import accel
from sim_hil.plant import Plant
from sim_hil.runner import Emulator, StandController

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


def _emu_digest(async_on, controller, seconds=1.5):
    emu = Emulator(scene="flat", seed=2, can="direct", firmware="cpython", link="queue",
                   initial="lying")
    try:
        emu.async_step = async_on
        host = emu.host
        take = host._take
        h = hashlib.sha256()

        def recording():
            data = take()
            if data:
                h.update(data)
            return data
        host._take = recording
        emu.run_for(seconds, controller)
        h.update(_plant_digest(emu.plant).encode())
        return h.hexdigest(), controller.phase, emu.ticks
    finally:
        emu.close()


@needs_async
def test_run_for_gives_the_same_bytes_and_state_with_and_without_it():
    ref = _emu_digest(False, StandController(stand_s=0.5))
    assert ref[1] == "hold"
    assert _emu_digest(True, StandController(stand_s=0.5)) == ref


class _Peeking:
    """A controller that keeps a MuJoCo array from the first tick (not async_safe)."""

    def __init__(self):
        self.inner = StandController(stand_s=0.5)
        self.qpos = None
        self.heights = []

    @property
    def phase(self):
        return self.inner.phase

    def __call__(self, emu):
        if self.qpos is None:
            self.qpos = emu.plant.physics.data.qpos
        self.heights.append(float(self.qpos[2]))
        return self.inner(emu)


@needs_async
def test_a_controller_not_marked_async_safe_sees_each_step_finished():
    ref, got = _Peeking(), _Peeking()
    assert not hasattr(got, "async_safe")
    a = _emu_digest(False, ref)
    b = _emu_digest(True, got)
    assert a == b and ref.heights == got.heights


def test_controllers_say_whether_they_are_async_safe():
    assert StandController().async_safe is True
    assert StandController(after=lambda emu, c: None).async_safe is False

    class After:
        async_safe = True

        def __call__(self, emu, c):
            return None
    assert StandController(after=After()).async_safe is True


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
