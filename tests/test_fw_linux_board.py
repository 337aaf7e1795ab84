"""The firmware core as a Linux process on python-can (``firmware_py.boards.linux_python_can``,
``pupper firmware run``).

In-process: the board's buses are python-can ``virtual`` buses, and the emulator's 12
virtual C610s (``sim_hil.plant.Plant`` on ``sim_hil.can_bridge.PythonCanTransport``) are
attached to the same virtual channels; the production loop (``firmware_py.main.Loop``)
runs in a thread, paced by the board's 1 ms slots, and the plant steps 1 ms right before
each firmware tick (the board's ``pace`` wrapped), on a clock that advances 1 ms per tick
(the board's ``now_us`` replaced, as the real-time emulator's firmware sees simulated
time): a stall of this loaded VM then delays a tick but never looks like a silent motor,
while the SDK talks to the board's pty in real time. As a subprocess: ``pupper firmware run
--can virtual:...`` with no motors on its buses.
"""
import math
import os
import signal
import subprocess
import sys
import threading
import time

import can
import pytest

from firmware_py import main as fw_main
from firmware_py.boards import _linux
from firmware_py.boards import linux_python_can as lpc
from host_sdk import CommandRejected, JointPDCommand, Pupper
from host_sdk.cli_cmds.firmware import can_options
from protocol import schema
from sim_hil.firmware_backends import config_bytes
from sim_hil.can_bridge import PythonCanTransport
from sim_hil.plant import Plant
from sim_hil.runner import standing_pose

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _sim_runner_util import Commander, wait_until  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FEEDBACK_LOST_CODE = [n for n, _ in schema.STATUS_BITS].index("FEEDBACK_LOST")
_channel_ids = iter(range(1, 1 << 30))


class _Stop(Exception):
    """Raised by the wrapped pace() to end the loop thread."""


class Rig:
    """The board on virtual buses, the emulated motors on the same channels, the loop in a
    thread (see the module docstring)."""

    def __init__(self, tmp_path, seed=3, initial="suspended", can_log=None):
        tag = "fwlinux-%d-%d" % (os.getpid(), next(_channel_ids))
        self.channels = [tag + "-0", tag + "-1"]
        self.transport = PythonCanTransport("virtual", self.channels)
        self.plant = Plant(scene="flat", seed=seed, initial=initial, can=self.transport)
        store = os.path.join(str(tmp_path), "config.bin")
        with open(store, "wb") as f:       # calibrated: firmware q == the plant's q
            f.write(config_bytes(self.plant.mount_offsets))
        self.board = lpc.open_board("virtual:%s,%s" % tuple(self.channels),
                                    store_path=store, can_log=can_log)
        self.loop = fw_main.Loop(self.board)
        self.samples = []          # (tick, plant q) while recording
        self.recording = False
        self.actions = []          # callables run in the loop thread between two ticks
        self.error = None
        self._stop = False
        self.now_us = 0
        real_pace = self.board.pace

        def pace():
            real_pace()
            if self._stop:
                raise _Stop()
            while self.actions:
                self.actions.pop(0)()
            self._commands_arrived()
            self.plant.step()
            self.now_us += 1000
            if self.recording and self.loop.ticks % 20 == 0:
                self.samples.append((self.loop.ticks, list(self.plant.state().q)))
        self.board.pace = pace
        self.board.now_us = lambda: self.now_us & 0x3FFFFFFF
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _commands_arrived(self, timeout_s=0.005):
        """Wait (a little) until the plant's python-can receive threads hold every command
        frame the board sent, so the C610s take each tick's commands in the next
        millisecond (as on the emulator's own buses), not a random one later."""
        transport = self.transport
        end = time.monotonic() + timeout_s
        for b, reader in enumerate(transport._readers):
            sent = self.board.buses[b].tx_frames
            while (transport.rx_frames[b] + reader.buffer.qsize() < sent
                   and time.monotonic() < end):
                time.sleep(0)

    def _run(self):
        # normal priority (no SCHED_FIFO): the plant's python-can receive threads must get
        # the CPU to pass the commands on; the rig's clock makes lateness harmless
        try:
            self.loop.run()
        except _Stop:
            pass
        except BaseException as e:   # kept for the test to see
            self.error = e

    def connect(self):
        return Pupper.connect(self.board.host.path, timeout=5.0, handle_signals=False)

    def close(self):
        self._stop = True
        self.thread.join(5.0)
        self.board.close()
        self.plant.close()


@pytest.fixture
def rig(tmp_path):
    r = Rig(tmp_path)
    yield r
    r.close()


def test_board_holds_a_pose_on_the_emulated_c610s_over_python_can(tmp_path):
    log_path = os.path.join(str(tmp_path), "bus.asc")
    r = Rig(tmp_path, can_log=log_path)
    try:
        with r.connect() as robot:
            assert robot.info.board == "linux-virtual"
            assert robot.info.schema_hash == schema.schema_hash()
            robot.arm()
            q0 = list(robot.telemetry(wait=True).q)
            target = standing_pose()
            for k in range(1, 51):                 # 0.5 s interpolation to the pose
                s = k / 50.0
                robot.send(JointPDCommand(q_ref=[a + (b - a) * s for a, b in zip(q0, target)],
                                          kp=10.0, kd=0.3))
                time.sleep(0.01)
            cmd = Commander(robot, JointPDCommand(q_ref=target, kp=10.0, kd=0.3))
            try:
                start = r.loop.ticks
                assert wait_until(lambda: r.loop.ticks >= start + 500, 30.0)   # settle
                r.recording = True                 # the 2 s hold (of the firmware's clock)
                assert wait_until(lambda: r.loop.ticks >= start + 2520, 60.0)
                r.recording = False
                tele = robot.telemetry(wait=True)
            finally:
                cmd.stop()
            assert cmd.error is None
            assert tele.mode_name == "JOINT_PD" and tele.armed, (tele.mode_name, tele.faults)
            assert not set(tele.faults) - {"LEG_SATURATED"}, tele.faults
            # the emulated robot's joints (the plant's true angles) near the target
            assert len(r.samples) >= 100, len(r.samples)
            span = (r.samples[-1][0] - r.samples[0][0]) / 1000.0
            assert span >= 1.98, span
            worst = max(abs(q[j] - target[j]) for _, q in r.samples for j in range(12))
            assert worst < 0.02, worst
            robot.disarm()
            assert wait_until(lambda: not robot.telemetry().armed
                              and robot.telemetry().mode_name in ("DAMPING", "IDLE"))
    finally:
        r.close()
    assert r.error is None
    stats = r.board.realtime_stats()
    assert stats["ticks"] > 2500 and stats["can"][0]["tx_errors"] == 0
    # the CAN log (python-can's ASC writer) holds both directions on both buses
    frames = list(can.LogReader(log_path))
    ids = {(m.channel, m.arbitration_id, m.is_rx) for m in frames}
    for bus in (0, 1):                       # channel = bus index
        assert {(bus, 0x200, False), (bus, 0x1FF, False)} <= ids
        got_feedback = {i for c, i, rx in ids if rx and c == bus}
        assert got_feedback == set(range(0x201, 0x207)), got_feedback
    assert len(frames) > 10000


def test_stopped_feedback_latches_feedback_lost_naming_the_joint(rig):
    with rig.connect() as robot:
        robot.set_config(damping_timeout_ms=300)
        robot.arm()
        cmd = Commander(robot, JointPDCommand(q_ref=list(robot.telemetry(wait=True).q),
                                              kp=6.0, kd=0.3))
        try:
            assert wait_until(lambda: robot.telemetry().mode_name == "JOINT_PD")
            rig.actions.append(lambda: rig.plant.faults.stop_feedback(7))
            assert wait_until(lambda: any(f["fault"] == "FEEDBACK_LOST" for f in robot.faults))
            fault = [f for f in robot.faults if f["fault"] == "FEEDBACK_LOST"][0]
            assert fault["joint"] == 7 and fault["code"] == FEEDBACK_LOST_CODE
            assert wait_until(lambda: "FEEDBACK_LOST" in robot.telemetry().faults)
            assert wait_until(lambda: robot.telemetry().mode_name == "IDLE")
            assert not robot.telemetry().armed
        finally:
            cmd.stop()
        # ARM stays refused while joint 7 is silent, naming it
        with pytest.raises(CommandRejected, match="7"):
            robot.arm()
    assert rig.error is None


def _pupper(*args, **kw):
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.Popen([sys.executable, "-m", "host_sdk.cli"] + list(args), env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def test_firmware_run_subprocess_prints_serial_and_answers_the_sdk(tmp_path):
    """No motors on its virtual buses: HELLO works, ARM is refused naming a joint whose
    feedback never came, telemetry says so; SIGTERM ends it cleanly with a summary."""
    proc = _pupper("firmware", "run", "--can", "virtual:nobody-%d-a,nobody-%d-b"
                   % (os.getpid(), os.getpid()), "--store", str(tmp_path / "cfg.bin"))
    try:
        first = proc.stdout.readline()
        assert first.startswith("serial: /dev/pts/"), first
        path = first.split(": ", 1)[1].strip()
        with Pupper.connect(path, timeout=5.0, handle_signals=False) as robot:
            assert robot.info.board == "linux-virtual"
            assert robot.info.schema_hash == schema.schema_hash()
            with pytest.raises(CommandRejected) as e:
                robot.arm()
            assert "joint" in str(e.value).lower(), str(e.value)
            tele = robot.telemetry(wait=True)
            assert not tele.armed and tele.mode_name == "IDLE"
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert "pupper firmware: board linux-virtual, CAN virtual" in err
    assert "ticks, lateness median" in err and "period median" in err, err
    assert "bus 0:" in err and "0 received" in err, err


def test_bad_can_specs_are_refused_naming_the_part():
    for spec, what in (("socketcan", "expected IFACE:CHANNEL"),
                       (":can0", "interface before ':' is empty"),
                       ("socketcan:can0,", "empty channel name"),
                       ("socketcan:a,b,c", "3 channels, the robot has 2 buses"),
                       ("socketcan:can0,can0", "two different channels"),
                       ("nosuchiface:a,b", "unknown python-can interface 'nosuchiface'")):
        with pytest.raises(lpc.BoardError, match=what):
            lpc.parse_can_spec(spec)
    assert lpc.parse_can_spec("slcan:/dev/pts/3,/dev/pts/5") == (
        "slcan", ["/dev/pts/3", "/dev/pts/5"])
    with pytest.raises(lpc.BoardError, match="--imu 'mpu9250'"):
        lpc.open_board("virtual:x,y", imu="mpu9250")
    for spec, what in (("mpu6050", "needs the I2C device"),
                       ("mpu6050:/dev/i2c-1:zz", "address 'zz' is not a number"),
                       ("mpu6050:/dev/i2c-1:0x80", "outside 0x08..0x77")):
        with pytest.raises(lpc.BoardError, match=what):
            lpc.parse_imu_spec(spec)
    assert lpc.parse_imu_spec("mpu6050:/dev/i2c-1") == ("/dev/i2c-1", 0x68)
    assert lpc.parse_imu_spec("mpu6050:/dev/i2c-3:0x69") == ("/dev/i2c-3", 0x69)
    with pytest.raises(lpc.BoardError, match="cannot open /nonexistent/i2c-9"):
        lpc.open_imu("mpu6050:/nonexistent/i2c-9")
    with pytest.raises(lpc.BoardError, match="--bitrate 0"):
        lpc.open_board("virtual:x,y", bitrate=0)
    assert can_options(["sleep_after_open=0", "tty_baudrate=115200", "fd=false",
                        "x=1.5", "name=abc"]) == {
        "sleep_after_open": 0, "tty_baudrate": 115200, "fd": False, "x": 1.5, "name": "abc"}
    with pytest.raises(ValueError, match="NAME=VALUE"):
        can_options(["oops"])


def test_cli_refuses_a_bad_can_spec_with_exit_2():
    proc = _pupper("firmware", "run", "--can", "socketcan")
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 2 and out == ""
    assert "pupper firmware run: --can 'socketcan': expected IFACE:CHANNEL" in err


def test_bulk_read_slcan_parses_what_python_can_parses(tmp_path):
    """The bulk reader hands python-can's parser the same lines: frames and replies from a
    pty written in one go (several frames per read) come out in order, exact."""
    import tty
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    bus = None
    try:
        os.set_blocking(master, False)
        bus = lpc.open_can_bus("slcan", path, 1000000, {"sleep_after_open": 0})
        assert type(bus).__name__ == "BulkReadSlcanBus"
        try:
            os.read(master, 4096)              # the open/bitrate commands it wrote
        except BlockingIOError:
            pass
        text = (b"t2018" + b"1FFF0010FC180000" + b"\r"
                + b"\r"                            # the adapter's OK for a sent frame
                + b"\x07"                          # an error reply
                + b"t1FF4" + b"00010002" + b"\r"
                + b"T1234567F2" + b"ABCD" + b"\r"  # extended
                + b"t2068" + b"0000FFFF7FFF8000" + b"\r")
        os.write(master, text)
        time.sleep(0.1)                              # all of it waits in the pty now
        # one recv per frame: the replies in between do not read as "nothing there"
        got = []
        for _ in range(4):
            m = bus.recv(timeout=0)
            assert m is not None, got
            got.append((m.arbitration_id, bytes(m.data), m.is_extended_id))
        assert bus.recv(timeout=0) is None
        assert got == [(0x201, bytes.fromhex("1FFF0010FC180000"), False),
                       (0x1FF, bytes.fromhex("00010002"), False),
                       (0x1234567F, bytes.fromhex("ABCD"), True),
                       (0x206, bytes.fromhex("0000FFFF7FFF8000"), False)]
        # and what it sends is python-can's SLCAN text
        bus.send(can.Message(arbitration_id=0x200, data=bytes.fromhex("0102030405060708"),
                             is_extended_id=False))
        time.sleep(0.05)
        assert os.read(master, 4096).endswith(b"t20080102030405060708\r")
    finally:
        if bus is not None:
            bus.shutdown()
        os.close(master)
        os.close(slave)


def test_slot_pacer_records_lateness_periods_and_missed_slots():
    class Fake:
        t = 10.0

        def perf(self):
            return self.t

        def sleep(self, s):
            self.t += s if s > 0 else 20e-6

    fake = Fake()
    p = _linux.SlotPacer(1e-3, fake.perf, fake.sleep)
    p.start()
    starts = []
    for k in range(20):
        starts.append(p.wait())
        fake.t += 3.5e-3 if k == 9 else 0.1e-3     # slot 9's work takes 3.5 ms
    # slot 10 starts 2.5 ms late (at 12.5 ms), so slots 11 and 12 are missed, not run
    assert p.missed == 2
    lat = p.lateness.summary()
    per = p.periods.summary()
    assert lat["ticks"] == 20 and per["ticks"] == 19
    assert 2.5e3 - 25 < lat["max_us"] < 2.5e3 + 25
    assert abs(per["median_us"] - 1000.0) < 25
    assert 3.5e3 - 25 < per["max_us"] < 3.5e3 + 25
    assert abs((starts[-1] - starts[0]) - 21e-3) < 50e-6   # 20 slots run, 2 missed


class FakeMpu6050:
    """An MPU-6050's registers behind a fake ``ioctl(fd, I2C_RDWR, rdwr)``: decodes the
    i2c_msg array the way the kernel does (a write sets the register pointer and writes
    what follows; a read returns consecutive registers)."""

    def __init__(self, addr=0x68):
        self.addr = addr
        self.regs = bytearray(128)
        self.writes = []
        self.reads = 0

    def ioctl(self, fd, request, rdwr):
        import ctypes
        assert request == lpc.I2C_RDWR
        msgs = rdwr.msgs
        reg = None
        for k in range(rdwr.nmsgs):
            m = msgs[k]
            assert m.addr == self.addr
            data = ctypes.string_at(m.buf, m.len)
            if m.flags & lpc.I2C_M_RD:
                ctypes.memmove(m.buf, bytes(self.regs[reg:reg + m.len]), m.len)
                self.reads += 1
            else:
                reg = data[0]
                for i, b in enumerate(data[1:]):
                    self.regs[reg + i] = b
                    self.writes.append((reg + i, b))
        return 0

    def set_sample(self, accel, gyro):
        import struct
        struct.pack_into(">hhhhhhh", self.regs, 0x3B, accel[0], accel[1], accel[2], 0,
                         gyro[0], gyro[1], gyro[2])


def test_mpu6050_over_linux_i2c_sets_up_calibrates_and_scales(tmp_path):
    dev = tmp_path / "i2c-1"
    dev.write_bytes(b"")
    fake = FakeMpu6050()
    fake.set_sample((0, 0, 8192), (65, -131, 0))           # 1 g on z; a gyro bias
    i2c = lpc.LinuxI2c(str(dev), ioctl=fake.ioctl)
    imu = lpc.LinuxMpu6050(i2c, calibrate_samples=5)
    # the set-up table, in order, to the sensor's address
    assert fake.writes == [(reg, val) for reg, val in lpc.Mpu6050Base.SETUP]
    assert fake.reads == 5
    # gyro x 2 deg/s above its bias, accel -1 g on y and +1 g on z; a sample every 4th read
    fake.set_sample((0, -8192, 8192), (65 + 131, -131, 0))
    out = [0.0] * 6
    got = [imu.read(out) for _ in range(4)]
    assert got == [False, False, False, True]
    assert abs(out[0] - math.radians(131 / 65.5)) < 1e-9
    assert abs(out[1]) < 1e-12 and abs(out[2]) < 1e-12
    assert abs(out[3]) < 1e-12 and abs(out[4] + 9.80665) < 1e-9 and abs(out[5] - 9.80665) < 1e-9
    i2c.close()


def test_start_drops_the_backlog_and_waits_for_the_buses_to_deliver(tmp_path):
    """``LinuxBoard.start()`` (called by the loop right before its first tick) drops what
    queued since the buses opened, waits until every bus delivers again and drops that
    too, so the first tick decodes only frames that came after it; a silent bus holds it
    up for at most ``settle_s``."""
    tag = "fwstart-%d-%d" % (os.getpid(), next(_channel_ids))
    channels = [tag + "-0", tag + "-1"]
    board = lpc.open_board("virtual:%s,%s" % tuple(channels),
                           store_path=os.path.join(str(tmp_path), "c.bin"))
    motors = [can.Bus(interface="virtual", channel=ch) for ch in channels]
    try:
        for m in motors:
            for k in range(100):
                m.send(can.Message(arbitration_id=0x201, is_extended_id=False,
                                   data=bytes([0, k, 0, 0, 0, 0, 0, 0])))
        fresh_sent = threading.Event()

        def motors_come_up():
            time.sleep(0.05)
            for m in motors:
                m.send(can.Message(arbitration_id=0x202, is_extended_id=False,
                                   data=bytes(8)))
            fresh_sent.set()
        t = threading.Thread(target=motors_come_up)
        t.start()
        board.start(settle_s=10.0)
        t.join()
        assert fresh_sent.is_set()          # it waited for the buses, not only 0 s
        for b in board.buses:
            assert b.discarded == 101 and b.rx_frames == 0, b.stats()
            assert b.recv() is None
        # after the start the frames are the core's
        motors[1].send(can.Message(arbitration_id=0x203, is_extended_id=False,
                                   data=bytes(8)))
        assert board.buses[1].recv() == (0x203, bytes(8))
        assert board.pacer.started_at is not None
        # a bus that stays silent: start() goes on after settle_s
        motors[0].send(can.Message(arbitration_id=0x201, is_extended_id=False,
                                   data=bytes(8)))
        board.start(settle_s=0.05)
        assert board.buses[0].discarded == 102 and board.buses[1].discarded == 101
    finally:
        for m in motors:
            m.shutdown()
        board.close()
