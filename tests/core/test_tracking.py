"""Tracking loss (liveris/analysis/tracking.py) against brute force: a small RIS whose
every pattern can be tried, so that the optimum is known without the solvers."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from liveris.analysis.evaluate import Recording
from liveris.analysis.tracking import Board, Truth, loss_db, recording_tracking, summarize
from liveris.kernel.ris import ChannelModel, RisGeometry, RisSettings
from schemas import McsPose, RisApplied, RisLatched, UavState, bits_to_hex
from tests.support.recordings import MS, G

SMALL = RisGeometry(rows=2, cols=4)  # 8 elements: 256 patterns to try


def brute_force(h: np.ndarray, amplitude_180: float) -> tuple[float, dict[tuple, float]]:
    """|h_eff| (eq. 1, theta = 1 or -A) of every pattern, and the best."""
    values = {}
    for bits in itertools.product((False, True), repeat=len(h)):
        theta = np.where(bits, -amplitude_180, 1.0)
        values[bits] = abs(complex((h * theta).sum()))
    return max(values.values()), values


def test_the_loss_of_every_pattern_is_the_brute_force_optimum_less_its_own() -> None:
    ris = RisSettings(geometry=SMALL)
    channel = ChannelModel(SMALL, ris.link())
    amp = SMALL.amplitude_180
    rng = np.random.default_rng(3)
    target = np.array(ris.preset.ris_target_nwu_m)
    n = 6
    pos = target + rng.normal(0, 0.05, (n, 3))
    att = rng.normal(0, 0.05, (n, 3))
    truth = Truth(np.arange(n, dtype=np.int64) * 10 * MS, pos, att)
    patterns = rng.integers(0, 2, (n, SMALL.n_elements)).astype(bool)
    board = Board(truth.t_ns.copy(), patterns)  # a new pattern at each instant
    losses, opt_db = loss_db(channel, amp, truth, {"b": board})
    for j in range(n):
        h = channel.cascaded(tuple(pos[j]), tuple(att[j]))
        best, values = brute_force(h, amp)
        assert opt_db[j] == pytest.approx(20 * math.log10(best), abs=1e-9)
        expected = 20 * math.log10(best) - 20 * math.log10(values[tuple(patterns[j])])
        assert losses["b"][j] == pytest.approx(expected, abs=1e-9)
        assert losses["b"][j] >= -1e-9  # no pattern beats the optimum


def test_a_pattern_holds_until_the_next_and_nothing_is_judged_before_the_first() -> None:
    board = Board(np.array([10, 20], dtype=np.int64), np.zeros((2, 8), dtype=bool))
    assert board.at(np.array([5, 10, 15, 20, 99])).tolist() == [-1, 0, 0, 1, 1]
    channel = ChannelModel(SMALL, RisSettings().link())
    t = np.array([5, 15], dtype=np.int64)
    truth = Truth(t, np.tile([1.2, 0.0, 2.0], (2, 1)), np.zeros((2, 3)))
    losses, _ = loss_db(channel, SMALL.amplitude_180, truth, {"b": board})
    assert math.isnan(losses["b"][0]) and math.isfinite(losses["b"][1])


def test_the_summary_per_phase_by_hand() -> None:
    t = np.arange(6, dtype=np.int64)
    losses = {"m": np.array([0.0, 1.0, 2.0, 3.0, np.nan, 10.0])}
    out = summarize(t, losses, [(0, 3, "climb"), (3, 6, "hover")])
    assert out["m"]["climb"] == {
        "n": 3,
        "mean_db": 1.0,
        "p95_db": pytest.approx(1.9),
        "max_db": 2.0,
    }
    assert out["m"]["hover"]["n"] == 2 and out["m"]["hover"]["mean_db"] == 6.5
    assert out["m"]["all"]["n"] == 5 and out["m"]["all"]["max_db"] == 10.0


def _hover_recording(offset_m: float) -> tuple[Recording, RisSettings, np.ndarray]:
    """A still hover at the scenario's target; the board holds the optimum for a pose
    offset_m north of the truth (a prediction that far off), latched 5 ms after each
    state; the EKF says the truth exactly."""
    ris = RisSettings(geometry=SMALL)
    target = np.array(ris.preset.ris_target_nwu_m)
    lever = np.array(SMALL.lever_arm_frd_m)  # level: the RIS straight below the body
    body_ned = (target * [1, -1, -1]) - lever
    channel = ChannelModel(SMALL, ris.link())
    h_wrong = channel.cascaded(tuple(target + np.array([offset_m, 0, 0])), (0.0, 0.0, 0.0))
    _, values = brute_force(h_wrong, SMALL.amplitude_180)
    wrong_bits = np.array(max(values, key=values.get))
    rec = Recording([], [], [], [], [], [], [], [], {})
    for k in range(100):
        t = k * 20 * MS
        rec.states.append(
            UavState(
                seq=k,
                t_rx_ns=t,
                position_ned_m=tuple(body_ned),
                velocity_ned_m_s=(0, 0, 0),
                attitude_ned_rad=(0, 0, 0),
                accel_body_m_s2=(0, 0, -G),
                gyro_body_rad_s=(0, 0, 0),
            )
        )
        hex_ = bits_to_hex("".join("1" if b else "0" for b in wrong_bits))
        rec.latched.append(RisLatched(t_ns=t + 5 * MS, hex=hex_))
        rec.applied.append(
            RisApplied(
                seq=k,
                hex=hex_,
                t_sent_ns=t + 4 * MS,
                t_applied_ns=t + 5 * MS,
                rtt_ns=MS,
                source="config",
                kind="optimal",
                mode="active",
                delay_ns=5 * MS,
            )
        )
    rec.mcs = [
        McsPose(t_ns=k * 10 * MS, position_nwu_m=tuple(target), attitude_nwu_rad=(0.0, 0.0, 0.0))
        for k in range(200)
    ]
    rec.phases = [(0, "hover")]
    return rec, ris, wrong_bits


def test_a_recordings_loss_is_what_the_latched_pattern_costs_at_the_truth() -> None:
    rec, ris, wrong_bits = _hover_recording(0.6)
    target = ris.preset.ris_target_nwu_m
    h = ChannelModel(SMALL, ris.link()).cascaded(target, (0.0, 0.0, 0.0))
    best, values = brute_force(h, SMALL.amplitude_180)
    expected = 20 * math.log10(best) - 20 * math.log10(values[tuple(wrong_bits)])
    assert expected > 0.1  # 60 cm off is a loss on this board
    out = recording_tracking(rec, ris, 0.013, (0, 2 * 10**9))
    assert out is not None and out["at"] == "every 5 ms"
    flown = out["summary"]["flown"]["hover"]
    # the instants 0, 5, ... 1985 ms (the truth ends at 1.99 s) but the one before the
    # first latch at 5 ms: the wrong pattern at each
    assert flown["n"] == 397 and flown["mean_db"] == pytest.approx(expected, abs=1e-6)
    # forward and last EKF from a still, exact EKF: the optimum itself, at every instant
    for method in ("forward", "last_ekf"):
        assert out["summary"][method]["hover"]["max_db"] == pytest.approx(0.0, abs=1e-6)
    off = out["summary"]["off"]["hover"]["mean_db"]
    assert off == pytest.approx(20 * math.log10(best) - 20 * math.log10(abs(h.sum())), abs=1e-6)


def test_eval_reports_the_tracking_loss(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from liveris.apps.cli import main
    from liveris.kernel.mcap_io import FlightWriter

    rec, _, _ = _hover_recording(0.6)
    path = tmp_path / "hover.mcap"
    items = [(m.t_ns, "mcs/pose", m) for m in rec.mcs] + [
        (s.t_rx_ns, "uav/state", s) for s in rec.states
    ]
    with open(path, "wb") as f:
        w = FlightWriter(f)
        for t, topic, m in sorted(items, key=lambda x: x[0]):
            w.add(topic, m.encode(), t)
        w.finish()
    args = ["eval", str(path), "--json", "--window", "trim", "--skip-start-s", "0"]
    assert main([*args, "--skip-end-s", "0"]) == 0
    doc = json.loads(capsys.readouterr().out)
    t = doc["tracking"]
    assert set(t["methods"]) == {"forward", "last_ekf", "static", "off"}
    assert t["note"].startswith("no [ris] settings in the recording")
    assert t["methods"]["forward"]["all"]["n"] > 0


@pytest.mark.parametrize(
    ("key", "value", "needle"),
    [
        ("settings.ris.solver", "garbage", "solver: one of paper, exact"),
        ("settings.ris.scenario", "5", "scenario: a name"),
        ("settings.ris.static_yaw_nwu_rad", '"abc"', "static_yaw_nwu_rad: a finite angle"),
        ("settings.ris.geometry.rows", "1.5", "geometry.rows: a whole number"),
        ("settings.ris.geometry.pitch_x_m", "1e300", "geometry.pitch_x_m: a length"),
        ("settings.ris.carrier_hz", "[" * 100_000, "nested too deep"),
    ],
)
def test_settings_a_recording_garbles_fall_back_to_the_defaults_and_say_so(
    key: str, value: str, needle: str
) -> None:
    """A recording's [ris] record with a value no flag could give: eval computes with
    the defaults and notes why, where it crashed at the first solve."""
    from liveris.analysis.provenance import ris_settings_of

    meta = {"liveris.settings.optimizer": {"settings.ris.scenario": "iii", key: value}}
    ris, note = ris_settings_of(meta)
    assert ris == RisSettings() and needle in note


def test_patterns_that_do_not_fit_the_board_are_left_out_and_said_so() -> None:
    rec, ris, _ = _hover_recording(0.6)
    rec.latched = [RisLatched(t_ns=x.t_ns, hex="F" * 5) for x in rec.latched]  # 20 bits
    out = recording_tracking(rec, ris, 0.013, (0, 2 * 10**9))
    assert out is not None and "flown" not in out["summary"]
    assert any("do not fit the [ris] geometry's 8 elements" in n for n in out["notes"])
