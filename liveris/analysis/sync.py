"""Clock offsets between data sets by cross-correlation (paper, "Experimental Setup").

The VNA's S21 follows the RIS configuration: the deliberate optimal/off switching of
the alternation phases (and the switch between alternation and continuous optimum)
gives a pattern whose cross-correlation with the applied-pattern log peaks at the
clock offset. The same routine aligns motion capture with the EKF on position. Pure.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from liveris.kernel.frames import ned_to_nwu
from schemas.messages import McsPose, UavState
from services.predictor.core import predict_last_ekf


@dataclass(frozen=True, slots=True)
class Offset:
    offset_ns: int  # add to the signal's times to put them on the reference clock
    peak: float  # normalised correlation at the offset (1 = identical shape)
    step_ns: int  # resolution: the grid the series were compared on


def _grid_values(t_ns: np.ndarray, y: np.ndarray, grid: np.ndarray, hold: bool) -> np.ndarray:
    if hold:  # a step function: the value last set (a pattern stays until replaced)
        idx = np.searchsorted(t_ns, grid, side="right") - 1
        return y[np.clip(idx, 0, len(y) - 1)]
    return np.interp(grid.astype(float), t_ns.astype(float), y)


# Grid points a correlation may take: an hour at 1 ms, 22 h at 20 ms. A state stamped
# 2**62 ns made the grid 33.6 TiB.
MAX_GRID_POINTS = 4_000_000


def find_offset(
    t_ref_ns: np.ndarray,
    x_ref: np.ndarray,
    t_sig_ns: np.ndarray,
    y_sig: np.ndarray,
    max_lag_s: float = 2.0,
    step_ns: int | None = None,
    ref_is_step: bool = True,
    edges: bool = True,
) -> Offset:
    """Offset that best aligns y_sig(t + offset) with x_ref(t).

    Both series go onto one uniform grid (``step_ns``, by default the signal's median
    sample period) over the span they share once shifted; the normalised
    cross-correlation is evaluated at every integer lag within ``max_lag_s``. With
    ``edges`` (the default) the first differences are correlated: a switch of the
    pattern is a jump in S21, while slow level changes (the vehicle climbing, the
    geometry drifting) are not, and would otherwise dominate a correlation of levels.
    """
    t_ref_ns = np.asarray(t_ref_ns, dtype=np.int64)
    t_sig_ns = np.asarray(t_sig_ns, dtype=np.int64)
    x_ref = np.asarray(x_ref, dtype=float)
    y_sig = np.asarray(y_sig, dtype=float)
    if len(t_ref_ns) < 2 or len(t_sig_ns) < 4:
        raise ValueError("find_offset: too few samples to correlate")
    if step_ns is None:
        step_ns = int(np.median(np.diff(t_sig_ns)))
    if step_ns <= 0:
        raise ValueError("find_offset: signal times must increase")
    max_lag = int(max_lag_s * 1e9 // step_ns)
    points = (int(t_sig_ns[-1]) - int(t_sig_ns[0])) // step_ns
    if points > MAX_GRID_POINTS:  # a sample hours off the rest: TiB, not an offset
        span_s = (int(t_sig_ns[-1]) - int(t_sig_ns[0])) / 1e9
        raise ValueError(
            f"find_offset: the signal spans {span_s:.0f} s, over {MAX_GRID_POINTS} "
            f"steps of {step_ns / 1e6:g} ms"
        )
    grid = np.arange(t_sig_ns[0], t_sig_ns[-1], step_ns, dtype=np.int64)
    y = _grid_values(t_sig_ns, y_sig, grid, hold=False)
    best: tuple[float, int] = (-np.inf, 0)
    for lag in range(-max_lag, max_lag + 1):
        shifted = grid + lag * step_ns  # where each signal sample falls on the reference
        inside = (shifted >= t_ref_ns[0]) & (shifted <= t_ref_ns[-1])
        if inside.sum() < 4:
            continue
        x = _grid_values(t_ref_ns, x_ref, shifted[inside], hold=ref_is_step)
        yy = y[inside]
        if edges:
            x, yy = np.diff(x), np.diff(yy)
        xs, ys = x.std(), yy.std()
        if xs == 0 or ys == 0:
            continue
        r = float(np.mean((x - x.mean()) * (yy - yy.mean())) / (xs * ys))
        if r > best[0]:
            best = (r, lag)
    if not np.isfinite(best[0]):
        raise ValueError("find_offset: the series do not overlap or are constant")
    return Offset(best[1] * step_ns, best[0], step_ns)


def switching_offset(latched: Sequence[Any], vna: Sequence[Any], max_lag_s: float) -> Offset:
    """The VNA's clock against the pattern log (``t_ns`` and ``hex`` of each latched
    pattern; ``t_ns`` and ``s21_db`` of each sweep), on the optimal/off switching."""
    if len(latched) < 2:
        raise ValueError("too few patterns to align on")
    x = np.array([0.0 if set(p.hex) == {"0"} else 1.0 for p in latched])
    if x.std() == 0:
        raise ValueError("the pattern never switched between off and on: nothing to align on")
    return find_offset(
        np.array([p.t_ns for p in latched], dtype=np.int64),
        x,
        np.array([v.t_ns for v in vna], dtype=np.int64),
        np.array([v.s21_db for v in vna]),
        max_lag_s=max_lag_s,
    )


def position_offset(
    states: Sequence[UavState],
    mcs: Sequence[McsPose],
    max_lag_s: float,
    step_ns: int | None = None,
    edges: bool = True,
) -> Offset:
    """Motion capture's clock against the EKF's (offset puts EKF times on the mocap
    clock), on the RIS position along the axis that moved most: the EKF's RIS centre
    (its pose through the lever arm) against the tracked RIS."""
    ekf = [predict_last_ekf(s.position_ned_m, s.attitude_ned_rad) for s in states]
    P = np.array([ned_to_nwu(p.position_ned_m) for p in ekf])
    axis = int(np.argmax(P.std(axis=0)))
    return find_offset(
        np.array([m.t_ns for m in mcs], dtype=np.int64),
        np.array([m.position_nwu_m[axis] for m in mcs]),
        np.array([s.t_ref_ns for s in states], dtype=np.int64),
        P[:, axis],
        max_lag_s=max_lag_s,
        step_ns=step_ns,
        ref_is_step=False,
        edges=edges,
    )
