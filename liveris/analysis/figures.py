"""The PNG figures of ``liveris eval`` (matplotlib, loaded only when figures are
drawn): S21 over the flight, the poses, and the prediction errors."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from liveris.analysis.evaluate import METHOD_TITLE, Recording, label_vna


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")  # files only: no display on a Pi or in CI
    import matplotlib.pyplot as plt

    return plt


def figure_s21(series: dict[str, Any], path: Path, title: str) -> Path | None:
    rec: Recording = series["rec"]
    if not rec.vna:
        return None
    plt = _plt()
    t0 = rec.vna[0].t_ns
    colors = {"optimal": "tab:green", "off": "tab:purple", "static": "tab:pink"}
    fig, ax = plt.subplots(figsize=(10, 3.5))
    labelled = label_vna(rec)
    t = np.array([(v.t_ns - t0) / 1e9 for v, _, _ in labelled])
    y = np.array([v.s21_db for v, _, _ in labelled])
    ax.plot(t, y, color="0.75", lw=0.6, label="measured")
    for kind, color in colors.items():
        mask = np.array([k == kind for _, k, _ in labelled])
        if mask.any():
            ax.plot(t[mask], y[mask], ".", ms=2, color=color, label=kind)
    w = series["window"]
    ax.axvspan(
        (w[0] - t0) / 1e9, (w[1] - t0) / 1e9, color="tab:blue", alpha=0.05, label="evaluated"
    )
    ax.set(xlabel="time (s)", ylabel="S21 (dB)", title=title)
    ax.legend(loc="lower right", fontsize=8, ncol=5)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def figure_pose(series: dict[str, Any], path: Path, title: str) -> Path | None:
    if "forward" not in series and "last_ekf" not in series:
        return None
    plt = _plt()
    truth = series["truth"]
    t0 = series["window"][0]
    fig, axes = plt.subplots(2, 3, figsize=(12, 5.5), sharex=True)
    tt = np.array([(m.t_ns - t0) / 1e9 for m in truth])
    P = np.array([m.position_nwu_m for m in truth])
    E = np.array([m.attitude_nwu_rad for m in truth])
    inside = (tt >= 0) & (tt <= (series["window"][1] - t0) / 1e9)
    names = [("roll (rad)", "pitch (rad)", "yaw (rad)"), ("x (m)", "y (m)", "z (m)")]
    for i in range(3):
        axes[0, i].plot(tt[inside], E[inside, i], color="gold", lw=1.5, label="truth")
        axes[1, i].plot(tt[inside], P[inside, i], color="gold", lw=1.5, label="truth")
    for method, color in (("forward", "tab:blue"), ("last_ekf", "tab:orange")):
        s = series.get(method)
        if not s:
            continue
        ts = (s["t_ns"] - t0) / 1e9
        for i in range(3):
            axes[0, i].plot(ts, s["att"][:, i], color=color, lw=0.8, label=METHOD_TITLE[method])
            axes[1, i].plot(ts, s["pos"][:, i], color=color, lw=0.8, label=METHOD_TITLE[method])
    for r in range(2):
        for i in range(3):
            axes[r, i].set_ylabel(names[r][i])
            axes[1, i].set_xlabel("time in window (s)")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def figure_errors(series: dict[str, Any], path: Path, title: str) -> Path | None:
    if "forward" not in series and "last_ekf" not in series:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for method, color in (("forward", "tab:blue"), ("last_ekf", "tab:orange")):
        s = series.get(method)
        if s:
            ax.hist(s["pos_err_cm"], bins=40, alpha=0.55, color=color, label=METHOD_TITLE[method])
    ax.set(xlabel="RIS position error (cm)", ylabel="samples", title=title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --- report --------------------------------------------------------------------------
