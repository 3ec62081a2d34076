"""``liveris import``: a recording from what a lab has.

Sources and their formats:
  --bin LOG.bin    ArduPilot DataFlash: EKF3 ``XKF1`` (core 0) or EKF2 ``NKF1``
                   (TimeUS, Roll/Pitch/Yaw deg, VN VE VD, PN PE PD) and ``IMU``
                   (instance 0: GyrX/Y/Z rad/s, AccX/Y/Z m/s^2) -> uav/state, one per EKF
                   record with the newest IMU sample at or before it. Read by our own
                   reader (analysis/dataflash.py): pymavlink's DFReader makes a Python
                   object of every record, about 5 MB/s; this one streams the file at
                   about 100 MB/s in bounded memory (BENCHMARKS.md). Damage (bytes that
                   are no record, a last record cut short) is read past like pymavlink
                   does and reported in one warning line.
  --mcs FILE.csv   motion capture, NWU. Vicon Tracker export (lines: ``Objects``, rate
                   in Hz, object name, ``Frame,Sub Frame,RX,RY,RZ,TX,TY,TZ``, units; RX/RY/RZ
                   read as roll/pitch/yaw (fixed-axis XYZ = ZYX Euler) in the units row's
                   deg or rad, TX/TY/TZ in mm or m), or generic CSV with a header
                   ``t_s`` (or ``t_ns``), ``x_m y_m z_m roll_rad pitch_rad yaw_rad``. The
                   tracked body is carried to the RIS centre through the lever arm (eq. 13)
                   unless ``--mcs-tracks ris``.
  --vna FILE ...   S21 time series: CSV ``t_s,s21_db``; CSV ``t_s,freq_hz,re,im`` (complex
                   per frequency point, magnitude taken at the carrier); or Touchstone
                   ``.s2p`` files, one sweep each, time from a ``! t_s = ...`` comment or
                   ``--vna-period-s`` times the file's index.
  --ris-log FILE   the RIS controller's applied patterns: CSV ``t_s,hex`` (optional
                   ``kind``, ``mode``; inferred from the patterns when absent,
                   docs/lab-data.md) -> ris/latched and ris/applied.

Clocks: the recording runs on the RIS log's clock when there is one, else on the
motion capture's, else on the flight controller's. The flight controller is aligned
to the motion capture by cross-correlating positions, the VNA to the RIS log by the
deliberate optimal/off switching; offsets that no signal ties together are taken
from ``--mcs-offset-s`` / ``--vna-offset-s`` (default 0: the same clock).
"""

from __future__ import annotations

import csv
import heapq
import math
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from liveris.analysis import dataflash
from liveris.analysis.dataflash import Damage
from liveris.analysis.sync import (
    DRIFT_WARN_PPM,
    position_offset,
    rate_offset,
    switching_offset,
)
from liveris.errors import LiverisError
from liveris.kernel.frames import euler_zyx_to_matrix, frd_to_flu
from liveris.kernel.mcap_io import FlightWriter, create_new
from liveris.kernel.progress import PhaseProgress
from liveris.kernel.ris import DEFAULT_CARRIER_HZ, DEFAULT_LEVER_ARM_FRD_M
from schemas.base import TIME_MAX_NS, SchemaError
from schemas.messages import (
    POSITION_LIMIT_M,
    McsPose,
    RisApplied,
    RisLatched,
    UavState,
    VnaS21,
)

S = 1_000_000_000


class SourceFormatError(LiverisError, ValueError):
    """A source file that cannot be read as its format says; one line, names the file."""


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


# --- DataFlash ---------------------------------------------------------------------------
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
# The largest TimeUS whose nanoseconds an int64 holds (TIME_END_NS, below)
_MAX_TIME_US = TIME_MAX_NS // 1000  # the latest a message may carry (schemas/base.py)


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


# --- CSV helpers -------------------------------------------------------------------------
Row = tuple[int, list[str]]  # (line number in the file, cells)
_Pose = tuple[int, list[float], list[float], int]  # (t_ns, position, attitude, line)
# Times every source must keep to: MCAP stores unsigned nanoseconds, and the evaluation
# holds them in int64 arrays.
TIME_END_NS = 1 << 63


def _rows(path: str | Path) -> list[Row]:
    """The non-blank rows with their line numbers, for errors that name file:line."""
    try:
        # utf-8-sig: a spreadsheet's export starts with a byte-order mark, which would
        # otherwise be part of the first column's name
        with open(path, newline="", encoding="utf-8-sig") as f:
            reader = csv.reader(f)
            return [(reader.line_num, r) for r in reader if r and any(c.strip() for c in r)]
    except OSError as exc:
        raise SourceFormatError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise SourceFormatError(f"{path}: not UTF-8 text") from None
    except csv.Error as exc:  # a NUL byte, a field past csv's size limit
        raise SourceFormatError(f"{path}: not CSV ({exc})") from None


def _header(rows: list[Row], path: Path) -> list[str]:
    if not rows:
        raise SourceFormatError(f"{path}: empty, no header line")
    return [c.strip() for c in rows[0][1]]


def _ns(seconds: float, path: Path, line: int) -> int:
    """seconds as int ns, refused with file:line past what int64 ns hold (292 years).
    Negative is fine here: a source's clock may be offset; write() checks the result."""
    if not (math.isfinite(seconds) and abs(seconds * S) < TIME_END_NS):
        raise SourceFormatError(f"{path}:{line}: time {seconds!r} s out of range")
    return round(seconds * S)


def _time_ns(header: list[str], row: Row, path: Path) -> int:
    line, cells = row
    try:
        if "t_ns" in header:
            t = int(cells[header.index("t_ns")])
            if not abs(t) < TIME_END_NS:
                raise SourceFormatError(f"{path}:{line}: t_ns {t} out of range")
            return t
        for name in ("t_s", "time_s", "time"):
            if name in header:
                return _ns(float(cells[header.index(name)]), path, line)
    except (ValueError, IndexError) as exc:
        if isinstance(exc, SourceFormatError):
            raise
        raise SourceFormatError(f"{path}:{line}: no time in this row") from None
    raise SourceFormatError(f"{path}: no t_s or t_ns column")


def _floats(row: Row, idx: Sequence[int], path: Path) -> list[float]:
    line, cells = row
    try:
        out = [float(cells[i]) for i in idx]
    except (ValueError, IndexError):
        raise SourceFormatError(f"{path}:{line}: expected numbers in columns {list(idx)}") from None
    if not all(map(math.isfinite, out)):
        raise SourceFormatError(f"{path}:{line}: non-finite value")
    return out


# --- motion capture ----------------------------------------------------------------------
def read_mcs(
    path: str | Path,
    tracks: str = "body",
    lever_arm_frd_m: tuple[float, float, float] = DEFAULT_LEVER_ARM_FRD_M,
) -> list[McsPose]:
    path = Path(path)
    rows = _rows(path)
    header = _header(rows, path)
    poses: list[_Pose] = []
    if header[0].lower() == "objects":  # Vicon Tracker
        poses = _vicon_poses(rows, path)
    else:
        names = [
            ("x_m", "x"),
            ("y_m", "y"),
            ("z_m", "z"),
            ("roll_rad", "roll"),
            ("pitch_rad", "pitch"),
            ("yaw_rad", "yaw"),
        ]
        try:
            idx = [header.index(a) if a in header else header.index(b) for a, b in names]
        except ValueError:
            raise SourceFormatError(
                f"{path}: header needs t_s, x_m, y_m, z_m, roll_rad, pitch_rad, yaw_rad"
            ) from None
        for r in rows[1:]:
            v = _floats(r, idx, path)
            poses.append((_time_ns(header, r, path), v[:3], v[3:], r[0]))
    if not poses:
        raise SourceFormatError(f"{path}: no samples")
    lever_flu = np.array(frd_to_flu(lever_arm_frd_m))
    out = []
    for t, p, e, line in poses:
        pos = np.array(p)
        body = tuple(p)
        if tracks == "body":  # eq. (13): the RIS centre through the lever arm
            pos = pos + euler_zyx_to_matrix(*e) @ lever_flu
        try:
            out.append(
                McsPose(
                    t_ns=t,
                    position_nwu_m=tuple(pos),
                    attitude_nwu_rad=tuple(e),
                    body_position_nwu_m=body if tracks == "body" else None,
                )
            )
        except SchemaError as exc:  # out of the message's bounds: say where
            raise SourceFormatError(f"{path}:{line}: {exc}") from None
    return out


def _vicon_poses(rows: list[Row], path: Path) -> list[_Pose]:
    """Vicon Tracker's export: Objects, the rate, the object, the column names, units."""
    if len(rows) < 5:
        raise SourceFormatError(f"{path}: a Vicon export cut short ({len(rows)} of 5 header lines)")
    try:
        rate_hz = float(rows[1][1][0])
    except ValueError:
        rate_hz = math.nan
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise SourceFormatError(f"{path}:{rows[1][0]}: Vicon export without a rate in Hz")
    header = [c.strip().upper() for c in rows[3][1]]
    units = [c.strip().lower() for c in rows[4][1]]
    try:
        idx = [header.index(c) for c in ("RX", "RY", "RZ", "TX", "TY", "TZ")]
    except ValueError:
        raise SourceFormatError(
            f"{path}:{rows[3][0]}: expected RX,RY,RZ,TX,TY,TZ columns"
        ) from None
    if len(units) <= max(idx):
        raise SourceFormatError(f"{path}:{rows[4][0]}: a unit for every column expected")
    ang = math.pi / 180 if units[idx[0]].startswith("deg") else 1.0
    lin = 1e-3 if units[idx[3]] == "mm" else 1.0
    poses = []
    for r in rows[5:]:
        line, cells = r
        if len(cells) > idx[3] and not cells[idx[3]].strip():
            continue  # Vicon leaves a gap when it loses the object: skip, never guess
        v = _floats(r, [0, *idx], path)
        poses.append(
            (
                _ns((v[0] - 1) / rate_hz, path, line),
                [x * lin for x in v[4:7]],
                [x * ang for x in v[1:4]],
                line,
            )
        )
    return poses


# --- VNA --------------------------------------------------------------------------------
_TS_TIME = re.compile(r"!\s*t_s\s*[=:]\s*([-+0-9.eE]+)")


def _touchstone_s21(path: Path, carrier_hz: float) -> tuple[float | None, float]:
    """(time from the comment, |S21| dB at the carrier) of one .s2p sweep."""
    unit, fmt = 1e9, "MA"
    t_s = None
    data: list[list[float]] = []
    try:
        text = path.read_text(encoding="utf-8-sig")  # a BOM, as Windows tools write
    except OSError as exc:
        raise SourceFormatError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise SourceFormatError(f"{path}: not UTF-8 text") from None
    for n, raw in enumerate(text.splitlines(), start=1):
        try:
            if m := _TS_TIME.match(raw.strip()):
                t_s = float(m.group(1))
            line = raw.split("!")[0].strip()
            if not line:
                continue
            if line.startswith("#"):
                opts = line[1:].upper().split() or ["GHZ"]
                unit = {"HZ": 1.0, "KHZ": 1e3, "MHZ": 1e6, "GHZ": 1e9}.get(opts[0], 1e9)
                fmt = next((o for o in opts if o in ("MA", "DB", "RI")), "MA")
                continue
            values = [float(x) for x in line.split()]
        except ValueError:
            raise SourceFormatError(f"{path}:{n}: expected numbers") from None
        if len(values) != 9 or not all(map(math.isfinite, values)):
            raise SourceFormatError(f"{path}:{n}: a 2-port line has 9 finite numbers")
        data.append(values)
    if not data:
        raise SourceFormatError(f"{path}: no data lines")
    arr = np.array(data)
    i = int(np.argmin(np.abs(arr[:, 0] * unit - carrier_hz)))
    a, b = arr[i, 3], arr[i, 4]  # S21 is the second pair in 2-port order S11 S21 S12 S22
    magnitude = math.hypot(a, b) if fmt == "RI" else a
    if fmt != "DB" and not magnitude > 0:
        raise SourceFormatError(f"{path}: |S21| at the carrier is {magnitude}, no level in dB")
    return t_s, a if fmt == "DB" else 20 * math.log10(magnitude)


class VnaSample(NamedTuple):
    """One sweep on the VNA's own clock, before alignment: a lab clock may start below
    zero (behind the RIS log's), where no bus message's time may be."""

    t_ns: int
    s21_db: float


def read_vna(
    paths: Sequence[str | Path], carrier_hz: float = DEFAULT_CARRIER_HZ, period_s: float = 0.02
) -> list[VnaSample]:
    paths = [Path(p) for p in paths]
    if all(p.suffix.lower() == ".s2p" for p in paths):
        out = []
        for k, p in enumerate(sorted(paths)):
            t_s, db = _touchstone_s21(p, carrier_hz)
            t_ns = _ns(t_s if t_s is not None else k * period_s, p, 1)
            out.append(VnaSample(t_ns, db))
        return sorted(out, key=lambda v: v.t_ns)
    if len(paths) != 1:
        raise SourceFormatError("--vna: one CSV file, or any number of .s2p files")
    path = paths[0]
    rows = _rows(path)
    header = _header(rows, path)
    out = []
    if "s21_db" in header:
        i = header.index("s21_db")
        out = [VnaSample(_time_ns(header, r, path), _floats(r, [i], path)[0]) for r in rows[1:]]
    elif {"freq_hz", "re", "im"} <= set(header):
        sweeps: dict[int, list[tuple[float, complex]]] = {}
        ifr, ire, iim = header.index("freq_hz"), header.index("re"), header.index("im")
        for r in rows[1:]:
            f, re_, im_ = _floats(r, [ifr, ire, iim], path)
            if re_ == im_ == 0.0:
                raise SourceFormatError(f"{path}:{r[0]}: S21 of 0, no level in dB")
            sweeps.setdefault(_time_ns(header, r, path), []).append((f, complex(re_, im_)))
        for t, pts in sorted(sweeps.items()):
            f, s = min(pts, key=lambda x: abs(x[0] - carrier_hz))
            out.append(VnaSample(t, 20 * math.log10(abs(s))))
    else:
        raise SourceFormatError(f"{path}: header needs s21_db, or freq_hz, re and im")
    if not out:
        raise SourceFormatError(f"{path}: no samples")
    return out


# --- RIS controller log -------------------------------------------------------------------
HEX_PATTERN = re.compile(r"(?:0[xX])?([0-9A-F]+)")


def read_ris_log(
    path: str | Path, n_elements: int = 120
) -> tuple[list[RisLatched], list[RisApplied]]:
    """The board's patterns: upper-case hex of n_elements bits (the board's own replies,
    docs/ris-board.md, Protocol), times that never go backwards."""
    path = Path(path)
    rows = _rows(path)
    header = _header(rows, path)
    if "hex" not in header:
        raise SourceFormatError(f"{path}: header needs t_s (or t_ns) and hex")
    ih = header.index("hex")
    digits = -(-n_elements // 4)
    latched, applied = [], []
    t_last = -1
    for k, r in enumerate(rows[1:]):
        line, cells = r
        t = _time_ns(header, r, path)
        if t < t_last:
            raise SourceFormatError(
                f"{path}:{line}: time goes backwards ({t / S:.6f} s after {t_last / S:.6f} s)"
            )
        t_last = t
        text = cells[ih].strip() if ih < len(cells) else ""
        m = HEX_PATTERN.fullmatch(text)
        if m is None or len(m.group(1)) != digits:
            raise SourceFormatError(
                f"{path}:{line}: not a pattern of {digits} upper-case hex digits: {text[:40]!r}"
            )
        hex_ = m.group(1)
        try:
            kind = cells[header.index("kind")].strip() if "kind" in header else None
            mode = cells[header.index("mode")].strip() if "mode" in header else None
            latched.append(RisLatched(t_ns=t, hex=hex_))
            applied.append(
                RisApplied(
                    seq=k,
                    hex=hex_,
                    t_sent_ns=t,
                    t_applied_ns=t,
                    rtt_ns=0,
                    source="config",
                    kind=kind or None,  # type: ignore[arg-type]
                    mode=mode or None,  # type: ignore[arg-type]
                )
            )
        except (IndexError, ValueError) as exc:  # a short row, an unknown kind or mode
            raise SourceFormatError(f"{path}:{line}: {exc}") from None
    if not latched:
        raise SourceFormatError(f"{path}: no patterns")
    if "kind" not in header or "mode" not in header:
        kinds = infer_kinds([a.t_applied_ns for a in applied], [a.hex for a in applied])
        applied = [
            RisApplied.from_dict({**a.to_dict(), "kind": a.kind or kind, "mode": a.mode or mode})
            for a, (kind, mode) in zip(applied, kinds, strict=True)
        ]
    return latched, applied


# The optimizer's alternation toggles optimum and off on every update (50 Hz, docs/
# channel-and-solver.md, Modes): toggles at most this far apart, ALT_MIN_TOGGLES in a
# row, are alternation. The paper's phases are 10 s of it.
ALT_MAX_STEP_NS = 100_000_000
ALT_MIN_TOGGLES = 3


def infer_kinds(t_ns: Sequence[int], hexes: Sequence[str]) -> list[tuple[str, str]]:
    """(kind, mode) of each pattern of a log that does not say (docs/lab-data.md,
    The RIS log): inside a run of optimum/off toggles, mode ``alternate`` and kind
    ``off`` for the all-zero pattern, ``optimal`` for the other; outside one, an
    all-zero pattern between two others is an optimum that is all zeros (``active``,
    ``optimal``), a run of them is the off mode; every other pattern is ``active``."""
    zero = [set(h) == {"0"} for h in hexes]
    n = len(zero)
    toggle = [
        zero[j] != zero[j + 1] and t_ns[j + 1] - t_ns[j] <= ALT_MAX_STEP_NS for j in range(n - 1)
    ]
    alternating = [False] * n
    j = 0
    while j < n - 1:
        if not toggle[j]:
            j += 1
            continue
        end = j
        while end < n - 1 and toggle[end]:
            end += 1
        if end - j >= ALT_MIN_TOGGLES:
            for i in range(j, end + 1):
                alternating[i] = True
        j = end
    out = []
    for i in range(n):
        if alternating[i]:
            out.append(("off" if zero[i] else "optimal", "alternate"))
        elif not zero[i]:
            out.append(("optimal", "active"))
        else:
            between = 0 < i < n - 1 and not zero[i - 1] and not zero[i + 1]
            out.append(("optimal", "active") if between else ("off", "off"))
    return out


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


# ArduPilot's low-pass on the logged gyro, and its default (Copter 4.x), for a log
# that does not record it.
GYRO_FILTER_PARAM = "INS_GYRO_FILTER"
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
