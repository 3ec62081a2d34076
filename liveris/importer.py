"""``liveris import``: a recording from what a lab has.

Sources and their formats:
  --bin LOG.bin    ArduPilot DataFlash: EKF3 ``XKF1`` (core 0) or EKF2 ``NKF1``
                   (TimeUS, Roll/Pitch/Yaw deg, VN VE VD, PN PE PD) and ``IMU``
                   (instance 0: GyrX/Y/Z rad/s, AccX/Y/Z m/s^2) -> uav/state, one per EKF
                   record with the newest IMU sample at or before it.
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
                   ``kind``, ``mode``) -> ris/latched and ris/applied.

Clocks: the recording runs on the RIS log's clock when there is one, else on the
motion capture's, else on the flight controller's. The flight controller is aligned
to the motion capture by cross-correlating positions, the VNA to the RIS log by the
deliberate optimal/off switching; offsets that no signal ties together are taken
from ``--mcs-offset-s`` / ``--vna-offset-s`` (default 0: the same clock).
"""

from __future__ import annotations

import csv
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from liveris.frames import euler_zyx_to_matrix, frd_to_flu, ned_to_nwu
from liveris.sync import find_offset
from schemas.messages import McsPose, RisApplied, RisLatched, UavState, VnaS21
from services.predictor.core import DEFAULT_LEVER_ARM_FRD_M, predict_last_ekf
from services.recorder.mcap_io import FlightWriter

S = 1_000_000_000


class SourceFormatError(ValueError):
    """A source file that cannot be read as its format says; one line, names the file."""


@dataclass
class Imported:
    states: list[UavState] = field(default_factory=list)
    mcs: list[McsPose] = field(default_factory=list)
    vna: list[VnaS21] = field(default_factory=list)
    latched: list[RisLatched] = field(default_factory=list)
    applied: list[RisApplied] = field(default_factory=list)
    offsets_ms: dict[str, float] = field(default_factory=dict)


# --- DataFlash ---------------------------------------------------------------------------
def read_bin(path: str | Path) -> list[UavState]:
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import DFReader

    try:
        log = DFReader.DFReader_binary(str(path), zero_time_base=False)
    except Exception as exc:  # pymavlink raises anything on a file it cannot parse
        raise SourceFormatError(f"{path}: not a DataFlash log ({exc})") from None
    ekf: dict[str, list[tuple[int, Any]]] = {"XKF1": [], "NKF1": []}
    imu: list[tuple[int, tuple, tuple]] = []
    while (m := log.recv_match(type=["XKF1", "NKF1", "IMU"])) is not None:
        kind = m.get_type()
        t_ns = int(m.TimeUS) * 1000
        if kind in ekf:
            if getattr(m, "C", 0) == 0:  # core 0, the primary lane
                ekf[kind].append((t_ns, m))
        elif getattr(m, "I", 0) == 0:
            imu.append((t_ns, (m.AccX, m.AccY, m.AccZ), (m.GyrX, m.GyrY, m.GyrZ)))
    records = ekf["XKF1"] or ekf["NKF1"]
    if not records:
        raise SourceFormatError(f"{path}: no XKF1 or NKF1 records")
    if not imu:
        raise SourceFormatError(f"{path}: no IMU records")
    t_imu = [t for t, _, _ in imu]
    states = []
    for seq, (t_ns, m) in enumerate(records):
        i = max(0, int(np.searchsorted(t_imu, t_ns, side="right")) - 1)
        t_i, acc, gyr = imu[i]
        yaw = math.radians(m.Yaw)
        states.append(
            UavState(
                seq=seq,
                t_rx_ns=t_ns,
                position_ned_m=(m.PN, m.PE, m.PD),
                velocity_ned_m_s=(m.VN, m.VE, m.VD),
                attitude_ned_rad=(
                    math.radians(m.Roll),
                    math.radians(m.Pitch),
                    math.atan2(math.sin(yaw), math.cos(yaw)),
                ),
                accel_body_m_s2=tuple(acc),
                gyro_body_rad_s=tuple(gyr),
                t_fc_position_ns=t_ns,
                t_fc_attitude_ns=t_ns,
                t_fc_imu_ns=t_i,
                t_sample_ns=t_ns,
            )
        )
    return states


# --- CSV helpers -------------------------------------------------------------------------
def _rows(path: str | Path) -> list[list[str]]:
    try:
        with open(path, newline="") as f:
            return [r for r in csv.reader(f) if r and any(c.strip() for c in r)]
    except OSError as exc:
        raise SourceFormatError(f"{path}: cannot read ({exc.strerror})") from None


def _time_ns(header: list[str], row: list[str], path: Path) -> int:
    if "t_ns" in header:
        return int(row[header.index("t_ns")])
    for name in ("t_s", "time_s", "time"):
        if name in header:
            return round(float(row[header.index(name)]) * S)
    raise SourceFormatError(f"{path}: no t_s or t_ns column")


def _floats(row: list[str], idx: Sequence[int], path: Path, line: int) -> list[float]:
    try:
        out = [float(row[i]) for i in idx]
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
    poses: list[tuple[int, list[float], list[float]]] = []
    if rows and rows[0][0].strip().lower() == "objects":  # Vicon Tracker
        try:
            rate_hz = float(rows[1][0])
        except (IndexError, ValueError):
            raise SourceFormatError(f"{path}: Vicon export without a rate on line 2") from None
        header = [c.strip().upper() for c in rows[3]]
        units = [c.strip().lower() for c in rows[4]]
        try:
            idx = [header.index(c) for c in ("RX", "RY", "RZ", "TX", "TY", "TZ")]
        except ValueError:
            raise SourceFormatError(
                f"{path}: expected RX,RY,RZ,TX,TY,TZ columns on line 4"
            ) from None
        ang = math.pi / 180 if units[idx[0]].startswith("deg") else 1.0
        lin = 1e-3 if units[idx[3]] == "mm" else 1.0
        for n, r in enumerate(rows[5:], start=6):
            if not r[idx[3]].strip():
                continue  # Vicon leaves a gap when it loses the object: skip, never guess
            v = _floats(r, [0, *idx], path, n)
            poses.append(
                (
                    round((v[0] - 1) / rate_hz * S),
                    [x * lin for x in v[4:7]],
                    [x * ang for x in v[1:4]],
                )
            )
    else:
        header = [c.strip() for c in rows[0]]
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
        for n, r in enumerate(rows[1:], start=2):
            v = _floats(r, idx, path, n)
            poses.append((_time_ns(header, r, path), v[:3], v[3:]))
    if not poses:
        raise SourceFormatError(f"{path}: no samples")
    lever_flu = np.array(frd_to_flu(lever_arm_frd_m))
    out = []
    for t, p, e in poses:
        pos = np.array(p)
        body = tuple(p)
        if tracks == "body":  # eq. (13): the RIS centre through the lever arm
            pos = pos + euler_zyx_to_matrix(*e) @ lever_flu
        out.append(
            McsPose(
                t_ns=t,
                position_nwu_m=tuple(pos),
                attitude_nwu_rad=tuple(e),
                body_position_nwu_m=body if tracks == "body" else None,
            )
        )
    return out


# --- VNA --------------------------------------------------------------------------------
_TS_TIME = re.compile(r"!\s*t_s\s*[=:]\s*([-+0-9.eE]+)")


def _touchstone_s21(path: Path, carrier_hz: float) -> tuple[float | None, float]:
    """(time from the comment, |S21| dB at the carrier) of one .s2p sweep."""
    unit, fmt = 1e9, "MA"
    t_s = None
    data: list[list[float]] = []
    for line in path.read_text().splitlines():
        if m := _TS_TIME.match(line.strip()):
            t_s = float(m.group(1))
        line = line.split("!")[0].strip()
        if not line:
            continue
        if line.startswith("#"):
            opts = line[1:].upper().split()
            unit = {"HZ": 1.0, "KHZ": 1e3, "MHZ": 1e6, "GHZ": 1e9}.get(opts[0], 1e9)
            fmt = next((o for o in opts if o in ("MA", "DB", "RI")), "MA")
            continue
        data.append([float(x) for x in line.split()])
    if not data:
        raise SourceFormatError(f"{path}: no data lines")
    arr = np.array(data)
    if arr.shape[1] < 5:
        raise SourceFormatError(f"{path}: not a 2-port file")
    i = int(np.argmin(np.abs(arr[:, 0] * unit - carrier_hz)))
    a, b = arr[i, 3], arr[i, 4]  # S21 is the second pair in 2-port order S11 S21 S12 S22
    if fmt == "RI":
        db = 20 * math.log10(math.hypot(a, b))
    elif fmt == "DB":
        db = a
    else:
        db = 20 * math.log10(a)
    return t_s, db


def read_vna(
    paths: Sequence[str | Path], carrier_hz: float = 5.385e9, period_s: float = 0.02
) -> list[VnaS21]:
    paths = [Path(p) for p in paths]
    if all(p.suffix.lower() == ".s2p" for p in paths):
        out = []
        for k, p in enumerate(sorted(paths)):
            t_s, db = _touchstone_s21(p, carrier_hz)
            out.append(
                VnaS21(t_ns=round((t_s if t_s is not None else k * period_s) * S), s21_db=db)
            )
        return sorted(out, key=lambda v: v.t_ns)
    if len(paths) != 1:
        raise SourceFormatError("--vna: one CSV file, or any number of .s2p files")
    path = paths[0]
    rows = _rows(path)
    header = [c.strip() for c in rows[0]]
    if "s21_db" in header:
        i = header.index("s21_db")
        return [
            VnaS21(t_ns=_time_ns(header, r, path), s21_db=_floats(r, [i], path, n)[0])
            for n, r in enumerate(rows[1:], start=2)
        ]
    if {"freq_hz", "re", "im"} <= set(header):
        sweeps: dict[int, list[tuple[float, complex]]] = {}
        ifr, ire, iim = header.index("freq_hz"), header.index("re"), header.index("im")
        for n, r in enumerate(rows[1:], start=2):
            f, re_, im_ = _floats(r, [ifr, ire, iim], path, n)
            sweeps.setdefault(_time_ns(header, r, path), []).append((f, complex(re_, im_)))
        out = []
        for t, pts in sorted(sweeps.items()):
            f, s = min(pts, key=lambda x: abs(x[0] - carrier_hz))
            out.append(VnaS21(t_ns=t, s21_db=20 * math.log10(abs(s))))
        return out
    raise SourceFormatError(f"{path}: header needs s21_db, or freq_hz, re and im")


# --- RIS controller log -------------------------------------------------------------------
def read_ris_log(path: str | Path) -> tuple[list[RisLatched], list[RisApplied]]:
    path = Path(path)
    rows = _rows(path)
    header = [c.strip() for c in rows[0]]
    if "hex" not in header:
        raise SourceFormatError(f"{path}: header needs t_s (or t_ns) and hex")
    ih = header.index("hex")
    latched, applied = [], []
    for n, r in enumerate(rows[1:], start=2):
        t = _time_ns(header, r, path)
        hex_ = r[ih].strip().upper().removeprefix("0X")
        if not re.fullmatch(r"[0-9A-F]+", hex_):
            raise SourceFormatError(f"{path}:{n}: not a hex pattern: {r[ih]!r}")
        kind = (
            r[header.index("kind")].strip()
            if "kind" in header
            else ("off" if set(hex_) == {"0"} else "optimal")
        )
        mode = r[header.index("mode")].strip() if "mode" in header else None
        latched.append(RisLatched(t_ns=t, hex=hex_))
        applied.append(
            RisApplied(
                seq=n - 2,
                hex=hex_,
                t_sent_ns=t,
                t_applied_ns=t,
                rtt_ns=0,
                source="config",
                kind=kind or None,
                mode=mode or None,
            )
        )
    return latched, applied


# --- alignment ------------------------------------------------------------------------------
def _shift_states(states: list[UavState], offset_ns: int) -> list[UavState]:
    out = []
    for s in states:
        d = s.to_dict()
        d["t_rx_ns"] += offset_ns
        d["t_sample_ns"] = (
            d["t_sample_ns"] if d["t_sample_ns"] is not None else s.t_rx_ns
        ) + offset_ns
        out.append(UavState.from_dict(d))
    return out


def _shift(msgs: list[Any], offset_ns: int, *fields: str) -> list[Any]:
    out = []
    for m in msgs:
        d = m.to_dict()
        for f in fields:
            if d.get(f) is not None:
                d[f] += offset_ns
        out.append(type(m).from_dict(d))
    return out


def align_fc_to_mcs(states: list[UavState], mcs: list[McsPose]) -> tuple[int, float]:
    """Offset of the flight-controller clock against motion capture, by position."""
    ekf = [predict_last_ekf(s.position_ned_m, s.attitude_ned_rad) for s in states]
    P = np.array([ned_to_nwu(p.position_ned_m) for p in ekf])
    axis = int(np.argmax(P.std(axis=0)))
    t_fc = np.array([s.t_ref_ns for s in states], dtype=np.int64)
    t_m = np.array([m.t_ns for m in mcs], dtype=np.int64)
    y = np.array([m.position_nwu_m[axis] for m in mcs])
    # reference: motion capture; signal: EKF. Offset puts EKF times on the mocap clock.
    span = max(1.0, (t_fc[-1] - t_fc[0]) / S / 2)
    off = find_offset(t_m, y, t_fc, P[:, axis], max_lag_s=min(span, 30.0), ref_is_step=False)
    return off.offset_ns, off.peak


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
) -> Imported:
    imp = Imported()
    if ris_log:
        imp.latched, imp.applied = read_ris_log(ris_log)
    if mcs_path:
        # On the RIS log's clock if there is one (offset given), else the mocap is master.
        mcs = read_mcs(mcs_path, mcs_tracks)
        imp.mcs = _shift(mcs, round(mcs_offset_s * S), "t_ns") if ris_log else mcs
        if ris_log:
            imp.offsets_ms["mcs"] = mcs_offset_s * 1e3
    if bin_path:
        states = read_bin(bin_path)
        if fc_offset_s is not None:
            off = round(fc_offset_s * S)
        elif imp.mcs:
            off, peak = align_fc_to_mcs(states, imp.mcs)
            imp.offsets_ms["fc_correlation"] = peak
        else:
            off = 0
        imp.states = _shift_states(states, off)
        imp.offsets_ms["fc"] = off / 1e6
    if vna_paths:
        vna = read_vna(vna_paths, period_s=vna_period_s)
        if imp.latched:
            t_ref = np.array([x.t_ns for x in imp.latched], dtype=np.int64)
            x = np.array([0.0 if set(x.hex) == {"0"} else 1.0 for x in imp.latched])
            off = find_offset(
                t_ref,
                x,
                np.array([v.t_ns for v in vna], dtype=np.int64),
                np.array([v.s21_db for v in vna]),
                max_lag_s=max(2.0, abs(vna_offset_s) + 2.0),
            ).offset_ns
        else:
            off = round(vna_offset_s * S)
        imp.vna = _shift(vna, off, "t_ns")
        imp.offsets_ms["vna"] = off / 1e6
    return imp


def write(imp: Imported, out: str | Path, metadata: dict[str, str]) -> dict[str, int]:
    topics = [
        ("uav/state", imp.states, "t_rx_ns"),
        ("mcs/pose", imp.mcs, "t_ns"),
        ("vna/s21", imp.vna, "t_ns"),
        ("ris/latched", imp.latched, "t_ns"),
        ("ris/applied", imp.applied, "t_applied_ns"),
    ]
    items = sorted(
        ((getattr(m, f), topic, m) for topic, msgs, f in topics for m in msgs), key=lambda x: x[0]
    )
    with open(out, "wb") as fh:
        w = FlightWriter(
            fh,
            metadata={**metadata, **{f"offset_{k}_ms": str(v) for k, v in imp.offsets_ms.items()}},
        )
        for t, topic, m in items:
            w.add(topic, m.encode(), t)
        w.finish()
    return {topic: len(msgs) for topic, msgs, _ in topics if msgs}
