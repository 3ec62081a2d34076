"""The figures of ``liveris eval`` (matplotlib, the ``analysis`` extra, loaded only
when figures are drawn):
S21 over the flight with the RIS position, the predicted and true RIS pose, the
prediction errors over time, and their histograms.

Every figure is written in each of the formats asked for (PNG at print resolution,
PDF and SVG as vectors, text kept as text), is titled with what it shows and which
flight, and every time axis has one zero: the recording's first ``uav/state``, the
zero of the report's evaluated window too.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from liveris.analysis.evaluate import METHOD_TITLE, Recording, label_vna, phase_spans
from liveris.kernel.extras import require

FIGURE_FORMATS = ("png", "pdf", "svg")
DEFAULT_FIGURE_FORMATS = ("png", "pdf")
PRINT_DPI = 300  # a journal's minimum for raster figures
# Drawn at the size they print, so that 8 pt text is 8 pt on paper: the width of the
# paper's two-column figures (IEEEtran journal \textwidth, about 7.16 in).
TEXT_WIDTH_IN = 7.16
TIME_LABEL = "time since first uav/state (s)"
# The paper's colours: Fig. "RIS pose prediction results" (truth yellow, forward
# propagation blue, last EKF orange) and Fig. "S21 magnitudes and RIS positions"
# (measured grey, optimised green, off purple, static pink; x, y, z blue, red, yellow).
TRUTH_COLOR = "gold"
METHOD_COLOR = {"forward": "tab:blue", "last_ekf": "tab:orange"}
KIND_COLOR = {"optimal": "tab:green", "off": "tab:purple", "static": "tab:pink"}
AXIS_COLOR = ("tab:blue", "tab:red", "gold")
ATTITUDE_AXES = ("roll Φ", "pitch Θ", "yaw Ψ")
POSITION_AXES = ("x", "y", "z")


@dataclass(frozen=True, slots=True)
class Flight:
    """Which flight a figure is of, as its title says it."""

    name: str  # the file's own name, disambiguated (see report.flight_names)
    detail: str = ""  # what the recording's metadata says of it, if anything
    carrier_hz: float | None = None
    carrier_note: str = ""  # where the carrier came from, when not from the recording

    @property
    def label(self) -> str:
        return f"{self.name} ({self.detail})" if self.detail else self.name


def parse_figure_formats(text: str) -> tuple[str, ...]:
    """``png,pdf`` -> ("png", "pdf"); ValueError naming what is not a format."""
    names = [x.strip().lower() for x in text.split(",")]
    bad = [x for x in names if x not in FIGURE_FORMATS]
    if bad or not names:
        raise ValueError(
            f"unknown format {bad[0]!r}: give a comma-separated list of {', '.join(FIGURE_FORMATS)}"
        )
    return tuple(dict.fromkeys(names))  # each once, in the order given


def mode_changes(modes: Sequence[tuple[int, str]]) -> list[tuple[int, str]]:
    """(t_ns, mode) where the RIS mode changed: the demo repeats its last put while it
    descends, and each repeat is no new phase of the flight plan."""
    out: list[tuple[int, str]] = []
    for t, mode in sorted(modes):
        if not out or out[-1][1] != mode:
            out.append((t, mode))
    return out


def error_time_series(series: dict[str, Any]) -> dict[str, dict[str, np.ndarray]]:
    """Per method: t_s on the figures' time axis, position error (cm) and per-axis
    absolute attitude errors (rad, roll/pitch/yaw) of each prediction (the paper's
    p_err and Φ/Θ/Ψ_err before averaging)."""
    t0 = series["t0_ns"]
    out = {}
    for method in ("forward", "last_ekf"):
        s = series.get(method)
        if s:
            out[method] = {
                "t_s": (s["t_ns"] - t0) / 1e9,
                "pos_err_cm": s["pos_err_cm"],
                "att_err_rad": s["att_err_rad"],
            }
    return out


def need_matplotlib() -> None:
    """Before an evaluation that draws: without matplotlib it stops in one line naming
    the extra, before the flights are read rather than after."""
    require("matplotlib")


def _plt() -> Any:
    matplotlib = require("matplotlib")
    matplotlib.use("Agg")  # files only: no display on a Pi or in CI
    matplotlib.rcParams.update(
        {
            "svg.fonttype": "none",  # text stays text: searchable, editable
            "pdf.fonttype": 42,  # TrueType in the PDF, as publishers ask
            "savefig.dpi": PRINT_DPI,
            "font.size": 8,
            "axes.labelsize": 7,
            "xtick.labelsize": 7,
            "ytick.labelsize": 7,
            "legend.fontsize": 6,
            "lines.linewidth": 0.8,
        }
    )
    return require("matplotlib.pyplot")


def _save(fig: Any, base: Path, formats: Sequence[str], title: str) -> list[Path]:
    out = []
    for fmt in formats:
        path = base.with_name(f"{base.name}.{fmt}")
        meta = {"Title": title}
        fig.savefig(path, format=fmt, dpi=PRINT_DPI, metadata=meta)
        out.append(path)
    return out


def _t(t_ns: Any, t0_ns: int) -> Any:
    return (np.asarray(t_ns, dtype=np.int64) - t0_ns) / 1e9


def _mark_phases(axes: Sequence[Any], series: dict[str, Any], lo_ns: int, hi_ns: int) -> None:
    """The flight phases shaded in turn and named along the top axis; the evaluated
    window edged."""
    rec: Recording = series["rec"]
    t0 = series["t0_ns"]
    for i, (a, b, name) in enumerate(phase_spans(rec.phases, hi_ns)):
        a, b = max(a, lo_ns), min(b, hi_ns)
        if b <= a:
            continue
        for ax in axes:
            ax.axvspan(_t(a, t0), _t(b, t0), color="0.5", alpha=0.06 if i % 2 else 0.12, lw=0)
        top = axes[0]
        top.text(
            _t(a, t0),
            1.0,
            f" {name}",
            transform=top.get_xaxis_transform(),
            ha="left",  # from its start: centred, a short phase's name ran into the next
            va="bottom",
            fontsize=6,
            color="0.3",
        )
    w0, w1 = series["window"]
    for ax in axes:
        for edge in (w0, w1):
            if lo_ns <= edge <= hi_ns:
                ax.axvline(_t(edge, t0), color="tab:blue", lw=0.8, ls="--")


def _finish(fig: Any, title: str, base: Path, formats: Sequence[str], plt: Any) -> list[Path]:
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    paths = _save(fig, base, formats, title)
    plt.close(fig)
    return paths


def _carrier_text(flight: Flight) -> str:
    if flight.carrier_hz is None:
        return "carrier not known"
    note = f", {flight.carrier_note}" if flight.carrier_note else ""
    return f"carrier {flight.carrier_hz / 1e9:.3f} GHz{note}"


def figure_s21(
    series: dict[str, Any], base: Path, flight: Flight, formats: Sequence[str]
) -> list[Path]:
    """The paper's Fig. "S21 magnitudes and RIS positions": S21 at the carrier by the
    pattern latched, the RIS modes switched, and the true RIS position below."""
    rec: Recording = series["rec"]
    if not rec.vna:
        return []
    plt = _plt()
    t0 = series["t0_ns"]
    truth = series["truth"]
    fig, (ax, axp) = plt.subplots(
        2, 1, figsize=(TEXT_WIDTH_IN, 4.6), sharex=True, gridspec_kw={"height_ratios": [3, 2]}
    )
    labelled = label_vna(rec)
    t = _t([v.t_ns for v, _, _ in labelled], t0)
    y = np.array([v.s21_db for v, _, _ in labelled])
    ax.plot(t, y, color="0.75", lw=0.6, label="measured")
    for kind, color in KIND_COLOR.items():
        mask = np.array([k == kind for _, k, _ in labelled])
        if mask.any():
            ax.plot(t[mask], y[mask], ".", ms=2, color=color, label=f"RIS {kind}")
    for t_ns, mode in mode_changes(rec.modes):
        ax.axvline(_t(t_ns, t0), color="0.2", lw=0.6, ls=":")
        ax.text(
            _t(t_ns, t0),
            0.02,
            f" mode {mode}",
            transform=ax.get_xaxis_transform(),
            rotation=90,
            fontsize=6,
            va="bottom",
            color="0.2",
        )
    if truth:
        tt = _t([m.t_ns for m in truth], t0)
        P = np.array([m.position_nwu_m for m in truth])
        for i, name in enumerate(POSITION_AXES):
            axp.plot(tt, P[:, i], color=AXIS_COLOR[i], lw=0.8, label=name)
        axp.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0))
    lo = min(t0, rec.vna[0].t_ns)
    hi = max(rec.vna[-1].t_ns, rec.states[-1].t_ref_ns if rec.states else t0)
    _mark_phases((ax, axp), series, lo, max(hi, truth[-1].t_ns) if truth else hi)
    ax.set_ylabel("|S21| at the carrier (dB)")
    axp.set_ylabel(f"RIS position, NWU (m)\n({series['reference']})")
    axp.set_xlabel(TIME_LABEL)
    # beside the axes: inside, it covered the mode labels or the data
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0))
    title = (
        f"S21 and RIS position over the flight\n{flight.label}\n"
        f"{_carrier_text(flight)}; "
        + ("flight phases shaded, " if rec.phases else "")
        + "evaluated window dashed"
    )
    return _finish(fig, title, base, formats, plt)


def figure_pose(
    series: dict[str, Any], base: Path, flight: Flight, formats: Sequence[str]
) -> list[Path]:
    """The paper's Fig. "RIS pose prediction results": attitude (top) and position
    (bottom) of the RIS, truth against both predictions, in the evaluated window."""
    if "forward" not in series and "last_ekf" not in series:
        return []
    plt = _plt()
    truth = series["truth"]
    t0 = series["t0_ns"]
    w0, w1 = series["window"]
    fig, axes = plt.subplots(2, 3, figsize=(TEXT_WIDTH_IN, 4.2), sharex=True)
    tm = np.array([m.t_ns for m in truth], dtype=np.int64)
    inside = (tm >= w0) & (tm <= w1)
    tt = _t(tm[inside], t0)
    P = np.array([m.position_nwu_m for m in truth])[inside]
    E = np.array([m.attitude_nwu_rad for m in truth])[inside]
    for i in range(3):
        axes[0, i].plot(tt, E[:, i], color=TRUTH_COLOR, lw=1.5, label=series["reference"])
        axes[1, i].plot(tt, P[:, i], color=TRUTH_COLOR, lw=1.5, label=series["reference"])
    for method, color in METHOD_COLOR.items():
        s = series.get(method)
        if not s:
            continue
        ts = _t(s["t_ns"], t0)
        for i in range(3):
            axes[0, i].plot(ts, s["att"][:, i], color=color, lw=0.8, label=METHOD_TITLE[method])
            axes[1, i].plot(ts, s["pos"][:, i], color=color, lw=0.8, label=METHOD_TITLE[method])
    for i in range(3):
        axes[0, i].set_ylabel(f"RIS {ATTITUDE_AXES[i]}, NWU (rad)")
        axes[1, i].set_ylabel(f"RIS {POSITION_AXES[i]}, NWU (m)")
    for r in range(2):
        _mark_phases(axes[r], series, w0, w1)
    fig.supxlabel(TIME_LABEL, fontsize=7)
    axes[0, 0].legend()
    title = f"RIS pose, predicted and true, in the evaluated window\n{flight.label}"
    return _finish(fig, title, base, formats, plt)


def figure_error_time(
    series: dict[str, Any], base: Path, flight: Flight, formats: Sequence[str]
) -> list[Path]:
    """The prediction errors of both methods along the window: position (cm), then
    roll, pitch and yaw (rad)."""
    errors = error_time_series(series)
    if not errors:
        return []
    plt = _plt()
    fig, axes = plt.subplots(4, 1, figsize=(TEXT_WIDTH_IN, 6.0), sharex=True)
    for method, e in errors.items():
        kw = {"color": METHOD_COLOR[method], "lw": 0.7, "label": METHOD_TITLE[method]}
        axes[0].plot(e["t_s"], e["pos_err_cm"], **kw)
        for i in range(3):
            axes[i + 1].plot(e["t_s"], e["att_err_rad"][:, i], **kw)
    axes[0].set_ylabel("RIS position\nerror (cm)")
    for i in range(3):
        axes[i + 1].set_ylabel(f"RIS {ATTITUDE_AXES[i]}\nerror (rad)")
    axes[-1].set_xlabel(TIME_LABEL)
    _mark_phases(axes, series, *series["window"])
    axes[0].legend(loc="upper right")
    reference = series["reference"]
    title = f"RIS pose prediction error over time, against the {reference}\n{flight.label}"
    return _finish(fig, title, base, formats, plt)


def figure_errors(
    series: dict[str, Any], base: Path, flight: Flight, formats: Sequence[str]
) -> list[Path]:
    """Histograms of the errors the paper's table averages: position, roll, pitch, yaw."""
    errors = error_time_series(series)
    if not errors:
        return []
    plt = _plt()
    fig, axes = plt.subplots(1, 4, figsize=(TEXT_WIDTH_IN, 2.6))
    columns: list[tuple[str, Callable[[dict[str, np.ndarray]], np.ndarray]]] = [
        ("RIS position error (cm)", lambda e: e["pos_err_cm"])
    ]
    for i in range(3):
        columns.append(
            (f"RIS {ATTITUDE_AXES[i]} error (rad)", lambda e, i=i: e["att_err_rad"][:, i])
        )
    for ax, (label, get) in zip(axes, columns, strict=True):
        hi = max(float(np.max(get(e))) for e in errors.values())
        # one set of bins for both methods, so that their bars compare
        edges = np.linspace(0.0, hi if hi > 0 and math.isfinite(hi) else 1.0, 41)
        for method, e in errors.items():
            ax.hist(
                get(e),
                bins=edges,
                histtype="stepfilled",  # one outline per method, not 40 bars
                alpha=0.5,
                color=METHOD_COLOR[method],
                label=METHOD_TITLE[method],
            )
            # the table's average, dashed
            ax.axvline(float(np.mean(get(e))), color=METHOD_COLOR[method], lw=0.8, ls="--")
        ax.set_xlabel(label)
    axes[0].set_ylabel("predictions")
    axes[0].legend()
    title = f"RIS pose prediction errors in the evaluated window\n{flight.label}"
    return _finish(fig, title, base, formats, plt)


# (file suffix, caption, figure) in the report's order
TRACKING_COLOR = {
    "flown": "0.3",
    "forward": METHOD_COLOR["forward"],
    "last_ekf": METHOD_COLOR["last_ekf"],
    "static": "tab:pink",
    "off": "tab:purple",
}


def figure_tracking(
    series: dict[str, Any], base: Path, flight: Flight, formats: Sequence[str]
) -> list[Path]:
    """The tracking loss over the flight (phases shaded) and its distribution per
    method (docs/tracking.md); the off-state left out of the time panel, whose scale it
    would set."""
    from liveris.analysis.tracking import METHOD_TITLE as TITLE

    tracking = series.get("tracking")
    if not tracking:
        return []
    plt = _plt()
    t_ns, losses = tracking["t_ns"], tracking["loss_db"]
    t0 = series["t0_ns"]
    fig, (ax, cdf) = plt.subplots(
        1, 2, figsize=(TEXT_WIDTH_IN, 2.8), gridspec_kw={"width_ratios": [2.2, 1]}
    )
    for method, values in losses.items():
        ok = np.isfinite(values)
        if not ok.any():
            continue
        kw = {"color": TRACKING_COLOR[method], "label": TITLE[method]}
        if method != "off":
            ax.plot(_t(t_ns[ok], t0), values[ok], lw=0.6, **kw)
        v = np.sort(values[ok])
        cdf.plot(v, np.arange(1, len(v) + 1) / len(v), lw=0.9, **kw)
    ax.set(xlabel=TIME_LABEL, ylabel="tracking loss (dB)")
    ax.set_ylim(bottom=0)
    _mark_phases(
        [ax], {**series, "window": (int(t_ns[0]), int(t_ns[-1]))}, int(t_ns[0]), int(t_ns[-1])
    )
    cdf.set(xlabel="tracking loss (dB)", ylabel="fraction of instants", xscale="symlog")
    cdf.set_xlim(left=0)
    cdf.legend(loc="lower right")
    title = (
        f"Tracking loss: the optimum at the true pose less the pattern on the board "
        f"({tracking['at']})\n{flight.label}"
    )
    return _finish(fig, title, base, formats, plt)


FIGURES: tuple[tuple[str, str, Callable[..., list[Path]]], ...] = (
    ("s21", "S21 and RIS position over the flight", figure_s21),
    ("pose", "RIS pose, predicted and true", figure_pose),
    ("errors-time", "RIS pose prediction error over time", figure_error_time),
    ("errors", "Histograms of the RIS pose prediction errors", figure_errors),
    ("tracking", "Tracking loss over the flight and its distribution", figure_tracking),
)
