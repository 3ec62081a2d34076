"""How long a new peer session takes to link to the services, and what `liveris status`
sees: the reason for liveris.kernel.census's settling time.

    python bench/census.py [--runs N] [--topology router|multicast] [--short] [--json]

Four services (recorder, optimizer, predictor, sim-vna) run as peer processes, meeting
at a router or by multicast scouting (in a namespace of their own). Each run opens a
new peer session and records when its last link opened and when its last service token
came, counted from the moment open returned; then it runs `liveris status --json` in
the default way (a process) and counts the services listed, and times it. "before"
asks as the command did, a liveliness get at once after open.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import zenoh

from liveris.kernel.options import BusOptions
from liveris.kernel.procs import PeerRig, ProcessGroup
from schemas import keys

SERVICES = ("recorder", "optimizer", "predictor", "sim-vna")


def one_session(options: BusOptions) -> dict[str, float | int]:
    prefix = options.key(f"{keys.ALIVE_PREFIX}/")
    links: list[float] = []
    tokens: list[float] = []
    session = zenoh.open(options.zenoh_config())
    t0 = time.monotonic()
    before = len([r for r in session.liveliness().get(f"{prefix}**", timeout=2) if r.ok])
    listener = session.info.declare_transport_events_listener(
        lambda _e: links.append(time.monotonic() - t0), history=True
    )
    sub = session.liveliness().declare_subscriber(
        f"{prefix}**", lambda _s: tokens.append(time.monotonic() - t0), history=True
    )
    time.sleep(1.0)  # a benchmark's observation window, not a synchronisation
    listener.undeclare()
    sub.undeclare()
    session.close()
    return {
        "last_link_ms": 1e3 * max(links, default=0.0),
        "last_token_ms": 1e3 * max(tokens, default=0.0),
        "tokens": len(tokens),
        "before_listed": before,
    }


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--topology", choices=("router", "multicast"), default="router")
    ap.add_argument("--short", action="store_true", help="3 runs (the smoke test)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    runs = 3 if args.short else args.runs
    ns = f"bench{uuid.uuid4().hex[:6]}"
    rig = PeerRig.make(args.topology, ns)
    flags, options = list(rig.flags), rig.bus
    rows = []
    with tempfile.TemporaryDirectory() as tmp, ProcessGroup(Path(tmp) / "logs") as group:
        if rig.router is not None:
            group.start("router", "router", "--listen", rig.router, "--no-multicast-scouting")
        for name in SERVICES:
            extra = ["--out", f"{tmp}/"] if name == "recorder" else []
            group.start(name, name, *extra, "--mode", "peer", *flags)
        with zenoh.open(options.zenoh_config()) as session:
            why = group.wait_up(session, options, SERVICES)
        if why is not None:
            print(f"census bench: {why}", file=sys.stderr)
            return 1
        for _ in range(runs):
            row = one_session(options)
            t = time.monotonic()
            out = subprocess.run(
                [sys.executable, "-m", "liveris", "status", "--mode", "peer", *flags, "--json"],
                capture_output=True,
                text=True,
            )
            row["status_s"] = time.monotonic() - t
            row["status_listed"] = len(json.loads(out.stdout)["alive"]) if out.stdout else 0
            rows.append(row)
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    doc = {
        "topology": args.topology,
        "runs": runs,
        "services": len(SERVICES),
        "median": med,
        "before_complete": sum(r["before_listed"] == len(SERVICES) for r in rows),
        "status_complete": sum(r["status_listed"] == len(SERVICES) for r in rows),
        "last_token_ms_max": max(r["last_token_ms"] for r in rows),
    }
    if args.json:
        print(json.dumps(doc))
    else:
        print(
            f"{args.topology}: {runs} runs, {len(SERVICES)} services; median last link "
            f"{med['last_link_ms']:.1f} ms, last token {med['last_token_ms']:.1f} ms "
            f"(max {doc['last_token_ms_max']:.1f}) after open\n"
            f"  asked at once (before): complete {doc['before_complete']}/{runs}\n"
            f"  liveris status: complete {doc['status_complete']}/{runs}, "
            f"median {med['status_s']:.2f} s"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
