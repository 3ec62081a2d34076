"""How long the RIS goes without a driver when ``liveris up`` restarts a killed one.

    python bench/up_restart.py [--kills 10]
    python bench/up_restart.py --short          # 3 kills, the CI smoke run

``liveris up`` runs a compose file written here (a router and the ris-driver, the
driver's device mapped through ``devices:`` to a fake RIS board on a pty in this
process, real serial wire time at 115200 Bd). This process publishes ``ris/config`` at
50 Hz, as the optimizer would, then SIGKILLs the driver ``--kills`` times. For each
kill, the time to: the old token's removal as this process sees it; the new driver
process in /proc (what ``up`` itself adds); the new driver's liveliness token; the
first pattern the board latches from the new driver (the first latch after its
``?Pattern`` query: a command of the old driver still on the wire may latch after the
kill, and is not counted).

Each kill is the driver's first restart within ``up``'s window (``--restart-window``
1 s, kills at least 2 s apart): the restart without back-off that a lone crash gets.

    python bench/up_restart.py --scenario dying [--minutes 10] [--time-scale 1]
    sudo python bench/up_restart.py --scenario full-disk [--minutes 3]

``dying``: beside the predictor and the optimizer, which this process feeds with
``uav/state`` at 50 Hz, a service that exits 1 a moment after every start. For
``--minutes`` of up's time (its policy's timings times ``--time-scale``: 0.1 runs ten
minutes of restarts in one), each start of the dying service (from up's state file),
the gaps between them, and whether the others ran on: their pids, their tokens, and the
longest gap between two ``ris/config`` of the optimizer. ``full-disk`` (root: a 256 kB
tmpfs, filled): the recorder instead, writing to it; its starts, the files left on the
disk, the lines of its log per start; then the disk is given room and the time to the
recorder's token is measured.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import yaml
import zenoh

from liveris.apps.up import RestartPolicy, read_state
from liveris.errors import LiverisError
from liveris.kernel.options import BusOptions
from liveris.kernel.procs import RESTART_MARK, children, free_port
from liveris.lab.fakes.ris_board import FakeRisBoard
from schemas import UavState, keys
from tests.support import fill, small_tmpfs
from tests.support.recordings import config  # a valid ris/config, a new pattern each seq
from tests.support.up import up_argv

CONFIG_PERIOD_S = 0.02  # 50 Hz, the optimizer's rate
RESTART_WINDOW_S = 1.0
KILL_GAP_S = 2.0  # > the window: every kill is a first restart
DEADLINE_S = 30.0
MS = 1e6


class Board(FakeRisBoard):
    """The fake board, noting when each ``?Pattern`` query arrives: a restarted driver
    asks first, so the first latch after that query is the new driver's."""

    def __init__(self, **kw: object) -> None:
        super().__init__(**kw)  # type: ignore[arg-type]
        self.t_queries_ns: list[int] = []

    def _execute(self, line: bytes, t_first_ns: int) -> None:
        if line == b"?PATTERN":
            self.t_queries_ns.append(time.time_ns())
        super()._execute(line, t_first_ns)


def compose(tmp: Path, port: int, ns: str, link: Path) -> Path:
    bus = ["--connect", f"tcp/127.0.0.1:{port}", "--namespace", ns, "--no-multicast-scouting"]
    router = {
        "mode": "router",
        "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}},
    }
    (tmp / "router.json5").write_text(json.dumps(router))
    doc = {
        "services": {
            "router": {
                "image": "eclipse/zenoh:1.10.2",
                "command": ["--config", "/etc/zenoh/router.json5"],
                "volumes": [f"{tmp}:/etc/zenoh:ro"],
            },
            "ris-driver": {
                "command": ["liveris", "ris-driver", "--device", "/dev/ttyRIS", *bus],
                "devices": [f"{link}:/dev/ttyRIS"],
            },
        }
    }
    path = tmp / "compose.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def first_after(times_ns: list[int], t_ns: int) -> int | None:
    return next((t for t in times_ns if t > t_ns), None)


def wait_for(predicate: object, what: str, tmp: Path) -> None:
    deadline = time.monotonic() + DEADLINE_S
    while not predicate():  # type: ignore[operator]
        if time.monotonic() > deadline:
            raise SystemExit(f"{what} did not happen within {DEADLINE_S:.0f} s; logs in {tmp}")
        time.sleep(0.002)


def kill_the_driver(
    up_pid: int, board: Board, tokens: list[tuple[int, str]], tmp: Path
) -> dict[str, float]:
    """SIGKILL the driver; ms from then to its token's removal, to a new driver process
    running, to its token and to its first latch."""
    pid = children(up_pid)["ris-driver"]
    n_tokens = len(tokens)
    t_kill_ns = time.time_ns()
    os.kill(pid, signal.SIGKILL)

    def t_latch_ns() -> int | None:
        t_query = first_after(board.t_queries_ns, t_kill_ns)
        latched = [t for t, _ in board.log.latched]
        return None if t_query is None else first_after(latched, t_query)

    wait_for(lambda: children(up_pid).get("ris-driver", pid) != pid, "a new driver", tmp)
    t_spawn_ns = time.time_ns()  # to within one scan of /proc (a few ms)
    wait_for(lambda: "put" in [k for _, k in tokens[n_tokens:]], "a token", tmp)
    wait_for(lambda: t_latch_ns() is not None, "a latch from the new driver", tmp)
    t_latch = t_latch_ns()
    assert t_latch is not None
    gone = [t for t, k in tokens[n_tokens:] if k == "delete"]
    back = [t for t, k in tokens[n_tokens:] if k == "put"]
    return {
        "token_gone_ms": (gone[0] - t_kill_ns) / MS if gone else float("nan"),
        "spawned_ms": (t_spawn_ns - t_kill_ns) / MS,
        "token_ms": (back[0] - t_kill_ns) / MS,
        "latch_ms": (t_latch - t_kill_ns) / MS,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", choices=["kill", "dying", "full-disk"], default="kill")
    parser.add_argument("--kills", type=int, default=10)
    parser.add_argument("--short", action="store_true", help="3 kills, for CI")
    parser.add_argument("--minutes", type=float, default=10.0, help="dying, full-disk")
    parser.add_argument(
        "--time-scale", type=float, default=1.0, help="up's policy timings times this"
    )
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if args.scenario == "kill":
        result = kills(3 if args.short else args.kills)
    else:
        result = keeps_dying(args.scenario, args.minutes, args.time_scale)
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k}: {v}")
    return 0


def kills(kills: int) -> dict[str, object]:
    tmp = Path(tempfile.mkdtemp(prefix="liveris-up-restart-", dir=os.environ.get("BENCH_OUT")))
    port, ns = free_port(), f"upr{os.getpid()}"
    options = BusOptions(connect=(f"tcp/127.0.0.1:{port}",), namespace=ns, multicast_scouting=False)
    token_key = options.key(f"{keys.ALIVE_PREFIX}/ris-driver")
    tokens: list[tuple[int, str]] = []  # (t_ns, put|delete) of the driver's token
    stop = threading.Event()
    rows: list[dict[str, float]] = []
    with Board(link=str(tmp / "ris.tty")) as board:
        path = compose(tmp, port, ns, tmp / "ris.tty")
        argv = [sys.executable, "-m", "liveris", "up", "-f", str(path), "--logs", str(tmp)]
        up = subprocess.Popen(
            [*argv, "--restart-window", str(RESTART_WINDOW_S)],
            stdout=subprocess.DEVNULL,
            stderr=open(tmp / "up.err", "wb"),  # noqa: SIM115 - the child's from here on
        )
        session = zenoh.open(options.zenoh_config())
        try:
            session.liveliness().declare_subscriber(
                token_key,
                lambda s: tokens.append(
                    (time.time_ns(), "put" if s.kind == zenoh.SampleKind.PUT else "delete")
                ),
                history=True,
            )
            pub = session.declare_publisher(options.key(keys.RIS_CONFIG))

            def publish() -> None:
                seq = 0
                while not stop.wait(CONFIG_PERIOD_S):
                    seq += 1
                    pub.put(config(seq).encode())

            threading.Thread(target=publish, daemon=True).start()
            wait_for(lambda: len(board.log.latched) > 5, "the first latches", tmp)
            for _ in range(kills):
                rows.append(kill_the_driver(up.pid, board, tokens, tmp))
                time.sleep(KILL_GAP_S)  # pacing, not synchronisation: outlive up's window
        finally:
            stop.set()
            session.close()
            up.send_signal(signal.SIGTERM)
            code = up.wait(30)
    if code != 0:
        raise SystemExit(f"liveris up exited with {code}; see {tmp}/up.err")

    def median(k: str) -> float:
        return round(statistics.median(r[k] for r in rows), 1)

    return {
        "kills": len(rows),
        "token_gone_ms_p50": median("token_gone_ms"),
        "spawned_ms_p50": median("spawned_ms"),
        "token_ms_p50": median("token_ms"),
        "latch_ms_p50": median("latch_ms"),
        "latch_ms_max": round(max(r["latch_ms"] for r in rows), 1),
        "logs": str(tmp),
        "rows": rows,
    }


def _state(seq: int) -> bytes:
    return UavState(
        seq=seq,
        t_rx_ns=time.time_ns(),
        position_ned_m=(1.2, 0.0, -2.265),
        velocity_ned_m_s=(0.0, 0.0, 0.0),
        attitude_ned_rad=(0.0, 0.0, 0.0),
        accel_body_m_s2=(0.0, 0.0, -9.80665),
        gyro_body_rad_s=(0.0, 0.0, 0.0),
    ).encode()


def keeps_dying(scenario: str, minutes: float, scale: float) -> dict[str, object]:
    """One service that never stays up beside the critical path's predictor and
    optimizer, for ``minutes`` of up's (scaled) time."""
    tmp = Path(tempfile.mkdtemp(prefix="liveris-up-dying-", dir=os.environ.get("BENCH_OUT")))
    port, ns = free_port(), f"upd{os.getpid()}"
    bus = ["--connect", f"tcp/127.0.0.1:{port}", "--namespace", ns, "--no-multicast-scouting"]
    options = BusOptions(connect=(f"tcp/127.0.0.1:{port}",), namespace=ns, multicast_scouting=False)
    with contextlib.ExitStack() as stack:
        if scenario == "full-disk":
            disk = stack.enter_context(small_tmpfs(tmp / "disk", "256k"))
            filler = fill(disk)
            victim, command = "recorder", ["recorder", "--out", f"{disk}/", *bus]
        else:  # exits 1 at once: one of the files it writes is a folder
            (tmp / "schemas" / "UavState.schema.json").mkdir(parents=True)
            victim, command = "dies", ["schema", "--out", str(tmp / "schemas")]
        path = compose_of(
            tmp,
            port,
            {
                victim: command,
                "predictor": ["predictor", *bus],
                "optimizer": ["optimizer", "--scenario", "ii", *bus],
            },
        )
        p = RestartPolicy()
        policy = RestartPolicy(
            p.max_restarts,
            p.window_s * scale,
            p.first_backoff_s * scale,
            p.max_backoff_s * scale,
            p.failed_retry_s * scale,
        )
        logs = tmp / "logs"
        up = subprocess.Popen(
            up_argv(path, logs, policy),
            stdout=subprocess.DEVNULL,
            stderr=stack.enter_context(open(tmp / "up.err", "wb")),
        )
        stack.callback(up.wait, 30)
        stack.callback(up.send_signal, signal.SIGTERM)
        session = stack.enter_context(zenoh.open(options.zenoh_config()))
        tokens: list[tuple[int, str, str]] = []  # (t_ns, put|delete, service)
        prefix = options.key(f"{keys.ALIVE_PREFIX}/")
        session.liveliness().declare_subscriber(
            f"{prefix}**",
            lambda s: tokens.append(
                (
                    time.time_ns(),
                    "put" if s.kind == zenoh.SampleKind.PUT else "delete",
                    str(s.key_expr).removeprefix(prefix),
                )
            ),
            history=True,
        )
        configs: list[int] = []
        session.declare_subscriber(
            options.key(keys.RIS_CONFIG), lambda _s: configs.append(time.monotonic_ns())
        )
        pub = session.declare_publisher(options.key(keys.UAV_STATE))
        wait_for(
            lambda: {"predictor", "optimizer"} <= {n for _, k, n in tokens if k == "put"},
            "the critical path",
            tmp,
        )
        pids = children(up.pid)
        starts: set[int] = set()  # each start of the victim, by up's state file
        seq = 0
        t_end = time.monotonic() + minutes * 60 * scale
        while time.monotonic() < t_end:
            seq += 1
            pub.put(_state(seq))
            said = _said(logs).get(victim)
            if said is not None:
                starts.add(said["t_started_ns"])
            time.sleep(CONFIG_PERIOD_S)  # the 50 Hz publishing rate, not a synchronisation
        n_configs, t_configs = len(configs), list(configs)
        result: dict[str, object] = {"scenario": scenario, "up_minutes": minutes}
        if scenario == "full-disk":
            result["files_left"] = sorted(p.name for p in disk.iterdir() if p != filler)
            log = (logs / "recorder.log").read_text(errors="replace")
            # each start's own lines: up's mark line ("--- restarted after ...") left out
            runs = [run.partition("\n")[2] for run in log.split(RESTART_MARK)[1:]]
            runs.append(log.split(RESTART_MARK)[0])
            result["log_lines_per_start_max"] = max(len(r.strip().splitlines()) for r in runs)
            result["tracebacks"] = log.count("Traceback")
            filler.unlink()
            t_free = time.time_ns()
            wait_for(
                lambda: any(t > t_free and k == "put" and n == victim for t, k, n in tokens),
                "the recorder back",
                tmp,
            )
            back = [t for t, k, n in tokens if t > t_free and k == "put" and n == victim]
            result["recorder_back_s"] = round((back[0] - t_free) / 1e9, 2)
        same = {n: children(up.pid).get(n) == pids[n] for n in ("router", "predictor", "optimizer")}
        gone = [n for _, k, n in tokens if k == "delete" and n != victim]
        t = sorted(starts)
        gaps = [round((b - a) / 1e9 / scale, 2) for a, b in itertools.pairwise(t)]
        result |= {
            "time_scale": scale,
            "starts": len(t),
            "gaps_s": gaps,  # in up's time (real seconds / time_scale)
            "up_running": up.poll() is None,
            "others_same_pids": all(same.values()),
            "others_tokens_gone": gone,
            "states_sent": seq,
            "configs": n_configs,
            "config_gap_max_ms": round(
                max((b - a for a, b in itertools.pairwise(t_configs)), default=0) / 1e6,
                1,
            ),
            "up_stderr_lines": len((tmp / "up.err").read_text().splitlines()),
            "logs": str(tmp),
        }
    return result


def compose_of(tmp: Path, port: int, services: dict[str, list[str]]) -> Path:
    """A router on ``port`` and these liveris services."""
    router = {
        "mode": "router",
        "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}},
    }
    (tmp / "router.json5").write_text(json.dumps(router))
    doc: dict = {
        "services": {
            "router": {
                "image": "eclipse/zenoh:1.10.2",
                "command": ["--config", "/etc/zenoh/router.json5"],
                "volumes": [f"{tmp}:/etc/zenoh:ro"],
            },
            **{n: {"command": ["liveris", *a]} for n, a in services.items()},
        }
    }
    path = tmp / "compose.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def _said(logs: Path) -> dict[str, dict]:
    try:
        state = read_state(logs)
    except LiverisError:  # a moment between two writes never shows: replaced whole
        return {}
    return {} if state is None else {s["name"]: s for s in state["services"]}


if __name__ == "__main__":
    sys.exit(main())
