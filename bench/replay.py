"""Replay throughput: a 10-minute 50 Hz recording through predictor and
optimizer with ``liveris replay --speed max``; target >= 100 times real time.

    python bench/replay.py [--minutes 10] [--short]

The recording is a synthetic hover (uav/state only). Timing runs from starting the
replay (process start and file read included) to the last ris/config at this script's
subscriber. The predictor takes every state (lossless inbox); without ``--lossless``
ris/pose_pred and ris/config are latest-wins streams that zenoh may shed under a
flood, with it every state must come out as a config: the counts are reported.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import zenoh

from liveris.kernel.mcap_io import FlightWriter
from liveris.kernel.options import BusOptions
from liveris.kernel.procs import ProcessGroup, cpu_s, free_port
from liveris.kernel.service import status_replies
from schemas import RisConfig, UavState

G = 9.80665


def synthetic_flight(path: Path, minutes: float) -> int:
    n = int(minutes * 60 * 50)
    with open(path, "wb") as f:
        w = FlightWriter(f)
        for k in range(n):
            t = k * 20_000_000
            s = math.sin(k * 0.02)
            w.add(
                "uav/state",
                UavState(
                    seq=k,
                    t_rx_ns=t,
                    position_ned_m=(1.2 + 0.03 * s, 0.02 * s, -2.265),
                    velocity_ned_m_s=(0.03 * math.cos(k * 0.02), 0.0, 0.0),
                    attitude_ned_rad=(0.01 * s, -0.01 * s, 0.02),
                    accel_body_m_s2=(0.1, 0.0, -G),
                    gyro_body_rad_s=(0.001, 0.0, 0.0),
                ).encode(),
                t,
            )
        w.finish()
    return n


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--short", action="store_true", help="one minute of flight")
    parser.add_argument(
        "--lossless", action="store_true", help="predictor and optimizer never shed outputs (BLOCK)"
    )
    parser.add_argument(
        "--combined",
        action="store_true",
        help="predictor and optimizer as one process (liveris predict-optimize)",
    )
    args = parser.parse_args()
    minutes = 1.0 if args.short else args.minutes
    tmp = Path(tempfile.mkdtemp(prefix="liveris-replay-"))
    n = synthetic_flight(tmp / "flight.mcap", minutes)
    port = free_port()
    ns = f"replay{port}"
    common = ["--connect", f"tcp/127.0.0.1:{port}", "--namespace", ns, "--no-multicast-scouting"]
    # Only the chain's output is subscribed here (ris/config; its seq is the state's):
    # a subscriber to every stream would take a good share of the two cores itself.
    # Pose counts come from the services' own counters.
    configs: list[tuple[int, bytes]] = []
    done = threading.Event()
    with ProcessGroup(tmp / "logs") as group:
        group.start(
            "router", "router", "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"
        )
        time.sleep(0.5)
        me = zenoh.open(
            BusOptions(connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False).zenoh_config()
        )

        def on_config(s: zenoh.Sample) -> None:
            configs.append((time.monotonic_ns(), s.payload.to_bytes()))
            if len(configs) == n:
                done.set()

        # In zenoh-python's Python thread: cheaper per sample than zenoh's own thread
        # (see Service.handle_inline), and this script shares the two cores.
        me.declare_subscriber(f"{ns}/ris/config", zenoh.handlers.Callback(on_config, indirect=True))
        extra = ["--lossless"] if args.lossless else []
        if args.combined:
            group.start("predict-optimize", "predict-optimize", "--scenario", "ii", *extra, *common)
        else:
            group.start("predictor", "predictor", *extra, *common)
            group.start("optimizer", "optimizer", "--scenario", "ii", *extra, *common)
        time.sleep(2.0)  # both subscribed before the replay's first sample
        t0 = time.monotonic_ns()
        group.start(
            "replay",
            "replay",
            str(tmp / "flight.mcap"),
            "--speed",
            "max",
            "--topics",
            "uav/state",
            "--wait-subscribers",
            "10",
            *common,
        )
        # every config, or none for 2 s (without --lossless the pose and config streams
        # may shed samples under a flood, which is reported, not waited for)
        give_up = time.monotonic_ns() + 60e9
        while not done.wait(0.5):
            if configs and time.monotonic_ns() - configs[-1][0] > 2e9:
                break
            if not configs and time.monotonic_ns() > give_up:
                raise SystemExit(f"no config in 60 s; logs in {tmp / 'logs'}")
        t1 = configs[-1][0] if configs else time.monotonic_ns()
        cpu = {p.name: round(cpu_s(p.popen.pid), 2) for p in group.procs if p.popen.poll() is None}
        cpu["this script"] = round(time.process_time(), 2)
        # the services' own counters: where anything missing went
        counters = {
            name: {k: st.get(k) for k in ("messages_in", "messages_out", "dropped")}
            for name, st in status_replies(me, BusOptions(namespace=ns), 2.0).one.items()
        }
        me.close()
    wall_s = (t1 - t0) / 1e9  # includes the replay process's start and file read
    first_s = (configs[0][0] - t0) / 1e9 if configs else float("nan")
    stream_s = (t1 - configs[0][0]) / 1e9 if len(configs) > 1 else float("nan")
    # Which states have no config: a tail says "lost at the end", spread says "shed".
    seqs = {RisConfig.decode(b).seq for _, b in configs}
    missing = sorted(set(range(n)) - seqs)
    out = {
        "flight_s": minutes * 60,
        "states": n,
        "layout": "predict-optimize" if args.combined else "predictor + optimizer",
        "poses": counters.get("predictor", {}).get("messages_out"),
        "configs": len(configs),
        "missing": len(missing),
        "missing_first_seq": missing[0] if missing else None,
        "missing_in_last_10_percent": sum(1 for k in missing if k >= 0.9 * n),
        "wall_s": round(wall_s, 2),
        "startup_s": round(first_s, 2),
        "stream_s": round(stream_s, 2),
        "speedup_wall": round(minutes * 60 / wall_s, 1),
        "speedup_stream": round(minutes * 60 / stream_s, 1),
        "services": counters,
        "cpu_s": cpu,
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
