"""Simulators against their specifications: the hover figures of docs/simulation.md, the
IMU filter, reproducibility, MAVLink and motion capture over the real interfaces,
the board's wire time, and S21 in the specular and steered geometries."""

from __future__ import annotations

import math

import numpy as np
import pytest

from liveris.kernel.ris import Link
from liveris.kernel.scenarios import SCENARIOS
from liveris.lab.fakes.ris_board import FakeRisBoard
from liveris.lab.sim.services import SimUavService, SimUavSettings, SimVnaService
from liveris.lab.sim.vehicle import Biquad, VehicleConfig, VehicleSim
from liveris.lab.sim.vna import VnaConfig, VnaModel
from schemas import McsPose, UavState, VnaS21
from services.mav_ingest.core import IngestConfig
from services.mav_ingest.service import MavIngestService
from services.optimizer.core import Optimizer, OptimizerConfig
from tests.support import Bus, running, until

G = 9.80665


def fly(config: VehicleConfig, rate_hz: float = 100.0) -> list:
    sim = VehicleSim(config)
    out = []
    for k in range(int(config.duration_s * rate_hz)):
        sim.advance_to(k / rate_hz)
        out.append(sim.outputs())
    return out


@pytest.fixture(scope="module")
def flight() -> tuple[VehicleConfig, list]:
    c = VehicleConfig(hover_s=30.0)
    return c, fly(c)


def test_hover_wanders_like_reference_section_5(flight) -> None:
    c, out = flight
    hover = [o for o in out if o.phase == "hover" and o.t_s > c.hover_start_s + 2]
    P = np.array([o.true_position_ned_m for o in hover])
    E = np.array([o.true_attitude_ned_rad for o in hover])
    sigma_cm = P.std(axis=0) * 100
    assert 2 <= sigma_cm[0] <= 5 and 2 <= sigma_cm[1] <= 5  # sigma_xy 2-5 cm
    assert 1 <= sigma_cm[2] <= 3  # sigma_z 1-3 cm
    assert np.all((E[:, :2].std(axis=0) >= 0.01) & (E[:, :2].std(axis=0) <= 0.03))
    assert np.linalg.norm(P.mean(axis=0) - c.hover_ned_m) < 0.03  # holds the target
    ekf = np.array([o.ekf_position_ned_m for o in hover])
    lag_steps = round(c.ekf_lag_s * 100)
    err = ekf[lag_steps:] - P[:-lag_steps]  # the EKF's coloured error, lag removed
    assert np.all(np.abs(err.std(axis=0) - c.ekf_pos_std_m) < 0.6 * c.ekf_pos_std_m)


def test_ground_phase_reads_gravity_plus_bias(flight) -> None:
    c, out = flight
    ground = [o for o in out if o.phase == "ground" and o.t_s > 0.5]
    accel = np.array([o.imu_accel_body_m_s2 for o in ground]).mean(axis=0)
    gyro = np.array([o.imu_gyro_body_rad_s for o in ground])
    assert accel[2] == pytest.approx(-G, abs=4 * c.accel_turn_on_bias_m_s2)
    assert np.abs(gyro.mean(axis=0)).max() < 4 * c.gyro_turn_on_bias_rad_s
    assert gyro.std(axis=0).max() < 0.005  # filtered noise only: rotors are off
    assert all(np.allclose(o.true_velocity_ned_m_s, 0) for o in ground)
    # the RIS centre 0.265 m below a body origin 0.30 m above the floor
    assert -ground[0].true_ris_position_ned_m[2] == pytest.approx(0.035, abs=0.005)


def test_flight_plan_and_reproducibility() -> None:
    c = VehicleConfig(ground_s=1, climb_s=1, hover_s=2, descend_s=1, ground_after_s=1)
    sim = VehicleSim(c)
    phases = {}
    for k in range(60):
        sim.advance_to(k / 10)
        phases.setdefault(sim.phase(), k / 10)
    assert phases == {"ground": 0.0, "climb": 1.0, "hover": 2.0, "descend": 4.0, "landed": 5.0}
    a, b = VehicleSim(c), VehicleSim(c)
    a.advance_to(2.5)
    for t in (0.7, 1.9, 2.5):  # sampled differently, same flight
        b.advance_to(t)
    np.testing.assert_array_equal(a.outputs().true_position_ned_m, b.outputs().true_position_ned_m)
    other = VehicleSim(VehicleConfig(seed=2, ground_s=1, climb_s=1, hover_s=2))
    other.advance_to(2.5)
    assert not np.allclose(other.outputs().true_position_ned_m, a.outputs().true_position_ned_m)


@pytest.mark.parametrize("f_hz", [1.0, 20.0, 80.0, 200.0])
def test_imu_filter_is_a_20_hz_butterworth(f_hz: float) -> None:
    fs, fc = 1000.0, 20.0
    filt = Biquad(fc, fs, 1)
    t = np.arange(4000) / fs
    y = np.array([filt(np.array([math.sin(2 * math.pi * f_hz * ti)]))[0] for ti in t])
    gain = y[2000:].std() * math.sqrt(2)
    # bilinear-transformed 2nd-order Butterworth: |H| = 1/sqrt(1 + (tan(pi f/fs)/tan(pi fc/fs))^4)
    want = 1 / math.sqrt(1 + (math.tan(math.pi * f_hz / fs) / math.tan(math.pi * fc / fs)) ** 4)
    assert gain == pytest.approx(want, rel=0.02)


def test_sim_uav_speaks_mavlink_and_publishes_mocap(bus: Bus) -> None:
    states, mcs = bus.collect("uav/state"), bus.collect("mcs/pose")
    sim = SimUavService(SimUavSettings(VehicleConfig(ground_s=30)), bus.options)
    with running(sim):
        ingest = MavIngestService(IngestConfig(device=sim.transport.device), bus.options)
        with running(ingest):
            assert until(lambda: len(states) >= 60 and len(mcs) >= 120, 10)
            n_s, n_m, t0 = len(states), len(mcs), states[-1][0]
            assert until(lambda: states[-1][0] - t0 > 1_000_000_000, 5)
            rate_state = (len(states) - n_s) / ((states[-1][0] - t0) / 1e9)
            t1 = mcs[n_m - 1][0]
            rate_mcs = (len(mcs) - n_m) / ((mcs[-1][0] - t1) / 1e9)
    assert 45 <= rate_state <= 55 and 90 <= rate_mcs <= 110
    s = UavState.decode(states[-1][1])
    assert s.accel_body_m_s2[2] == pytest.approx(-G, abs=0.8)  # on the floor, with bias
    assert s.velocity_ned_m_s == pytest.approx((0, 0, 0), abs=0.05)
    m = McsPose.decode(mcs[-1][1])
    assert m.position_nwu_m[2] == pytest.approx(0.035, abs=0.005)  # NWU: up is +z
    assert m.position_nwu_m[0] == pytest.approx(1.2, abs=0.01)  # below the (ii) target
    assert abs(m.t_ns - mcs[-1][0]) < 50_000_000  # local clock


def test_board_wire_time_and_latency_timer() -> None:
    import serial

    for latency_s, floor_s in ((0.0, 0.0033), (0.016, 0.016)):
        with (
            FakeRisBoard(latency_timer_s=latency_s) as board,
            serial.Serial(board.device, 115200, timeout=1) as port,
        ):
            import time

            t0 = time.perf_counter()
            port.write(b"!0x" + b"0" * 30 + b"\n")
            assert port.read_until(b"\n") == b"#OK\n"
            assert time.perf_counter() - t0 >= floor_s  # 34 + 4 bytes at 115200 Bd


def _vna(name: str) -> tuple[VnaModel, np.ndarray, tuple]:
    s = SCENARIOS[name]
    model = VnaModel(VnaConfig(), s.tx_nwu_m, s.rx_nwu_m, s.ris_target_nwu_m)
    opt = Optimizer(
        OptimizerConfig(
            link=Link(s.tx_nwu_m, s.rx_nwu_m),
            solver="exact",
            static_position_nwu_m=s.ris_target_nwu_m,
        )
    )
    return model, opt.update(s.ris_target_nwu_m, (0.0, 0.0, 0.0)).bits, s.ris_target_nwu_m


def test_s21_off_equals_optimal_in_the_specular_geometry() -> None:
    model, bits, target = _vna("i")
    on = model.summary_db(model.s21(target, (0, 0, 0), bits, noise=False))[0]
    off = model.summary_db(model.s21(target, (0, 0, 0), np.zeros(120, bool), noise=False))[0]
    assert abs(on - off) < 0.5
    assert -56 < off < -45  # the paper measured -50.5 dB in scenario (i)


def test_s21_optimal_beats_off_when_steering() -> None:
    model, bits, target = _vna("ii")
    on = model.summary_db(model.s21(target, (0, 0, 0), bits, noise=False))[0]
    off = model.summary_db(model.s21(target, (0, 0, 0), np.zeros(120, bool), noise=False))[0]
    assert on - off > 8


def test_s21_noise_floor() -> None:
    s = SCENARIOS["ii"]
    model = VnaModel(
        VnaConfig(system_loss_db=200.0, residual=False), s.tx_nwu_m, s.rx_nwu_m, s.ris_target_nwu_m
    )
    x = model.s21(s.ris_target_nwu_m, (0, 0, 0), np.zeros(120, bool))
    assert 10 * math.log10(np.mean(np.abs(x) ** 2)) == pytest.approx(-100, abs=1.0)


def test_sim_vna_publishes_at_50_hz(bus: Bus) -> None:
    s21 = bus.collect("vna/s21")
    s = SCENARIOS["ii"]
    model = VnaModel(VnaConfig(), s.tx_nwu_m, s.rx_nwu_m, s.ris_target_nwu_m)
    with running(SimVnaService(model.config, bus.options)):
        pose = McsPose(t_ns=0, position_nwu_m=s.ris_target_nwu_m, attitude_nwu_rad=(0, 0, 0))
        assert until(lambda: (bus.put("mcs/pose", pose.encode()), len(s21) > 5)[1], 5)
        n, t0 = len(s21), s21[-1][0]
        assert until(lambda: s21[-1][0] - t0 > 1_000_000_000, 5)
        rate = (len(s21) - n) / ((s21[-1][0] - t0) / 1e9)
    assert 45 <= rate <= 55
    v = VnaS21.decode(s21[-1][1])
    # All off (the board boots with no pattern): the elements' -71.2 dB with the gate's
    # residual, body -74.2 and direct path -77.8 dB (docs/simulation.md, What the gate
    # keeps), -66.4 dB at seed 2's phases.
    assert v.s21_db == pytest.approx(-66.4, abs=3)


def test_sim_vna_survives_a_flood_of_poses_and_latches(bus: Bus) -> None:
    """Its callbacks appended to the histories while the sweep loop walked them:
    'deque mutated during iteration' killed it in 7 of 7 runs of 20-180 s."""
    import sys
    import time

    s21 = bus.collect("vna/s21")
    s = SCENARIOS["ii"]
    model = VnaModel(VnaConfig(rate_hz=1000.0), s.tx_nwu_m, s.rx_nwu_m, s.ris_target_nwu_m)
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # hand the GIL over as often as possible: the race shows
    try:
        with running(SimVnaService(model.config, bus.options)) as vna:
            t_end = time.monotonic() + 3.0
            k = 0
            while time.monotonic() < t_end:
                k += 1
                t_ns = time.time_ns()
                bus.put(
                    "mcs/pose",
                    McsPose(
                        t_ns=t_ns, position_nwu_m=s.ris_target_nwu_m, attitude_nwu_rad=(0, 0, 0)
                    ).encode(),
                )
                if k % 4 == 0:
                    bus.put("ris/latched", f'{{"t_ns": {t_ns}, "hex": "{"F" * 30}"}}')
            n = len(s21)
            assert until(lambda: len(s21) > n + 10, 5), "the sweep loop stopped"
            assert vna.status()["malformed"] == 0
    finally:
        sys.setswitchinterval(interval)
    assert k > 1000  # a flood, not a trickle


def test_sim_vna_counts_a_pattern_for_another_board(
    bus: Bus, capfd: pytest.CaptureFixture[str]
) -> None:
    """A latched hex of the wrong length printed a traceback per sample, counted nothing."""
    s = SCENARIOS["ii"]
    model = VnaModel(VnaConfig(), s.tx_nwu_m, s.rx_nwu_m, s.ris_target_nwu_m)
    with running(SimVnaService(model.config, bus.options)) as vna:
        for _ in range(3):
            bus.put("ris/latched", '{"t_ns": 1, "hex": "FFFF"}')
        assert until(lambda: vna.status()["malformed"] == 3)
    assert "Traceback" not in capfd.readouterr().err


# --- trajectories (docs/simulation.md, Trajectories) ---------------------------------
CALM = {"gust_std_m_s": (0.0, 0.0, 0.0), "torque_std_rad_s2": 0.0}
SHORT = {"ground_s": 0.5, "climb_s": 2.0, "settle_s": 2.0, "hover_s": 1.0}


def fly_trajectory(c: VehicleConfig, until_phase_ends: str, rate_hz: float = 100.0):
    """(outputs, reference at each) through the end of the phase named."""
    sim = VehicleSim(c)
    starts = dict((n, t) for n, t in reversed(sim.phases()))  # a name's first start
    names = [n for n, _ in sim.phases()]
    t_end = sim.phases()[names.index(until_phase_ends) + 1][1]
    out, ref = [], []
    for k in range(1, int(t_end * rate_hz)):
        sim.advance_to(k / rate_hz)
        out.append(sim.outputs())
        j = min(max(sim.k - sim._ref_k0, 0), len(sim._ref.yaw_rad) - 1)
        ref.append((sim._ref.position_ned_m[j], sim._ref.velocity_ned_m_s[j]))
    return sim, starts, out, ref


def test_trajectory_flight_plan_names_each_phase() -> None:
    sim = VehicleSim(VehicleConfig(trajectory="line", **SHORT))
    assert [n for n, _ in sim.phases()] == [
        "ground", "climb", "hover", "line-out", "line", "line-back", "hover", "descend", "landed"
    ]  # fmt: skip
    assert sim.duration_s == pytest.approx(sim.phases()[-1][1] + sim.config.ground_after_s)


def test_line_is_tracked_with_the_pd_loops_ramp_error() -> None:
    """At a constant velocity v the error e = p_ref - p obeys (small angles, the attitude
    loop settled) e'' + kd e' + kp e = k_drag v: the drag that nothing feeds forward
    leaves e = k_drag v / kp behind, along the track."""
    v = 1.0
    c = VehicleConfig(trajectory="line", speed_m_s=v, line_length_m=16.0, **SHORT, **CALM)
    _, starts, out, ref = fly_trajectory(c, "line-out")
    t0 = starts["line-out"] + 5.0  # the cruise, 3.4 s after the ramp: the loop settled
    cruise = [(o, r) for o, r in zip(out, ref, strict=True) if t0 <= o.t_s < t0 + 2.0]
    e = np.array([r[0] - o.true_position_ned_m for o, r in cruise])
    assert np.allclose([np.linalg.norm(r[1]) for _, r in cruise], v)
    assert np.median(e[:, 0]) == pytest.approx(c.drag_per_s * v / c.pos_kp, rel=0.03)
    assert np.abs(e[:, 1:]).max() < 0.002


def test_circle_is_tracked_as_the_closed_loop_says() -> None:
    """Linearised: p'' = H(s) (kp e + kd e' + a_ref) - k_drag p', H the attitude loop's
    w^2 / (s^2 + 2 zeta w s + w^2); so e / p_ref = (s^2 (1 - H) + k_drag s) / (s^2 +
    k_drag s + H (kp + kd s)), at s = j v / r on the circle."""
    r, v = 1.5, 1.0
    c = VehicleConfig(trajectory="circle", speed_m_s=v, radius_m=r, laps=2, **SHORT, **CALM)
    _, starts, out, ref = fly_trajectory(c, "circle")
    s = 1j * v / r
    w, z = c.att_omega_n, c.att_zeta
    h = w**2 / (s**2 + 2 * z * w * s + w**2)
    k = c.drag_per_s
    gain = abs((s**2 * (1 - h) + k * s) / (s**2 + k * s + h * (c.pos_kp + c.pos_kd * s)))
    t0 = starts["circle"] + 2 * math.pi * r / v  # the second lap
    e = [
        np.linalg.norm(rf[0] - o.true_position_ned_m)
        for o, rf in zip(out, ref, strict=True)
        if t0 <= o.t_s < t0 + 5.0
    ]
    assert np.median(e) == pytest.approx(r * gain, rel=0.05)  # 4.8 cm
    assert np.ptp(e) < 0.1 * r * gain  # steady: the same error all round


@pytest.fixture(scope="module")
def travel_flight():
    """40 m of line at 1 m/s, 2 rad from north, facing the way it goes: its first 20 m."""
    c = VehicleConfig(
        trajectory="line",
        speed_m_s=1.0,
        yaw_mode="travel",
        line_length_m=40.0,
        line_heading_rad=2.0,
        **SHORT,
    )
    return c, *fly_trajectory(c, "line-out", rate_hz=1000.0)


def test_travel_yaw_faces_the_velocity_in_flight(travel_flight) -> None:
    _, _, starts, out, _ = travel_flight
    t0 = starts["line-out"] + 6.0  # a turn of 2 rad (3 s), the ramp (0.8 s): the cruise
    cruise = [o for o in out if t0 <= o.t_s < t0 + 15.0]
    heading = [math.atan2(o.true_velocity_ned_m_s[1], o.true_velocity_ned_m_s[0]) for o in cruise]
    yaw = [o.true_attitude_ned_rad[2] for o in cruise]
    assert np.median(yaw) == pytest.approx(2.0, abs=0.01)  # the line's heading
    # the gusts swing the velocity (up to 0.15 m/s across the track at 1 m/s), the yaw
    # holds the reference's: it faces the way the vehicle goes, give or take that
    miss = np.abs(np.subtract(yaw, heading))
    assert np.median(miss) < 0.05 and miss.max() < 0.2


def test_ekf_degrades_with_speed_as_its_model_says(travel_flight) -> None:
    """At 1 m/s the lag is ekf_lag_s + 5 ms/(m/s) and each fix carries a second error,
    std 10 mm/(m/s): per axis sqrt(2^2 + 10^2) = 10.2 mm against the hover's 2 mm."""
    c, _, starts, out, _ = travel_flight
    v = 1.0
    t0 = starts["line-out"] + 6.0
    idx = [i for i, o in enumerate(out) if t0 <= o.t_s < t0 + 15.0]
    ekf = np.array([out[i].ekf_position_ned_m for i in idx])
    true = np.array([out[i].true_position_ned_m for i in idx])
    vel = np.array([out[i].true_velocity_ned_m_s for i in idx])
    along = vel.mean(axis=0) / np.linalg.norm(vel.mean(axis=0))
    lag_s = -np.mean((ekf - true) @ along) / np.mean(np.linalg.norm(vel, axis=1))
    assert lag_s == pytest.approx(c.ekf_lag_s + c.ekf_lag_s_per_m_s * v, abs=0.002)
    shift = round((c.ekf_lag_s + c.ekf_lag_s_per_m_s * v) * 1000)  # samples at 1 kHz
    lagged = np.array([out[i - shift].true_position_ned_m for i in idx])
    std = (ekf - lagged).std(axis=0)
    want = math.hypot(c.ekf_pos_std_m, c.ekf_pos_std_m_per_m_s * v)
    assert np.sqrt(np.mean(std**2)) == pytest.approx(want, rel=0.25)
    # hover: test_hover_wanders_like_reference_section_5 finds ekf_pos_std_m there


def test_tracking_with_gusts_stays_within_the_documented_bound() -> None:
    """docs/simulation.md, Trajectories: the calm flight's error plus the hover's wander
    (sigma_xy <= 5 cm a axis): the horizontal error stays under e_calm + 3 * 5 * sqrt(2)
    cm; at 2 m/s on the circle e_calm is the closed loop's r |E(j v / r)| = 4.6 cm."""
    r, v = 1.5, 2.0
    c = VehicleConfig(trajectory="circle", speed_m_s=v, radius_m=r, **SHORT)
    _, starts, out, ref = fly_trajectory(c, "circle")
    s = 1j * v / r
    w, z = c.att_omega_n, c.att_zeta
    h = w**2 / (s**2 + 2 * z * w * s + w**2)
    k = c.drag_per_s
    e_calm = r * abs((s**2 * (1 - h) + k * s) / (s**2 + k * s + h * (c.pos_kp + c.pos_kd * s)))
    e = [
        np.linalg.norm((rf[0] - o.true_position_ned_m)[:2])
        for o, rf in zip(out, ref, strict=True)
        if o.t_s >= starts["circle-in"]
    ]
    assert max(e) < e_calm + 3 * 0.05 * math.sqrt(2)
