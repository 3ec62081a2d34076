"""How a flight's clocks line up, found from its own signals (the correlations are
``liveris.analysis.sync``'s, docs/lab-data.md):

- at import: the flight controller's clock put on the motion capture's (its gyro
  against the motion capture's attitude rates, or positions), the VNA's on the RIS
  log's (the deliberate optimal/off switching);
- at eval: the VNA's offset against the pattern log as recorded, and how far the EKF's
  position trails the motion capture (the part of t_pred no on-board measurement sees).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from liveris.analysis.evaluate import Recording, latched_kinds, longest_unbroken
from liveris.analysis.sources import SourceFormatError
from liveris.analysis.sources.dataflash_states import GYRO_FILTER_PARAM, BinRead
from liveris.analysis.sources.vna import VnaSample
from liveris.analysis.sync import (
    DRIFT_WARN_PPM,
    position_offset,
    rate_offset,
    switching_offset,
)
from schemas.base import NS_PER_S as S
from schemas.messages import McsPose, RisLatched

# --- at import -----------------------------------------------------------------------------
FC_ALIGNMENTS = ("rates", "position")
# What the import records of how the flight controller's clock was found (metadata
# ``fc_alignment``): eval warns when a prediction-error table rests on an automatic one.
BY_RATES = "angular rates"
BY_POSITIONS = "positions (absorbs the EKF's lag)"
GIVEN = "given (--fc-offset-s)"
AUTOMATIC_ALIGNMENTS = (BY_RATES, BY_POSITIONS)
# ArduPilot's low-pass on the logged gyro's default (Copter 4.x), for a log that does
# not record it.
DEFAULT_GYRO_FILTER_HZ = 20.0
# Below this the rates do not match at any offset: a wrong file, or no flight in it.
MIN_RATE_PEAK = 0.5


class FcAlignment(NamedTuple):
    offset_ns: int
    record: dict[str, str]  # what it rests on, for the recording's metadata
    warnings: list[str]


def align_fc(
    log: BinRead, mcs: list[McsPose], how: str, gyro_filter_hz: float | None, name: str
) -> FcAlignment:
    """The offset that puts the flight controller's times (``log``, the .bin ``name``)
    on the motion capture's, and what it rests on. ``rates`` (the default) correlates
    the gyro with the motion capture's differentiated attitude, which the EKF's lag
    does not shift; ``position`` correlates positions, which absorbs that lag into the
    offset. The gyro's low-pass is the one given, else the log's, else the default
    (warned about)."""
    warnings = []
    if gyro_filter_hz is None and how == "rates":
        gyro_filter_hz = log.params.get(GYRO_FILTER_PARAM)
        if gyro_filter_hz is None:
            gyro_filter_hz = DEFAULT_GYRO_FILTER_HZ
            warnings.append(
                f"{name}: no {GYRO_FILTER_PARAM} in the log: the gyro's low-pass "
                f"taken as ArduPilot's default {DEFAULT_GYRO_FILTER_HZ:g} Hz; at another "
                "cut-off the offset is off by the difference of their delays (40 Hz: "
                "5.6 ms): give --gyro-filter-hz"
            )
    if how == "position":
        states = list(log.states)  # the old way, kept for comparison: objects are fine here
        span_s = max(1.0, (states[-1].t_ref_ns - states[0].t_ref_ns) / S / 2)
        try:
            found = position_offset(states, mcs, max_lag_s=min(span_s, 30.0))
        except ValueError as exc:
            raise SourceFormatError(
                f"cannot align --bin to --mcs ({exc}); give --fc-offset-s"
            ) from None
        record = {"fc_alignment": BY_POSITIONS, "fc_alignment_peak": f"{found.peak:.3f}"}
        return FcAlignment(int(found.offset_ns), record, warnings)
    hz = gyro_filter_hz or 0.0
    try:
        al = rate_offset(
            log.t_imu_ns,
            log.gyro_frd_rad_s,
            np.array([m.t_ns for m in mcs], dtype=np.int64),
            np.array([m.attitude_nwu_rad for m in mcs]),
            gyro_filter_hz=hz or None,  # INS_GYRO_FILTER 0: no filter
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
    record = {
        "fc_alignment": BY_RATES,
        "fc_alignment_peak": f"{al.peak:.3f}",
        "fc_alignment_segments": str(al.segments),
        "gyro_filter_hz": f"{hz:g}",  # 0: none
    }
    if al.uncertainty_ns >= 0:
        record["fc_alignment_uncertainty_ms"] = f"{al.uncertainty_ns / 1e6:.3f}"
    if math.isfinite(al.drift_ppm):
        record["fc_clock_drift_ppm"] = f"{al.drift_ppm:.1f}"
        record["fc_clock_drift_sigma_ppm"] = f"{al.drift_sigma_ppm:.1f}"
    drift = float(record.get("fc_clock_drift_ppm", "nan"))  # as recorded: NaN, none
    sigma = float(record.get("fc_clock_drift_sigma_ppm", "nan"))
    if abs(drift) > max(DRIFT_WARN_PPM, 3 * sigma):
        t_fc = log.states.t_fc_ns
        span_s = (int(t_fc[-1]) - int(t_fc[0])) / S
        warnings.append(
            f"--bin and --mcs: their clocks drift apart by {drift:.0f} ppm: the one "
            f"offset is off by about {abs(drift) * 1e-3 * span_s / 2:.1f} ms at either "
            "end of the log; import its parts with --fc-offset-s each"
        )
    return FcAlignment(al.offset_ns, record, warnings)


def align_vna(latched: list[RisLatched], vna: list[VnaSample], guess_offset_s: float) -> int:
    """The offset that puts the VNA's times on the RIS log's, from the optimal/off
    switching both see; searched at least 2 s beyond the guess either way."""
    try:
        lag_s = max(2.0, abs(guess_offset_s) + 2.0)
        return switching_offset(latched, vna, max_lag_s=lag_s).offset_ns
    except ValueError as exc:
        raise SourceFormatError(f"cannot align --vna to --ris-log ({exc})") from None


# --- at eval -------------------------------------------------------------------------------
def sync_offset(rec: Recording) -> dict[str, Any] | None:
    """Offset of the VNA clock against the pattern log, from the optimal/off switching."""
    if len(rec.vna) < 10 or len(rec.latched) < 4:
        return None
    latched, vna = rec.latched, rec.vna
    # The alternation only, when the log says where it was: elsewhere S21 moves with the
    # pose (a trajectory swings it by 40 dB), and on a figure-8 flight the whole flight's
    # switching correlated best 1.7 s off.
    kinds = latched_kinds(rec)
    alternating = [
        lat for lat, (_, mode) in zip(latched, kinds, strict=True) if mode == "alternate"
    ]
    if len(alternating) >= 4:
        spans = _runs([lat.t_ns for lat in alternating], ALTERNATION_GAP_NS)
        latched = alternating
        vna = [
            v
            for v in vna
            if any(a - ALTERNATION_GAP_NS <= v.t_ns <= b + ALTERNATION_GAP_NS for a, b in spans)
        ]
        if len(vna) < 10:
            return None
    try:
        off = switching_offset(latched, vna, max_lag_s=2.0)
    except ValueError:  # nothing switched, or nothing overlaps: nothing to align on
        return None
    return {"offset_ms": off.offset_ns / 1e6, "peak": off.peak, "resolution_ms": off.step_ns / 1e6}


ALTERNATION_GAP_NS = 200_000_000  # latches further apart end a run of alternation


def _runs(t_ns: list[int], gap_ns: int) -> list[tuple[int, int]]:
    """[first, last] of each run of times no further apart than gap_ns."""
    out: list[tuple[int, int]] = []
    for t in sorted(t_ns):
        if out and t - out[-1][1] <= gap_ns:
            out[-1] = (out[-1][0], t)
        else:
            out.append((t, t))
    return out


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
