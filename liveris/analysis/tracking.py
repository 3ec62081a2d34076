"""Tracking loss: what the pattern on the board costs at the true pose, in dB (docs/
tracking.md). Pure: numpy and the channel model, no I/O.

For every instant t at which the truth is known (a VNA sweep, or a grid):

    tracking_loss_db(t) = 20 log10 |h_eff(optimum for the true pose)|
                        - 20 log10 |h_eff(pattern on the board at t, at the true pose)|

with h_eff of eqs. (1)-(2) and the optimum from the exact solver (docs/channel-and-solver.md,
The exact solver): 0 dB is perfect tracking, and no pattern can read below 0.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from liveris.analysis.evaluate import (
    excluded_gaps,
    inside_gaps,
    interp_truth,
    latched_kinds,
    phase_spans,
    recomputed_poses,
)
from liveris.kernel.ris import SOLVERS, ChannelModel, RisSettings, solve_exact
from schemas.base import SchemaError
from schemas.messages import UavState, hex_to_bits
from services.predictor.core import PredictorConfig

# Where a pattern's loss cannot be measured (its |h_eff| is 0): counted as this.
MAX_LOSS_DB = 200.0
SEGMENT_ALL = "all"


@dataclass(frozen=True, slots=True)
class Board:
    """Patterns as they were latched: bits[k] from t_ns[k] until t_ns[k + 1]. Before
    the first, the board holds its boot state, all off."""

    t_ns: np.ndarray  # (K,) int64, increasing
    bits: np.ndarray  # (K, M) bool

    def __post_init__(self) -> None:
        if self.bits.ndim != 2 or len(self.t_ns) != len(self.bits):
            raise ValueError("Board: one row of bits per latch time")

    @classmethod
    def constant(cls, bits: np.ndarray) -> Board:
        """A pattern held from the beginning of time (static, off)."""
        return cls(np.array([-(2**62)], dtype=np.int64), np.asarray(bits, dtype=bool)[None, :])

    def at(self, t_ns: np.ndarray) -> np.ndarray:
        """The index of the pattern on the board at each time; -1: the boot state."""
        return np.searchsorted(self.t_ns, np.asarray(t_ns, dtype=np.int64), side="right") - 1


@dataclass(frozen=True, slots=True)
class Truth:
    """The RIS centre's true pose (NWU) at each evaluated instant."""

    t_ns: np.ndarray  # (N,) int64
    position_nwu_m: np.ndarray  # (N, 3)
    attitude_nwu_rad: np.ndarray  # (N, 3)


def loss_db(
    channel: ChannelModel,
    amplitude_180: float,
    truth: Truth,
    boards: Mapping[str, Board],
    valid: Mapping[str, np.ndarray] | None = None,
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """(loss per board, the optimum's |h_eff| in dB) at every instant of the truth.
    Instants before a board's first pattern are NaN, and so are those ``valid[name]``
    (bool per instant) leaves out: the pattern flown in alternation is the off-state
    half the time, by design."""
    n = len(truth.t_ns)
    m = channel.geometry.n_elements
    index = {name: b.at(truth.t_ns) for name, b in boards.items()}
    out = {name: np.full(n, np.nan) for name in boards}
    opt_db = np.full(n, np.nan)
    off = np.zeros(m, dtype=bool)
    for j in range(n):
        h = channel.cascaded(tuple(truth.position_nwu_m[j]), tuple(truth.attitude_nwu_rad[j]))
        best = abs(solve_exact(h, amplitude_180).h_eff)
        if best == 0:
            continue
        opt_db[j] = 20 * math.log10(best)
        total = h.sum()
        for name, board in boards.items():
            k = index[name][j]
            bits = board.bits[k] if k >= 0 else off
            value = abs(total - (1 + amplitude_180) * h[bits].sum())
            out[name][j] = opt_db[j] - 20 * math.log10(value) if value > 0 else MAX_LOSS_DB
    for name, idx in index.items():
        out[name][idx < 0] = np.nan  # before the board's first pattern: nothing to judge
    if valid:
        for name, mask in valid.items():
            out[name][~np.asarray(mask, dtype=bool)] = np.nan
    return out, opt_db


Segment = tuple[int, int, str]  # [start_ns, end_ns), name


def summarize(
    t_ns: np.ndarray, losses: Mapping[str, np.ndarray], segments: Sequence[Segment]
) -> dict[str, dict[str, dict[str, float | int | None]]]:
    """Per method and segment (and ``all``): mean, p95 and max dB, and the instants."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    spans: list[tuple[str, np.ndarray]] = [(SEGMENT_ALL, np.ones(len(t_ns), dtype=bool))]
    for a, b, name in segments:
        mask = (t_ns >= a) & (t_ns < b)
        if mask.any():
            spans.append((name, mask))
    out: dict[str, dict[str, dict[str, float | int | None]]] = {}
    for method, values in losses.items():
        out[method] = {}
        for name, mask in spans:
            v = values[mask]
            v = v[np.isfinite(v)]
            if name in out[method]:  # a phase flown twice (two hovers): both together
                v = np.concatenate([v, out[method][name].pop("_values")])  # type: ignore[arg-type]
            out[method][name] = _stats(v)
    for method in out:
        for stats in out[method].values():
            stats.pop("_values", None)
    return out


def _stats(v: np.ndarray) -> dict:
    if len(v) == 0:
        return {"n": 0, "mean_db": None, "p95_db": None, "max_db": None, "_values": v}
    return {
        "n": len(v),
        "mean_db": float(v.mean()),
        "p95_db": float(np.percentile(v, 95)),
        "max_db": float(v.max()),
        "_values": v,
    }


# --- a recording's tracking loss ----------------------------------------------------------
# Without VNA sweeps, the truth is evaluated on this grid.
GRID_NS = 5_000_000
METHODS = ("flown", "forward", "last_ekf", "static", "off")
METHOD_TITLE = {
    "flown": "as flown",
    "forward": "Forward Propagation",
    "last_ekf": "Last EKF Est.",
    "static": "static",
    "off": "off",
}


def recomputed_board(
    states: Sequence[UavState],
    method: str,
    ris: RisSettings,
    t_pred_s: float,
    latch_ns: Mapping[int, int],
    default_delay_ns: int | None = None,
    config: PredictorConfig | None = None,
) -> Board | None:
    """The patterns ``method`` would have put on the board: predicted from each state
    (the predictor core, bias estimation included, as eval's tables), solved as the
    optimizer solves (``ris.solver``), latched when the flown pattern from the same
    state was (its measured source-to-latch delay, ``latch_ns`` by seq), else
    ``default_delay_ns`` after the state (the median measured, else t_pred)."""
    if not states:
        return None
    channel = ChannelModel(ris.geometry, ris.link())
    solve = SOLVERS[ris.solver]
    amp = ris.geometry.amplitude_180
    config = config or PredictorConfig(t_pred_s=t_pred_s)
    if default_delay_ns is None:
        default_delay_ns = (
            int(np.median(list(latch_ns.values()))) if latch_ns else round(t_pred_s * 1e9)
        )
    times, rows = [], []
    for st, poses in recomputed_poses(states, t_pred_s, config, (method,)):
        pose = poses[method]
        h = channel.cascaded(pose.position_nwu_m, pose.attitude_nwu_rad)
        rows.append(solve(h, amp).bits)
        times.append(st.t_ref_ns + latch_ns.get(st.seq, default_delay_ns))
    if not times:
        return None
    t = np.array(times, dtype=np.int64)
    order = np.argsort(t, kind="stable")
    return Board(t[order], np.array(rows, dtype=bool)[order])


def recording_tracking(
    rec: Any,
    ris: RisSettings,
    t_pred_s: float,
    window: tuple[int, int],
    config: PredictorConfig | None = None,
) -> dict[str, Any] | None:
    """Tracking loss of a recording with motion capture: at each VNA sweep inside the
    window (else every GRID_NS), per method and flight phase. ``flown`` is the pattern
    that was latched, counted only while the optimum was on the board (alternation puts
    the off-state there half the time, by design); ``forward`` and ``last_ekf`` are
    recomputed from uav/state; ``static`` and ``off`` are held throughout."""
    if not rec.mcs or not rec.states:
        return None
    lo = max(window[0], rec.mcs[0].t_ns)
    hi = min(window[1], rec.mcs[-1].t_ns)
    if rec.vna:
        t = np.array([v.t_ns for v in rec.vna if lo <= v.t_ns <= hi], dtype=np.int64)
    else:
        t = np.arange(lo, hi, GRID_NS, dtype=np.int64)
    gaps = excluded_gaps(rec)
    if gaps and len(t):
        t = t[~inside_gaps(t, gaps)]
    if len(t) == 0:
        return None
    pos, att = interp_truth(rec.mcs, t)
    truth = Truth(t, pos, att)
    m = ris.geometry.n_elements
    boards: dict[str, Board] = {}
    valid: dict[str, np.ndarray] = {}
    notes: list[str] = []
    if rec.latched:
        lt = np.array([x.t_ns for x in rec.latched], dtype=np.int64)
        try:
            bits = np.array(
                [[c == "1" for c in hex_to_bits(x.hex, m)] for x in rec.latched], dtype=bool
            )
        except (ValueError, SchemaError):
            bits = None
            notes.append(
                f"the latched patterns do not fit the [ris] geometry's {m} elements: "
                "as flown left out"
            )
        if bits is not None:
            order = np.argsort(lt, kind="stable")
            boards["flown"] = Board(lt[order], bits[order])
            kinds = latched_kinds(rec)
            optimal = np.array(
                [k == "optimal" and mode != "alternate" for k, mode in kinds], dtype=bool
            )[order]
            idx = boards["flown"].at(t)
            valid["flown"] = (idx >= 0) & optimal[np.maximum(idx, 0)]
    latch_ns = {
        a.seq: a.delay_ns
        for a in rec.applied
        if a.delay_ns is not None and a.source == "config" and 0 <= a.delay_ns < 10**9
    }
    for method in ("forward", "last_ekf"):
        board = recomputed_board(rec.states, method, ris, t_pred_s, latch_ns, config=config)
        if board is not None:
            boards[method] = board
    boards["static"] = Board.constant(ris.static_bits())
    boards["off"] = Board.constant(np.zeros(m, dtype=bool))
    channel = ChannelModel(ris.geometry, ris.link())
    losses, opt_db = loss_db(channel, ris.geometry.amplitude_180, truth, boards, valid)
    segments = phase_spans(rec.phases, int(t[-1]) + 1)
    return {
        "t_ns": t,
        "loss_db": losses,
        "optimum_db": opt_db,
        "segments": segments,
        "summary": summarize(t, losses, segments),
        "at": "VNA sweeps" if rec.vna else f"every {GRID_NS / 1e6:g} ms",
        "notes": notes,
    }
