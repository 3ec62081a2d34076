"""``liveris eval``: the paper's tables and figures for one or two recordings."""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from liveris.analysis.alignment import AUTOMATIC_ALIGNMENTS, ekf_lag, sync_offset
from liveris.analysis.evaluate import (
    METHOD_TITLE,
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
from liveris.analysis.figures import DEFAULT_FIGURE_FORMATS, FIGURES, Flight
from liveris.analysis.provenance import (
    carrier_of,
    fc_alignment_of,
    flight_detail,
    predictor_config_of,
    ris_settings_of,
    run_facts,
)
from liveris.analysis.tracking import METHOD_TITLE as TRACKING_TITLE
from liveris.analysis.tracking import METHODS as TRACKING_METHODS
from liveris.analysis.tracking import recording_tracking
from liveris.kernel.mcap_io import RecordingError
from schemas import keys
from services.predictor.core import PredictorConfig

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
# The paper's table "S21 magnitude and gains", with the off-state average it compares to.
S21_ROWS = [
    ("avg_db", "S21 avg (optimised)", "dB"),
    ("off_avg_db", "S21 avg (off)", "dB"),
    ("gain_avg_db", "S21 gain avg", "dB"),
    ("gain_max_db", "S21 gain max", "dB"),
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


def tracking_lines(result: dict[str, Any]) -> list[str]:
    """The tracking-loss table of report.md: a row per phase, mean / p95 / max dB of
    each method."""
    t = result.get("tracking")
    if not t:
        return []
    methods = [m for m in TRACKING_METHODS if m in t["methods"]]
    segments = list(dict.fromkeys(seg for m in methods for seg in t["methods"][m]))
    head = "| phase | " + " | ".join(TRACKING_TITLE[m] for m in methods) + " |"
    lines = [
        f"Tracking loss: the optimum's |h_eff| at the true pose less the |h_eff| of the "
        f"pattern on the board, dB (mean / p95 / max, at {t['at']}; scenario "
        f"{t['scenario']}, t_pred {t['t_pred_s'] * 1e3:g} ms"
        + (f"; {t['note']}" if t["note"] else "")
        + "). As flown: only while the optimum was on the board.",
        "",
        head,
        "|---|" + "---:|" * len(methods),
    ]
    for seg in segments:
        cells = []
        for m in methods:
            st = t["methods"][m].get(seg)
            cells.append(
                "-"
                if not st or st["mean_db"] is None
                else f"{st['mean_db']:.2f} / {st['p95_db']:.2f} / {st['max_db']:.2f}"
            )
        lines.append(f"| {seg} | " + " | ".join(cells) + " |")
    return [*lines, ""]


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


def time_zero_ns(rec: Recording, window: tuple[int, int]) -> int:
    """The zero of every time in the report and on every figure's time axis: the
    recording's first uav/state (the window's start when there is none)."""
    return rec.states[0].t_ref_ns if rec.states else window[0]


# --- which flight ----------------------------------------------------------------------
def flight_names(paths: Sequence[Path]) -> list[str]:
    """Each flight's own name: its file's stem; where two share one (runs/a/flight.mcap
    and runs/b/flight.mcap), the folder's name before it; the same file twice, numbered."""
    stems = [p.stem for p in paths]
    names = [
        p.stem if stems.count(p.stem) == 1 else f"{p.absolute().parent.name}/{p.stem}"
        for p in paths
    ]
    if len(set(names)) < len(names):
        names = [f"{n} #{i + 1}" for i, n in enumerate(names)]
    return names


def flight_of(name: str, meta: dict[str, str]) -> Flight:
    hz, note = carrier_of(meta)
    return Flight(name=name, detail=flight_detail(meta), carrier_hz=hz, carrier_note=note)


# --- report ----------------------------------------------------------------------------
def _fmt(v: Any, unit: str) -> str:
    if v is None:
        return "-"
    return f"{v:.2f} {unit}" if unit in ("cm", "dB") else f"{v:.4f} {unit}"


def comparison(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Every row of the paper's two tables for each flight, side by side ([a, b])."""
    pred = {
        method: {
            key: [(r["prediction"].get(method) or {}).get(key) for r in results]
            for key, _, _ in ROWS
        }
        for method in METHOD_TITLE
        if any(method in r["prediction"] for r in results)
    }
    s21 = {key: [(r["s21"] or {}).get(key) for r in results] for key, _, _ in S21_ROWS}
    s = s21["avg_db"]
    return {
        "flights": [r["name"] for r in results],
        "prediction": pred,
        "s21": s21,
        "s21_avg_db": s,
        "difference_db": s[0] - s[1] if None not in s else None,
    }


def _figure_lines(figs: list[tuple[str, list[Path]]], out: Path) -> list[str]:
    """Each figure's PNG shown and its vector files linked, under its caption."""
    lines = []
    for caption, paths in figs:
        png = [f for f in paths if f.suffix == ".png"]
        vectors = [f for f in paths if f.suffix != ".png"]
        links = " · ".join(f"[{f.suffix[1:].upper()}]({f.relative_to(out)})" for f in vectors)
        lines.append(f"**{caption}**" + (f" ({links})" if links else ""))
        lines.append("")
        if png:
            lines += [f"![{caption}]({png[0].relative_to(out)})", ""]
    return lines


def markdown(
    results: list[dict[str, Any]], figures: list[list[tuple[str, list[Path]]]], out: Path
) -> str:
    lines = ["# LIVE-RIS flight evaluation", ""]
    for r, figs in zip(results, figures, strict=True):
        lines += [
            f"## {r['name']}",
            "",
            f"File `{r['file']}`" + (f" ({r['detail']})" if r.get("detail") else "") + ".",
            "",
            f"Reference: {r['reference']}; evaluated window "
            f"{r['window_s'][0]:.1f} to {r['window_s'][1]:.1f} s since the first uav/state "
            "(the zero of every figure's time axis).",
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
            lines += ["S21 magnitude and gains", "", "| | |", "|---|---:|"]
            lines += [f"| {label} | {_fmt(s[key], unit)} |" for key, label, unit in S21_ROWS]
            lines.append("")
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
        if r["settings_note"]:
            lines += [f"Settings: {r['settings_note']}.", ""]
        lines += tracking_lines(r)
        if gl := gap_lines(r):
            lines += ["Gaps (times from the first state):", ""] + [f"- {x}" for x in gl] + [""]
        if r["damage"]:
            lines += [f"The file was damaged and read past it: {r['damage']}.", ""]
        lines += _figure_lines(figs, out)
    if len(results) == 2:
        lines += _comparison_lines(comparison(results))
    return "\n".join(lines)


def _comparison_lines(c: dict[str, Any]) -> list[str]:
    rows: list[tuple[str, str, list[Any]]] = [
        (f"{label}, {METHOD_TITLE[method]}", unit, c["prediction"][method][key])
        for method in c["prediction"]
        for key, label, unit in ROWS
    ]
    rows += [(label, unit, c["s21"][key]) for key, label, unit in S21_ROWS]
    lines = [
        "## Comparison",
        "",
        "| | " + " | ".join(c["flights"]) + " |",
        "|---|---:|---:|",
    ]
    lines += [
        f"| {label} | " + " | ".join(_fmt(v, unit) for v in vals) + " |"
        for label, unit, vals in rows
    ]
    return [*lines, ""]


def run_eval(
    paths: list[Path],
    out: Path | None,
    as_json: bool,
    window_mode: str,
    skip_start_s: float,
    skip_end_s: float,
    t_pred_s: float,
    figures: bool,
    formats: Sequence[str] = DEFAULT_FIGURE_FORMATS,
) -> int:
    results, all_figs = [], []
    for i, (path, name) in enumerate(zip(paths, flight_names(paths), strict=True)):
        result, series = evaluate_flight(path, window_mode, skip_start_s, skip_end_s, t_pred_s)
        meta = run_facts(series["rec"].provenance)
        flight = flight_of(name, meta)
        result = {"name": name, "detail": flight.detail, "metadata": meta, **result}
        results.append(result)
        figs: list[tuple[str, list[Path]]] = []
        if out is not None and figures:
            out.mkdir(parents=True, exist_ok=True)
            stem = path.stem if len(paths) == 1 else f"{i + 1}-{path.stem}"
            for suffix, caption, fn in FIGURES:
                written = fn(series, out / f"{stem}-{suffix}", flight, formats)
                if written:
                    figs.append((caption, written))
        all_figs.append(figs)
    doc: dict[str, Any] = dict(results[0])
    if len(results) == 2:
        doc["flights"] = results
        doc["comparison"] = comparison(results)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.md").write_text(markdown(results, all_figs, out))
        (out / "results.json").write_text(json.dumps(doc, indent=2, default=str) + "\n")
    if as_json:
        print(json.dumps(doc, default=str))
        _warn_damage(results)
        return 0
    for r in results:
        print(f"\n{r['name']}: {r['file']}  (reference: {r['reference']})")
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
        if r.get("tracking"):
            whole = r["tracking"]["methods"]
            parts = [
                f"{TRACKING_TITLE[m]} {whole[m]['all']['mean_db']:.2f}"
                for m in TRACKING_METHODS
                if m in whole and whole[m].get("all", {}).get("mean_db") is not None
            ]
            print(f"  tracking loss, mean dB: {', '.join(parts)}")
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
    """One line on stderr per damaged file, automatic clock alignment or service with
    several settings records, once the evaluation has succeeded."""
    for r in results:
        for line in gap_lines(r):
            print(f"liveris eval: warning: {r['file']}: {line}", file=sys.stderr)
        if warning := alignment_warning(r):
            print(f"liveris eval: warning: {r['file']}: {warning}", file=sys.stderr)
        if r["settings_note"]:
            print(f"liveris eval: warning: {r['file']}: {r['settings_note']}", file=sys.stderr)
        if r["damage"]:
            print(
                f"liveris eval: warning: read past damage in {r['file']}: {r['damage']}",
                file=sys.stderr,
            )
