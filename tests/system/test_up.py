"""``liveris up`` as a user runs it: a real process on a compose file, its services
killed from outside. Its restart policy against hand-counted back-offs."""

from __future__ import annotations

import contextlib
import errno
import io
import itertools
import json
import os
import re
import signal
import subprocess
import sys
import threading
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
import zenoh

from liveris.apps.bus_tools import status_table, up_detail, up_state
from liveris.apps.cli import main
from liveris.apps.up import (
    STATE_FILE,
    Restart,
    RestartPolicy,
    Supervisor,
    read_state,
    take_log_folder,
)
from liveris.errors import UsageError
from liveris.kernel.options import BusOptions
from liveris.kernel.procs import RESTART_MARK, Proc, ProcessGroup, children
from tests.support import ROOT, fill, free_port, small_tmpfs, until
from tests.support.up import up_argv

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="/proc")

S = 1_000_000_000  # ns


# --- the policy ----------------------------------------------------------------------------
def test_back_off_doubles_and_the_board_driver_comes_back_at_once() -> None:
    policy = RestartPolicy(
        max_restarts=4, window_s=60, first_backoff_s=0.5, max_backoff_s=1.5, failed_retry_s=20
    )
    now = 1000 * S
    restarts: list[int] = []
    delays, immediate = [], []
    for _ in range(4):
        delays.append(policy.next_restart(restarts, now, immediate=False, was_failed=False))
        immediate.append(policy.next_restart(restarts, now, immediate=True, was_failed=False))
        restarts.append(now)
    assert delays == [Restart(d, False) for d in (0.5, 1.0, 1.5, 1.5)]  # 2 and 4 capped
    assert immediate == [Restart(d, False) for d in (0.0, 0.5, 1.0, 1.5)]
    # the fifth restart within the window marks it failed: tried every 20 s, never given up
    assert policy.next_restart(restarts, now, True, was_failed=False) == Restart(20.0, True)
    # restarts older than the window no longer count: a service that ran a while is new
    assert policy.next_restart(restarts, now + 60 * S, True, False) == Restart(0.0, False)
    assert policy.next_restart(restarts[:1], now + 59 * S, False, False) == Restart(1.0, False)


def test_a_failed_service_stays_failed_until_a_run_of_it_lasts_the_window() -> None:
    policy = RestartPolicy(
        max_restarts=2, window_s=10, first_backoff_s=1, max_backoff_s=2, failed_retry_s=30
    )
    assert policy.next_restart([0, 1 * S], 2 * S, False, False) == Restart(30.0, True)
    # tried again at 32 s and dead at 33 s: the first two have left the window, the try
    # has not; a service never failed would have had its second back-off (1 s * 2)
    tries = [0, 1 * S, 32 * S]
    assert policy.next_restart(tries, 33 * S, False, was_failed=True) == Restart(30.0, True)
    assert policy.next_restart(tries, 33 * S, False, was_failed=False) == Restart(2.0, False)
    # the try has run 10 s: well again (up asks while it runs), from the first back-off
    assert policy.failed(tries, 42 * S - 1, was_failed=True)
    assert not policy.failed(tries, 42 * S, was_failed=True)
    assert policy.next_restart(tries, 42 * S, False, was_failed=True) == Restart(1.0, False)
    # --max-restarts 0: a death is a failure
    assert RestartPolicy(max_restarts=0).next_restart([], 0, True, False) == Restart(30.0, True)


def test_ten_minutes_of_a_service_that_always_dies_at_once() -> None:
    """The compose file's policy against times worked out by hand: a service that dies
    0.3 s after each start is restarted after 0.5, 1, 2, 4 and 8 s, then every 30 s, for
    as long as up runs (before, up stopped every service at the sixth death)."""
    policy = RestartPolicy()
    run_ns, end_ns = 300_000_000, 600 * S
    t_start_ns, failed = 0, False
    restarts: list[int] = []
    marks: list[bool] = []
    while True:
        t_death_ns = t_start_ns + run_ns
        restart = policy.next_restart(restarts, t_death_ns, False, failed)
        failed = restart.failed
        t_start_ns = t_death_ns + round(restart.delay_s * S)
        if t_start_ns > end_ns:
            break
        restarts.append(t_start_ns)
        marks.append(failed)
    # 0.8, 2.1, 4.4, 8.7, 17.0, then 47.3 + 30.3 k up to 592.7 (k = 18)
    expected = [0.8, 2.1, 4.4, 8.7, 17.0] + [47.3 + 30.3 * k for k in range(19)]
    assert [t / S for t in restarts] == pytest.approx(expected, abs=1e-6)
    assert marks == [False] * 5 + [True] * 19


class Scripts(ProcessGroup):
    """Python one-liners in the place of liveris services: the supervisor as it is,
    without a second of imports at every start."""

    def start(self, name: str, *args: str, **_: object) -> Proc:
        proc = self._spawn(name, [sys.executable, "-c", *args], "wb")
        self.procs.append(proc)
        return proc


def test_a_failed_service_is_tried_until_it_runs_the_window_and_nothing_else_stops(
    tmp_path: Path,
) -> None:
    ready = tmp_path / "ready"  # until it exists, the flaky one exits 1 at once
    flaky = f"import os, sys, time\nif not os.path.exists({str(ready)!r}): sys.exit(1)\n"
    flaky += "time.sleep(60)"
    steady = "import time; time.sleep(60)"
    policy = RestartPolicy(
        max_restarts=2, window_s=1.0, first_backoff_s=0.05, max_backoff_s=0.1, failed_retry_s=0.3
    )
    err = io.StringIO()
    logs = tmp_path / "logs"
    with Scripts(logs, own_session=True) as group:
        sup = Supervisor(group, policy, err)
        sup.start([("steady", [steady]), ("flaky", [flaky])])
        loop = threading.Thread(target=sup.loop)
        loop.start()
        try:
            starts: set[int] = set()  # each run of the flaky one, by its start time

            def flaky_started(n: int) -> bool:
                said = up_said(logs).get("flaky")
                if said is not None:
                    starts.add(said["t_started_ns"])
                return len(starts) >= n

            assert until(lambda: flaky_started(6), 20), err.getvalue()
            said = up_said(logs)
            assert said["flaky"]["failed"] is True, said
            assert said["steady"] == {**said["steady"], "state": "running", "restarts": 0}
            t = sorted(starts)
            # a try every 0.3 s once failed (plus the time the script takes to die)
            assert all(b - a >= 0.3 * S for a, b in itertools.pairwise(t[3:])), t
            ready.touch()
            assert until(lambda: up_said(logs)["flaky"]["failed"] is False, 10), err.getvalue()
            assert up_said(logs)["flaky"]["state"] == "running"
        finally:
            sup.events.put(signal.SIGTERM)
            loop.join(10)
            sup.stop()
    lines = err.getvalue().splitlines()
    assert "flaky has run 1 s since its last restart: no longer failed" in lines[-2], lines
    assert lines[-1] == "up: SIGTERM received: the services stop one by one, the recorder last"
    assert not any(ln.startswith("up: steady") for ln in lines), lines
    assert not (logs / STATE_FILE).exists()
    assert all(p.popen.poll() is not None for p in group.procs)


class FullDisk(io.StringIO):
    """An stderr on a full disk."""

    def write(self, _: str) -> int:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_up_goes_on_with_its_logs_its_state_and_its_stderr_on_a_full_disk(
    tmp_path: Path,
) -> None:
    """The restart marks in the logs, the state file and up's own lines are lost; the
    restarts are not, and nothing stops (./runs holds the data and up's logs)."""
    policy = RestartPolicy(
        max_restarts=1, window_s=60, first_backoff_s=0.05, max_backoff_s=0.1, failed_retry_s=0.1
    )
    with small_tmpfs(tmp_path / "disk", "64k") as disk, Scripts(disk / "logs") as group:
        fill(disk)
        sup = Supervisor(group, policy, FullDisk())
        sup.start([("steady", ["import time; time.sleep(60)"]), ("dies", ["raise SystemExit(1)"])])
        loop = threading.Thread(target=sup.loop)
        loop.start()
        try:
            assert until(lambda: sup.children["dies"].restarts >= 3, 20)
            assert loop.is_alive() and sup.children["steady"].proc.popen.poll() is None
            assert sup.children["steady"].restarts == 0
            assert not sup.state_path.exists()
        finally:
            sup.events.put(signal.SIGTERM)
            loop.join(10)
            sup.stop()


def test_status_says_what_up_says_of_a_service() -> None:
    now = 1000 * S
    base = {"name": "x", "command": "x", "pid": None, "last_exit": "exit code 1"}
    waiting = {**base, "state": "restarting", "failed": True, "restarts": 7}
    waiting |= {"t_next_start_ns": now + 21 * S, "t_last_exit_ns": now - 9 * S}
    again = {**base, "state": "running", "failed": True, "restarts": 8}
    again |= {"t_started_ns": now - 4 * S, "t_last_exit_ns": now - 4 * S}
    well = {**base, "state": "running", "failed": False, "restarts": 0, "last_exit": None}
    assert up_detail(waiting, now) == (
        "up: FAILED, restarting in 21 s, 7 restarts, last exit code 1 9 s ago"
    )
    assert up_detail(again, now) == (
        "up: FAILED, running again for 4 s, 8 restarts, last exit code 1 4 s ago"
    )
    assert up_detail(well, now) == ""
    # an up that no longer runs says nothing of its services
    gone = {"up_pid": 1, "running": False, "path": "runs/up-logs/up-state.json"}
    rows = status_table([], {}, ["x"], up={**gone, "services": [waiting]})
    assert rows[1] == "up: pid 1 is not running (runs/up-logs/up-state.json is what it left)"
    assert rows[-1] == f"{'x':16s} MISSING"


def _state(**service: object) -> dict:
    """A state as up writes it (Supervisor.state), one service, ``service`` over it."""
    entry = {"name": "ris-driver", "command": "ris-driver", "state": "restarting"}
    entry |= {"failed": True, "pid": None, "restarts": 3, "last_exit": "exit code 1"}
    entry |= {"t_last_exit_ns": 1000 * S, "t_started_ns": 990 * S, "t_next_start_ns": 1021 * S}
    return {"up_pid": 4242, "t_ns": 1000 * S, "services": [{**entry, **service}]}


def test_a_hostile_or_stale_state_file_is_one_line_and_never_a_live_up(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """An integer time of 10**400 was an OverflowError traceback in `liveris status`
    (with --expect too); a file whose up_pid was any live process (pid 1, reused) was
    shown as a live up. Every field is checked; a live up is one that holds the log
    folder's lock (and wrote the state)."""
    path = tmp_path / STATE_FILE
    huge = 10**400
    hostile = {
        "t_next_start_ns": huge,
        "t_last_exit_ns": -1,
        "t_started_ns": 1e400,  # a float: inf
        "restarts": -1,
        "state": ["a"],
        "failed": "yes",
        "last_exit": {"a": 1},
        "name": "x" * 300,
        "pid": True,
    }
    for key, value in hostile.items():
        path.write_text(json.dumps(_state(**{key: value})))
        with pytest.raises(UsageError) as exc:
            read_state(tmp_path)
        assert str(exc.value) == (
            f"{path}: not a state of liveris up (services[0].{key}: not what up writes)"
        ), key
        # and the status goes on: one line, the table without up's rows
        assert up_state(tmp_path) is None
        err = capsys.readouterr().err
        assert err == f"liveris status: {exc.value}\n", err
    top = {"up_pid": [huge, -1, True, "1", None], "t_ns": [huge, None], "services": [{}]}
    for key, values in top.items():
        for value in values:
            path.write_text(json.dumps({**_state(), key: value}))
            with pytest.raises(UsageError, match=rf"not a state of liveris up \({key}: "):
                read_state(tmp_path)
    for text, why in (
        ("[" * 5000 + "]" * 5000, "not JSON"),
        ('{"up_pid": 1, "services": [' + "{}, " * 400_000 + "{}]}", "larger than 1048576 B"),
        (json.dumps({**_state(), "services": [1]}), "services[0]: not an object"),
    ):
        path.write_text(text)
        with pytest.raises(UsageError, match=re.escape(f"not a state of liveris up ({why})")):
            read_state(tmp_path)
    # What the hostile values would say, given to up_detail as they are: "?", no traceback
    assert up_detail(_state(t_next_start_ns=huge, t_last_exit_ns=-huge)["services"][0], 0) == (
        "up: FAILED, restarting in ?, 3 restarts, last exit code 1 ? ago"
    )

    # A stale file: its up_pid a live process that is no up of this folder (this one)
    path.write_text(json.dumps({**_state(), "up_pid": os.getpid()}))
    assert read_state(tmp_path)["running"] is False
    rows = status_table([], {}, ["ris-driver"], up=read_state(tmp_path))
    assert rows[1] == f"up: pid {os.getpid()} is not running ({path} is what it left)"
    assert rows[-1] == f"{'ris-driver':16s} MISSING"
    # the folder locked by an up (here, this process) that wrote the state: it runs
    lock = take_log_folder(tmp_path, [])
    try:
        path.write_text(json.dumps({**_state(), "up_pid": os.getpid()}))
        assert read_state(tmp_path)["running"] is True
        # locked by another up than the one that wrote it: what a killed one left
        path.write_text(json.dumps(_state()))
        assert read_state(tmp_path)["running"] is False
    finally:
        os.close(lock)
    path.write_text(json.dumps({**_state(), "up_pid": os.getpid()}))
    assert read_state(tmp_path)["running"] is False  # its up gone: the lock is free


def test_a_bad_policy_is_one_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    root = ROOT
    for bad in (["--max-restarts", "-1"], ["--restart-window", "0"], ["--failed-retry", "0"]):
        assert main(["up", "-f", str(root / "compose.yaml"), "--dry-run", *bad]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "error:" in err, err


def test_what_a_service_said_before_it_died_reaches_up_when_its_log_cannot_take_it(
    tmp_path: Path,
) -> None:
    """With --logs on the full disk (runs/up-logs shares one with the recordings) up
    said "log ... ends: (empty)" at every restart: the recorder's one line never
    reached anyone. Up reads each child's output from a pipe and keeps the end of it;
    once the disk has room the log says what it lost."""
    reason = "liveris recorder: error: cannot write /data/f.mcap: [Errno 28] No space left"
    script = f"import sys; print('starting'); sys.exit({reason!r})"
    policy = RestartPolicy(
        max_restarts=9, window_s=60, first_backoff_s=0.05, max_backoff_s=0.1, failed_retry_s=1
    )
    err = io.StringIO()
    disk = tmp_path / "disk"
    with small_tmpfs(disk, "64k"), Scripts(disk / "logs", capture=True) as group:
        filler = fill(disk)
        sup = Supervisor(group, policy, err)
        sup.start([("dies", [script])])
        loop = threading.Thread(target=sup.loop)
        loop.start()
        try:
            assert until(lambda: sup.children["dies"].restarts >= 2, 20), err.getvalue()
            filler.unlink()  # room again: the next run's output is in its log
            log = disk / "logs" / "dies.log"
            assert until(lambda: log.read_text().count(reason) >= 2, 20), err.getvalue()
        finally:
            sup.events.put(signal.SIGTERM)
            loop.join(10)
            sup.stop()
        text = log.read_text()
    died = [ln for ln in err.getvalue().splitlines() if ln.startswith("up: dies ")]
    lost = len(f"starting\n{reason}\n")  # all of a run's output: not a byte fit
    assert died[0].endswith(
        f"its output ends: starting | {reason} ({lost} B of it not in {log}: "
        "[Errno 28] No space left on device)"
    ), died[0]
    assert f"log {log} ends: starting | {reason}" in died[-1], died[-1]  # room again
    # the first mark written says what the runs before lost: at least the first's
    marks = [ln for ln in text.splitlines() if ln.startswith(RESTART_MARK)]
    said = re.search(r"; (\d+) bytes of its output not in this log \(\[Errno 28\]", marks[0])
    assert said is not None and int(said[1]) >= lost, marks


def test_a_child_flooding_its_output_never_blocks_and_nothing_is_lost_from_its_log(
    tmp_path: Path,
) -> None:
    """Through the pipe, 16 MiB as fast as the child writes them: on a full disk none
    reaches the log (each chunk dropped, counted), the child is never blocked and ends,
    and its last line is in memory; on a disk with room every byte is in the log."""
    # 256 lines of 64 KiB, each of its own byte: the order is in the content too
    flood = (
        "import sys\n"
        "for k in range(256): sys.stdout.buffer.write(bytes([k]) * 65535 + b'\\n')\n"
        "print('done')"
    )
    expected = b"".join(bytes([k]) * 65535 + b"\n" for k in range(256)) + b"done\n"
    with small_tmpfs(tmp_path / "disk", "64k") as disk, Scripts(disk, capture=True) as group:
        fill(disk)
        proc = group.start("flood", flood)
        assert proc.popen.wait(60) == 0
        assert proc.output is not None
        proc.output.join(10)
        assert proc.output.lost_bytes == len(expected)
        assert proc.log_tail(1, this_run=True) == "done"
    with Scripts(tmp_path / "logs", capture=True) as group:
        proc = group.start("flood", flood)
        assert proc.popen.wait(60) == 0
        group.stop()
        assert proc.output is not None and proc.output.lost_bytes == 0
        assert (tmp_path / "logs" / "flood.log").read_bytes() == expected


# --- a real `liveris up` -------------------------------------------------------------------
@dataclass
class Rig:
    """A compose file for `liveris up` on its own router port and namespace."""

    dir: Path
    port: int
    ns: str

    @property
    def options(self) -> BusOptions:
        return BusOptions(
            connect=(f"tcp/127.0.0.1:{self.port}",), namespace=self.ns, multicast_scouting=False
        )

    @property
    def bus(self) -> list[str]:
        return [
            "--connect",
            f"tcp/127.0.0.1:{self.port}",
            "--namespace",
            self.ns,
            "--no-multicast-scouting",
        ]

    def write(self, services: dict[str, list[str]], router: bool = True) -> Path:
        """services: name -> liveris arguments."""
        doc: dict = {"services": {}}
        if router:
            (self.dir / "zenoh").mkdir(exist_ok=True)
            conf = {
                "mode": "router",
                "listen": {"endpoints": [f"tcp/127.0.0.1:{self.port}"]},
                "scouting": {"multicast": {"enabled": False}},
            }
            (self.dir / "zenoh" / "router.json5").write_text(json.dumps(conf))
            doc["services"]["router"] = {
                "image": "eclipse/zenoh:1.10.2",
                "command": ["--config", "/etc/zenoh/router.json5"],
                "volumes": ["./zenoh:/etc/zenoh:ro"],
            }
        for name, args in services.items():
            doc["services"][name] = {"command": ["liveris", *args]}
        path = self.dir / "compose.yaml"
        path.write_text(yaml.safe_dump(doc))
        return path


@pytest.fixture
def rig(tmp_path: Path) -> Rig:
    return Rig(tmp_path, free_port(), f"up{uuid.uuid4().hex[:6]}")


@contextmanager
def liveris_up(
    rig: Rig, *extra: str, policy: RestartPolicy | None = None
) -> Iterator[subprocess.Popen[bytes]]:
    """``policy``: its timings instead of the command line's (tests.support.up)."""
    argv = [*up_argv(rig.dir / "compose.yaml", rig.dir / "logs", policy), *extra]
    with open(rig.dir / "up.err", "wb") as err, open(rig.dir / "up.out", "wb") as out:
        proc = subprocess.Popen(argv, stdout=out, stderr=err)
    try:
        yield proc
    finally:
        # nothing outlives a failed test: its services, found while they are still up's
        # (once up is gone they are init's)
        left = children(proc.pid) if proc.poll() is None else {}
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for pid in left.values():
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def alive(pid: int) -> bool:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return False
    return fields[0] != "Z"


class Tokens:
    """Every liveliness change of the rig's services, as (kind, name)."""

    def __init__(self, session: zenoh.Session, options: BusOptions) -> None:
        self.prefix = options.key("liveris/alive/")
        self.seen: list[tuple[str, str]] = []
        self.lock = threading.Lock()
        self.sub = session.liveliness().declare_subscriber(
            f"{self.prefix}**", self._on, history=True
        )

    def _on(self, sample: zenoh.Sample) -> None:
        kind = "put" if sample.kind == zenoh.SampleKind.PUT else "delete"
        with self.lock:
            self.seen.append((kind, str(sample.key_expr).removeprefix(self.prefix)))

    def events(self, name: str) -> list[str]:
        with self.lock:
            return [k for k, n in self.seen if n == name]


def err_text(rig: Rig) -> str:
    return (rig.dir / "up.err").read_text(errors="replace")


def diagnosis(rig: Rig) -> str:
    logs = sorted((rig.dir / "logs").glob("*.log"))
    tails = "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-1500:]}" for p in logs)
    return f"up stderr:\n{err_text(rig)}\n{tails}"


MCAP_MAGIC = b"\x89MCAP0\r\n"  # opens a file and, once finished, closes it


def test_a_killed_service_is_restarted_and_the_others_keep_running(rig: Rig) -> None:
    out = rig.dir / "flight.mcap"
    rig.write(
        {
            "predictor": ["predictor", *rig.bus],
            "optimizer": ["optimizer", "--scenario", "ii", *rig.bus],
            "recorder": ["recorder", "--out", str(out), *rig.bus],
            # no board: the driver runs and keeps looking for its device
            "ris-driver": ["ris-driver", "--device", str(rig.dir / "no-board"), *rig.bus],
        }
    )
    names = ["predictor", "optimizer", "recorder", "ris-driver"]
    with liveris_up(rig) as up, zenoh.open(rig.options.zenoh_config()) as me:
        tokens = Tokens(me, rig.options)
        assert until(lambda: all("put" in tokens.events(n) for n in names), 30), diagnosis(rig)
        pids = children(up.pid)
        assert set(pids) == {"router", *names}, pids

        for victim in ("predictor", "ris-driver"):
            os.kill(pids[victim], signal.SIGKILL)
            # its token goes, and comes back from a new process
            assert until(lambda: tokens.events(victim)[-2:] == ["delete", "put"], 30), (  # noqa: B023
                tokens.seen,
                diagnosis(rig),
            )
        now = children(up.pid)
        for victim in ("predictor", "ris-driver"):
            assert now[victim] != pids[victim] and alive(now[victim]), victim
        others = ("router", "optimizer", "recorder")
        assert {n: now[n] for n in others} == {n: pids[n] for n in others}
        assert tokens.events("optimizer") == ["put"] and tokens.events("recorder") == ["put"]
        lines = err_text(rig).splitlines()
        predictor = [ln for ln in lines if ln.startswith("up: predictor ")]
        driver = [ln for ln in lines if ln.startswith("up: ris-driver ")]
        assert len(predictor) == 1 and len(driver) == 1, lines
        assert "killed by SIGKILL" in predictor[0] and "killed by SIGKILL" in driver[0]
        assert "restarting it in 0.5 s" in predictor[0]  # back-off
        assert "restarting it now" in driver[0]  # the board holds a stale pattern meanwhile
        assert "no-board" in driver[0]  # the end of its log: it was looking for the board
        assert up.poll() is None

        up.send_signal(signal.SIGTERM)
        assert up.wait(30) == 0, diagnosis(rig)
        tokens.sub.undeclare()
    assert not any(alive(p) for p in [*pids.values(), *now.values()])
    data = out.read_bytes()
    assert data.startswith(MCAP_MAGIC) and data.endswith(MCAP_MAGIC)  # finished, not cut


def up_said(logs: Path) -> dict[str, dict]:
    """What up's state file says of each service, {} while it has none."""
    state = read_state(logs)
    return {} if state is None else {s["name"]: s for s in state["services"]}


def test_a_service_that_keeps_dying_is_marked_failed_and_the_rest_run_on(
    rig: Rig, capsys: pytest.CaptureFixture[str]
) -> None:
    """Before, up stopped every service when one had needed more than --max-restarts
    restarts within the window, and exited 1. Now that one is marked failed (on
    stderr, in up's state, in liveris status) and tried again every --failed-retry
    seconds, and nothing else stops."""
    # exits 1 at once, each time: one of the files it writes is a folder
    (rig.dir / "schemas" / "UavState.schema.json").mkdir(parents=True)
    rig.write(
        {
            "dies": ["schema", "--out", str(rig.dir / "schemas")],
            "predictor": ["predictor", *rig.bus],
        }
    )
    # minutes of restarts in seconds: the back-off 0.05 s, 0.1 s, then a try every 0.5 s
    policy = RestartPolicy(
        max_restarts=2, window_s=60, first_backoff_s=0.05, max_backoff_s=0.1, failed_retry_s=0.5
    )
    logs = rig.dir / "logs"
    with liveris_up(rig, policy=policy) as up, zenoh.open(rig.options.zenoh_config()) as me:
        tokens = Tokens(me, rig.options)
        assert until(lambda: "put" in tokens.events("predictor"), 30), diagnosis(rig)
        pids = children(up.pid)
        assert until(lambda: up_said(logs).get("dies", {}).get("restarts", 0) >= 4, 30), diagnosis(
            rig
        )
        said = up_said(logs)
        assert said["dies"]["failed"] is True and said["dies"]["last_exit"] == "exit code 1"
        assert said["predictor"] == {**said["predictor"], "state": "running", "restarts": 0}
        # liveris status, given up's log folder, names the failed service and why
        code = main(
            ["status", *rig.bus, "--timeout", "0.3", "--up-logs", str(logs), "--expect", "dies"]
        )
        out, err = capsys.readouterr()
        assert code == 1, (out, err)
        assert re.search(r"^dies +MISSING  up: FAILED, .*restarts, last exit code 1", out, re.M), (
            out
        )
        assert re.search(r"^up \(pid \d+, .*\): 3 services, failed: dies$", out, re.M), out
        assert "missing: dies (up: FAILED" in err, err
        assert up.poll() is None
        assert {n: children(up.pid).get(n) for n in ("router", "predictor")} == {
            n: pids[n] for n in ("router", "predictor")
        }
        assert tokens.events("predictor") == ["put"]  # never off the bus
        up.send_signal(signal.SIGTERM)
        assert up.wait(30) == 0, diagnosis(rig)
        tokens.sub.undeclare()
    assert not alive(pids["predictor"]) and not alive(pids["router"])
    assert read_state(logs) is None  # up is gone, and its state with it
    dies = [ln for ln in err_text(rig).splitlines() if ln.startswith("up: dies ")]
    assert "restarting it in 0.05 s" in dies[0] and "restarting it in 0.1 s" in dies[1], dies
    assert "2 restarts within 60 s: marked failed, tried again every 0.5 s" in dies[2], dies
    assert all("failed, trying again in 0.5 s" in ln for ln in dies[3:]), dies
    assert not any("giving up" in ln or "stopping" in ln for ln in err_text(rig).splitlines())


def test_a_killed_recorder_is_restarted_and_writes_beside_every_earlier_file(
    rig: Rig,
) -> None:
    """Before, a recorder restarted with the same --out truncated the flight it had
    written (compose does restart it); now it writes beside it, never over it."""
    out = rig.dir / "flight.mcap"
    out.write_bytes(b"an earlier flight")
    second, third = rig.dir / "flight-2.mcap", rig.dir / "flight-3.mcap"
    rig.write(
        {
            "recorder": ["recorder", "--out", str(out), "--flush-s", "0.1", *rig.bus],
            "predictor": ["predictor", *rig.bus],
        }
    )
    with liveris_up(rig) as up, zenoh.open(rig.options.zenoh_config()) as me:
        tokens = Tokens(me, rig.options)
        names = ("predictor", "recorder")
        assert until(lambda: all("put" in tokens.events(n) for n in names), 30), diagnosis(rig)
        pids = children(up.pid)
        assert until(lambda: second.exists() and second.stat().st_size > 0, 10)
        os.kill(pids["recorder"], signal.SIGKILL)
        assert until(lambda: tokens.events("recorder")[-2:] == ["delete", "put"], 20), diagnosis(
            rig
        )
        killed = second.read_bytes()
        assert until(lambda: third.exists(), 10), diagnosis(rig)
        assert children(up.pid).get("predictor") == pids["predictor"]
        up.send_signal(signal.SIGINT)  # a Ctrl-C
        assert up.wait(30) == 0, diagnosis(rig)
        tokens.sub.undeclare()
    assert out.read_bytes() == b"an earlier flight"
    assert second.read_bytes() == killed  # what the killed one wrote is all still there
    assert "recorder (pid" in err_text(rig) and "restarting it" in err_text(rig)


def test_a_recorder_on_a_full_disk_is_tried_again_leaving_no_file_and_the_rest_run_on(
    rig: Rig,
) -> None:
    """Before, each start of the recorder on a full disk died with an ENOSPC traceback
    and left an empty file, and up stopped the flight after five. Now each says so in
    one line and leaves nothing; once there is room again it records."""
    with small_tmpfs(rig.dir / "disk", "256k") as disk:
        data = disk / "runs"
        data.mkdir()
        earlier = data / "flight-earlier.mcap"
        earlier.write_bytes(b"an earlier flight")
        filler = fill(disk)
        rig.write(
            {
                "recorder": ["recorder", "--out", f"{data}/", "--flush-s", "0.1", *rig.bus],
                "predictor": ["predictor", *rig.bus],
            }
        )
        policy = RestartPolicy(
            max_restarts=1,
            window_s=60,
            first_backoff_s=0.05,
            max_backoff_s=0.1,
            failed_retry_s=0.5,
        )
        logs = rig.dir / "logs"
        with liveris_up(rig, policy=policy) as up, zenoh.open(rig.options.zenoh_config()) as me:
            tokens = Tokens(me, rig.options)
            assert until(lambda: "put" in tokens.events("predictor"), 30), diagnosis(rig)
            predictor = children(up.pid)["predictor"]
            restarted = lambda: up_said(logs).get("recorder", {}).get("restarts", 0)  # noqa: E731
            assert until(lambda: restarted() >= 3, 30), diagnosis(rig)
            assert sorted(data.iterdir()) == [earlier]  # no file left by any try
            assert up_said(logs)["recorder"]["failed"] is True
            runs = (logs / "recorder.log").read_text().split(RESTART_MARK)[:3]  # those that ended
            for run in runs:  # each one line, no traceback
                errors = [ln for ln in run.splitlines() if "error" in ln.lower()]
                assert len(errors) == 1 and "Traceback" not in run, run
                assert re.fullmatch(
                    rf"liveris recorder: error: cannot write {re.escape(str(data))}/flight-"
                    r"\d{8}-\d{6}(-\d+)?\.mcap: \[Errno 28\] No space left on device; "
                    "nothing recorded, the file is removed",
                    errors[0],
                ), errors[0]
            filler.unlink()  # room again: the next try records
            assert until(lambda: tokens.events("recorder")[-1:] == ["put"], 30), diagnosis(rig)
            assert children(up.pid)["predictor"] == predictor
            assert tokens.events("predictor") == ["put"]  # never off the bus
            up.send_signal(signal.SIGTERM)
            assert up.wait(30) == 0, diagnosis(rig)
            tokens.sub.undeclare()
        assert earlier.read_bytes() == b"an earlier flight"
        (new,) = set(data.iterdir()) - {earlier}
        flight = new.read_bytes()
        assert flight.startswith(MCAP_MAGIC) and flight.endswith(MCAP_MAGIC)


def test_a_bad_service_command_is_refused_before_anything_starts(
    rig: Rig, capsys: pytest.CaptureFixture[str]
) -> None:
    compose = rig.write({"predictor": ["predictor", "--no-such-option", *rig.bus]}, router=False)
    assert main(["up", "-f", str(compose), "--logs", str(rig.dir / "logs")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--no-such-option" in err, err
    assert not (rig.dir / "logs").exists()


def test_a_log_folder_up_cannot_write_in_is_one_line_and_nothing_starts(
    rig: Rig, capsys: pytest.CaptureFixture[str]
) -> None:
    """Out of inodes, read-only, or a path that cannot be a folder: an OSError
    traceback from the first service's start. Now one line and exit 2, before any
    service starts. (A disk with inodes but no byte free is up's degraded run: the
    test above.)"""
    compose = rig.write({"predictor": ["predictor", *rig.bus]}, router=False)
    no_inodes, read_only = rig.dir / "no-inodes", rig.dir / "read-only"
    with small_tmpfs(no_inodes, "64k", inodes=3), small_tmpfs(read_only, "64k", read_only=True):
        for i in itertools.count():  # every inode taken
            try:
                (no_inodes / f"f{i}").touch()
            except OSError:
                break
        cases = {
            no_inodes: "No space left on device",
            no_inodes / "logs": "No space left on device",
            read_only: "Read-only file system",
            read_only / "logs": "Read-only file system",
            Path("/proc/nope"): "No such file or directory",
        }
        for logs, why in cases.items():
            assert main(["up", "-f", str(compose), "--logs", str(logs)]) == 2, logs
            err = capsys.readouterr().err
            assert err == f"liveris up: error: --logs {logs}: cannot write in it: {why}\n", err
        assert sorted(p.name for p in no_inodes.iterdir()) == ["f0", "f1"]
        assert not any(read_only.iterdir())


def test_up_ended_by_any_signal_leaves_no_service_and_a_second_up_is_refused(rig: Rig) -> None:
    """SIGQUIT (Ctrl-\\) dumped up's core and left every service running in its own
    session; so did SIGKILL; and a second up on the same file and logs started every
    service twice (two recorders, a router whose port was taken) without a word. Now
    SIGQUIT stops them in order as SIGTERM does; after a SIGKILL the kernel sends each
    SIGTERM (the recorder still finishes its file); a second up is refused, naming
    the pid of the one that runs."""
    rig.write(
        {
            "recorder": ["recorder", "--out", f"{rig.dir}/runs/", "--flush-s", "0.1", *rig.bus],
            "predictor": ["predictor", *rig.bus],
        }
    )
    logs = rig.dir / "logs"
    names = ("predictor", "recorder")

    def end(sig: signal.Signals) -> None:
        with liveris_up(rig) as up, zenoh.open(rig.options.zenoh_config()) as me:
            tokens = Tokens(me, rig.options)
            up_now = lambda: all("put" in tokens.events(n) for n in names)  # noqa: E731
            assert until(up_now, 30), diagnosis(rig)
            pids = children(up.pid)
            assert set(pids) == {"router", *names}, pids
            if sig == signal.SIGQUIT:
                second = subprocess.run(
                    up_argv(rig.dir / "compose.yaml", logs), capture_output=True, timeout=30
                )
                assert second.returncode == 2, second
                assert second.stderr.decode().splitlines()[-1] == (
                    f"liveris up: error: --logs {logs}: another liveris up runs on it "
                    f"(pid {up.pid}): stop it, or give this one a --logs of its own"
                )
                assert children(up.pid) == pids  # nothing of the first touched
            up.send_signal(sig)
            assert up.wait(30) == (0 if sig == signal.SIGQUIT else -signal.SIGKILL)
            # no service outlives up (each had a few seconds to stop, the recorder last)
            left = lambda: {n: p for n, p in pids.items() if alive(p)}  # noqa: E731
            assert until(lambda: not left(), 10), (sig, left())
            tokens.sub.undeclare()

    end(signal.SIGQUIT)
    assert "up: SIGQUIT received: the services stop one by one" in err_text(rig)
    assert read_state(logs) is None
    end(signal.SIGKILL)
    assert read_state(logs)["running"] is False  # what it left is shown as such
    # the recording of each up finished, not cut
    flights = sorted((rig.dir / "runs").iterdir())
    assert len(flights) == 2, flights
    for flight in flights:
        data = flight.read_bytes()
        assert data.startswith(MCAP_MAGIC) and data.endswith(MCAP_MAGIC), flight
