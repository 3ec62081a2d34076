"""The paper's three scenarios flown in the simulated lab with the VNA's in-gate
residual (docs/simulation.md, What the gate keeps), against the paper's S21 table
(docs/scenarios.md, Lab against paper).

    python bench/scenarios.py [--seeds 1 2 3] [--duration 50] [--out runs/scenarios]

Each case is one ``liveris demo`` (all services and simulators as processes), run one
after the other; the table gives each figure's median over the seeds, from each
run's summary.json. Cases: (i), (ii), (iii) active flights; (ii) static flights with
the vehicle at heading 0 and at ``--static-yaw-deg`` (docs/scenarios.md, Why the
static flight loses), and (ii) active at that heading.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import statistics
from pathlib import Path

from liveris.kernel.ris import RisSettings
from liveris.lab.flight_demo import DemoSettings, run_demo

# docs/scenarios.md, the paper's table and its static comparison in (ii)
PAPER = {
    "i": {"avg_db": -50.50, "gain_avg_db": 0.05, "gain_max_db": 1.50},
    "ii": {"avg_db": -60.05, "gain_avg_db": 11.24, "gain_max_db": 36.26},
    "iii": {"avg_db": -61.92, "gain_avg_db": 4.73, "gain_max_db": 12.65},
}
PAPER_II_ACTIVE_DB, PAPER_II_STATIC_DB = -60.25, -73.41
FIELDS = ("avg_db", "off_avg_db", "gain_avg_db", "gain_max_db", "n_active", "n_off")


def fly(scenario: str, flight: str, yaw_deg: float, seed: int, hover_s: float, out: Path) -> dict:
    folder = out / f"{scenario}-{flight}-yaw{yaw_deg:g}-seed{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    settings = DemoSettings(
        ris=RisSettings(scenario=scenario),
        duration=hover_s,
        flight=flight,  # type: ignore[arg-type]
        seed=seed,
        hover_yaw_deg=yaw_deg,
    )
    with contextlib.redirect_stdout(io.StringIO()):
        code = run_demo(settings, folder)
    if code != 0:
        raise SystemExit(f"{folder}: the demo failed (code {code}); see {folder / 'logs'}")
    return json.loads((folder / "summary.json").read_text())["s21"]


def median(runs: list[dict], key: str) -> float | None:
    xs = [r[key] for r in runs if r.get(key) is not None]
    return statistics.median(xs) if xs else None


def fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1])
    ap.add_argument("--duration", type=float, default=50.0, help="hover s (paper: 50)")
    ap.add_argument("--static-yaw-deg", type=float, default=25.0)
    ap.add_argument("--out", type=Path, default=Path("runs/scenarios"))
    args = ap.parse_args()
    yaw = args.static_yaw_deg
    cases = [
        ("i", "active", 0.0),
        ("ii", "active", 0.0),
        ("iii", "active", 0.0),
        ("ii", "static", 0.0),
        ("ii", "static", yaw),
        ("ii", "active", yaw),
    ]
    results: dict[tuple[str, str, float], list[dict]] = {}
    for case in cases:
        results[case] = [fly(*case, s, args.duration, args.out) for s in args.seeds]
        print(f"flown: {case} seeds {args.seeds}", flush=True)
    print(f"\nseeds {args.seeds}, {args.duration:g} s hover, medians over the seeds\n")
    print("| | (i) lab | (i) paper | (ii) lab | (ii) paper | (iii) lab | (iii) paper |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    rows = (
        ("S21_avg, optimum applied (dB)", "avg_db"),
        ("off-state (dB)", "off_avg_db"),
        ("average gain over off (dB)", "gain_avg_db"),
        ("maximum gain over off (dB)", "gain_max_db"),
    )
    for label, key in rows:
        cells = []
        for sc in ("i", "ii", "iii"):
            lab = median(results[(sc, "active", 0.0)], key)
            p = PAPER[sc]
            paper = p["avg_db"] - p["gain_avg_db"] if key == "off_avg_db" else p[key]
            cells += [fmt(lab), fmt(paper) + ("*" if key == "off_avg_db" else "")]
        print(f"| {label} | " + " | ".join(cells) + " |")
    n = [median(results[(sc, "active", 0.0)], "n_active") for sc in ("i", "ii", "iii")]
    print(f"\n*: S21_avg - average gain. Active samples (n_active) in (i), (ii), (iii): {n}")
    print("\n| (ii) flight | heading (deg) | S21 (dB), optimum or static applied | paper (dB) |")
    print("| --- | ---: | ---: | ---: |")
    for flight, y, key, paper in (
        ("active", 0.0, "active_avg_db", PAPER_II_ACTIVE_DB),
        ("static", 0.0, "static_avg_db", PAPER_II_STATIC_DB),
        ("active", yaw, "active_avg_db", None),
        ("static", yaw, "static_avg_db", None),
    ):
        lab = median(results[("ii", flight, y)], key)
        print(f"| {flight} | {y:g} | {fmt(lab)} | {fmt(paper)} |")


if __name__ == "__main__":
    main()
