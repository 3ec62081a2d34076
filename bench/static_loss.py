"""What a static pattern loses against the optimum when the RIS is not where it was
solved for (docs/scenarios.md, Why the static flight loses). The channel model of
eq. (2), the pattern of eq. (16) at the scenario's target, level, yaw 0
(``RisSettings.static_bits``), scored at a perturbed pose against the pattern the
same solver finds there.

    python bench/static_loss.py [--scenario ii] [--solver paper] [--markdown]

Rows: one pose error at a time (x, y, z in m; roll, pitch, yaw in deg); cells: the
static pattern's |h_eff| less the optimum's there, dB, and in brackets the off-state's
less the optimum's. A last block: a yaw that drifts linearly from 0 to N deg over the
flight, the static pattern's mean loss (dB, averaged in dB over the drift).
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from liveris.kernel.frames import V3
from liveris.kernel.ris import SOLVERS, ChannelModel, RisSettings, h_effective

AXES = ("x", "y", "z", "roll", "pitch", "yaw")
STEPS_M = (0.02, 0.05, 0.1, 0.2, 0.3)
STEPS_DEG = (2.0, 5.0, 10.0, 20.0, 30.0, 45.0)
DRIFTS_DEG = (5.0, 10.0, 20.0, 30.0)


def perturbed(target_nwu_m: V3, axis: str, size: float) -> tuple[V3, V3]:
    """The RIS pose (centre NWU m, ZYX attitude NWU rad) with one error: m or deg."""
    p = list(target_nwu_m)
    att = [0.0, 0.0, 0.0]
    if axis in ("x", "y", "z"):
        p["xyz".index(axis)] += size
    else:
        att[("roll", "pitch", "yaw").index(axis)] = math.radians(size)
    return (p[0], p[1], p[2]), (att[0], att[1], att[2])


def static_loss_db(settings: RisSettings, position_nwu_m: V3, attitude_nwu_rad: V3) -> float:
    """20 log10 |h_eff(static)| / |h_eff(optimum)| at the pose (<= 0 for the exact solver)."""
    h = ChannelModel(settings.geometry, settings.link()).cascaded(position_nwu_m, attitude_nwu_rad)
    a = settings.geometry.amplitude_180
    best = SOLVERS[settings.solver](h, a)
    static = h_effective(h, settings.static_bits(), a)
    return 20 * math.log10(abs(static) / abs(best.h_eff))


def off_loss_db(settings: RisSettings, position_nwu_m: V3, attitude_nwu_rad: V3) -> float:
    h = ChannelModel(settings.geometry, settings.link()).cascaded(position_nwu_m, attitude_nwu_rad)
    best = SOLVERS[settings.solver](h, settings.geometry.amplitude_180)
    return 20 * math.log10(abs(h.sum()) / abs(best.h_eff))


def drift_loss_db(settings: RisSettings, drift_deg: float, n: int = 61) -> float:
    """Mean (in dB) of the static loss with the yaw running 0 to drift_deg evenly."""
    target = settings.preset.ris_target_nwu_m
    yaws = np.linspace(0.0, math.radians(drift_deg), n)
    return float(np.mean([static_loss_db(settings, target, (0.0, 0.0, y)) for y in yaws]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="ii")
    ap.add_argument("--solver", choices=tuple(SOLVERS), default="paper")
    args = ap.parse_args()
    s = RisSettings(scenario=args.scenario, solver=args.solver)
    target = s.preset.ris_target_nwu_m
    print(f"scenario ({s.preset.name}), solver {args.solver}, carrier {s.carrier_hz / 1e9} GHz")
    for unit, steps, axes in (("m", STEPS_M, AXES[:3]), ("deg", STEPS_DEG, AXES[3:])):
        print("\n| error | " + " | ".join(f"{v:g} {unit}" for v in steps) + " |")
        print("| --- |" + " ---: |" * len(steps))
        for axis in axes:
            cells = []
            for v in steps:
                pose = perturbed(target, axis, v)
                cells.append(f"{static_loss_db(s, *pose):.1f} ({off_loss_db(s, *pose):.1f})")
            print(f"| {axis} | " + " | ".join(cells) + " |")
    print("\n| yaw drift over the flight | " + " | ".join(f"{d:g} deg" for d in DRIFTS_DEG) + " |")
    print("| --- |" + " ---: |" * len(DRIFTS_DEG))
    print(
        "| static's mean loss, dB | "
        + " | ".join(f"{drift_loss_db(s, d):.1f}" for d in DRIFTS_DEG)
        + " |"
    )


if __name__ == "__main__":
    main()
