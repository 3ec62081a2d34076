"""Post-flight figures from a recording (the paper's two tables). No zenoh.

Prediction accuracy: both methods are recomputed from the recorded ``uav/state`` by
the predictor core (bias estimation included, in recording order), and compared with
the motion-capture truth interpolated to each prediction's target time: per-axis
absolute attitude error (rad) and Euclidean position error (cm), average and maximum.

Link quality: each ``vna/s21`` sample is labelled by the pattern the board had
latched at that time (``ris/latched``) and what that pattern was (``ris/applied``:
optimal, off or static). In alternation the gain of each optimal sample is its S21
minus the S21 of the off sample that follows it (the paper's S21_opt - S21_off).
"""

from __future__ import annotations

import bisect
import itertools
import json
import math
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from liveris.analysis.gaps import silences
from liveris.analysis.provenance import Provenance
from liveris.kernel.mcap_io import Salvage, read_recording
from liveris.kernel.progress import ReadProgress
from schemas import keys
from schemas.base import TIME_MAX_NS
from schemas.messages import McsPose, RisApplied, RisLatched, RisPose, UavState, VnaS21
from services.optimizer.service import parse_mode
from services.predictor.core import (
    DEFAULT_T_PRED_S,
    Predictor,
    PredictorConfig,
    propagate,
    stale_part,
)

# The paper's names of the two methods, in its tables and figures.
METHOD_TITLE = {"forward": "Forward Propagation", "last_ekf": "Last EKF Est."}

SIM_PHASE = keys.SIM_PHASE


@dataclass
class Recording:
    states: list[UavState]
    poses: list[RisPose]
    mcs: list[McsPose]
    vna: list[VnaS21]
    latched: list[RisLatched]
    applied: list[RisApplied]
    phases: list[tuple[int, str]]  # (t_ns, phase) of a simulated flight
    modes: list[tuple[int, str]]  # (log time ns, mode) of ris/mode puts
    counts: dict[str, int]
    sim_boot_ns: int | None = None  # local time of a simulated flight controller's boot
    skipped: dict[str, int] = field(default_factory=dict)  # malformed samples per topic
    skip_reasons: dict[str, str] = field(default_factory=dict)  # the first, per topic
    salvage: Salvage | None = None  # what reading the file found wrong with it
    provenance: Provenance = field(default_factory=Provenance)  # its metadata records

    def skip(self, topic: str, reason: str) -> None:
        self.skipped[topic] = self.skipped.get(topic, 0) + 1
        self.skip_reasons.setdefault(topic, reason)

    @property
    def metadata(self) -> dict[str, Mapping[str, str]]:
        """The first metadata record of each name."""
        return self.provenance.by_name()


def _time(obj: dict, name: str) -> int:
    value = obj.get(name)
    if type(value) is not int or not 0 <= value <= TIME_MAX_NS:  # as the schemas bound times
        raise ValueError(f"{name}: expected a time in ns, got {str(value)[:40]}")
    return value


def _phase(payload: bytes) -> tuple[int, str, int | None]:
    """(t_ns, phase, boot_ns) of a sim/phase sample; ValueError if it is not one."""
    obj = json.loads(payload)
    if not isinstance(obj, dict) or not isinstance(obj.get("phase"), str):
        raise ValueError("expected an object with a phase")
    return _time(obj, "t_ns"), obj["phase"], _time(obj, "boot_ns") if "boot_ns" in obj else None


def load(path: str | Path, progress: bool = False) -> Recording:
    """A recording's samples by topic, the file read leniently (``salvage`` says what was
    damaged) and each malformed sample skipped and counted (``skipped``)."""
    rec = Recording([], [], [], [], [], [], [], [], {})
    decoders: dict[str, Any] = {
        keys.UAV_STATE: (UavState, rec.states),
        keys.MCS_POSE: (McsPose, rec.mcs),
        keys.RIS_POSE_PRED: (RisPose, rec.poses),
        keys.VNA_S21: (VnaS21, rec.vna),
        keys.RIS_LATCHED: (RisLatched, rec.latched),
        keys.RIS_APPLIED: (RisApplied, rec.applied),
    }
    bar = ReadProgress(Path(path).name) if progress else None
    records: list[tuple[str, dict[str, str]]] = []
    messages, rec.salvage = read_recording(path, progress=bar, metadata=records)
    rec.provenance = Provenance.of(records)
    if bar is not None:
        bar.clear()
    for m in messages:
        rec.counts[m.topic] = rec.counts.get(m.topic, 0) + 1
        try:
            if m.topic in decoders:
                cls, out = decoders[m.topic]
                out.append(cls.decode(m.payload))
            elif m.topic == SIM_PHASE:
                t_ns, phase, boot_ns = _phase(m.payload)
                rec.phases.append((t_ns, phase))
                if boot_ns is not None:
                    rec.sim_boot_ns = boot_ns
            elif m.topic == keys.RIS_MODE:
                rec.modes.append((m.log_time_ns, parse_mode(m.payload)))
        except (ValueError, RecursionError) as exc:  # SchemaError, bad JSON, bad UTF-8
            reason = str(exc) if not isinstance(exc, RecursionError) else "nested too deep"
            rec.skip(m.topic, reason[:120])
    _drop_far_times(rec)
    return rec


# A sample this far from the median time of its topic belongs to no flight (a
# publisher's bad clock, a forged value): one state stamped 2**62 ns made the flight
# -4.6e9 s long. A week, or ten times the spread of the topic's middle half for a
# recording longer than that: a 12 h bound dropped data of a 25 h recording and a boot
# latch 13 h before the flight.
MAX_FROM_MEDIAN_S = 7 * 86400.0


def _drop_far_times(rec: Recording) -> None:
    series: list[tuple[str, list, Any]] = [
        (keys.UAV_STATE, rec.states, lambda s: s.t_ref_ns),
        (keys.RIS_POSE_PRED, rec.poses, lambda p: p.t_target_ns),
        (keys.MCS_POSE, rec.mcs, lambda m: m.t_ns),
        (keys.VNA_S21, rec.vna, lambda v: v.t_ns),
        (keys.RIS_LATCHED, rec.latched, lambda x: x.t_ns),
        (keys.RIS_APPLIED, rec.applied, lambda a: a.t_applied_ns),
    ]
    bound_ns = round(MAX_FROM_MEDIAN_S * 1e9)
    for topic, items, time_of in series:
        if not items:
            continue
        times = np.array([time_of(x) for x in items], dtype=np.int64)
        q1, median, q3 = (int(q) for q in np.percentile(times, [25, 50, 75]))
        far = np.abs(times - median) > max(bound_ns, 10 * (q3 - q1))
        if far.any():
            items[:] = [x for x, f in zip(items, far, strict=True) if not f]
            for _ in range(int(far.sum())):
                rec.skip(topic, "a time days from the rest of its topic's")


def phase_spans(phases: Sequence[tuple[int, str]], end_ns: int) -> list[tuple[int, int, str]]:
    """(start_ns, end_ns, phase) of each flight phase: from its sim/phase sample to the
    next one's, the last one to end_ns; phases starting after end_ns are left out."""
    ordered = sorted(phases)
    ends = [t for t, _ in ordered[1:]] + [end_ns] if ordered else []
    return [
        (t, min(e, end_ns), name) for (t, name), e in zip(ordered, ends, strict=True) if t < end_ns
    ]


def hover_window(rec: Recording, margin_s: float = 2.0) -> tuple[int, int] | None:
    """The hover phase of a simulated flight, less a settling margin at its start."""
    start = next((t for t, p in rec.phases if p == "hover"), None)
    end = next((t for t, p in rec.phases if p == "descend"), None)
    if start is None:
        return None
    if end is None:
        end = rec.mcs[-1].t_ns if rec.mcs else start
    return start + round(margin_s * 1e9), end


def trimmed_window(rec: Recording, skip_start_s: float, skip_end_s: float) -> tuple[int, int]:
    """The paper's evaluation window: the recording less its first and last seconds."""
    t0, t1 = rec.states[0].t_ref_ns, rec.states[-1].t_ref_ns
    return t0 + round(skip_start_s * 1e9), t1 - round(skip_end_s * 1e9)


Gap = tuple[int, int]  # (t_ns of the last sample before, t_ns of the first after)


def find_gaps(t_ns: Iterable[int]) -> list[Gap]:
    """The silences of one stream, in time order (analysis/gaps.py: interpolating across
    one invents data; a 10.8 s gap in a descent read as a 168 cm prediction error)."""
    t = np.sort(np.fromiter(t_ns, dtype=np.int64))
    _, at = silences(t)
    return [(int(t[i]), int(t[i + 1])) for i in at]


# The streams whose silences matter, with each sample's own time.
GAP_STREAMS: tuple[tuple[str, str], ...] = (
    (keys.UAV_STATE, "states"),
    (keys.MCS_POSE, "mcs"),
    (keys.VNA_S21, "vna"),
)


def _sample_time(x: Any) -> int:
    return x.t_ref_ns if isinstance(x, UavState) else x.t_ns


def stream_gaps(rec: Recording) -> dict[str, list[Gap]]:
    """The gaps of every periodic stream of the recording, by topic (empty: none)."""
    out = {}
    for topic, attr in GAP_STREAMS:
        gaps = find_gaps(_sample_time(x) for x in getattr(rec, attr))
        if gaps:
            out[topic] = gaps
    return out


def inside_gaps(t_ns: np.ndarray, gaps: Iterable[Gap]) -> np.ndarray:
    """Which times fall strictly inside one of the gaps."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    mask = np.zeros(len(t_ns), dtype=bool)
    for a, b in gaps:
        mask |= (t_ns > a) & (t_ns < b)
    return mask


def interp_truth(mcs: list[McsPose], t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    tm = np.array([m.t_ns for m in mcs], dtype=np.int64)
    P = np.array([m.position_nwu_m for m in mcs])
    E = np.array([m.attitude_nwu_rad for m in mcs])
    E[:, 2] = np.unwrap(E[:, 2])
    x = (t_ns - tm[0]).astype(float)
    xs = (tm - tm[0]).astype(float)
    pos = np.column_stack([np.interp(x, xs, P[:, i]) for i in range(3)])
    att = np.column_stack([np.interp(x, xs, E[:, i]) for i in range(3)])
    return pos, att


PredRow = tuple[int, tuple[float, float, float], tuple[float, float, float]]


def predictions(
    rec: Recording,
    window: tuple[int, int],
    t_pred_s: float = DEFAULT_T_PRED_S,
    config: PredictorConfig | None = None,
) -> dict[str, list[PredRow]]:
    """(t_target_ns, position_nwu_m, attitude_nwu_rad) per method inside the window.

    The method the recording carries on ris/pose_pred is taken as flown; the other
    is recomputed from uav/state by the predictor core (bias estimation included).
    """
    config = config or PredictorConfig(t_pred_s=t_pred_s)
    rows: dict[str, list[PredRow]] = {"forward": [], "last_ekf": []}
    for p in rec.poses:
        if window[0] <= p.t_target_ns <= window[1]:
            rows[p.method].append((p.t_target_ns, p.position_nwu_m, p.attitude_nwu_rad))
    missing = [m for m, r in rows.items() if not r]
    if missing and rec.states:
        methods = ("forward", "last_ekf") if "last_ekf" in missing else ("forward",)

        def skip(reason: str) -> None:
            rec.skip(keys.UAV_STATE, reason[:120])

        for _, poses in recomputed_poses(rec.states, t_pred_s, config, methods, skip):
            if not window[0] <= poses["forward"].t_target_ns <= window[1]:
                continue
            for method in missing:
                p = poses[method]
                rows[method].append((p.t_target_ns, p.position_nwu_m, p.attitude_nwu_rad))
    return rows


def recomputed_poses(
    states: Iterable[UavState],
    t_pred_s: float,
    config: PredictorConfig,
    methods: Sequence[str] = ("forward", "last_ekf"),
    skip: Callable[[str], None] | None = None,
) -> Iterator[tuple[UavState, dict[str, RisPose]]]:
    """Each state's pose per method, as the predictor makes them in flight: a state it
    refuses (a stale part) gives none, nor a bias sample; ``forward`` steps the bias
    estimator over every state used. ``skip`` hears why a state gave none."""
    predictor = Predictor(config)
    max_age_ns = round(config.max_part_age_s * 1e9)
    for st in states:
        if (stale := stale_part(st, max_age_ns)) is not None:
            if skip is not None:
                skip(f"refused by the predictor: {stale.text}")
            continue
        try:
            poses = {}
            if "forward" in methods:
                poses["forward"] = predictor.step(st, t_pred_s)
            if "last_ekf" in methods:
                poses["last_ekf"] = propagate(st, t_pred_s, "last_ekf", config.lever_arm_frd_m)
        except ValueError as exc:  # SchemaError: a time so late its target is no time
            if skip is not None:
                skip(f"no prediction: {exc}")
            continue
        yield st, poses


def truth_series(
    rec: Recording, config: PredictorConfig | None = None
) -> tuple[list[McsPose], str]:
    """Motion capture when recorded; else the EKF's own RIS pose (a consistency check)."""
    if rec.mcs:
        return rec.mcs, "motion capture"
    config = config or PredictorConfig()
    out = []
    for st in rec.states:
        p = propagate(st, 0.0, "last_ekf", config.lever_arm_frd_m)
        out.append(
            McsPose(
                t_ns=st.t_ref_ns,
                position_nwu_m=p.position_nwu_m,
                attitude_nwu_rad=p.attitude_nwu_rad,
            )
        )
    return out, "EKF (no motion capture in the recording)"


def error_metrics(
    rows: list[PredRow], truth: list[McsPose], exclude: Iterable[Gap] = ()
) -> tuple[dict[str, float], dict]:
    """The paper's absolute errors; also the per-sample series for figures. Targets
    inside an ``exclude`` gap (of the truth, or of the states it was predicted from)
    are left out and counted (``n_in_gaps``): the truth there is interpolation."""
    t_lo, t_hi = truth[0].t_ns, truth[-1].t_ns
    rows = [x for x in rows if t_lo <= x[0] <= t_hi]
    gaps = list(exclude)
    in_gaps = 0
    if gaps and rows:
        bad = inside_gaps(np.array([x[0] for x in rows], dtype=np.int64), gaps)
        in_gaps = int(bad.sum())
        rows = [x for x, b in zip(rows, bad, strict=True) if not b]
    if not rows:
        return {}, {}
    t = np.array([x[0] for x in rows], dtype=np.int64)
    pos_true, att_true = interp_truth(truth, t)
    pos = np.array([x[1] for x in rows])
    att = np.array([x[2] for x in rows])
    d_att = np.abs((att - att_true + math.pi) % (2 * math.pi) - math.pi)
    d_pos = np.linalg.norm(pos - pos_true, axis=1) * 100
    metrics = {
        "n": len(rows),
        "n_in_gaps": in_gaps,
        "pos_err_avg_cm": float(d_pos.mean()),
        "pos_err_max_cm": float(d_pos.max()),
        "roll_err_avg_rad": float(d_att[:, 0].mean()),
        "pitch_err_avg_rad": float(d_att[:, 1].mean()),
        "yaw_err_avg_rad": float(d_att[:, 2].mean()),
        "roll_err_max_rad": float(d_att[:, 0].max()),
        "pitch_err_max_rad": float(d_att[:, 1].max()),
        "yaw_err_max_rad": float(d_att[:, 2].max()),
    }
    series = {
        "t_ns": t,
        "pos": pos,
        "att": att,
        "pos_true": pos_true,
        "att_true": att_true,
        "pos_err_cm": d_pos,
        "att_err_rad": d_att,
    }
    return metrics, series


def prediction_errors(
    rec: Recording,
    window: tuple[int, int],
    t_pred_s: float = DEFAULT_T_PRED_S,
    config: PredictorConfig | None = None,
) -> dict[str, dict[str, float]]:
    truth, _ = truth_series(rec, config)
    if not truth:
        return {}
    out = {}
    exclude = excluded_gaps(rec)
    for method, rows in predictions(rec, window, t_pred_s, config).items():
        metrics, _ = error_metrics(rows, truth, exclude)
        if metrics:
            out[method] = metrics
    return out


# After the flight controller's link comes back, its first states are what queued in
# the meantime, stamped on arrival: positions up to 1.8 s old read as fresh. Left out
# with the gap, as the paper's tables are of a link that works.
LINK_SETTLE_S = 1.0


def excluded_gaps(rec: Recording) -> list[Gap]:
    """The spans prediction errors leave out: the truth's gaps, and the states' with
    LINK_SETTLE_S after each."""
    gaps = stream_gaps(rec)
    settle = round(LINK_SETTLE_S * 1e9)
    return gaps.get(keys.MCS_POSE, []) + [(a, b + settle) for a, b in gaps.get(keys.UAV_STATE, [])]


def longest_unbroken(rec: Recording) -> tuple[int, int] | None:
    """The longest span in which neither the states nor the truth has a gap: what a
    correlation of the two may use (across a gap it correlates an interpolation)."""
    if not rec.states:
        return None
    lo = rec.states[0].t_ref_ns
    hi = rec.states[-1].t_ref_ns
    if rec.mcs:
        lo, hi = max(lo, rec.mcs[0].t_ns), min(hi, rec.mcs[-1].t_ns)
    edges = [lo]
    for a, b in sorted(excluded_gaps(rec)):
        if lo < b and a < hi:
            edges += [max(a, lo), min(b, hi)]
    edges.append(hi)
    spans = [(edges[i], edges[i + 1]) for i in range(0, len(edges) - 1, 2)]
    best = max(spans, key=lambda x: x[1] - x[0])
    return best if best[1] > best[0] else None


def latched_kinds(rec: Recording) -> list[tuple[str | None, str | None]]:
    """(kind, mode) of each latched pattern: from the ris/applied whose #OK followed
    that latch (the board latches, then answers), not from the pattern's bits, which
    can mean different things at different times (static = optimal near the target)."""
    applied = sorted(rec.applied, key=lambda a: a.t_applied_ns)
    ta = [a.t_applied_ns for a in applied]
    out = []
    for lat in rec.latched:
        kind = mode = None
        i = bisect.bisect_left(ta, lat.t_ns)
        for a in applied[i : i + 3]:
            if a.hex == lat.hex and a.t_applied_ns - lat.t_ns < 100_000_000:
                kind = a.kind or ("fallback" if a.source == "fallback" else None)
                mode = a.mode
                break
        if set(lat.hex) == {"0"} and kind in (None, "fallback"):
            kind = "off"  # an optimum that is all zeros says so (kind optimal)
        out.append((kind, mode))
    return out


def label_vna(rec: Recording) -> list[tuple[VnaS21, str | None, str | None]]:
    """(sample, kind, mode) of the pattern latched when each sweep was taken."""
    kinds = latched_kinds(rec)
    lt = [x.t_ns for x in rec.latched]
    out = []
    for v in rec.vna:
        i = bisect.bisect_right(lt, v.t_ns) - 1
        out.append((v, "off", None) if i < 0 else (v, *kinds[i]))  # boots all off
    return out


def s21_summary(rec: Recording, window: tuple[int, int]) -> dict[str, float | int | None]:
    labelled = [x for x in label_vna(rec) if window[0] <= x[0].t_ns <= window[1]]
    active = [v.s21_db for v, kind, mode in labelled if mode == "active" and kind == "optimal"]
    static = [v.s21_db for v, kind, mode in labelled if kind == "static"]
    off = [v.s21_db for v, kind, _ in labelled if kind == "off"]
    gains = []
    alt = [(v, kind) for v, kind, mode in labelled if mode == "alternate" or kind == "off"]
    for (v, kind), (v2, kind2) in itertools.pairwise(alt):
        if kind == "optimal" and kind2 == "off" and v2.t_ns - v.t_ns < 50_000_000:
            gains.append(v.s21_db - v2.s21_db)

    def mean(x: Iterable[float]) -> float | None:
        x = list(x)
        return float(np.mean(x)) if x else None

    return {
        "avg_db": mean(active) if active else mean(static),
        "active_avg_db": mean(active),
        "static_avg_db": mean(static),
        "off_avg_db": mean(off),
        "gain_avg_db": mean(gains),
        "gain_max_db": float(max(gains)) if gains else None,
        "n_active": len(active),
        "n_off": len(off),
        "n_gain_pairs": len(gains),
    }
