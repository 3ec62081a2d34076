"""How closely the simulated vehicle tracks its trajectories, and how far its EKF is
off in motion (docs/simulation.md, Trajectories).

    python bench/trajectory.py [--seeds 1 2 3] [--calm] [--short]

For each trajectory and speed: the horizontal tracking error |p_ref - p| (body
origin) over the trajectory's phases, median / 95th percentile / max, and the EKF's
position error |p_ekf - p| there and in the hover before it; medians over the seeds.
``--calm``: no gusts or disturbance torques (the controller's own error). The line is
10 m long here, so that 2 m/s is reached (the default 3 m line peaks at 1.4 m/s).
``--short``: two cases (CI's smoke test).
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np

from liveris.lab.sim.vehicle import VehicleConfig, VehicleSim

CASES = (
    ("line", 0.5),
    ("line", 2.0),
    ("circle", 0.5),
    ("circle", 2.0),
    ("figure8", 0.5),
    ("figure8", 1.0),
)
RATE_HZ = 100.0


def fly(kind: str, speed: float, seed: int, calm: bool) -> dict[str, float]:
    extra = {"gust_std_m_s": (0.0, 0.0, 0.0), "torque_std_rad_s2": 0.0} if calm else {}
    c = VehicleConfig(
        seed=seed,
        trajectory=kind,  # type: ignore[arg-type]
        speed_m_s=speed,
        line_length_m=10.0,
        ground_s=0.5,
        climb_s=3.0,
        settle_s=5.0,
        hover_s=1.0,
        **extra,  # type: ignore[arg-type]
    )
    sim = VehicleSim(c)
    track, ekf_moving, ekf_hover = [], [], []
    hover_t0 = c.ground_s + c.climb_s + 2.0
    for k in range(1, int(sim._traj_t1_s * RATE_HZ)):
        sim.advance_to(k / RATE_HZ)
        o = sim.outputs()
        ekf = 100 * float(np.linalg.norm(o.ekf_position_ned_m - o.true_position_ned_m))
        if sim._in_trajectory():
            j = sim.k - sim._ref_k0
            miss = sim._ref.position_ned_m[j] - o.true_position_ned_m
            track.append(100 * float(np.hypot(miss[0], miss[1])))
            ekf_moving.append(ekf)
        elif o.t_s >= hover_t0 and o.phase == "hover":
            ekf_hover.append(ekf)
    e = np.array(track)
    return {
        "median": float(np.median(e)),
        "p95": float(np.percentile(e, 95)),
        "max": float(e.max()),
        "ekf_moving": float(np.median(ekf_moving)),
        "ekf_hover": float(np.median(ekf_hover)),
        "duration": sim._traj_t1_s - sim._traj_t0_s,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--calm", action="store_true", help="no gusts, no disturbance torques")
    ap.add_argument("--short", action="store_true", help="two cases only")
    args = ap.parse_args()
    cases = (CASES[0], CASES[3]) if args.short else CASES
    print(
        f"{'trajectory':10s} {'m/s':>4s} {'s':>5s}   tracking error, cm: median  p95   max"
        "   EKF error, cm: moving  hover"
    )
    for kind, speed in cases:
        runs = [fly(kind, speed, s, args.calm) for s in args.seeds]
        med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
        print(
            f"{kind:10s} {speed:4.1f} {med['duration']:5.1f}"
            f"   {med['median']:33.1f} {med['p95']:5.1f} {med['max']:5.1f}"
            f"   {med['ekf_moving']:21.2f} {med['ekf_hover']:6.2f}"
        )


if __name__ == "__main__":
    main()
