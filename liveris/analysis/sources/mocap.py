"""mcs/pose from motion capture, NWU: Vicon Tracker's export (lines: ``Objects``, rate
in Hz, object name, ``Frame,Sub Frame,RX,RY,RZ,TX,TY,TZ``, units; RX/RY/RZ read as
roll/pitch/yaw (fixed-axis XYZ = ZYX Euler) in the units row's deg or rad, TX/TY/TZ in
mm or m), or generic CSV with a header ``t_s`` (or ``t_ns``), ``x_m y_m z_m roll_rad
pitch_rad yaw_rad``. The tracked body is carried to the RIS centre through the lever
arm (eq. 13) unless it tracks the RIS itself (``tracks="ris"``)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from liveris.analysis.sources import SourceFormatError
from liveris.analysis.sources.rows import (
    Row,
    header_of,
    read_rows,
    row_floats,
    row_time_ns,
    seconds_ns,
)
from liveris.kernel.frames import euler_zyx_to_matrix, frd_to_flu
from liveris.kernel.ris import DEFAULT_LEVER_ARM_FRD_M
from schemas.base import SchemaError
from schemas.messages import McsPose

_Pose = tuple[int, list[float], list[float], int]  # (t_ns, position, attitude, line)


def read_mcs(
    path: str | Path,
    tracks: str = "body",
    lever_arm_frd_m: tuple[float, float, float] = DEFAULT_LEVER_ARM_FRD_M,
) -> list[McsPose]:
    path = Path(path)
    rows = read_rows(path)
    header = header_of(rows, path)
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
            v = row_floats(r, idx, path)
            poses.append((row_time_ns(header, r, path), v[:3], v[3:], r[0]))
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
        v = row_floats(r, [0, *idx], path)
        poses.append(
            (
                seconds_ns((v[0] - 1) / rate_hz, path, line),
                [x * lin for x in v[4:7]],
                [x * ang for x in v[1:4]],
                line,
            )
        )
    return poses
