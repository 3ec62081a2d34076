"""Reference trajectories for the simulated vehicle (docs/simulation.md, Trajectories).
Pure: no I/O (liveris/lab/sim/paths.py reads waypoint files and recordings).

A trajectory is a chain of segments, each a function of time giving the body origin's
reference position, velocity and acceleration (NED) and yaw, all continuous: every run
starts and ends at rest with raised-cosine speed ramps (so the acceleration is
continuous too), and a change of yaw between two runs is a turn in place, also a raised
cosine. Every trajectory starts at the hover point (below the RIS target).

- ``line``: out to one end, passes through the target end to end ``laps`` times each
  way, back to the hover point;
- ``circle``: out to the circle (radius ``radius_m`` around the target), ``laps`` laps
  counter-clockwise seen from above, back in;
- ``figure8``: a lemniscate of Gerono through the target, ``laps`` times;
- ``waypoints``: one straight leg to each waypoint, at its time or speed;
- ``recorded``: a transit to a recorded path's start, then the path at its recorded
  timing (a uniform cubic B-spline over it, smoothed: C2, so the acceleration is
  continuous), time-warped by the same ramps at its ends.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

TrajectoryKind = Literal["hover", "line", "circle", "figure8", "waypoints", "recorded"]
YawMode = Literal["fixed", "travel"]
TRAJECTORIES: tuple[str, ...] = ("hover", "line", "circle", "figure8", "waypoints", "recorded")
SPEED_MIN_M_S, SPEED_MAX_M_S = 0.2, 2.0
# As --duration: an hour of flight at most.
MAX_TRAJECTORY_S = 3600.0
# The body origin's height when landed (VehicleConfig.ground_clearance_m): lower is
# under the floor.
MIN_HEIGHT_M = 0.3
# How far from the hover point a trajectory may go: a motion-capture volume is metres.
MAX_REACH_M = 100.0
RECORDED_MAX_ACCEL_M_S2 = 9.81
# The recorded path's own time runs at rate 1 once these ramps are over.
RECORDED_RAMP_S = 1.0
# Resampling and smoothing of a recorded path: 20 Hz, moving average over 0.25 s. The
# B-spline's acceleration is a second difference over 50 ms: 0.2 mm of motion-capture
# noise becomes 0.04 m/s², not the 2 m/s² of the raw 100 Hz samples.
RECORDED_STEP_S = 0.05
RECORDED_SMOOTH_SAMPLES = 5
TRAVEL_MIN_SPEED_M_S = 0.05  # slower than this, a recorded path's travel yaw is held


@dataclass(frozen=True, slots=True)
class Reference:
    """Samples of a reference at n times."""

    position_ned_m: np.ndarray  # (n, 3), body origin
    velocity_ned_m_s: np.ndarray  # (n, 3)
    accel_ned_m_s2: np.ndarray  # (n, 3)
    yaw_rad: np.ndarray  # (n,), NED, unwrapped (continuous)


@dataclass(frozen=True, slots=True)
class Waypoint:
    """One point of a waypoints file, in the vehicle's terms (body origin, NED)."""

    position_ned_m: tuple[float, float, float]
    yaw_rad: float | None = None  # NED; None: keep the previous one
    t_s: float | None = None  # arrival, from the trajectory's start
    speed_m_s: float | None = None  # cruise speed of the leg arriving here


@dataclass(frozen=True, slots=True)
class RecordedPath:
    """A path as it was flown: body origin (NED) and yaw at increasing times."""

    t_s: np.ndarray  # (n,)
    position_ned_m: np.ndarray  # (n, 3)
    yaw_rad: np.ndarray  # (n,), NED


@dataclass(frozen=True, slots=True)
class Shape:
    """The trajectory's parameters (VehicleConfig's, docs/simulation.md, Trajectories)."""

    kind: str = "hover"
    speed_m_s: float = 0.5
    yaw_mode: str = "fixed"
    yaw_rad: float = 0.0  # held by "fixed" where the path gives none
    laps: int = 1
    accel_m_s2: float = 2.0  # peak acceleration of the speed ramps
    yaw_rate_rad_s: float = math.radians(60)  # peak yaw rate of a turn in place
    line_length_m: float = 3.0
    line_heading_rad: float = 0.0  # NED direction of the line
    radius_m: float = 1.5
    figure8_half_length_m: float = 2.0
    # The reference's acceleration may not pass this: a 0.35 rad tilt (the attitude
    # set-point's clip) gives g tan 0.35 = 3.6 m/s², and a quarter of it is left to the
    # position loop against gusts.
    max_accel_m_s2: float = 2.7


# --- time laws ----------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class TimeLaw:
    """u(t) from 0 to ``length`` in ``duration_s``: a raised-cosine ramp of ``ramp_s``
    up to rate ``cruise``, the cruise, the same ramp down. Rate and its derivative are
    continuous and zero at both ends."""

    length: float
    cruise: float
    ramp_s: float

    @classmethod
    def limited(cls, length: float, speed: float, accel: float) -> TimeLaw:
        """At ``speed``, ramps whose peak acceleration (speed pi / 2 ramp) is ``accel``;
        a run too short to reach ``speed`` reaches the speed its length allows."""
        if length < math.pi * speed**2 / (2 * accel):
            speed = math.sqrt(2 * accel * length / math.pi)
        return cls(length, speed, math.pi * speed / (2 * accel))

    @classmethod
    def timed(cls, length: float, duration_s: float, accel: float) -> TimeLaw:
        """``length`` in ``duration_s``, ramps as in ``limited``: the cruise c solves
        duration = pi c / (2 accel) + length / c (the smaller root)."""
        disc = duration_s**2 - 2 * math.pi * length / accel
        if disc < 0:
            need = math.sqrt(2 * math.pi * length / accel)
            raise ValueError(f"{length:.2f} m needs at least {need:.2f} s at {accel:g} m/s²")
        c = (duration_s - math.sqrt(disc)) * accel / math.pi
        return cls(length, c, math.pi * c / (2 * accel))

    @classmethod
    def fixed_ramp(cls, length: float, rate: float, ramp_s: float) -> TimeLaw:
        return cls(length, min(rate, length / ramp_s), ramp_s)

    @property
    def duration_s(self) -> float:
        return self.ramp_s + self.length / self.cruise

    def __call__(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c, r, big_t = self.cruise, self.ramp_s, self.duration_s
        t = np.clip(t_s, 0.0, big_t)
        w = math.pi / r
        u = c * r / 2 + c * (t - r)
        du = np.full_like(t, c)
        ddu = np.zeros_like(t)
        up = t < r
        tu = t[up]
        u[up] = c / 2 * (tu - np.sin(w * tu) / w)
        du[up] = c / 2 * (1 - np.cos(w * tu))
        ddu[up] = c * w / 2 * np.sin(w * tu)
        down = (big_t - t) < r
        tau = big_t - t[down]
        u[down] = self.length - c / 2 * (tau - np.sin(w * tau) / w)
        du[down] = c / 2 * (1 - np.cos(w * tau))
        ddu[down] = -c * w / 2 * np.sin(w * tau)
        return u, du, ddu


# --- curves: p(u) and its first two derivatives ------------------------------------
class Curve(Protocol):
    length: float

    def __call__(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


@dataclass(frozen=True)
class LineCurve:
    """A straight run from a to b, by arc length."""

    a: np.ndarray
    b: np.ndarray
    length: float = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "length", float(np.linalg.norm(self.b - self.a)))

    def __call__(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        d = (self.b - self.a) / self.length
        return self.a + u[:, None] * d, np.broadcast_to(d, (len(u), 3)), np.zeros((len(u), 3))


QFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


class ArcLengthCurve:
    """q(theta), theta0..theta1, reparametrised by arc length from a dense table;
    p_s = q'/|q'|, p_ss = q''/|q'|^2 - q'(q'.q'')/|q'|^4 (theta_s = 1/|q'|)."""

    def __init__(self, q: QFn, theta0: float, theta1: float, samples: int = 20001) -> None:
        self.q = q
        self.theta = np.linspace(theta0, theta1, samples)
        speed = np.linalg.norm(q(self.theta)[1], axis=1)
        self.s = np.concatenate(
            [[0.0], np.cumsum((speed[1:] + speed[:-1]) / 2 * np.diff(self.theta))]
        )
        self.length = float(self.s[-1])

    def __call__(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p, dq, ddq = self.q(np.interp(u, self.s, self.theta))
        n2 = np.einsum("ij,ij->i", dq, dq)[:, None]
        dot = np.einsum("ij,ij->i", dq, ddq)[:, None]
        return p, dq / np.sqrt(n2), ddq / n2 - dq * dot / n2**2


class SplineCurve:
    """A uniform cubic B-spline through smoothed samples of a recorded path, by the
    path's own time (u in s). Its end control points are extrapolated, so that it
    starts and ends at the (smoothed) first and last samples."""

    def __init__(self, path: RecordedPath) -> None:
        t0, t1 = float(path.t_s[0]), float(path.t_s[-1])
        n = max(2, math.ceil((t1 - t0) / RECORDED_STEP_S) + 1)
        self.h = (t1 - t0) / (n - 1)
        grid = t0 + self.h * np.arange(n)
        pts = np.column_stack(
            [np.interp(grid, path.t_s, path.position_ned_m[:, i]) for i in range(3)]
        )
        yaw = np.interp(grid, path.t_s, np.unwrap(path.yaw_rad))
        pts, yaw = _smooth(pts), _smooth(yaw[:, None])[:, 0]
        self.ctrl = np.vstack([2 * pts[0] - pts[1], pts, 2 * pts[-1] - pts[-2]])
        self.length = t1 - t0
        self.yaw_u, self.yaw = grid - t0, yaw

    def __call__(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x = np.clip(u / self.h, 0.0, len(self.ctrl) - 3)
        i = np.minimum(np.floor(x).astype(int), len(self.ctrl) - 4)
        f = (x - i)[:, None]
        c0, c1, c2, c3 = (self.ctrl[i + k] for k in range(4))
        p = (
            (1 - f) ** 3 * c0
            + (3 * f**3 - 6 * f**2 + 4) * c1
            + (-3 * f**3 + 3 * f**2 + 3 * f + 1) * c2
            + f**3 * c3
        ) / 6
        dp = (
            -((1 - f) ** 2) / 2 * c0
            + (1.5 * f**2 - 2 * f) * c1
            + (-1.5 * f**2 + f + 0.5) * c2
            + f**2 / 2 * c3
        ) / self.h
        ddp = ((1 - f) * c0 + (3 * f - 2) * c1 + (1 - 3 * f) * c2 + f * c3) / self.h**2
        return p, dp, ddp


def _smooth(x: np.ndarray) -> np.ndarray:
    """Centred moving average of RECORDED_SMOOTH_SAMPLES rows, the ends held."""
    k = RECORDED_SMOOTH_SAMPLES
    if len(x) < k:
        return x
    padded = np.pad(x, ((k // 2, k // 2), (0, 0)), mode="edge")
    kernel = np.ones(k) / k
    return np.column_stack(
        [np.convolve(padded[:, i], kernel, mode="valid") for i in range(x.shape[1])]
    )


# --- segments -----------------------------------------------------------------------
@dataclass(frozen=True)
class Hold:
    """At rest at ``position_ned_m``, yaw turning from yaw0 to yaw1 (raised cosine)."""

    name: str
    position_ned_m: np.ndarray
    yaw0_rad: float
    yaw1_rad: float
    duration_s: float

    def sample(self, t: np.ndarray) -> Reference:
        f = np.clip(t / self.duration_s, 0, 1) if self.duration_s > 0 else np.ones_like(t)
        yaw = self.yaw0_rad + (self.yaw1_rad - self.yaw0_rad) * (0.5 - 0.5 * np.cos(math.pi * f))
        n = len(t)
        return Reference(
            np.broadcast_to(self.position_ned_m, (n, 3)).copy(),
            np.zeros((n, 3)),
            np.zeros((n, 3)),
            yaw,
        )


@dataclass(frozen=True)
class Run:
    """Along ``curve`` by ``law``: p(u(t)), v = p' du, a = p'' du^2 + p' ddu; yaw from
    a table over u."""

    name: str
    curve: Curve
    law: TimeLaw
    yaw_u: np.ndarray
    yaw: np.ndarray

    @property
    def duration_s(self) -> float:
        return self.law.duration_s

    def sample(self, t: np.ndarray) -> Reference:
        u, du, ddu = self.law(t)
        p, ps, pss = self.curve(u)
        v = ps * du[:, None]
        a = pss * (du**2)[:, None] + ps * ddu[:, None]
        return Reference(p, v, a, np.interp(u, self.yaw_u, self.yaw))


Segment = Hold | Run


@dataclass(frozen=True)
class Trajectory:
    segments: tuple[Segment, ...]
    start_ned_m: np.ndarray
    start_yaw_rad: float

    @property
    def duration_s(self) -> float:
        return sum(s.duration_s for s in self.segments)

    @property
    def end(self) -> Reference:
        return self.sample(np.array([self.duration_s]))

    def phases(self) -> list[tuple[str, float]]:
        """(name, duration) of each phase: consecutive segments of one name are one."""
        out: list[tuple[str, float]] = []
        for s in self.segments:
            if out and out[-1][0] == s.name:
                out[-1] = (s.name, out[-1][1] + s.duration_s)
            else:
                out.append((s.name, s.duration_s))
        return out

    def sample(self, t_s: np.ndarray) -> Reference:
        """The reference at times from the trajectory's start (held outside it)."""
        t = np.asarray(t_s, dtype=float)
        n = len(t)
        p, v, a, yaw = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n)
        p[:] = self.start_ned_m
        yaw[:] = self.start_yaw_rad
        t0 = 0.0
        for k, seg in enumerate(self.segments):
            t1 = t0 + seg.duration_s
            last = k == len(self.segments) - 1
            m = (t >= t0) & ((t < t1) | last)
            if m.any():
                r = seg.sample(t[m] - t0)
                p[m], v[m], a[m], yaw[m] = (
                    r.position_ned_m,
                    r.velocity_ned_m_s,
                    r.accel_ned_m_s2,
                    r.yaw_rad,
                )
            t0 = t1
        return Reference(p, v, a, yaw)


# --- building -----------------------------------------------------------------------
def _travel_yaw(curve: Curve, u: np.ndarray, min_rate: float) -> np.ndarray | None:
    """The heading of the curve's horizontal tangent at u, unwrapped; held where it is
    slower than min_rate; None where it never moves horizontally (a climb)."""
    ps = curve(u)[1]
    rate = np.hypot(ps[:, 0], ps[:, 1])
    ok = rate > min_rate
    if not ok.any():
        return None
    heading = np.unwrap(np.arctan2(ps[ok, 1], ps[ok, 0]))
    idx = np.maximum.accumulate(np.where(ok, np.arange(len(u)), -1))
    idx[idx < 0] = np.flatnonzero(ok)[0]
    out = np.empty(len(u))
    out[ok] = heading
    return out[idx]


def _near(angle: float, ref: float) -> float:
    """angle + 2 pi k nearest ref."""
    return ref + (angle - ref + math.pi) % (2 * math.pi) - math.pi


@dataclass
class _Builder:
    shape: Shape
    start_ned_m: np.ndarray
    segments: list[Segment] = field(default_factory=list)
    yaw: float = 0.0
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def turn_time(self, dyaw: float) -> float:
        # raised cosine: peak rate = dyaw pi / (2 T)
        return math.pi * abs(dyaw) / (2 * self.shape.yaw_rate_rad_s)

    def turn(self, name: str, yaw: float, duration_s: float | None = None) -> float:
        """Turn in place to yaw (its nearest 2 pi k); the time it took."""
        yaw = _near(yaw, self.yaw)
        if abs(yaw - self.yaw) < 1e-9 and not duration_s:
            return 0.0
        t = self.turn_time(yaw - self.yaw) if duration_s is None else duration_s
        self.segments.append(Hold(name, self.position.copy(), self.yaw, yaw, t))
        self.yaw = yaw
        return t

    def run(
        self,
        name: str,
        curve: Curve,
        law: TimeLaw,
        yaw_end: float | None = None,
        yaw_table: tuple[np.ndarray, np.ndarray] | None = None,
        min_rate: float = 1e-9,
    ) -> None:
        """A run; its yaw: travel (the tangent's, a turn first), else yaw_table, else
        from the current yaw to yaw_end along the run."""
        u = np.linspace(0.0, curve.length, 2001)
        yaw: np.ndarray | None = None
        if self.shape.yaw_mode == "travel":
            yaw = _travel_yaw(curve, u, min_rate)
        elif yaw_table is not None:
            u, yaw = yaw_table
        if yaw is not None:
            yaw = yaw + (_near(yaw[0], self.yaw) - yaw[0])
            self.turn(name, yaw[0])
        else:
            end = self.yaw if yaw_end is None else _near(yaw_end, self.yaw)
            yaw = self.yaw + (end - self.yaw) * u / max(curve.length, 1e-12)
        self.segments.append(Run(name, curve, law, u, yaw))
        self.yaw = float(yaw[-1])
        self.position = np.asarray(curve(np.array([curve.length]))[0][0], dtype=float)

    def line(self, name: str, b: np.ndarray, speed: float, yaw_end: float | None = None) -> None:
        if np.linalg.norm(b - self.position) < 1e-6:
            if yaw_end is not None:
                self.turn(name, yaw_end)
            return
        curve = LineCurve(self.position.copy(), np.asarray(b, dtype=float))
        self.run(name, curve, TimeLaw.limited(curve.length, speed, self.shape.accel_m_s2), yaw_end)


def build(
    shape: Shape,
    start_ned_m: Sequence[float],
    waypoints: Sequence[Waypoint] = (),
    recorded: RecordedPath | None = None,
) -> Trajectory | None:
    """The trajectory of ``shape`` from the hover point ``start_ned_m``; None for a
    hover. ValueError (one line) for a waypoint leg that cannot be flown in its time."""
    s = shape
    if s.kind == "hover":
        return None
    c = np.asarray(start_ned_m, dtype=float)
    b = _Builder(s, c, yaw=s.yaw_rad, position=c.copy())
    v, n = s.speed_m_s, s.laps
    if s.kind == "line":
        d = np.array([math.cos(s.line_heading_rad), math.sin(s.line_heading_rad), 0.0])
        end_a, end_b = c + d * s.line_length_m / 2, c - d * s.line_length_m / 2
        b.line("line-out", end_a, v)
        for _ in range(n):
            b.line("line", end_b, v)
            b.line("line", end_a, v)
        b.line("line-back", c, v)
    elif s.kind == "circle":
        r = s.radius_m
        b.line("circle-in", c + np.array([r, 0.0, 0.0]), v)
        # counter-clockwise seen from above: north, then west (-y in NED)
        circle = ArcLengthCurve(_circle(c, r), 0.0, 2 * math.pi * n)
        b.run("circle", circle, TimeLaw.limited(circle.length, v, s.accel_m_s2))
        b.line("circle-out", c, v)
    elif s.kind == "figure8":
        eight = ArcLengthCurve(_gerono(c, s.figure8_half_length_m), 0.0, 2 * math.pi * n)
        b.run("figure8", eight, TimeLaw.limited(eight.length, v, s.accel_m_s2))
    elif s.kind == "waypoints":
        _waypoints(b, waypoints)
    elif s.kind == "recorded":
        if recorded is None or len(recorded.t_s) < 2:
            raise ValueError("a recorded path of at least 2 points is needed")
        spline = SplineCurve(recorded)
        start = spline(np.array([0.0]))[0][0]
        b.line("transit", start, v)
        law = TimeLaw.fixed_ramp(spline.length, 1.0, RECORDED_RAMP_S)
        b.run(
            "recorded",
            spline,
            law,
            yaw_table=(spline.yaw_u, spline.yaw),
            min_rate=TRAVEL_MIN_SPEED_M_S,
        )
    else:
        raise ValueError(f"unknown trajectory {s.kind!r}")
    if not b.segments:
        return None
    out = Trajectory(tuple(b.segments), c, s.yaw_rad)
    # The same envelope for every kind: a waypoint under the floor or a recorded jump of
    # 5 m in 10 ms was flown (the vehicle went 5 m underground, or saturated its tilt).
    flag = {"waypoints": "", "recorded": "path (--path): "}.get(s.kind, "speed_m_s (--speed-m-s): ")
    if out.duration_s > MAX_TRAJECTORY_S:
        raise ValueError(
            f"{flag}the {s.kind} takes {out.duration_s:.0f} s, more than the "
            f"{MAX_TRAJECTORY_S:g} s a simulated flight may last"
        )
    ref = out.sample(np.arange(0, out.duration_s, 0.01))
    what = (
        f"the {s.kind} at {v:g} m/s"
        if s.kind in ("line", "circle", "figure8")
        else (f"the {s.kind} path")
    )
    peak = float(np.linalg.norm(ref.accel_ned_m_s2, axis=1).max())
    # A recorded path carries its estimator's noise into the spline's acceleration; it
    # was flown, so only what no quadcopter does (past 1 g) is refused: a jump of 5 m
    # in 10 ms needed 200 m/s².
    limit = RECORDED_MAX_ACCEL_M_S2 if s.kind == "recorded" else s.max_accel_m_s2
    if peak > limit:
        raise ValueError(
            f"{flag}{what} needs {peak:.1f} m/s², more than the "
            f"{limit:g} m/s² the vehicle may use; fly it slower or larger"
        )
    reach_m = float(np.linalg.norm(ref.position_ned_m - c, axis=1).max())
    if reach_m > MAX_REACH_M:
        raise ValueError(
            f"{flag}{what} goes {reach_m:.0f} m from the hover point, more than the "
            f"{MAX_REACH_M:g} m of a lab"
        )
    lowest_m = -float(ref.position_ned_m[:, 2].max())  # NED: up is -z
    if lowest_m < MIN_HEIGHT_M:
        raise ValueError(
            f"{flag}{what} takes the body to {lowest_m:.2f} m above the floor, below "
            f"the {MIN_HEIGHT_M:g} m it stands on its legs at"
        )
    return out


def _waypoints(b: _Builder, waypoints: Sequence[Waypoint]) -> None:
    if not waypoints:
        raise ValueError("no waypoints")
    t_prev = 0.0
    for i, wp in enumerate(waypoints, 1):
        name = f"leg-{i}"
        target = np.asarray(wp.position_ned_m, dtype=float)
        yaw_end = wp.yaw_rad
        length = float(np.linalg.norm(target - b.position))
        if wp.t_s is None:
            b.line(name, target, wp.speed_m_s or b.shape.speed_m_s, yaw_end)
            continue
        budget = wp.t_s - t_prev
        t_prev = wp.t_s
        if budget <= 0:
            raise ValueError(f"waypoint {i}: t_s {wp.t_s:g} is not after the one before")
        if length < 1e-6:  # a dwell, turning to its yaw meanwhile
            b.turn(name, b.yaw if yaw_end is None else yaw_end, budget)
            continue
        if b.shape.yaw_mode == "travel":
            heading = math.atan2(target[1] - b.position[1], target[0] - b.position[0])
            if math.hypot(*(target - b.position)[:2]) > 1e-6:
                budget -= b.turn(name, heading)
        try:
            law = TimeLaw.timed(length, budget, b.shape.accel_m_s2)
        except ValueError as exc:
            raise ValueError(f"waypoint {i}: {exc}") from None
        if law.cruise > SPEED_MAX_M_S:
            raise ValueError(
                f"waypoint {i}: {length:.2f} m in {budget:.2f} s is faster than "
                f"{SPEED_MAX_M_S:g} m/s"
            )
        b.run(name, LineCurve(b.position.copy(), target), law, yaw_end)


def _circle(c: np.ndarray, r: float) -> QFn:
    def q(th: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cs, sn, z = np.cos(th), np.sin(th), np.zeros_like(th)
        return (
            c + r * np.column_stack([cs, -sn, z]),
            r * np.column_stack([-sn, -cs, z]),
            r * np.column_stack([-cs, sn, z]),
        )

    return q


def _gerono(c: np.ndarray, a: float) -> QFn:
    """x = a sin phi, y = 0.3 a sin 2 phi: through the centre at phi = 0, pi, 2 pi. Of
    the aspects b / a of x = a sin phi, y = b sin 2 phi, 0.3 has the smallest peak
    curvature, 3.97 / a (1 / a at the tips, but 4.8 / a for the lemniscate's b = a / 2)."""

    def q(ph: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s1, c1, s2, c2, z = (
            np.sin(ph),
            np.cos(ph),
            np.sin(2 * ph),
            np.cos(2 * ph),
            np.zeros_like(ph),
        )
        return (
            c + np.column_stack([a * s1, 0.3 * a * s2, z]),
            np.column_stack([a * c1, 0.6 * a * c2, z]),
            np.column_stack([-a * s1, -1.2 * a * s2, z]),
        )

    return q
