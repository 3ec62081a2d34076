"""How long the driver's token bucket holds a 50 Hz stream back, by its rate cap.

    python bench/rate_cap.py [--seeds 20] [--seconds 60]

The driver's core on a virtual clock: configs arrive on a 20 ms grid (the flight
controller's stream) late by 0.3-1.5 ms (uniform) plus, for 1 % of them, a hiccup of
up to 30 ms (a busy machine upstream; a sample behind a late one comes no earlier,
the bus is FIFO, so a hiccup past a period delivers two at once); each is answered
3.3 ms after it goes out (wire time of command and reply). Reported: the wait from
arrival to write, its p50/p90/p99 over one run, the median of each over the seeds,
and the longest wait of any seed. At a cap equal to the stream's rate the bucket is a
queue at full load: two configs at once leave it at its floor, and from then on every
sample that is not later than the one before waits for its token; only a later one
wins that back. At twice the rate a token is back 10 ms after any send.
"""

from __future__ import annotations

import argparse
import random
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.ris_driver.core import DriverConfig, DriverCore
from tests.support.recordings import config

MS = 1_000_000
RTT_NS = 3_300_000


def waits_ms(max_rate_hz: float, seed: int, seconds: float) -> list[float]:
    rng = random.Random(seed)
    n = round(seconds * 50)
    arrivals: list[int] = []
    for k in range(1, n + 1):
        late = rng.uniform(0.3, 1.5) + (rng.uniform(0, 30) if rng.random() < 0.01 else 0.0)
        t = round((20.0 * k + late) * MS)
        arrivals.append(max(t, arrivals[-1]) if arrivals else t)  # FIFO: none overtakes
    core = DriverCore(DriverConfig(max_rate_hz=max_rate_hz, fallback="off"), "0" * 30, 0)
    out, t_free = [], 0
    for k, t in enumerate(arrivals):
        if core.in_flight is not None and t_free <= t:
            core.on_ok(t_free - RTT_NS, t_free)
        core.offer(config(k), t)
        if core.in_flight is not None:
            core.on_ok(t_free - RTT_NS, t_free)
        t_send = max(t, t_free)
        while core.next_command(t_send) is None:
            if core.pending is None:  # superseded by nothing: it went with an earlier one
                break
            t_send = core.next_deadline_ns(t_send)
        else:
            t_free = t_send + RTT_NS
            out.append((t_send - t) / MS)
    return out


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=60.0)
    args = parser.parse_args()
    print("| cap Hz | wait p50 ms | p90 | p99 | max (worst seed) |")
    print("| ---: | ---: | ---: | ---: | ---: |")
    for cap in (50.0, 60.0, 100.0):
        runs = [waits_ms(cap, seed, args.seconds) for seed in range(args.seeds)]
        med = [statistics.median(pct(w, q) for w in runs) for q in (0.5, 0.9, 0.99)]
        worst = max(max(w) for w in runs)
        print(f"| {cap:g} | {med[0]:.3f} | {med[1]:.3f} | {med[2]:.3f} | {worst:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
