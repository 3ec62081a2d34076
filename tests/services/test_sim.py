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
    model = VnaModel(VnaConfig(system_loss_db=200.0), s.tx_nwu_m, s.rx_nwu_m, s.ris_target_nwu_m)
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
    assert v.s21_db == pytest.approx(-71, abs=3)  # all off: the board boots with no pattern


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
