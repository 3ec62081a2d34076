"""How soon the board holds the fallback after the last state, when the flight
controller's link is lost or a process of the critical path freezes, on an idle or a
loaded machine (README: "latched within 100 ms of the last state").

    python bench/fallback.py [--trials 12] [--load 2] [--rt-priority N] [--json]

Router, sim-ris (the board on a pty, its latches stamped on ris/latched), ris-driver
(fallback off), optimizer, predictor and mav-ingest as processes, the fake flight
controller in this one. Each trial waits for the flow, then (in turn) pauses the
flight controller (link lost), freezes mav-ingest or freezes the predictor with
SIGSTOP, and stamps the fallback's latch. The gap is counted from the source sample of
the last pattern applied before it (ris/applied's t_source_ns: the last state that got
through), and, for the two faults that stop the states, also from the arrival here of
the last uav/state. ``--load N`` runs N busy loops beside it (each a full core);
``--rt-priority N`` runs the driver under SCHED_FIFO (its deadline then waits for a
wake-up, not for the busy loops' time slices).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


from bench.pipeline import pct
from liveris.kernel.options import BusOptions
from liveris.kernel.procs import ProcessGroup, free_port, open_session
from liveris.lab.fakes.flight_controller import FakeFlightController
from schemas import RisApplied, RisLatched, UavState

MS = 1_000_000
FAULTS = ("link", "freeze mav-ingest", "freeze predictor")
OFF = "0" * 30


def wait_for(pred, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


def run(trials: int, load: int, out: Path, rt_priority: int | None = None) -> dict:
    port = free_port()
    ns = f"fb{uuid.uuid4().hex[:6]}"
    common = ["--connect", f"tcp/127.0.0.1:{port}", "--namespace", ns, "--no-multicast-scouting"]
    bus = BusOptions(connect=(f"tcp/127.0.0.1:{port}",), namespace=ns, multicast_scouting=False)
    ris_tty = out / "ris.tty"
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(load)]
    states: list[tuple[int, int]] = []  # (arrival here, seq)
    latched: list[RisLatched] = []
    applied: list[RisApplied] = []
    rows = []
    try:
        with FakeFlightController() as fc, ProcessGroup(out / "logs") as group:
            group.start(
                "router", "router", "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"
            )
            me = open_session(bus)
            me.declare_subscriber(
                f"{ns}/uav/state",
                lambda s: states.append(
                    (time.time_ns(), UavState.decode(s.payload.to_bytes()).seq)
                ),
            )
            me.declare_subscriber(
                f"{ns}/ris/latched",
                lambda s: latched.append(RisLatched.decode(s.payload.to_bytes())),
            )
            me.declare_subscriber(
                f"{ns}/ris/applied",
                lambda s: applied.append(RisApplied.decode(s.payload.to_bytes())),
            )
            group.start("sim-ris", "sim-ris", "--link", str(ris_tty), *common)
            if not wait_for(ris_tty.exists, 20):
                raise RuntimeError("sim-ris did not come up")
            rt = ["--rt-priority", str(rt_priority)] if rt_priority else []
            driver = ["--device", str(ris_tty), "--fallback", "off", *rt, *common]
            group.start("ris-driver", "ris-driver", *driver)
            group.start("optimizer", "optimizer", *common)
            group.start("predictor", "predictor", *common)
            why = group.wait_up(me, bus, ["sim-ris", "ris-driver", "optimizer", "predictor"])
            if why:
                raise RuntimeError(why)
            group.start("mav-ingest", "mav-ingest", "--device", fc.device, *common)
            procs = {p.name: p for p in group.procs}
            for i in range(trials):
                fault = FAULTS[i % len(FAULTS)]
                n0 = len(latched)
                if not wait_for(lambda n0=n0: sum(x.hex != OFF for x in latched[n0:]) >= 20, 20):
                    raise RuntimeError(f"trial {i}: no flow\n{group.log_tails(10)}")
                n_before = len(latched)
                if fault == "link":
                    fc.paused = True
                else:
                    os.kill(procs[fault.split()[1]].popen.pid, signal.SIGSTOP)
                ok = wait_for(lambda n=n_before: any(x.hex == OFF for x in latched[n:]), 3.0)
                if fault == "link":
                    fc.paused = False
                else:
                    os.kill(procs[fault.split()[1]].popen.pid, signal.SIGCONT)
                if not ok:
                    rows.append({"fault": fault, "gap_source_ms": None, "gap_arrival_ms": None})
                    continue
                fb = next(x for x in latched[n_before:] if x.hex == OFF)
                last = [a for a in applied if a.source == "config" and a.t_applied_ns < fb.t_ns]
                gap_source = (fb.t_ns - last[-1].t_source_ns) / MS if last else None
                arrivals = [t for t, _ in states if t < fb.t_ns]
                gap_arrival = (
                    (fb.t_ns - arrivals[-1]) / MS
                    if fault != "freeze predictor" and arrivals
                    else None
                )
                rows.append(
                    {"fault": fault, "gap_source_ms": gap_source, "gap_arrival_ms": gap_arrival}
                )
                print(
                    f"trial {i + 1:2d} {fault:17s} fallback latched {gap_source:6.1f} ms after "
                    "the last state through"
                    + (f", {gap_arrival:6.1f} ms after the last arrival" if gap_arrival else ""),
                    file=sys.stderr,
                )
            me.close()
            group.stop()
    finally:
        for p in busy:
            p.kill()
            p.wait()
    gaps = [r["gap_source_ms"] for r in rows if r["gap_source_ms"] is not None]
    arr = [r["gap_arrival_ms"] for r in rows if r["gap_arrival_ms"] is not None]
    return {
        "trials": trials,
        "load_busy_loops": load,
        "driver_rt_priority": rt_priority,
        "loadavg_1min": os.getloadavg()[0],
        "missed": sum(r["gap_source_ms"] is None for r in rows),
        "gap_source_ms": {
            "median": statistics.median(gaps) if gaps else None,
            "p90": pct(gaps, 0.9),
            "max": max(gaps) if gaps else None,
            "over_100": sum(g > 100 for g in gaps),
        },
        "gap_arrival_ms": {
            "median": statistics.median(arr) if arr else None,
            "max": max(arr) if arr else None,
            "over_100": sum(g > 100 for g in arr),
        },
        "rows": rows,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=12)
    p.add_argument("--load", type=int, default=0, help="busy loops beside the services")
    p.add_argument("--rt-priority", type=int, help="SCHED_FIFO priority of the driver")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as d:
        result = run(args.trials, args.load, Path(d), args.rt_priority)
    if args.json:
        print(json.dumps(result))
    else:
        g, a = result["gap_source_ms"], result["gap_arrival_ms"]
        print(
            f"load {args.load} busy loops (load average {result['loadavg_1min']:.1f}), driver "
            f"{'SCHED_FIFO ' + str(args.rt_priority) if args.rt_priority else 'SCHED_OTHER'}, "
            f"{args.trials} trials, {result['missed']} without a fallback within 3 s"
        )
        print(
            f"  from the last state through: median {g['median']:.1f} ms, p90 {g['p90']:.1f}, "
            f"max {g['max']:.1f}; over 100 ms: {g['over_100']}"
        )
        if a["median"] is not None:
            print(
                f"  from the last state's arrival: median {a['median']:.1f} ms, max "
                f"{a['max']:.1f}; over 100 ms: {a['over_100']}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
