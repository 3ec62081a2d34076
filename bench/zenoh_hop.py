"""What one bus hop costs: a two-process ping-pong over zenoh-python or raw TCP.

    python bench/zenoh_hop.py [--transport router|p2p|tcp] [--rate-hz 50] [--seconds 10]
    python bench/zenoh_hop.py --rate-hz 0        # back to back: the next ping on the pong
    python bench/zenoh_hop.py --short            # a few hundred pings, the CI smoke run

The pinger (this process) publishes a ``--size``-byte sample; the ponger (a child
process) republishes it from its subscription callback in zenoh's thread, as the
services do; the pinger stamps the echo in its own callback. Half the round trip is
the one-way hop the pipeline pays three times (mav-ingest → predictor → optimizer →
ris-driver). ``--rate-hz 0`` keeps both processes busy, which separates zenoh's own
cost from the cost of waking a sleeping process at a low rate.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import zenoh

from bench.pipeline import pct
from liveris.kernel.options import BusOptions
from liveris.kernel.procs import ProcessGroup, free_port

PING, PONG = "hop/ping", "hop/pong"


def _zenoh_options(transport: str, port: int, peer_port: int, ponger: bool) -> BusOptions:
    if transport == "router":
        return BusOptions(connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
    # p2p: the ponger listens, the pinger connects to it
    if ponger:
        return BusOptions(listen=(f"tcp/127.0.0.1:{peer_port}",), multicast_scouting=False)
    return BusOptions(connect=(f"tcp/127.0.0.1:{peer_port}",), multicast_scouting=False)


def pong(transport: str, port: int, peer_port: int, ready_path: str) -> int:
    """Child: echo every ping, from the callback, until stdin closes."""
    if transport == "tcp":
        srv = socket.create_server(("127.0.0.1", peer_port))
        Path(ready_path).write_text("ok")
        conn, _ = srv.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        while data := conn.recv(65536):
            conn.sendall(data)
        return 0
    session = zenoh.open(_zenoh_options(transport, port, peer_port, True).zenoh_config())
    pub = session.declare_publisher(
        PONG, congestion_control=zenoh.CongestionControl.BLOCK, express=True
    )
    sub = session.declare_subscriber(
        PING, zenoh.handlers.Callback(lambda s: pub.put(s.payload.to_bytes()), indirect=False)
    )
    Path(ready_path).write_text("ok")
    sys.stdin.read()
    sub.undeclare()
    session.close()
    return 0


def ping(transport: str, rate_hz: float, seconds: float, size: int, max_pings: int) -> dict:
    port, peer_port = free_port(), free_port()
    out_dir = Path(os.environ.get("TMPDIR", "/tmp")) / f"zenoh_hop{port}"
    out_dir.mkdir(parents=True, exist_ok=True)
    ready = out_dir / "ready"
    group = ProcessGroup(out_dir / "logs")
    if transport == "router":
        group.start(
            "router", "router", "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"
        )
        time.sleep(0.5)
    child = subprocess.Popen(
        [sys.executable, __file__, "_pong", transport, str(port), str(peer_port), str(ready)],
        stdin=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 20
        while not ready.exists():
            if time.monotonic() > deadline or child.poll() is not None:
                raise SystemExit("ponger did not start")
            time.sleep(0.05)
        echoed = threading.Event()
        t_back: list[int] = [0]
        payload = bytes(size)
        if transport == "tcp":
            sock = socket.create_connection(("127.0.0.1", peer_port))
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

            def send() -> None:
                sock.sendall(payload)

            def wait_echo() -> bool:
                got = 0
                while got < size:
                    got += len(sock.recv(65536))
                t_back[0] = time.perf_counter_ns()
                return True

            closer = sock.close
        else:
            session = zenoh.open(_zenoh_options(transport, port, peer_port, False).zenoh_config())

            def on_echo(_s: zenoh.Sample) -> None:
                t_back[0] = time.perf_counter_ns()
                echoed.set()

            sub = session.declare_subscriber(PONG, zenoh.handlers.Callback(on_echo, indirect=False))
            pub = session.declare_publisher(
                PING, congestion_control=zenoh.CongestionControl.BLOCK, express=True
            )

            def send() -> None:
                pub.put(payload)

            def wait_echo() -> bool:
                ok = echoed.wait(1.0)
                echoed.clear()
                return ok

            def closer() -> None:
                sub.undeclare()
                session.close()

            # wait until the route is there: pings until one comes back
            for _ in range(100):
                send()
                if wait_echo():
                    break
            else:
                raise SystemExit("no echo")
        rtt_ms: list[float] = []
        lost = 0
        period_s = 1.0 / rate_hz if rate_hz > 0 else 0.0
        t_end = time.monotonic() + seconds
        next_t = time.monotonic()
        while time.monotonic() < t_end and len(rtt_ms) + lost < max_pings:
            if period_s:
                next_t += period_s
                time.sleep(max(0.0, next_t - time.monotonic()))
            t0 = time.perf_counter_ns()
            send()
            if wait_echo():
                rtt_ms.append((t_back[0] - t0) / 1e6)
            else:
                lost += 1
        closer()
    finally:
        child.stdin.close()  # type: ignore[union-attr]
        child.wait(10)
        group.stop()
    return {
        "transport": transport,
        "rate_hz": rate_hz,
        "size_bytes": size,
        "pings": len(rtt_ms),
        "lost": lost,
        "rtt_ms": {
            "p50": pct(rtt_ms, 0.5),
            "p99": pct(rtt_ms, 0.99),
            "max": max(rtt_ms, default=0),
        },
        "one_way_p50_ms": statistics.median(rtt_ms) / 2 if rtt_ms else None,
        "env": {k: v for k, v in os.environ.items() if k.startswith("ZENOH")},
    }


def main() -> int:
    if len(sys.argv) == 6 and sys.argv[1] == "_pong":
        return pong(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5])
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--transport", choices=("router", "p2p", "tcp"), default="router")
    parser.add_argument("--rate-hz", type=float, default=50.0, help="0: back to back")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--size", type=int, default=400, help="payload bytes (a uav/state is ~400)")
    parser.add_argument("--short", action="store_true", help="200 pings, for CI")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    r = ping(args.transport, args.rate_hz, args.seconds, args.size, 200 if args.short else 10**9)
    if args.json:
        print(json.dumps(r, indent=1))
    else:
        q = r["rtt_ms"]
        print(
            f"{r['transport']:6s} at {r['rate_hz']:g} Hz, {r['size_bytes']} B: {r['pings']} pings, "
            f"{r['lost']} lost; round trip p50 {q['p50']:.3f} ms, p99 {q['p99']:.3f}, "
            f"max {q['max']:.3f}; one way p50 {r['one_way_p50_ms']:.3f} ms"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
