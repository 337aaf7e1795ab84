"""Attitude estimator: Mahony's complementary filter on SO(3), quaternion form (portable).

The quaternion (w, x, y, z) rotates body to world (world z up). Each IMU sample (gyro in
rad/s and accelerometer specific force in m/s^2, body frame; level and at rest the
accelerometer reads (0, 0, +g)) updates it:

    v     = R^T (0, 0, 1)                  predicted "up" in the body frame
    e     = (a / |a|) x v                  attitude error seen by the accelerometer
    b_i  += -ki e dt                       integral term (estimates gyro bias), only while
                                           |e| < 0.1 rad (anti-windup), |b_i| <= 0.2 rad/s
    w'    = gyro + kp e - b_i
    q    += 0.5 q (x) (0, w') dt, normalised

The accelerometer correction is skipped while |a| is outside [0.5 g, 1.5 g] (strong
linear acceleration). Roll and pitch are observable and converge (time constant about
1/kp = 0.5 s; the bias estimate settles in about 6 s); yaw is not (no magnetometer): a yaw-rate bias makes yaw drift at that rate, while
roll/pitch errors stay bounded and the integral term removes their bias offset.
"""
import math
from array import array

try:
    import micropython
except ImportError:
    from protocol import _mpshim as micropython

G = 9.80665
KP_DEFAULT = 2.0
KI_DEFAULT = 0.3
E_INTEGRATE_MAX = 0.1          # rad: integrate only small errors (anti-windup)
BIAS_MAX_RAD_S = 0.2
_E_INT2 = E_INTEGRATE_MAX * E_INTEGRATE_MAX
_sqrt = math.sqrt
_A_MIN2 = (0.5 * G) ** 2
_A_MAX2 = (1.5 * G) ** 2
# The limits as ``attitude_update`` takes them: (|a|^2 lower and upper bound of an
# accelerometer correction, |e|^2 bound of integration, |bias| bound).
LIMITS = (_A_MIN2, _A_MAX2, _E_INT2, BIAS_MAX_RAD_S)


def _clamp_bias(b):
    if b > BIAS_MAX_RAD_S:
        return BIAS_MAX_RAD_S
    if b < -BIAS_MAX_RAD_S:
        return -BIAS_MAX_RAD_S
    return b


@micropython.native
def attitude_update(q, bias, imu, kp, ki, dt, limits):
    """One Mahony step (module doc) in place: ``q`` (w, x, y, z) and ``bias`` (3) updated
    from ``imu`` (gyro rad/s, accel m/s^2: 6 values) over ``dt`` (s), with gains ``kp``,
    ``ki`` and ``limits`` (``LIMITS``)."""
    qw = q[0]
    qx = q[1]
    qy = q[2]
    qz = q[3]
    gx = imu[0]
    gy = imu[1]
    gz = imu[2]
    ax = imu[3]
    ay = imu[4]
    az = imu[5]
    a2 = ax * ax + ay * ay + az * az
    if limits[0] < a2 < limits[1]:
        inv = 1.0 / _sqrt(a2)
        ax *= inv
        ay *= inv
        az *= inv
        # Third row of R (body -> world) = world z axis in the body frame.
        vx = 2.0 * (qx * qz - qw * qy)
        vy = 2.0 * (qw * qx + qy * qz)
        vz = qw * qw - qx * qx - qy * qy + qz * qz
        ex = ay * vz - az * vy
        ey = az * vx - ax * vz
        ez = ax * vy - ay * vx
        if ki > 0.0 and ex * ex + ey * ey + ez * ez < limits[2]:
            k = ki * dt
            bm = limits[3]                    # (_clamp_bias, inlined)
            x = bias[0] - k * ex
            bias[0] = bm if x > bm else (-bm if x < -bm else x)
            x = bias[1] - k * ey
            bias[1] = bm if x > bm else (-bm if x < -bm else x)
            x = bias[2] - k * ez
            bias[2] = bm if x > bm else (-bm if x < -bm else x)
        gx += kp * ex - bias[0]
        gy += kp * ey - bias[1]
        gz += kp * ez - bias[2]
    else:
        gx -= bias[0]
        gy -= bias[1]
        gz -= bias[2]
    h = 0.5 * dt
    gx *= h
    gy *= h
    gz *= h
    nw = qw - qx * gx - qy * gy - qz * gz
    nx = qx + qw * gx + qy * gz - qz * gy
    ny = qy + qw * gy - qx * gz + qz * gx
    nz = qz + qw * gz + qx * gy - qy * gx
    inv = 1.0 / _sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
    q[0] = nw * inv
    q[1] = nx * inv
    q[2] = ny * inv
    q[3] = nz * inv


class Mahony:
    """Mahony filter state: ``q`` (array('d') w, x, y, z), integral ``bias`` (array('d'),
    rad/s, estimated gyro bias), gains ``kp`` (1/s) and ``ki`` (1/s^2)."""

    def __init__(self, kp=KP_DEFAULT, ki=KI_DEFAULT):
        self.kp = kp
        self.ki = ki
        self.q = array("d", (1.0, 0.0, 0.0, 0.0))
        self.bias = array("d", (0.0, 0.0, 0.0))
        self._sample = [0.0] * 6
        self.initialised = False
        self.samples = 0

    def reset(self, w=1.0, x=0.0, y=0.0, z=0.0):
        n = math.sqrt(w * w + x * x + y * y + z * z)
        q = self.q
        q[0] = w / n
        q[1] = x / n
        q[2] = y / n
        q[3] = z / n
        b = self.bias
        b[0] = b[1] = b[2] = 0.0
        self.initialised = True

    def init_from_accel(self, ax, ay, az):
        """Set roll and pitch from a gravity reading (yaw 0); a sample that is not one
        (|a| outside 0.5..1.5 g: free fall, a shock) is ignored (still uninitialised)."""
        n2 = ax * ax + ay * ay + az * az
        if n2 < _A_MIN2 or n2 > _A_MAX2:
            return
        roll = math.atan2(ay, az)
        pitch = math.atan2(-ax, math.sqrt(ay * ay + az * az))
        cr = math.cos(0.5 * roll)
        sr = math.sin(0.5 * roll)
        cp = math.cos(0.5 * pitch)
        sp = math.sin(0.5 * pitch)
        # q = Rz(0) Ry(pitch) Rx(roll)
        self.reset(cr * cp, sr * cp, cr * sp, -sr * sp)

    def update(self, gx, gy, gz, ax, ay, az, dt):
        """One sample: gyro (rad/s), accel (m/s^2), dt (s) (``attitude_update`` on this
        filter's state). Returns nothing."""
        imu = self._sample
        imu[0] = gx
        imu[1] = gy
        imu[2] = gz
        imu[3] = ax
        imu[4] = ay
        imu[5] = az
        attitude_update(self.q, self.bias, imu, self.kp, self.ki, dt, LIMITS)
        self.samples += 1

    def roll_pitch_yaw(self):
        """(roll, pitch, yaw) in rad, ZYX convention."""
        w, x, y, z = self.q
        roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
        s = 2.0 * (w * y - z * x)
        if s > 1.0:
            s = 1.0
        elif s < -1.0:
            s = -1.0
        pitch = math.asin(s)
        yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        return roll, pitch, yaw
