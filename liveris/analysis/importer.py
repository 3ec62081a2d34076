"""``liveris import``: a recording from what a lab has, read by one reader a format
(``liveris.analysis.sources``: ``--bin`` DataFlash, ``--mcs`` motion capture, ``--vna``
CSV or Touchstone, ``--ris-log`` the RIS controller's patterns) and written on one clock.

Clocks: the recording runs on the RIS log's clock when there is one, else on the
motion capture's, else on the flight controller's. The flight controller is aligned
to the motion capture by its gyro against the motion capture's attitude rates (or by
positions, ``--fc-align``), the VNA to the RIS log by the deliberate optimal/off
switching; offsets that no signal ties together are taken
from ``--mcs-offset-s`` / ``--vna-offset-s`` (default 0: the same clock).
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from liveris.analysis.sources import SourceFormatError
from liveris.analysis.sources.dataflash_states import (
    GYRO_FILTER_PARAM,
    StateColumns,
    read_bin_log,
)
from liveris.analysis.sources.mocap import read_mcs
from liveris.analysis.sources.ris_log import read_ris_log
from liveris.analysis.sources.vna import VnaSample, read_vna
from liveris.analysis.sync import (
    DRIFT_WARN_PPM,
    position_offset,
    rate_offset,
    switching_offset,
)
from liveris.kernel.mcap_io import FlightWriter, create_new
from liveris.kernel.progress import PhaseProgress
from schemas.base import NS_PER_S as S
from schemas.base import TIME_MAX_NS, SchemaError
from schemas.messages import McsPose, RisApplied, RisLatched, VnaS21


@dataclass
class Imported:
    states: StateColumns = field(default_factory=lambda: StateColumns.empty())
    mcs: list[McsPose] = field(default_factory=list)
    vna: list[VnaS21] = field(default_factory=list)
    latched: list[RisLatched] = field(default_factory=list)
    applied: list[RisApplied] = field(default_factory=list)
    offsets_ms: dict[str, float] = field(default_factory=dict)
    # How the flight controller's clock was put on the motion capture's (written as
    # metadata: eval warns when a prediction-error table rests on an automatic one).
    fc_alignment: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)  # damage read past, for stderr


# --- alignment ------------------------------------------------------------------------------
def _vna_message(v: VnaSample, offset_ns: int) -> VnaS21:
    try:
        return VnaS21(t_ns=v.t_ns + offset_ns, s21_db=v.s21_db)
    except SchemaError as exc:
        raise SourceFormatError(
            f"--vna: a sweep at {v.t_ns / S:.3f} s is at {(v.t_ns + offset_ns) / S:.3f} s after "
            f"the clock offset: {exc}"
        ) from None


def _shift(msgs: list[Any], offset_ns: int, *fields: str) -> list[Any]:
    out = []
    for m in msgs:
        d = m.to_dict()
        for f in fields:
            if d.get(f) is not None:
                d[f] += offset_ns
        out.append(type(m).from_dict(d))
    return out


# ArduPilot's low-pass on the logged gyro's default (Copter 4.x), for a log that does
# not record it.
DEFAULT_GYRO_FILTER_HZ = 20.0
FC_ALIGNMENTS = ("rates", "position")
# Below this the rates do not match at any offset: a wrong file, or no flight in it.
MIN_RATE_PEAK = 0.5


def _align_fc(
    columns: StateColumns,
    gyro: tuple[np.ndarray, np.ndarray],
    mcs: list[McsPose],
    how: str,
    gyro_filter_hz: float,
) -> tuple[int, dict[str, str]]:
    """The offset that puts the flight controller's times on the motion capture's, and
    what it rests on. ``rates`` (the default) correlates the gyro with the motion
    capture's differentiated attitude, which the EKF's lag does not shift; ``position``
    correlates positions, which absorbs that lag into the offset (docs/lab-data.md)."""
    if how == "position":
        states = list(columns)  # the old way, kept for comparison: objects are fine here
        span_s = max(1.0, (states[-1].t_ref_ns - states[0].t_ref_ns) / S / 2)
        try:
            found = position_offset(states, mcs, max_lag_s=min(span_s, 30.0))
        except ValueError as exc:
            raise SourceFormatError(
                f"cannot align --bin to --mcs ({exc}); give --fc-offset-s"
            ) from None
        return int(found.offset_ns), {
            "fc_alignment": "positions (absorbs the EKF's lag)",
            "fc_alignment_peak": f"{found.peak:.3f}",
        }
    try:
        al = rate_offset(
            gyro[0],
            gyro[1],
            np.array([m.t_ns for m in mcs], dtype=np.int64),
            np.array([m.attitude_nwu_rad for m in mcs]),
            gyro_filter_hz=gyro_filter_hz or None,  # INS_GYRO_FILTER 0: no filter
        )
    except ValueError as exc:
        raise SourceFormatError(
            f"cannot align --bin to --mcs ({exc}); give --fc-offset-s"
        ) from None
    if al.peak < MIN_RATE_PEAK:
        raise SourceFormatError(
            f"cannot align --bin to --mcs: the gyro matches the motion capture's rates at "
            f"{al.peak:.2f} at best (a different flight?); give --fc-offset-s"
        )
    out = {
        "fc_alignment": "angular rates",
        "fc_alignment_peak": f"{al.peak:.3f}",
        "fc_alignment_segments": str(al.segments),
        "gyro_filter_hz": f"{gyro_filter_hz:g}",  # 0: none
    }
    if al.uncertainty_ns >= 0:
        out["fc_alignment_uncertainty_ms"] = f"{al.uncertainty_ns / 1e6:.3f}"
    if math.isfinite(al.drift_ppm):
        out["fc_clock_drift_ppm"] = f"{al.drift_ppm:.1f}"
        out["fc_clock_drift_sigma_ppm"] = f"{al.drift_sigma_ppm:.1f}"
    return al.offset_ns, out


def build(
    bin_path: str | None,
    mcs_path: str | None,
    vna_paths: Sequence[str] | None,
    ris_log: str | None,
    *,
    mcs_tracks: str = "body",
    mcs_offset_s: float = 0.0,
    vna_offset_s: float = 0.0,
    fc_offset_s: float | None = None,
    vna_period_s: float = 0.02,
    ris_elements: int = 120,
    fc_align: str = "rates",
    gyro_filter_hz: float | None = None,
    progress: PhaseProgress | None = None,
) -> Imported:
    imp = Imported()
    if ris_log:
        imp.latched, imp.applied = read_ris_log(ris_log, ris_elements)
    if mcs_path:
        # On the RIS log's clock if there is one (offset given), else the mocap is master.
        mcs = read_mcs(mcs_path, mcs_tracks)
        imp.mcs = _shift(mcs, round(mcs_offset_s * S), "t_ns") if ris_log else mcs
        if ris_log:
            imp.offsets_ms["mcs"] = mcs_offset_s * 1e3
    if bin_path:
        update = progress.phase(f"read {Path(bin_path).name}") if progress else None
        states, damage, t_imu, gyro, params, left_out = read_bin_log(bin_path, update)
        if damage or left_out:
            parts = [damage.describe()] if damage else []
            parts += [f"left out {n} {why}" for why, n in left_out.items()]
            imp.warnings.append(f"{bin_path}: read past damage: {'; '.join(parts)}")
        if fc_offset_s is not None:
            off = round(fc_offset_s * S)
            imp.fc_alignment = {"fc_alignment": "given (--fc-offset-s)"}
        elif imp.mcs:
            if fc_align not in FC_ALIGNMENTS:
                raise SourceFormatError(f"fc_align: one of {', '.join(FC_ALIGNMENTS)}")
            if gyro_filter_hz is None and fc_align == "rates":
                gyro_filter_hz = params.get(GYRO_FILTER_PARAM)
                if gyro_filter_hz is None:
                    gyro_filter_hz = DEFAULT_GYRO_FILTER_HZ
                    imp.warnings.append(
                        f"{bin_path}: no {GYRO_FILTER_PARAM} in the log: the gyro's low-pass "
                        f"taken as ArduPilot's default {DEFAULT_GYRO_FILTER_HZ:g} Hz; at another "
                        "cut-off the offset is off by the difference of their delays (40 Hz: "
                        "5.6 ms): give --gyro-filter-hz"
                    )
            off, imp.fc_alignment = _align_fc(
                states, (t_imu, gyro), imp.mcs, fc_align, gyro_filter_hz or 0.0
            )
            drift = float(imp.fc_alignment.get("fc_clock_drift_ppm", "nan"))
            sigma = float(imp.fc_alignment.get("fc_clock_drift_sigma_ppm", "nan"))
            if abs(drift) > max(DRIFT_WARN_PPM, 3 * sigma):
                span_s = (int(states.t_fc_ns[-1]) - int(states.t_fc_ns[0])) / S
                imp.warnings.append(
                    f"--bin and --mcs: their clocks drift apart by {drift:.0f} ppm: the one "
                    f"offset is off by about {abs(drift) * 1e-3 * span_s / 2:.1f} ms at either "
                    "end of the log; import its parts with --fc-offset-s each"
                )
        else:
            off = 0
        imp.states = states.shifted(off)
        imp.offsets_ms["fc"] = (
            float(np.median(off)) / 1e6 if not isinstance(off, int) else off / 1e6
        )
    if vna_paths:
        vna = read_vna(vna_paths, period_s=vna_period_s)
        if imp.latched:
            try:
                lag_s = max(2.0, abs(vna_offset_s) + 2.0)
                off = switching_offset(imp.latched, vna, max_lag_s=lag_s).offset_ns
            except ValueError as exc:
                raise SourceFormatError(f"cannot align --vna to --ris-log ({exc})") from None
        else:
            off = round(vna_offset_s * S)
        imp.vna = [_vna_message(v, off) for v in vna]
        imp.offsets_ms["vna"] = off / 1e6
    return imp


def write(
    imp: Imported,
    out: str | Path,
    metadata: dict[str, str],
    progress: PhaseProgress | None = None,
) -> dict[str, int]:
    """The recording, into a new file (never over one: FileExistsError), its folder
    made if missing; a write that fails leaves no half file behind."""
    others = [
        ("mcs/pose", imp.mcs, "t_ns"),
        ("vna/s21", imp.vna, "t_ns"),
        ("ris/latched", imp.latched, "t_ns"),
        ("ris/applied", imp.applied, "t_applied_ns"),
    ]
    small = sorted(
        ((getattr(m, f), topic, m) for topic, msgs, f in others for m in msgs), key=lambda x: x[0]
    )
    t_states = imp.states.t_ref_ns
    order = np.argsort(t_states, kind="stable")
    ends = [(int(t_states[order[i]]), "uav/state") for i in (0, -1) if len(order)]
    ends += [(t, topic) for t, topic, _ in small[:1] + small[-1:]]
    for t, topic in ends:  # the clock offsets may have moved them
        if not 0 <= t <= TIME_MAX_NS:
            raise SourceFormatError(
                f"{topic}: at {t / S:.3f} s after the clock offsets, outside 0 to 2**62 ns"
            )

    def states() -> Iterator[tuple[int, str, Any]]:
        # one message at a time, in time order: never a list of them all
        for i in order.tolist():
            yield int(t_states[i]), "uav/state", i

    total = len(order) + len(small)
    with create_new(out) as fh:
        try:
            w = FlightWriter(
                fh,
                metadata={
                    **metadata,
                    **{f"offset_{k}_ms": str(v) for k, v in imp.offsets_ms.items()},
                    **imp.fc_alignment,
                    **({"import_warnings": "; ".join(imp.warnings)} if imp.warnings else {}),
                },
            )
            update = progress.phase(f"write {Path(out).name}") if progress else None
            merged = heapq.merge(states(), small, key=lambda x: x[0])  # stable: states first
            for n, (t, topic, m) in enumerate(merged):
                message = imp.states.message(m) if topic == "uav/state" else m
                w.add(topic, message.encode(), t)
                if update is not None and n % 4096 == 0:
                    update(n, total)
            w.finish()
            if update is not None:
                update(total, total)
        except BaseException:
            Path(out).unlink(missing_ok=True)  # created above: ours to remove
            raise
    counts = {"uav/state": len(imp.states)} if len(imp.states) else {}
    counts.update({topic: len(msgs) for topic, msgs, _ in others if msgs})
    return counts
