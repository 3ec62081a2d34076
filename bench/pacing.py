"""How long replay takes to pace a recording whose topics carry offset clocks.

    python bench/pacing.py

A 60 s recording in file (arrival) order: topic a at 50 Hz, topic b at 10 Hz whose
log times run d seconds ahead (each source stamps with its own clock). Replay's
Pacing gives each sample's due time; the replay runs on a virtual clock (a sample
goes out at its due time, or at once when that is past). "before" is the pacing
replay had: one running maximum of log times for all topics, a step back over 1 s
re-paced from there.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.recorder.replay import BACKWARD_STEP_NS, Pacing

MS = 1_000_000
MAX_GAP_NS = 10_000 * MS


def recording(offset_s: float) -> list[tuple[str, int]]:
    out = [(k * 20 * MS, 0, "a", k * 20 * MS) for k in range(3000)]
    out += [(k * 100 * MS, 1, "b", k * 100 * MS + round(offset_s * 1e9)) for k in range(600)]
    return [(topic, log) for _, _, topic, log in sorted(out)]


def before(messages: list[tuple[str, int]]) -> tuple[float, int]:
    """(seconds, warnings) with one clock for every topic, as replay paced before."""
    shift, newest, warned, now, t0 = 0, None, 0, 0.0, messages[0][1]
    for _, log in messages:
        t = log + shift
        if newest is not None and t < newest - BACKWARD_STEP_NS:
            shift += newest - t
            t, warned = newest, warned + 1
        elif newest is not None and t - newest > MAX_GAP_NS:
            shift -= t - newest - MAX_GAP_NS
            t, warned = newest + MAX_GAP_NS, warned + 1
        newest = t if newest is None else max(newest, t)
        now = max(now, (t - t0) / 1e9)
    return now, warned


def now_(messages: list[tuple[str, int]]) -> tuple[float, int]:
    pace, now = Pacing(1.0, MAX_GAP_NS), 0.0
    for topic, log in messages:
        now = max(now, pace.due(topic, log, now))
    return now, pace.warned


def main() -> int:
    print(f"{'b ahead by':>10} {'before: s':>10} {'warnings':>9} {'now: s':>8} {'warnings':>9}")
    for offset_s in (0.0, 0.5, 2.0, 20.0):
        messages = recording(offset_s)
        (b_s, b_w), (n_s, n_w) = before(messages), now_(messages)
        print(f"{offset_s:>9g}s {b_s:10.2f} {b_w:9d} {n_s:8.2f} {n_w:9d}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
