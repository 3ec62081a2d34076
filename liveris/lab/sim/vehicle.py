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
  In motion the EKF degrades: its lag and an extra position error grow with the
  reference's speed and acceleration (docs/simulation.md, EKF).
Flight plan: on the ground (rotors off: a chance for bias estimation), climb to the
  hover point below the RIS target, hover, descend, ground again; with a trajectory
  (liveris/lab/sim/trajectory.py), a settling hover, the trajectory's phases and the
  hover at its end come between climb and descent, and the position loop feeds the
  reference's velocity and acceleration forward (docs/simulation.md, Trajectories).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from liveris.kernel.config import require_positive
from liveris.kernel.frames import GRAVITY_M_S2, euler_zyx_to_matrix
from liveris.kernel.ris import DEFAULT_LEVER_ARM_FRD_M
from liveris.lab.sim.trajectory import (
    SPEED_MAX_M_S,
    SPEED_MIN_M_S,
    TRAJECTORIES,
    RecordedPath,
    Shape,
    Trajectory,
    TrajectoryKind,
    Waypoint,
    YawMode,
    build,
)

G_NED = np.array([0.0, 0.0, GRAVITY_M_S2])


# A trajectory's size: an indoor lab's, with room (a motion-capture volume is metres).
MAX_SHAPE_M = 100.0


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
    # --- trajectory (docs/simulation.md, Trajectories); "hover": the plan above
    trajectory: TrajectoryKind = "hover"
    speed_m_s: float = 0.5
    yaw_mode: YawMode = "fixed"
    laps: int = 1
    waypoints: str | None = None  # a CSV or TOML file (liveris/lab/sim/paths.py)
    path: str | None = None  # a recording (.mcap) or a DataFlash log (.bin)
    settle_s: float = 3.0  # hover before the trajectory
    traj_accel_m_s2: float = 2.0  # ramps: below ArduPilot WPNAV_ACCEL's 2.5 m/s², for gusts
    traj_yaw_rate_rad_s: float = math.radians(60)  # ArduPilot ATC_SLEW_YAW's 60 deg/s
    line_length_m: float = 3.0
    line_heading_rad: float = 0.0
    radius_m: float = 1.5
    figure8_half_length_m: float = 2.0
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
    # --- EKF in motion: lag and an extra position error, per unit of the reference's
    # speed and acceleration (docs/simulation.md, EKF)
    ekf_lag_s_per_m_s: float = 0.005
    ekf_pos_std_m_per_m_s: float = 0.010
    ekf_pos_std_m_per_m_s2: float = 0.002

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
        require_positive(
            self,
            "settle_s",
            "ekf_lag_s_per_m_s",
            "ekf_pos_std_m_per_m_s",
            "ekf_pos_std_m_per_m_s2",
            allow_zero=True,
        )
        require_positive(
            self,
            "traj_accel_m_s2",
            "traj_yaw_rate_rad_s",
            "line_length_m",
            "radius_m",
            "figure8_half_length_m",
        )
        for name in ("line_length_m", "radius_m", "figure8_half_length_m"):
            if getattr(self, name) > MAX_SHAPE_M:  # a lab, not a county: 1e9 m took 4 TiB
                raise ValueError(f"{name}: at most {MAX_SHAPE_M:g} m, got {getattr(self, name):g}")
        if self.trajectory not in TRAJECTORIES:
            raise ValueError(
                f"trajectory: one of {', '.join(TRAJECTORIES)}, got {self.trajectory!r}"
            )
        if self.yaw_mode not in ("fixed", "travel"):
            raise ValueError(f"yaw_mode: fixed or travel, got {self.yaw_mode!r}")
        if not SPEED_MIN_M_S <= self.speed_m_s <= SPEED_MAX_M_S:
            raise ValueError(
                f"speed_m_s (--speed-m-s): must be in {SPEED_MIN_M_S:g}..{SPEED_MAX_M_S:g} m/s,"
                f" got {self.speed_m_s}"
            )
        if type(self.laps) is not int or not 1 <= self.laps <= 1000:
            raise ValueError(f"laps (--laps): must be in 1..1000, got {self.laps}")
        if self.trajectory == "waypoints" and not self.waypoints:
            raise ValueError("waypoints (--waypoints): --trajectory waypoints needs a file")
        if self.trajectory == "recorded" and not self.path:
            raise ValueError("path (--path): --trajectory recorded needs a recording or a .bin")
        if self.trajectory in ("line", "circle", "figure8"):
            self.build_trajectory()  # one that the vehicle cannot fly is refused here
        if self.imu_filter_hz >= 0.5 / self.dt_s:
            raise ValueError("imu_filter_hz: must be below the Nyquist rate of dt_s")

    @property
    def duration_s(self) -> float:
        """The hover plan's; VehicleSim.duration_s has the trajectory's too."""
        return self.ground_s + self.climb_s + self.hover_s + self.descend_s + self.ground_after_s

    @property
    def shape(self) -> Shape:
        return Shape(
            kind=self.trajectory,
            speed_m_s=self.speed_m_s,
            yaw_mode=self.yaw_mode,
            yaw_rad=self.yaw_rad,
            laps=self.laps,
            accel_m_s2=self.traj_accel_m_s2,
            yaw_rate_rad_s=self.traj_yaw_rate_rad_s,
            line_length_m=self.line_length_m,
            line_heading_rad=self.line_heading_rad,
            radius_m=self.radius_m,
            figure8_half_length_m=self.figure8_half_length_m,
        )

    def build_trajectory(
        self, waypoints: tuple[Waypoint, ...] = (), recorded: RecordedPath | None = None
    ) -> Trajectory | None:
        """The trajectory from the hover point (None: a hover); waypoints and a recorded
        path are read by the shell (liveris/lab/sim/paths.py)."""
        return build(self.shape, self.hover_ned_m, waypoints, recorded)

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
    def __init__(
        self, config: VehicleConfig = VehicleConfig(), trajectory: Trajectory | None = None
    ) -> None:
        """``trajectory``: the one to fly (default: config.build_trajectory(), which
        needs no file: a hover, line, circle or figure8)."""
        c = self.config = config
        if trajectory is None and c.trajectory in ("line", "circle", "figure8"):
            trajectory = c.build_trajectory()
        self.trajectory = trajectory
        self._plan(trajectory)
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
        # In motion (a separate generator: a hover draws exactly what it always drew)
        self._motion_rng = np.random.default_rng([c.seed, 7])
        self._ekf_motion_unit = np.zeros(3)
        self._ref_speed_m_s = 0.0
        self._ref_accel_m_s2 = 0.0
        self._ekf_lag_now_s = c.ekf_lag_s
        lag_steps = max(1, round(self._max_lag_s / c.dt_s) + 1)
        self._history: deque[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = deque(
            maxlen=lag_steps
        )
        self._imu = (np.zeros(3), np.zeros(3))
        self._history.append((self.p.copy(), self.v.copy(), self.e.copy(), np.zeros(3)))
        self._imu_step(False, np.zeros(12))  # a valid reading from the first sample on

    # --- plan -----------------------------------------------------------------------
    def _plan(self, traj: Trajectory | None) -> None:
        c = self.config
        names = ["ground", "climb", "hover"]
        durations = [c.ground_s, c.climb_s]
        self._end_ned_m = c.hover_ned_m
        self._end_yaw_rad = c.yaw_rad
        self._max_lag_s = c.ekf_lag_s
        if traj is None:
            durations.append(c.hover_s)
        else:
            durations.append(c.settle_s)
            for name, d in traj.phases():
                names.append(name)
                durations.append(d)
            names.append("hover")
            durations.append(c.hover_s)
            self._traj_t0_s = c.ground_s + c.climb_s + c.settle_s
            self._traj_t1_s = self._traj_t0_s + traj.duration_s
            # the reference at every step of the trajectory, computed once
            self._ref_k0 = math.floor(self._traj_t0_s / c.dt_s)
            k1 = math.ceil(self._traj_t1_s / c.dt_s) + 1
            t = np.arange(self._ref_k0, k1 + 1) * c.dt_s - self._traj_t0_s
            self._ref = traj.sample(t)
            self._ref_speed = np.linalg.norm(self._ref.velocity_ned_m_s, axis=1)
            self._ref_accel = np.linalg.norm(self._ref.accel_ned_m_s2, axis=1)
            end = traj.end
            self._end_ned_m = end.position_ned_m[0]
            self._end_yaw_rad = float(end.yaw_rad[0])
            self._max_lag_s = c.ekf_lag_s + c.ekf_lag_s_per_m_s * float(self._ref_speed.max())
        names.append("descend")
        durations.append(c.descend_s)
        self._edges = np.cumsum(durations)
        self._names = tuple(names)
        self._descend_t0_s = float(self._edges[-2])
        self.duration_s = float(self._edges[-1]) + c.ground_after_s
        e = self._end_ned_m
        self._ground_end_ned_m = np.array([e[0], e[1], -c.ground_clearance_m])

    def phase(self, t_s: float | None = None) -> str:
        t = self.t_s if t_s is None else t_s
        for edge, name in zip(self._edges, self._names, strict=True):
            if t < edge:
                return name
        return "landed"

    def phases(self) -> list[tuple[str, float]]:
        """(name, start time) of each phase of the plan, "landed" last."""
        starts = [0.0, *(float(e) for e in self._edges)]
        return list(zip((*self._names, "landed"), starts, strict=True))

    def _in_trajectory(self) -> bool:
        return self.trajectory is not None and self._traj_t0_s <= self.t_s < self._traj_t1_s

    def _target(self) -> np.ndarray:
        c = self.config
        ground, hover = c.ground_ned_m, c.hover_ned_m
        phase = self.phase()
        if phase == "climb":
            f = (self.t_s - c.ground_s) / c.climb_s
            return ground + (hover - ground) * (0.5 - 0.5 * math.cos(math.pi * f))
        if phase == "descend":
            if self.trajectory is None:
                f = (self.t_s - c.hover_start_s - c.hover_s) / c.descend_s
            else:
                f = (self.t_s - self._descend_t0_s) / c.descend_s
            end, down = self._end_ned_m, self._ground_end_ned_m
            return end + (down - end) * (0.5 - 0.5 * math.cos(math.pi * f))
        if phase == "landed":
            return self._ground_end_ned_m
        if phase == "hover" and self.trajectory is not None and self.t_s >= self._traj_t1_s:
            return self._end_ned_m
        return hover if phase == "hover" else ground

    def _yaw_target(self) -> float:
        if self.trajectory is None or self.t_s < self._traj_t0_s:
            return self.config.yaw_rad
        if self.t_s >= self._traj_t1_s:
            return self._end_yaw_rad
        return float(self._ref.yaw_rad[self.k - self._ref_k0])

    # --- dynamics -------------------------------------------------------------------
    def _step(self) -> None:
        c, dt = self.config, self.config.dt_s
        n = self.rng.standard_normal(24)
        phase = self.phase()
        flying = phase in ("climb", "hover", "descend")
        self.wind = _ou_step(self.wind, c.gust_tau_s, np.array(c.gust_std_m_s), dt, n[0:3])
        self.torque = _ou_step(self.torque, c.torque_tau_s, c.torque_std_rad_s2, dt, n[3:6])
        flying = flying or phase in self._names[3:-1]  # the trajectory and its hover
        self._ref_speed_m_s = self._ref_accel_m_s2 = 0.0
        if flying and self._in_trajectory():
            # ArduPilot's position controller (AC_PosControl) feeds the reference's
            # velocity and acceleration forward of its position and velocity errors
            # (docs/simulation.md, Trajectories).
            j = self.k - self._ref_k0
            ref = self._ref
            a_cmd = (
                c.pos_kp * (ref.position_ned_m[j] - self.p)
                + c.pos_kd * (ref.velocity_ned_m_s[j] - self.v)
                + ref.accel_ned_m_s2[j]
            )
            self._ref_speed_m_s = float(self._ref_speed[j])
            self._ref_accel_m_s2 = float(self._ref_accel[j])
        elif flying:
            a_cmd = c.pos_kp * (self._target() - self.p) - c.pos_kd * self.v
        if flying:
            yaw = self.e[2]
            ax_b = math.cos(yaw) * a_cmd[0] + math.sin(yaw) * a_cmd[1]
            ay_b = -math.sin(yaw) * a_cmd[0] + math.cos(yaw) * a_cmd[1]
            e_cmd = np.array([ay_b / GRAVITY_M_S2, -ax_b / GRAVITY_M_S2, self._yaw_target()])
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
            if phase == "descend" and self.p[2] > self._ground_end_ned_m[2]:
                self.p[2], self.v[:] = self._ground_end_ned_m[2], 0.0
        else:  # on the floor: rotors off, held still
            self.p = c.ground_ned_m.copy() if phase == "ground" else self.p
            self.p[2] = self._ground_end_ned_m[2]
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
        speed, accel = self._ref_speed_m_s, self._ref_accel_m_s2
        self._ekf_lag_now_s = c.ekf_lag_s + c.ekf_lag_s_per_m_s * speed
        self.ekf_err_v = _ou_step(self.ekf_err_v, c.ekf_tau_s, c.ekf_vel_std_m_s, dt, n[0:3])
        self.ekf_err_e = _ou_step(self.ekf_err_e, c.ekf_tau_s, c.ekf_att_std_rad, dt, n[3:6])
        self._ekf_gm_p = _ou_step(
            self._ekf_gm_p, c.ekf_tau_s, c.ekf_pos_std_m, dt, self.rng.standard_normal(3)
        )
        self.ekf_err_p_drift = self.ekf_err_p_drift + self.ekf_err_v * dt
        if self.t_s >= self._next_aiding_s:  # a motion-capture fix: the drift is reset
            # In motion, a second error of each fix, Gauss-Markov from fix to fix, its
            # std growing with speed and acceleration (docs/simulation.md, EKF).
            phi = math.exp(-1 / (c.ekf_aiding_hz * c.ekf_tau_s))
            self._ekf_motion_unit = phi * self._ekf_motion_unit + math.sqrt(
                1 - phi * phi
            ) * self._motion_rng.standard_normal(3)
            extra_std = c.ekf_pos_std_m_per_m_s * speed + c.ekf_pos_std_m_per_m_s2 * accel
            self.ekf_err_p_held = self._ekf_gm_p.copy()
            if extra_std > 0:
                self.ekf_err_p_held += extra_std * self._ekf_motion_unit
            self.ekf_err_p_drift = np.zeros(3)
            self._next_aiding_s += 1 / c.ekf_aiding_hz

    def advance_to(self, t_s: float) -> None:
        # Step counts, not accumulated floats: the same t always means the same step.
        for _ in range(max(0, round(t_s / self.config.dt_s) - self.k)):
            self._step()

    def outputs(self) -> Outputs:
        lag_steps = max(1, round(self._ekf_lag_now_s / self.config.dt_s) + 1)
        p_lag, v_lag, e_lag, w_lag = self._history[max(0, len(self._history) - lag_steps)]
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
