"""End-to-end latency, headroom and cost of the five services (issue 6).

    python bench/pipeline.py latency [--topology router|p2p] [--seconds 60] [--rate-hz 50]
    python bench/pipeline.py headroom [--rates 50,100,200,500,1000] [--seconds 60]
    python bench/pipeline.py latency --short          # a few seconds, the CI smoke run

Latency is from the last byte of the MAVLink IMU frame that completes a state, written
into mav-ingest's pty by the fake flight controller, to the '\\n' of the matching
``!0x...`` command read from ris-driver's pty by the fake board (no wire time modelled:
the 115200 Bd wire time of the command is reported beside it as the physical floor).
The five services run as separate processes; with ``--topology router`` they join a
``liveris router``, with ``p2p`` they are peers that connect to each other directly.
The shares per hop come from this script's own subscriber, which stamps every
uav/state, ris/pose_pred and ris/config as it arrives.

Cost: CPU (utime + stime from /proc) and resident memory of every service process.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import statistics
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import itertools

import zenoh

from liveris.bus import BusOptions
from liveris.fakes.flight_controller import FakeFlightController
from liveris.fakes.ris_board import FakeRisBoard
from liveris.procs import ProcessGroup
from schemas import RisApplied, RisConfig, RisPose, UavState

WIRE_FLOOR_MS = 34 * 10 / 115200 * 1e3  # "!0x" + 30 hex + "\n" at 115200 Bd, 8N1
SERVICES = ("mav-ingest", "predictor", "optimizer", "ris-driver", "recorder")
CLK_TCK = os.sysconf("SC_CLK_TCK")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))] if xs else float("nan")


def proc_cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime


def proc_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


class Stamps:
    """Arrival time of every message of the pipeline at this process."""

    def __init__(self, session: zenoh.Session, ns: str) -> None:
        self.state: dict[int, tuple[int, int]] = {}  # seq -> (arrival, t_fc_imu_ns)
        self.pose: dict[int, int] = {}
        self.config: dict[int, int] = {}
        self.applied: list[RisApplied] = []
        self.lock = threading.Lock()

        def on(kind: str):
            def cb(sample: zenoh.Sample) -> None:
                t = time.time_ns()
                data = sample.payload.to_bytes()
                with self.lock:
                    if kind == "state":
                        s = UavState.decode(data)
                        self.state[s.seq] = (t, s.t_fc_imu_ns or 0)
                    elif kind == "pose":
                        self.pose[RisPose.decode(data).seq] = t
                    elif kind == "config":
                        self.config[RisConfig.decode(data).seq] = t
                    else:
                        self.applied.append(RisApplied.decode(data))

            return cb

        self.subs = [
            session.declare_subscriber(f"{ns}/{k}", on(n))
            for k, n in (
                ("uav/state", "state"),
                ("ris/pose_pred", "pose"),
                ("ris/config", "config"),
                ("ris/applied", "applied"),
            )
        ]


def run_pipeline(
    topology: str,
    seconds: float,
    rate_hz: float,
    out_dir: Path,
    driver_rate_hz: float | None = None,
) -> dict:
    port = free_port()
    ns = f"bench{port}"
    ports = {name: free_port() for name in SERVICES}
    if topology == "router":
        endpoints = {name: ["--connect", f"tcp/127.0.0.1:{port}"] for name in SERVICES}
        mine = BusOptions(connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
    else:  # each peer listens on its own port and connects to all the others
        endpoints = {}
        for name in SERVICES:
            args = ["--listen", f"tcp/127.0.0.1:{ports[name]}"]
            for other in SERVICES:
                if other != name:
                    args += ["--connect", f"tcp/127.0.0.1:{ports[other]}"]
            endpoints[name] = args
        mine = BusOptions(
            connect=tuple(f"tcp/127.0.0.1:{p}" for p in ports.values()), multicast_scouting=False
        )
    common = ["--namespace", ns, "--no-multicast-scouting"]
    board = FakeRisBoard(model_wire_time=False)
    fc = FakeFlightController()
    fc.write_log = []
    group = ProcessGroup(out_dir / "logs")
    router = None
    cpu0: dict[str, float] = {}
    with board, fc:
        if topology == "router":
            router = group.start(
                "router", "router", "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"
            )
            time.sleep(0.5)
        session = zenoh.open(mine.zenoh_config())
        stamps = Stamps(session, ns)
        drv_rate = driver_rate_hz or max(50.0, rate_hz * 1.25)
        procs = {
            "recorder": group.start(
                "recorder",
                "recorder",
                "--out",
                str(out_dir / "bench.mcap"),
                *endpoints["recorder"],
                *common,
            ),
            "ris-driver": group.start(
                "ris-driver",
                "ris-driver",
                "--device",
                board.device,
                "--fallback",
                "off",
                "--max-rate-hz",
                str(drv_rate),
                *endpoints["ris-driver"],
                *common,
            ),
            "optimizer": group.start(
                "optimizer", "optimizer", "--scenario", "ii", *endpoints["optimizer"], *common
            ),
            "predictor": group.start("predictor", "predictor", *endpoints["predictor"], *common),
            "mav-ingest": group.start(
                "mav-ingest",
                "mav-ingest",
                "--device",
                fc.device,
                "--rate-hz",
                str(rate_hz),
                *endpoints["mav-ingest"],
                *common,
            ),
        }
        deadline = time.monotonic() + 30
        while len(stamps.applied) < 20 and time.monotonic() < deadline:
            if group.dead():
                raise SystemExit(f"died: {[p.name for p in group.dead()]}")
            time.sleep(0.1)
        # steady state from here
        n_latched0 = len(board.log.latched)
        n_applied0 = len(stamps.applied)
        cpu0 = {n: proc_cpu_s(p.popen.pid) for n, p in procs.items()}
        t0 = time.monotonic()
        time.sleep(seconds)
        wall = time.monotonic() - t0
        cpu = {n: (proc_cpu_s(p.popen.pid) - cpu0[n]) / wall * 100 for n, p in procs.items()}
        rss = {n: proc_rss_mb(p.popen.pid) for n, p in procs.items()}
        latched = list(board.log.latched)
        with stamps.lock:
            applied = list(stamps.applied)
            state, pose, config = dict(stamps.state), dict(stamps.pose), dict(stamps.config)
        write_log = list(fc.write_log)
        for s in stamps.subs:
            s.undeclare()
        session.close()
        group.stop()
        del router
    # The board latches exactly the patterns the driver got #OK for, in order.
    offset = len(latched) - len(applied)
    imu_written = {t_field: t_w for msg_id, t_field, t_w in write_log if msg_id in (105, 26)}
    e2e, hops = [], {"ingest": [], "predictor": [], "optimizer": [], "driver": []}
    seqs = []
    for k in range(n_applied0, len(applied)):
        a = applied[k]
        if a.source != "config" or k + offset < n_latched0 or a.seq not in state:
            continue
        t_latch = latched[k + offset][0]
        t_state, t_fc_imu = state[a.seq]
        t_write = imu_written.get(t_fc_imu)
        if t_write is None or a.seq not in pose or a.seq not in config:
            continue
        seqs.append(a.seq)
        e2e.append((t_latch - t_write) / 1e6)
        hops["ingest"].append((t_state - t_write) / 1e6)
        hops["predictor"].append((pose[a.seq] - t_state) / 1e6)
        hops["optimizer"].append((config[a.seq] - pose[a.seq]) / 1e6)
        hops["driver"].append((t_latch - config[a.seq]) / 1e6)
    produced = sorted(s for s in state if s >= min(seqs, default=0))
    gaps = sum(1 for a, b in itertools.pairwise(produced) if b != a + 1)
    reordered = sum(1 for a, b in itertools.pairwise(seqs) if b <= a)
    expected = wall * rate_hz
    return {
        "topology": topology,
        "rate_hz": rate_hz,
        "seconds": round(wall, 1),
        "commands": len(e2e),
        "commands_expected": round(min(expected, wall * drv_rate)),
        "state_gaps": gaps,
        "reordered": reordered,
        "e2e_ms": {"p50": pct(e2e, 0.5), "p99": pct(e2e, 0.99), "max": max(e2e, default=0)},
        "hop_p50_ms": {h: statistics.median(v) if v else None for h, v in hops.items()},
        "wire_floor_ms": WIRE_FLOOR_MS,
        "cpu_percent": {n: round(v, 1) for n, v in cpu.items()},
        "cpu_percent_five": round(sum(cpu.values()), 1),
        "rss_mb": {n: round(v, 1) for n, v in rss.items()},
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("latency")
    p.add_argument("--topology", choices=("router", "p2p"), default="router")
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--rate-hz", type=float, default=50.0)
    p.add_argument("--short", action="store_true")
    p.add_argument("--json", action="store_true")
    h = sub.add_parser("headroom")
    h.add_argument("--rates", default="50,100,200,500,1000")
    h.add_argument("--seconds", type=float, default=60.0)
    h.add_argument("--topology", choices=("router", "p2p"), default="router")
    h.add_argument("--short", action="store_true")
    h.add_argument("--json", action="store_true")
    args = parser.parse_args()
    out = Path(os.environ.get("BENCH_OUT", "/tmp/liveris-bench"))
    out.mkdir(parents=True, exist_ok=True)
    print(
        f"# {platform.node()} {platform.machine()}, {os.cpu_count()} cores, "
        f"python {platform.python_version()}, {time.strftime('%Y-%m-%d %H:%M')}",
        file=sys.stderr,
    )
    if args.what == "latency":
        seconds = 5.0 if args.short else args.seconds
        r = run_pipeline(args.topology, seconds, args.rate_hz, out)
        print(json.dumps(r) if args.json else _latency_text(r))
        return 0
    results = []
    for rate in [float(x) for x in args.rates.split(",")]:
        r = run_pipeline(args.topology, 4.0 if args.short else args.seconds, rate, out)
        ok = (
            r["state_gaps"] == 0
            and r["reordered"] == 0
            and r["e2e_ms"]["p99"] <= 2.5
            and r["commands"] >= 0.95 * r["commands_expected"]
        )
        r["sustained"] = ok
        results.append(r)
        print(_latency_text(r) + f"\n  sustained: {ok}\n", file=sys.stderr)
    best = max((r["rate_hz"] for r in results if r["sustained"]), default=None)
    print(
        json.dumps({"rates": results, "highest_sustained_hz": best})
        if args.json
        else f"highest sustained rate: {best} Hz"
    )
    return 0


def _latency_text(r: dict) -> str:
    e, h = r["e2e_ms"], r["hop_p50_ms"]
    hops = ", ".join(f"{k} {v:.3f}" for k, v in h.items() if v is not None)
    cpu = ", ".join(f"{k} {v}" for k, v in r["cpu_percent"].items())
    rss = ", ".join(f"{k} {v:.0f}" for k, v in r["rss_mb"].items())
    return (
        f"{r['topology']} at {r['rate_hz']:.0f} Hz for {r['seconds']} s: {r['commands']} "
        f"commands (expected {r['commands_expected']}), gaps {r['state_gaps']}, "
        f"reordered {r['reordered']}\n"
        f"  end to end ms: p50 {e['p50']:.3f}  p99 {e['p99']:.3f}  max {e['max']:.3f}"
        f"   (board wire time {r['wire_floor_ms']:.2f} ms not included)\n"
        f"  hop p50 ms: {hops}\n  CPU % of one core: {cpu}; five together "
        f"{r['cpu_percent_five']}\n  RSS MB: {rss}"
    )


if __name__ == "__main__":
    sys.exit(main())
