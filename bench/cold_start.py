"""What the first optimizer update after an idle gap costs, in each kind of thread.

    python bench/cold_start.py [--samples 200] [--gap-ms 3] [--short]

At 50 Hz a service sleeps ~20 ms between samples, and the first update after the gap
runs with cold caches. Five updates (M = 120, paper solver) follow each gap, timed
one by one with perf_counter, in: a Python thread; zenoh's delivery thread (callback
with ``indirect=False``, the services' latency path); zenoh-python's Python callback
thread (``indirect=True``, the ``--lossless`` path). Medians, µs, per position after
the gap; the last position is the warm cost.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import zenoh

from liveris.kernel.options import BusOptions
from liveris.kernel.ris import Link
from services.optimizer.core import Optimizer, OptimizerConfig

POSE = ((1.2, -0.01, 2.0), (0.01, 0.02, 0.03))
BURST = 5


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=200)
    parser.add_argument("--gap-ms", type=float, default=3.0, help="idle time between bursts")
    parser.add_argument("--short", action="store_true", help="20 samples, for CI")
    args = parser.parse_args()
    n = 20 if args.short else args.samples
    gap_s = args.gap_ms / 1e3
    opt = Optimizer(OptimizerConfig(link=Link((0.0, 2.0, 1.0), (3.0, -2.0, 1.0))))

    def burst() -> list[float]:
        times = []
        for _ in range(BURST):
            t0 = time.perf_counter_ns()
            opt.update(*POSE)
            times.append((time.perf_counter_ns() - t0) / 1e3)
        return times

    burst()
    rows: dict[str, list[list[float]]] = {"python thread": []}

    def in_python_thread() -> None:
        for _ in range(n):
            time.sleep(gap_s)
            rows["python thread"].append(burst())

    th = threading.Thread(target=in_python_thread)
    th.start()
    th.join()
    session = zenoh.open(BusOptions(multicast_scouting=False).zenoh_config())
    try:
        for name, indirect in (("zenoh delivery thread", False), ("zenoh python thread", True)):
            got: list[list[float]] = []
            rows[name] = got
            done = threading.Event()

            def on_sample(
                _s: zenoh.Sample, got: list[list[float]] = got, done: threading.Event = done
            ) -> None:
                got.append(burst())
                if len(got) == n:
                    done.set()

            sub = session.declare_subscriber(
                "cold_start/x", zenoh.handlers.Callback(on_sample, indirect=indirect)
            )
            pub = session.declare_publisher("cold_start/x")
            deadline = time.monotonic() + 30
            while not done.is_set() and time.monotonic() < deadline:
                pub.put(b"1")
                done.wait(gap_s)
            sub.undeclare()
            pub.undeclare()
            if len(got) < n:
                raise SystemExit(f"{name}: {len(got)} of {n} samples in 30 s")
    finally:
        session.close()
    print(
        json.dumps(
            {
                "samples": n,
                "gap_ms": args.gap_ms,
                "median_us_by_update_after_gap": {
                    name: [round(statistics.median(r[i] for r in rs), 1) for i in range(BURST)]
                    for name, rs in rows.items()
                },
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
