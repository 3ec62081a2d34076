"""RIS pose prediction (paper section "RIS Pose Prediction", eqs. 3-13). Pure: no I/O.

Forward propagation from the last EKF state over t_pred with bias-corrected IMU data,
each part of the state over its own age plus t_pred (docs/frames.md, Forward
propagation): with T_q = age_q + T and T_p = age_p + T,
  attitude  q(t+T) = q (x) exp(w T_q)                                (eqs. 5-6)
  position  p(t+T) = p + v T_p + 1/2 a_w T_p^2,
            a_w = R(q (x) exp(w (age_q - age_p + T_p/2))) f + g_ned
            (the attitude at the midpoint of the position's interval, eqs. 7-8, then
            eqs. 9-11; gravity in the physical form of docs/frames.md, Gravity and
            specific force, instead of the paper's R (a - rho))
  RIS       p_ris  = p(t+T) + R(q(t+T)) l_ris_frd                    (eqs. 12-13)
With both ages 0 (a state without flight-controller times) this is the paper's form.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

from liveris.kernel.config import require_positive
from liveris.kernel.declare import lossless, setting
from liveris.kernel.frames import (
    G_NED_M_S2,
    GRAVITY_M_S2,
    V3,
    euler_ned_to_nwu,
    euler_zyx_to_quat,
    ned_to_nwu,
    quat_mul,
    quat_normalize,
    quat_rotate,
    quat_rotate_inverse,
    quat_to_euler_zyx,
    rotvec_to_quat,
)
from liveris.kernel.ris import DEFAULT_LEVER_ARM_FRD_M
from schemas.messages import PoseMethod, RisPose, UavState

# Tuned by hand in the paper for its Pi + serial chain (section "Experimental Setup").
DEFAULT_T_PRED_S = 0.013
ZERO3: V3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class ImuBias:
    gyro_body_rad_s: V3 = ZERO3
    accel_body_m_s2: V3 = ZERO3


@dataclass(frozen=True, slots=True)
class Pose:
    """RIS centre pose in both world frames."""

    position_ned_m: V3
    attitude_ned_rad: V3

    @property
    def position_nwu_m(self) -> V3:
        return ned_to_nwu(self.position_ned_m)

    @property
    def attitude_nwu_rad(self) -> V3:
        return euler_ned_to_nwu(self.attitude_ned_rad)


def _sub(a: V3, b: V3) -> V3:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def predict_forward(
    position_ned_m: V3,
    velocity_ned_m_s: V3,
    attitude_ned_rad: V3,
    accel_body_m_s2: V3,
    gyro_body_rad_s: V3,
    t_pred_s: float,
    lever_arm_frd_m: V3 = DEFAULT_LEVER_ARM_FRD_M,
    bias: ImuBias = ImuBias(),
    position_age_s: float = 0.0,
    attitude_age_s: float = 0.0,
) -> Pose:
    """Open-loop forward propagation of the RIS pose to t_pred_s after the reference
    time; the position and attitude parts were sampled ``position_age_s`` and
    ``attitude_age_s`` before it, and are each propagated over their age plus t_pred_s
    (docs/frames.md, Forward propagation)."""
    w = _sub(gyro_body_rad_s, bias.gyro_body_rad_s)  # eq. (3)
    f = _sub(accel_body_m_s2, bias.accel_body_m_s2)  # eq. (4)
    q = euler_zyx_to_quat(*attitude_ned_rad)
    Tq = attitude_age_s + t_pred_s  # the attitude's own horizon, eqs. (5)-(6)
    T = position_age_s + t_pred_s  # the position's, eq. (11)
    q_pred = quat_normalize(quat_mul(q, rotvec_to_quat((w[0] * Tq, w[1] * Tq, w[2] * Tq))))
    # The attitude at the midpoint of the position's interval (eqs. 7-8), counted from
    # the attitude's own time: T/2 when both parts are of one age.
    half = (attitude_age_s - position_age_s) + T / 2
    q_half = quat_normalize(quat_mul(q, rotvec_to_quat((w[0] * half, w[1] * half, w[2] * half))))
    fw = quat_rotate(q_half, f)
    a = (fw[0] + G_NED_M_S2[0], fw[1] + G_NED_M_S2[1], fw[2] + G_NED_M_S2[2])
    tt = 0.5 * T * T
    p, v = position_ned_m, velocity_ned_m_s
    lever = quat_rotate(q_pred, lever_arm_frd_m)
    p_ris = (
        p[0] + v[0] * T + a[0] * tt + lever[0],
        p[1] + v[1] * T + a[1] * tt + lever[1],
        p[2] + v[2] * T + a[2] * tt + lever[2],
    )
    return Pose(p_ris, quat_to_euler_zyx(q_pred))


def predict_last_ekf(
    position_ned_m: V3,
    attitude_ned_rad: V3,
    lever_arm_frd_m: V3 = DEFAULT_LEVER_ARM_FRD_M,
) -> Pose:
    """The paper's baseline: the RIS pose of the last EKF estimate, not propagated."""
    q = euler_zyx_to_quat(*attitude_ned_rad)
    lever = quat_rotate(q, lever_arm_frd_m)
    p = position_ned_m
    return Pose((p[0] + lever[0], p[1] + lever[1], p[2] + lever[2]), tuple(attitude_ned_rad))


@dataclass(frozen=True, slots=True)
class StationarityConfig:
    """When the vehicle counts as stationary, so that IMU bias can be averaged.

    A window of ``window_samples`` consecutive samples is stationary when all hold:
      - EKF speed below ``max_speed_m_s`` in every sample;
      - the mean gyro rate below ``max_gyro_rate_rad_s`` (it is then mostly bias; a
        turn-on bias of 0.5 deg/s = 0.0087 rad/s passes, a slow yaw does not);
      - the per-axis standard deviation of gyro below ``max_gyro_std_rad_s`` and of
        accelerometer below ``max_accel_std_m_s2`` (hover has rotor vibration and
        control activity well above sensor noise, rest does not);
      - the mean accelerometer residual to the gravity reaction expected at the EKF
        attitude below ``max_accel_residual_m_s2`` (a bias, not an acceleration).
    While windows stay stationary every sample of the phase is averaged; the estimate
    of the most recent phase of at least one window is the one applied.
    """

    enabled: bool = True
    window_samples: int = 50  # 1 s at the paper's 50 Hz
    max_speed_m_s: float = 0.05
    max_gyro_rate_rad_s: float = 0.03
    max_gyro_std_rad_s: float = 0.005
    max_accel_std_m_s2: float = 0.08
    max_accel_residual_m_s2: float = 0.6

    def __post_init__(self) -> None:
        if self.window_samples < 2:
            raise ValueError("window_samples: must be at least 2")
        require_positive(
            self,
            "max_speed_m_s",
            "max_gyro_rate_rad_s",
            "max_gyro_std_rad_s",
            "max_accel_std_m_s2",
            "max_accel_residual_m_s2",
        )


def expected_specific_force_body(attitude_ned_rad: V3) -> V3:
    """What a perfect accelerometer reads at rest: the gravity reaction -R^T g."""
    q = euler_zyx_to_quat(*attitude_ned_rad)
    g = quat_rotate_inverse(q, G_NED_M_S2)
    return (-g[0], -g[1], -g[2])


class BiasEstimator:
    """Averages gyro and accelerometer bias over stationary phases (paper eqs. 3-4).

    The window's statistics are running sums (refreshed from scratch now and then so
    rounding cannot drift): O(1) a sample, where rebuilding the window's array on
    every sample cost more than the whole propagation.
    """

    REFRESH_EVERY = 1000

    def __init__(self, config: StationarityConfig = StationarityConfig()) -> None:
        self.config = config
        self._window: deque[tuple[float, ...]] = deque()
        self._sum = [0.0] * 6
        self._sq = [0.0] * 6
        self._max_speed: deque[float] = deque()  # monotone queue: the window's max speed
        self._since_refresh = 0
        self._phase_sum = [0.0] * 6
        self._phase_n = 0
        self.bias = ImuBias()
        self.stationary = False
        self.phases = 0  # stationary phases seen, for status reports

    def _push(self, row: tuple[float, ...]) -> None:
        w = self._window
        w.append(row)
        for k in range(6):
            v = row[k]
            self._sum[k] += v
            self._sq[k] += v * v
        speed = row[6]
        while self._max_speed and self._max_speed[-1] < speed:
            self._max_speed.pop()
        self._max_speed.append(speed)
        if len(w) > self.config.window_samples:
            old = w.popleft()
            for k in range(6):
                self._sum[k] -= old[k]
                self._sq[k] -= old[k] * old[k]
            if self._max_speed[0] == old[6]:
                self._max_speed.popleft()
        self._since_refresh += 1
        if self._since_refresh >= self.REFRESH_EVERY:
            self._since_refresh = 0
            self._sum = [sum(r[k] for r in w) for k in range(6)]
            self._sq = [sum(r[k] * r[k] for r in w) for k in range(6)]

    def update(self, state: UavState) -> bool:
        """Feed one sample; returns whether the vehicle is now judged stationary."""
        if not self.config.enabled:
            return False
        f0 = expected_specific_force_body(state.attitude_ned_rad)
        a = state.accel_body_m_s2
        v = state.velocity_ned_m_s
        speed = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        row = (*state.gyro_body_rad_s, a[0] - f0[0], a[1] - f0[1], a[2] - f0[2], speed)
        self._push(row)
        was = self.stationary
        self.stationary = self._window_is_stationary()
        if self.stationary:
            if not was:  # a new phase starts with the whole window
                self.phases += 1
                self._phase_sum = list(self._sum)
                self._phase_n = len(self._window)
            else:
                for k in range(6):
                    self._phase_sum[k] += row[k]
                self._phase_n += 1
            m = [x / self._phase_n for x in self._phase_sum]
            self.bias = ImuBias((m[0], m[1], m[2]), (m[3], m[4], m[5]))
        return self.stationary

    def _window_is_stationary(self) -> bool:
        c = self.config
        n = len(self._window)
        if n < c.window_samples or self._max_speed[0] >= c.max_speed_m_s:
            return False
        mean = [x / n for x in self._sum]
        std = [math.sqrt(max(0.0, q / n - m * m)) for q, m in zip(self._sq, mean, strict=True)]
        gyro_rate = math.sqrt(mean[0] ** 2 + mean[1] ** 2 + mean[2] ** 2)
        accel_res = math.sqrt(mean[3] ** 2 + mean[4] ** 2 + mean[5] ** 2)
        return (
            gyro_rate < c.max_gyro_rate_rad_s
            and max(std[:3]) < c.max_gyro_std_rad_s
            and max(std[3:]) < c.max_accel_std_m_s2
            and accel_res < c.max_accel_residual_m_s2
        )


class DelayEstimator:
    """t_pred from measurement: the running median of the delays the driver reports
    (uav/state sample to pattern latched on the board), once enough have come, plus
    ``offset_s`` (the EKF's lag, which the driver cannot see); ``fallback_s`` before."""

    def __init__(
        self,
        fallback_s: float,
        window: int = 150,
        min_samples: int = 25,
        max_s: float = 0.1,
        offset_s: float = 0.0,
    ) -> None:
        self.fallback_s = fallback_s
        self.offset_s = offset_s
        self.min_samples = min_samples
        self.max_s = max_s
        self._delays: deque[float] = deque(maxlen=window)
        self._t_pred_s = fallback_s

    def add(self, delay_ns: int) -> None:
        d = delay_ns / 1e9
        if 0 <= d <= self.max_s:  # a negative or huge delay is a clock glitch, not data
            self._delays.append(d)
            if len(self._delays) >= self.min_samples:
                self._t_pred_s = float(np.median(self._delays)) + self.offset_s

    @property
    def n(self) -> int:
        return len(self._delays)

    def t_pred_s(self) -> float:
        """Kept, not computed here: the predictor's thread reads it while the driver's
        reports (another link, another thread) are added; only ``add`` walks the
        window."""
        return self._t_pred_s


@dataclass(frozen=True, slots=True)
class PartAges:
    """How long before a state's reference time (the newer of its attitude and IMU
    parts, the time t_sample_ns maps) its position and attitude parts were sampled, by
    their flight-controller times; 0 where a time is missing (an imported state, an
    old recording), which propagates the whole state over t_pred as one age."""

    position_ns: int = 0
    attitude_ns: int = 0


def _reference_fc_ns(state: UavState) -> int | None:
    """The flight-controller time of t_ref_ns: mav-ingest maps the newer of the attitude
    and IMU times to t_sample_ns (docs/mavlink.md, Assembling UavState)."""
    a, i = state.t_fc_attitude_ns, state.t_fc_imu_ns
    if a is None or i is None:
        return a if i is None else i
    return max(a, i)


def part_ages(state: UavState) -> PartAges:
    ref = _reference_fc_ns(state)
    if ref is None:
        return PartAges()
    p, a = state.t_fc_position_ns, state.t_fc_attitude_ns
    return PartAges(0 if p is None else ref - p, 0 if a is None else ref - a)


@dataclass(frozen=True, slots=True)
class StaleState:
    """Why a state is not used: ``part_age`` (its position or attitude part lags the
    newest part of the same state) or ``stale`` (the part was sampled too long before
    mav-ingest read the state)."""

    kind: Literal["part_age", "stale"]
    text: str


def stale_part(state: UavState, max_part_age_ns: int) -> StaleState | None:
    """A position or attitude part older than ``max_part_age_ns``, judged two ways
    (docs/frames.md, Parts of one state): behind the newest part of the same state (by
    flight-controller times alone), and before the state was read (t_rx_ns), with each
    part's time mapped to local time by the state's own mapping (t_sample_ns against the
    reference part's flight-controller time). None when neither says so, or a state
    lacks the times to tell."""
    parts = (("position", state.t_fc_position_ns), ("attitude", state.t_fc_attitude_ns))
    known = [t for t in (*(t for _, t in parts), state.t_fc_imu_ns) if t is not None]
    if not known:
        return None
    newest = max(known)
    for name, t in parts:
        if t is not None and newest - t > max_part_age_ns:
            return StaleState(
                "part_age", f"{name} part {(newest - t) / 1e6:.0f} ms older than the newest part"
            )
    ref = _reference_fc_ns(state)
    if state.t_sample_ns is None or ref is None:
        return None  # no mapping to local time: the relative check is all there is
    local_minus_fc_ns = state.t_sample_ns - ref
    for name, t in parts:
        if t is not None:
            age = state.t_rx_ns - (t + local_minus_fc_ns)
            if age > max_part_age_ns:
                return StaleState(
                    "stale", f"{name} part sampled {age / 1e6:.0f} ms before the state was read"
                )
    return None


# The parts of a healthy stream lag the newest one by 4-8 ms (median), 19-50 ms at p99;
# under CPU starvation positions up to 1.8 s old came out with fresh attitudes. 100 ms
# is twice the worst p99, so a healthy link loses no state, and 18 times below those
# outliers; it is also the assembler's stall time (mav-ingest's pairing stops waiting
# for a partner that late). Read that long after its sample, a state is past the
# driver's 80 ms freshness bound too (docs/ris-board.md): its pattern would be refused
# anyway. Over 100 ms, 1 m/s^2 of unmodelled acceleration moves the position 5 mm.
DEFAULT_MAX_PART_AGE_S = 0.1


@dataclass(frozen=True, slots=True)
class PredictorConfig:
    # "auto": the running median of the delay the driver measures (DEFAULT_T_PRED_S
    # until enough samples, docs/frames.md).
    t_pred_s: float | Literal["auto"] = setting(
        DEFAULT_T_PRED_S,
        flag="--t-pred",
        metavar="S|auto",
        help="prediction horizon, s, or auto: the running median of the delay the driver measures",
    )
    # Added to the measured delay in auto mode: how far the EKF's estimate trails the
    # truth, which nothing on board can see (liveris eval estimates it from mocap).
    ekf_lag_s: float = setting(
        0.0,
        flag="--ekf-lag",
        help="with --t-pred auto: the EKF's lag behind the truth, s, added to the measured "
        "delay (liveris eval reports it)",
    )
    max_part_age_s: float = setting(
        DEFAULT_MAX_PART_AGE_S,
        help="a state whose position or attitude part is older than this, behind its newest "
        "part or before it was read, is refused, s",
    )
    method: PoseMethod = setting("forward", help="forward (the paper's) or the last EKF pose")
    lossless: bool = lossless()
    lever_arm_frd_m: V3 = DEFAULT_LEVER_ARM_FRD_M
    stationarity: StationarityConfig = StationarityConfig()

    @property
    def auto(self) -> bool:
        return self.t_pred_s == "auto"

    @property
    def fixed_t_pred_s(self) -> float:
        """The horizon, or auto's until the driver has measured enough delays."""
        return DEFAULT_T_PRED_S if self.t_pred_s == "auto" else float(self.t_pred_s)

    def __post_init__(self) -> None:
        if self.t_pred_s != "auto" and not (
            isinstance(self.t_pred_s, int | float)
            and math.isfinite(self.t_pred_s)
            and 0 <= self.t_pred_s <= 1.0
        ):
            raise ValueError(f"t_pred_s: must be within [0, 1] s, or auto, got {self.t_pred_s}")
        if not (math.isfinite(self.ekf_lag_s) and 0 <= self.ekf_lag_s <= 0.5):
            raise ValueError(f"ekf_lag_s: must be within [0, 0.5] s, got {self.ekf_lag_s}")
        if self.ekf_lag_s and self.t_pred_s != "auto":  # it would be silently ignored
            raise ValueError("ekf_lag_s: only with t_pred_s = auto (--t-pred auto)")
        require_positive(self, "max_part_age_s", at_most=10.0)
        if self.method not in get_args(PoseMethod):
            raise ValueError(f"method: must be forward or last_ekf, got {self.method!r}")
        if len(self.lever_arm_frd_m) != 3 or not all(abs(c) <= 10 for c in self.lever_arm_frd_m):
            # a RIS more than 10 m from the body origin is no drone's: a unit slip (mm)
            raise ValueError("lever_arm_frd_m: must be three numbers within ±10 m")


def propagate(
    state: UavState,
    t_pred_s: float,
    method: PoseMethod = "forward",
    lever_arm_frd_m: V3 = DEFAULT_LEVER_ARM_FRD_M,
    bias: ImuBias = ImuBias(),
    stationary: bool = False,
) -> RisPose:
    """One UavState in, the RIS pose at t_ref + t_pred out, each part propagated over
    its own age plus t_pred (``part_ages``)."""
    if method == "forward":
        ages = part_ages(state)
        pose = predict_forward(
            state.position_ned_m,
            state.velocity_ned_m_s,
            state.attitude_ned_rad,
            state.accel_body_m_s2,
            state.gyro_body_rad_s,
            t_pred_s,
            lever_arm_frd_m,
            bias,
            ages.position_ns / 1e9,
            ages.attitude_ns / 1e9,
        )
    else:
        pose = predict_last_ekf(state.position_ned_m, state.attitude_ned_rad, lever_arm_frd_m)
    t_pred_ns = round(t_pred_s * 1e9)
    return RisPose(
        seq=state.seq,
        t_target_ns=state.t_ref_ns + t_pred_ns,
        position_nwu_m=pose.position_nwu_m,
        attitude_nwu_rad=pose.attitude_nwu_rad,
        position_ned_m=pose.position_ned_m,
        attitude_ned_rad=pose.attitude_ned_rad,
        method=method,
        t_pred_ns=t_pred_ns,
        t_rx_ns=state.t_rx_ns,
        stationary=stationary,
        gyro_bias_body_rad_s=bias.gyro_body_rad_s,
        accel_bias_body_m_s2=bias.accel_body_m_s2,
    )


class Predictor:
    """Stateful predictor: bias estimation plus propagation, one call per sample."""

    def __init__(self, config: PredictorConfig = PredictorConfig()) -> None:
        self.config = config
        self.bias_estimator = BiasEstimator(config.stationarity)
        self.max_part_age_ns = round(config.max_part_age_s * 1e9)
        self.refused = {"part_age": 0, "stale": 0}

    def check(self, state: UavState) -> StaleState | None:
        """Whether a state may be used (``stale_part``); a refused one is counted and
        must reach neither ``step`` nor the bias estimator."""
        why = stale_part(state, self.max_part_age_ns)
        if why is not None:
            self.refused[why.kind] += 1
        return why

    def step(self, state: UavState, t_pred_s: float | None = None) -> RisPose:
        stationary = self.bias_estimator.update(state)
        c = self.config
        return propagate(
            state,
            c.fixed_t_pred_s if t_pred_s is None else t_pred_s,
            c.method,
            c.lever_arm_frd_m,
            self.bias_estimator.bias,
            stationary,
        )


__all__ = [
    "DEFAULT_LEVER_ARM_FRD_M",
    "DEFAULT_MAX_PART_AGE_S",
    "DEFAULT_T_PRED_S",
    "GRAVITY_M_S2",
    "BiasEstimator",
    "ImuBias",
    "PartAges",
    "Pose",
    "Predictor",
    "PredictorConfig",
    "StaleState",
    "StationarityConfig",
    "expected_specific_force_body",
    "part_ages",
    "predict_forward",
    "predict_last_ekf",
    "propagate",
    "stale_part",
]
