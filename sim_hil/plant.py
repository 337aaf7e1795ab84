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

Speed: a bus that is idle at t with no faulted controller runs its millisecond in the kernel
``sim_hil.kernels.bus_millisecond`` (plain buffers: ``CanBusTiming.clock``, the plant's
layout and motor constants, the C610 registers, ``M2006Bank.state``); it declines (changing
nothing) whenever its result would differ from the general path here, which queues every
frame on ``CanBusTiming`` and runs its arbitration loop, ``run_until``.

Dyno scene: one actuator (ESC ID 1 on bus 0, joint 0's direction sign) on the test rig of
``sim_hil.physics.DynoPhysics``: ``set_load_speed``, ``set_load_torque``, ``set_load_free``,
``dyno_torque_nm()``. Its state has q[0] = sign * shaft angle (joint 0's view) and zeros for
the other 11 joints, plus ``shaft_angle_rad``/``shaft_speed_rad_s``/``dyno_torque_nm`` in the
motor's own direction.
"""
import array
import math
import struct

import numpy as np

from firmware_py import robot

from . import c610_virtual, canbus, kernels, m2006, physics
from .errors import SimError

SCENES = ("flat", "dyno")
STEP_US = 1000
_CMD_STRUCT = struct.Struct(">hhhh")
_COMMAND = "command"     # sink of command frames on the bus (feedback: the frame itself)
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
        self._registers = kernels.int64s(c610_virtual.REGISTERS * n)
        self._c610s = []
        self._c610_by_joint = {}
        self._bus_c610s = [[] for _ in range(robot.NUM_BUSES)]   # (motor index k, c610)
        # Motor index k == joint index on the robot (joints 0..11); the dyno has k = joint = 0.
        for k, j in enumerate(joints):
            c = c610_virtual.VirtualC610(robot.joint_esc_id(j), robot.DIRECTION_SIGNS[j],
                                         mounts[k], joint=j, registers=self._registers,
                                         index=k)
            self._c610s.append(c)
            self._c610_by_joint[j] = c
            self._bus_c610s[robot.joint_bus(j)].append((k, c))
        self._signs = array.array("d", self._sign.tolist())
        # The kernel's constants: step length and set-point limit, then per motor its
        # direction sign and mount offset; per bus its controllers (motor, feedback ID,
        # command ID, slot) by ascending feedback ID (their arbitration order), or None when
        # two share an ID (the bus always takes the general path).
        self._motors = array.array("d", [self._bank.dt_s, float(_MAX_MA)])
        for c in self._c610s:
            self._motors.extend((float(c.sign), c.mount_rad))
        self._layouts = [self._bus_layout(b) for b in range(robot.NUM_BUSES)]
        # numpy views of the bank's joint torques and friction levels (MuJoCo's inputs)
        outputs = np.frombuffer(self._bank.outputs, dtype=np.float64)
        self._joint_torque = outputs[4 * n:5 * n]
        self._friction_level = outputs[2 * n:3 * n]
        # Command frame ID -> [(motor index, controller, slot)] per bus; frames whose ID is a
        # C610 command ID but address nobody here (e.g. 0x1FF on the dyno) are accepted.
        self._routes = []
        for b in range(robot.NUM_BUSES):
            r = {c610_virtual.COMMAND_ID_LOW: [], c610_virtual.COMMAND_ID_HIGH: []}
            for k, c in self._bus_c610s[b]:
                r[c.frame_id].append((k, c, c.slot))
            self._routes.append(r)
        self.faults = PlantFaults(self)
        self._bus_millisecond = kernels.active().bus_millisecond
        self.kernel_backend = kernels.BACKEND
        self._fault_epoch = None
        self._bus_clean = [True] * robot.NUM_BUSES
        self._sample_imu()
        self._closed = False

    def _bus_layout(self, b):
        """Bus ``b``'s controllers for the kernel (see ``__init__``), or None."""
        entries = sorted((c.feedback_id, k, c) for k, c in self._bus_c610s[b])
        if len({e[0] for e in entries}) != len(entries):
            return None
        layout = array.array("q", [len(entries)])
        for fid, k, c in entries:
            layout.extend((k, fid, c.frame_id, c.slot))
        return layout

    @property
    def imu(self):
        """The firmware's IMU interface (``SimImu``: ``read(out) -> bool``)."""
        return self._imu

    def _check_faults(self):
        self._fault_epoch = c610_virtual.fault_epoch()
        self._bus_clean = [not any(c.encoder_stuck or c.feedback_stopped
                                   for _, c in self._bus_c610s[b])
                           for b in range(robot.NUM_BUSES)]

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
        t0 = self._t_us
        t1 = t0 + STEP_US
        bank = self._bank
        # Feedback sampled from the state at t0, one mailbox per controller.
        if self._robot is not None:
            q, dq = self._robot.q, self._robot.dq
        else:
            sign = self._signs[0]
            q = array.array("d", [sign * self._dyno.angle_rad])
            dq = array.array("d", [sign * self._dyno.speed_rad_s])
        if self._fault_epoch != _FAULT_EPOCH[0]:
            self._check_faults()
        take_sent = self._transport.take_sent
        for b, tb, layout, clean in zip(range(robot.NUM_BUSES), self._timing, self._layouts,
                                        self._bus_clean):
            sent = take_sent(b)
            if clean and layout is not None and tb.idle():
                res = self._bus_millisecond(t0, t1, sent, tb.clock, layout, self._motors, q,
                                            dq, self._registers, bank.state)
                if res is not None:
                    if res[1]:
                        self.unknown_frames += res[1]
                    self._deliver(b, res[0])
                    continue
            self._bus_general(b, t0, t1, sent, q.tolist(), dq.tolist())
        # Joint-side speeds in (times the signs: the motors' own), joint-side torques out.
        bank.advance_buffers(dq, self._signs)
        if self._robot is not None:
            self._robot.step(self._joint_torque, self._friction_level)
        else:
            self._dyno.step(bank.drive_torque_nm[0], bank.friction_level_nm[0])
        self._t_us = t1
        self.steps += 1
        self._sample_imu()

    def _deliver(self, b, frames):
        if not frames:
            return
        if self._deliver_many is not None:
            self._deliver_many(b, frames)
        else:
            for can_id, data in frames:
                self._transport.deliver(b, can_id, data)

    def _bus_general(self, b, t0, t1, sent, q, dq):
        """Bus ``b``'s millisecond through ``CanBusTiming``: the firmware's command frames,
        then each C610's feedback frame (its mailbox: a newer frame replaces an unsent one),
        all ready at t0, arbitrated up to t1."""
        tb = self._timing[b]
        for can_id, data in sent:
            tb.queue(t0, can_id, data, _COMMAND)
        current = self._bank.current_a
        for k, c in self._bus_c610s[b]:
            frame = c.feedback(q[k], dq[k], current[k])
            if frame is not None:
                tb.queue(t0, frame[0], frame[1], frame, mailbox=k)
        to_fw = []
        for t_done, can_id, data, sink in tb.run_until(t1):
            if sink is _COMMAND:
                self._command(b, can_id, data, (t_done - t0) * 1e-6)
            else:
                to_fw.append(sink)
        self._deliver(b, to_fw)

    def _command(self, b, can_id, data, at_s):
        """A command frame reaching bus ``b``'s C610s ``at_s`` into the step."""
        targets = self._routes[b].get(can_id)
        if targets is None or len(data) != 8:
            self.unknown_frames += 1
            return
        values = _CMD_STRUCT.unpack(data)
        for k, c, slot in targets:
            self._bank.set_command(k, c.apply_setpoint_ma(values[slot]), at_s)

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
                tq[j] = self._signs[j] * drive[j] - damping * dql[j] + fric[j]
            kw.update(base_pos=r.base_pos(), base_quat=r.base_quat(),
                      base_lin_vel=r.base_lin_vel(), base_ang_vel=r.base_ang_vel())
        else:
            d = self._dyno
            s = self._signs[0]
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
        return self._robot if self._robot is not None else self._dyno

    def close(self):
        if not self._closed:
            self._closed = True
            self._transport.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
