"""What forwarding to ground stations (mav-ingest --out) costs the critical path.

    python bench/forwarding.py [--seconds 20] [--rounds 3] [--rate-hz 50] [--short] [--json]

mav-ingest runs as its own process (``liveris mav-ingest``) on the pty of a fake
flight controller (another process, which logs when it wrote each IMU frame), joined
to a ``liveris router``; this script's subscriber stamps every uav/state as it
arrives. Ingest latency is from the last byte of the IMU frame that completes a state,
written into the pty, to that state at the subscriber: the ``ingest`` hop of
``bench/pipeline.py``. It is measured with 0, 1 and 3 live ground stations (a third
process that reads their UDP sockets and stamps each IMU frame it gets: the forwarding
latency) and with 3 dead ones (nobody on the ports). The configurations take turns,
``--rounds`` times, so that a slow spell of a shared machine falls on all of them.

On a busy machine those medians move by more than forwarding could cost, so the time
the loop spends forwarding one read (a 50 Hz cycle's three frames to 1 and 3 live
stations on loopback, in this process) is measured as well: the longest any later
frame can wait for it, since forwarding comes after the read's states are published.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import select
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import zenoh

from bench.pipeline import fake_fc_process, pct
from liveris.kernel.options import BusOptions
from liveris.kernel.procs import ProcessGroup, cpu_s, free_port, open_session
from schemas import UavState

CONFIGS = {"0 outputs": (0, True), "1 output": (1, True), "3 outputs": (3, True)}
CONFIGS["3 dead outputs"] = (3, False)
WARM_UP_S = 2.0  # from the first state: rates asked, clock mapped


def udp_ports(n: int) -> list[int]:
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def gcs_process(log_path: str, ports: list[int]) -> int:
    """Helper process: ground stations on ``ports``; each IMU frame's arrival on the
    first, the datagram count of each, in a JSON file on SIGTERM."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    socks = []
    for port in ports:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", port))
        socks.append(s)
    first, counts = socks[0], dict.fromkeys(ports, 0)
    parser = mavlink.MAVLink(None)
    arrivals: list[tuple[int, int]] = []  # (IMU time field in ns, local ns)
    while not stop.is_set():
        for s in select.select(socks, [], [], 0.1)[0]:
            data = s.recv(65535)
            t = time.time_ns()
            counts[s.getsockname()[1]] += 1
            if s is first and len(data) > 9 and data[7] == 105:  # HIGHRES_IMU, v2
                m = parser.decode(bytearray(data))
                arrivals.append((m.time_usec * 1000, t))
    Path(log_path).write_text(json.dumps({"arrivals": arrivals, "counts": list(counts.values())}))
    return 0


def run_one(label: str, n_out: int, live: bool, seconds: float, out_dir: Path) -> dict:
    port = free_port()
    ns = f"fwd{port}"
    fc_link, fc_log, gcs_log = (out_dir / f"{ns}{s}" for s in (".tty", "-fc.json", "-gcs.json"))
    ports = udp_ports(n_out)
    group = ProcessGroup(out_dir / "logs")
    procs = [subprocess.Popen([sys.executable, __file__, "_fc", str(fc_link), str(fc_log)])]
    if n_out and live:
        procs.append(
            subprocess.Popen([sys.executable, __file__, "_gcs", str(gcs_log), *map(str, ports)])
        )
    got: list[tuple[int, bytes]] = []
    try:
        bus = ["--namespace", ns, "--no-multicast-scouting"]
        group.start("router", "router", "--listen", f"tcp/127.0.0.1:{port}", *bus[2:])
        mine = BusOptions(
            connect=(f"tcp/127.0.0.1:{port}",), mode="client", multicast_scouting=False
        )
        session = open_session(mine)
        sub = session.declare_subscriber(
            f"{ns}/uav/state",
            zenoh.handlers.Callback(
                lambda s: got.append((time.time_ns(), s.payload.to_bytes())), indirect=False
            ),
        )
        deadline = time.monotonic() + 10
        while not fc_link.exists():  # the fake's pty link: polled, it has no other sign
            if time.monotonic() > deadline:
                raise RuntimeError("the fake flight controller did not start")
            time.sleep(0.05)
        outs = [a for p in ports for a in ("--out", f"udpout:127.0.0.1:{p}")]
        ingest = group.start(
            "mav-ingest",
            "mav-ingest",
            "--device",
            str(fc_link),
            "--connect",
            f"tcp/127.0.0.1:{port}",
            "--mode",
            "client",
            *bus,
            *outs,
        )
        deadline = time.monotonic() + 30
        while not got:
            if time.monotonic() > deadline or group.dead():
                raise RuntimeError(f"no uav/state: {ingest.log_tail()}")
            time.sleep(0.05)
        time.sleep(WARM_UP_S)
        n0, cpu0, t0 = len(got), cpu_s(ingest.popen.pid), time.monotonic()
        time.sleep(seconds)
        n1, cpu1, t1 = len(got), cpu_s(ingest.popen.pid), time.monotonic()
        sub.undeclare()
        session.close()
    finally:
        group.stop()
        for p in procs:
            p.terminate()
            p.wait(10)
    write_log = json.loads(fc_log.read_text())
    imu_written = {t_fc: t_w for msg_id, t_fc, t_w in write_log if msg_id in (105, 26)}
    ingest_ms, parse_ms = [], []
    for t_arrival, payload in got[n0:n1]:
        st = UavState.decode(payload)
        t_write = imu_written.get(st.t_fc_imu_ns or -1)
        if t_write is not None:
            ingest_ms.append((t_arrival - t_write) / 1e6)
            parse_ms.append((st.t_rx_ns - t_write) / 1e6)
    forward_ms: list[float] = []
    counts: list[int] = []
    if n_out and live:
        doc = json.loads(gcs_log.read_text())
        counts = doc["counts"]
        forward_ms = [
            (t - imu_written[t_fc]) / 1e6 for t_fc, t in doc["arrivals"] if t_fc in imu_written
        ]
    return {
        "config": label,
        "outputs": n_out,
        "live": live,
        "states": n1 - n0,
        "seconds": t1 - t0,
        "ingest_ms": ingest_ms,
        "rx_ms": parse_ms,
        "forward_ms": forward_ms,
        "datagrams": counts,
        "cpu_pct": 100 * (cpu1 - cpu0) / (t1 - t0),
    }


def send_cost_us(n_out: int, calls: int = 20000) -> float:
    """Median µs of GroundLink.send for one read (three frames) to n_out stations."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from services.mav_ingest.core import parse_output
    from services.mav_ingest.outputs import GroundLink

    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    read = [
        mav.local_position_ned_encode(1, 1, 2, 3, 0, 0, 0).pack(mav),
        mav.attitude_encode(1, 0.1, 0.2, 0.3, 0, 0, 0).pack(mav),
        mav.highres_imu_encode(1, *[0.0] * 13, 0x3F).pack(mav),
    ]
    segments = [(f, True) for f in read]
    sinks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n_out)]
    for s in sinks:
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
    links = [GroundLink(parse_output(f"udpout:127.0.0.1:{s.getsockname()[1]}")) for s in sinks]
    times = []
    for _ in range(calls):
        t0 = time.perf_counter_ns()
        for link in links:  # as the service's loop does it
            link.send(chunk for chunk, _ in segments)
        times.append(time.perf_counter_ns() - t0)
        for s in sinks:  # drained, or the sinks' buffers fill and the kernel drops
            while True:
                try:
                    s.recv(65535)
                except BlockingIOError:
                    break
    for x in (*sinks, *links):
        x.close()
    return statistics.median(times) / 1000


def summary(runs: list[dict]) -> dict:
    out = {}
    for label in CONFIGS:
        mine = [r for r in runs if r["config"] == label]
        ingest = [x for r in mine for x in r["ingest_ms"]]
        rx = [x for r in mine for x in r["rx_ms"]]
        fwd = [x for r in mine for x in r["forward_ms"]]
        out[label] = {
            "samples": len(ingest),
            "ingest_p50_ms": statistics.median(ingest) if ingest else None,
            "ingest_p90_ms": pct(ingest, 0.9),
            "ingest_p99_ms": pct(ingest, 0.99),
            "rx_p50_ms": statistics.median(rx) if rx else None,
            "forward_p50_ms": statistics.median(fwd) if fwd else None,
            "forward_p99_ms": pct(fwd, 0.99) if fwd else None,
            "cpu_pct": statistics.median(r["cpu_pct"] for r in mine),
            "states_per_s": statistics.median(r["states"] / r["seconds"] for r in mine),
        }
    return out


def main() -> int:
    if len(sys.argv) == 4 and sys.argv[1] == "_fc":
        return fake_fc_process(sys.argv[2], sys.argv[3])
    if len(sys.argv) >= 3 and sys.argv[1] == "_gcs":
        return gcs_process(sys.argv[2], [int(p) for p in sys.argv[3:]])
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="measured per run")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--short", action="store_true", help="one round of 3 s (smoke run)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    seconds, rounds = (3.0, 1) if args.short else (args.seconds, args.rounds)
    print(
        f"# {platform.node()} {platform.machine()}, {os.cpu_count()} cores, "
        f"python {platform.python_version()}, {time.strftime('%Y-%m-%d %H:%M')}",
        file=sys.stderr,
    )
    out_dir = Path(tempfile.mkdtemp(prefix="liveris-fwd-", dir=os.environ.get("BENCH_OUT")))
    runs = []
    for k in range(rounds):
        for label, (n_out, live) in CONFIGS.items():
            r = run_one(label, n_out, live, seconds, out_dir)
            p50 = statistics.median(r["ingest_ms"]) if r["ingest_ms"] else float("nan")
            print(f"round {k + 1} {label}: ingest p50 {p50:.3f} ms", file=sys.stderr)
            runs.append(r)
    s = summary(runs)
    calls = 2000 if args.short else 20000
    cost = {n: send_cost_us(n, calls) for n in (1, 3)}
    if args.json:
        doc = {"seconds": seconds, "rounds": rounds, "summary": s, "send_us_per_read": cost}
        print(json.dumps(doc))
        return 0
    print(f"{seconds:g} s x {rounds} rounds per configuration, medians (p99)")
    for label, v in s.items():
        fwd = (
            f", to the ground station {v['forward_p50_ms']:.3f} ({v['forward_p99_ms']:.3f}) ms"
            if v["forward_p50_ms"] is not None
            else ""
        )
        print(
            f"{label:>15}: ingest {v['ingest_p50_ms']:.3f} ({v['ingest_p99_ms']:.3f}) ms, "
            f"read {v['rx_p50_ms']:.3f} ms{fwd}; mav-ingest CPU {v['cpu_pct']:.1f} %, "
            f"{v['samples']} samples"
        )
    print(
        f"forwarding one read (3 frames): {cost[1]:.1f} µs to 1 station, "
        f"{cost[3]:.1f} µs to 3 (median of {calls})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
