"""One service under a flood: its throughput and CPU per message.

    python bench/flood.py [predictor|optimizer] [--messages 20000] [--lossless] [--short]

This script floods the service's input key through a router with pre-encoded
messages (BLOCK, batched) and counts its outputs; CPU is the service process's own
(all its threads) over the flood. It isolates what a replay pays per message in one
service, without the other services on the same two cores. Without ``--lossless``
the service runs its latency handlers (latest-wins inbox, express publisher), and
outputs may be shed.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import zenoh

from liveris.kernel.options import BusOptions
from liveris.kernel.procs import ProcessGroup, cpu_s, free_port
from schemas import RisPose, UavState

G = 9.80665


def inputs(service: str, n: int) -> tuple[str, str, list[bytes]]:
    if service == "optimizer":
        return (
            "ris/pose_pred",
            "ris/config",
            [
                RisPose(
                    seq=k,
                    t_target_ns=10**18 + k * 20_000_000,
                    t_pred_ns=13_000_000,
                    position_nwu_m=(1.2, -0.01 * (k % 7), 2.0),
                    attitude_nwu_rad=(0.01, 0.02, 0.03),
                    position_ned_m=(1.2, 0.01 * (k % 7), -2.0),
                    attitude_ned_rad=(0.01, -0.02, -0.03),
                    method="forward",
                ).encode()
                for k in range(n)
            ],
        )
    return (
        "uav/state",
        "ris/pose_pred",
        [
            UavState(
                seq=k,
                t_rx_ns=k * 20_000_000,
                position_ned_m=(1.2, 0.0, -2.265),
                velocity_ned_m_s=(0.03, 0.0, 0.0),
                attitude_ned_rad=(0.01, -0.01, 0.02),
                accel_body_m_s2=(0.1, 0.0, -G),
                gyro_body_rad_s=(0.001, 0.0, 0.0),
            ).encode()
            for k in range(n)
        ],
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "service", nargs="?", choices=("predictor", "optimizer"), default="optimizer"
    )
    parser.add_argument("--messages", type=int, default=20000)
    parser.add_argument("--lossless", action="store_true", help="the service's --lossless")
    parser.add_argument("--short", action="store_true", help="1000 messages, for CI")
    args = parser.parse_args()
    n = 1000 if args.short else args.messages
    in_key, out_key, payloads = inputs(args.service, n)
    port = free_port()
    ns = f"flood{port}"
    endpoint = f"tcp/127.0.0.1:{port}"
    common = ["--connect", endpoint, "--namespace", ns, "--no-multicast-scouting"]
    extra = (["--lossless"] if args.lossless else []) + (
        ["--scenario", "ii"] if args.service == "optimizer" else []
    )
    got = 0
    last = [0.0]
    done = threading.Event()
    with ProcessGroup(Path(tempfile.mkdtemp(prefix="liveris-flood-"))) as group:
        group.start("router", "router", "--listen", endpoint, "--no-multicast-scouting")
        session = zenoh.open(
            BusOptions(connect=(endpoint,), multicast_scouting=False).zenoh_config()
        )

        def on_output(_s: zenoh.Sample) -> None:
            nonlocal got
            got += 1
            last[0] = time.monotonic()
            if got == n:
                done.set()

        session.declare_subscriber(
            f"{ns}/{out_key}", zenoh.handlers.Callback(on_output, indirect=True)
        )
        proc = group.start(args.service, args.service, *common, *extra)
        pub = session.declare_publisher(
            f"{ns}/{in_key}", congestion_control=zenoh.CongestionControl.BLOCK, express=False
        )
        # Until the service answers a put, and its start-up CPU is behind us.
        deadline = time.monotonic() + 30
        while got == 0:
            if time.monotonic() > deadline or group.dead():
                raise SystemExit(f"no output from {args.service}; logs in {group.log_dir}")
            pub.put(payloads[0])
            time.sleep(0.05)
        time.sleep(0.5)
        got = 0
        cpu0, t0 = cpu_s(proc.popen.pid), time.monotonic()
        for payload in payloads:
            pub.put(payload)
        # every output, or none for 2 s (a lossy service may shed some)
        while not done.wait(0.2) and time.monotonic() - max(last[0], t0) < 2.0:
            pass
        cpu1 = cpu_s(proc.popen.pid)
        session.close()
    wall_s = max(last[0], t0) - t0
    print(
        json.dumps(
            {
                "service": args.service,
                "lossless": args.lossless,
                "messages": n,
                "outputs": got,
                "rate_per_s": round(got / wall_s) if wall_s > 0 else None,
                "cpu_us_per_message": round((cpu1 - cpu0) / n * 1e6, 1),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
