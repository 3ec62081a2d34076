"""uav/state from an ArduPilot DataFlash log: EKF3 ``XKF1`` (core 0) or EKF2 ``NKF1``
(TimeUS, Roll/Pitch/Yaw deg, VN VE VD, PN PE PD) and ``IMU`` (instance 0: GyrX/Y/Z
rad/s, AccX/Y/Z m/s^2), one state per EKF record with the newest IMU sample at or
before it. Read by our own reader (analysis/dataflash.py): pymavlink's DFReader makes a
Python object of every record, about 5 MB/s; this one streams the file at about
100 MB/s in bounded memory (BENCHMARKS.md). Damage (bytes that are no record, a last
record cut short) is read past like pymavlink does and reported in one warning line."""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from liveris.analysis import dataflash
from liveris.analysis.dataflash import Damage
from liveris.analysis.sources import SourceFormatError
from schemas.base import TIME_MAX_NS
from schemas.messages import POSITION_LIMIT_M, UavState

# ArduPilot's low-pass on the logged gyro (its PARM record): the clock alignment
# filters the motion capture's rates alike.
GYRO_FILTER_PARAM = "INS_GYRO_FILTER"

# The columns read, and the kind each must be declared as (dataflash.KIND_CHARS): a
# definition that gives one another kind is left out as damage
_EKF_COLUMNS: dict[str, dataflash.Kind] = {
    "TimeUS": "integer",
    "C": "integer",
    **dict.fromkeys(("Roll", "Pitch", "Yaw", "VN", "VE", "VD", "PN", "PE", "PD"), "number"),
}
_IMU_COLUMNS: dict[str, dataflash.Kind] = {
    "TimeUS": "integer",
    "I": "integer",
    **dict.fromkeys(("AccX", "AccY", "AccZ", "GyrX", "GyrY", "GyrZ"), "number"),
}
_PARM_COLUMNS: dict[str, dataflash.Kind] = {"Name": "text", "Value": "number"}
# The largest TimeUS whose nanoseconds a message may carry (schemas/base.py)
_MAX_TIME_US = TIME_MAX_NS // 1000


class StateColumns:
    """uav/state of a log as columns, one row per EKF record: 17 numbers a state rather
    than an object of about a kilobyte (a 500 MB log holds up to 840 000 of them); the
    messages are made one at a time, when written. ``offset_ns`` puts the flight
    controller's times on the recording's clock (t_rx_ns, t_sample_ns); t_fc_* stay on
    the flight controller's."""

    __slots__ = ("offset_ns", "t_fc_imu_ns", "t_fc_ns", "values")

    def __init__(
        self,
        t_fc_ns: np.ndarray,
        t_fc_imu_ns: np.ndarray,
        values: np.ndarray,
        offset_ns: int | np.ndarray = 0,  # one offset, or one per state (a drifting clock)
    ) -> None:
        self.t_fc_ns = t_fc_ns  # (N,) int64, the EKF record's TimeUS in ns
        self.t_fc_imu_ns = t_fc_imu_ns  # (N,) int64, the IMU sample's
        self.values = values  # (N, 15): position, velocity, attitude (NED), accel, gyro (FRD)
        self.offset_ns = offset_ns

    @classmethod
    def empty(cls) -> StateColumns:
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 15)))

    def __len__(self) -> int:
        return len(self.t_fc_ns)

    @property
    def t_ref_ns(self) -> np.ndarray:
        return self.t_fc_ns + self.offset_ns

    def shifted(self, offset_ns: int | np.ndarray) -> StateColumns:
        return StateColumns(self.t_fc_ns, self.t_fc_imu_ns, self.values, self.offset_ns + offset_ns)

    def message(self, i: int) -> UavState:
        v = self.values[i].tolist()  # exact Python floats, as the schema's checks take
        t_fc = int(self.t_fc_ns[i])
        off = self.offset_ns
        t = t_fc + (off if isinstance(off, int) else int(off[i]))
        return UavState(
            seq=i,
            t_rx_ns=t,
            position_ned_m=v[0:3],
            velocity_ned_m_s=v[3:6],
            attitude_ned_rad=v[6:9],
            accel_body_m_s2=v[9:12],
            gyro_body_rad_s=v[12:15],
            t_fc_position_ns=t_fc,
            t_fc_attitude_ns=t_fc,
            t_fc_imu_ns=int(self.t_fc_imu_ns[i]),
            t_sample_ns=t,
        )

    def __iter__(self) -> Iterator[UavState]:
        return (self.message(i) for i in range(len(self)))


class BinRead(NamedTuple):
    states: StateColumns
    damage: Damage  # what the reader passed over: a warning, not an error
    # Every IMU (instance 0) sample, for the clock alignment: the states hold one per
    # EKF record, a tenth of them.
    t_imu_ns: np.ndarray
    gyro_frd_rad_s: np.ndarray
    params: dict[str, float]  # the PARM records wanted (GYRO_FILTER_PARAM), the last value
    left_out: dict[str, int]  # records left out as damaged, by why: a warning too


def read_bin(path: str | Path) -> list[UavState]:
    return list(read_bin_log(path).states)


# A record whose time is this far from the median of its 9 neighbours' is damage (a
# flipped bit of TimeUS): pymavlink returns it, and a state 1e6 s off the rest.
TIME_SPIKE_US = 1_000_000
_NEIGHBOURS = 9


# Rows checked at a time: the checks' temporaries stay a few tens of MB whatever the log
# (a 500 MB log of IMU records at 500 Hz holds 8.4 million of them).
_CHUNK = 1 << 20


def _time_spikes(t_us: np.ndarray) -> np.ndarray:
    """Which records' times lie far from their neighbours' (True: left out)."""
    n = len(t_us)
    out = np.zeros(n, dtype=bool)
    if n < 3:
        return out
    half = _NEIGHBOURS // 2
    padded = np.pad(t_us, half, mode="edge")
    for a in range(0, n, _CHUNK):
        b = min(n, a + _CHUNK)
        windows = np.lib.stride_tricks.sliding_window_view(padded[a : b + 2 * half], _NEIGHBOURS)
        med = np.median(windows, axis=1)
        out[a:b] = np.abs(t_us[a:b] - med) > TIME_SPIKE_US
    return out


def _out_of_bounds(values: np.ndarray, bounds: Sequence[float]) -> np.ndarray:
    """Rows with a value not finite or past its column's bound (the schema's LIMITS)."""
    out = np.zeros(len(values), dtype=bool)
    limit = np.asarray(bounds)
    with np.errstate(invalid="ignore"):
        for a in range(0, len(values), _CHUNK):
            v = values[a : a + _CHUNK]
            out[a : a + _CHUNK] = ~(np.isfinite(v).all(axis=1) & (np.abs(v) <= limit).all(axis=1))
    return out


def _keep(left_out: dict[str, int], kind: str, bad: np.ndarray, why: str) -> np.ndarray:
    if n := int(bad.sum()):
        key = f"{kind} records {why}"
        left_out[key] = left_out.get(key, 0) + n
    return ~bad


def read_bin_log(path: str | Path, progress: dataflash.ProgressFn | None = None) -> BinRead:
    """uav/state from a DataFlash log (the module docstring); ``progress(done, total)``
    over the bytes scanned. A record that frames but holds damage (a time far from its
    neighbours', a value not finite or past the schema's bounds) is left out and counted,
    as the bytes that frame no record are: one warning, not the end of the import."""
    try:
        log = dataflash.read(
            path,
            {
                "XKF1": _EKF_COLUMNS,
                "NKF1": _EKF_COLUMNS,
                "IMU": _IMU_COLUMNS,
                "PARM": _PARM_COLUMNS,
            },
            # core 0, IMU 0, and the one parameter wanted: a log records every parameter
            # at its start, and again on every change
            keep={
                "XKF1": ("C", 0),
                "NKF1": ("C", 0),
                "IMU": ("I", 0),
                "PARM": ("Name", GYRO_FILTER_PARAM.encode()),  # type: ignore[dict-item]
            },
            progress=progress,
        )
    except dataflash.DataFlashError as exc:
        raise SourceFormatError(str(exc)) from None
    damage = log.damage
    kind = "XKF1" if log.columns.get("XKF1") else "NKF1"
    ekf = log.columns.get(kind)
    if not ekf:
        why = _why_none(damage, "XKF1", "NKF1")
        raise SourceFormatError(f"{path}: no XKF1 or NKF1 records{why}")
    imu = log.columns.get("IMU")
    if not imu:
        raise SourceFormatError(f"{path}: no IMU records{_why_none(damage, 'IMU')}")
    params = _params(log.columns.get("PARM"))
    left_out: dict[str, int] = {}
    t_ekf_us = _time_us(ekf, kind, path)
    t_imu_us = _time_us(imu, "IMU", path)
    # float32, as the log holds them: the IMU is most of a log's wanted records
    imu_values = _columns(
        imu, "IMU", ("AccX", "AccY", "AccZ", "GyrX", "GyrY", "GyrZ"), path, np.float32
    )
    del imu, log.columns["IMU"]  # the reader's columns, as large again: gone now
    ok = _keep(
        left_out,
        "IMU",
        _time_spikes(t_imu_us) | (t_imu_us < 0),
        "with a time far from their neighbours'",
    )
    ok &= _keep(
        left_out,
        "IMU",
        _out_of_bounds(imu_values, [1000.0] * 3 + [100.0] * 3) & ok,
        "with values out of range",
    )
    order = np.argsort(t_imu_us[ok], kind="stable")
    t_imu = t_imu_us[ok][order] * 1000
    imu_values = imu_values[ok][order]
    if not len(t_imu):
        raise SourceFormatError(f"{path}: no IMU record with usable values")
    with np.errstate(invalid="ignore", over="ignore"):
        pos = _columns(ekf, kind, ("PN", "PE", "PD"), path)
        vel = _columns(ekf, kind, ("VN", "VE", "VD"), path)
        att = np.radians(_columns(ekf, kind, ("Roll", "Pitch", "Yaw"), path))
        att[:, 2] = np.arctan2(np.sin(att[:, 2]), np.cos(att[:, 2]))  # yaw in (-pi, pi]
    ekf_values = np.hstack([pos, vel, att])
    del pos, vel, att, ekf, log
    bounds = [POSITION_LIMIT_M] * 3 + [100.0] * 3 + [2 * math.pi] * 3
    ok = _keep(
        left_out,
        kind,
        _time_spikes(t_ekf_us) | (t_ekf_us < 0),
        "with a time far from their neighbours'",
    )
    ok &= _keep(left_out, kind, _out_of_bounds(ekf_values, bounds) & ok, "with values out of range")
    order = np.argsort(t_ekf_us[ok], kind="stable")
    t_ekf = t_ekf_us[ok][order] * 1000
    ekf_values = ekf_values[ok][order]
    if not len(t_ekf):
        raise SourceFormatError(f"{path}: no {kind} record with usable values")
    latest_imu = np.maximum(np.searchsorted(t_imu, t_ekf, side="right") - 1, 0)
    values = np.hstack([ekf_values, imu_values[latest_imu].astype(np.float64)])
    states = StateColumns(t_ekf, t_imu[latest_imu], values)
    return BinRead(states, damage, t_imu, imu_values[:, 3:6], params, left_out)


def _why_none(damage: Damage, *names: str) -> str:
    """The reason a type's records were all left out, where a definition of it was bad
    (a column of the wrong kind), for the error that says there are none."""
    for why in damage.bad_format_reasons:
        if why.split(":", 1)[0] in names:
            return f" with a usable layout ({why})"
    return ""


def _params(parm: dict[str, np.ndarray] | None) -> dict[str, float]:
    """The last value of every parameter the log's PARM records set (a log records a
    parameter again when it is changed in flight)."""
    if not parm or "Name" not in parm or "Value" not in parm:
        return {}
    out = {}
    for name, value in zip(parm["Name"].tolist(), parm["Value"].tolist(), strict=True):
        text = name.rstrip(b"\0").decode("ascii", "replace") if isinstance(name, bytes) else name
        if math.isfinite(value):
            out[text] = float(value)
    return out


def _time_us(cols: dict[str, np.ndarray], kind: str, path: str | Path) -> np.ndarray:
    """TimeUS as int64, a time past what int64 ns hold as -1 (left out as damage)."""
    t_us = cols.get("TimeUS")
    if t_us is None or t_us.dtype.kind not in "iu":
        raise SourceFormatError(f"{path}: {kind} records without an integer TimeUS")
    far = t_us > _MAX_TIME_US
    if t_us.dtype.kind == "i":
        far |= t_us < 0
    return np.where(far, -1, t_us).astype(np.int64)


def _columns(
    cols: dict[str, np.ndarray],
    kind: str,
    names: Sequence[str],
    path: str | Path,
    dtype: type = np.float64,
) -> np.ndarray:
    """The named columns side by side, (records, len(names))."""
    missing = [n for n in names if n not in cols or cols[n].ndim != 1]
    if missing:
        raise SourceFormatError(f"{path}: {kind} records without a column {missing[0]}")
    with np.errstate(invalid="ignore", over="ignore"):  # a signalling NaN: left out later
        return np.column_stack([cols[n].astype(dtype) for n in names])
