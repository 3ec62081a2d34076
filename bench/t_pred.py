"""t_pred from measurement: a simulated flight with ``--t-pred auto``, then
every fixed value recomputed offline from the same recorded states.

    python bench/t_pred.py [--hover-s 20] [--short]

The true delay is the simulator's: the board's latch time (ris/latched) minus the
true local time of the sample a pattern came from (the simulated flight controller's
boot time, from sim/phase, plus the sample's flight-controller time). Note what it
is not: the EKF's own lag behind the truth (20 ms in the simulator), which no
measurement on the RIS side can see, and which the best fixed t_pred also absorbs. The system's
own estimate is the driver's ``delay_ns`` (TIMESYNC-mapped sample time to the
command's write plus its wire time). Prediction error here is what matters for a
pattern: the RIS pose it was computed for against the truth when the board actually latched it.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.pipeline import latch_of_each_applied
from liveris.analysis.evaluate import hover_window, interp_truth, load
from liveris.lab.flight_demo import DemoSettings, run_demo
from services.predictor.core import Predictor, PredictorConfig

FIXED_MS = (0.0, 5.0, 10.0, 13.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0, 45.0, 50.0)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hover-s", type=float, default=20.0)
    parser.add_argument("--short", action="store_true")
    parser.add_argument("--out", help="keep the flight here")
    args = parser.parse_args()
    out = Path(args.out or tempfile.mkdtemp(prefix="liveris-tpred-"))
    hover = 6.0 if args.short else args.hover_s
    settings = DemoSettings(
        duration=hover,
        schedule="none",
        ground_s=2.0,
        climb_s=2.0,
        descend_s=2.0,
        predictor=PredictorConfig(t_pred_s="auto"),
    )
    if run_demo(settings, out) != 0:
        return 1
    rec = load(json.loads((out / "summary.json").read_text())["recording"])  # --out may be reused
    window = hover_window(rec)
    assert window is not None
    boot_wall_ns = rec.sim_boot_ns
    assert boot_wall_ns is not None, "not a simulated flight"
    states = {s.seq: s for s in rec.states}
    rows = []
    for a, lat in latch_of_each_applied(rec.applied, rec.latched):
        s = states.get(a.seq)
        if a.source != "config" or s is None or not window[0] <= lat.t_ns <= window[1]:
            continue
        fc_ns = max(s.t_fc_attitude_ns or 0, s.t_fc_imu_ns or 0)
        rows.append((a.seq, lat.t_ns, lat.t_ns - (boot_wall_ns + fc_ns), a.delay_ns))
    true_ms = np.array([r[2] for r in rows]) / 1e6
    measured_ms = np.array([r[3] for r in rows if r[3] is not None]) / 1e6
    poses = {p.seq: p for p in rec.poses}
    auto_ms = np.median([poses[r[0]].t_pred_ns / 1e6 for r in rows if r[0] in poses])
    t_latch = np.array([r[1] for r in rows], dtype=np.int64)
    truth_pos, _ = interp_truth(rec.mcs, t_latch)

    def error_cm(get_pos) -> float:
        pos = np.array([get_pos(seq) for seq, *_ in rows])
        return float(np.linalg.norm(pos - truth_pos, axis=1).mean() * 100)

    wanted = {r[0] for r in rows}

    def replayed_error_cm(t_pred_ms: float) -> float:
        """The flight's states through a predictor with a fixed horizon."""
        pred = Predictor(PredictorConfig(t_pred_s=t_pred_ms / 1e3))
        got = {}
        for s in rec.states:  # every sample in order: the bias estimator needs them
            pose = pred.step(s)
            if s.seq in wanted:
                got[s.seq] = pose.position_nwu_m
        return error_cm(got.__getitem__)

    results = {"auto (as flown)": error_cm(lambda seq: poses[seq].position_nwu_m)}
    for ms in FIXED_MS:
        results[f"fixed {ms:g} ms"] = replayed_error_cm(ms)
    from liveris.analysis.alignment import ekf_lag

    lag = ekf_lag(rec)
    lag_ms = lag["lag_ms"] if lag else 0.0
    # auto plus the EKF lag that liveris eval estimates from this flight's mocap
    results["auto + eval's EKF lag"] = replayed_error_cm(auto_ms + lag_ms)
    best = min((v, k) for k, v in results.items() if k.startswith("fixed"))
    summary = {
        "patterns": len(rows),
        "true_delay_ms": {
            "p50": float(np.median(true_ms)),
            "p90": float(np.percentile(true_ms, 90)),
        },
        "measured_delay_ms": {
            "p50": float(np.median(measured_ms)),
            "p90": float(np.percentile(measured_ms, 90)),
        },
        "auto_t_pred_ms": float(auto_ms),
        "auto_minus_true_ms": float(auto_ms - np.median(true_ms)),
        "position_error_at_latch_cm": results,
        "best_fixed": best[1],
        "auto_vs_best_fixed_cm": results["auto (as flown)"] - best[0],
        "ekf_lag_ms_from_eval": lag_ms,
        "auto_plus_lag_vs_best_fixed_cm": results["auto + eval's EKF lag"] - best[0],
    }
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
