"""What a trot run records: ``Trajectory`` (one row per controller period), leg odometry
and the attitude helpers both use."""
import math

import numpy as np

from firmware_py import kinematics


def roll_pitch_yaw(quat):
    """(roll, pitch, yaw) rad (ZYX) of a (w, x, y, z) quaternion."""
    w, x, y, z = (float(v) for v in quat)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    return roll, math.asin(s), math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def wrap_angle(a):
    """``a`` (rad) wrapped into -pi..pi."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


_ARRAYS = (("t_s", ()), ("phase", ()), ("cmd", (3,)), ("base_pos", (3,)),
           ("base_vel", (3,)), ("base_quat", (4,)), ("power_w", ()), ("energy_j", ()),
           ("quat", (4,)), ("gyro", (3,)), ("accel", (3,)), ("q", (12,)), ("dq", (12,)),
           ("current_a", (12,)), ("tau_nm", (12,)), ("status", ()), ("odom", (3,)),
           ("contacts", (4,)))
PHASE_STAND = 0
PHASE_TROT = 1


class Trajectory:
    """What ``run_trot`` recorded, one row per controller period.

    Arrays (numpy, after ``run_trot`` returns): ``t_s`` (session time), ``phase``
    (0 stand, 1 trot), ``cmd`` (vx, vy, yaw rate sent to the planner), ground truth
    ``base_pos``, ``base_vel`` (world), ``base_quat``, ``power_w`` (total electrical power of
    the 12 motors) and ``energy_j`` (its positive part integrated) - NaN without a
    simulator -; telemetry ``quat`` (firmware attitude estimate), ``gyro``, ``accel``,
    ``q``, ``dq``, ``current_a``, ``tau_nm``, ``status``; ``odom`` (x, y, yaw from leg
    odometry: stance-foot velocities from the measured joints, rotated by the IMU yaw) and
    ``contacts`` (the planner's). ``modes`` lists the firmware mode name per row.
    Metadata: ``trot_start_s``, ``failed``, ``failure_reason``, ``events`` ([(t, text)]),
    ``faults``, ``nacks``, ``link``, ``gait`` (GaitParams), ``command`` (vx, vy, yaw),
    ``wall_s``, ``energy_j_total`` / ``energy_net_j_total`` (session integrals).
    """

    def __init__(self, gait, command, session_kind):
        self.gait = gait
        self.command = command
        self.session_kind = session_kind
        self._rows = {name: [] for name, _ in _ARRAYS}
        self.modes = []
        self.trot_start_s = None
        self.failed = False
        self.failure_reason = None
        self.events = []
        self.faults = []
        self.nacks = []
        self.link = {}
        self.wall_s = 0.0
        self.energy_j_total = None
        self.energy_net_j_total = None
        self.finished = False

    def _append(self, **row):
        rows = self._rows
        for name, _ in _ARRAYS:
            rows[name].append(row[name])
        self.modes.append(row["mode"])

    def _finish(self):
        for name, shape in _ARRAYS:
            data = self._rows[name]
            arr = np.array(data, dtype=float) if data else np.zeros((0,) + shape)
            setattr(self, name, arr)
        self.finished = True
        del self._rows

    def __len__(self):
        return len(self.t_s) if self.finished else len(self._rows["t_s"])

    # -- derived quantities -------------------------------------------------------------
    @property
    def has_ground_truth(self):
        return len(self) > 0 and bool(np.all(np.isfinite(self.base_pos[:, 0])))

    def trot_slice(self):
        """Index slice of the trot phase."""
        idx = np.nonzero(self.phase == PHASE_TROT)[0]
        return slice(int(idx[0]), int(idx[-1]) + 1) if len(idx) else slice(0, 0)

    def position(self):
        """(N, 2) x, y: ground truth if there is one, else leg odometry."""
        return self.base_pos[:, :2] if self.has_ground_truth else self.odom[:, :2]

    def _trot_span(self):
        """(first, last) row of the trot, the first being the last row before it (the robot
        standing at the start) when there is one."""
        sl = self.trot_slice()
        if sl.stop <= sl.start:
            return None
        return max(0, sl.start - 1), sl.stop - 1

    def forward_distance_m(self):
        """Forward (x) distance covered during the trot (ground truth, else odometry)."""
        span = self._trot_span()
        if span is None:
            return 0.0
        p = self.position()
        return float(p[span[1], 0] - p[span[0], 0])

    def trot_seconds(self):
        """Time from the trot's start to its last row."""
        span = self._trot_span()
        if span is None:
            return 0.0
        return float(self.t_s[span[1]] - (self.trot_start_s if self.trot_start_s is not None
                                          else self.t_s[span[0]]))

    def average_speed_m_s(self):
        d = self.trot_seconds()
        return self.forward_distance_m() / d if d > 0 else 0.0

    def speed_m_s(self, window_s=0.2):
        """Forward speed over time: a centred finite difference over ``window_s``."""
        p = self.position()[:, 0]
        t = self.t_s
        if len(t) < 3:
            return np.zeros(len(t))
        k = max(1, int(round(window_s / max(1e-6, float(np.median(np.diff(t)))) / 2)))
        out = np.zeros(len(t))
        for i in range(len(t)):
            a, b = max(0, i - k), min(len(t) - 1, i + k)
            out[i] = (p[b] - p[a]) / (t[b] - t[a]) if t[b] > t[a] else 0.0
        return out

    def to_dict(self, every=1):
        """JSON-friendly dict (arrays as lists, every ``every``-th row)."""
        d = {"gait": self.gait.to_dict(), "command": list(self.command),
             "session": self.session_kind, "trot_start_s": self.trot_start_s,
             "failed": self.failed, "failure_reason": self.failure_reason,
             "events": [[t, e] for t, e in self.events], "faults": self.faults,
             "nacks": self.nacks, "link": self.link, "wall_s": self.wall_s,
             "energy_j_total": self.energy_j_total, "modes": self.modes[::every]}
        for name, _ in _ARRAYS:
            a = getattr(self, name)[::every]
            d[name] = np.where(np.isfinite(a), a, np.nan).tolist()
        return d

    def save_npz(self, path):
        np.savez_compressed(path, **{name: getattr(self, name) for name, _ in _ARRAYS})



class LegOdometry:
    """Dead reckoning from the joints: body velocity = -mean of the stance feet's velocity
    (J(q) dq, body frame) rotated by the IMU yaw, integrated. What a real robot knows
    without an external tracker (it drifts with foot slip)."""

    def __init__(self):
        self.x = 0.0
        self.y = 0.0
        self.yaw0 = None
        self._fk = [0.0] * 12

    def update(self, q, dq, contacts, yaw, dt):
        if self.yaw0 is None:
            self.yaw0 = yaw
        fk = self._fk
        vx = vy = 0.0
        n = 0
        for leg in range(4):
            if not contacts[leg]:
                continue
            b = 3 * leg
            kinematics.leg_fk_jac(leg, q[b], q[b + 1], q[b + 2], fk)
            d0, d1, d2 = dq[b], dq[b + 1], dq[b + 2]
            vx -= fk[3] * d0 + fk[4] * d1 + fk[5] * d2
            vy -= fk[6] * d0 + fk[7] * d1 + fk[8] * d2
            n += 1
        if n:
            vx /= n
            vy /= n
        a = wrap_angle(yaw - self.yaw0)
        c, s = math.cos(a), math.sin(a)
        self.x += (c * vx - s * vy) * dt
        self.y += (s * vx + c * vy) * dt
        return self.x, self.y, a

