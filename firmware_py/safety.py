"""Safety state machine of the firmware: arming, watchdog, e-stop, limits, faults (portable).

State: ``armed``, ``estop`` (latched), ``mode`` (protocol.schema MODE_*), ``status``
(STATUS_* bits) and a queue of FAULT reports. Rules (defaults from ``firmware_py.config``):

- Disarmed means zero current from any host command: only IDLE (zero current) and DAMPING
  (joint damping) run while disarmed, and motion commands are NACKed (WRONG_STATE).
- ``ARM`` needs a session (an accepted HELLO from the current client), no e-stop latch and
  fresh feedback from all 12 motors; it clears the latched fault bits and enters DAMPING
  (armed) until a valid motion command selects its mode. A mode changes only with a valid
  command for it, carrying its targets.
- A session ends (``end_session``; disarming if armed) on DISARM, on the watchdog trip,
  when no intact host frame arrived for ``watchdog_timeout_ms`` (the host is gone, or
  another client took the port), when the board reports the host disconnected (USB DTR
  drop, a pty whose client closed: ``host.connected()``), and on a refused HELLO. The next
  client, or the same one, must HELLO again before ARM: a client that never sent HELLO
  cannot ARM, so it cannot command. (Armed implies a session.)
- ``DISARM``, the command watchdog (no valid motion command for ``watchdog_timeout_ms``
  while armed; WATCHDOG fault), lost feedback (FEEDBACK_LOST, naming the joint), a HELLO
  while armed, and CAN transmit failing for ``feedback_timeout_ms``: disarm, DAMPING for
  ``damping_timeout_ms``, then IDLE.
- ``ESTOP``: disarm and zero current from the same tick (IDLE); latched until
  ``CLEAR_ESTOP``, and ``ARM`` is needed after that.
- Measured current above ``current_limit_a`` + 1.5 A for 10 consecutive frames of a motor
  (the ESC not following its set-point): CURRENT_LIMIT fault, disarm, IDLE.
- Internal error (an exception in the tick): INTERNAL_ERROR, disarm, IDLE.
- From the feedback decoder (``c610``): a rotor turn that a feedback gap leaves
  undeterminable (TURN_COUNT_LOST, naming the joint) and a stuck encoder (ENCODER_STUCK,
  which loses the turn count too): disarm, DAMPING, then IDLE; ARM is refused while a
  joint's turn count is lost ("joint 4 turn count lost: rehome"), until a SET_CONFIG
  changes that joint's zero offset (``MotorArray.rehome``).
- Non-disarming faults: POSITION_LIMIT (a joint beyond its limit; the torque pushing it
  further out is removed and a restoring spring-damper acts), THERMAL_LIMIT (I^2t state
  above the continuous rating, sampled every 8 ticks; that motor is derated to the continuous current until
  it cools to 80 % of it), LEG_SATURATED (a leg's torques were scaled to fit the current
  limit), IMU_ERROR (no IMU sample for 100 ms, or a non-finite one), CAN_TX_ERROR (a CAN
  send refused), CONFIG_ERROR (the stored configuration was unusable, defaults in force,
  or a persist failed), CAN_LOSS (a bus missed more than CAN_LOSS_PERCENT of its feedback
  frames over CAN_LOSS_WINDOW_US).

Every fault sets its STATUS bit and queues one FAULT (code = bit index, joint or -1, the
value that tripped it in SI units, tick); joint faults report once per joint. Fault bits
stay latched until the next successful ARM (ESTOP: until CLEAR_ESTOP).
"""
from array import array

from firmware_py import actuator, robot
from protocol import schema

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

STATUS_ARMED = const(1)
STATUS_ESTOP = const(2)
STATUS_WATCHDOG = const(4)
STATUS_FEEDBACK_LOST = const(8)
STATUS_POSITION_LIMIT = const(16)
STATUS_CURRENT_LIMIT = const(32)
STATUS_THERMAL_LIMIT = const(64)
STATUS_INTERNAL_ERROR = const(128)
STATUS_IMU_ERROR = const(256)
STATUS_LEG_SATURATED = const(512)
STATUS_CAN_TX_ERROR = const(1024)
STATUS_CONFIG_ERROR = const(2048)
STATUS_TURN_COUNT_LOST = const(4096)
STATUS_ENCODER_STUCK = const(8192)
STATUS_CAN_LOSS = const(16384)
FAULT_BITS = const(0x7FFC)         # every bit above ARMED | ESTOP

# Why there is no session (``Safety.session_end``; ARM's NACK detail, <= 32 bytes).
SESSION_NEVER = "no session: send HELLO first"
SESSION_DISARM = "no session (DISARM): send HELLO"
SESSION_WATCHDOG = "no session (watchdog): HELLO"
SESSION_SILENT = "no session (host silent): HELLO"
SESSION_DISCONNECTED = "no session (disconnect): HELLO"
SESSION_REFUSED = "no session (HELLO refused)"

ERR_OK = const(0)
ERR_WRONG_STATE = const(2)

NJ = const(12)
_AGE_CAP_US = const(100000000)

# Position limit reaction beyond q_min / q_max.
LIMIT_STIFFNESS_NM_PER_RAD = 5.0
LIMIT_DAMPING_NM_S_PER_RAD = 0.05
# Over-current detection on the measured current.
OVERCURRENT_MARGIN_A = 1.5
OVERCURRENT_FRAMES = const(10)
# I^2t thermal model: first-order filter of i^2 with this time constant; trip at the
# square of the continuous current, release at RELEASE times that.
THERMAL_TAU_S = 30.0
THERMAL_TRIP_A2 = actuator.CONTINUOUS_CURRENT_A ** 2
THERMAL_RELEASE = 0.8
_THERMAL_RELEASE_A2 = THERMAL_RELEASE * THERMAL_TRIP_A2
THERMAL_EVERY = const(8)
IMU_TIMEOUT_US = const(100000)
FAULT_QUEUE = const(32)
# CAN loss: over each window, a bus whose missing feedback frames exceed this share of the
# frames expected (received + missing) latches CAN_LOSS (not disarming).
CAN_LOSS_WINDOW_US = const(200000)
CAN_LOSS_PERCENT = const(5)

for _name, _bit in schema.STATUS_BITS:
    assert globals()["STATUS_" + _name] == _bit, _name
del _name, _bit


def bit_index(bit):
    n = 0
    while bit > 1:
        bit >>= 1
        n += 1
    return n


class Safety:
    """The state machine; ``config`` is read each tick (a new Config may replace it)."""

    def __init__(self, config):
        self.config = config
        self.status = 0
        self.armed = False
        self.estop = False
        self.mode = MODE_IDLE
        self.session = False              # an accepted HELLO from the current client
        self.session_end = SESSION_NEVER  # why there is none (ARM's NACK detail)
        self.host_quiet_us = 0            # session: time since the last intact host frame
        self.tick = 0
        self.damping_left_us = 0
        self.cmd_age_us = 0
        self.fb_age_us = [0] * NJ
        self.missing = 0                  # bit mask: feedback older than the timeout
        self.joint_masks = [0] * 16       # per fault bit index: joints reported
        self.i2t = array("d", [0.0] * NJ)  # A^2
        self._over_for = None             # the current limit _over_lim / _over_neg are of
        self._over_lim = 0.0
        self._over_neg = 0.0
        from firmware_py import kernels   # (kernels imports this module)
        self._outside_band = kernels.outside_band
        self._thermal_update = kernels.thermal_update
        self.derated = 0                  # bit mask
        self.i_lim = [config.current_limit_a] * NJ
        self.over_frames = [0] * NJ
        self._over_any = False            # some over_frames count is not 0
        self._ages_zero = True            # every fb_age_us is 0
        self._th_dt_us = 0
        self._th_n = 0
        self.imu_age_us = 0
        self.tx_fail_us = 0
        self.fq_code = [0] * FAULT_QUEUE
        self.fq_joint = [0] * FAULT_QUEUE
        self.fq_value = [0.0] * FAULT_QUEUE
        self.fq_tick = [0] * FAULT_QUEUE
        self.fq_n = 0
        self.faults_dropped = 0
        self.motors = None                # c610.MotorArray (the core sets it): turn counts
        self._loss_us = 0
        self._loss_rx = [0, 0]            # fb_received / fb_missing at the window's start
        self._loss_miss = [0, 0]

    # ---- faults -------------------------------------------------------------------
    def latch(self, bit, joint=-1, value=0.0):
        """Set fault ``bit`` and queue a FAULT report unless already reported (per joint
        for joint faults). Returns True if it was new."""
        idx = bit_index(bit)
        if joint >= 0:
            m = self.joint_masks[idx]
            jb = 1 << joint
            if (m & jb) and (self.status & bit):
                return False
            self.joint_masks[idx] = m | jb
        elif self.status & bit:
            return False
        self.status |= bit
        n = self.fq_n
        if n < FAULT_QUEUE:
            self.fq_code[n] = idx
            self.fq_joint[n] = joint
            self.fq_value[n] = value
            self.fq_tick[n] = self.tick
            self.fq_n = n + 1
        else:
            self.faults_dropped += 1
        return True

    def _clear_faults(self):
        self.status &= ~FAULT_BITS
        for i in range(16):
            self.joint_masks[i] = 0
        d = self.derated
        if d:
            # still hot: keep the bit (no new report)
            self.status |= STATUS_THERMAL_LIMIT
            self.joint_masks[bit_index(STATUS_THERMAL_LIMIT)] = d

    # ---- transitions --------------------------------------------------------------
    def arm(self, unseen=0):
        """ARM request: (code, detail). ``unseen``: mask of motors that never reported."""
        if self.estop:
            return ERR_WRONG_STATE, "estop latched: CLEAR_ESTOP first"
        if not self.session:
            return ERR_WRONG_STATE, self.session_end
        bad = self.missing | unseen
        if bad:
            j = 0
            while not (bad >> j) & 1:
                j += 1
            return ERR_WRONG_STATE, "no feedback from joint %d" % j
        lost = self.motors.turn_lost if self.motors is not None else 0
        if lost:
            j = 0
            while not (lost >> j) & 1:
                j += 1
            return ERR_WRONG_STATE, "joint %d turn count lost: rehome" % j
        if self.armed:
            return ERR_OK, ""
        self._clear_faults()
        self.armed = True
        self.status |= STATUS_ARMED
        self.mode = MODE_DAMPING
        self.cmd_age_us = 0
        self.damping_left_us = 0
        return ERR_OK, ""

    def disarm(self):
        """Leave control: DAMPING for damping_timeout_ms, then IDLE (IDLE under e-stop)."""
        self.armed = False
        self.status &= ~STATUS_ARMED
        if self.estop:
            self.mode = MODE_IDLE
            return
        t = self.config.damping_timeout_ms * 1000
        if t > 0:
            self.mode = MODE_DAMPING
            self.damping_left_us = t
        else:
            self.mode = MODE_IDLE

    def to_idle(self):
        """Disarm straight to IDLE (zero current)."""
        self.armed = False
        self.status &= ~STATUS_ARMED
        self.mode = MODE_IDLE
        self.damping_left_us = 0

    def trigger_estop(self):
        self.estop = True
        self.to_idle()
        self.latch(STATUS_ESTOP)

    def clear_estop(self):
        self.estop = False
        self.status &= ~STATUS_ESTOP
        self.joint_masks[bit_index(STATUS_ESTOP)] = 0
        self.to_idle()

    def internal_error(self):
        self.to_idle()
        self.latch(STATUS_INTERNAL_ERROR)

    def command_allowed(self):
        """(code, detail) for a motion command in the current state."""
        if self.estop:
            return ERR_WRONG_STATE, "estop latched"
        if not self.armed:
            return ERR_WRONG_STATE, "not armed"
        return ERR_OK, ""

    def command_accepted(self, mode):
        """A valid motion command selects its mode and feeds the watchdog."""
        self.mode = mode
        self.cmd_age_us = 0

    def hello(self, accepted):
        """A HELLO: an armed robot disarms (the new host must ARM); ``accepted`` opens a
        new session, a refused HELLO ends the session."""
        if self.armed:
            self.disarm()
        if accepted:
            self.session = True
        else:
            self.end_session(SESSION_REFUSED)

    def end_session(self, why):
        """End the session (``why``: a SESSION_* reason, named in ARM's NACK); an armed
        robot disarms (DAMPING, then IDLE). ARM needs a new HELLO."""
        self.session = False
        self.session_end = why
        if self.armed:
            self.disarm()

    # ---- per tick -----------------------------------------------------------------
    @micropython.native
    def update(self, dt_us, motors, fresh):
        """Timers and monitors, once per tick after feedback: ``fresh`` = mask of joints
        that reported this tick; ``motors`` the c610.MotorArray."""
        cfg = self.config
        fb_to = cfg.feedback_timeout_ms * 1000
        ages = self.fb_age_us
        missing = 0
        if fresh != 0xFFF or not self._ages_zero:     # (all fresh, all ages 0: unchanged)
            for j in range(12):
                if (fresh >> j) & 1:
                    ages[j] = 0
                else:
                    a = ages[j] + dt_us
                    if a > _AGE_CAP_US:
                        a = _AGE_CAP_US
                    ages[j] = a
                    if a > fb_to:
                        missing |= 1 << j
            self._ages_zero = fresh == 0xFFF
        new_lost = missing & ~self.missing
        self.missing = missing
        if new_lost:
            for j in range(12):
                if (new_lost >> j) & 1:
                    self.latch(STATUS_FEEDBACK_LOST, j, ages[j] * 1e-6)
            if self.armed:
                self.disarm()
        if motors.lost_new:
            self._feedback_faults(motors)
        self._loss_us += dt_us
        if self._loss_us >= CAN_LOSS_WINDOW_US:
            self._can_loss(motors)
        # over-current on fresh measurements
        lim = cfg.current_limit_a
        if lim is not self._over_for:           # (the bounds' floats made once per limit)
            self._over_for = lim
            self._over_lim = lim + OVERCURRENT_MARGIN_A
            self._over_neg = -self._over_lim
        over_lim = self._over_lim
        cur = motors.current
        # (no count running and every current within the band: every count stays 0. A NaN
        # fails the test and takes the loop, which leaves its count at 0. One straight-line
        # test: cheaper than max() and min() in both interpreters.)
        if fresh and (self._over_any
                      or self._outside_band(cur, self._over_neg, over_lim, 12)):
            over = self.over_frames
            for j in range(12):
                if (fresh >> j) & 1:
                    c = cur[j]
                    if c > over_lim or c < -over_lim:
                        n = over[j] + 1
                        over[j] = n
                        if n >= OVERCURRENT_FRAMES:
                            if self.latch(STATUS_CURRENT_LIMIT, j, c) or self.mode != MODE_IDLE:
                                self.to_idle()
                    else:
                        over[j] = 0
            self._over_any = max(over) > 0
        # thermal I^2t on the measured current, sampled every THERMAL_EVERY ticks
        self._th_dt_us += dt_us
        self._th_n += 1
        if self._th_n >= THERMAL_EVERY:
            self._thermal(self._th_dt_us, cur, lim)
            self._th_n = 0
            self._th_dt_us = 0
        # watchdog, then the damping countdown (which counts the disarming tick)
        if self.armed:
            a = self.cmd_age_us + dt_us
            if a > _AGE_CAP_US:
                a = _AGE_CAP_US
            self.cmd_age_us = a
            if a > cfg.watchdog_timeout_ms * 1000:
                self.latch(STATUS_WATCHDOG, -1, a * 1e-6)
                self.end_session(SESSION_WATCHDOG)      # (disarms)
        if not self.armed:
            if self.mode == MODE_DAMPING:
                left = self.damping_left_us - dt_us
                self.damping_left_us = left
                if left <= 0:
                    self.mode = MODE_IDLE
                    self.damping_left_us = 0
            elif self.mode != MODE_IDLE:
                self.mode = MODE_IDLE       # never an active mode while disarmed

    def _feedback_faults(self, motors):
        """New events of the feedback decoder: a stuck encoder (ENCODER_STUCK) and a lost
        turn count (TURN_COUNT_LOST; a stuck encoder loses it too) latch naming the joint
        and disarm (DAMPING, then IDLE)."""
        ev = motors.lost_new
        stuck = motors.stuck
        motors.lost_new = 0
        motors.stuck = 0
        for j in range(NJ):
            if (stuck >> j) & 1:
                self.latch(STATUS_ENCODER_STUCK, j, motors.stuck_us[j] * 1e-6)
            if (ev >> j) & 1:
                self.latch(STATUS_TURN_COUNT_LOST, j, motors.lost_us[j] * 1e-6)
        if self.armed:
            self.disarm()

    def _can_loss(self, motors):
        """End of a CAN loss window: CAN_LOSS (joint -1, value = the missing share of the
        worst bus) when a bus missed more than CAN_LOSS_PERCENT of its feedback frames."""
        self._loss_us = 0
        worst = 0.0
        for b in range(2):
            rx = motors.fb_received[b]
            miss = motors.fb_missing[b]
            d_rx = rx - self._loss_rx[b]
            d_miss = miss - self._loss_miss[b]
            self._loss_rx[b] = rx
            self._loss_miss[b] = miss
            if d_miss > 0 and d_miss * 100 > CAN_LOSS_PERCENT * (d_rx + d_miss):
                share = d_miss / (d_rx + d_miss)
                if share > worst:
                    worst = share
        if worst > 0.0:
            self.latch(STATUS_CAN_LOSS, -1, worst)

    def refresh_limits(self):
        """Per-motor current limits from the configuration and the derating state (called
        when the configuration changes; the thermal update keeps them current)."""
        lim = self.config.current_limit_a
        for j in range(NJ):
            if (self.derated >> j) & 1 and lim > actuator.CONTINUOUS_CURRENT_A:
                self.i_lim[j] = actuator.CONTINUOUS_CURRENT_A
            else:
                self.i_lim[j] = lim

    @micropython.native
    def _thermal(self, dt_us, cur, lim):
        k = dt_us * 1e-6 / THERMAL_TAU_S
        x2 = self.i2t
        ilim = self.i_lim
        derated = self.derated
        m = self._thermal_update(cur, x2, k, THERMAL_TRIP_A2, _THERMAL_RELEASE_A2)
        for j in range(12):
            jb = 1 << j
            if derated & jb:
                if (m >> 12) & jb:
                    derated &= ~jb
            elif m & jb:
                derated |= jb
                self.latch(STATUS_THERMAL_LIMIT, j, x2[j] ** 0.5)
            if derated & jb and lim > actuator.CONTINUOUS_CURRENT_A:
                ilim[j] = actuator.CONTINUOUS_CURRENT_A
            else:
                ilim[j] = lim
        self.derated = derated

    def imu_sample(self, dt_us, ok, finite):
        """IMU bookkeeping: ``ok`` a new sample this tick, ``finite`` whether it was."""
        if ok:
            if finite:
                self.imu_age_us = 0
            else:
                self.latch(STATUS_IMU_ERROR, -1, 0.0)
        else:
            a = self.imu_age_us + dt_us
            if a > _AGE_CAP_US:
                a = _AGE_CAP_US
            self.imu_age_us = a
            if a > IMU_TIMEOUT_US:
                self.latch(STATUS_IMU_ERROR, -1, a * 1e-6)

    def tx_result(self, dt_us, failed_bus):
        """CAN transmit outcome of this tick: ``failed_bus`` -1 if all sends succeeded."""
        if failed_bus < 0:
            self.tx_fail_us = 0
            return
        self.latch(STATUS_CAN_TX_ERROR, -1, float(failed_bus))
        self.tx_fail_us += dt_us
        if self.armed and self.tx_fail_us > self.config.feedback_timeout_ms * 1000:
            self.disarm()

    def take_faults(self):
        """Number of queued FAULT reports (read fq_* [0:n]); the queue is then empty."""
        n = self.fq_n
        self.fq_n = 0
        return n


def outside_band(x, lo, hi, n):
    """Bit mask of the ``i < n`` whose ``x[i]`` is not within ``[lo, hi]`` (NaN is
    outside); ``lo`` and ``hi`` are each a number or a sequence of per-element bounds. The
    reference of ``pupper_kernels.outside_band``."""
    lo_each = not isinstance(lo, (int, float))
    hi_each = not isinstance(hi, (int, float))
    mask = 0
    for i in range(n):
        if not ((lo[i] if lo_each else lo) <= x[i] <= (hi[i] if hi_each else hi)):
            mask |= 1 << i
    return mask


def thermal_update(cur, i2t, k, trip, release):
    """One first-order step of the 12 joints' I^2t estimate in place,
    ``i2t += (cur^2 - i2t) k``; returns the mask of joints with ``i2t > trip`` plus the
    mask of those with ``i2t < release`` shifted left by 12 (the reference of
    ``pupper_kernels.thermal_update``)."""
    above = 0
    below = 0
    for j in range(12):
        c = cur[j]
        x = i2t[j] + (c * c - i2t[j]) * k
        i2t[j] = x
        if x > trip:
            above |= 1 << j
        if x < release:
            below |= 1 << j
    return above | (below << 12)
