"""How mav-ingest's clock mapping (ClockSync) holds up when clocks misbehave.

    python bench/clock_map.py [--json]

A synthetic 50 Hz stream of flight-controller frames (1-3 ms serial delay) is fed to
ClockSync as the service feeds it: each frame with its wall and steady receive
times, TIMESYNC round trips (4-7 ms) with steady send and receive times. For every
frame the age the driver would judge it by is wall now - mapped sample time (the
driver refuses a pattern whose source is older than 80 ms: "stale s" counts the
seconds of such frames), and the mapping's error is mapped minus true sample time
(worst after the first 5 s; positive: mapped later than sampled, so a stale pattern
looks fresh; negative: it looks older, and is refused).
"before" feeds the wall
clock only and never lets a TIMESYNC offset go stale, as mav-ingest did.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.mav_ingest.core import ClockSync

MS = 1_000_000
S = 1_000_000_000
STALE_MS = 80.0
BOOT_OFFSET_NS = 123_456_789_000  # flight-controller clock at local steady time 0
WALL0_NS = 1_700_000_000 * S  # wall clock at steady time 0, before any step


@dataclass(frozen=True)
class Case:
    name: str
    minutes: float = 1.0
    step_at_s: float | None = None  # the wall clock steps by step_s at this steady time
    step_s: float = 0.0
    drift: float = 0.0  # flight-controller clock rate error
    timesync_every_s: float | None = None
    timesync_once_at_s: float | None = None
    udp_late: bool = False  # 10 % of frames 0-60 ms late, reordered
    reply_error_s: float = 0.0  # TIMESYNC answered by a clock this far off the FC's
    link_s: float = 0.0  # a one-way delay of every frame and reply leg besides the serial 1-3 ms


CASES = (
    Case("control: no TIMESYNC"),
    Case("wall clock +1 s at 20 s (NTP), no TIMESYNC", step_at_s=20, step_s=1.0),
    Case("wall clock +1 h at 20 s (no RTC), no TIMESYNC", step_at_s=20, step_s=3600.0),
    Case("wall clock -1 s at 20 s, no TIMESYNC", step_at_s=20, step_s=-1.0),
    Case("TIMESYNC every 1 s, wall clock +1 s at 20 s", timesync_every_s=1, step_at_s=20, step_s=1),
    Case(
        "TIMESYNC once at 1 s, wall clock +1 s at 20 s",
        timesync_once_at_s=1,
        step_at_s=20,
        step_s=1,
    ),
    Case(
        "TIMESYNC once at 1 s, FC clock 50 ppm slow, 30 min", 30, timesync_once_at_s=1, drift=-5e-5
    ),
    Case("FC clock 100 ppm slow, no TIMESYNC", drift=-1e-4),
    Case("UDP: 10 % of frames 0-60 ms late, reordered", udp_late=True),
    Case("TIMESYNC every 1 s by a clock 150 ms behind", timesync_every_s=1, reply_error_s=-0.15),
    Case("TIMESYNC every 1 s by a clock 150 ms ahead", timesync_every_s=1, reply_error_s=0.15),
    Case("TIMESYNC every 1 s over a radio link, 150 ms each way", timesync_every_s=1, link_s=0.15),
)


def run(case: Case, before: bool, seed: int = 1) -> dict[str, object]:
    rng = random.Random(seed)
    clock = ClockSync()
    if before:  # as it was: never stale, no bound on round trips, frames never asked
        clock = ClockSync(timesync_stale_s=1e9)
        clock.MAX_RTT_NS = clock.FUTURE_TOLERANCE_NS = clock.MAX_HOLD_NS = 1 << 62

    def wall(steady: int) -> int:
        stepped = case.step_at_s is not None and steady >= case.step_at_s * S
        return WALL0_NS + steady + (round(case.step_s * S) if stepped else 0)

    def fc(steady: int) -> int:
        return BOOT_OFFSET_NS + round((1 + case.drift) * steady)

    events: list[tuple[int, int, tuple]] = []  # (steady arrival, order, event)
    for k in range(int(case.minutes * 60 * 50)):
        sampled = k * 20 * MS
        link = round(case.link_s * S)
        delay = link + MS + rng.randrange(2 * MS)
        if case.udp_late and rng.random() < 0.1:
            delay += rng.randrange(60 * MS)
        due = (case.timesync_every_s and k % round(50 * case.timesync_every_s) == 0) or (
            case.timesync_once_at_s is not None and k == round(case.timesync_once_at_s * 50)
        )
        if due:
            rtt = 2 * link + 4 * MS + rng.randrange(3 * MS)
            tc1 = fc(sampled + link + 2 * MS) + round(case.reply_error_s * S)
            events.append((sampled + rtt, 0, ("reply", tc1, sampled, sampled + rtt)))
        events.append((sampled + delay, 1, ("frame", fc(sampled), sampled + delay, sampled)))
    ages_ms: list[float] = []
    errors_ms: list[float] = []  # mapped minus the true (wall) sample time
    for _, _, event in sorted(events, key=lambda e: (e[0], e[1])):
        if event[0] == "reply":
            _, tc1, sent, received = event
            if before:
                clock.on_reply(tc1, wall(sent), wall(received))
            else:
                clock.on_reply(tc1, sent, received, wall(received))
            continue
        _, t_fc, received, sampled = event
        if before:
            clock.on_frame(t_fc, wall(received))
        else:
            clock.on_frame(t_fc, wall(received), received)
        mapped = clock.to_local(t_fc)
        assert mapped is not None
        ages_ms.append((wall(received) - mapped) / MS)
        if received > 5 * S:  # after the first replies have come
            errors_ms.append((mapped - wall(sampled)) / MS)
    stale = sum(a > STALE_MS for a in ages_ms)
    return {
        "case": case.name,
        "frames": len(ages_ms),
        "stale": stale,
        "stale_s": stale / 50,
        "worst_ms": max(ages_ms, key=abs),
        "worst_error_ms": max(errors_ms, key=abs),
        # mapped more than 5 ms ahead of its arrival: under the driver's 250 ms lead, a
        # stale pattern taken for a fresh one
        "future": sum(a < -5 for a in ages_ms),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    rows = [{"before": run(c, before=True), "now": run(c, before=False)} for c in CASES]
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(
        f"{'case':56} {'before: stale s':>15} {'error ms':>9} {'now: stale s':>12} {'error ms':>9}"
    )
    for r in rows:
        b, n = r["before"], r["now"]
        print(
            f"{b['case']:56} {b['stale_s']:15.1f} {b['worst_error_ms']:9.1f} "
            f"{n['stale_s']:12.1f} {n['worst_error_ms']:9.1f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
