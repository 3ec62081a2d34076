"""What a service process loads before it runs: modules, and the time to a parsed
command line.

    python bench/service_imports.py [--runs 5] [--json]

For each service verb, in a fresh interpreter: ``liveris <verb> --help`` (what compose
starts, through the ``liveris`` command) and ``python -m services.<name> --help`` (the
service alone). Counts the modules of this repository and of the heavy libraries
(pymavlink, serial, mcap, matplotlib, yaml) it has imported by then, which of the
analysis, the lab and the apps, and the median wall time over ``--runs`` runs. Runs on
older checkouts too (``liveris.cli`` before the layout of docs/layout.md).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VERBS = {
    "mav-ingest": "mav_ingest",
    "predictor": "predictor",
    "optimizer": "optimizer",
    "ris-driver": "ris_driver",
    "recorder": "recorder",
}
HEAVY = ("pymavlink", "serial", "mcap", "matplotlib", "yaml")
OURS = ("liveris", "schemas", "services")

PROBE = """
import runpy, sys
sys.argv = {argv!r}
try:
    if {module!r} == "cli":
        try:
            from liveris.apps.cli import main
        except ImportError:  # the layout before liveris.apps
            from liveris.cli import main
        main(sys.argv[1:])
    else:
        runpy.run_module({module!r}, run_name="__main__")
except SystemExit:
    pass
sys.stdout = sys.__stdout__
print("\\n@@" + "\\n@@".join(sorted(sys.modules)))
"""


def probe(argv: list[str], module: str) -> tuple[float, list[str]]:
    code = PROBE.format(argv=argv, module=module)
    t0 = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    )
    wall_s = time.perf_counter() - t0
    mods = [line[2:] for line in out.stdout.splitlines() if line.startswith("@@")]
    return wall_s, mods


def summary(mods: list[str]) -> dict[str, object]:
    ours = [m for m in mods if m.split(".")[0] in OURS]
    above = sorted(
        {
            ".".join(m.split(".")[:2])
            for m in ours
            if m.startswith(("liveris.analysis", "liveris.lab", "liveris.apps", "liveris.sim"))
            or m.startswith(("liveris.fakes", "liveris.report", "liveris.evaluate"))
        }
    )
    services = sorted({m.split(".")[1] for m in ours if m.startswith("services.")})
    heavy = sorted({m.split(".")[0] for m in mods if m.split(".")[0] in HEAVY})
    return {
        "repo_modules": len(ours),
        "services": services,
        "heavy": heavy,
        "above_services": above,
        "all_modules": len(mods),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    rows = []
    for verb, folder in VERBS.items():
        for how, argv, module in (
            ("liveris", ["liveris", verb, "--help"], "cli"),
            ("python -m", [f"services.{folder}", "--help"], f"services.{folder}"),
        ):
            runs = [probe(argv, module) for _ in range(args.runs)]
            rows.append(
                {
                    "verb": verb,
                    "how": how,
                    "median_s": statistics.median(r[0] for r in runs),
                    **summary(runs[-1][1]),
                }
            )
    if args.json:
        print(json.dumps({"runs": args.runs, "rows": rows}))
        return
    print(
        f"{'verb':11s} {'started by':10s} {'median s':>8s} {'ours':>5s} {'all':>5s}  heavy / above"
    )
    for r in rows:
        print(
            f"{r['verb']:11s} {r['how']:10s} {r['median_s']:8.3f} {r['repo_modules']:5d} "
            f"{r['all_modules']:5d}  {','.join(r['heavy']) or '-'} / "
            f"{','.join(r['above_services']) or '-'}; services {','.join(r['services'])}"
        )


if __name__ == "__main__":
    main()
