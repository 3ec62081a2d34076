"""One flight's results: what ``liveris eval`` computes of a recording (the object
results.json holds a flight), and the series its figures draw; report.py writes them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from liveris.analysis.alignment import ekf_lag, sync_offset
from liveris.analysis.evaluate import (
    Gap,
    Recording,
    error_metrics,
    excluded_gaps,
    hover_window,
    load,
    predictions,
    s21_summary,
    stream_gaps,
    trimmed_window,
    truth_series,
)
from liveris.analysis.provenance import fc_alignment_of, predictor_config_of, ris_settings_of
from liveris.analysis.tracking import recording_tracking
from liveris.kernel.mcap_io import RecordingError
from services.predictor.core import PredictorConfig


def choose_window(
    rec: Recording, mode: str, skip_start_s: float, skip_end_s: float
) -> tuple[int, int]:
    if mode == "auto":
        w = hover_window(rec)
        if w is not None:
            return w
    if not rec.states:
        raise RecordingError("the recording holds no uav/state")
    w = trimmed_window(rec, skip_start_s, skip_end_s)
    if w[1] <= w[0]:
        span = (rec.states[-1].t_ref_ns - rec.states[0].t_ref_ns) / 1e9
        raise RecordingError(
            f"the recording ({span:.1f} s) is shorter than --skip-start-s + "
            f"--skip-end-s ({skip_start_s + skip_end_s:.1f} s)"
        )
    return w


def evaluate_flight(
    path: Path, window_mode: str, skip_start_s: float, skip_end_s: float, t_pred_s: float
) -> tuple[dict[str, Any], dict[str, Any]]:
    rec = load(path, progress=True)
    try:
        window = choose_window(rec, window_mode, skip_start_s, skip_end_s)
    except RecordingError as exc:  # say too what was skipped: it may be why nothing is left
        raise RecordingError(f"{path}: {exc}{_what_was_skipped(rec)}") from None
    config, _ = predictor_config_of(rec.provenance, t_pred_s)  # its note: settings_note
    truth, reference = truth_series(rec, config)
    pred: dict[str, Any] = {}
    gaps = stream_gaps(rec)
    exclude = excluded_gaps(rec)
    t0 = time_zero_ns(rec, window)
    series: dict[str, Any] = {
        "truth": truth,
        "window": window,
        "rec": rec,
        "t0_ns": t0,
        "reference": reference,
    }
    for method, rows in predictions(rec, window, t_pred_s, config).items():
        metrics, s = error_metrics(rows, truth, exclude) if truth else ({}, {})
        if metrics:
            pred[method] = metrics
            series[method] = s
    sync = sync_offset(rec)
    result = {
        "file": str(path),
        "reference": reference,
        "window_s": [(window[0] - t0) / 1e9, (window[1] - t0) / 1e9],
        "prediction": pred,
        "s21": s21_summary(rec, window) if rec.vna else None,
        "sync_offset_ms": sync["offset_ms"] if sync else None,
        "sync": sync,
        "ekf_lag_ms": lag["lag_ms"] if (lag := ekf_lag(rec)) else None,
        "topics": rec.counts,
        "skipped": dict(rec.skipped),
        "damage": None if rec.salvage is None or rec.salvage.intact else rec.salvage.describe(),
        "fc_alignment": fc_alignment_of(rec.provenance),
        "settings_note": "; ".join(rec.provenance.notes()) or None,
        "tracking": _tracking_result(rec, window, t_pred_s, series, config),
        "gaps": gaps_summary(gaps, rec.states[0].t_ref_ns if rec.states else 0),
    }
    return result, series


def _tracking_result(
    rec: Recording,
    window: tuple[int, int],
    t_pred_s: float,
    series: dict[str, Any],
    config: PredictorConfig,
) -> dict[str, Any] | None:
    """The tracking loss (docs/tracking.md) per method and flight phase; the series
    for the figures go into ``series``."""
    ris, note = ris_settings_of(rec.provenance)
    # The whole flight, not only the window of the paper's tables: the loss is reported
    # per phase (ground, climb, hover, each leg of a trajectory).
    span = (rec.states[0].t_ref_ns, rec.states[-1].t_ref_ns) if rec.states else window
    tracking = recording_tracking(rec, ris, t_pred_s, span, config)
    if tracking is None:
        return None
    series["tracking"] = tracking
    return {
        "at": tracking["at"],
        "t_pred_s": t_pred_s,
        "scenario": ris.scenario,
        "solver": ris.solver,
        "note": "; ".join(filter(None, [note, *tracking["notes"]])) or None,
        "methods": tracking["summary"],
    }


def gaps_summary(gaps: dict[str, list[Gap]], t0_ns: int) -> dict[str, dict[str, Any]]:
    """Per topic: how many gaps, their total and longest, the longest few as
    [start, end] in seconds from the first state (the report's time axis)."""
    out = {}
    for topic, spans in gaps.items():
        lengths = [(b - a) / 1e9 for a, b in spans]
        longest = sorted(spans, key=lambda g: g[0] - g[1])[:GAPS_LISTED]
        out[topic] = {
            "count": len(spans),
            "total_s": round(sum(lengths), 3),
            "longest_s": round(max(lengths), 3),
            "spans_s": [
                [round((a - t0_ns) / 1e9, 3), round((b - t0_ns) / 1e9, 3)] for a, b in longest
            ],
        }
    return out


GAPS_LISTED = 5


def _what_was_skipped(rec: Recording) -> str:
    parts = []
    if rec.skipped:
        parts.append("skipped as malformed: " + skipped_text(rec.skipped))
    if rec.salvage is not None and not rec.salvage.intact:
        parts.append(f"the file: {rec.salvage.describe()}")
    return f" ({'; '.join(parts)})" if parts else ""


def skipped_text(skipped: dict[str, int]) -> str:
    return ", ".join(f"{topic} {n}" for topic, n in sorted(skipped.items()))


def time_zero_ns(rec: Recording, window: tuple[int, int]) -> int:
    """The zero of every time in the report and on every figure's time axis: the
    recording's first uav/state (the window's start when there is none)."""
    return rec.states[0].t_ref_ns if rec.states else window[0]
