"""Microseconds per RIS solve, channel computation included (against TARGETS_US).

    python bench/optimizer.py            # full: M = 120, 256, 1024, 4096
    python bench/optimizer.py --short    # a few hundred ms, CI smoke test

Each figure is the median over repeats of the mean time of a batch of solves at
slightly different poses around the scenario (ii) target, so caches and branch
predictors see a realistic stream rather than one pose.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from liveris.kernel.ris import SOLVERS, ChannelModel, Link, grid_geometry
from liveris.kernel.scenarios import SCENARIOS

TARGETS_US = {(120, "paper"): 50.0, (120, "exact"): 100.0, (4096, "exact"): 5000.0}


def time_solver(M: int, solver: str, repeats: int, budget_s: float) -> float:
    s = SCENARIOS["ii"]
    geometry = grid_geometry(M)
    channel = ChannelModel(geometry, Link(s.tx_nwu_m, s.rx_nwu_m))
    solve = SOLVERS[solver]
    amp = geometry.amplitude_180
    rng = np.random.default_rng(0)
    poses = [
        (tuple(np.add(s.ris_target_nwu_m, rng.normal(0, 0.03, 3))), tuple(rng.normal(0, 0.02, 3)))
        for _ in range(64)
    ]

    def one_batch(n: int) -> float:
        t0 = time.perf_counter_ns()
        for i in range(n):
            p, a = poses[i % 64]
            solve(channel.cascaded(p, a), amp)
        return (time.perf_counter_ns() - t0) / n / 1e3

    first = one_batch(3)  # warm-up and a size estimate
    per_batch = max(1, int(budget_s / repeats / (first * 1e-6)))
    return statistics.median(one_batch(per_batch) for _ in range(repeats))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--short", action="store_true", help="quick smoke run")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    sizes = (120, 1024) if args.short else (120, 256, 1024, 4096)
    repeats, budget = (3, 0.05) if args.short else (15, 1.5)
    rows = []
    for M in sizes:
        for solver in ("paper", "exact"):
            us = time_solver(M, solver, repeats, budget)
            target = TARGETS_US.get((M, solver))
            rows.append({"M": M, "solver": solver, "us_per_solve": us, "target_us": target})
    if args.json:
        print(json.dumps({"machine": platform.platform(), "rows": rows}))
        return 0
    print(
        f"# optimizer, channel included; {platform.processor() or platform.machine()}, "
        f"python {platform.python_version()}, numpy {np.__version__}"
    )
    print(f"{'M':>6} {'solver':>7} {'us/solve':>10} {'target':>8}")
    for r in rows:
        target = f"{r['target_us']:.0f}" if r["target_us"] else "-"
        ok = (
            ""
            if not r["target_us"]
            else ("  ok" if r["us_per_solve"] <= r["target_us"] else "  MISSED")
        )
        print(f"{r['M']:>6} {r['solver']:>7} {r['us_per_solve']:>10.1f} {target:>8}{ok}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
