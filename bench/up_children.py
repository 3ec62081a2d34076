"""What becomes of ``liveris up``'s services: one that floods its output, and all of
them when ``up`` itself is SIGKILLed.

    python bench/up_children.py flood [--rate-mb-s 10] [--seconds 5]
    python bench/up_children.py kill [--runs 3]

``flood``: a child of a ProcessGroup as ``up`` makes it (its output through a pipe
that a thread of this process reads into its log, liveris.kernel.procs.Output) writes
64 KiB chunks at ``--rate-mb-s`` for ``--seconds``, then flat out for a second; with
its log on a disk with room, then (root) on a filled tmpfs. For each: the rate the
child kept, its longest write (a write blocks while the pipe is full), what the log
got and what was dropped, and the CPU this process spent reading.

``kill``: ``liveris up`` on a router, the recorder, the predictor and the optimizer;
once all run, SIGKILL ``up``: ms until each service has exited (the kernel sends each
SIGTERM, liveris.kernel.procs.die_with_owner), and whether the recording is finished.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import yaml

from liveris.kernel.procs import ProcessGroup, children, free_port
from tests.support import fill, small_tmpfs
from tests.support.up import up_argv

MCAP_MAGIC = b"\x89MCAP0\r\n"
CHUNK = 1 << 16

# The child: at ``rate`` (0: as fast as it can) for ``seconds``; its figures into
# argv[1] (its stdout is the flood).
FLOOD = """
import json, sys, time
out, rate, seconds = sys.argv[1], float(sys.argv[2]) * 1e6, float(sys.argv[3])
chunk, write = b"x" * 65535 + b"\\n", sys.stdout.buffer.write
t0 = time.monotonic(); sent = 0; longest = 0.0
while (now := time.monotonic()) - t0 < seconds:
    if rate and sent > (now - t0) * rate:
        time.sleep(0.001)
        continue
    t = time.monotonic(); write(chunk); longest = max(longest, time.monotonic() - t)
    sent += len(chunk)
figures = {"mb_s": sent / (time.monotonic() - t0) / 1e6, "bytes": sent, "longest_ms": longest * 1e3}
open(out, "w").write(json.dumps(figures))
"""


def flood(log_dir: Path, figures: Path, rate_mb_s: float, seconds: float) -> str:
    cpu0 = time.process_time()
    argv = [sys.executable, "-c", FLOOD, str(figures), str(rate_mb_s), str(seconds)]
    with ProcessGroup(log_dir, capture=True) as group:
        proc = group._spawn("flood", argv, "wb")  # a script, not a liveris verb
        group.procs.append(proc)
        code = proc.popen.wait(10 * seconds + 30)
    cpu_s = time.process_time() - cpu0
    got = json.loads(figures.read_text())
    assert proc.output is not None and code == 0
    log_mb = (log_dir / "flood.log").stat().st_size / 1e6
    lost_mb = proc.output.lost_bytes / 1e6
    why = f" ({proc.output.log_error})" if proc.output.log_error else ""
    return (
        f"{got['mb_s']:.1f} MB/s kept, longest write {got['longest_ms']:.1f} ms; "
        f"{got['bytes'] / 1e6:.0f} MB: {log_mb:.1f} in the log, {lost_mb:.1f} dropped{why}; "
        f"reading: {cpu_s / seconds * 100:.0f} % of a core"
    )


def kill(runs: int) -> None:
    with tempfile.TemporaryDirectory(prefix="up-kill-") as d:
        tmp = Path(d)
        port, ns = free_port(), f"uk{os.getpid()}"
        bus = ["--connect", f"tcp/127.0.0.1:{port}", "--namespace", ns, "--no-multicast-scouting"]
        router = {
            "mode": "router",
            "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
            "scouting": {"multicast": {"enabled": False}},
        }
        (tmp / "router.json5").write_text(json.dumps(router))
        services = {
            "router": {
                "image": "eclipse/zenoh:1.10.2",
                "command": ["--config", "/etc/zenoh/router.json5"],
                "volumes": [f"{tmp}:/etc/zenoh:ro"],
            },
            "recorder": {"command": ["liveris", "recorder", "--out", f"{tmp}/runs/", *bus]},
            "predictor": {"command": ["liveris", "predictor", *bus]},
            "optimizer": {"command": ["liveris", "optimizer", "--scenario", "ii", *bus]},
        }
        compose = tmp / "compose.yaml"
        compose.write_text(yaml.safe_dump({"services": services}))
        for run in range(runs):
            up = subprocess.Popen(
                up_argv(compose, tmp / "logs"),
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            deadline = time.monotonic() + 30
            while len(children(up.pid)) < len(services) and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(3)  # every service on the bus, the recorder writing
            pids = children(up.pid)
            t0 = time.monotonic()
            up.kill()
            up.wait()
            gone: dict[str, float] = {}
            while len(gone) < len(pids) and time.monotonic() - t0 < 20:
                for name, pid in pids.items():
                    if name not in gone and not _alive(pid):
                        gone[name] = (time.monotonic() - t0) * 1e3
                time.sleep(0.002)
            left = {n: p for n, p in pids.items() if n not in gone}
            for pid in left.values():
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
            flight = sorted((tmp / "runs").iterdir())[-1].read_bytes()
            times = ", ".join(f"{n} {t:.0f}" for n, t in sorted(gone.items(), key=lambda i: i[1]))
            print(
                f"run {run}: gone after (ms) {times}; still running after 20 s: "
                f"{sorted(left) or 'none'}; recording finished: {flight.endswith(MCAP_MAGIC)}"
            )


def _alive(pid: int) -> bool:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return False
    return fields[0] != "Z"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", choices=("flood", "kill"))
    parser.add_argument("--rate-mb-s", type=float, default=10.0)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()
    if args.scenario == "kill":
        kill(args.runs)
        return 0
    with tempfile.TemporaryDirectory(prefix="up-flood-") as d:
        figures = Path(d) / "figures.json"  # the child's, on a disk with room
        disks = [("a disk with room", Path(d) / "logs")]
        if os.geteuid() == 0:
            disks.append(("a full disk", Path(d) / "full" / "logs"))
        with contextlib.ExitStack() as stack:
            for what, logs in disks:
                if what == "a full disk":
                    stack.enter_context(small_tmpfs(logs.parent, "256k"))
                    logs.mkdir()
                    fill(logs.parent)
                for rate, label in ((args.rate_mb_s, f"{args.rate_mb_s:g} MB/s"), (0, "flat out")):
                    # flat out for a second: gigabytes on the disk with room
                    seconds = args.seconds if rate else 1.0
                    print(f"log on {what}, {label}: {flood(logs, figures, rate, seconds)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
