"""The view's memory under slow Foxglove clients: its peak RSS, and its RSS after they leave.

    python bench/view_memory.py [--clients 400] [--seconds 20] [--big-hz 40]
    python bench/view_memory.py -- --max-clients 401 --max-clients-per-address 401 \
        --max-client-backlog-mib 2   # view flags (all the clients are loopback: one address)
    PYTHONPATH=/path/to/other/checkout python bench/view_memory.py   # another view's code

``liveris view`` runs as a process at a router; this script publishes a flight's stream
(uav/state, ris/pose_pred, ris/applied at --rate-hz, mcs/pose at twice that) and, on a
key of its own, 1 MB JSON objects at --big-hz. Then it opens --clients slow Foxglove
clients, each subscribed to every channel but the big one and reading --read-kib-s
KiB a second, and one client that subscribes to the big channel too and never reads.
The view's RSS is sampled every 0.1 s (and its VmHWM read) while they are on, and
again after every client has closed and the view has had --settle-s to let go. A view
past --max-rss-mb is killed, and the figure says so: the machine is shared. The view
runs ``python -P -m liveris``, so PYTHONPATH chooses whose view it is (BENCHMARKS.md's
"before" is the view without its gate).
"""

from __future__ import annotations

import argparse
import json
import selectors
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import zenoh

from liveris.kernel.options import BusOptions
from liveris.kernel.procs import ProcessGroup, free_port, rss_mb
from liveris.kernel.service import query_status
from schemas import McsPose, RisApplied, RisPose, UavState, bits_to_hex
from tests.support.foxglove_ws import FoxgloveClient

BIG_KEY = "bench/big"
BIG_BYTES = 1 << 20
TICK_S = 0.1
STATUS = ("errors", "too_large", "sdk_log_suppressed")  # and every client* field


def hwm_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def publish(session: zenoh.Session, ns: str, rate_hz: float, big_hz: float, stop: threading.Event):
    """A flight's stream and the big key, paced on the monotonic clock."""
    big = json.dumps({"blob": "x" * (BIG_BYTES - 20)}).encode()
    pubs = {k: session.declare_publisher(f"{ns}/{k}") for k in ("uav/state", "ris/pose_pred")}
    applied = session.declare_publisher(f"{ns}/ris/applied")
    mcs = session.declare_publisher(f"{ns}/mcs/pose")
    big_pub = session.declare_publisher(f"{ns}/{BIG_KEY}")
    t0, k, next_big = time.monotonic(), 0, time.monotonic()
    while not stop.is_set():
        t_ns = time.time_ns()
        pubs["uav/state"].put(
            UavState(
                seq=k,
                t_rx_ns=t_ns,
                position_ned_m=(1.2, 0.0, -2.0),
                velocity_ned_m_s=(0.0, 0.0, 0.0),
                attitude_ned_rad=(0.0, 0.0, 0.01 * (k % 100)),
                accel_body_m_s2=(0.0, 0.0, -9.8),
                gyro_body_rad_s=(0.0, 0.0, 0.0),
            ).encode()
        )
        pubs["ris/pose_pred"].put(
            RisPose(
                seq=k,
                t_target_ns=t_ns + 13_000_000,
                position_nwu_m=(1.2, 0.0, 2.0),
                attitude_nwu_rad=(0.0, 0.0, 0.0),
                position_ned_m=(1.2, 0.0, -2.0),
                attitude_ned_rad=(0.0, 0.0, 0.0),
                method="forward",
            ).encode()
        )
        bits = "".join("1" if (i + k) % 3 == 0 else "0" for i in range(120))
        applied.put(
            RisApplied(
                seq=k,
                hex=bits_to_hex(bits),
                t_sent_ns=t_ns,
                t_applied_ns=t_ns,
                rtt_ns=0,
                source="config",
            ).encode()
        )
        for j in range(2):
            mcs.put(
                McsPose(
                    t_ns=t_ns + j, position_nwu_m=(1.2, 0.0, 2.0), attitude_nwu_rad=(0.0, 0.0, 0.0)
                ).encode()
            )
        now = time.monotonic()
        if big_hz > 0 and now >= next_big:
            big_pub.put(big)
            next_big += 1.0 / big_hz
        k += 1
        stop.wait(max(0.0, t0 + k / rate_hz - time.monotonic()))


def connect(port: int, deadline: float) -> FoxgloveClient | None:
    """A client once its handshake and the advertisement are in; None if refused."""
    try:
        client = FoxgloveClient("127.0.0.1", port)
    except (ConnectionError, OSError):
        return None
    try:
        while not client.channels:
            client.receive(deadline)
        # the big key's channel comes with the first big object: wait for it as well
        while BIG_KEY not in {c["topic"] for c in client.channels.values()}:
            client.receive(deadline)
    except (ConnectionError, OSError, TimeoutError):
        client.close()
        return None
    return client


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=400)
    parser.add_argument("--seconds", type=float, default=20.0, help="with the clients on")
    parser.add_argument("--rate-hz", type=float, default=50.0)
    parser.add_argument("--big-hz", type=float, default=40.0, help="1 MB objects a second")
    parser.add_argument("--read-kib-s", type=float, default=8.0, help="each slow client's")
    parser.add_argument("--settle-s", type=float, default=5.0)
    parser.add_argument("--max-rss-mb", type=float, default=6000.0)
    parser.add_argument("view_flags", nargs="*", help="after --: more flags of liveris view")
    args = parser.parse_args()

    port, view_port = free_port(), free_port()
    ns = f"viewmem{port}"
    endpoint = f"tcp/127.0.0.1:{port}"
    common = ["--connect", endpoint, "--namespace", ns, "--no-multicast-scouting"]
    stop = threading.Event()
    out: dict = {"clients": args.clients, "view_flags": args.view_flags}
    with ProcessGroup(Path(tempfile.mkdtemp(prefix="liveris-viewmem-"))) as group:
        group.start("router", "router", "--listen", endpoint, "--no-multicast-scouting")
        view = group.start("view", "view", "--port", str(view_port), *common, *args.view_flags)
        pid = view.popen.pid
        session = zenoh.open(
            BusOptions(connect=(endpoint,), multicast_scouting=False).zenoh_config()
        )
        publisher = threading.Thread(
            target=publish, args=(session, ns, args.rate_hz, args.big_hz, stop), daemon=True
        )
        deadline = time.monotonic() + 30
        while True:  # the view's server comes up after its process starts
            try:
                socket.create_connection(("127.0.0.1", view_port), timeout=1).close()
                break
            except OSError:
                if time.monotonic() > deadline or group.dead():
                    raise SystemExit(
                        f"no view on port {view_port}; logs in {group.log_dir}"
                    ) from None
                time.sleep(0.1)
        publisher.start()
        time.sleep(2.0)  # the stream under way, the big channel advertised
        out["rss_before_clients_mb"] = round(rss_mb(pid), 1)

        peak = [0.0]
        killed = [False]

        def sample() -> None:
            while not stop.is_set():
                try:
                    r = rss_mb(pid)
                except OSError:
                    return
                peak[0] = max(peak[0], r)
                if r > args.max_rss_mb and not killed[0]:
                    killed[0] = True
                    view.popen.kill()
                stop.wait(TICK_S)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        t_open = time.monotonic()
        # the one that never reads first: with the view's cap, it is one of those let in
        deaf = connect(view_port, time.monotonic() + 10)
        if deaf is not None:
            deaf.subscribe([ch["topic"] for ch in deaf.channels.values()])
            deaf.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16384)
        clients, refused = [], 0
        for _ in range(args.clients):
            c = connect(view_port, time.monotonic() + 10)
            if c is None:
                refused += 1
                continue
            topics = [ch["topic"] for ch in c.channels.values() if ch["topic"] != BIG_KEY]
            c.subscribe(topics)
            c.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16384)
            c.sock.setblocking(False)
            clients.append(c)
        out["open_s"] = round(time.monotonic() - t_open, 1)
        out["clients_connected"] = len(clients) + (deaf is not None)
        out["clients_refused"] = refused + (deaf is None)

        sel = selectors.DefaultSelector()
        for c in clients:
            sel.register(c.sock, selectors.EVENT_READ, c)
        per_tick = max(1, int(args.read_kib_s * 1024 * TICK_S))
        end = time.monotonic() + args.seconds
        while time.monotonic() < end and not killed[0]:
            for key, _ in sel.select(TICK_S):
                try:
                    data = key.fileobj.recv(per_tick)  # type: ignore[union-attr]
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:
                    data = b""
                if not data:  # closed by the view (its status counts them)
                    sel.unregister(key.fileobj)
            time.sleep(TICK_S)
        out["peak_rss_mb"] = round(peak[0], 1)
        if not killed[0]:
            out["vm_hwm_mb"] = round(hwm_mb(pid), 1)
            out["status"] = next(
                (
                    {k: v for k, v in st.items() if k.startswith("client") or k in STATUS}
                    for st in query_status(session, f"{ns}/liveris/status/view")
                ),
                None,
            )
        else:
            out["killed_past_mb"] = args.max_rss_mb
        sel.close()
        for c in clients:
            c.close()
        if deaf is not None:
            deaf.close()
        if not killed[0]:
            time.sleep(args.settle_s)
            out["rss_after_clients_left_mb"] = round(rss_mb(pid), 1)
        stop.set()
        publisher.join(timeout=5)
        session.close()
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
