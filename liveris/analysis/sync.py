"""Clock offsets between data sets by cross-correlation (paper, "Experimental Setup").

The VNA's S21 follows the RIS configuration: the deliberate optimal/off switching of
the alternation phases (and the switch between alternation and continuous optimum)
gives a pattern whose cross-correlation with the applied-pattern log peaks at the
clock offset. The same routine aligns motion capture with the EKF on position. Pure.
"""

from __future__ import annotations

import math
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


# --- the flight controller's clock against motion capture, on angular rates -------------
@dataclass(frozen=True, slots=True)
class Alignment:
    """A clock offset with what it rests on: ``offset_ns`` added to the flight
    controller's times puts them on the motion capture's clock."""

    offset_ns: int  # the whole flight's
    uncertainty_ns: int  # 1-sigma, from the spread of the segments' own offsets
    peak: float  # normalised correlation of the rates at the offset
    segments: int  # independent parts of the flight the uncertainty comes from
    drift_ppm: float  # the segments' offsets against time: the clocks' rate difference
    drift_sigma_ppm: float  # its 1-sigma, from the fit's residuals
    t_mid_ns: int  # the middle of the part aligned, flight-controller clock
    gyro_filter_hz: float  # the gyro's low-pass, applied to the reference too (0: none)
    method: str


# The rates are compared as means over bins: 10 ms for the coarse search over every
# lag, 1 ms for the fine one. Point samples on a grid coarser than the data aliased the
# rates' high frequencies, differently for the two series, and moved the peak by up to
# 2.8 ms (a 250 Hz capture on a 5 ms grid).
COARSE_STEP_NS = 10_000_000
FINE_BIN_NS = 1_000_000
# A segment gives its own offset: 8 of them at least 5 s long give the uncertainty.
SEGMENTS = 16
SEGMENT_MIN_S = 5.0
# The refined search: around the coarse peak, at this resolution.
FINE_SPAN_NS = 15_000_000
FINE_STEP_NS = 250_000
# A segment whose rates match worse than this has nothing to say (on the ground).
SEGMENT_MIN_PEAK = 0.3
# A drift this large is told from the segments' scatter on a flight of a minute (which
# itself moves a segment's offset by a millisecond with the flight's phase, so that
# smaller drifts cannot be): a clock this far off is warned about, not corrected.
DRIFT_WARN_PPM = 500.0


def butterworth_delay_ns(cutoff_hz: float) -> int:
    """Group delay at low frequency of a 2nd-order Butterworth low-pass: sqrt(2)/omega_c
    (ArduPilot's INS_GYRO_FILTER; 11.3 ms at its default 20 Hz)."""
    return round(math.sqrt(2) / (2 * math.pi * cutoff_hz) * 1e9)


def butterworth_lowpass(y: np.ndarray, cutoff_hz: float, fs_hz: float) -> np.ndarray:
    """y (N, channels) through a 2nd-order Butterworth low-pass (bilinear transform,
    started at steady state): the filter the flight controller runs on its gyro, so
    that the reference carries the same phase as the gyro at every frequency (its delay
    grows from 11.3 ms at DC to 11.9 ms at 5 Hz for 20 Hz: one constant is not it)."""
    k = math.tan(math.pi * min(cutoff_hz, 0.45 * fs_hz) / fs_hz)
    q = 1 / math.sqrt(2)
    norm = 1 / (1 + k / q + k * k)
    b0, b1, b2 = k * k * norm, 2 * k * k * norm, k * k * norm
    a1, a2 = 2 * (k * k - 1) * norm, (1 - k / q + k * k) * norm
    out = np.empty_like(y)
    x0 = y[0]
    z1 = x0 * (b1 + b2) - x0 * (a1 + a2)  # unit DC gain: y0 = x0
    z2 = x0 * b2 - x0 * a2
    for n in range(len(y)):
        x = y[n]
        v = b0 * x + z1
        z1 = b1 * x - a1 * v + z2
        z2 = b2 * x - a2 * v
        out[n] = v
    return out


def _euler_zyx_matrices(E: np.ndarray) -> np.ndarray:
    """R (N, 3, 3) body -> world of roll, pitch, yaw (ZYX), vectorised."""
    cr, sr = np.cos(E[:, 0]), np.sin(E[:, 0])
    cp, sp = np.cos(E[:, 1]), np.sin(E[:, 1])
    cy, sy = np.cos(E[:, 2]), np.sin(E[:, 2])
    return np.stack(
        [
            np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], axis=-1),
            np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], axis=-1),
            np.stack([-sp, cp * sr, cp * cr], axis=-1),
        ],
        axis=-2,
    )


def body_rates_from_attitude(
    t_ns: np.ndarray, att_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Body angular rates (rad/s, the attitude's own body frame) between consecutive
    attitudes, at the midpoints: omega = vee(R_k^T R_k+1 - R_k+1^T R_k) / (2 dt), exact to
    first order in the rotation between samples (mrad at 100 Hz)."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    R = _euler_zyx_matrices(np.asarray(att_rad, dtype=float))
    dt_s = np.diff(t_ns) / 1e9
    D = np.einsum("nji,njk->nik", R[:-1], R[1:])  # R_k^T R_k+1
    w = np.stack(
        [D[:, 2, 1] - D[:, 1, 2], D[:, 0, 2] - D[:, 2, 0], D[:, 1, 0] - D[:, 0, 1]], axis=1
    )
    w = w / (2 * dt_s[:, None])
    mid = t_ns[:-1] + np.diff(t_ns) // 2
    return mid, w


def _sample_period_ns(t_ns: np.ndarray) -> int:
    d = np.diff(t_ns)
    d = d[d > 0]
    if len(d) == 0:
        raise ValueError("times do not increase")
    return int(np.median(d))


def _normalised(y: np.ndarray) -> np.ndarray:
    """Each axis less its mean (the gyro's bias), scaled to unit variance, gaps as 0."""
    y = y - np.nanmean(y, axis=0)
    s = np.nanstd(y)
    return np.nan_to_num(y / s if s > 0 else y)


def _coarse_lag(g: np.ndarray, m: np.ndarray, min_overlap: int) -> tuple[int, float]:
    """The lag j (grid steps) maximising sum g[n] m[n + j] over all lags at which the
    two overlap by min_overlap valid points, by FFT; the correlation is per overlap."""
    n = len(g) + len(m) - 1
    size = 1 << (n - 1).bit_length()
    spec = np.zeros(size // 2 + 1, dtype=complex)
    for a in range(3):
        spec += np.conj(np.fft.rfft(g[:, a], size)) * np.fft.rfft(m[:, a], size)
    c = np.fft.irfft(spec, size)
    vg = (g != 0).any(axis=1).astype(float)
    vm = (m != 0).any(axis=1).astype(float)
    overlap = np.rint(np.fft.irfft(np.conj(np.fft.rfft(vg, size)) * np.fft.rfft(vm, size), size))
    lags = np.concatenate([np.arange(0, len(m)), np.arange(-(len(g) - 1), 0)])
    idx = np.concatenate([np.arange(0, len(m)), np.arange(size - (len(g) - 1), size)])
    cc, ov = c[idx], overlap[idx]
    ok = ov >= min_overlap
    if not ok.any():
        raise ValueError("the gyro and the motion capture do not overlap in time")
    r = np.where(ok, cc / np.maximum(ov, 1) / 3, -np.inf)
    k = int(np.argmax(r))
    return int(lags[k]), float(r[k])


def _fine_offset(
    t_g: np.ndarray, g: np.ndarray, t_m: np.ndarray, m: np.ndarray, around_ns: int
) -> tuple[float, float]:
    """(offset ns, peak) near around_ns: the correlation of g(t) with m(t + offset) on
    FINE_STEP_NS lags, refined by a parabola through the best three.

    Normalised by the two series' own spreads, not by each lag's interpolated one:
    interpolating between noisy samples averages their noise away, so a per-lag
    normalisation favours lags between samples (it moved the peak by 1.6 ms)."""
    lags = np.arange(-FINE_SPAN_NS, FINE_SPAN_NS + 1, FINE_STEP_NS, dtype=np.int64) + around_ns
    xs = (t_m - t_m[0]).astype(float)
    g_ok = np.isfinite(g).all(axis=1)
    m_ok = np.isfinite(m).all(axis=1)
    if g_ok.sum() < 10 or m_ok.sum() < 10:
        raise ValueError("too few valid samples to correlate")
    g = g - g[g_ok].mean(axis=0)
    m = m - m[m_ok].mean(axis=0)
    scale = math.sqrt(float((g[g_ok] ** 2).sum(axis=1).mean() * (m[m_ok] ** 2).sum(axis=1).mean()))
    r = np.full(len(lags), -np.inf)
    for k, lag in enumerate(lags):
        x = (t_g + lag - t_m[0]).astype(float)
        inside = (x >= 0) & (x <= xs[-1]) & g_ok
        if inside.sum() < 10:
            continue
        mm = np.column_stack([np.interp(x[inside], xs, m[:, a]) for a in range(3)])
        ok = np.isfinite(mm).all(axis=1)
        if ok.sum() < 10 or scale == 0:
            continue
        r[k] = float((g[inside][ok] * mm[ok]).sum(axis=1).mean() / scale)
    k = int(np.argmax(r))
    if not np.isfinite(r[k]):
        raise ValueError("the rates do not overlap near the coarse offset")
    shift = 0.0
    if 0 < k < len(r) - 1 and np.isfinite(r[k - 1]) and np.isfinite(r[k + 1]):
        den = r[k - 1] - 2 * r[k] + r[k + 1]
        if den < 0:
            shift = 0.5 * (r[k - 1] - r[k + 1]) / den
    return float(lags[k]) + shift * FINE_STEP_NS, float(r[k])


def _gyro_bins(t_ns: np.ndarray, w: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """The gyro's mean rate over each bin between edges: its integral (trapezoids) at
    the edges, differenced. A mean over the bin, as the motion capture's rate is: the
    two are then filtered alike, and neither aliases what lies above the bins' rate."""
    x = (t_ns - t_ns[0]).astype(float)
    dt = np.diff(x)[:, None]
    c = np.vstack([np.zeros((1, 3)), np.cumsum((w[1:] + w[:-1]) / 2 * dt, axis=0)])
    xe = (edges - t_ns[0]).astype(float)
    ce = np.column_stack([np.interp(xe, x, c[:, i]) for i in range(3)])
    return np.diff(ce, axis=0) / (np.diff(xe)[:, None])


def _attitude_bins(t_ns: np.ndarray, att: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """The body's mean rate over each bin, from the attitude at its edges."""
    x = (t_ns - t_ns[0]).astype(float)
    unwrapped = np.unwrap(att, axis=0)
    xe = (edges - t_ns[0]).astype(float)
    ae = np.column_stack([np.interp(xe, x, unwrapped[:, i]) for i in range(3)])
    return body_rates_from_attitude(edges, ae)[1]


def _bins(
    t_ns: np.ndarray, y: np.ndarray, start_ns: int, n: int, step_ns: int, of_attitude: bool
) -> tuple[np.ndarray, np.ndarray]:
    """(bin centres, mean rates) of n bins of step_ns from start_ns; NaN in a bin that
    touches a gap of the samples (3 periods without one) or lies outside them."""
    edges = start_ns + np.arange(n + 1, dtype=np.int64) * step_ns
    rates = (_attitude_bins if of_attitude else _gyro_bins)(t_ns, y, edges)
    gap_ns = 3 * _sample_period_ns(t_ns)
    i = np.searchsorted(t_ns, edges, side="right")
    outside = (i == 0) | (i >= len(t_ns))
    in_gap = np.ones(len(edges), dtype=bool)
    ok = ~outside
    in_gap[ok] = (t_ns[i[ok]] - t_ns[i[ok] - 1]) > gap_ns
    bad = in_gap[:-1] | in_gap[1:]
    rates[bad] = np.nan
    return edges[:-1] + step_ns // 2, rates


def _filtered(rates: np.ndarray, cutoff_hz: float | None, fs_hz: float) -> np.ndarray:
    """The reference through the gyro's low-pass, gaps bridged for the filter and
    blanked again after."""
    if not cutoff_hz:
        return rates
    gap = np.isnan(rates).any(axis=1)
    if gap.all():
        return rates
    idx = np.arange(len(rates))
    filled = np.column_stack(
        [np.interp(idx, idx[~gap], rates[~gap, i]) for i in range(rates.shape[1])]
    )
    out = butterworth_lowpass(filled, cutoff_hz, fs_hz)
    out[gap] = np.nan
    return out


def rate_offset(
    t_gyro_ns: np.ndarray,
    gyro_frd_rad_s: np.ndarray,
    t_mcs_ns: np.ndarray,
    attitude_nwu_rad: np.ndarray,
    gyro_filter_hz: float | None = 20.0,
    max_lag_s: float | None = None,
) -> Alignment:
    """The flight controller's clock against motion capture, on the body's angular
    rates: the gyro's (body FRD) against the motion capture's differentiated attitude
    (body FLU). Unlike positions, the rates carry none of the EKF's lag. What the gyro
    does carry, its low-pass (``gyro_filter_hz``; None: none), is applied to the
    reference too, so both have the same phase. Both are mean rates over the same bins
    (docs/lab-data.md). A coarse search over every lag at 10 ms, then a fine one at 1 ms
    bins and 0.25 ms lags; the flight is cut into segments, each aligned on its own:
    their median is the offset, their spread the uncertainty, their trend the drift."""
    t_g = np.asarray(t_gyro_ns, dtype=np.int64)
    t_a = np.asarray(t_mcs_ns, dtype=np.int64)
    if len(t_g) < 20 or len(t_a) < 20:
        raise ValueError("too few gyro or motion-capture samples to align on")
    order = np.argsort(t_g, kind="stable")
    t_g, gyro = t_g[order], np.asarray(gyro_frd_rad_s, dtype=float)[order]
    keep = np.concatenate([[True], np.diff(t_g) > 0])  # an IMU sample repeated per state
    t_g, gyro = t_g[keep], gyro[keep] * np.array([1.0, -1.0, -1.0])  # FRD -> FLU
    order = np.argsort(t_a, kind="stable")
    t_a, att = t_a[order], np.asarray(attitude_nwu_rad, dtype=float)[order]
    keep = np.concatenate([[True], np.diff(t_a) > 0])
    t_a, att = t_a[keep], att[keep]
    if len(t_g) < 20 or len(t_a) < 20:
        raise ValueError("too few gyro or motion-capture samples to align on")
    # Coarse: every lag at which the two overlap by half, on 10 ms bins.
    n_g = int((t_g[-1] - t_g[0]) // COARSE_STEP_NS)
    n_m = int((t_a[-1] - t_a[0]) // COARSE_STEP_NS)
    if max(n_g, n_m) > MAX_GRID_POINTS:
        raise ValueError("a series spans more than 11 hours of 10 ms steps")
    if min(n_g, n_m) < 20:
        raise ValueError("the gyro or the motion capture spans less than 0.2 s")
    fs = 1e9 / COARSE_STEP_NS
    cg, G = _bins(t_g, gyro, int(t_g[0]), n_g, COARSE_STEP_NS, of_attitude=False)
    cm, M = _bins(t_a, att, int(t_a[0]), n_m, COARSE_STEP_NS, of_attitude=True)
    M = _filtered(M, gyro_filter_hz, fs)
    lag, _ = _coarse_lag(_normalised(G), _normalised(M), min_overlap=min(n_g, n_m) // 2)
    coarse_ns = int(cm[0]) + lag * COARSE_STEP_NS - int(cg[0])
    if max_lag_s is not None and abs(coarse_ns) > max_lag_s * 1e9:
        raise ValueError(f"the best match is {coarse_ns / 1e9:.2f} s off, past {max_lag_s} s")
    # Fine: 1 ms bins over the span the two share at the coarse offset.
    lo = max(int(t_g[0]), int(t_a[0]) - coarse_ns) + COARSE_STEP_NS
    hi = min(int(t_g[-1]), int(t_a[-1]) - coarse_ns) - COARSE_STEP_NS
    n = int((hi - lo) // FINE_BIN_NS)
    if n < 100:
        raise ValueError("the gyro and the motion capture overlap by less than 0.1 s")
    if n > MAX_GRID_POINTS:  # an hour and more of overlap: the middle hour is plenty
        lo += (n - MAX_GRID_POINTS) // 2 * FINE_BIN_NS
        n = MAX_GRID_POINTS
    cg, G = _bins(t_g, gyro, lo, n, FINE_BIN_NS, of_attitude=False)
    m_lo = lo + coarse_ns - 2 * FINE_SPAN_NS
    cm, M = _bins(t_a, att, m_lo, n + 4 * FINE_SPAN_NS // FINE_BIN_NS, FINE_BIN_NS, True)
    M = _filtered(M, gyro_filter_hz, 1e9 / FINE_BIN_NS)
    whole, peak = _fine_offset(cg, G, cm, M, coarse_ns)
    k = int(min(SEGMENTS, (hi - lo) / 1e9 // SEGMENT_MIN_S))
    seg_t, seg_off = [], []
    for j in range(k):
        a, b = lo + (hi - lo) * j // k, lo + (hi - lo) * (j + 1) // k
        sel = (cg >= a) & (cg < b)
        try:
            off, r = _fine_offset(cg[sel], G[sel], cm, M, round(whole))
        except ValueError:
            continue
        if r > SEGMENT_MIN_PEAK:  # on the ground, rotors off, nothing moves: no say
            seg_t.append((a + b) / 2)
            seg_off.append(off)
    offset, uncertainty = whole, math.nan
    drift_ppm = drift_sigma = math.nan
    t_mid = (lo + hi) // 2
    if len(seg_off) >= 3:
        # The whole flight's offset, with the standard error of the segments' (robust:
        # 1.2533 * 1.4826 * MAD / sqrt(n); a segment with a landing in it can be 5 ms
        # out). Their trend against time is the drift.
        so, st = np.array(seg_off), (np.array(seg_t) - t_mid) / 1e9
        mad = float(np.median(np.abs(so - np.median(so))))
        uncertainty = 1.2533 * 1.4826 * mad / math.sqrt(len(so))
        if len(so) >= 4:
            slope, icpt = np.polyfit(st, so, 1)
            resid = so - (slope * st + icpt)
            spread = 1.4826 * float(np.median(np.abs(resid)))
            drift_ppm = float(slope / 1e3)
            drift_sigma = spread / math.sqrt(float(((st - st.mean()) ** 2).sum())) / 1e3
    return Alignment(
        offset_ns=round(offset),
        uncertainty_ns=round(uncertainty) if math.isfinite(uncertainty) else -1,
        peak=peak,
        segments=len(seg_off),
        drift_ppm=drift_ppm,
        drift_sigma_ppm=drift_sigma,
        t_mid_ns=int(t_mid),
        gyro_filter_hz=gyro_filter_hz or 0.0,
        method="angular rates",
    )
