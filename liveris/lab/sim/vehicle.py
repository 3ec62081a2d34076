"""A hovering quadcopter, its IMU and its EKF, for the simulated flight lab. Pure: no I/O.

Everything steps at a fixed ``dt_s`` from a seeded generator, so a flight is a
deterministic function of the seed and time, however often it is sampled.

Vehicle (NED world, FRD body), small-angle but nonlinear where it is cheap:
  a = R(euler) [0, 0, -T/m] + g + k_drag (w - v)       thrust, gravity, wind drag
  T from an altitude PD loop, roll/pitch set-points from a horizontal PD loop,
  each Euler angle a 2nd-order closed loop (omega_n, zeta) driven by an
  Ornstein-Uhlenbeck disturbance torque (gusts hitting the frame).
Wind w: per-axis Ornstein-Uhlenbeck (first-order Gauss-Markov, a Dryden-like
  low-pass turbulence) with correlation time ``gust_tau_s`` and std ``gust_std_m_s``.
IMU at 1/dt: true specific force and body rate + turn-on bias + random-walk bias +
  white noise + rotor vibration (``vibration_hz``, while flying), then the flight
  controller's 2nd-order Butterworth low-pass (INS_*_FILTER, 20 Hz).
EKF: the true state ``ekf_lag_s`` ago plus coloured errors (Gauss-Markov,
  ``ekf_tau_s``); the position error is re-drawn at each 5 Hz position aiding and in
  between drifts with the velocity error, so it shows the familiar 5 Hz steps.
Flight plan: on the ground (rotors off: a chance for bias estimation), climb to the
  hover point below the RIS target, hover, descend, ground again.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from liveris.kernel.config import require_positive
from liveris.kernel.frames import GRAVITY_M_S2, euler_zyx_to_matrix
from liveris.kernel.ris import DEFAULT_LEVER_ARM_FRD_M

G_NED = np.array([0.0, 0.0, GRAVITY_M_S2])


@dataclass(frozen=True, slots=True)
class VehicleConfig:
    """Defaults from literature values where there are any (docs/simulation.md,
    Parameter sources).

    Disturbance and controller values were tuned so the hover wanders like the
    indoor X500 estimate of docs/simulation.md, Vehicle (seed 1, 30 s: 2.1/2.5 cm in
    x/y, 1.4 cm in z, 0.027/0.025 rad roll/pitch; other seeds spread by about a third),
    with gusts short enough (0.3 s) to give the frequent x changes the paper describes.
    The EKF trails the truth by 20 ms (motion-capture fixes over Wi-Fi at 5 Hz) with a
    2 mm coloured error.
    """

    seed: int = 1
    dt_s: float = 0.001
    # --- flight plan (s); the hover point is the RIS target minus the lever arm
    ground_s: float = 3.0
    climb_s: float = 3.0
    hover_s: float = 30.0
    descend_s: float = 3.0
    ground_after_s: float = 2.0
    ground_clearance_m: float = 0.30  # body origin above the floor when landed
    target_nwu_m: tuple[float, float, float] = (1.2, 0.0, 2.0)  # RIS centre
    lever_arm_frd_m: tuple[float, float, float] = DEFAULT_LEVER_ARM_FRD_M
    yaw_rad: float = 0.0  # NED yaw held in flight
    # --- controllers
    pos_kp: float = 6.0  # 1/s^2
    pos_kd: float = 4.5  # 1/s
    att_omega_n: float = 14.0  # rad/s, closed attitude loop
    att_zeta: float = 0.7
    # --- disturbances
    drag_per_s: float = 0.35  # k_drag / m
    gust_std_m_s: tuple[float, float, float] = (0.8, 0.8, 0.4)
    gust_tau_s: float = 0.3
    torque_std_rad_s2: float = 0.8  # disturbance angular acceleration, each axis
    torque_tau_s: float = 0.3
    # --- IMU (PX4/RotorS simulator defaults, docs/simulation.md, IMU)
    gyro_noise_rad_s_rt_hz: float = 3.39e-4
    accel_noise_m_s2_rt_hz: float = 4e-3
    gyro_bias_walk_rad_s2_rt_hz: float = 3.88e-5
    accel_bias_walk_m_s3_rt_hz: float = 6e-3
    gyro_turn_on_bias_rad_s: float = math.radians(0.5)
    accel_turn_on_bias_m_s2: float = 0.196
    vibration_hz: float = 80.0
    vibration_accel_m_s2: float = 2.0
    vibration_gyro_rad_s: float = 0.05
    imu_filter_hz: float = 20.0
    # --- EKF error model
    ekf_lag_s: float = 0.020
    ekf_tau_s: float = 0.25
    ekf_aiding_hz: float = 5.0
    ekf_pos_std_m: float = 0.002
    ekf_vel_std_m_s: float = 0.005
    ekf_att_std_rad: float = 0.002

    def __post_init__(self) -> None:
        if not 0 <= self.seed < 2**63:
            raise ValueError(f"seed: must be in 0..2**63-1, got {self.seed}")
        require_positive(
            self,
            "dt_s",
            "climb_s",
            "hover_s",
            "descend_s",
            "gust_tau_s",
            "torque_tau_s",
            "ekf_tau_s",
            "ekf_aiding_hz",
            "imu_filter_hz",
            "att_omega_n",
        )
        require_positive(self, "ground_s", "ground_after_s", "ekf_lag_s", allow_zero=True)
        if self.imu_filter_hz >= 0.5 / self.dt_s:
            raise ValueError("imu_filter_hz: must be below the Nyquist rate of dt_s")

    @property
    def duration_s(self) -> float:
        return self.ground_s + self.climb_s + self.hover_s + self.descend_s + self.ground_after_s

    @property
    def hover_start_s(self) -> float:
        return self.ground_s + self.climb_s

    @property
    def hover_ned_m(self) -> np.ndarray:
        t = self.target_nwu_m
        return np.array([t[0], -t[1], -t[2]]) - np.array(self.lever_arm_frd_m)

    @property
    def ground_ned_m(self) -> np.ndarray:
        h = self.hover_ned_m
        return np.array([h[0], h[1], -self.ground_clearance_m])


class Biquad:
    """2nd-order Butterworth low-pass (bilinear transform), one state per channel."""

    def __init__(self, cutoff_hz: float, fs_hz: float, channels: int) -> None:
        k = math.tan(math.pi * cutoff_hz / fs_hz)
        q = 1 / math.sqrt(2)
        norm = 1 / (1 + k / q + k * k)
        self.b = np.array([k * k * norm, 2 * k * k * norm, k * k * norm])
        self.a = np.array([2 * (k * k - 1) * norm, (1 - k / q + k * k) * norm])
        self.z1 = np.zeros(channels)
        self.z2 = np.zeros(channels)
        self.primed = False

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if not self.primed:  # start at steady state, not from zero
            self.primed = True
            gain = self.b.sum() / (1 + self.a.sum())
            y0 = x * gain
            self.z1 = x * (self.b[1] + self.b[2]) - y0 * (self.a[0] + self.a[1])
            self.z2 = x * self.b[2] - y0 * self.a[1]
        # transposed direct form II
        y = self.b[0] * x + self.z1
        self.z1 = self.b[1] * x - self.a[0] * y + self.z2
        self.z2 = self.b[2] * x - self.a[1] * y
        return y


def _ou_step(
    x: np.ndarray, tau: float, std: np.ndarray | float, dt: float, noise: np.ndarray
) -> np.ndarray:
    """Exact discretisation of an Ornstein-Uhlenbeck process."""
    phi = math.exp(-dt / tau)
    return phi * x + np.asarray(std) * math.sqrt(1 - phi * phi) * noise


def euler_rates_to_body(e: np.ndarray, de: np.ndarray) -> np.ndarray:
    roll, pitch = e[0], e[1]
    return np.array(
        [
            de[0] - de[2] * math.sin(pitch),
            de[1] * math.cos(roll) + de[2] * math.sin(roll) * math.cos(pitch),
            -de[1] * math.sin(roll) + de[2] * math.cos(roll) * math.cos(pitch),
        ]
    )


@dataclass(slots=True)
class Outputs:
    """What the flight controller reports, and the truth the motion capture sees."""

    t_s: float
    phase: str
    ekf_position_ned_m: np.ndarray
    ekf_velocity_ned_m_s: np.ndarray
    ekf_attitude_ned_rad: np.ndarray
    ekf_rates_body_rad_s: np.ndarray
    imu_accel_body_m_s2: np.ndarray
    imu_gyro_body_rad_s: np.ndarray
    true_position_ned_m: np.ndarray
    true_velocity_ned_m_s: np.ndarray
    true_attitude_ned_rad: np.ndarray
    true_ris_position_ned_m: np.ndarray = field(default_factory=lambda: np.zeros(3))


class VehicleSim:
    def __init__(self, config: VehicleConfig = VehicleConfig()) -> None:
        c = self.config = config
        self.rng = np.random.default_rng(c.seed)
        self.t_s = 0.0
        self.k = 0
        self.p = c.ground_ned_m.copy()
        self.v = np.zeros(3)
        self.e = np.array([0.004, -0.003, c.yaw_rad])  # a floor is never quite level
        self.de = np.zeros(3)
        self.wind = np.zeros(3)
        self.torque = np.zeros(3)
        self.a = np.zeros(3)
        self.gyro_bias = self.rng.normal(0, c.gyro_turn_on_bias_rad_s, 3)
        self.accel_bias = self.rng.normal(0, c.accel_turn_on_bias_m_s2, 3)
        fs = 1 / c.dt_s
        self.accel_filter = Biquad(c.imu_filter_hz, fs, 3)
        self.gyro_filter = Biquad(c.imu_filter_hz, fs, 3)
        self.vib_phase = self.rng.uniform(0, 2 * math.pi, 6)
        self.ekf_err_p_held = np.zeros(3)
        self.ekf_err_p_drift = np.zeros(3)
        self.ekf_err_v = np.zeros(3)
        self.ekf_err_e = np.zeros(3)
        self._ekf_gm_p = np.zeros(3)
        self._next_aiding_s = 0.0
        lag_steps = max(1, round(c.ekf_lag_s / c.dt_s) + 1)
        self._history: deque[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = deque(
            maxlen=lag_steps
        )
        self._imu = (np.zeros(3), np.zeros(3))
        self._history.append((self.p.copy(), self.v.copy(), self.e.copy(), np.zeros(3)))
        self._imu_step(False, np.zeros(12))  # a valid reading from the first sample on

    # --- plan -----------------------------------------------------------------------
    def phase(self, t_s: float | None = None) -> str:
        c = self.config
        t = self.t_s if t_s is None else t_s
        edges = np.cumsum([c.ground_s, c.climb_s, c.hover_s, c.descend_s])
        names = ("ground", "climb", "hover", "descend")
        for edge, name in zip(edges, names, strict=True):
            if t < edge:
                return name
        return "landed"

    def _target(self) -> np.ndarray:
        c = self.config
        ground, hover = c.ground_ned_m, c.hover_ned_m
        phase = self.phase()
        if phase == "climb":
            f = (self.t_s - c.ground_s) / c.climb_s
            return ground + (hover - ground) * (0.5 - 0.5 * math.cos(math.pi * f))
        if phase == "descend":
            f = (self.t_s - c.hover_start_s - c.hover_s) / c.descend_s
            return hover + (ground - hover) * (0.5 - 0.5 * math.cos(math.pi * f))
        return hover if phase == "hover" else ground

    # --- dynamics -------------------------------------------------------------------
    def _step(self) -> None:
        c, dt = self.config, self.config.dt_s
        n = self.rng.standard_normal(24)
        phase = self.phase()
        flying = phase in ("climb", "hover", "descend")
        self.wind = _ou_step(self.wind, c.gust_tau_s, np.array(c.gust_std_m_s), dt, n[0:3])
        self.torque = _ou_step(self.torque, c.torque_tau_s, c.torque_std_rad_s2, dt, n[3:6])
        if flying:
            target = self._target()
            a_cmd = c.pos_kp * (target - self.p) - c.pos_kd * self.v
            yaw = self.e[2]
            ax_b = math.cos(yaw) * a_cmd[0] + math.sin(yaw) * a_cmd[1]
            ay_b = -math.sin(yaw) * a_cmd[0] + math.cos(yaw) * a_cmd[1]
            e_cmd = np.array([ay_b / GRAVITY_M_S2, -ax_b / GRAVITY_M_S2, c.yaw_rad])
            e_cmd[:2] = np.clip(e_cmd[:2], -0.35, 0.35)
            w2, zw = c.att_omega_n**2, 2 * c.att_zeta * c.att_omega_n
            dde = w2 * (e_cmd - self.e) - zw * self.de + self.torque
            self.de = self.de + dde * dt
            self.e = self.e + self.de * dt
            R = euler_zyx_to_matrix(*self.e)
            tilt = max(0.5, R[2, 2])
            thrust = (GRAVITY_M_S2 - a_cmd[2]) / tilt  # per unit mass, along body -z
            drag = c.drag_per_s * (self.wind - self.v)
            self.a = R @ np.array([0.0, 0.0, -thrust]) + G_NED + drag
            self.v = self.v + self.a * dt
            self.p = self.p + self.v * dt
            if phase == "descend" and self.p[2] > c.ground_ned_m[2]:
                self.p[2], self.v[:] = c.ground_ned_m[2], 0.0
        else:  # on the floor: rotors off, held still
            self.p = c.ground_ned_m.copy() if phase == "ground" else self.p
            self.p[2] = c.ground_ned_m[2]
            self.v[:] = 0.0
            self.de[:] = 0.0
            self.e[2] = c.yaw_rad if phase == "ground" else self.e[2]
            self.a = np.zeros(3)
        self._imu_step(flying, n[6:18])
        self._ekf_step(dt, n[18:24])
        self.k += 1
        self.t_s = self.k * dt

    def _imu_step(self, flying: bool, n: np.ndarray) -> None:
        c, dt = self.config, self.config.dt_s
        R = euler_zyx_to_matrix(*self.e)
        f = R.T @ (self.a - G_NED)
        w = euler_rates_to_body(self.e, self.de)
        fs = 1 / dt
        self.gyro_bias = self.gyro_bias + c.gyro_bias_walk_rad_s2_rt_hz * math.sqrt(dt) * n[0:3]
        self.accel_bias = self.accel_bias + c.accel_bias_walk_m_s3_rt_hz * math.sqrt(dt) * n[3:6]
        accel = f + self.accel_bias + c.accel_noise_m_s2_rt_hz * math.sqrt(fs) * n[6:9]
        gyro = w + self.gyro_bias + c.gyro_noise_rad_s_rt_hz * math.sqrt(fs) * n[9:12]
        if flying:
            ph = 2 * math.pi * c.vibration_hz * self.t_s + self.vib_phase
            accel = accel + c.vibration_accel_m_s2 * np.sin(ph[:3])
            gyro = gyro + c.vibration_gyro_rad_s * np.sin(ph[3:])
        self._imu = (self.accel_filter(accel), self.gyro_filter(gyro))
        self._history.append((self.p.copy(), self.v.copy(), self.e.copy(), w))

    def _ekf_step(self, dt: float, n: np.ndarray) -> None:
        c = self.config
        self.ekf_err_v = _ou_step(self.ekf_err_v, c.ekf_tau_s, c.ekf_vel_std_m_s, dt, n[0:3])
        self.ekf_err_e = _ou_step(self.ekf_err_e, c.ekf_tau_s, c.ekf_att_std_rad, dt, n[3:6])
        self._ekf_gm_p = _ou_step(
            self._ekf_gm_p, c.ekf_tau_s, c.ekf_pos_std_m, dt, self.rng.standard_normal(3)
        )
        self.ekf_err_p_drift = self.ekf_err_p_drift + self.ekf_err_v * dt
        if self.t_s >= self._next_aiding_s:  # a motion-capture fix: the drift is reset
            self.ekf_err_p_held = self._ekf_gm_p.copy()
            self.ekf_err_p_drift = np.zeros(3)
            self._next_aiding_s += 1 / c.ekf_aiding_hz

    def advance_to(self, t_s: float) -> None:
        # Step counts, not accumulated floats: the same t always means the same step.
        for _ in range(max(0, round(t_s / self.config.dt_s) - self.k)):
            self._step()

    def outputs(self) -> Outputs:
        p_lag, v_lag, e_lag, w_lag = self._history[0]
        lever = euler_zyx_to_matrix(*self.e) @ np.array(self.config.lever_arm_frd_m)
        return Outputs(
            t_s=self.t_s,
            phase=self.phase(),
            ekf_position_ned_m=p_lag + self.ekf_err_p_held + self.ekf_err_p_drift,
            ekf_velocity_ned_m_s=v_lag + self.ekf_err_v,
            ekf_attitude_ned_rad=e_lag + self.ekf_err_e,
            ekf_rates_body_rad_s=w_lag,
            imu_accel_body_m_s2=self._imu[0].copy(),
            imu_gyro_body_rad_s=self._imu[1].copy(),
            true_position_ned_m=self.p.copy(),
            true_velocity_ned_m_s=self.v.copy(),
            true_attitude_ned_rad=self.e.copy(),
            true_ris_position_ned_m=self.p + lever,
        )
