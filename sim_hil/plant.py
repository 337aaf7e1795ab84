"""The emulated robot as the firmware sees it: 12 virtual C610s on two timed CAN buses, M2006
physics, and MuJoCo (or the one-actuator dyno), advanced in 1 ms lockstep.

    plant = Plant(scene="flat" | "dyno", seed=0, can="direct" | "virtual",
                  initial="lying" | "standing")
    plant.firmware_buses     # [bus0, bus1]: the firmware's CAN interface (send/recv)
    plant.imu                # the firmware's IMU interface (read(out) -> bool)
    plant.mount_offsets      # 12 zero_offset values that make firmware q == physical q
    plant.step()             # advance 1 ms
    plant.time_s, plant.state(), plant.faults, plant.can_stats()

Lockstep order per millisecond: ``core.tick(now_us)`` (reads feedback, sends commands), then
``plant.step()``, which over the window [t, t + 1 ms):

1. collects the command frames the firmware sent (ready at t) and each C610's feedback frame
   sampled from the state at t (ready at t, one mailbox per controller);
2. runs each bus's timing model to t + 1 ms: arbitration by ID, real frame lengths; command
   frames reach their C610s at their arrival time (the current loop sees the new set-point
   from then on), feedback frames reach the firmware's rx queue (read at the next tick);
   frames that do not fit arrive in the next window (late);
3. advances the 12 current loops and MuJoCo by 1 ms and samples the IMU.

Mapping (see ``sim_hil.c610_virtual``): theta_true = sign * (q_phys + mount). ``mount`` is
drawn from the seeded RNG so that at boot theta_true * 36 lies inside one rotor turn (within
its central 80 %), hence the firmware's turn count starts right; ``mount_offsets`` are those
values (the firmware's ``zero_offset`` for "calibrated").

Speed: the per-millisecond work of a bus that is idle at t (no frame pending or on the wire)
with no faulted controller (feedback, its frame lengths, the bus run in arbitration order,
the commands reaching the C610s), the M2006 step and the MuJoCo buffer writes are kernels of
``sim_hil.accel``: compiled C when ``sim_hil._accel`` is built, else their Python references,
bit for bit the same (``plant.accel_backend``). Faults and the general arbitration path of
``CanBusTiming`` run in Python here (``_bus_general``). With the C kernels, the robot scene on
direct CAN runs the whole millisecond in one call (``accel.direct_step``: both buses, the rx
delivery, the bank, the MuJoCo writes, mj_step and the IMU sample) whenever both buses are
idle at t and no controller is faulted; it declines (changing nothing) otherwise, and the
Python path above runs.

Dyno scene: one actuator (ESC ID 1 on bus 0, joint 0's direction sign) on the test rig of
``sim_hil.physics.DynoPhysics``: ``set_load_speed``, ``set_load_torque``, ``set_load_free``,
``dyno_torque_nm()``. Its state has q[0] = sign * shaft angle (joint 0's view) and zeros for
the other 11 joints, plus ``shaft_angle_rad``/``shaft_speed_rad_s``/``dyno_torque_nm`` in the
motor's own direction.
"""
import math
import struct

import numpy as np

from firmware_py import robot

from . import accel, c610_virtual, canbus, m2006, physics
from .errors import SimError

SCENES = ("flat", "dyno")
STEP_US = 1000
_CMD_STRUCT = struct.Struct(">hhhh")
_FB_STRUCT = struct.Struct(">HhhH")
_CMD = "command"     # sink of command frames in the bus timing model (feedback: its frame)
_COUNTS = c610_virtual.COUNTS_PER_TURN
_COUNTS_PER_OUTPUT_RAD = c610_virtual._COUNTS_PER_OUTPUT_RAD
_RPM_PER_OUTPUT_RAD_S = c610_virtual._RPM_PER_OUTPUT_RAD_S
_WINDUP = c610_virtual.WINDUP_COUNTS_PER_A
_MAX_MA = c610_virtual.MAX_SETPOINT_MA
_NJ = robot.NUM_JOINTS
_SIGNS_ALL = np.array(robot.DIRECTION_SIGNS, dtype=float)
_FAULT_EPOCH = c610_virtual._fault_epoch     # [n]: c610_virtual.fault_epoch() without a call


class PlantState:
    """Snapshot of the plant (numpy arrays are copies). Frames: base_lin_vel world,
    base_ang_vel body; q/dq/joint_* in the joint (physical) convention; motor_current_a in
    each motor's own direction (as its C610 reports); joint_current_a = sign * that."""

    __slots__ = ("time_s", "base_pos", "base_quat", "base_lin_vel", "base_ang_vel", "q", "dq",
                 "motor_current_a", "joint_current_a", "current_setpoint_a", "joint_torque_nm",
                 "electrical_power_w", "electrical_power_total_w", "shaft_angle_rad",
                 "shaft_speed_rad_s", "dyno_torque_nm")

    def __init__(self, **kw):
        for k in self.__slots__:
            setattr(self, k, kw.get(k))

    def as_dict(self):
        out = {}
        for k in self.__slots__:
            v = getattr(self, k)
            out[k] = v.tolist() if isinstance(v, np.ndarray) else v
        return out


class PlantFaults:
    """Fault injection on a plant: ``stop_feedback(joint)``, ``stick_encoder(joint)``,
    ``set_can_drop_rate(p, bus=None)`` (all buses unless ``bus``), ``clear()``."""

    def __init__(self, plant):
        self._plant = plant

    def _c610(self, joint):
        c = self._plant._c610_by_joint.get(joint) if isinstance(joint, int) else None
        if c is None:
            raise SimError("fault: joint must be one of %s, got %r"
                           % (sorted(self._plant._c610_by_joint), joint))
        return c

    def stop_feedback(self, joint, on=True):
        """Joint ``joint``'s C610 stops (on=True) or resumes sending feedback."""
        self._c610(joint).stop_feedback(on)

    def stick_encoder(self, joint, on=True):
        """Joint ``joint``'s encoder freezes at its current count (speed reads 0)."""
        self._c610(joint).stick_encoder(on)

    def set_can_drop_rate(self, p, bus=None):
        """Drop frames at random with probability ``p`` on ``bus`` (or every bus)."""
        timings = self._plant._timing
        if bus is None:
            for t in timings:
                t.set_drop_rate(p)
        else:
            if not isinstance(bus, int) or not 0 <= bus < len(timings):
                raise SimError("fault: bus must be 0..%d, got %r" % (len(timings) - 1, bus))
            timings[bus].set_drop_rate(p)

    def active(self):
        """Description of the active faults (list of strings)."""
        out = []
        for j, c in sorted(self._plant._c610_by_joint.items()):
            if c.feedback_stopped:
                out.append("feedback stopped: joint %d" % j)
            if c.encoder_stuck:
                out.append("encoder stuck: joint %d" % j)
        for t in self._plant._timing:
            if t.drop_rate > 0.0:
                out.append("CAN drop rate %g on bus %d" % (t.drop_rate, t.index))
        return out

    def clear(self):
        for c in self._plant._c610s:
            c.clear_faults()
        for t in self._plant._timing:
            t.set_drop_rate(0.0)


class Plant:
    """The emulated Pupper (or dyno) behind its CAN buses; see the module docstring."""

    def __init__(self, scene="flat", seed=0, can="direct", initial="lying", imu_noise=False,
                 floor_tilt_rad=(0.0, 0.0), obstacles=()):
        if scene not in SCENES:
            raise SimError("scene: expected one of %s, got %r" % (SCENES, scene))
        if initial not in physics.INITIAL_POSES:
            raise SimError("initial: expected one of %s, got %r"
                           % (physics.INITIAL_POSES, initial))
        if not isinstance(seed, int):
            raise SimError("seed must be an int, got %r" % (seed,))
        self.scene = scene
        self.seed = seed
        self.initial = initial
        seeds = np.random.SeedSequence(seed).generate_state(4)
        rng = np.random.default_rng(seeds[0])
        self._transport = canbus.make_transport(can, robot.NUM_BUSES)
        self.can = getattr(self._transport, "kind", "custom")
        self.firmware_buses = list(self._transport.firmware_buses)
        self._deliver_many = getattr(self._transport, "deliver_many", None)
        self._timing = [canbus.CanBusTiming(b, seed=int(seeds[1]) + b)
                        for b in range(robot.NUM_BUSES)]
        self._imu = physics.SimImu(seed=int(seeds[2]), noise=imu_noise)
        self._t_us = 0
        self.steps = 0
        self.unknown_frames = 0
        if scene == "flat":
            self._robot = physics.RobotPhysics(initial, floor_tilt_rad, obstacles)
            self._dyno = None
            joints = list(range(_NJ))
            q0 = np.array(self._robot.q)
        else:
            self._robot = None
            self._dyno = physics.DynoPhysics()
            joints = [0]
            q0 = np.zeros(1)
        self._joints = joints
        n = len(joints)
        self._sign = np.array([robot.DIRECTION_SIGNS[j] for j in joints], dtype=float)
        # Boot rotor angle theta_true*36 within the central 80 % of one rotor turn.
        theta0 = rng.uniform(0.1, 0.9, n) * (2.0 * math.pi / robot.GEAR_RATIO)
        mounts = self._sign * theta0 - q0
        self.mount_offsets = [0.0] * _NJ
        for k, j in enumerate(joints):
            self.mount_offsets[j] = float(mounts[k])
        self._bank = m2006.M2006Bank(n, dt_s=STEP_US * 1e-6)
        self._c610s = []
        self._c610_by_joint = {}
        self._bus_c610s = [[] for _ in range(robot.NUM_BUSES)]   # (motor index k, c610)
        # Motor index k == joint index on the robot (joints 0..11); the dyno has k = joint = 0.
        for k, j in enumerate(joints):
            c = c610_virtual.VirtualC610(robot.joint_esc_id(j), robot.DIRECTION_SIGNS[j],
                                         mounts[k], joint=j)
            self._c610s.append(c)
            self._c610_by_joint[j] = c
            self._bus_c610s[robot.joint_bus(j)].append((k, c))
        self._sign_l = [float(x) for x in self._sign]
        self._bus_range = range(robot.NUM_BUSES)
        # Per bus, per controller: (motor k, controller, feedback ID, sign, mount, ID << 32
        # (arbitration key), the ID's frame header state).
        self._bus_fb = [[(k, c, c.feedback_id, c.sign, c.mount_rad,
                          c.feedback_id << 32, canbus.frame_header(c.feedback_id, 8))
                         for k, c in self._bus_c610s[b]] for b in self._bus_range]
        # Lowest feedback ID per bus if the plan's IDs ascend (then command frames below it
        # can be streamed in arbitration order), else -1 (always sort).
        self._fb_min = []
        for plan in self._bus_fb:
            ids = [e[2] for e in plan]
            self._fb_min.append(ids[0] if ids and ids == sorted(set(ids)) else
                                (0x800 if not ids else -1))
        canbus.frame_bits_tables()       # the frame-length tables: built now, not in a step
        # Per motor: the last fault-free feedback frame (count << 32 | rpm << 16 | mA, its
        # (ID, data), its length in bits).
        self._fb_memo = [(-1, None, 0)] * n
        # Command frame ID -> [(motor index, controller, slot)] per bus; frames whose ID is a
        # C610 command ID but address nobody here (e.g. 0x1FF on the dyno) are accepted.
        self._routes = []
        for b in self._bus_range:
            r = {c610_virtual.COMMAND_ID_LOW: [], c610_virtual.COMMAND_ID_HIGH: []}
            for k, c in self._bus_c610s[b]:
                r[c.frame_id].append((k, c, c.slot))
            self._routes.append(r)
        self.faults = PlantFaults(self)
        # Kernels (sim_hil.accel: C or the Python references), and per bus whether no
        # controller on it is faulted (then the bus_stream kernel applies), re-checked when
        # c610_virtual.fault_epoch() changes.
        self._k = accel.kernels()
        self.accel_backend = self._k.name
        for port in self.firmware_buses:     # the firmware's send: its common case in C
            if type(port) is canbus.DirectPort:
                port.send = self._k.port_sender(port, port.send)
        self._fault_epoch = None
        self._bus_clean = [True] * robot.NUM_BUSES
        self._all_clean = True
        self._sample_imu()
        self._closed = False
        self._install_direct_step(self._make_direct_step())

    def _install_direct_step(self, ds):
        """Use ``ds`` (a ``_make_direct_step`` result, or None) for ``step``; with the
        asynchronous step possible, its ``join`` becomes the physics' and the IMU's sync."""
        self._ds = ds
        self._direct = ds.run if ds is not None else None
        self._sync = ds.join if ds is not None and ds.async_capable else None
        if self._robot is not None:
            self._robot._sync = self._sync
        self._imu._sync = self._sync

    def _make_direct_step(self):
        """The fused C millisecond (``accel.direct_step``; its ``run(t0_us)`` does the whole
        of ``step`` in one call while both buses are idle at t0 and no controller is
        faulted, False when it does not apply), or None: dyno scene, another transport, or
        the Python references. With ``accel.async_step_address()`` it can also post mj_step
        to the physics worker (``set_async``)."""
        k = self._k
        r = self._robot
        t = self._transport
        if (getattr(k, "direct_step", None) is None or r is None
                or type(t) is not canbus.DirectTransport
                or self._bank._bank_advance is not k.bank_advance or r._put is not k.put_f64):
            return None
        args = [self, r.q, r.dq, r._ctrl, r._frictionloss, r._imu_view, physics.mujoco.mj_step,
                r.model, r.data, self._imu, self._bank, list(t.firmware_buses), self._timing,
                self._fb_min, self._bus_fb, self._fb_memo, _CMD, self._routes, self._bank.dt_s,
                _MAX_MA, self._sign_l, STEP_US]
        addr = accel.async_step_address()
        if addr is not None:
            args += [addr, r.model._address, r.data._address]
        return k.direct_step(*args)

    # ---- the asynchronous step ---------------------------------------------------------
    def set_async(self, on):
        """Let ``step`` return while MuJoCo's mj_step of that millisecond still runs on the
        physics worker thread (the second core), so that what comes next (the host, the
        firmware's CAN feedback, which was sampled before the step) overlaps it; returns the
        previous setting. Everything that reads the physics waits for it first: ``state``,
        ``physics`` (and the ``RobotPhysics`` accessors), ``imu`` and the IMU's ``read``, the
        next ``step``, ``close``; so results are bit for bit those of the synchronous step.
        A no-op returning False when the fused C step or ``accel.async_step_address()`` is
        unavailable. ``Emulator.run_for`` turns it on for its lockstep loop."""
        ds = self._ds
        if ds is None or not ds.async_capable:
            return False
        return ds.set_async(bool(on))

    def join(self):
        """Wait for the asynchronous step in flight, if any (see ``set_async``)."""
        if self._sync is not None:
            self._sync()

    @property
    def imu(self):
        """The firmware's IMU interface (``SimImu``: ``read(out) -> bool``)."""
        self.join()
        return self._imu

    def _check_faults(self):
        self._fault_epoch = c610_virtual.fault_epoch()
        self._bus_clean = [not any(c.encoder_stuck or c.feedback_stopped
                                   for _, c in self._bus_c610s[b]) for b in self._bus_range]
        self._all_clean = all(self._bus_clean)

    # ---- lockstep ---------------------------------------------------------------------
    @property
    def time_s(self):
        """Simulated time (s)."""
        return self._t_us * 1e-6

    @property
    def time_us(self):
        return self._t_us

    def step(self):
        """Advance the plant by 1 ms (see the module docstring for the order)."""
        if self._closed:
            raise SimError("step on a closed plant")
        direct = self._direct
        if direct is not None and self._all_clean and \
                self._fault_epoch == _FAULT_EPOCH[0] and direct(self._t_us):
            return          # the fused C millisecond (see _make_direct_step)
        self.join()         # (run() joined already; a fault or a busy bus skips it)
        t0 = self._t_us
        t1 = t0 + STEP_US
        timing = self._timing
        transport = self._transport
        bank = self._bank
        # Feedback sampled from the state at t0, one mailbox per controller.
        if self._robot is not None:
            q = self._robot.q.tolist()
            dq = self._robot.dq.tolist()
        else:
            d = self._dyno
            q = [self._sign_l[0] * d.angle_rad]
            dq = [self._sign_l[0] * d.speed_rad_s]
        cur = bank.current_a
        if self._fault_epoch != c610_virtual.fault_epoch():
            self._check_faults()
        clean = self._bus_clean
        bus_stream = self._k.bus_stream
        deliver_many = self._deliver_many
        for b in self._bus_range:
            tb = timing[b]
            sent = transport.take_sent(b)
            if clean[b] and not tb._pending and tb._in_flight is None and tb._free_us <= t0:
                # The bus is idle at t0 and no controller on it is faulted: the kernel
                # streams its frames in arbitration order (None: it does not apply).
                res = bus_stream(tb, t0, t1, sent, self._fb_min[b], self._bus_fb[b], q, dq,
                                 cur, self._fb_memo, _CMD, self._routes[b], bank._u1,
                                 bank._td, bank._extra, bank.dt_s, _MAX_MA)
                if res is not None:
                    to_fw, unknown = res
                    if unknown:
                        self.unknown_frames += unknown
                    if to_fw:
                        if deliver_many is not None:
                            deliver_many(b, to_fw)
                        else:
                            for can_id, data in to_fw:
                                transport.deliver(b, can_id, data)
                    continue
            self._bus_general(b, t0, t1, sent, q, dq, cur)
        # M2006Bank.advance for joint-side speeds, returning joint-side torques (the same
        # products as sign * dq in, sign * drive out).
        joint_torque = bank._advance(dq, self._sign_l)
        if self._robot is not None:
            self._robot.step(joint_torque, bank.friction_level_nm)
        else:
            d.step(bank.drive_torque_nm[0], bank.friction_level_nm[0])
        self._t_us = t1
        self.steps += 1
        self._sample_imu()

    def _bus_general(self, b, t0, t1, sent, q, dq, cur):
        """Bus ``b``'s millisecond in Python when the ``bus_stream`` kernel does not apply
        (a faulted controller on the bus, or frames still pending or in flight at t0):
        every frame through ``CanBusTiming.transmit_window``, which arbitrates from any
        bus state (and gives ``bus_stream``'s result where both apply)."""
        tb = self._timing[b]
        transport = self._transport
        memo = self._fb_memo
        floor = math.floor
        pack = _FB_STRUCT.pack
        routes = self._routes[b]
        frame_bits = canbus.frame_bits
        # The firmware's command frames (ready at t0), with their lengths; key = the
        # arbitration order (ID, then queue position).
        frames = []
        pos = 0
        for can_id, data in sent:
            frames.append(((can_id << 32) | pos, can_id, data, _CMD, None,
                           frame_bits(can_id, data)))
            pos += 1
        for k, c, fid, sign, mount, ka, hdr in self._bus_fb[b]:
            # VirtualC610.feedback, inlined (same arithmetic)
            count = floor(sign * (q[k] + mount) * _COUNTS_PER_OUTPUT_RAD
                          + cur[k] * _WINDUP) % _COUNTS
            rpm = round(sign * dq[k] * _RPM_PER_OUTPUT_RAD_S)
            if rpm > 32767 or rpm < -32768:
                rpm = 32767 if rpm > 0 else -32768
            ma = round(cur[k] * 1000.0)
            if ma > 32767 or ma < -32768:
                ma = 32767 if ma > 0 else -32768
            if c.encoder_stuck or c.feedback_stopped:
                fr = c.feedback_from(count, rpm, ma)
                if fr is None:
                    continue
                nb = frame_bits(fid, fr[1])
            else:
                c._last_count = count
                w1 = rpm & 0xFFFF
                w2 = ma & 0xFFFF
                key = (count << 32) | (w1 << 16) | w2
                m = memo[k]          # the frame is often the same as a millisecond ago
                if m[0] != key:
                    m = memo[k] = (key, (fid, pack(count, rpm, ma, 0)),
                                   canbus.frame_bits_words(fid, count, w1, w2, 0, hdr))
                _, fr, nb = m
            frames.append((ka | pos, fid, fr[1], fr, k, nb))
            pos += 1
        to_fw = []
        for t_done, can_id, data, sink in tb.transmit_window(t0, t1, frames):
            if sink is _CMD:
                self._command(routes, can_id, data, (t_done - t0) * 1e-6)
            else:
                to_fw.append(sink)
        if to_fw:
            if self._deliver_many is not None:
                self._deliver_many(b, to_fw)
            else:
                for can_id, data in to_fw:
                    transport.deliver(b, can_id, data)

    def _command(self, routes, can_id, data, at):
        """A command frame reaching the C610s ``at`` s into the step (VirtualC610.
        apply_setpoint_ma and M2006Bank.set_command, inlined: the C610 clamps to +/-10000
        mA, so the value is within the bank's +/-10 A and finite)."""
        targets = routes.get(can_id)
        if targets is None or len(data) != 8:
            self.unknown_frames += 1
            return
        vals = _CMD_STRUCT.unpack(data)
        bank = self._bank
        if at < 0.0:
            at = 0.0
        elif at > bank.dt_s:
            at = bank.dt_s
        u1s = bank._u1
        for k, c, slot in targets:
            ma = vals[slot]
            if ma > _MAX_MA:
                ma = _MAX_MA
            elif ma < -_MAX_MA:
                ma = -_MAX_MA
            c.setpoint_ma = ma
            c.commands += 1
            if u1s[k] is None:
                bank._td[k] = at
                u1s[k] = ma * 1e-3
            else:
                bank._extra.append((k, at, ma * 1e-3))

    def _sample_imu(self):
        if self._robot is not None:
            self._imu.update_list(self._robot.imu_sample_list())
        else:
            self._imu.update((0.0, 0.0, 0.0), (0.0, 0.0, physics.GRAVITY_M_S2))

    def run(self, seconds):
        """Advance ``seconds`` of simulated time with no firmware (the motors hold their
        set-points); for tests and settling."""
        for _ in range(int(round(float(seconds) * 1e6 / STEP_US))):
            self.step()

    # ---- observation ------------------------------------------------------------------
    def state(self):
        """A ``PlantState`` snapshot (see its docstring for frames and conventions)."""
        self.join()
        bank = self._bank
        cur = [0.0] * _NJ
        setp = [0.0] * _NJ
        power = [0.0] * _NJ
        tq = [0.0] * _NJ
        for k, j in enumerate(self._joints):
            cur[j] = bank.current_a[k]
            setp[j] = bank.setpoint_a[k]
            power[j] = bank.power_w[k]
        damping = physics.JOINT_DAMPING_NM_S_PER_RAD
        kw = {"time_s": self.time_s}
        if self._robot is not None:
            r = self._robot
            q = r.q.copy()
            dq = r.dq.copy()
            fric = r.joint_friction_nm()
            dql = dq.tolist()
            drive = bank.drive_torque_nm
            for j in range(_NJ):
                tq[j] = self._sign_l[j] * drive[j] - damping * dql[j] + fric[j]
            kw.update(base_pos=r.base_pos(), base_quat=r.base_quat(),
                      base_lin_vel=r.base_lin_vel(), base_ang_vel=r.base_ang_vel())
        else:
            d = self._dyno
            s = self._sign_l[0]
            q = np.zeros(_NJ)
            dq = np.zeros(_NJ)
            q[0] = s * d.angle_rad
            dq[0] = s * d.speed_rad_s
            # Torque the actuator delivers at its output (motor direction -> joint side).
            tq[0] = s * (bank.drive_torque_nm[0] - damping * d.speed_rad_s
                         + d.joint_friction_nm())
            kw.update(base_pos=np.zeros(3), base_quat=np.array([1.0, 0.0, 0.0, 0.0]),
                      base_lin_vel=np.zeros(3), base_ang_vel=np.zeros(3),
                      shaft_angle_rad=d.angle_rad, shaft_speed_rad_s=d.speed_rad_s,
                      dyno_torque_nm=d.measured_torque_nm())
        cur_a = np.array(cur)
        kw.update(q=q, dq=dq, motor_current_a=cur_a, joint_current_a=_SIGNS_ALL * cur_a,
                  current_setpoint_a=np.array(setp), joint_torque_nm=np.array(tq),
                  electrical_power_w=np.array(power), electrical_power_total_w=sum(power))
        return PlantState(**kw)

    def electrical_power_total_w(self):
        """``state().electrical_power_total_w`` (W, all motors, the last step) without
        building the whole snapshot (the gym env's per-step reward)."""
        power = [0.0] * _NJ
        pw = self._bank.power_w
        for k, j in enumerate(self._joints):
            power[j] = pw[k]
        return sum(power)

    def can_stats(self):
        """Per bus: frames, bits, load (fraction of bus time), peak 1 ms window load, late,
        dropped and overwritten frames, pending frames, and the firmware port's tx_rejected
        (send() returned False) and rx_overflow."""
        out = []
        port_stats = getattr(self._transport, "port_stats", None)
        for t in self._timing:
            s = t.stats()
            if port_stats is not None:
                s.update(port_stats(t.index))
            out.append(s)
        return out

    # ---- dyno -------------------------------------------------------------------------
    def _need_dyno(self, what):
        if self._dyno is None:
            raise SimError("%s: only the 'dyno' scene has a load (this plant is %r)"
                           % (what, self.scene))
        return self._dyno

    def set_load_speed(self, speed_rad_s):
        """Dyno: hold the shaft at ``speed_rad_s`` (motor direction); torque is measured."""
        self._need_dyno("set_load_speed").set_load_speed(speed_rad_s)

    def set_load_torque(self, torque_nm):
        """Dyno: apply ``torque_nm`` to the shaft (motor direction)."""
        self._need_dyno("set_load_torque").set_load_torque(torque_nm)

    def set_load_free(self):
        """Dyno: no load."""
        self._need_dyno("set_load_free").set_load_free()

    def dyno_torque_nm(self):
        """Dyno: torque sensor reading (Nm, motor direction: what the actuator delivers)."""
        return self._need_dyno("dyno_torque_nm").measured_torque_nm()

    # ---- lifecycle --------------------------------------------------------------------
    @property
    def physics(self):
        """The ``RobotPhysics`` (flat) or ``DynoPhysics`` (dyno) underneath."""
        self.join()
        return self._robot if self._robot is not None else self._dyno

    def close(self):
        if not self._closed:
            self.set_async(False)         # (joins a step in flight)
            self._closed = True
            self._transport.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
