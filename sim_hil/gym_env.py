"""A Gymnasium environment over the lockstep emulator, firmware in the loop: ``Pupper-v0``.

    import gymnasium as gym
    import sim_hil.gym_env                    # registers "Pupper-v0"
    env = gym.make("Pupper-v0")               # TimeLimit of 1000 steps (20 s)
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

Each ``step`` sends one ``JointPDCommand`` through the SDK client (``host_sdk.Pupper`` on the
emulator's lockstep transport, ``sim_hil.sdk_port.lockstep_client``) to the real firmware
core and advances the emulator in lockstep on the transport's clock by
``control_period_s`` (default 0.02 s = 20 firmware ticks of 1 ms): firmware tick (CAN
feedback, safety, joint PD, actuator model, C610 frames), then the plant (CAN timing,
M2006 current loops, MuJoCo). The observation comes from the firmware's TELEMETRY, as a
policy on the robot would see it; reward and termination use the simulator's state.

- **Action** (Box [-1, 1]^12, float32): joint PD position targets as offsets from the
  default standing pose, ``q_ref = q_stand + action_scale_rad * a`` (clipped to the
  firmware's joint limits), with fixed gains ``kp_nm_per_rad``/``kd_nm_s_per_rad``.
- **Observation** (Box, float32, 43 values): ``q`` (12, rad), ``dq`` (12, rad/s), ``quat``
  (4, w x y z, the firmware's attitude estimate), ``gyro`` (3, rad/s, body), previous
  action (12). ``dq`` and ``gyro`` are clipped to the space's bounds.
- **Reward** per step: forward speed (world x displacement of the base over the step /
  period, m/s) minus ``energy_weight`` x electrical power (W, all motors, the actuator
  model's, sampled at the end of the step) minus ``tilt_weight`` x tilt^2 (rad^2, the
  angle between body z and world z).
- **Termination**: a fall (base below ``min_base_height_m`` or tilt above
  ``max_tilt_rad``) or the firmware leaving JOINT_PD (a safety fault). Truncation: the
  ``TimeLimit`` of the registration (``max_episode_steps``).
- **Reset**: a new emulator seeded from the episode seed (boot encoder offsets, CAN
  timing); the robot starts standing, the client connects (HELLO), ARMs and holds the standing pose
  perturbed by up to ``reset_noise_rad`` per joint (drawn from the env's RNG) for
  ``settle_s`` before the first observation. Same seed, same episode, bit for bit.
"""
import math

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from firmware_py import robot
from host_sdk.commands import JointPDCommand
from protocol import schema
from sim_hil.errors import SimError

ENV_ID = "Pupper-v0"
TICK_S = 1e-3
NJ = robot.NUM_JOINTS
OBS_SIZE = 3 * NJ + 7
DQ_BOUND_RAD_S = 100.0
GYRO_BOUND_RAD_S = 50.0
Q_MARGIN_RAD = 0.5
# The firmware refuses q_ref outside [q_min, q_max]; stay this far inside (float32 wire).
Q_REF_INSET_RAD = 1e-4


class GymEnvError(SimError):
    """The environment was misconfigured or the emulator could not start an episode."""


def _standing_pose():
    from firmware_py import kinematics
    q = []
    for leg, (x, y, z) in enumerate(robot.default_stance()):
        q.extend(kinematics.leg_ik(leg, x, y, z))
    return np.array(q, dtype=np.float64)


class PupperEnv(gym.Env):
    """Pupper on flat ground, firmware in the loop (see the module docstring)."""

    metadata = {"render_modes": []}

    def __init__(self, control_period_s=0.02, action_scale_rad=0.5, kp_nm_per_rad=6.0,
                 kd_nm_s_per_rad=0.3, firmware="cpython", can="direct", energy_weight=0.002,
                 tilt_weight=0.5, min_base_height_m=0.06, max_tilt_rad=1.0,
                 reset_noise_rad=0.05, settle_s=0.3, render_mode=None):
        ticks = control_period_s / TICK_S
        if not (isinstance(control_period_s, (int, float)) and control_period_s > 0
                and abs(ticks - round(ticks)) < 1e-9 and 1 <= round(ticks) <= 1000):
            raise GymEnvError("control_period_s must be a whole number of 1 ms ticks in "
                              "0.001..1 s, got %r" % (control_period_s,))
        if not action_scale_rad > 0:
            raise GymEnvError("action_scale_rad must be > 0, got %r" % (action_scale_rad,))
        if not 0 <= kp_nm_per_rad <= 20.0:
            raise GymEnvError("kp_nm_per_rad must be in 0..20 (firmware kp_max), got %r"
                              % (kp_nm_per_rad,))
        if not 0 <= kd_nm_s_per_rad <= 2.0:
            raise GymEnvError("kd_nm_s_per_rad must be in 0..2 (firmware kd_max), got %r"
                              % (kd_nm_s_per_rad,))
        if firmware not in ("cpython", "micropython"):
            raise GymEnvError("firmware must be 'cpython' or 'micropython', got %r"
                              % (firmware,))
        if render_mode is not None:
            raise GymEnvError("render_mode: this environment does not render, got %r"
                              % (render_mode,))
        self.render_mode = None
        self.control_period_s = float(control_period_s)
        self.ticks_per_step = int(round(ticks))
        self.action_scale_rad = float(action_scale_rad)
        self.kp = float(kp_nm_per_rad)
        self.kd = float(kd_nm_s_per_rad)
        self.firmware = firmware
        self.can = can
        self.energy_weight = float(energy_weight)
        self.tilt_weight = float(tilt_weight)
        self.min_base_height_m = float(min_base_height_m)
        self.max_tilt_rad = float(max_tilt_rad)
        self.reset_noise_rad = float(reset_noise_rad)
        self.settle_s = float(settle_s)
        self.q_stand = _standing_pose()
        self.q_lo = np.array(robot.Q_MIN_RAD) + Q_REF_INSET_RAD
        self.q_hi = np.array(robot.Q_MAX_RAD) - Q_REF_INSET_RAD
        self.action_space = spaces.Box(-1.0, 1.0, shape=(NJ,), dtype=np.float32)
        lo = np.concatenate([self.q_lo - Q_MARGIN_RAD, np.full(NJ, -DQ_BOUND_RAD_S),
                             np.full(4, -1.0), np.full(3, -GYRO_BOUND_RAD_S),
                             np.full(NJ, -1.0)]).astype(np.float32)
        hi = np.concatenate([self.q_hi + Q_MARGIN_RAD, np.full(NJ, DQ_BOUND_RAD_S),
                             np.full(4, 1.0), np.full(3, GYRO_BOUND_RAD_S),
                             np.full(NJ, 1.0)]).astype(np.float32)
        self.observation_space = spaces.Box(lo, hi, dtype=np.float32)
        self._obs_lo = lo
        self._obs_hi = hi
        self.emu = None
        self.robot = None       # host_sdk.Pupper on the emulator's lockstep transport
        self._sleep = None
        self._prev_action = np.zeros(NJ, dtype=np.float32)
        self._kp = [self.kp] * NJ
        self._kd = [self.kd] * NJ
        self.sim_time_s = 0.0
        self.steps = 0

    # ---- lifecycle ---------------------------------------------------------------------
    def _close_emulator(self):
        if self.robot is not None:
            self.robot.close(disarm=False)      # closes the emulator too
            self.robot = None
            self.emu = None

    def close(self):
        self._close_emulator()

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        from host_sdk.errors import PupperError
        from sim_hil.runner import Emulator
        from sim_hil.sdk_port import lockstep_client
        self._close_emulator()
        plant_seed = int(self.np_random.integers(0, 2 ** 31 - 1))
        self.emu = Emulator(scene="flat", seed=plant_seed, can=self.can,
                            firmware=self.firmware, link="queue", initial="standing")
        try:
            self.robot = lockstep_client(self.emu, timeout_s=0.2)
            # One TELEMETRY per control step (less firmware and decoding work); a watchdog
            # that tolerates the control period.
            self.robot.set_config(telemetry_decimation=self.ticks_per_step,
                                  watchdog_timeout_ms=max(50, min(5000,
                                                                  3 * self.ticks_per_step)))
            self.robot.arm()
            noise = self.np_random.uniform(-self.reset_noise_rad, self.reset_noise_rad, NJ)
            q_hold = np.clip(self.q_stand + noise, self.q_lo, self.q_hi)
            self._send_targets(q_hold)
            self.robot.wait_for(lambda f: f.mode == schema.MODE_JOINT_PD, timeout=0.05)
        except PupperError as e:
            mode, status = self.emu.mode_name, self.emu.status
            self._close_emulator()
            raise GymEnvError("emulator: the episode did not start (firmware mode %s, status "
                              "0x%x): %s" % (mode, status, e)) from e
        self._sleep = self.robot.transport.clock.sleep
        # Hold for settle_s, re-sending the target every control period (watchdog), and end
        # right after a TELEMETRY frame so every later step does too.
        settle_steps = max(1, int(round(self.settle_s / self.control_period_s)))
        for _ in range(settle_steps):
            self._send_targets(q_hold)
            self._sleep(self.control_period_s)
        self._align_telemetry()
        self._prev_action = np.zeros(NJ, dtype=np.float32)
        self.sim_time_s = 0.0
        self.steps = 0
        self._x_prev = float(self.emu.plant.physics.base_pos()[0])
        t = self.robot.telemetry()
        return self._observation(t), self._info(t, None)

    def _align_telemetry(self):
        """Step single ticks until the freshest TELEMETRY is from the tick just run."""
        emu = self.emu
        for _ in range(self.ticks_per_step + 1):
            if self.robot.telemetry().tick == emu.firmware.tick_count:
                return
            self._sleep(TICK_S)
        raise GymEnvError("emulator: TELEMETRY did not arrive every %d ticks"
                          % self.ticks_per_step)

    # ---- stepping --------------------------------------------------------------------
    def _send_targets(self, q_ref):
        self.robot.send(JointPDCommand(q_ref=q_ref, kp=self._kp, kd=self._kd))

    def step(self, action):
        if self.emu is None:
            raise GymEnvError("step before reset")
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        if a.shape != (NJ,):
            raise GymEnvError("action: expected 12 values, got shape %s" % (a.shape,))
        if not np.isfinite(a).all():
            raise GymEnvError("action: non-finite value(s) %s" % (a.tolist(),))
        # ndarray.clip is what np.clip calls (without its dispatch layers)
        a = a.clip(-1.0, 1.0)
        q_ref = (self.q_stand + self.action_scale_rad * a).clip(self.q_lo, self.q_hi)
        self._send_targets(q_ref)
        self._sleep(self.control_period_s)    # the emulator runs one control period
        self._prev_action = a
        self.steps += 1
        self.sim_time_s += self.control_period_s
        phys = self.emu.plant.physics
        pos = phys.base_pos()
        quat = phys.base_quat()
        tilt = _tilt_rad(quat)
        x = float(pos[0])
        speed = (x - self._x_prev) / self.control_period_s
        self._x_prev = x
        power = float(self.emu.plant.electrical_power_total_w())
        reward = speed - self.energy_weight * power - self.tilt_weight * tilt * tilt
        fell = bool(pos[2] < self.min_base_height_m or tilt > self.max_tilt_rad)
        fault = self.emu.mode != schema.MODE_JOINT_PD
        terminated = fell or fault
        t = self.robot.telemetry()
        info = self._info(t, {"forward_speed_m_s": speed, "power_w": power, "tilt_rad": tilt,
                           "fell": fell, "fault": fault})
        return self._observation(t), float(reward), terminated, False, info

    # ---- observation --------------------------------------------------------------------
    def _observation(self, t):
        obs = np.empty(OBS_SIZE, dtype=np.float32)
        obs[0:NJ] = t.q
        obs[NJ:2 * NJ] = t.dq
        obs[2 * NJ:2 * NJ + 4] = t.quat
        obs[2 * NJ + 4:2 * NJ + 7] = t.gyro
        obs[2 * NJ + 7:] = self._prev_action
        obs.clip(self._obs_lo, self._obs_hi, out=obs)
        return obs

    def _info(self, t, extra):
        emu = self.emu
        d = {"sim_time_s": self.sim_time_s, "mode": emu.mode_name, "status": int(emu.status),
             "telemetry_tick": int(t.tick),
             "base_pos": emu.plant.physics.base_pos().tolist()}
        if extra:
            d.update(extra)
        return d


def _tilt_rad(quat_wxyz):
    """Angle between body z and world z for a unit quaternion (w, x, y, z)."""
    w, x, y, z = (quat_wxyz.tolist() if hasattr(quat_wxyz, "tolist")
                  else [float(v) for v in quat_wxyz])
    up_z = 1.0 - 2.0 * (x * x + y * y)
    return math.acos(max(-1.0, min(1.0, up_z)))


def register():
    """Register ``Pupper-v0`` (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="sim_hil.gym_env:PupperEnv",
                     max_episode_steps=1000)


register()
