"""Predictor core against numbers derived by hand from the geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas import UavState
from services.predictor.core import (
    BiasEstimator,
    ImuBias,
    Predictor,
    PredictorConfig,
    StationarityConfig,
    predict_forward,
    predict_last_ekf,
    propagate,
)

G = 9.80665
L = 0.265  # lever arm, m below the body origin


def Rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def Ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def Rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def state(**kw: object) -> UavState:
    base = dict(
        seq=1,
        t_rx_ns=10**9,
        position_ned_m=(1.0, 2.0, -3.0),
        velocity_ned_m_s=(0.0, 0.0, 0.0),
        attitude_ned_rad=(0.0, 0.0, 0.0),
        accel_body_m_s2=(0.0, 0.0, -G),
        gyro_body_rad_s=(0.0, 0.0, 0.0),
    )
    base.update(kw)
    return UavState(**base)  # type: ignore[arg-type]


def test_zero_rates_and_zero_acceleration_extrapolate_velocity() -> None:
    T = 0.013
    pose = propagate(state(velocity_ned_m_s=(1.0, -2.0, 0.5)), T)
    assert pose.position_ned_m == pytest.approx((1 + T, 2 - 2 * T, -3 + 0.5 * T + L), abs=1e-12)
    assert pose.attitude_ned_rad == pytest.approx((0, 0, 0), abs=1e-15)
    # NWU: (x, -y, -z)
    assert pose.position_nwu_m == pytest.approx((1 + T, -(2 - 2 * T), 3 - 0.5 * T - L), abs=1e-12)
    assert pose.t_target_ns == 10**9 + 13_000_000
    assert pose.method == "forward"


def test_level_hover_reading_minus_g_has_no_world_acceleration() -> None:
    pose = propagate(state(), 0.5)  # long horizon: any residual acceleration would show
    assert pose.position_ned_m == pytest.approx((1.0, 2.0, -3.0 + L), abs=1e-12)


@pytest.mark.parametrize("T", [0.013, 0.5])
def test_constant_yaw_rate_gives_the_closed_form_rotation(T: float) -> None:
    r, yaw0 = 0.7, 0.3
    pose = propagate(state(attitude_ned_rad=(0.0, 0.0, yaw0), gyro_body_rad_s=(0, 0, r)), T)
    assert pose.attitude_ned_rad == pytest.approx((0, 0, yaw0 + r * T), abs=1e-12)
    assert pose.attitude_nwu_rad == pytest.approx((0, 0, -(yaw0 + r * T)), abs=1e-12)


def test_body_rate_on_a_pitched_body_composes_on_the_right() -> None:
    # q (x) dq: a body-z rate rotates about the *body* axis: R(T) = Ry(theta) Rz(r T).
    theta, r, T = 0.4, 1.1, 0.2
    pose = propagate(state(attitude_ned_rad=(0.0, theta, 0.0), gyro_body_rad_s=(0, 0, r)), T)
    roll, pitch, yaw = pose.attitude_ned_rad
    R_got = Rz(yaw) @ Ry(pitch) @ Rx(roll)
    np.testing.assert_allclose(R_got, Ry(theta) @ Rz(r * T), atol=1e-12)


def test_midpoint_rotation_of_the_specific_force() -> None:
    # Level, yawing at r, forward specific force a: the midpoint rule rotates the
    # acceleration by r T / 2, then p = 1/2 a_w T^2 (eqs. 9-11).
    r, T, a = 2.0, 0.1, 1.0
    pose = propagate(
        state(position_ned_m=(0, 0, 0), accel_body_m_s2=(a, 0, -G), gyro_body_rad_s=(0, 0, r)), T
    )
    ex = 0.5 * T * T * a * math.cos(r * T / 2)
    ey = 0.5 * T * T * a * math.sin(r * T / 2)
    assert pose.position_ned_m == pytest.approx((ex, ey, L), abs=1e-14)


@pytest.mark.parametrize(
    ("attitude", "offset_ned"),
    [
        ((math.pi / 2, 0.0, 0.0), (0.0, -L, 0.0)),  # right wing down: belly faces west
        ((-math.pi / 2, 0.0, 0.0), (0.0, L, 0.0)),
        ((0.0, math.pi / 2 - 1e-9, 0.0), (L, 0.0, 0.0)),  # nose up: belly faces north
        ((math.pi / 2, 0.0, math.pi / 2), (L, 0.0, 0.0)),  # heading east, rolled right
    ],
)
def test_lever_arm_under_large_attitudes(attitude: tuple, offset_ned: tuple) -> None:
    for pose in (
        predict_last_ekf((1.0, 2.0, -3.0), attitude),
        predict_forward((1.0, 2.0, -3.0), (0, 0, 0), attitude, (0, 0, 0), (0, 0, 0), 0.0),
    ):
        expected = np.add((1.0, 2.0, -3.0), offset_ned)
        assert pose.position_ned_m == pytest.approx(tuple(expected), abs=1e-8)


def test_gyro_bias_is_subtracted() -> None:
    b = ImuBias(gyro_body_rad_s=(0.01, -0.02, 0.03), accel_body_m_s2=(0.1, 0.0, 0.0))
    pose = predict_forward(
        (0, 0, 0), (0, 0, 0), (0.1, 0.2, 0.3), (0.1, 0.0, -G), (0.01, -0.02, 0.03), 0.2, bias=b
    )
    assert pose.attitude_ned_rad == pytest.approx((0.1, 0.2, 0.3), abs=1e-12)


def test_last_ekf_ignores_velocity_and_imu() -> None:
    s = state(
        velocity_ned_m_s=(5, 5, 5),
        gyro_body_rad_s=(1, 1, 1),
        accel_body_m_s2=(3, 3, 3),
        attitude_ned_rad=(0.1, 0.2, 0.3),
    )
    pose = propagate(s, 0.013, "last_ekf")
    assert pose.attitude_ned_rad == pytest.approx((0.1, 0.2, 0.3))
    lever = Rz(0.3) @ Ry(0.2) @ Rx(0.1) @ np.array([0, 0, L])
    assert pose.position_ned_m == pytest.approx(tuple(np.add((1.0, 2.0, -3.0), lever)), abs=1e-12)
    assert pose.t_target_ns == 10**9 + 13_000_000  # still the time it is used for


def _rest_samples(n: int, attitude: tuple, b_g: np.ndarray, b_a: np.ndarray, rng, noise=1.0):
    roll, pitch, _ = attitude
    # Gravity reaction at rest: -R^T g = g (sin p, -cos p sin r, -cos p cos r).
    f0 = G * np.array(
        [math.sin(pitch), -math.cos(pitch) * math.sin(roll), -math.cos(pitch) * math.cos(roll)]
    )
    for k in range(n):
        yield state(
            seq=k,
            attitude_ned_rad=attitude,
            accel_body_m_s2=tuple(f0 + b_a + rng.normal(0, 0.01 * noise, 3)),
            gyro_body_rad_s=tuple(b_g + rng.normal(0, 0.0005 * noise, 3)),
        )


def test_bias_estimation_recovers_an_injected_bias_and_keeps_it_in_flight() -> None:
    rng = np.random.default_rng(3)
    b_g = np.array([0.006, -0.004, 0.008])  # ~0.5 deg/s turn-on bias
    b_a = np.array([0.15, -0.10, 0.12])
    attitude = (0.03, -0.05, 1.0)
    est = BiasEstimator()
    flags = [est.update(s) for s in _rest_samples(400, attitude, b_g, b_a, rng)]
    assert not any(flags[:49]) and all(flags[49:])  # one full 50-sample window first
    # 400 samples: standard error 0.0005/20 and 0.01/20
    np.testing.assert_allclose(est.bias.gyro_body_rad_s, b_g, atol=1e-4)
    np.testing.assert_allclose(est.bias.accel_body_m_s2, b_a, atol=2e-3)
    # Moving: not stationary, the bias is kept.
    moving = state(velocity_ned_m_s=(0.5, 0, 0), gyro_body_rad_s=(0.3, 0, 0))
    assert not est.update(moving)
    np.testing.assert_allclose(est.bias.gyro_body_rad_s, b_g, atol=1e-4)


def test_predictor_applies_the_estimated_bias() -> None:
    rng = np.random.default_rng(4)
    b_g = np.array([0.0, 0.0, 0.008])
    pred = Predictor(PredictorConfig(t_pred_s=0.5))
    for s in _rest_samples(200, (0.0, 0.0, 0.0), b_g, np.zeros(3), rng, noise=0.0):
        pred.step(s)
    pose = pred.step(state(velocity_ned_m_s=(1.0, 0, 0), gyro_body_rad_s=tuple(b_g)))
    assert not pose.stationary
    assert pose.attitude_ned_rad == pytest.approx((0, 0, 0), abs=1e-9)  # bias fully removed
    assert pose.gyro_bias_body_rad_s == pytest.approx(tuple(b_g), abs=1e-12)


def test_hover_vibration_is_not_stationary() -> None:
    rng = np.random.default_rng(5)
    est = BiasEstimator()
    flags = [
        est.update(s)
        for s in _rest_samples(200, (0, 0, 0), np.zeros(3), np.zeros(3), rng, noise=20.0)
    ]  # 0.2 m/s2, 0.01 rad/s
    assert not any(flags)
    assert est.bias == ImuBias()


def test_a_second_stationary_phase_replaces_the_estimate() -> None:
    rng = np.random.default_rng(6)
    est = BiasEstimator(StationarityConfig(window_samples=20))
    for s in _rest_samples(100, (0, 0, 0), np.array([0.005, 0, 0]), np.zeros(3), rng, 0.0):
        est.update(s)
    est.update(state(velocity_ned_m_s=(1.0, 0, 0)))
    for s in _rest_samples(100, (0, 0, 0), np.array([0.0, 0.007, 0]), np.zeros(3), rng, 0.0):
        est.update(s)
    assert est.phases == 2
    assert est.bias.gyro_body_rad_s == pytest.approx((0.0, 0.007, 0.0), abs=1e-12)


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        ({"window_samples": 1}, "window_samples"),
        ({"max_speed_m_s": -1.0}, "max_speed_m_s"),
        ({"max_gyro_std_rad_s": float("nan")}, "max_gyro_std_rad_s"),
    ],
)
def test_stationarity_config_is_validated(kw: dict, needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        StationarityConfig(**kw)


def test_predictor_config_is_validated() -> None:
    with pytest.raises(ValueError, match="t_pred_s"):
        PredictorConfig(t_pred_s=-0.1)
    with pytest.raises(ValueError, match="method"):
        PredictorConfig(method="psychic")  # type: ignore[arg-type]


def test_delay_estimator_is_a_running_median_after_enough_samples() -> None:
    from services.predictor.core import DelayEstimator

    est = DelayEstimator(fallback_s=0.013, window=5, min_samples=3)
    assert est.t_pred_s() == 0.013
    for d_ms in (7, 9):
        est.add(d_ms * 1_000_000)
    assert est.t_pred_s() == 0.013  # two samples: not yet
    est.add(8_000_000)
    assert est.t_pred_s() == pytest.approx(0.008)
    est.add(-1)  # clock glitch: ignored
    est.add(500_000_000)  # beyond max_s: ignored
    assert est.n == 3
    for d_ms in (20, 21, 22):  # window of 5: the median moves with the newest
        est.add(d_ms * 1_000_000)
    assert est.t_pred_s() == pytest.approx(0.020)


def test_delay_estimator_adds_the_ekf_lag_only_to_measured_delays() -> None:
    from services.predictor.core import DelayEstimator

    est = DelayEstimator(fallback_s=0.013, min_samples=3, offset_s=0.022)
    est.add(7_000_000)
    assert est.t_pred_s() == 0.013  # not enough samples: the configured horizon as is
    for d_ms in (9, 8):
        est.add(d_ms * 1_000_000)
    assert est.t_pred_s() == pytest.approx(0.008 + 0.022)


# --- parts of one state are not of one age (docs/frames.md, Parts of one state) -------

S = 1_000_000_000  # ns
T_SAMPLE_NS = 5 * S  # t_sample_ns: the reference part's flight-controller time, mapped


def aged(pos_ms: float, att_ms: float, imu_ms: float, **kw: object) -> UavState:
    """A state whose parts carry flight-controller times (ms of boot clock); the newer of
    attitude and IMU is mapped to T_SAMPLE_NS and read 1 ms later."""
    base: dict = dict(
        t_fc_position_ns=round(pos_ms * 1e6),
        t_fc_attitude_ns=round(att_ms * 1e6),
        t_fc_imu_ns=round(imu_ms * 1e6),
        t_sample_ns=T_SAMPLE_NS,
        t_rx_ns=T_SAMPLE_NS + 1_000_000,
    )
    base.update(kw)
    return state(**base)


@pytest.mark.parametrize(("att_ms", "imu_ms"), [(1000.0, 1000.0), (999.0, 1000.0)])
def test_a_position_8_ms_older_is_propagated_over_8_ms_plus_t_pred(
    att_ms: float, imu_ms: float
) -> None:
    # Constant velocity, level, no rotation: p(t) = p0 + v (t - t_pos), and the target
    # is t_ref + T with t_ref the newer of attitude and IMU (1000 ms), 8 ms after the
    # position was sampled: p = p0 + v (0.008 + T). The attitude does not move.
    v, T = (2.0, -1.0, 0.5), 0.013
    pose = propagate(aged(992.0, att_ms, imu_ms, velocity_ned_m_s=v), T)
    h = 0.008 + T
    assert pose.position_ned_m == pytest.approx(
        (1.0 + 2.0 * h, 2.0 - 1.0 * h, -3.0 + 0.5 * h + L), abs=1e-12
    )
    assert pose.attitude_ned_rad == pytest.approx((0, 0, 0), abs=1e-15)
    assert pose.t_target_ns == T_SAMPLE_NS + 13_000_000  # the common target time
    assert pose.t_pred_ns == 13_000_000


def test_a_yaw_rate_turns_the_attitude_over_its_own_age_plus_t_pred() -> None:
    # Attitude sampled at 994 ms, the IMU (the reference) at 1000 ms: the yaw at the
    # target is psi0 + r (0.006 + T). Level with the lever arm along body z: the
    # yaw moves no position, and f = (0, 0, -g) stays the gravity reaction.
    r, psi0, T = 0.5, 0.3, 0.013
    pose = propagate(
        aged(1000.0, 994.0, 1000.0, attitude_ned_rad=(0, 0, psi0), gyro_body_rad_s=(0, 0, r)), T
    )
    assert pose.attitude_ned_rad == pytest.approx((0, 0, psi0 + r * (0.006 + T)), abs=1e-12)
    assert pose.position_ned_m == pytest.approx((1.0, 2.0, -3.0 + L), abs=1e-12)


def test_the_acceleration_is_rotated_at_the_midpoint_of_the_positions_own_interval() -> None:
    # Level, yawing at r from yaw 0 at the attitude's time (2 ms before the reference),
    # forward specific force a; the position is 8 ms old, so it spans [-8 ms, T] around
    # the reference, T_p = 0.021 s, midpoint at T_p / 2 - 8 ms = 2.5 ms after the
    # reference, 4.5 ms after the attitude's sample: a_w = a (cos 4.5r, sin 4.5r) and
    # p = 1/2 a_w T_p^2 (eqs. 9-11); the yaw at the target is r (0.002 + T).
    r, a, T = 2.0, 1.0, 0.013
    st = aged(
        992.0,
        998.0,
        1000.0,
        position_ned_m=(0, 0, 0),
        accel_body_m_s2=(a, 0, -G),
        gyro_body_rad_s=(0, 0, r),
    )
    pose = propagate(st, T)
    Tp, mid = 0.021, 0.0045
    ex = 0.5 * Tp * Tp * a * math.cos(r * mid)
    ey = 0.5 * Tp * Tp * a * math.sin(r * mid)
    assert pose.position_ned_m == pytest.approx((ex, ey, L), abs=1e-14)
    assert pose.attitude_ned_rad == pytest.approx((0, 0, r * 0.015), abs=1e-12)


def test_without_flight_controller_times_the_output_is_as_before() -> None:
    # An imported state, an old recording: one age for the whole state, the paper's
    # form; the same when all three times are equal.
    kw = dict(
        velocity_ned_m_s=(0.4, -0.2, 0.1),
        attitude_ned_rad=(0.1, -0.2, 0.3),
        accel_body_m_s2=(0.5, -0.3, -9.5),
        gyro_body_rad_s=(0.2, -0.1, 0.4),
    )
    plain = propagate(state(**kw), 0.013)
    paper = predict_forward(
        (1.0, 2.0, -3.0), kw["velocity_ned_m_s"], kw["attitude_ned_rad"],  # type: ignore[arg-type]
        kw["accel_body_m_s2"], kw["gyro_body_rad_s"], 0.013,  # type: ignore[arg-type]
    )  # fmt: skip
    assert plain.position_ned_m == paper.position_ned_m  # exactly, not approximately
    assert plain.attitude_ned_rad == paper.attitude_ned_rad
    same_age = propagate(state(**kw, t_fc_position_ns=7, t_fc_attitude_ns=7, t_fc_imu_ns=7), 0.013)
    assert same_age.position_ned_m == paper.position_ned_m
    assert same_age.attitude_ned_rad == paper.attitude_ned_rad
    assert plain.t_target_ns == 10**9 + 13_000_000  # t_rx_ns + T without t_sample_ns


def test_a_part_older_than_the_bound_is_refused_and_counted() -> None:
    pred = Predictor(PredictorConfig(max_part_age_s=0.1))
    # read the moment the newest part was sampled, so that only the lag behind it counts
    at_once = T_SAMPLE_NS
    assert pred.check(aged(900.0, 1000.0, 1000.0, t_rx_ns=at_once)) is None  # at the bound
    why = pred.check(aged(899.0, 1000.0, 1000.0))  # 101 ms behind the attitude
    assert why is not None and why.kind == "part_age"
    assert why.text == "position part 101 ms older than the newest part"
    why = pred.check(aged(1000.0, 850.0, 1000.0))  # an attitude 150 ms behind the IMU
    assert why is not None and why.kind == "part_age" and why.text.startswith("attitude")
    # A position newer than the attitude and IMU: the attitude is then 120 ms behind it.
    assert pred.check(aged(1120.0, 1000.0, 1000.0)).kind == "part_age"  # type: ignore[union-attr]
    assert pred.refused == {"part_age": 3, "stale": 0}


def test_a_state_read_long_after_its_parts_were_sampled_is_refused() -> None:
    pred = Predictor(PredictorConfig(max_part_age_s=0.1))
    # All parts of one age, mapped to 5 s, read 150 ms later (a frozen mav-ingest
    # draining its serial buffer): every part is 150 ms old.
    why = pred.check(aged(1000.0, 1000.0, 1000.0, t_rx_ns=T_SAMPLE_NS + 150_000_000))
    assert why is not None and why.kind == "stale"
    assert why.text == "position part sampled 150 ms before the state was read"
    # 60 ms behind the attitude and read 60 ms after the attitude: neither bound alone,
    # but the position was sampled 120 ms before the read.
    why = pred.check(aged(940.0, 1000.0, 1000.0, t_rx_ns=T_SAMPLE_NS + 60_000_000))
    assert why is not None and why.kind == "stale" and "120 ms" in why.text
    # 40 + 50 ms: 90 ms, inside the bound.
    assert pred.check(aged(960.0, 1000.0, 1000.0, t_rx_ns=T_SAMPLE_NS + 50_000_000)) is None
    # Without t_sample_ns the state says nothing of its local time: only the relative
    # check can be made.
    assert pred.check(aged(1000.0, 1000.0, 1000.0, t_sample_ns=None, t_rx_ns=9 * S)) is None
    assert pred.check(state(t_rx_ns=9 * S)) is None  # no times at all
    assert pred.refused == {"part_age": 0, "stale": 2}


def test_max_part_age_is_validated() -> None:
    with pytest.raises(ValueError, match="max_part_age_s"):
        PredictorConfig(max_part_age_s=0.0)
    assert PredictorConfig().max_part_age_s == 0.1
