"""The files a trajectory can come from (docs/simulation.md, Trajectories): a waypoints
file (CSV or TOML) and a recorded path (the ``mcs/pose`` of an MCAP recording, or a
DataFlash log's EKF position). Each bad file is one ValueError line naming the setting
and the file."""

from __future__ import annotations

import csv
import math
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from liveris.kernel.frames import euler_zyx_to_matrix
from liveris.kernel.mcap_io import read_messages
from liveris.kernel.mcap_lenient import RecordingError
from liveris.lab.sim.trajectory import RecordedPath, Trajectory, Waypoint
from liveris.lab.sim.vehicle import VehicleConfig
from schemas import keys
from schemas.base import SchemaError
from schemas.messages import McsPose

WAYPOINT_POSITION = ("north_m", "west_m", "up_m")  # the RIS centre, NWU (as target_nwu_m)
WAYPOINT_OPTIONAL = ("yaw_deg", "t_s", "speed_m_s")  # yaw_deg: NWU, counter-clockwise
# The airborne part of a recorded path: from the first to the last pose this far above
# the lowest one (the floor it stood on), so that the ground before and after is not
# flown again.
AIRBORNE_ABOVE_LOWEST_M = 0.3


# A plan, not a recording: a million waypoints took 3.3 GB per 100 000 to build.
MAX_WAYPOINTS = 10_000


def load_waypoints(path: str | Path, lever_arm_frd_m: Sequence[float]) -> tuple[Waypoint, ...]:
    """Waypoints from a CSV (a header row, then one waypoint a row) or a TOML file
    (``[[waypoint]]`` tables), with the keys WAYPOINT_POSITION and any of
    WAYPOINT_OPTIONAL; positions of the RIS centre, flown level (the body through the
    lever arm)."""
    p = Path(path)
    where = f"waypoints (--waypoints): {p}"
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(
            f"{where}: cannot read it ({getattr(exc, 'strerror', None) or exc})"
        ) from None
    rows: list[tuple[str, Mapping[str, Any]]] = []
    if p.suffix.lower() == ".toml":
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{where}: {exc}") from None
        tables = doc.get("waypoint")
        if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
            raise ValueError(f"{where}: expected [[waypoint]] tables")
        rows = [(f"waypoint {i}", t) for i, t in enumerate(tables, 1)]
    else:
        reader = csv.DictReader(text.splitlines())
        missing = [k for k in WAYPOINT_POSITION if k not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{where}: no column {', '.join(missing)} in the header")
        rows = [(f"line {reader.line_num}", r) for r in reader]
    if len(rows) > MAX_WAYPOINTS:
        raise ValueError(f"{where}: {len(rows)} waypoints, more than {MAX_WAYPOINTS}")
    if not rows:
        raise ValueError(f"{where}: no waypoints")
    lever = np.asarray(lever_arm_frd_m, dtype=float)
    out = []
    for at, row in rows:
        unknown = set(row) - set(WAYPOINT_POSITION) - set(WAYPOINT_OPTIONAL)
        if unknown:
            raise ValueError(f"{where}: {at}: unknown key {sorted(map(str, unknown))[0]!r}")
        values = {}
        for key in (*WAYPOINT_POSITION, *WAYPOINT_OPTIONAL):
            raw = row.get(key)
            if raw is None or raw == "":
                if key in WAYPOINT_POSITION:
                    raise ValueError(f"{where}: {at}: no {key}")
                continue
            try:
                x = float(raw)
            except (TypeError, ValueError):
                raise ValueError(f"{where}: {at}: {key} {raw!r} is not a number") from None
            if not math.isfinite(x) or abs(x) > 1e4:
                raise ValueError(f"{where}: {at}: {key} {raw!r} out of range")
            values[key] = x
        if "t_s" in values and "speed_m_s" in values:
            raise ValueError(f"{where}: {at}: give t_s or speed_m_s, not both")
        speed = values.get("speed_m_s")
        if speed is not None and not 0.2 <= speed <= 2.0:
            raise ValueError(f"{where}: {at}: speed_m_s must be in 0.2..2, got {speed:g}")
        ris_ned = np.array([values["north_m"], -values["west_m"], -values["up_m"]])
        yaw_deg = values.get("yaw_deg")
        out.append(
            Waypoint(
                position_ned_m=tuple(float(x) for x in ris_ned - lever),  # type: ignore[arg-type]
                yaw_rad=None if yaw_deg is None else -math.radians(yaw_deg),
                t_s=values.get("t_s"),
                speed_m_s=speed,
            )
        )
    times = [w.t_s for w in out if w.t_s is not None]
    if times and len(times) != len(out):
        raise ValueError(f"{where}: t_s on every waypoint or on none")
    return tuple(out)


def load_recorded(path: str | Path, lever_arm_frd_m: Sequence[float]) -> RecordedPath:
    """The body's path in a recording's ``mcs/pose`` (``body_position_nwu_m`` when
    there, else the RIS centre less the lever arm turned by the attitude, eq. 13) or a
    DataFlash log's EKF position (``.bin``), its airborne part only."""
    p = Path(path)
    where = f"path (--path): {p}"
    if not p.is_file():
        raise ValueError(f"{where}: no such file")
    if p.suffix.lower() == ".bin":
        from liveris.analysis.sources import SourceFormatError
        from liveris.analysis.sources.dataflash_states import read_bin

        try:
            states = read_bin(p)
        except SourceFormatError as exc:  # names the file
            raise ValueError(f"path (--path): {exc}") from None
        except OSError as exc:
            raise ValueError(f"{where}: {exc.strerror or exc}") from None
        t = np.array([s.t_rx_ns for s in states], dtype=np.int64)
        pos = np.array([s.position_ned_m for s in states], dtype=float).reshape(-1, 3)
        yaw = np.array([s.attitude_ned_rad[2] for s in states], dtype=float)
    else:
        lever = np.asarray(lever_arm_frd_m, dtype=float)
        t_l, pos_l, yaw_l = [], [], []
        try:
            for m in read_messages(p, [keys.MCS_POSE]):
                try:
                    pose = McsPose.decode(m.payload)
                except SchemaError:
                    continue  # the recorder keeps what services reject; so do we
                roll, pitch, yaw_nwu = pose.attitude_nwu_rad
                if pose.body_position_nwu_m is not None:
                    n, w, u = pose.body_position_nwu_m
                    body = np.array([n, -w, -u])
                else:
                    n, w, u = pose.position_nwu_m
                    r_ned = euler_zyx_to_matrix(roll, -pitch, -yaw_nwu)
                    body = np.array([n, -w, -u]) - r_ned @ lever
                t_l.append(pose.t_ns)
                pos_l.append(body)
                yaw_l.append(-yaw_nwu)
        except RecordingError as exc:  # names the file
            raise ValueError(f"path (--path): {exc}") from None
        except OSError as exc:
            raise ValueError(f"{where}: {exc.strerror or exc}") from None
        t = np.array(t_l, dtype=np.int64)
        pos = np.array(pos_l, dtype=float).reshape(-1, 3)
        yaw = np.array(yaw_l, dtype=float)
    order = np.argsort(t, kind="stable")
    t, pos, yaw = t[order], pos[order], yaw[order]
    keep = np.concatenate([[True], np.diff(t) > 0]) if len(t) else np.zeros(0, bool)
    t, pos, yaw = t[keep], pos[keep], yaw[keep]
    if len(t) >= 2:
        height = -pos[:, 2]
        high = np.flatnonzero(height >= height.min() + AIRBORNE_ABOVE_LOWEST_M)
        if len(high) >= 2:
            t, pos, yaw = (x[high[0] : high[-1] + 1] for x in (t, pos, yaw))
    if len(t) < 2:
        raise ValueError(f"{where}: {len(t)} poses; a path needs at least 2")
    return RecordedPath((t - t[0]) / 1e9, pos, np.unwrap(yaw))


def flight_trajectory(vehicle: VehicleConfig) -> Trajectory | None:
    """The trajectory ``vehicle`` flies, its files read (None: a hover); ValueError,
    one line naming the setting, for a file that cannot be flown."""
    lever = vehicle.lever_arm_frd_m
    waypoints = (
        load_waypoints(vehicle.waypoints, lever) if vehicle.trajectory == "waypoints" else ()
    )
    recorded = load_recorded(vehicle.path, lever) if vehicle.trajectory == "recorded" else None
    try:
        return vehicle.build_trajectory(waypoints, recorded)
    except ValueError as exc:
        if vehicle.trajectory != "waypoints":
            raise
        if str(exc).startswith("waypoints (--waypoints)"):
            raise
        raise ValueError(f"waypoints (--waypoints): {vehicle.waypoints}: {exc}") from None
