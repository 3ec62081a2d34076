"""The flight controller's clock is put on the motion capture's without absorbing the
EKF's lag: simulated lab flights whose clock offsets and EKF lag are known by
construction (liveris/lab/lab_files.py), imported as a lab imports its files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from liveris.analysis.evaluate import error_metrics, load, predictions, truth_series
from liveris.analysis.importer import ImportSettings, build, write
from liveris.analysis.report import alignment_warning
from liveris.analysis.results import evaluate_flight
from liveris.analysis.sync import body_rates_from_attitude, rate_offset
from liveris.lab.lab_files import LabFlightConfig, simulate
from liveris.lab.lab_files import write as write_lab
from liveris.lab.sim.vehicle import VehicleConfig


def _lab(tmp_path: Path, name: str, **kw: float) -> tuple[LabFlightConfig, Path, Path]:
    vehicle = VehicleConfig(
        seed=int(kw.pop("seed", 4)),
        hover_s=20.0,
        ekf_lag_s=kw.pop("ekf_lag_s", 0.020),
        imu_filter_hz=kw.pop("imu_filter_hz", 20.0),
    )
    config = LabFlightConfig(vehicle=vehicle, **kw)
    return (config, *write_lab(simulate(config), tmp_path / name))


@pytest.mark.parametrize(
    ("fc_clock_s", "mcs_clock_s", "ekf_lag_s", "gyro_filter_hz"),
    # -13 ms; -309.5 s with a 60 ms lag and the gyro filtered at 40 Hz (the log says so)
    [(20.0, 19.987, 0.020, 20.0), (312.5, 3.0, 0.060, 40.0)],
)
def test_the_offset_is_found_whatever_the_ekf_lag(
    tmp_path: Path, fc_clock_s: float, mcs_clock_s: float, ekf_lag_s: float, gyro_filter_hz: float
) -> None:
    config, bin_path, mcs_path = _lab(
        tmp_path,
        "f",
        fc_clock_s=fc_clock_s,
        mcs_clock_s=mcs_clock_s,
        ekf_lag_s=ekf_lag_s,
        imu_filter_hz=gyro_filter_hz,
    )
    unwritten = str(tmp_path / "f.mcap")
    imp = build(ImportSettings(bin=str(bin_path), mcs=str(mcs_path), output=unwritten))
    true_ms = config.true_fc_offset_s * 1e3
    assert imp.fc_alignment["fc_alignment"] == "angular rates"
    assert imp.fc_alignment["gyro_filter_hz"] == f"{gyro_filter_hz:g}"  # INS_GYRO_FILTER
    # Within a millisecond, a twentieth of the lag the position method absorbed, and
    # within three of its own sigmas: the uncertainty it states is honest.
    error_ms = abs(imp.offsets_ms["fc"] - true_ms)
    uncertainty_ms = float(imp.fc_alignment["fc_alignment_uncertainty_ms"])
    assert error_ms < 1.0 and error_ms < 3 * uncertainty_ms
    assert 0 < uncertainty_ms < 2.0
    if abs(true_ms) > 1000:
        return  # past what the position method searches (a minute's log: +/- 11 s)
    # The positions carry the EKF's lag into the offset: the failure this replaces.
    by_position = build(
        ImportSettings(bin=str(bin_path), mcs=str(mcs_path), output=unwritten, fc_align="position")
    )
    assert by_position.offsets_ms["fc"] - true_ms < -0.8 * ekf_lag_s * 1e3


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> tuple[LabFlightConfig, Path, Path]:
    """The default flight: FC 13 ms ahead of motion capture, EKF 20 ms behind truth."""
    return _lab(tmp_path_factory.mktemp("lab"), "f")


def test_forward_propagation_still_beats_last_ekf_after_the_import(
    tmp_path: Path, lab: tuple[LabFlightConfig, Path, Path]
) -> None:
    """The paper's main result survives an automatic alignment: the same errors as with
    the offset known, and forward propagation ahead of the last EKF estimate."""
    config, bin_path, mcs_path = lab

    def errors(**kw: object) -> dict[str, float]:
        out = tmp_path / f"{len(list(tmp_path.glob('*.mcap')))}.mcap"
        settings = ImportSettings(bin=str(bin_path), mcs=str(mcs_path), output=str(out), **kw)  # type: ignore[arg-type]
        write(build(settings), out, {})
        rec = load(out)
        t0, t1 = rec.states[0].t_ref_ns, rec.states[-1].t_ref_ns
        truth, _ = truth_series(rec)
        rows = predictions(rec, (t0 + 3 * 10**9, t1 - 3 * 10**9), 0.013)
        return {m: error_metrics(r, truth)[0]["pos_err_avg_cm"] for m, r in rows.items()}

    known = errors(fc_offset_s=config.true_fc_offset_s)
    auto = errors()
    by_position = errors(fc_align="position")
    for method in ("forward", "last_ekf"):
        assert auto[method] == pytest.approx(known[method], rel=0.02)
    assert auto["last_ekf"] / auto["forward"] > 1.08  # 1.13 with the offset known
    # The old alignment made the two read alike: the result vanished.
    assert by_position["last_ekf"] / by_position["forward"] < 1.03


def test_eval_warns_when_the_table_rests_on_an_automatic_alignment(
    tmp_path: Path, lab: tuple[LabFlightConfig, Path, Path]
) -> None:
    _, bin_path, mcs_path = lab
    for name, kw in (("auto", {}), ("given", {"fc_offset_s": -0.013})):
        out = tmp_path / f"{name}.mcap"
        settings = ImportSettings(bin=str(bin_path), mcs=str(mcs_path), output=str(out), **kw)  # type: ignore[arg-type]
        write(build(settings), out, {})
    auto, _ = evaluate_flight(tmp_path / "auto.mcap", "trim", 3.0, 3.0, 0.013)
    given, _ = evaluate_flight(tmp_path / "given.mcap", "trim", 3.0, 3.0, 0.013)
    warning = alignment_warning(auto)
    assert warning is not None and "angular rates" in warning and "+/-" in warning
    assert alignment_warning(given) is None


def test_body_rates_of_a_constant_rotation() -> None:
    """A body spinning at a known rate about a tilted axis: the differentiated attitude
    gives that rate in the body frame (derived by hand: a yaw rate seen from a body
    rolled by phi is (0, sin phi, cos phi) * rate)."""
    rate, phi = 0.7, 0.3
    t_ns = np.arange(0, 2_000_000_000, 10_000_000, dtype=np.int64)
    yaw = rate * t_ns / 1e9
    att = np.column_stack([np.full_like(yaw, phi), np.zeros_like(yaw), yaw])
    _, w = body_rates_from_attitude(t_ns, att)
    np.testing.assert_allclose(
        w, np.tile([0, np.sin(phi) * rate, np.cos(phi) * rate], (len(w), 1)), atol=1e-4
    )


def test_unrelated_rates_are_refused(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    t = np.arange(0, 20_000_000_000, 10_000_000, dtype=np.int64)
    al = rate_offset(
        t,
        rng.standard_normal((len(t), 3)),
        t,
        np.cumsum(rng.standard_normal((len(t), 3)) * 1e-3, axis=0),
    )
    assert al.peak < 0.5  # what build refuses as "a different flight?"


def test_a_fast_motion_capture_is_aligned_as_well(tmp_path: Path) -> None:
    """At 250 Hz the rates of a 5 ms grid aliased and moved the peak by 2.8 ms: both are
    now means over the same 1 ms bins."""
    config, bin_path, mcs_path = _lab(tmp_path, "f", mcs_rate_hz=250.0)
    imp = build(
        ImportSettings(bin=str(bin_path), mcs=str(mcs_path), output=str(tmp_path / "f.mcap"))
    )
    assert abs(imp.offsets_ms["fc"] - config.true_fc_offset_s * 1e3) < 1.0


def test_an_assumed_gyro_filter_and_a_drifting_clock_are_warned_about(
    tmp_path: Path, lab: tuple[LabFlightConfig, Path, Path]
) -> None:
    from liveris.lab.lab_files import FORMATS

    _, bin_path, mcs_path = lab
    data = bytearray(bin_path.read_bytes())
    parm = data.find(b"\xa3\x95" + bytes([FORMATS["PARM"][0]]))  # the one PARM record
    del data[parm : parm + 3 + 8 + 16 + 4]
    no_parm = tmp_path / "no-parm.bin"
    no_parm.write_bytes(bytes(data))
    unwritten = str(tmp_path / "f.mcap")
    imp = build(ImportSettings(bin=str(no_parm), mcs=str(mcs_path), output=unwritten))
    assert any("no INS_GYRO_FILTER in the log" in w for w in imp.warnings)
    assert imp.fc_alignment["gyro_filter_hz"] == "20"
    # The motion capture's clock 1000 ppm fast: 31 ms over the flight
    head, *rows = mcs_path.read_text().splitlines()
    t0 = float(rows[0].split(",", 1)[0])
    fast = [
        f"{t0 + (float(r.split(',', 1)[0]) - t0) * 1.001:.6f},{r.split(',', 1)[1]}" for r in rows
    ]
    drifting = tmp_path / "drifting.csv"
    drifting.write_text("\n".join([head, *fast]) + "\n")
    imp = build(ImportSettings(bin=str(bin_path), mcs=str(drifting), output=unwritten))
    assert any("drift apart by" in w for w in imp.warnings)
    assert float(imp.fc_alignment["fc_clock_drift_ppm"]) == pytest.approx(1000, rel=0.2)
