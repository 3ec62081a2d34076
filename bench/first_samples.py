"""Whether a new peer's first sample reaches a peer already on the bus: the reason for
liveris.kernel.links (a service waits, before its first sample, for its links).

    python bench/first_samples.py [--runs N] [--load K] [--json]

A router (liveris's configuration) and a subscriber peer run in this process; each run
opens a new peer session, declares a publisher as a service does (express, real-time,
block), puts one sample and waits 1 s for it at the subscriber. "before": the put right
after zenoh's open, as services did; "now": after ``settle_links``, as services do.
Then the same with the peer opened before its router listens (the router a subprocess
started once the peer is open). ``--load K`` runs K busy processes meanwhile (this
machine has 2 cores). Prints the samples lost of N and the median wait
``settle_links`` cost.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import statistics
import subprocess
import sys
import threading
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import zenoh

from liveris.kernel.links import settle_links
from liveris.kernel.options import BusOptions
from liveris.kernel.procs import free_port, open_session

KEY = "bench/first"


def _busy() -> None:
    while True:
        pass


def one(bus: BusOptions, got: threading.Event, settle: bool, tag: str) -> tuple[bool, float]:
    """(arrived, seconds the settle took)."""
    got.clear()
    with zenoh.open(bus.zenoh_config()) as peer:
        pub = peer.declare_publisher(
            bus.key(f"{KEY}/{tag}"),
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        waited_s = 0.0
        if settle:
            waited_s = settle_links(peer, bus).waited_s
        pub.put(b"first")
        return got.wait(1.0), waited_s


def router_first(runs: int) -> dict[str, dict[str, float]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    hub = BusOptions(listen=(endpoint,), mode="router", multicast_scouting=False)
    bus = BusOptions(
        connect=(endpoint,), namespace=f"fs{uuid.uuid4().hex[:6]}", multicast_scouting=False
    )
    got = threading.Event()
    out: dict[str, dict[str, float]] = {}
    with zenoh.open(hub.zenoh_config()), open_session(bus) as me:
        me.declare_subscriber(bus.key(f"{KEY}/**"), lambda _s: got.set())
        for label, settle in (("before", False), ("now", True)):
            results = [one(bus, got, settle, f"{label}{i}") for i in range(runs)]
            out[label] = {
                "lost": sum(not ok for ok, _ in results),
                "runs": runs,
                "median_settle_ms": statistics.median(w for _, w in results) * 1e3,
            }
    return out


def router_late(runs: int) -> dict[str, dict[str, float]]:
    """The peer opens, then its router starts (a process: it takes 1-2 s to listen)."""
    out: dict[str, dict[str, float]] = {}
    for label, settle in (("before", False), ("now", True)):
        lost, waits = 0, []
        for _ in range(runs):
            endpoint = f"tcp/127.0.0.1:{free_port()}"
            bus = BusOptions(connect=(endpoint,), namespace="late", multicast_scouting=False)
            got = threading.Event()
            cmd = [sys.executable, "-m", "liveris", "router", "--listen", endpoint]
            with zenoh.open(bus.zenoh_config()) as peer:
                pub = peer.declare_publisher(bus.key(KEY), express=True)
                router = subprocess.Popen(
                    [*cmd, "--no-multicast-scouting"], stderr=subprocess.DEVNULL
                )
                try:
                    # the subscriber waits for the router (open_session), as a recorder
                    # started beside it does
                    with open_session(bus) as me:
                        me.declare_subscriber(bus.key(KEY), lambda _s, got=got: got.set())
                        if settle:
                            waits.append(settle_links(peer, bus).waited_s)
                        pub.put(b"first")
                        lost += not got.wait(1.0)
                finally:
                    router.terminate()
                    router.wait(10)
        out[label] = {
            "lost": lost,
            "runs": runs,
            "median_settle_ms": statistics.median(waits) * 1e3 if waits else 0.0,
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=30)
    parser.add_argument("--late-runs", type=int, default=5, help="runs with the router late")
    parser.add_argument("--load", type=int, default=0, help="busy processes meanwhile")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    hogs = [multiprocessing.Process(target=_busy, daemon=True) for _ in range(args.load)]
    for h in hogs:
        h.start()
    try:
        result = {
            "load": args.load,
            "router_first": router_first(args.runs),
            "router_late": router_late(args.late_runs),
        }
    finally:
        for h in hogs:
            h.terminate()
    if args.json:
        print(json.dumps(result, indent=2))
        return
    print(f"busy processes meanwhile: {args.load}")
    for case, title in (
        ("router_first", "peer joins a running bus"),
        ("router_late", "peer opens before its router"),
    ):
        for label, r in result[case].items():
            print(
                f"{title:30} {label:6} first sample lost {r['lost']:.0f} of {r['runs']:.0f}"
                f"  (settle median {r['median_settle_ms']:.1f} ms)"
            )


if __name__ == "__main__":
    main()
