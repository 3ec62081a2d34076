"""How well ``liveris import`` puts the flight controller's clock on the motion
capture's, on simulated lab flights whose offset and EKF lag are known.

    python bench/alignment.py [--seeds 1 2 3] [--lags-ms 20 40 60] [--hover-s 20]

For each seed and EKF lag: the offset found from angular rates (the default) and from
positions (``--fc-align position``) against the truth, the reported uncertainty, and
the paper's comparison (position error of forward propagation and of the last EKF
estimate, t_pred 13 ms) with each alignment and with the true offset. Medians at the end.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from liveris.analysis.evaluate import error_metrics, load, predictions, truth_series
from liveris.analysis.importer import ImportSettings, build, write
from liveris.lab.lab_files import LabFlightConfig, simulate
from liveris.lab.lab_files import write as write_lab
from liveris.lab.sim.vehicle import VehicleConfig


def errors(bin_path: Path, mcs_path: Path, out: Path, **kw: object) -> tuple[float, dict]:
    settings = ImportSettings(bin=str(bin_path), mcs=str(mcs_path), output=str(out), **kw)  # type: ignore[arg-type]
    imp = build(settings)
    write(imp, out, {})
    rec = load(out)
    t0, t1 = rec.states[0].t_ref_ns, rec.states[-1].t_ref_ns
    truth, _ = truth_series(rec)
    rows = predictions(rec, (t0 + 3 * 10**9, t1 - 3 * 10**9), 0.013)
    cm = {m: error_metrics(r, truth)[0]["pos_err_avg_cm"] for m, r in rows.items()}
    return imp.offsets_ms["fc"], {"cm": cm, **imp.fc_alignment}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--lags-ms", type=float, nargs="+", default=[20.0, 40.0, 60.0])
    ap.add_argument("--hover-s", type=float, default=20.0)
    args = ap.parse_args()
    err_rates, err_pos, ratio = [], [], {"rates": [], "position": [], "true": []}
    print(
        "seed lag_ms | rates: err_ms +/-ms | position: err_ms | last/forward: rates position true"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            for lag_ms in args.lags_ms:
                vehicle = VehicleConfig(seed=seed, hover_s=args.hover_s, ekf_lag_s=lag_ms / 1e3)
                config = LabFlightConfig(vehicle=vehicle)
                folder = Path(tmp) / f"{seed}-{lag_ms:g}"
                b, m = write_lab(simulate(config), folder)
                true_ms = config.true_fc_offset_s * 1e3
                r_ms, r = errors(b, m, folder / "rates.mcap")
                p_ms, p = errors(b, m, folder / "position.mcap", fc_align="position")
                _, t = errors(b, m, folder / "true.mcap", fc_offset_s=config.true_fc_offset_s)
                err_rates.append(abs(r_ms - true_ms))
                err_pos.append(abs(p_ms - true_ms))
                row = {}
                for name, res in (("rates", r), ("position", p), ("true", t)):
                    row[name] = res["cm"]["last_ekf"] / res["cm"]["forward"]
                    ratio[name].append(row[name])
                print(
                    f"{seed:4d} {lag_ms:6.0f} | {r_ms - true_ms:+7.3f} "
                    f"{r.get('fc_alignment_uncertainty_ms', '-'):>6} | {p_ms - true_ms:+8.1f} | "
                    f"{row['rates']:.3f} {row['position']:.3f} {row['true']:.3f}"
                )
    print(
        f"median |error|: rates {statistics.median(err_rates):.3f} ms, "
        f"positions {statistics.median(err_pos):.1f} ms; median last-EKF/forward: "
        + ", ".join(f"{k} {statistics.median(v):.3f}" for k, v in ratio.items())
    )


if __name__ == "__main__":
    main()
