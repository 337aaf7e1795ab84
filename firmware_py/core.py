"""The firmware core: one 1 kHz control tick over injected hardware (portable).

    core = Core(buses, host, imu=None, store=None, board="teensy41")
    while True:
        core.tick(now_us)          # time only from the caller; never raises

``buses``: CAN bus objects (``send(can_id, data) -> bool``, ``recv() -> (id, data) | None``,
optionally ``recv_into(frames, limit) -> n``: at most ``limit`` frames into the core's list,
oldest first),
bus b carrying joints 6b..6b+5 (ESC ids 1..6); ``host``: byte stream (``read() -> bytes |
None``, ``write(data)``, optionally ``connected() -> bool | None``, asked every
``HOST_CHECK_TICKS`` ticks: a True -> False change ends the session); ``imu``:
``read(out) -> bool`` (gyro rad/s, accel m/s^2, body frame); ``store``: ``load() ->
bytes | None``, ``save(data) -> bool``. See ``firmware_py.interfaces``.

One tick: drain CAN feedback (unwrap, q/dq/current per joint) -> IMU and attitude
estimate -> host frames (``link``: HELLO, ARM, commands, ...) -> safety timers and
monitors -> the active mode's torques -> position limits -> torque to current through
the inverted actuator model with per-leg saturation scaling -> C610 command frames ->
FAULT reports -> TELEMETRY every ``telemetry_decimation`` ticks. Any exception inside a
tick latches INTERNAL_ERROR, disarms and sends zero current.

``now_us`` may wrap at any multiple of 2^30 (MicroPython's ``time.ticks_us``): only
differences, taken modulo 2^30, are used.
"""
import math
from array import array

from firmware_py import FIRMWARE_VERSION, actuator, c610, control, kernels, robot, safety
from firmware_py import config as config_mod
from firmware_py.estimator import LIMITS as _ATTITUDE_LIMITS
from firmware_py.estimator import Mahony
from firmware_py.link import Link
from protocol import wire

try:
    import micropython
except ImportError:
    from protocol import _mpshim as micropython
const = micropython.const

MODE_IDLE = const(0)
MODE_DAMPING = const(1)
MODE_TORQUE = const(2)
MODE_JOINT_PD = const(3)
MODE_CARTESIAN_IMPEDANCE = const(4)
ERR_OK = const(0)
ERR_WRONG_STATE = const(2)
ERR_OUT_OF_RANGE = const(3)
ERR_BUSY = const(6)
_TIME_MASK = const(0x3FFFFFFF)
_MAX_FRAMES_PER_BUS = const(64)
_ID_TORQUE = const(0x10)
_ID_JPD = const(0x11)
_ID_CART = const(0x12)
# host.connected() (USB DTR, a pty's client) is asked every this many ticks
HOST_CHECK_TICKS = const(10)
_IDX_LEG_SATURATED = const(9)       # safety.bit_index(STATUS_LEG_SATURATED)
_GEOMETRY = control.GEOMETRY
_ORIGINS = control.ORIGINS
_MODEL = actuator.MODEL
_LIMIT_K = safety.LIMIT_STIFFNESS_NM_PER_RAD
_LIMIT_D = safety.LIMIT_DAMPING_NM_S_PER_RAD

assert safety.bit_index(safety.STATUS_LEG_SATURATED) == _IDX_LEG_SATURATED

NJ = const(12)
# Motion command bounds (besides the configured gain caps and joint limits). A JOINT_PD
# q_ref within Q_LIMIT_TOLERANCE_RAD beyond a joint limit is clamped to it (robot.py).
Q_LIMIT_TOLERANCE_RAD = robot.Q_LIMIT_TOLERANCE_RAD
TAU_CMD_MAX_NM = 4.0            # above the actuator's 3.2 Nm negative-work peak
DQ_REF_MAX_RAD_S = robot.MAX_OUTPUT_SPEED_RAD_S
FOOT_REACH_MAX_M = 0.25         # |r_ref - abduction origin| (the leg reaches ~0.194 m)
V_REF_MAX_M_S = 10.0
F_FF_MAX_N = 100.0
_ACCEPTED = (ERR_OK, "")        # on_command's answer to a valid command (no new tuple)
# Reach pre-test of CARTESIAN commands: a foot inside this box about its leg's origin
# (half-widths x, y, z) is within the reach sphere, with margin: the box's corner lies at
# sqrt(0.12^2 + 0.1^2 + 0.19^2) = 0.246 m < 0.25 m, far beyond float rounding.
REACH_BOX_HALF_M = (0.12, 0.1, 0.19)
_REACH_BOX_LO = array("d")
_REACH_BOX_HI = array("d")
for _o in robot.LEG_ORIGINS_M:
    for _k in range(3):
        _REACH_BOX_LO.append(_o[_k] - REACH_BOX_HALF_M[_k])
        _REACH_BOX_HI.append(_o[_k] + REACH_BOX_HALF_M[_k])
del _o, _k
assert (REACH_BOX_HALF_M[0] ** 2 + REACH_BOX_HALF_M[1] ** 2 + REACH_BOX_HALF_M[2] ** 2
        < 0.99 * FOOT_REACH_MAX_M * FOOT_REACH_MAX_M)


# The accept test of a motion command: every value of the decoded command (its ``values``
# array, wire order) within the bounds of its field, in one pass (kernels.first_outside:
# one C call on the images, no float object; a NaN fails it and the exact scans decide).
_first_value_outside = kernels.first_outside
_CODEC_TORQUE = wire.codec("TORQUE_COMMAND")
_CODEC_JPD = wire.codec("JOINT_PD_COMMAND")
_CODEC_CART = wire.codec("CARTESIAN_IMPEDANCE_COMMAND")
assert (_CODEC_TORQUE.id, _CODEC_JPD.id, _CODEC_CART.id) == (_ID_TORQUE, _ID_JPD, _ID_CART)


def command_bounds(codec, bounds):
    """(lo, hi): array('d') of the accept bounds of every value of motion command ``codec``
    in wire order, from ``bounds`` {field name: (lo, hi)}, each a number or a sequence
    (one bound per element)."""
    lo = array("d", bytearray(8 * codec.nvalues))
    hi = array("d", bytearray(8 * codec.nvalues))
    for name, start, stop, kind in codec.layout:
        a, b = bounds[name]
        for i in range(start, stop):
            lo[i] = a if isinstance(a, (int, float)) else a[i - start]
            hi[i] = b if isinstance(b, (int, float)) else b[i - start]
    return lo, hi


_TORQUE_LO, _TORQUE_HI = command_bounds(_CODEC_TORQUE, {"tau": (-TAU_CMD_MAX_NM,
                                                                TAU_CMD_MAX_NM)})


@micropython.native
def _first_outside(v, lo, hi):
    """Index of the first element of v outside [lo, hi], or -1."""
    for i in range(12):
        x = v[i]
        if x < lo or x > hi:
            return i
    return -1


@micropython.native
def _first_outside_per(v, lo, hi, tol):
    """Index of the first element of v outside [lo[i] - tol, hi[i] + tol], or -1."""
    for i in range(12):
        x = v[i]
        if x < lo[i] - tol or x > hi[i] + tol:
            return i
    return -1


@micropython.native
def _clamp_into(v, lo, hi, out):
    """out[i] = v[i] clamped to [lo[i], hi[i]]; returns out."""
    for i in range(12):
        x = v[i]
        a = lo[i]
        if x < a:
            x = a
        else:
            a = hi[i]
            if x > a:
                x = a
        out[i] = x
    return out


def _bad(name, i, v, bound):
    return ERR_OUT_OF_RANGE, "%s[%d]=%s %s" % (name, i, config_mod.fmt_value(v), bound)


def _range_detail(name, v, lo, hi):
    i = _first_outside(v, lo, hi)
    if i < 0:
        return None
    x = v[i]
    if x < lo:
        return _bad(name, i, x, "< %s" % config_mod.fmt_value(lo))
    return _bad(name, i, x, "> %s" % config_mod.fmt_value(hi))


class Core:
    """The firmware core. Public state: ``config``, ``mode``, ``status``, ``tick_count``,
    ``now_us``, ``motors`` (c610.MotorArray: q, dq, current), ``tau`` (commanded joint
    torque after safety), ``current_cmd`` (joint-side current commands, A),
    ``estimator`` (Mahony: q quaternion), ``safety``, ``link``."""

    def __init__(self, buses, host, imu=None, store=None, board="unknown"):
        self.buses = list(buses)
        # optional batch read: bus.recv_into(frames, limit) -> n, frames[0:n] the oldest
        # (can_id, data) frames, removed from its receive queue (interfaces)
        self._recv_into = [getattr(bus, "recv_into", None) for bus in self.buses]
        self._rx_frames = [None] * _MAX_FRAMES_PER_BUS
        self.host = host
        # optional: host.connected() -> True / False / None (unknown); see interfaces
        self._host_connected = getattr(host, "connected", None)
        self._host_was_connected = False
        self._host_check_left = 0
        self.imu = imu
        self.store = store
        self.board = board
        self.tick_count = 0
        self.now_us = 0
        self._prev_us = -1
        self.errors = 0
        self.last_error = None
        cfg = config_mod.Config()
        config_error = None
        if store is not None:
            try:
                data = store.load()
                if data is not None:
                    cfg = config_mod.unpack(data)
            except Exception as e:
                config_error = e
                cfg = config_mod.Config()
        self.config = cfg
        self.config_error = config_error
        self.motors = c610.MotorArray(cfg.zero_offset)
        self.safety = safety.Safety(cfg)
        self.safety.motors = self.motors       # (ARM reads the lost turn counts)
        if config_error is not None:
            self.safety.latch(safety.STATUS_CONFIG_ERROR)
        self.estimator = Mahony()
        self.link = Link(host, self, board, FIRMWARE_VERSION)
        # float state the kernels write in place (``kernels``: no float objects per tick)
        self.tau = array("d", bytearray(8 * NJ))
        self._imu = [0.0] * 6
        self._zero_frame = c610.pack_command(0, 0, 0, 0)
        self.current_cmd = array("d", bytearray(8 * NJ))
        self._scale = array("d", (1.0, 1.0, 1.0, 1.0))
        self._frames = [(bytearray(8), bytearray(8)) for _ in self.buses]
        m = self.motors
        self.link.bind_telemetry(m.q, m.dq, m.current, self.tau, self.estimator.q, self._imu,
                                 m.fb_received, m.fb_missing)
        self._imu_dt_us = 0
        self._imu_step_us = 0             # the step that _imu_step_s holds
        self._imu_step_s = 0.0
        self._unseen = (1 << NJ) - 1
        zeros = (0.0,) * NJ
        self._t_tau = zeros
        self._p_q = self._p_dq = self._p_kp = self._p_kd = self._p_ff = zeros
        self._c_kp = self._c_kd = zeros
        self._c_c0 = array("d", bytearray(8 * NJ))
        self._refresh_command_bounds()
        self._telemetry_left = 0
        self._tick_us_max = 0

    # ---- public state -------------------------------------------------------------
    @property
    def mode(self):
        return self.safety.mode

    @property
    def status(self):
        return self.safety.status

    @property
    def session(self):
        """True while a host session is open (``safety.session``; read by the link)."""
        return self.safety.session

    def report_tick_us(self, us):
        """The board loop reports how long a tick took (TELEMETRY.tick_us_max)."""
        if us > self._tick_us_max:
            self._tick_us_max = us if us < 65535 else 65535

    # ---- the tick -----------------------------------------------------------------
    def tick(self, now_us):
        """One control step at time ``now_us`` (microseconds). Never raises."""
        try:
            self._tick(now_us)
        except Exception as e:  # latch, never propagate
            self._fail(e)

    def _fail(self, e):
        """Latch INTERNAL_ERROR, disarm, zero current; must not raise (even out of memory)."""
        try:
            self.errors += 1
            self.safety.internal_error()
        except Exception:
            pass
        try:
            cur = self.current_cmd
            tau = self.tau
            for j in range(NJ):
                cur[j] = 0.0
                tau[j] = 0.0
        except Exception:
            pass
        zero = self._zero_frame
        for bus in self.buses:
            try:
                bus.send(0x200, zero)
            except Exception:
                pass
            try:
                bus.send(0x1FF, zero)
            except Exception:
                pass
        try:
            self.last_error = "%s: %s" % (type(e).__name__, e)
        except Exception:
            self.last_error = None
        try:
            self._emit_faults()
        except Exception:
            pass

    @micropython.native
    def _tick(self, now_us):
        prev = self._prev_us
        dt = 0 if prev < 0 else (now_us - prev) & _TIME_MASK
        self._prev_us = now_us
        self.now_us = now_us
        n = self.tick_count + 1
        self.tick_count = n
        guard = self.safety                # the safety state machine
        guard.tick = n
        motors = self.motors

        # 1. CAN feedback (a bus with recv_into hands over its frames in one call); the
        # decoder times each joint's frames by this tick's clock (turn prediction)
        motors.now_us = now_us
        b = 0
        into = self._recv_into
        rx = self._rx_frames
        for bus in self.buses:
            ri = into[b]
            if ri is None:
                motors.drain(b, bus, _MAX_FRAMES_PER_BUS)
            else:
                motors.apply_frames(b, rx, ri(rx, _MAX_FRAMES_PER_BUS))
            b += 1
        fresh = motors.fresh              # (motors.take_fresh(), inlined)
        motors.fresh = 0
        if self._unseen:
            self._unseen &= ~fresh

        # 2. IMU + attitude
        imu = self.imu
        if imu is not None:
            self._imu_dt_us += dt
            buf = self._imu
            ok = imu.read(buf)
            finite = True
            if ok:
                finite = (-1e9 < buf[0] < 1e9 and -1e9 < buf[1] < 1e9 and -1e9 < buf[2] < 1e9
                          and -1e9 < buf[3] < 1e9 and -1e9 < buf[4] < 1e9
                          and -1e9 < buf[5] < 1e9)      # NaN fails every comparison
                if finite:
                    est = self.estimator
                    if est.initialised:
                        d = self._imu_dt_us
                        if d > 50000:
                            d = 50000
                        if d != self._imu_step_us:    # (a new step: a new float)
                            self._imu_step_us = d
                            self._imu_step_s = d * 1e-6
                        kernels.attitude_update(est.q, est.bias, buf, est.kp, est.ki,
                                                self._imu_step_s, _ATTITUDE_LIMITS)
                        est.samples += 1
                    else:
                        est.init_from_accel(buf[3], buf[4], buf[5])
                    self._imu_dt_us = 0
            if ok and finite:
                guard.imu_age_us = 0           # (guard.imu_sample's common case, inlined)
            else:
                guard.imu_sample(dt, ok, finite)

        # 3. host frames; the session ends when the board reports the host gone (checked
        # every HOST_CHECK_TICKS ticks) or no intact frame came for watchdog_timeout_ms
        hc = self._host_connected
        if hc is not None:
            k = self._host_check_left - 1
            if k <= 0:
                k = HOST_CHECK_TICKS
                c = hc()
                if c is not None:
                    if self._host_was_connected and not c and guard.session:
                        guard.end_session(safety.SESSION_DISCONNECTED)
                    self._host_was_connected = c
            self._host_check_left = k
        if self.link.poll():
            guard.host_quiet_us = 0
        elif guard.session:
            a = guard.host_quiet_us + dt
            guard.host_quiet_us = a
            if a > self.config.watchdog_timeout_ms * 1000:
                guard.end_session(safety.SESSION_SILENT)

        # 4. timers and monitors
        guard.update(dt, motors, fresh)

        # 5. control
        mode = guard.mode
        tau = self.tau
        cur = self.current_cmd
        if mode == MODE_IDLE:
            for j in range(NJ):
                tau[j] = 0.0
                cur[j] = 0.0
        else:
            q = motors.q
            dq = motors.dq
            if mode == MODE_CARTESIAN_IMPEDANCE:
                kernels.cartesian_impedance(q, dq, self._c_c0, self._c_kp, self._c_kd,
                                            _GEOMETRY, tau)
            elif mode == MODE_JOINT_PD:
                kernels.joint_pd(q, dq, self._p_q, self._p_dq, self._p_kp, self._p_kd,
                                 self._p_ff, tau)
            elif mode == MODE_TORQUE:
                kernels.torque(self._t_tau, tau)
            else:
                kernels.damping(dq, self.config.damping_kd, tau)
            if mode >= MODE_TORQUE:
                cfg = self.config
                beyond = kernels.limit_positions(q, dq, cfg.q_min, cfg.q_max, _LIMIT_K,
                                                 _LIMIT_D, tau)
                if beyond:
                    for j in range(NJ):
                        if (beyond >> j) & 1:
                            guard.latch(safety.STATUS_POSITION_LIMIT, j, q[j])
            bad = guard.missing | self._unseen
            if bad:
                for j in range(NJ):
                    if (bad >> j) & 1:
                        tau[j] = 0.0
            sat = kernels.all_currents(tau, dq, guard.i_lim, _MODEL, cur, self._scale)
            if sat:
                # latch() is a no-op for a leg already reported while the bit is set
                # (the common case of a leg that stays saturated): skip the call then.
                reported = guard.joint_masks[_IDX_LEG_SATURATED] if (
                    guard.status & safety.STATUS_LEG_SATURATED) else 0
                for leg in range(4):
                    if (sat >> leg) & 1 and not (reported >> (3 * leg)) & 1:
                        guard.latch(safety.STATUS_LEG_SATURATED, 3 * leg, self._scale[leg])
            if bad:
                for j in range(NJ):
                    if (bad >> j) & 1:
                        cur[j] = 0.0

        # 6. C610 command frames
        failed = -1
        b = 0
        frames = self._frames
        k_ma = motors.k_ma
        for bus in self.buses:
            lo, hi = frames[b]
            kernels.command_frames_into(cur, k_ma, b, lo, hi)
            try:
                if not bus.send(0x200, lo):
                    failed = b
                if not bus.send(0x1FF, hi):
                    failed = b
            except Exception:
                failed = b
            b += 1
        if failed < 0:
            guard.tx_fail_us = 0               # (guard.tx_result's common case, inlined)
        else:
            guard.tx_result(dt, failed)

        # 7. reports
        if guard.fq_n:
            self._emit_faults()
        left = self._telemetry_left - 1
        if left <= 0:
            self.link.send_telemetry(n, now_us, guard.mode, guard.status, self._tick_us_max,
                                     motors.turn_ambiguous)
            self._tick_us_max = 0
            left = self.config.telemetry_decimation
        self._telemetry_left = left

    def _emit_faults(self):
        s = self.safety
        n = s.take_faults()
        link = self.link
        for k in range(n):
            link.send_fault(s.fq_code[k], s.fq_joint[k], s.fq_value[k], s.fq_tick[k])

    # ---- link handler ---------------------------------------------------------------
    def on_hello(self, accepted):
        # Take the board's pending connect/disconnect news first: a disconnect that
        # happened before this HELLO (a previous client that closed the port) must not
        # end the session this HELLO opens at the next periodic check.
        hc = self._host_connected
        if hc is not None:
            try:
                c = hc()
            except Exception:
                c = None
            if c is not None:
                self._host_was_connected = c
        self.safety.hello(accepted)

    def on_arm(self, msg):
        s = self.safety
        was = s.armed
        code, detail = s.arm(self._unseen)
        if code == ERR_OK and not was:
            zeros = (0.0,) * NJ
            self._t_tau = zeros
            self._p_q = self._p_dq = self._p_kp = self._p_kd = self._p_ff = zeros
            self._c_kp = self._c_kd = zeros
            for j in range(NJ):
                self._c_c0[j] = 0.0
        return code, detail

    def on_disarm(self, msg):
        s = self.safety
        s.disarm()
        s.end_session(safety.SESSION_DISARM)     # the next ARM needs a HELLO
        return ERR_OK, ""

    def on_estop(self, msg):
        self.safety.trigger_estop()
        return ERR_OK, ""

    def on_clear_estop(self, msg):
        self.safety.clear_estop()
        return ERR_OK, ""

    def on_set_config(self, msg):
        bad = config_mod.check_persist(msg.persist)
        if bad is not None:
            return ERR_OUT_OF_RANGE, bad
        new = self.config.copy().set_from(msg)
        err = new.check()
        if err is not None:
            return ERR_OUT_OF_RANGE, err.detail
        if self.safety.armed and new.zero_offset != self.config.zero_offset:
            return ERR_WRONG_STATE, "zero_offset change while armed"
        if msg.persist:
            if self.store is None:
                return ERR_WRONG_STATE, "persist=1 but no config store"
            try:
                ok = self.store.save(new.pack())
            except Exception:
                ok = False
            if not ok:
                self.safety.latch(safety.STATUS_CONFIG_ERROR)
                return ERR_BUSY, "persist: config store write failed"
        self.apply_config(new)
        return ERR_OK, ""

    def apply_config(self, new):
        """Put a validated Config in force (also used by tests and the emulator)."""
        new.validate()
        self.config = new
        self.safety.config = new
        self.safety.refresh_limits()
        self.motors.rehome(new.zero_offset)     # (a changed offset re-homes its joint)
        self._refresh_command_bounds()
        if self._telemetry_left > new.telemetry_decimation:
            self._telemetry_left = new.telemetry_decimation

    def _refresh_command_bounds(self):
        """The accept bounds of JOINT_PD and CARTESIAN_IMPEDANCE values from the config in
        force (joint limits, gain caps)."""
        cfg = self.config
        self._jpd_lo, self._jpd_hi = command_bounds(_CODEC_JPD, {
            "q_ref": (cfg.q_min, cfg.q_max), "dq_ref": (-DQ_REF_MAX_RAD_S, DQ_REF_MAX_RAD_S),
            "kp": (0.0, cfg.kp_max), "kd": (0.0, cfg.kd_max),
            "tau_ff": (-TAU_CMD_MAX_NM, TAU_CMD_MAX_NM)})
        # (reach: every foot inside its box, REACH_BOX_HALF_M, is within reach)
        self._cart_lo, self._cart_hi = command_bounds(_CODEC_CART, {
            "r_ref": (_REACH_BOX_LO, _REACH_BOX_HI), "v_ref": (-V_REF_MAX_M_S, V_REF_MAX_M_S),
            "f_ff": (-F_FF_MAX_N, F_FF_MAX_N), "kp": (0.0, cfg.cart_kp_max),
            "kd": (0.0, cfg.cart_kd_max)})

    @micropython.native
    def on_command(self, msg):
        """A motion command decoded by the link (``link.DecodedCommand``): checked, then put
        in force (``msg.accept()``) or refused with (code, detail), the previous command
        staying in force untouched."""
        s = self.safety
        if s.estop or not s.armed:
            return s.command_allowed()
        mid = msg.msg_id
        # The common case, a valid command, is accepted by the one-pass bounds test;
        # anything else takes the exact per-field scans, which find and describe the first
        # violation (or accept: a NaN fails the quick test but is outside no bound of the
        # scans; NaN/inf never get here, the link refuses them).
        if mid == _ID_CART:
            if _first_value_outside(msg.values, self._cart_lo, self._cart_hi, msg.nvalues) >= 0:
                r = self._cart_violation(msg)
                if r is not None:
                    return r
            kp = msg.kp
            kd = msg.kd
            kernels.cartesian_prepare(msg.r_ref, msg.v_ref, msg.f_ff, kp, kd, _ORIGINS,
                                      self._c_c0)
            msg.accept()
            self._c_kp = kp
            self._c_kd = kd
            s.command_accepted(MODE_CARTESIAN_IMPEDANCE)
            return _ACCEPTED
        if mid == _ID_JPD:
            qr = msg.q_ref
            if _first_value_outside(msg.values, self._jpd_lo, self._jpd_hi, msg.nvalues) >= 0:
                r = self._jpd_violation(msg)
                if r is not None:
                    return r
                # valid, some q_ref maybe within the tolerance beyond a limit: the limit
                # (written only now, after every check passed)
                cfg = self.config
                _clamp_into(qr, cfg.q_min, cfg.q_max, qr)
            msg.accept()
            self._p_q = qr
            self._p_dq = msg.dq_ref
            self._p_kp = msg.kp
            self._p_kd = msg.kd
            self._p_ff = msg.tau_ff
            s.command_accepted(MODE_JOINT_PD)
            return _ACCEPTED
        t = msg.tau
        if _first_value_outside(msg.values, _TORQUE_LO, _TORQUE_HI, msg.nvalues) >= 0:
            r = _range_detail("tau", t, -TAU_CMD_MAX_NM, TAU_CMD_MAX_NM)
            if r is not None:
                return r
        msg.accept()
        self._t_tau = t
        s.command_accepted(MODE_TORQUE)
        return _ACCEPTED

    def _jpd_violation(self, msg):
        """The NACK (code, detail) of the first out-of-range JOINT_PD value, or None. A
        q_ref at most Q_LIMIT_TOLERANCE_RAD beyond its limit is no violation (on_command
        clamps it to the limit)."""
        cfg = self.config
        qr = msg.q_ref
        i = _first_outside_per(qr, cfg.q_min, cfg.q_max, Q_LIMIT_TOLERANCE_RAD)
        if i >= 0:
            x = qr[i]
            if x < cfg.q_min[i]:
                return _bad("q_ref", i, x, "< q_min %s" % config_mod.fmt_value(cfg.q_min[i]))
            return _bad("q_ref", i, x, "> q_max %s" % config_mod.fmt_value(cfg.q_max[i]))
        return (_range_detail("dq_ref", msg.dq_ref, -DQ_REF_MAX_RAD_S, DQ_REF_MAX_RAD_S)
                or _range_detail("kp", msg.kp, 0.0, cfg.kp_max)
                or _range_detail("kd", msg.kd, 0.0, cfg.kd_max)
                or _range_detail("tau_ff", msg.tau_ff, -TAU_CMD_MAX_NM, TAU_CMD_MAX_NM))

    def _cart_violation(self, msg):
        """The NACK (code, detail) of the first out-of-range CARTESIAN_IMPEDANCE value
        (foot reach first), or None."""
        cfg = self.config
        rr = msg.r_ref
        origins = robot.LEG_ORIGINS_M
        lim2 = FOOT_REACH_MAX_M * FOOT_REACH_MAX_M
        for leg in range(4):
            o = origins[leg]
            b = 3 * leg
            dx = rr[b] - o[0]
            dy = rr[b + 1] - o[1]
            dz = rr[b + 2] - o[2]
            d2 = dx * dx + dy * dy + dz * dz
            if d2 > lim2:
                return ERR_OUT_OF_RANGE, "r_ref[%d]: reach %.3g m > %.3g" % (
                    b, math.sqrt(d2), FOOT_REACH_MAX_M)
        return (_range_detail("v_ref", msg.v_ref, -V_REF_MAX_M_S, V_REF_MAX_M_S)
                or _range_detail("f_ff", msg.f_ff, -F_FF_MAX_N, F_FF_MAX_N)
                or _range_detail("kp", msg.kp, 0.0, cfg.cart_kp_max)
                or _range_detail("kd", msg.kd, 0.0, cfg.cart_kd_max))
