"""End-to-end latency, headroom and cost of the five services.

    python bench/pipeline.py latency [--topology router|client|p2p] [--seconds 60] [--rate-hz 50]
    python bench/pipeline.py headroom [--rates 50,100,200,500,1000] [--seconds 60]
    python bench/pipeline.py latency --short          # a few seconds, the CI smoke run
    python bench/pipeline.py latency --driver-max-rate-hz 50   # the old default cap
    python bench/pipeline.py latency --view    # liveris view beside, a Foxglove client on it

Latency is from the last byte of the MAVLink IMU frame that completes a state, written
into mav-ingest's pty by the fake flight controller, to the '\\n' of the matching
``!0x...`` command read from ris-driver's pty by the fake board (no wire time and no
processing time modelled, so the latch is stamped when the line is read; the 115200 Bd
wire time of the command is reported beside it as the physical floor). The five
services run as separate processes; with ``--topology router`` they are peers that join
a ``liveris router`` and then, as zenoh peers do, link to each other directly; with
``client`` every message goes through the router (the mode a password implies); with
``p2p`` they are peers given each other's endpoints, no router at all; with
``--chain`` mav-ingest to ris-driver run as one ``liveris chain`` process (the recorder
stays separate). The shares per hop come from this script's own subscriber, which
stamps every uav/state, ris/pose_pred and ris/config as it arrives (meaningless for
the chain, which publishes after handing on), and from the services' own stamps
(rx->write: state parsed to command written; write->latch).

Headroom: a rate is sustained when no state is missing or out of order, every state
in the measured span reached the board as a command, and p99 is within 2.5 ms.

Cost: CPU (utime + stime from /proc) and resident memory of every service process.

With ``--view``, ``liveris view`` runs beside the services (a peer, like the recorder)
and a Foxglove WebSocket client (tests/support/foxglove_ws.py) subscribes to every
channel it offers and reads all it is sent: what the view costs when someone watches.
"""

from __future__ import annotations

import argparse
import bisect
import json
import os
import platform
import statistics
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import itertools

import zenoh

from liveris.kernel.inbox import wait_until_set
from liveris.kernel.options import BusOptions
from liveris.kernel.procs import ProcessGroup, cpu_s, free_port, rss_mb
from liveris.kernel.service import status_replies
from liveris.lab.fakes.flight_controller import FakeFlightController
from schemas import RisApplied, RisConfig, RisLatched, RisPose, UavState
from services.ris_driver.core import DriverConfig

WIRE_FLOOR_MS = 34 * 10 / 115200 * 1e3  # "!0x" + 30 hex + "\n" at 115200 Bd, 8N1
DRIVER_DEFAULT_RATE_HZ = DriverConfig().max_rate_hz
SERVICES = ("mav-ingest", "predictor", "optimizer", "ris-driver", "recorder")
RUNNING: list = []  # (process group, fake FC process) of runs, stopped whatever happens


def stop_all() -> None:
    for group, fc_proc in RUNNING:
        group.stop()
        if fc_proc.poll() is None:
            fc_proc.terminate()
            fc_proc.wait(10)


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))] if xs else float("nan")


def latch_of_each_applied(
    applied: list[RisApplied], latched: list[RisLatched]
) -> list[tuple[RisApplied, RisLatched]]:
    """(ris/applied, ris/latched) pairs: each #OK with the board's latch of that pattern
    between its send and itself (one host, one clock, in the benchmarks). Pairing the
    k-th of each, from either end, goes wrong when a recording lacks the first or the
    last of either."""
    t_latch = [lat.t_ns for lat in latched]
    pairs = []
    for a in applied:
        k = bisect.bisect_right(t_latch, a.t_applied_ns) - 1
        if k >= 0 and latched[k].hex == a.hex and a.t_applied_ns - t_latch[k] <= a.rtt_ns:
            pairs.append((a, latched[k]))
    return pairs


class Stamps:
    """Arrival time of every pipeline message here; callbacks only stamp and keep the
    bytes (decoding waits for the end, so it cannot delay the next arrival)."""

    KEYS = ("uav/state", "ris/pose_pred", "ris/config", "ris/applied", "ris/latched")

    def __init__(self, session: zenoh.Session, ns: str) -> None:
        self.raw: dict[str, list[tuple[int, bytes]]] = {k: [] for k in self.KEYS}

        def on(key: str):
            out = self.raw[key]
            return zenoh.handlers.Callback(
                lambda s: out.append((time.time_ns(), s.payload.to_bytes())), indirect=False
            )

        self.subs = [session.declare_subscriber(f"{ns}/{k}", on(k)) for k in self.KEYS]

    def count(self, key: str) -> int:
        return len(self.raw[key])


class Viewer:
    """A Foxglove client on the view: subscribes to every channel, reads everything."""

    def __init__(self, port: int) -> None:
        from tests.support.foxglove_ws import FoxgloveClient, MessageData

        self._data_type = MessageData
        self.port = port
        self.messages = 0
        self.subscribed = 0
        self.error: str | None = None
        self._stop = threading.Event()
        deadline = time.monotonic() + 30
        while True:  # the view's server comes up after its process starts
            try:
                self.client = FoxgloveClient("127.0.0.1", port)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise SystemExit(f"no Foxglove server on port {port}") from None
                time.sleep(0.1)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        seen: set[int] = set()
        try:
            while not self._stop.is_set():
                try:
                    m = self.client.receive(time.monotonic() + 0.5)
                except TimeoutError:
                    continue
                if isinstance(m, self._data_type):
                    self.messages += 1
                    continue
                new = [c for c in self.client.channels if c not in seen]
                if new:  # channels come as the view meets topics: take each as it comes
                    seen.update(new)
                    topics = [self.client.channels[c]["topic"] for c in new]
                    self.client.subscribe(topics)
                    self.subscribed += len(new)
        except (OSError, ConnectionError) as exc:
            if not self._stop.is_set():
                self.error = str(exc)

    def stop(self) -> dict:
        self._stop.set()
        self.thread.join(timeout=5)
        self.client.close()
        return {"channels": self.subscribed, "messages": self.messages, "error": self.error}


def fake_fc_process(link: str, log_path: str) -> int:
    """Helper process: the fake flight controller on a pty; its write log on SIGTERM."""
    import signal

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    from liveris.lab.fakes.transport import PtyTransport

    fc = FakeFlightController(transport=PtyTransport(link))
    fc.write_log = []
    with fc:
        wait_until_set(stop)
    Path(log_path).write_text(json.dumps(fc.write_log))
    return 0


def run_pipeline(
    topology: str,
    seconds: float,
    rate_hz: float,
    out_dir: Path,
    driver_rate_hz: float | None = None,
    recorder: bool = True,
    low_latency: bool = False,
    combined: bool = False,
    chain: bool = False,
    rt_priority: int | None = None,
    view: bool = False,
) -> dict:
    if view and topology == "p2p":
        raise SystemExit("--view: with --topology router or client (it joins like the recorder)")
    port = free_port()
    ns = f"bench{port}"
    ports = {name: free_port() for name in SERVICES}
    if topology in ("router", "client"):
        # router: peers that join a router, then link to each other directly (zenoh's
        # gossip); client: every message goes through the router (as with a password).
        mode = "client" if topology == "client" else "peer"
        endpoints = {
            name: ["--connect", f"tcp/127.0.0.1:{port}", "--mode", mode] for name in SERVICES
        }
        mine = BusOptions(
            connect=(f"tcp/127.0.0.1:{port}",),
            mode=mode,
            multicast_scouting=False,
            low_latency=low_latency,
        )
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
    # real-time scheduling for the services on the critical path (not the recorder)
    rt = ["--rt-priority", str(rt_priority)] if rt_priority else []
    if low_latency:
        common.append("--low-latency")
    group = ProcessGroup(out_dir / "logs")
    fc_link, ris_link = out_dir / f"fc{port}.tty", out_dir / f"ris{port}.tty"
    fc_log = out_dir / f"fc{port}.json"
    import subprocess

    # With --rt-priority the fake flight controller runs under SCHED_FIFO too: it stands
    # for hardware, and a fake that stalls delivers states in bursts.
    chrt = ["chrt", "-f", str(rt_priority)] if rt_priority else []
    fc_proc = subprocess.Popen([*chrt, sys.executable, __file__, "_fc", str(fc_link), str(fc_log)])
    RUNNING.append((group, fc_proc))
    router = None
    cpu0: dict[str, float] = {}
    if True:
        if topology in ("router", "client"):
            router = group.start(
                "router",
                "router",
                "--listen",
                f"tcp/127.0.0.1:{port}",
                "--no-multicast-scouting",
                *(["--low-latency"] if low_latency else []),  # every node on a link agrees
            )
            time.sleep(0.5)
        session = zenoh.open(mine.zenoh_config())
        stamps = Stamps(session, ns)
        group.start(
            "sim-ris",
            "sim-ris",
            "--link",
            str(ris_link),
            "--no-wire-time",
            "--processing-ms",
            "0",
            *[a for name in SERVICES for a in ("--connect", f"tcp/127.0.0.1:{ports[name]}")]
            if topology == "p2p"
            else endpoints["recorder"],
            *common,
            *rt,  # the board is hardware: it must not wait for the CPU either
        )
        deadline = time.monotonic() + 30
        while not (fc_link.exists() and ris_link.exists()):
            if group.dead() or fc_proc.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"no fakes' ptys; logs in {group.log_dir}")
            time.sleep(0.05)
        # The driver's own default cap (100 Hz), or 1.25 times a faster stream's rate
        # (headroom); --driver-max-rate-hz 50 is the old default, equal to the stream's.
        drv_rate = driver_rate_hz or max(DRIVER_DEFAULT_RATE_HZ, rate_hz * 1.25)
        procs = {
            "recorder": group.start(
                "recorder",
                "recorder",
                "--out",
                str(out_dir / "bench.mcap"),
                *endpoints["recorder"],
                *common,
            ),
        }
        viewer = None
        if view:
            view_port = free_port()
            procs["view"] = group.start(
                "view", "view", "--port", str(view_port), *endpoints["recorder"], *common
            )
            viewer = Viewer(view_port)
        if not chain:
            procs["ris-driver"] = group.start(
                "ris-driver",
                "ris-driver",
                "--device",
                str(ris_link),
                "--fallback",
                "off",
                "--max-rate-hz",
                str(drv_rate),
                *endpoints["ris-driver"],
                *common,
                *rt,
            )
        if chain:
            procs["chain"] = group.start(
                "chain",
                "chain",
                "--fc-device",
                str(fc_link),
                "--rate-hz",
                str(rate_hz),
                "--ris-device",
                str(ris_link),
                "--fallback",
                "off",
                "--max-rate-hz",
                str(drv_rate),
                "--scenario",
                "ii",
                *endpoints["predictor"],
                *common,
                *rt,
            )
        elif combined:
            procs["predict-optimize"] = group.start(
                "predict-optimize",
                "predict-optimize",
                "--scenario",
                "ii",
                *endpoints["predictor"],
                *common,
                *rt,
            )
        else:
            procs["optimizer"] = group.start(
                "optimizer", "optimizer", "--scenario", "ii", *endpoints["optimizer"], *common, *rt
            )
            procs["predictor"] = group.start(
                "predictor", "predictor", *endpoints["predictor"], *common, *rt
            )
        procs |= (
            {}
            if chain
            else {
                "mav-ingest": group.start(
                    "mav-ingest",
                    "mav-ingest",
                    "--device",
                    str(fc_link),
                    "--rate-hz",
                    str(rate_hz),
                    *endpoints["mav-ingest"],
                    *common,
                    *rt,
                ),
            }
        )
        deadline = time.monotonic() + 30
        while stamps.count("ris/applied") < 20 and time.monotonic() < deadline:
            if group.dead():
                raise SystemExit(f"died: {[p.name for p in group.dead()]}")
            time.sleep(0.1)
        # steady state from here
        n_applied0 = stamps.count("ris/applied")
        cpu0 = {n: cpu_s(p.popen.pid) for n, p in procs.items()}
        t0 = time.monotonic()
        time.sleep(seconds)
        wall = time.monotonic() - t0
        cpu = {n: (cpu_s(p.popen.pid) - cpu0[n]) / wall * 100 for n, p in procs.items()}
        rss = {n: rss_mb(p.popen.pid) for n, p in procs.items()}
        # the driver's own account of what it did not send, and why; every service's
        # count of what was published to it and never came, and of what it shed
        driver_stats, lost, shed = {}, {}, {}
        for name, st in status_replies(session, BusOptions(namespace=ns), 2.0).one.items():
            lost[name] = st.get("lost_by_key", {})
            shed[name] = st.get("dropped", 0)
            if name == "ris-driver":
                keys_ = (
                    "sent",
                    "acked",
                    "superseded",
                    "timeouts",
                    "rejected",
                    "stale",
                    "fallbacks",
                )
                driver_stats = {k: st.get(k) for k in keys_}
        viewed = viewer.stop() if viewer is not None else None
        for sub in stamps.subs:
            sub.undeclare()
        session.close()
        group.stop()
        fc_proc.terminate()
        fc_proc.wait(10)
        del router
    raw = stamps.raw
    latched = [RisLatched.decode(p) for _, p in raw["ris/latched"]]
    applied = [RisApplied.decode(p) for _, p in raw["ris/applied"]]
    state = {}
    for t, p in raw["uav/state"]:
        st = UavState.decode(p)
        state[st.seq] = (t, st.t_fc_imu_ns or 0, st.t_rx_ns)
    pose = {RisPose.decode(p).seq: t for t, p in raw["ris/pose_pred"]}
    config = {RisConfig.decode(p).seq: t for t, p in raw["ris/config"]}
    write_log = json.loads(fc_log.read_text())
    imu_written = {t_field: t_w for msg_id, t_field, t_w in write_log if msg_id in (105, 26)}
    e2e, hops = (
        [],
        {
            "serial+parse": [],
            "ingest": [],
            "predictor": [],
            "optimizer": [],
            "driver": [],
            "rx->write": [],
            "write->latch": [],
        },
    )
    seqs = []
    # The board latches exactly the patterns the driver got #OK for, in order; the
    # recording may lack the last latch's ris/applied, so they are paired by time.
    for a, lat in latch_of_each_applied(applied[n_applied0:], latched):
        if a.source != "config" or a.seq not in state:
            continue
        t_latch = lat.t_ns
        t_state, t_fc_imu, t_rx = state[a.seq]
        t_write = imu_written.get(t_fc_imu)
        if t_write is None or a.seq not in pose or a.seq not in config:
            continue
        seqs.append(a.seq)
        e2e.append((t_latch - t_write) / 1e6)
        hops["serial+parse"].append((t_rx - t_write) / 1e6)
        hops["ingest"].append((t_state - t_write) / 1e6)
        hops["predictor"].append((pose[a.seq] - t_state) / 1e6)
        hops["optimizer"].append((config[a.seq] - pose[a.seq]) / 1e6)
        hops["driver"].append((t_latch - config[a.seq]) / 1e6)
        # from the services' own clocks: state parsed -> command written -> latched
        hops["rx->write"].append((a.t_sent_ns - t_rx) / 1e6)
        hops["write->latch"].append((t_latch - a.t_sent_ns) / 1e6)
    if not seqs:  # a figure from nothing would be read as a result
        counts = {k: len(v) for k, v in raw.items()}
        raise SystemExit(
            f"no command could be matched to its state: this script received {counts}, "
            f"the board latched {len(latched)}, the flight controller wrote {len(write_log)} "
            f"frames; logs in {group.log_dir}"
        )
    produced = sorted(s for s in state if s >= min(seqs, default=0))
    gaps = sum(1 for a, b in itertools.pairwise(produced) if b != a + 1)
    reordered = sum(1 for a, b in itertools.pairwise(seqs) if b <= a)
    expected = wall * rate_hz
    return {
        "topology": topology
        + (" + predict-optimize" if combined else "")
        + (" + chain (ingest..driver in one process)" if chain else "")
        + (f", SCHED_FIFO {rt_priority}" if rt_priority else "")
        + (" + view, watched" if view else ""),
        "rate_hz": rate_hz,
        "seconds": round(wall, 1),
        "commands": len(e2e),
        "commands_expected": round(min(expected, wall * drv_rate)),
        # states inside the measured span that never reached the board (superseded)
        "states_without_command": (max(seqs) - min(seqs) + 1 - len(set(seqs))) if seqs else 0,
        "state_gaps": gaps,
        "reordered": reordered,
        "driver": driver_stats,
        # samples published to each service that never reached it, by key (zenoh's
        # DROP policy sheds silently; the publishers number what they send)
        "lost": {n: v for n, v in lost.items() if v},
        "dropped": {n: v for n, v in shed.items() if v},
        # states parsed less than a quarter period after the one before: the input came
        # in a burst (a stalled writer or reader catching up), where the driver's
        # latest-wins keeps only the newest
        "burst_states": sum(
            1
            for a, b in itertools.pairwise(produced)
            if b == a + 1 and state[b][2] - state[a][2] < 0.25e9 / rate_hz
        ),
        "driver_max_rate_hz": drv_rate,
        "e2e_ms": {
            "p50": pct(e2e, 0.5),
            "p90": pct(e2e, 0.9),
            "p99": pct(e2e, 0.99),
            "max": max(e2e, default=0),
        },
        # rx->write, state parsed to command written: where a wait for a token shows
        "rx_write_ms": {
            q: pct(hops["rx->write"], f) for q, f in (("p50", 0.5), ("p90", 0.9), ("p99", 0.99))
        },
        "hop_p50_ms": {h: statistics.median(v) if v else None for h, v in hops.items()},
        "wire_floor_ms": WIRE_FLOOR_MS,
        "cpu_percent": {n: round(v, 1) for n, v in cpu.items()},
        "cpu_percent_five": round(sum(cpu.values()), 1),
        "rss_mb": {n: round(v, 1) for n, v in rss.items()},
        "view": viewed,  # what the Foxglove client on the view took
    }


def main() -> int:
    if len(sys.argv) == 4 and sys.argv[1] == "_fc":
        return fake_fc_process(sys.argv[2], sys.argv[3])
    try:
        return _main()
    finally:
        stop_all()


def _main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("latency")
    p.add_argument("--topology", choices=("router", "client", "p2p"), default="router")
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--rate-hz", type=float, default=50.0)
    p.add_argument("--short", action="store_true")
    p.add_argument("--json", action="store_true")
    p.add_argument("--no-recorder", action="store_true", help="leave the recorder out")
    p.add_argument("--low-latency", action="store_true", help="zenoh low-latency transport")
    p.add_argument("--combined", action="store_true", help="predict-optimize in one process")
    p.add_argument(
        "--chain", action="store_true", help="liveris chain: ingest to driver in one process"
    )
    p.add_argument("--rt-priority", type=int, help="SCHED_FIFO priority of the services")
    p.add_argument(
        "--view", action="store_true", help="liveris view beside, a Foxglove client reading it"
    )
    p.add_argument(
        "--driver-max-rate-hz",
        type=float,
        help=f"the driver's rate cap (default its own, {DRIVER_DEFAULT_RATE_HZ:g} Hz; "
        "50 was the old default)",
    )
    h = sub.add_parser("headroom")
    h.add_argument("--rates", default="50,100,200,500,1000")
    h.add_argument("--seconds", type=float, default=60.0)
    h.add_argument("--topology", choices=("router", "client", "p2p"), default="router")
    h.add_argument(
        "--chain", action="store_true", help="liveris chain: ingest to driver in one process"
    )
    h.add_argument("--rt-priority", type=int, help="SCHED_FIFO priority of the services")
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
        r = run_pipeline(
            args.topology,
            seconds,
            args.rate_hz,
            out,
            recorder=not args.no_recorder,
            low_latency=args.low_latency,
            combined=args.combined,
            chain=args.chain,
            rt_priority=args.rt_priority,
            driver_rate_hz=args.driver_max_rate_hz,
            view=args.view,
        )
        print(json.dumps(r) if args.json else _latency_text(r))
        return 0
    results = []
    for rate in [float(x) for x in args.rates.split(",")]:
        r = run_pipeline(
            args.topology,
            4.0 if args.short else args.seconds,
            rate,
            out,
            chain=args.chain,
            rt_priority=args.rt_priority,
        )
        ok = (
            r["state_gaps"] == 0
            and r["reordered"] == 0
            and r["e2e_ms"]["p99"] <= 2.5
            and r["states_without_command"] == 0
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
    e, h, w = r["e2e_ms"], r["hop_p50_ms"], r["rx_write_ms"]
    hops = ", ".join(f"{k} {v:.3f}" for k, v in h.items() if v is not None)
    cpu = ", ".join(f"{k} {v}" for k, v in r["cpu_percent"].items())
    rss = ", ".join(f"{k} {v:.0f}" for k, v in r["rss_mb"].items())
    return (
        f"{r['topology']} at {r['rate_hz']:.0f} Hz for {r['seconds']} s: {r['commands']} "
        f"commands (expected {r['commands_expected']}; states without one "
        f"{r['states_without_command']}), gaps {r['state_gaps']}, "
        f"reordered {r['reordered']}, burst states {r['burst_states']}\n"
        f"  end to end ms: p50 {e['p50']:.3f}  p90 {e['p90']:.3f}  p99 {e['p99']:.3f}"
        f"  max {e['max']:.3f}   (board wire time {r['wire_floor_ms']:.2f} ms not included;"
        f" driver cap {r['driver_max_rate_hz']:g} Hz)\n"
        f"  rx->write ms: p50 {w['p50']:.3f}  p90 {w['p90']:.3f}  p99 {w['p99']:.3f}\n"
        f"  hop p50 ms: {hops}\n  driver: {r['driver']}\n"
        f"  lost on the way: {r['lost'] or 'none'}; "
        f"shed by the services: {r['dropped'] or 'none'}\n"
        f"  CPU % of one core: {cpu}; all together "
        f"{r['cpu_percent_five']}\n  RSS MB: {rss}"
        + (f"\n  view: {r['view']}" if r.get("view") else "")
    )


if __name__ == "__main__":
    sys.exit(main())
