"""``liveris eval``: the paper's tables and figures for one or two recordings, as text
(stdout, report.md) and results.json; what they hold of a flight is results.py's."""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from liveris.analysis.alignment import AUTOMATIC_ALIGNMENTS
from liveris.analysis.evaluate import METHOD_TITLE
from liveris.analysis.figures import (
    DEFAULT_FIGURE_FORMATS,
    FIGURES,
    Flight,
    need_matplotlib,
    parse_figure_formats,
)
from liveris.analysis.provenance import carrier_of, flight_detail, run_facts
from liveris.analysis.results import evaluate_flight, skipped_text
from liveris.analysis.tracking import METHOD_TITLE as TRACKING_TITLE
from liveris.analysis.tracking import METHODS as TRACKING_METHODS
from liveris.errors import RunError, UsageError
from liveris.kernel.config import MAX_SECONDS, is_file, make_folder
from liveris.kernel.declare import ToolSpec, setting, table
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
            lines += [f"Skipped malformed samples: {skipped_text(r['skipped'])}.", ""]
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


@dataclass(frozen=True, slots=True, kw_only=True)
class EvalSettings:
    """What ``liveris eval`` is asked: the flights (one, or two to compare), where the
    report goes (``out``: report.md, results.json and the figures; None: stdout only),
    the evaluated window and eval's t_pred (the predictor's ``--t-pred``). Checked
    when made: a bad value is one line naming its field (its flag, from the command
    line)."""

    files: tuple[str, ...] = setting(
        positional=True, metavar="FLIGHT.mcap", help="one flight, or two to compare"
    )
    out: str | None = setting(None, help="folder for report.md, results.json and the figures")
    as_json: bool = setting(False, flag="--json", help="print the tables as one JSON object")
    window: Literal["auto", "trim"] = setting(
        "auto", help="auto: a simulated flight's hover, else trim; trim: skip start/end"
    )
    skip_start_s: float = setting(10.0, help="take-off excluded (paper: 10 s)")
    skip_end_s: float = setting(10.0, help="landing excluded")
    # the horizon of the recomputed methods
    predictor: PredictorConfig = table("predictor", PredictorConfig, flags=("t_pred_s",))
    figures: bool = setting(
        True, flag="--no-figures", help="no figures in --out: report.md and results.json only"
    )
    figure_formats: str = setting(
        ",".join(DEFAULT_FIGURE_FORMATS),
        metavar="FMT[,FMT]",
        help="each figure in these formats: png (300 dpi), pdf, svg",
    )
    foxglove: str | None = setting(
        None,
        metavar="OUT.mcap",
        help="also write the flight with what liveris view draws, for Foxglove (a new file)",
    )

    def __post_init__(self) -> None:
        if isinstance(self.files, str):
            raise ValueError("files: a sequence of files, not one name")
        object.__setattr__(self, "files", tuple(str(f) for f in self.files))
        if not 1 <= len(self.files) <= 2:  # the report compares two
            raise ValueError(f"files: one flight, or two to compare; got {len(self.files)}")
        if self.window not in ("auto", "trim"):
            raise ValueError(f"window: auto or trim, got {self.window!r}")
        for name in ("skip_start_s", "skip_end_s"):
            if not 0 <= getattr(self, name) <= MAX_SECONDS:  # NaN too
                raise ValueError(
                    f"{name}: seconds from 0 to {MAX_SECONDS:g}, got {getattr(self, name)}"
                )
        if self.predictor.auto:
            raise ValueError(
                "predictor.t_pred_s: auto needs a driver's measured delays: give seconds"
            )
        try:
            parse_figure_formats(self.figure_formats)
        except ValueError as exc:
            raise ValueError(f"figure_formats: {exc}") from None
        if self.foxglove is not None and len(self.files) != 1:
            raise ValueError(f"foxglove: one flight at a time, got {len(self.files)}")

    @property
    def t_pred_s(self) -> float:
        return self.predictor.fixed_t_pred_s

    @property
    def formats(self) -> tuple[str, ...]:
        return parse_figure_formats(self.figure_formats)


def run_eval(settings: EvalSettings) -> int:
    """``liveris eval``: the report of ``settings.files``, printed, and written into
    ``settings.out``; first the Foxglove file of ``--foxglove``."""
    paths = [Path(f) for f in settings.files]
    if settings.out and settings.figures:  # drawn only into --out: the `analysis` extra
        need_matplotlib()
    for p in paths:
        if not is_file(p):
            raise UsageError(f"no such file: {p}")
    out = make_folder(settings.out) if settings.out else None
    if settings.foxglove is not None:  # first: it needs no more of a flight than a reader
        _foxglove_target(Path(settings.foxglove), paths[0])
        _write_foxglove(paths[0], Path(settings.foxglove))
    try:
        return _report(settings, paths, out)
    except BrokenPipeError:  # stdout's reader went away: not --out's fault
        raise
    except OSError as exc:  # writing the report or a figure: a folder in the way, a full disk
        raise RunError(f"cannot write in --out {out}: {exc.strerror}: {exc.filename}") from None


def _foxglove_target(dst: Path, src: Path) -> None:
    """Checked before the evaluation runs: a mistake here is said at once."""
    if dst.exists() or dst.is_symlink():
        raise UsageError(f"--foxglove {dst}: exists (nothing is ever overwritten)")
    if dst.resolve() == src.resolve():
        raise UsageError(f"--foxglove {dst}: is the recording itself")


def _write_foxglove(src: Path, dst: Path) -> None:
    from liveris.analysis.foxglove_file import write_foxglove
    from liveris.kernel.mcap_io import RecordingError

    try:
        d = write_foxglove(src, dst)
    except FileExistsError:
        raise UsageError(f"--foxglove {dst}: exists (nothing is ever overwritten)") from None
    except RecordingError as exc:
        raise RunError(str(exc)) from None
    except OSError as exc:  # a full disk, a folder in the way: the half-written copy is gone
        raise RunError(f"--foxglove {dst}: cannot write: {exc.strerror}") from None
    print(
        f"foxglove: {d.path} ({d.copied} messages of the recording, {d.drawn} drawn; open "
        f"with the layout deploy/foxglove/liveris.json)",
        file=sys.stderr,
    )
    if d.undrawn:
        print(f"foxglove: {d.undrawn} messages did not decode: copied, not drawn", file=sys.stderr)
    if d.note:
        print(f"foxglove: {d.note}", file=sys.stderr)


def _report(settings: EvalSettings, paths: list[Path], out: Path | None) -> int:
    formats = settings.formats
    results, all_figs = [], []
    for i, (path, name) in enumerate(zip(paths, flight_names(paths), strict=True)):
        result, series = evaluate_flight(
            path, settings.window, settings.skip_start_s, settings.skip_end_s, settings.t_pred_s
        )
        meta = run_facts(series["rec"].provenance)
        flight = flight_of(name, meta)
        result = {"name": name, "detail": flight.detail, "metadata": meta, **result}
        results.append(result)
        figs: list[tuple[str, list[Path]]] = []
        if out is not None and settings.figures:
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
    if settings.as_json:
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
            print(f"  skipped malformed samples: {skipped_text(r['skipped'])}")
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


EVAL = ToolSpec(
    verb="eval",
    summary="the paper's tables and figures from a recording",
    description="The paper's tables of a flight (prediction errors, S21 and its gains, "
    "tracking loss) and its figures, from a recording: one flight, or two compared.",
    settings=EvalSettings,
    run=run_eval,
)
