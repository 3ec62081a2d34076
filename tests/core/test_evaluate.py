"""Post-flight evaluation on small synthetic recordings with hand-computed answers."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from liveris.analysis.evaluate import (
    Recording,
    label_vna,
    load,
    prediction_errors,
    predictions,
    s21_summary,
)
from liveris.apps.cli import main
from schemas import McsPose, RisApplied, RisLatched, UavState, VnaS21
from tests.support.recordings import tiny_flight

MS = 1_000_000
G = 9.80665
H = "A" * 30


def applied(t_ms: int, hex_: str, kind: str, mode: str) -> RisApplied:
    return RisApplied(
        seq=t_ms,
        hex=hex_,
        t_sent_ns=(t_ms - 4) * MS,
        t_applied_ns=t_ms * MS,
        rtt_ns=4 * MS,
        source="config",
        kind=kind,
        mode=mode,
    )


def test_a_pattern_is_labelled_by_the_applied_record_of_its_own_latch() -> None:
    # The same hex is first the static pattern, later the active optimum.
    rec = Recording([], [], [], [], [], [], [], [], {})
    rec.latched = [
        RisLatched(t_ns=100 * MS, hex=H),
        RisLatched(t_ns=200 * MS, hex="0" * 30),
        RisLatched(t_ns=300 * MS, hex=H),
    ]
    rec.applied = [
        applied(101, H, "static", "static"),
        applied(201, "0" * 30, "off", "off"),
        applied(301, H, "optimal", "active"),
    ]
    rec.vna = [VnaS21(t_ns=t * MS, s21_db=-60.0) for t in (50, 150, 250, 350)]
    labels = [(kind, mode) for _, kind, mode in label_vna(rec)]
    assert labels == [("off", None), ("static", "static"), ("off", "off"), ("optimal", "active")]


def test_an_optimum_of_all_zeros_is_labelled_by_what_the_driver_applied() -> None:
    """Scenario (i): where the optimum itself is all zeros, its samples are the active
    average's, not the off-state's; a pattern with no applied record stays off."""
    rec = Recording([], [], [], [], [], [], [], [], {})
    zeros = "0" * 30
    rec.latched = [RisLatched(t_ns=100 * MS, hex=zeros), RisLatched(t_ns=200 * MS, hex=zeros)]
    rec.applied = [applied(101, zeros, "optimal", "active")]  # the second has none
    rec.vna = [VnaS21(t_ns=t * MS, s21_db=-60.0) for t in (150, 250)]
    labels = [(kind, mode) for _, kind, mode in label_vna(rec)]
    assert labels == [("optimal", "active"), ("off", None)]


def test_s21_gain_pairs_optimal_with_the_next_off_sample() -> None:
    rec = Recording([], [], [], [], [], [], [], [], {})
    # Alternation at 50 Hz: optimal at 100, 140, 180 ms; off at 120, 160, 200 ms (from
    # 100 ms: each command went out 4 ms before its #OK, and times are never negative).
    for k in range(6):
        t = 100 + k * 20
        hex_ = H if k % 2 == 0 else "0" * 30
        rec.latched.append(RisLatched(t_ns=t * MS, hex=hex_))
        rec.applied.append(applied(t + 1, hex_, "optimal" if k % 2 == 0 else "off", "alternate"))
        rec.vna.append(VnaS21(t_ns=(t + 5) * MS, s21_db=(-60.0 - k) if k % 2 == 0 else -75.0))
    s = s21_summary(rec, (0, 10**9))
    # gains: -60 - -75 = 15, -62 - -75 = 13, -64 - -75 = 11
    assert s["n_gain_pairs"] == 3
    assert s["gain_avg_db"] == pytest.approx(13.0) and s["gain_max_db"] == pytest.approx(15.0)
    assert s["off_avg_db"] == pytest.approx(-75.0)


def test_prediction_errors_against_hand_values() -> None:
    # Level, still, 1 cm east of the truth in NED (y): 1 cm error, whatever the method.
    def state(k: int) -> UavState:
        return UavState(
            seq=k,
            t_rx_ns=k * 20 * MS,
            position_ned_m=(0.0, 0.01, -2.265),
            velocity_ned_m_s=(0.0, 0.0, 0.0),
            attitude_ned_rad=(0.0, 0.0, 0.1),
            accel_body_m_s2=(0.0, 0.0, -G),
            gyro_body_rad_s=(0.0, 0.0, 0.0),
        )

    rec = Recording([state(k) for k in range(50)], [], [], [], [], [], [], [], {})
    # Truth: RIS at NWU (0, 0, 2), yaw 0.1 + 0.002 rad; captured every 10 ms.
    rec.mcs = [
        McsPose(
            t_ns=k * 10 * MS, position_nwu_m=(0.0, 0.0, 2.0), attitude_nwu_rad=(0.0, 0.0, -0.102)
        )
        for k in range(120)
    ]
    out = prediction_errors(rec, (0, 10**10))
    for method in ("forward", "last_ekf"):
        assert out[method]["pos_err_avg_cm"] == pytest.approx(1.0, abs=1e-9)
        assert out[method]["yaw_err_avg_rad"] == pytest.approx(0.002, abs=1e-9)
        assert out[method]["roll_err_max_rad"] == pytest.approx(0.0, abs=1e-12)
    assert math.isclose(out["forward"]["n"], 50)


def _alternating_flight(rng, offset_ns: int):
    """Pattern log (truth clock) and a VNA series on a clock offset_ns behind it."""
    import numpy as np

    period = 20 * MS
    t = np.arange(0, 30_000 * MS, period, dtype=np.int64)
    phase = (t // (6_000 * MS)) % 2  # alternate, active, alternate, active, alternate
    optimal = np.where(phase == 0, (t // period) % 2 == 0, True)
    s21 = np.where(optimal, -58.0, -72.0) + rng.normal(0, 1.5, t.size)
    return t, optimal.astype(float), t - offset_ns + 3 * MS, s21


@pytest.mark.parametrize("offset_ms", [0, 260, -740, 1_180])
def test_sync_recovers_an_injected_offset_within_one_sample(offset_ms: int) -> None:
    import numpy as np

    from liveris.analysis.sync import find_offset

    rng = np.random.default_rng(offset_ms & 0xFFFF)
    t_ref, x, t_sig, y = _alternating_flight(rng, offset_ms * MS)
    found = find_offset(t_ref, x, t_sig, y, max_lag_s=2.0)
    assert abs(found.offset_ns - offset_ms * MS) <= found.step_ns  # within one 20 ms sample
    assert found.peak > 0.8


def test_sync_refuses_what_cannot_be_correlated() -> None:
    from liveris.analysis.sync import find_offset

    with pytest.raises(ValueError, match="too few"):
        find_offset([0, 1], [0, 1], [0, 1], [0, 1])


@pytest.mark.parametrize("span_s", [None, 4.0])
def test_ekf_lag_is_found_from_motion_capture(
    span_s: float | None, monkeypatch: pytest.MonkeyPatch
) -> None:
    """span_s: only the middle of the flight is correlated (30 min by default, 4 s
    here): past an hour at 1 ms steps the correlation refused, and the figure was gone."""
    from liveris.analysis import alignment
    from liveris.analysis.alignment import ekf_lag

    if span_s is not None:
        monkeypatch.setattr(alignment, "EKF_LAG_SPAN_NS", round(span_s * 1e9))

    lag_ns = 30 * MS

    def x(t_ns: float) -> float:  # the truth's north position: two sways
        t = t_ns / 1e9
        return 1.2 + 0.03 * math.sin(2 * math.pi * 0.7 * t) + 0.02 * math.sin(2 * math.pi * 1.9 * t)

    rec = Recording([], [], [], [], [], [], [], [], {})
    rec.mcs = [
        McsPose(
            t_ns=k * 10 * MS,
            position_nwu_m=(x(k * 10 * MS), 0.0, 2.0),
            attitude_nwu_rad=(0.0, 0.0, 0.0),
        )
        for k in range(1000)
    ]
    # the EKF reports at 50 Hz what was true 30 ms earlier (RIS = body + 0.265 m down)
    rec.states = [
        UavState(
            seq=k,
            t_rx_ns=k * 20 * MS,
            position_ned_m=(x(k * 20 * MS - lag_ns), 0.0, -2.265),
            velocity_ned_m_s=(0, 0, 0),
            attitude_ned_rad=(0, 0, 0),
            accel_body_m_s2=(0, 0, -G),
            gyro_body_rad_s=(0, 0, 0),
        )
        for k in range(2, 490)
    ]
    found = ekf_lag(rec)
    assert found is not None and found["lag_ms"] == pytest.approx(30, abs=1.0)


def _state_json(**patch: object) -> bytes:
    obj = UavState(
        seq=0,
        t_rx_ns=0,
        position_ned_m=(0.01, 0.0, -2.265),
        velocity_ned_m_s=(0.0, 0.0, 0.0),
        attitude_ned_rad=(0.0, 0.0, 0.0),
        accel_body_m_s2=(0.0, 0.0, -G),
        gyro_body_rad_s=(0.0, 0.0, 0.0),
    ).to_dict()
    obj.update(patch)
    return json.dumps(obj).encode()


# One bad sample of each kind seen, per topic, before a good flight.
BAD = [
    ("uav/state", b"not json"),
    ("uav/state", b"[" * 100_000 + b"]" * 100_000),
    ("uav/state", _state_json(t_sample_ns=10**30)),  # overflowed numpy's int64
    ("uav/state", _state_json(t_sample_ns=1e30)),
    ("uav/state", b"\xff\xfe"),
    ("mcs/pose", b'{"t_ns": 5}'),
    ("sim/phase", b'{"t_ns": 5}'),  # no phase
    ("sim/phase", b'{"phase": "hover"}'),  # no time
    ("sim/phase", b"{" * 100_000),
    ("sim/phase", b'{"t_ns": 5, "phase": "hover", "boot_ns": -1}'),
    ("ris/mode", b"warp speed"),
    ("ris/mode", b'{"mode": 3}'),
]
SKIPPED = {"uav/state": 5, "mcs/pose": 1, "sim/phase": 4, "ris/mode": 2}


def test_bad_samples_are_skipped_and_counted_per_topic(tmp_path: Path) -> None:
    rec = load(tiny_flight(tmp_path / "f.mcap", extra=[*BAD, ("ris/mode", b" alternate\n")]))
    assert rec.skipped == SKIPPED
    assert len(rec.states) == 150 and len(rec.mcs) == 300  # the flight's own, all of them
    assert rec.modes == [(0, "alternate")] and rec.phases == []
    assert "not valid JSON" in rec.skip_reasons["uav/state"]


def test_eval_reports_skipped_samples_and_evaluates_the_rest(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    mcap = tiny_flight(tmp_path / "f.mcap", extra=BAD)
    argv = ["eval", str(mcap), "--window", "trim", "--skip-start-s", "0.5", "--skip-end-s", "0.5"]
    assert main([*argv, "--json", "--out", str(tmp_path / "r")]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["skipped"] == SKIPPED
    # the flight is a still hover 1 cm off the truth
    assert doc["prediction"]["last_ekf"]["pos_err_avg_cm"] == pytest.approx(1.0, abs=1e-6)
    report = (tmp_path / "r" / "report.md").read_text()
    assert "Skipped malformed samples: mcs/pose 1, ris/mode 2, sim/phase 4, uav/state 5." in report
    assert main(argv) == 0
    assert "skipped malformed samples: mcs/pose 1, ris/mode 2" in capsys.readouterr().out


def test_a_state_whose_prediction_is_no_time_is_skipped_and_counted() -> None:
    """A state stamped at the last time a message may carry (2**62 ns) has a target
    13 ms later, past it: the whole eval stopped on it (and the live predictor logged a
    handler failure instead of counting it)."""

    def state(k: int, t_ns: int) -> UavState:
        return UavState(
            seq=k,
            t_rx_ns=t_ns,
            position_ned_m=(0.0, 0.01, -2.265),
            velocity_ned_m_s=(0.0, 0.0, 0.0),
            attitude_ned_rad=(0.0, 0.0, 0.1),
            accel_body_m_s2=(0.0, 0.0, -G),
            gyro_body_rad_s=(0.0, 0.0, 0.0),
        )

    states = [state(k, k * 20 * MS) for k in range(50)] + [state(50, 2**62)]
    rec = Recording(states, [], [], [], [], [], [], [], {})
    rows = predictions(rec, (0, 2**62))
    assert len(rows["forward"]) == len(rows["last_ekf"]) == 50
    assert rec.skipped == {"uav/state": 1}


def test_a_sample_stamped_far_from_the_flight_is_skipped_not_the_flight(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """One schema-valid state at 2**62 ns made the flight -4.6e9 s long (eval refused
    it) or, as the last state, asked the correlation for a 33.6 TiB grid (a numpy
    traceback). It is skipped and counted; the flight evaluates as without it."""
    from tests.support.recordings import STATE

    far = UavState.decode(json.dumps(dict(STATE, t_rx_ns=2**62)).encode()).encode()
    mcap = tiny_flight(tmp_path / "f.mcap", extra=[("uav/state", far)])
    rec = load(mcap)
    assert rec.skipped == {"uav/state": 1} and len(rec.states) == 150
    argv = ["eval", str(mcap), "--window", "trim", "--skip-start-s", "0.5", "--skip-end-s", "0.5"]
    assert main([*argv, "--json", "--no-figures"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["prediction"]["last_ekf"]["pos_err_avg_cm"] == pytest.approx(1.0, abs=1e-6)


def test_a_correlation_over_too_long_a_span_is_refused_not_allocated() -> None:
    from liveris.analysis.sync import MAX_GRID_POINTS, find_offset

    t = [0, 20_000_000, 40_000_000, 60_000_000, 2**62]
    with pytest.raises(ValueError, match="spans"):
        find_offset(t, [0.0, 1.0, 0.0, 1.0, 0.0], t, [0.0, 1.0, 0.0, 1.0, 0.0], step_ns=20_000_000)
    assert MAX_GRID_POINTS * 20_000_000 >= 22 * 3600 * 10**9  # 22 h at 50 Hz fit


def test_a_topic_in_two_stretches_hours_apart_is_kept() -> None:
    """A boot latch 13 h before the flight was dropped by a 12 h bound."""
    from liveris.analysis.evaluate import _drop_far_times

    rec = Recording([], [], [], [], [], [], [], [], {})
    hour = 3600 * 10**9
    rec.latched = [RisLatched(t_ns=10**12 + k * MS, hex="0" * 30) for k in range(10)] + [
        RisLatched(t_ns=10**12 + 13 * hour + k * 20 * MS, hex="F" * 30) for k in range(30)
    ]
    rec.latched.append(RisLatched(t_ns=2**62, hex="F" * 30))  # and one no flight has
    _drop_far_times(rec)
    assert len(rec.latched) == 40 and rec.skipped == {"ris/latched": 1}


def _flight_with_a_gap(
    lag_ns: int,
    state_gap_s: tuple[float, float] | None = None,
    mcs_gap_s: tuple[float, float] | None = None,
    backlog_s: float = 0.0,
) -> Recording:
    """A slow sway over 40 s (the truth's north position, 0.8 m amplitude) seen by
    motion capture at 100 Hz and by an EKF at 50 Hz that trails it by lag_ns. Inside
    state_gap_s the flight controller's link is down; for backlog_s after it the
    states are the backlog of the link, 1.8 s old and stamped on arrival (as seen under
    CPU starvation). Inside mcs_gap_s the motion capture lost the body."""

    def x(t_ns: float) -> float:
        t = t_ns / 1e9
        return 1.2 + 0.8 * math.sin(2 * math.pi * t / 40) + 0.02 * math.sin(2 * math.pi * 1.3 * t)

    def v(t_ns: float) -> float:
        t = t_ns / 1e9
        w1, w2 = 2 * math.pi / 40, 2 * math.pi * 1.3
        return 0.8 * w1 * math.cos(w1 * t) + 0.02 * w2 * math.cos(w2 * t)

    def out(t: int, gap: tuple[float, float] | None) -> bool:
        return gap is not None and gap[0] * 1e9 < t < gap[1] * 1e9

    def age(t: int) -> int:
        late = state_gap_s is not None and 0 <= t - state_gap_s[1] * 1e9 < backlog_s * 1e9
        return lag_ns + (1_800 * MS if late else 0)

    rec = Recording([], [], [], [], [], [], [], [], {})
    rec.mcs = [
        McsPose(t_ns=t, position_nwu_m=(x(t), 0.0, 2.0), attitude_nwu_rad=(0.0, 0.0, 0.0))
        for t in range(0, 40 * 10**9, 10 * MS)
        if not out(t, mcs_gap_s)
    ]
    rec.states = [
        UavState(
            seq=k,
            t_rx_ns=t,
            position_ned_m=(x(t - age(t)), 0.0, -2.265),
            velocity_ned_m_s=(v(t - age(t)), 0, 0),
            attitude_ned_rad=(0, 0, 0),
            accel_body_m_s2=(0, 0, -G),
            gyro_body_rad_s=(0, 0, 0),
        )
        for k, t in enumerate(range(20 * MS, 40 * 10**9, 20 * MS))
        if not out(t, state_gap_s)
    ]
    return rec


def _errors(rec: Recording, exclude: bool) -> dict[str, dict[str, float]]:
    from liveris.analysis.evaluate import error_metrics, excluded_gaps, truth_series

    window = (rec.states[0].t_ref_ns, rec.states[-1].t_ref_ns)
    truth, _ = truth_series(rec)
    rows = predictions(rec, window, 0.013)
    gaps = excluded_gaps(rec) if exclude else []
    return {m: error_metrics(r, truth, gaps)[0] for m, r in rows.items()}


def test_a_link_that_dropped_is_found_and_left_out_with_its_backlog() -> None:
    from liveris.analysis.alignment import ekf_lag
    from liveris.analysis.evaluate import stream_gaps

    rec = _flight_with_a_gap(30 * MS, state_gap_s=(9.0, 19.8), backlog_s=0.5)
    # the samples at 9.0 s and 19.8 s, and none between, by construction
    assert stream_gaps(rec) == {"uav/state": [(9_000 * MS, 19_800 * MS)]}
    kept, naive = _errors(rec, exclude=True), _errors(rec, exclude=False)
    for method in ("forward", "last_ekf"):
        # the EKF trails by 30 ms at most 0.29 m/s: under 1.3 cm (+ 13 ms ahead)
        assert kept[method]["pos_err_max_cm"] < 1.5
        # the last state before the gap, and the 50 of LINK_SETTLE_S after it
        assert kept[method]["n_in_gaps"] == 51
        # what eval reported before: 1.8 s old positions at up to 0.13 m/s
        assert naive[method]["pos_err_max_cm"] > 15
    lag = ekf_lag(rec)
    assert lag is not None and lag["lag_ms"] == pytest.approx(30, abs=1.0)


def test_a_motion_capture_that_lost_the_body_is_left_out() -> None:
    rec = _flight_with_a_gap(30 * MS, mcs_gap_s=(9.0, 19.8))
    kept, naive = _errors(rec, exclude=True), _errors(rec, exclude=False)
    for method in ("forward", "last_ekf"):
        assert kept[method]["pos_err_max_cm"] < 1.5
        # the states at 9.00, 9.02, ... 19.78 s: their targets (13 ms on) are in the gap
        assert kept[method]["n_in_gaps"] == 540
        # the truth interpolated over 10.8 s of a 0.8 m sway: tens of centimetres
        assert naive[method]["pos_err_max_cm"] > 20


def test_eval_says_which_streams_had_gaps(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from liveris.kernel.mcap_io import FlightWriter

    rec = _flight_with_a_gap(30 * MS, state_gap_s=(9.0, 19.8), backlog_s=0.5)
    path = tmp_path / "gap.mcap"
    with open(path, "wb") as f:
        w = FlightWriter(f)
        items = [(m.t_ns, "mcs/pose", m) for m in rec.mcs] + [
            (s.t_rx_ns, "uav/state", s) for s in rec.states
        ]
        for t, topic, m in sorted(items, key=lambda x: x[0]):
            w.add(topic, m.encode(), t)
        w.finish()
    assert main(["eval", str(path), "--json", "--window", "trim"]) == 0
    out, err = capsys.readouterr()
    doc = json.loads(out)
    assert doc["gaps"]["uav/state"]["count"] == 1
    assert doc["gaps"]["uav/state"]["longest_s"] == pytest.approx(10.8, abs=0.001)
    assert doc["prediction"]["forward"]["pos_err_max_cm"] < 1.5
    assert "uav/state: 1 gap(s), 10.8 s in all" in err and "left out" in err


def test_eval_predicts_with_the_flights_own_lever_arm_and_refusals(tmp_path: Path) -> None:
    """A flight with a 1 m lever arm (the predictor's settings record says so), still and
    exact: with the defaults (0.265 m) eval read 73 cm of error; and a state whose
    position part is 1.8 s old is refused as the predictor refuses it in flight."""
    from liveris.analysis.results import evaluate_flight
    from liveris.kernel.mcap_io import FlightWriter

    lever_m = 1.0
    body_ned = (1.2, 0.0, -2.0 - lever_m)
    path = tmp_path / "lever.mcap"
    with open(path, "wb") as f:
        w = FlightWriter(f)
        w.add_metadata(
            "liveris.settings.predictor",
            {"settings.lever_arm_frd_m": json.dumps([0.0, 0.0, lever_m])},
        )
        for k in range(200):
            t = k * 10 * MS
            pose = McsPose(t_ns=t, position_nwu_m=(1.2, 0.0, 2.0), attitude_nwu_rad=(0.0, 0.0, 0.0))
            w.add("mcs/pose", pose.encode(), t)
            if k % 2 == 0:
                stale = k == 100  # its position part 1.8 s older than its attitude
                st = UavState(
                    seq=k,
                    t_rx_ns=t,
                    position_ned_m=body_ned,
                    velocity_ned_m_s=(0, 0, 0),
                    attitude_ned_rad=(0, 0, 0),
                    accel_body_m_s2=(0, 0, -G),
                    gyro_body_rad_s=(0, 0, 0),
                    t_fc_position_ns=10**10 + t - (1800 * MS if stale else 0),
                    t_fc_attitude_ns=10**10 + t,
                    t_fc_imu_ns=10**10 + t,
                    t_sample_ns=t,
                )
                w.add("uav/state", st.encode(), t)
        w.finish()
    result, _ = evaluate_flight(path, "trim", 0.0, 0.0, 0.013)
    for method in ("forward", "last_ekf"):
        assert result["prediction"][method]["pos_err_max_cm"] < 1e-6
    assert result["skipped"] == {"uav/state": 1}
