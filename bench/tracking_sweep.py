"""The tracking loss against speed and horizon, offline (docs/tracking.md, The
offline sweep): simulated flights (liveris/lab/offline_tracking.py), no bus.

    python bench/tracking_sweep.py [--scenarios ii iii] [--speeds 0 0.25 0.5 1 2]
        [--t-pred-ms 0 5 10 13 20 30 40] [--latency-ms 12] [--seeds 1 2] [--short]

Speed 0 is the hover plan (its ``hover`` phase); any other a circle of 1.5 m around
the target at that speed (its ``circle`` phase, the laps at speed). Each state's
pattern is latched ``latency`` after it, the lab's measured source-to-latch delay
(`ris/applied.delay_ns`, median 11.8 ms in `liveris demo`); ``auto`` is what
``--t-pred auto`` converges to there: the measured delay. Mean tracking loss (dB) per
method; the median over seeds.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from liveris.kernel.ris import RisSettings
from liveris.lab.offline_tracking import fly, tracking
from liveris.lab.sim.vehicle import VehicleConfig


def vehicle(seed: int, speed: float, short: bool) -> VehicleConfig:
    if speed == 0:
        return VehicleConfig(seed=seed, hover_s=8.0 if short else 20.0)
    return VehicleConfig(
        seed=seed, trajectory="circle", speed_m_s=speed, laps=1, hover_s=2.0, settle_s=2.0
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", nargs="+", default=["ii", "iii"])
    ap.add_argument("--speeds", type=float, nargs="+", default=[0, 0.25, 0.5, 1, 2])
    ap.add_argument(
        "--t-pred-ms", type=float, nargs="+", default=[0, 5, 10, 13, 20, 30, 40, 50, 60]
    )
    ap.add_argument("--latency-ms", type=float, default=12.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--short", action="store_true", help="one seed, two speeds, two horizons")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.short:
        args.seeds, args.speeds, args.t_pred_ms, args.scenarios = [1], [0, 1], [0, 13], ["ii"]
    rows = []
    started = time.perf_counter()
    for speed in args.speeds:
        cfgs = [vehicle(seed, speed, args.short) for seed in args.seeds]
        # what eval measures as the EKF's lag behind the truth, at this speed
        lag_s = cfgs[0].ekf_lag_s + cfgs[0].ekf_lag_s_per_m_s * speed
        horizons: list[tuple[str, float]] = [(f"{t:g}", t / 1e3) for t in args.t_pred_ms]
        horizons += [("auto", args.latency_ms / 1e3), ("auto+lag", args.latency_ms / 1e3 + lag_s)]
        flights = [fly(c) for c in cfgs]
        phase = "hover" if speed == 0 else "circle"
        for scenario in args.scenarios:
            ris = RisSettings(scenario=scenario)
            for label, t_pred_s in horizons:
                per_seed = [tracking(f, ris, t_pred_s, args.latency_ms / 1e3) for f in flights]
                row = {"scenario": scenario, "speed_m_s": speed, "t_pred": label}
                for method in ("forward", "last_ekf", "static", "off"):
                    means = [s[method][phase]["mean_db"] for s in per_seed]
                    row[method] = statistics.median(m for m in means if m is not None)
                rows.append(row)
    if args.json:
        print(json.dumps({"rows": rows, "seconds": time.perf_counter() - started}))
        return
    labels = list(dict.fromkeys(r["t_pred"] for r in rows))
    for scenario in args.scenarios:
        print(f"\nscenario ({scenario}): mean tracking loss (dB) in the phase at speed")
        print(
            "speed m/s | "
            + " | ".join(f"fwd {lab}" for lab, _ in horizons)
            + " | last-EKF 13 | static | off"
        )
        for speed in args.speeds:
            sel = {
                r["t_pred"]: r
                for r in rows
                if r["scenario"] == scenario and r["speed_m_s"] == speed
            }
            fwd = " | ".join(f"{sel[lab]['forward']:.3f}" for lab in labels)
            ref = sel.get("13") or next(iter(sel.values()))
            rest = f"{ref['last_ekf']:.3f} | {ref['static']:.2f} | {ref['off']:.2f}"
            print(f"{speed:9g} | {fwd} | {rest}")
        for speed in args.speeds:
            sel = [r for r in rows if r["scenario"] == scenario and r["speed_m_s"] == speed]
            fixed = [r for r in sel if not r["t_pred"].startswith("auto")]
            best = min(fixed, key=lambda r: r["forward"])
            auto = next(r for r in sel if r["t_pred"] == "auto")
            lagged = next(r for r in sel if r["t_pred"] == "auto+lag")
            last = next((r for r in sel if r["t_pred"] == "13"), best)
            print(
                f"  {speed:g} m/s: best fixed t_pred {best['t_pred']} ms "
                f"({best['forward']:.3f} dB); "
                f"auto {auto['forward'] / best['forward']:.3f} of it, "
                f"auto+lag {lagged['forward'] / best['forward']:.3f}; "
                f"last-EKF/forward at 13 ms {last['last_ekf'] / last['forward']:.2f}"
            )
    print(f"\n{time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
