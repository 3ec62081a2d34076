"""``liveris eval``: the paper's tables and figures for one or two recordings."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from liveris.analysis.evaluate import (
    METHOD_TITLE,
    Gap,
    Recording,
    error_metrics,
    excluded_gaps,
    hover_window,
    load,
    longest_unbroken,
    predictions,
    s21_summary,
    stream_gaps,
    trimmed_window,
    truth_series,
)
from liveris.analysis.figures import figure_errors, figure_pose, figure_s21
from liveris.analysis.sync import position_offset, switching_offset
from liveris.kernel.mcap_io import RecordingError
from schemas import keys

ROWS = [
    ("roll_err_avg_rad", "Φ_err avg", "rad"),
    ("pitch_err_avg_rad", "Θ_err avg", "rad"),
    ("yaw_err_avg_rad", "Ψ_err avg", "rad"),
    ("roll_err_max_rad", "Φ_err max", "rad"),
    ("pitch_err_max_rad", "Θ_err max", "rad"),
    ("yaw_err_max_rad", "Ψ_err max", "rad"),
    ("pos_err_avg_cm", "p_err avg", "cm"),
    ("pos_err_max_cm", "p_err max", "cm"),
]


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


def sync_offset(rec: Recording) -> dict[str, Any] | None:
    """Offset of the VNA clock against the pattern log, from the optimal/off switching."""
    if len(rec.vna) < 10 or len(rec.latched) < 4:
        return None
    try:
        off = switching_offset(rec.latched, rec.vna, max_lag_s=2.0)
    except ValueError:  # nothing switched, or nothing overlaps: nothing to align on
        return None
    return {"offset_ms": off.offset_ns / 1e6, "peak": off.peak, "resolution_ms": off.step_ns / 1e6}


EKF_LAG_SPAN_NS = 30 * 60 * 10**9
EKF_LAG_MAX_S = 0.2


def ekf_lag(rec: Recording) -> dict[str, float] | None:
    """How far the EKF's RIS position trails the motion capture, by cross-correlating
    the two at 1 ms resolution: the part of t_pred no on-board measurement sees."""
    if len(rec.states) < 50 or len(rec.mcs) < 50:
        return None
    # The middle EKF_LAG_SPAN_NS of the flight: at 1 ms steps the correlation's grid
    # is bounded (find_offset refuses past an hour), and a long recording still has one.
    # the median state time: two flights with a long pause between centre on a flight
    # Only where neither stream has a gap: a 10.8 s one put the lag at the search limit.
    unbroken = longest_unbroken(rec)
    if unbroken is None:
        return None
    inside = [s.t_ref_ns for s in rec.states if unbroken[0] <= s.t_ref_ns <= unbroken[1]]
    if len(inside) < 50:
        return None
    mid = int(np.median(inside))
    lo = max(mid - EKF_LAG_SPAN_NS // 2, unbroken[0])
    hi = min(mid + EKF_LAG_SPAN_NS // 2, unbroken[1])
    states = [s for s in rec.states if lo <= s.t_ref_ns <= hi]
    mcs = [m for m in rec.mcs if lo - 10**9 <= m.t_ns <= hi + 10**9]
    if len(states) < 50 or len(mcs) < 50:
        return None
    try:
        off = position_offset(states, mcs, max_lag_s=EKF_LAG_MAX_S, step_ns=1_000_000, edges=False)
    except ValueError:
        return None
    if abs(off.offset_ns) >= EKF_LAG_MAX_S * 1e9 - 1_000_000:
        return None  # at the search's edge: no peak inside it, nothing measured
    # EKF(t) = truth(t - lag): the EKF's sample at t lines up with the truth at t - lag
    return {"lag_ms": -off.offset_ns / 1e6, "peak": off.peak}


# What ``liveris import`` wrote about the flight controller's clock (importer.py).
AUTOMATIC_ALIGNMENTS = ("angular rates", "positions (absorbs the EKF's lag)")


def fc_alignment(rec: Recording) -> dict[str, str] | None:
    """How the recording's flight-controller clock was put on the motion capture's,
    when an import says so: the prediction errors rest on it."""
    meta = rec.metadata.get("liveris", {})
    found = {k: v for k, v in meta.items() if k.startswith(("fc_alignment", "fc_clock"))}
    if "offset_fc_ms" in meta:
        found["offset_fc_ms"] = meta["offset_fc_ms"]
    return found or None


def alignment_warning(result: dict[str, Any]) -> str | None:
    """One line when a prediction-error table rests on an automatic clock alignment."""
    a = result.get("fc_alignment")
    if not a or not result["prediction"] or a.get("fc_alignment") not in AUTOMATIC_ALIGNMENTS:
        return None
    how = a["fc_alignment"]
    text = (
        f"the prediction errors rest on an automatic alignment of the flight "
        f"controller's clock ({float(a.get('offset_fc_ms', 'nan')):+.3f} ms from {how}"
    )
    if "fc_alignment_uncertainty_ms" in a:
        text += f", +/- {a['fc_alignment_uncertainty_ms']} ms"
    text += ")"
    if how.startswith("positions"):
        text += "; it absorbs the EKF's lag, so Last EKF Est. reads too well"
    return text + "; give --fc-offset-s to liveris import where the offset is known"


def evaluate_flight(
    path: Path, window_mode: str, skip_start_s: float, skip_end_s: float, t_pred_s: float
) -> tuple[dict[str, Any], dict[str, Any]]:
    rec = load(path, progress=True)
    try:
        window = choose_window(rec, window_mode, skip_start_s, skip_end_s)
    except RecordingError as exc:  # say too what was skipped: it may be why nothing is left
        raise RecordingError(f"{path}: {exc}{_what_was_skipped(rec)}") from None
    truth, reference = truth_series(rec)
    pred: dict[str, Any] = {}
    series: dict[str, Any] = {"truth": truth, "window": window, "rec": rec}
    gaps = stream_gaps(rec)
    exclude = excluded_gaps(rec)
    for method, rows in predictions(rec, window, t_pred_s).items():
        metrics, s = error_metrics(rows, truth, exclude) if truth else ({}, {})
        if metrics:
            pred[method] = metrics
            series[method] = s
    sync = sync_offset(rec)
    result = {
        "file": str(path),
        "reference": reference,
        "window_s": [
            (window[0] - rec.states[0].t_ref_ns) / 1e9 if rec.states else 0.0,
            (window[1] - rec.states[0].t_ref_ns) / 1e9 if rec.states else 0.0,
        ],
        "prediction": pred,
        "s21": s21_summary(rec, window) if rec.vna else None,
        "sync_offset_ms": sync["offset_ms"] if sync else None,
        "sync": sync,
        "ekf_lag_ms": lag["lag_ms"] if (lag := ekf_lag(rec)) else None,
        "topics": rec.counts,
        "skipped": dict(rec.skipped),
        "damage": None if rec.salvage is None or rec.salvage.intact else rec.salvage.describe(),
        "fc_alignment": fc_alignment(rec),
        "gaps": gaps_summary(gaps, rec.states[0].t_ref_ns if rec.states else 0),
    }
    return result, series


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


def gap_lines(result: dict[str, Any]) -> list[str]:
    """One line per interrupted stream, for the text output, report.md and stderr."""
    lines = []
    for topic, g in result.get("gaps", {}).items():
        spans = ", ".join(f"{a:.1f}-{b:.1f} s" for a, b in g["spans_s"])
        lines.append(
            f"{topic}: {g['count']} gap(s), {g['total_s']:.1f} s in all, longest "
            f"{g['longest_s']:.1f} s ({spans}); left out of the prediction errors"
            if topic in (keys.MCS_POSE, keys.UAV_STATE)
            else f"{topic}: {g['count']} gap(s), {g['total_s']:.1f} s in all, longest "
            f"{g['longest_s']:.1f} s ({spans})"
        )
    return lines


def _what_was_skipped(rec: Recording) -> str:
    parts = []
    if rec.skipped:
        parts.append("skipped as malformed: " + _skipped_text(rec.skipped))
    if rec.salvage is not None and not rec.salvage.intact:
        parts.append(f"the file: {rec.salvage.describe()}")
    return f" ({'; '.join(parts)})" if parts else ""


def _skipped_text(skipped: dict[str, int]) -> str:
    return ", ".join(f"{topic} {n}" for topic, n in sorted(skipped.items()))


# --- figures ---------------------------------------------------------------------------
def _fmt(v: Any, unit: str) -> str:
    if v is None:
        return "-"
    return f"{v:.2f} {unit}" if unit in ("cm", "dB") else f"{v:.4f} {unit}"


def markdown(results: list[dict[str, Any]], figures: list[list[Path]], out: Path) -> str:
    lines = ["# LIVE-RIS flight evaluation", ""]
    for r, figs in zip(results, figures, strict=True):
        lines += [
            f"## {Path(r['file']).name}",
            "",
            f"Reference: {r['reference']}; evaluated window "
            f"{r['window_s'][0]:.1f} to {r['window_s'][1]:.1f} s from the first state.",
            "",
        ]
        if r["prediction"]:
            methods = [m for m in ("forward", "last_ekf") if m in r["prediction"]]
            lines += [
                "Prediction errors for the RIS pose",
                "",
                "| | " + " | ".join(METHOD_TITLE[m] for m in methods) + " |",
                "|---|" + "---:|" * len(methods),
            ]
            for key, label, unit in ROWS:
                vals = " | ".join(_fmt(r["prediction"][m][key], unit) for m in methods)
                lines.append(f"| {label} | {vals} |")
            lines.append("")
            if warning := alignment_warning(r):
                lines += [f"**Note:** {warning[0].upper()}{warning[1:]}.", ""]
        if r["s21"]:
            s = r["s21"]
            lines += [
                "S21 magnitude and gains",
                "",
                "| | |",
                "|---|---:|",
                f"| S21 avg (optimised) | {_fmt(s['avg_db'], 'dB')} |",
                f"| S21 avg (off) | {_fmt(s['off_avg_db'], 'dB')} |",
                f"| S21 gain avg | {_fmt(s['gain_avg_db'], 'dB')} |",
                f"| S21 gain max | {_fmt(s['gain_max_db'], 'dB')} |",
                "",
            ]
        if r["sync"]:
            lines += [
                f"VNA clock offset against the pattern log: "
                f"{r['sync']['offset_ms']:.0f} ms (resolution "
                f"{r['sync']['resolution_ms']:.0f} ms, correlation "
                f"{r['sync']['peak']:.2f}).",
                "",
            ]
        if r["skipped"]:
            lines += [f"Skipped malformed samples: {_skipped_text(r['skipped'])}.", ""]
        if gl := gap_lines(r):
            lines += ["Gaps (times from the first state):", ""] + [f"- {x}" for x in gl] + [""]
        if r["damage"]:
            lines += [f"The file was damaged and read past it: {r['damage']}.", ""]
        lines += [f"![{f.stem}]({f.relative_to(out)})" for f in figs] + [""]
    if len(results) == 2 and all(r["s21"] for r in results):
        a, b = results
        lines += [
            "## Comparison",
            "",
            "| | " + " | ".join(Path(r["file"]).name for r in results) + " |",
            "|---|---:|---:|",
            f"| S21 avg | {_fmt(a['s21']['avg_db'], 'dB')} | {_fmt(b['s21']['avg_db'], 'dB')} |",
            "",
        ]
    return "\n".join(lines)


def run_eval(
    paths: list[Path],
    out: Path | None,
    as_json: bool,
    window_mode: str,
    skip_start_s: float,
    skip_end_s: float,
    t_pred_s: float,
    figures: bool,
) -> int:
    results, all_figs = [], []
    for i, path in enumerate(paths):
        result, series = evaluate_flight(path, window_mode, skip_start_s, skip_end_s, t_pred_s)
        results.append(result)
        figs: list[Path] = []
        if out is not None and figures:
            out.mkdir(parents=True, exist_ok=True)
            stem = path.stem if len(paths) == 1 else f"{i + 1}-{path.stem}"
            for fn, name in ((figure_s21, "s21"), (figure_pose, "pose"), (figure_errors, "errors")):
                f = fn(series, out / f"{stem}-{name}.png", f"{path.name}: {name}")
                if f is not None:
                    figs.append(f)
        all_figs.append(figs)
    doc: dict[str, Any] = dict(results[0])
    if len(results) == 2:
        doc["flights"] = results
        s = [r["s21"]["avg_db"] if r["s21"] else None for r in results]
        doc["comparison"] = {
            "s21_avg_db": s,
            "difference_db": s[0] - s[1] if None not in s else None,
        }
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.md").write_text(markdown(results, all_figs, out))
        (out / "results.json").write_text(json.dumps(doc, indent=2, default=str) + "\n")
    if as_json:
        print(json.dumps(doc, default=str))
        _warn_damage(results)
        return 0
    for r in results:
        print(f"\n{r['file']}  (reference: {r['reference']})")
        if r["prediction"]:
            methods = [m for m in ("forward", "last_ekf") if m in r["prediction"]]
            print(f"  {'':12s}" + "".join(f"{METHOD_TITLE[m]:>22s}" for m in methods))
            for key, label, unit in ROWS:
                print(
                    f"  {label:12s}"
                    + "".join(f"{_fmt(r['prediction'][m][key], unit):>22s}" for m in methods)
                )
        if r["s21"]:
            s = r["s21"]
            print(
                f"  S21 avg {_fmt(s['avg_db'], 'dB')}, gain avg {_fmt(s['gain_avg_db'], 'dB')},"
                f" gain max {_fmt(s['gain_max_db'], 'dB')}"
            )
        if r["sync"]:
            print(f"  VNA clock offset {r['sync']['offset_ms']:.0f} ms")
        if r["ekf_lag_ms"] is not None:
            print(
                f"  EKF lag behind motion capture {r['ekf_lag_ms']:.0f} ms "
                "(for --t-pred auto --ekf-lag)"
            )
        if r["skipped"]:
            print(f"  skipped malformed samples: {_skipped_text(r['skipped'])}")
    if out is not None:
        print(f"\nreport: {out / 'report.md'}")
    _warn_damage(results)
    return 0


def _warn_damage(results: list[dict[str, Any]]) -> None:
    """One line on stderr per damaged file or automatic clock alignment, once the
    evaluation has succeeded."""
    for r in results:
        for line in gap_lines(r):
            print(f"liveris eval: warning: {r['file']}: {line}", file=sys.stderr)
        if warning := alignment_warning(r):
            print(f"liveris eval: warning: {r['file']}: {warning}", file=sys.stderr)
        if r["damage"]:
            print(
                f"liveris eval: warning: read past damage in {r['file']}: {r['damage']}",
                file=sys.stderr,
            )
