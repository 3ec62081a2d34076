"""Reference trajectories against hand-derived geometry (docs/simulation.md,
Trajectories): a circle's period 2 pi r / v and constant |a| = v^2 / r, a figure 8 and a
line through the target, velocity and acceleration continuous, travel yaw along the
velocity; waypoint files and recorded paths round trip."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from liveris.kernel.mcap_io import FlightWriter
from liveris.lab.sim.paths import load_recorded, load_waypoints
from liveris.lab.sim.trajectory import Shape, TimeLaw, Trajectory, build
from schemas import keys
from schemas.messages import McsPose

CENTRE = np.array([1.2, 0.0, -1.735])  # hover point of scenario (ii): body origin, NED
LEVER = (0.0, 0.0, 0.265)
DT = 0.001


def sample(tr: Trajectory, dt: float = DT):
    t = np.arange(0.0, tr.duration_s + dt, dt)
    return t, tr.sample(t)


def phase_mask(tr: Trajectory, t: np.ndarray, name: str) -> np.ndarray:
    t0, out = 0.0, np.zeros(len(t), bool)
    for n, d in tr.phases():
        if n == name:
            out |= (t >= t0) & (t < t0 + d)
        t0 += d
    return out


def test_circle_period_radius_and_acceleration() -> None:
    r, v = 1.5, 1.0
    tr = build(Shape(kind="circle", radius_m=r, speed_m_s=v, laps=3), CENTRE)
    t, ref = sample(tr)
    speed = np.linalg.norm(ref.velocity_ned_m_s, axis=1)
    cruise = phase_mask(tr, t, "circle") & (np.abs(speed - v) < 1e-9)
    assert cruise.sum() * DT > 2 * 2 * math.pi * r / v  # two laps at cruise
    centre = CENTRE + np.array([0.0, 0.0, 0.0])  # the circle is around the target
    radius = np.linalg.norm(ref.position_ned_m[cruise] - centre, axis=1)
    np.testing.assert_allclose(radius, r, atol=1e-6)
    accel = np.linalg.norm(ref.accel_ned_m_s2[cruise], axis=1)
    np.testing.assert_allclose(accel, v**2 / r, rtol=1e-4)
    # one period later the same point, at cruise
    period_steps = round(2 * math.pi * r / v / DT)
    idx = np.flatnonzero(cruise)
    idx = idx[np.isin(idx + period_steps, idx)]
    gap = np.linalg.norm(ref.position_ned_m[idx + period_steps] - ref.position_ned_m[idx], axis=1)
    assert gap.max() < v * DT  # within one step of travel (the period rounded to a step)
    assert np.all(ref.position_ned_m[:, 2] == CENTRE[2])  # level


def test_figure8_and_line_pass_through_the_target() -> None:
    v = 1.0
    eight = build(Shape(kind="figure8", speed_m_s=v), CENTRE)
    t, ref = sample(eight)
    mid = (t > 0.25 * eight.duration_s) & (t < 0.75 * eight.duration_s)
    d = np.linalg.norm(ref.position_ned_m[mid] - CENTRE, axis=1)
    assert d.min() <= v * DT / 2 + 1e-9  # passes the centre half-way, at speed
    assert np.linalg.norm(ref.velocity_ned_m_s[mid][d.argmin()]) == pytest.approx(v, rel=1e-6)
    line = build(Shape(kind="line", speed_m_s=v, line_length_m=4.0, line_heading_rad=0.5), CENTRE)
    t, ref = sample(line)
    passes = phase_mask(line, t, "line")
    d = np.linalg.norm(ref.position_ned_m[passes] - CENTRE, axis=1)
    assert d.min() <= v * DT / 2 + 1e-9
    vel = ref.velocity_ned_m_s[passes][d.argmin()]
    np.testing.assert_allclose(
        np.abs(vel), v * np.abs([math.cos(0.5), math.sin(0.5), 0]), atol=1e-9
    )
    # the ends of the line, 2 m either side
    far = np.linalg.norm(ref.position_ned_m - CENTRE, axis=1).max()
    assert far == pytest.approx(2.0, abs=1e-9)


@pytest.mark.parametrize("kind", ["line", "circle", "figure8"])
@pytest.mark.parametrize("yaw_mode", ["fixed", "travel"])
def test_reference_is_continuous_and_starts_and_ends_at_rest(kind: str, yaw_mode: str) -> None:
    s = Shape(kind=kind, speed_m_s=1.0, yaw_mode=yaw_mode)
    tr = build(s, CENTRE)
    _, ref = sample(tr)
    a_peak = np.linalg.norm(ref.accel_ned_m_s2, axis=1).max()
    dv = np.linalg.norm(np.diff(ref.velocity_ned_m_s, axis=0), axis=1)
    assert dv.max() <= a_peak * DT * 1.001  # no step in velocity, anywhere
    # nor in acceleration: a step would be the ramp's 2 m/s²; the largest jerk here is
    # a ramp's c pi^2 / (2 T_r^2) = 4 m/s³ at 1 m/s and 2 m/s²
    da = np.linalg.norm(np.diff(ref.accel_ned_m_s2, axis=0), axis=1)
    assert da.max() < 0.02
    # yaw: a turn's peak rate, or travel along a curve, kappa v = |a_n| / v <= 2.7 / 1
    yaw_rate = max(s.yaw_rate_rad_s, s.max_accel_m_s2 / s.speed_m_s)
    assert np.abs(np.diff(ref.yaw_rad)).max() <= yaw_rate * DT * 1.001
    for k in (0, -1):
        np.testing.assert_allclose(ref.velocity_ned_m_s[k], 0, atol=1e-6)
        np.testing.assert_allclose(ref.accel_ned_m_s2[k], 0, atol=1e-3)
        np.testing.assert_allclose(ref.position_ned_m[k], CENTRE, atol=1e-9)


@pytest.mark.parametrize("kind", ["line", "circle", "figure8"])
def test_travel_yaw_faces_the_velocity(kind: str) -> None:
    tr = build(Shape(kind=kind, speed_m_s=1.0, yaw_mode="travel"), CENTRE)
    _, ref = sample(tr)
    v = ref.velocity_ned_m_s
    moving = np.hypot(v[:, 0], v[:, 1]) > 0.05
    heading = np.arctan2(v[moving, 1], v[moving, 0])
    miss = (ref.yaw_rad[moving] - heading + math.pi) % (2 * math.pi) - math.pi
    assert np.abs(miss).max() < 1e-3


def test_time_law_timed_takes_its_time_at_its_acceleration() -> None:
    law = TimeLaw.timed(5.0, 8.0, 2.0)
    assert law.duration_s == pytest.approx(8.0, rel=1e-12)
    t = np.linspace(0, 8, 80001)
    u, du, ddu = law(t)
    assert u[-1] == pytest.approx(5.0) and du[[0, -1]] == pytest.approx([0, 0], abs=1e-12)
    assert ddu.max() == pytest.approx(2.0, rel=1e-6)
    with pytest.raises(ValueError, match="needs at least"):
        TimeLaw.timed(5.0, 1.0, 2.0)  # 5 m in 1 s: sqrt(2 pi 5 / 2) = 3.96 s at least


def test_waypoints_csv_and_toml_round_trip(tmp_path: Path) -> None:
    csv_path = tmp_path / "wp.csv"
    csv_path.write_text("north_m,west_m,up_m,yaw_deg,t_s\n2.2,0,2,90,4\n2.2,1,2.5,,8\n")
    toml_path = tmp_path / "wp.toml"
    toml_path.write_text(
        "[[waypoint]]\nnorth_m = 2.2\nwest_m = 0\nup_m = 2\nyaw_deg = 90\nt_s = 4\n"
        "[[waypoint]]\nnorth_m = 2.2\nwest_m = 1\nup_m = 2.5\nt_s = 8\n"
    )
    a, b = load_waypoints(csv_path, LEVER), load_waypoints(toml_path, LEVER)
    assert a == b
    # NWU (2.2, 0, 2) of the RIS centre: NED (2.2, 0, -2), the body 0.265 m above it
    assert a[0].position_ned_m == pytest.approx((2.2, 0.0, -2.265))
    assert a[1].position_ned_m == pytest.approx((2.2, -1.0, -2.765))
    assert a[0].yaw_rad == pytest.approx(-math.pi / 2) and a[1].yaw_rad is None
    tr = build(Shape(kind="waypoints"), CENTRE, a)
    assert [n for n, _ in tr.phases()] == ["leg-1", "leg-2"]
    ref = tr.sample(np.array([4.0, 8.0]))  # each waypoint at its time, at rest
    np.testing.assert_allclose(ref.position_ned_m, [w.position_ned_m for w in a], atol=1e-9)
    np.testing.assert_allclose(ref.velocity_ned_m_s, 0, atol=1e-9)
    assert ref.yaw_rad == pytest.approx([-math.pi / 2, -math.pi / 2])


@pytest.mark.parametrize(
    ("text", "error"),
    [
        ("north_m,west_m\n1,2\n", "no column up_m"),
        ("north_m,west_m,up_m\n1,x,2\n", "line 2: west_m 'x' is not a number"),
        ("north_m,west_m,up_m,t_s\n1,0,2,3\n2,0,2,2\n", "waypoint 2: t_s 2 is not after"),
        ("north_m,west_m,up_m,speed_m_s\n1,0,2,3\n", "speed_m_s must be in 0.2..2"),
        ("north_m,west_m,up_m,t_s\n9,0,2,1\n", "needs at least"),
    ],
)
def test_bad_waypoints_are_one_line_naming_the_flag(tmp_path: Path, text: str, error: str) -> None:
    from liveris.lab.sim.paths import flight_trajectory
    from liveris.lab.sim.vehicle import VehicleConfig

    f = tmp_path / "wp.csv"
    f.write_text(text)
    with pytest.raises(ValueError) as exc:
        flight_trajectory(VehicleConfig(trajectory="waypoints", waypoints=str(f)))
    msg = str(exc.value)
    assert "--waypoints" in msg and error in msg and "\n" not in msg


def _circle_poses(with_body: bool) -> tuple[list[McsPose], np.ndarray]:
    """On the floor 1 s, then the body on a circle of 1 m at 0.5 m/s, 2 m up, tilted by
    0.1 rad roll (so that the RIS centre is not straight below the body)."""
    poses, body = [], []
    lever = np.array(LEVER)
    for k in range(1600):
        t = k / 100
        if t < 1:
            b = np.array([2.2, 0.0, 0.3])  # NWU
        else:
            th = 0.5 * (t - 1)  # 0.5 rad/s on r = 1 m
            b = np.array([1.2 + math.cos(th), math.sin(th), 2.0])
        roll = 0.1 if t >= 1 else 0.0
        yaw_nwu = 0.3
        # RIS centre = body + R lever (NED, FRD), then NWU
        cr, sr, cy, sy = math.cos(roll), math.sin(roll), math.cos(-yaw_nwu), math.sin(-yaw_nwu)
        r_ned = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ np.array(
            [[1, 0, 0], [0, cr, -sr], [0, sr, cr]]
        )
        ris_ned = np.array([b[0], -b[1], -b[2]]) + r_ned @ lever
        ris = (ris_ned[0], -ris_ned[1], -ris_ned[2])
        poses.append(
            McsPose(
                t_ns=10**18 + round(t * 1e9),
                position_nwu_m=ris,
                attitude_nwu_rad=(roll, 0.0, yaw_nwu),
                body_position_nwu_m=tuple(b) if with_body else None,
            )
        )
        body.append([b[0], -b[1], -b[2]])
    return poses, np.array(body)


@pytest.mark.parametrize("with_body", [True, False])
def test_a_recorded_path_is_flown_through_its_points(tmp_path: Path, with_body: bool) -> None:
    poses, body_ned = _circle_poses(with_body)
    f = tmp_path / "flight.mcap"
    with open(f, "wb") as out:
        w = FlightWriter(out)
        for p in poses:
            w.add(keys.MCS_POSE, p.encode(), p.t_ns)
        w.finish()
    path = load_recorded(f, LEVER)
    airborne = body_ned[100:]  # the floor before is no part of the flight
    assert len(path.t_s) == len(airborne)
    np.testing.assert_allclose(path.position_ned_m, airborne, atol=1e-9)
    np.testing.assert_allclose(path.yaw_rad, -0.3)
    tr = build(Shape(kind="recorded"), CENTRE, recorded=path)
    assert [n for n, _ in tr.phases()] == ["transit", "recorded"]
    _, ref = sample(tr, 0.005)
    rec = ref.position_ned_m[np.array([n == "recorded" for n in _names(tr, 0.005)])]
    # every recorded point within 2 mm of the reference: the smoothing's bias on a
    # 1 m circle is (0.25 s)^2 / 24 * 0.25 m/s² = 0.65 mm
    nearest = np.array([np.linalg.norm(rec - p, axis=1).min() for p in airborne[::10]])
    assert nearest.max() < 0.002


def _names(tr: Trajectory, dt: float) -> list[str]:
    t = np.arange(0.0, tr.duration_s + dt, dt)
    out, t0 = [""] * len(t), 0.0
    for n, d in tr.phases():
        for i in np.flatnonzero((t >= t0) & (t < t0 + d)):
            out[i] = n
        t0 += d
    return out


def test_a_recording_with_fewer_than_two_poses_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "one.mcap"
    p = _circle_poses(True)[0][500]
    with open(f, "wb") as out:
        w = FlightWriter(out)
        w.add(keys.MCS_POSE, p.encode(), p.t_ns)
        w.finish()
    with pytest.raises(ValueError, match=r"path \(--path\): .*1 poses; a path needs at least 2"):
        load_recorded(f, LEVER)


def test_a_dataflash_log_is_flown_again(tmp_path: Path) -> None:
    from liveris.lab.lab_files import LabFlightConfig, simulate, write
    from liveris.lab.sim.vehicle import VehicleConfig

    vehicle = VehicleConfig(ground_s=1, climb_s=2, hover_s=2, descend_s=2, ground_after_s=1)
    bin_path, _ = write(simulate(LabFlightConfig(vehicle=vehicle)), tmp_path)
    path = load_recorded(bin_path, LEVER)
    height = -path.position_ned_m[:, 2]
    assert height.min() >= 0.6 - 0.05  # the airborne part: 0.3 m above the floor's 0.3 m
    assert height.max() == pytest.approx(-vehicle.hover_ned_m[2], abs=0.1)
    tr = build(Shape(kind="recorded"), CENTRE, recorded=path)
    assert tr.duration_s > path.t_s[-1]


@pytest.mark.parametrize(
    ("rows", "needle"),
    [
        (["1.2,0,-5"], "takes the body to -"),  # a waypoint under the floor
        (["1000,0,2"], "goes 999 m from the hover point"),
        ([f"1.2,0,{2 + 0.001 * (k % 2)}" for k in range(10_001)], "10001 waypoints, more than"),
    ],
)
def test_waypoints_no_lab_could_fly_are_one_line(tmp_path: Path, rows: list, needle: str) -> None:
    from liveris.lab.sim.paths import flight_trajectory
    from liveris.lab.sim.vehicle import VehicleConfig

    f = tmp_path / "wp.csv"
    f.write_text("north_m,west_m,up_m\n" + "\n".join(rows) + "\n")
    with pytest.raises(ValueError, match=r"^waypoints \(--waypoints\): .*" + needle):
        flight_trajectory(VehicleConfig(trajectory="waypoints", waypoints=str(f)))


def test_a_recorded_jump_and_a_flight_of_hours_are_refused(tmp_path: Path) -> None:
    from liveris.lab.sim.vehicle import VehicleConfig

    # 5 m in 10 ms: 200 m/s² where no quadcopter goes past 1 g
    t = np.array([0.0, 1.0, 1.01, 2.0])
    pos = np.array([[1.2, 0, -1.7], [1.2, 0, -1.7], [6.2, 0, -1.7], [6.2, 0, -1.7]])
    from liveris.lab.sim.paths import RecordedPath

    with pytest.raises(ValueError, match=r"^path \(--path\): the recorded path needs"):
        build(Shape(kind="recorded"), CENTRE, recorded=RecordedPath(t, pos, np.zeros(4)))
    with pytest.raises(ValueError, match="more than the 3600 s a simulated flight may last"):
        VehicleConfig(trajectory="line", speed_m_s=2.0, laps=1000)
    with pytest.raises(ValueError, match=r"^line_length_m: at most 100 m"):
        VehicleConfig(trajectory="line", line_length_m=1e9)
