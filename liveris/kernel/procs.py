"""Start and stop a set of liveris processes (tests, demo, local deployments)."""

from __future__ import annotations

import contextlib
import fcntl
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import zenoh

    from liveris.kernel.options import BusOptions


def cpu_s(pid: int) -> float:
    """User plus system CPU seconds a process has used (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def children(pid: int) -> dict[str, int]:
    """The running ``liveris`` children of a process by the command they run (Linux
    /proc): how a test or a benchmark finds what ``liveris up`` started."""
    out = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:  # gone meanwhile
            continue
        state, ppid = stat.rsplit(")", 1)[1].split()[:2]
        if int(ppid) == pid and state != "Z" and b"liveris" in argv[:-1]:
            out[argv[argv.index(b"liveris") + 1].decode()] = int(entry.name)
    return out


def free_port() -> int:
    """A TCP port on loopback that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass(frozen=True, slots=True)
class PeerRig:
    """Where the peers of a local rig meet: at a router on a free loopback port (as
    deployed), or by multicast scouting alone. ``flags`` join a service to it; ``bus``
    is the same for a session of one's own."""

    router: str | None  # the router's endpoint, to start it on; None: multicast
    flags: tuple[str, ...]
    bus: BusOptions

    @classmethod
    def make(cls, topology: str, namespace: str) -> PeerRig:
        from liveris.kernel.options import BusOptions

        if topology == "router":
            endpoint = f"tcp/127.0.0.1:{free_port()}"
            flags = ("--connect", endpoint, "--no-multicast-scouting", "--namespace", namespace)
            bus = BusOptions(connect=(endpoint,), namespace=namespace, multicast_scouting=False)
            return cls(endpoint, flags, bus)
        if topology == "multicast":
            return cls(None, ("--namespace", namespace), BusOptions(namespace=namespace))
        raise ValueError(f"topology: router or multicast, got {topology!r}")


RESTART_MARK = "--- restarted"  # the line in a log between one run and the next
LOST_MARK = "--- lost"  # the line in a log where output it could not take is missing
# The owner's pid, in the environment of a child started with die_with_owner.
DIE_WITH_ENV = "LIVERIS_DIE_WITH"
PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
TAIL_BYTES = 16 << 10  # what the owner keeps in memory of each run's output
PIPE_BYTES = 1 << 20  # a child's output pipe: a second of a flood at 1 MB/s
# Set in the child itself rather than in a preexec_fn, which is unsafe with threads.
_LIMITED = (
    "import resource, sys; n = int(sys.argv.pop(1)); "
    "resource.setrlimit(resource.RLIMIT_FSIZE, (n, n)); "
    "import runpy; runpy.run_module('liveris', run_name='__main__')"
)


def open_session(bus: BusOptions, timeout_s: float = 20.0) -> zenoh.Session:
    """A session on a router whose process was just started: a client is refused until
    the router listens, so the port is polled (zenoh has no wait for that); a peer opens
    at once, unlinked, and is returned once its links have settled as a service's are
    (liveris.kernel.links), or it would miss what the first services publish."""
    import zenoh

    from liveris.kernel.links import settle_links

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            session = zenoh.open(bus.zenoh_config())
            break
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
    left = max(0.1, deadline - time.monotonic())
    settle_links(session, bus, max_s=left, connect_max_s=left)
    return session


def die_with_owner() -> None:
    """In a child of a ProcessGroup made with ``die_with_owner``: the kernel sends it
    SIGTERM when its owner dies (PR_SET_PDEATHSIG), however the owner ends, SIGKILL
    included; with the owner gone already (between the fork and here) it ends at once,
    as that SIGTERM would have ended it. ``python -m liveris`` calls it first thing,
    before a handler of SIGTERM exists. Linux only; elsewhere nothing."""
    owner = os.environ.pop(DIE_WITH_ENV, None)  # not for the child's own children
    if owner is None or not sys.platform.startswith("linux"):
        return
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    args = (ctypes.c_ulong(signal.SIGTERM), ctypes.c_ulong(0), ctypes.c_ulong(0))
    if libc.prctl(PR_SET_PDEATHSIG, *args, ctypes.c_ulong(0)) != 0:
        return  # no such call (a sandbox): the child outlives its owner, as before
    if str(os.getppid()) != owner:
        os.kill(os.getpid(), signal.SIGTERM)


class Output:
    """A child's stdout and stderr through a pipe, read as they come by a thread of the
    owner: each chunk appended to the child's log, the last ``TAIL_BYTES`` kept in
    memory (``tail``). A chunk the log cannot take (a full disk, its folder gone) is
    dropped, counted in ``lost_bytes``, and a ``LOST_MARK`` line says so in the log once
    it takes writes again; the reading goes on whatever the disk does, so a child never
    blocks on a full pipe for the disk's sake, and the owner still has the last of what
    it said (why it died)."""

    REOPEN_S = 1.0  # a log that would not open is tried again at most this often

    def __init__(self, fd: int, log_path: Path, log_mode: str) -> None:
        self.log_path = log_path
        self.lost_bytes = 0  # of this run's output, not in the log
        self.unsaid_bytes = 0  # of those, the ones no mark in the log says yet
        self.log_error: str | None = None  # why, the last time
        self._fd = fd
        self._tail = b""
        self._lock = threading.Lock()
        self._t_reopen = 0.0
        self._log = self._open(truncate=log_mode.startswith("w"))
        self._thread = threading.Thread(
            target=self._read, name=f"output-{log_path.stem}", daemon=True
        )
        self._thread.start()

    def _open(self, truncate: bool = False) -> int | None:
        flags = os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_CLOEXEC
        try:
            return os.open(self.log_path, flags | (os.O_TRUNC if truncate else 0), 0o644)
        except OSError as exc:
            self.log_error = str(exc)
            self._t_reopen = time.monotonic() + self.REOPEN_S
            return None

    def _read(self) -> None:
        try:
            while chunk := os.read(self._fd, 1 << 16):
                with self._lock:
                    self._tail = (self._tail + chunk)[-TAIL_BYTES:]
                self._write(chunk)
        finally:
            os.close(self._fd)
            if self._log is not None:
                os.close(self._log)

    def _write(self, chunk: bytes) -> None:
        if self._log is None and time.monotonic() >= self._t_reopen:
            self._log = self._open()
        if self._log is not None and self.unsaid_bytes and self._put(self._mark()):
            self.unsaid_bytes = 0
        if self._log is None or not self._put(chunk):
            self.lost_bytes += len(chunk)  # what _put wrote of it before the error aside
            self.unsaid_bytes += len(chunk)

    def _mark(self) -> bytes:
        why = f"{LOST_MARK} here: {self.unsaid_bytes} bytes of output the log could not take"
        return f"\n{why} ({self.log_error})\n".encode()

    def _put(self, data: bytes) -> bool:
        """All of it in the log, or False."""
        view = memoryview(data)
        assert self._log is not None
        while view:
            try:
                view = view[os.write(self._log, view) :]
            except OSError as exc:
                self.log_error = str(exc)
                return False
        return True

    def tail(self) -> str:
        with self._lock:
            data = self._tail
        text = data.decode(errors="replace")
        if len(data) == TAIL_BYTES:  # cut: its first line is part of one
            text = text.partition("\n")[2]
        return text

    def join(self, timeout_s: float) -> None:
        """Until the child's output has ended (it and whatever it started with the
        pipe have exited), at most ``timeout_s``."""
        self._thread.join(timeout_s)


@dataclass
class Proc:
    name: str
    argv: list[str]
    popen: subprocess.Popen[bytes]
    log_path: Path
    output: Output | None = None  # with ProcessGroup's capture

    def log_tail(self, lines: int = 15, this_run: bool = False) -> str:
        """The last lines of the log; ``this_run``: only what the current (or last)
        process printed, none from before a restart (captured, from memory: what the
        log could not take too)."""
        if this_run and self.output is not None:
            return "\n".join(self.output.tail().splitlines()[-lines:])
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        out = text.splitlines()
        if this_run:
            marks = [i for i, line in enumerate(out) if line.startswith(RESTART_MARK)]
            out = out[marks[-1] + 1 :] if marks else out
        return "\n".join(out[-lines:])


class ProcessGroup:
    """Each process logs to DIR/<name>.log; ``stop`` sends SIGTERM, then SIGKILL late.

    With ``own_session`` every child is the leader of its own session: a Ctrl-C at the
    terminal then reaches only the owner of the group, which stops the children in its
    order, instead of all of them at once. With ``die_with_owner`` a ``liveris`` child
    gets SIGTERM from the kernel when the owner dies (``die_with_owner()``), even by
    SIGKILL; the kernel sends it when the thread that started the child ends, so the
    owner starts them all from one thread that lives as long as they do, and no
    ``wrapper`` may stand between them. With ``capture`` each child's output goes
    through a pipe the owner reads (``Output``): the owner has the end of it in memory
    when the log cannot take it."""

    def __init__(
        self,
        log_dir: str | Path,
        own_session: bool = False,
        die_with_owner: bool = False,
        capture: bool = False,
    ) -> None:
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.procs: list[Proc] = []
        self.own_session = own_session
        self.die_with_owner = die_with_owner
        self.capture = capture
        # by name: bytes of output lost and said in no mark yet, and why
        self._unsaid: dict[str, tuple[int, str | None]] = {}

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(
        self,
        name: str,
        *args: str,
        file_size_limit: int | None = None,
        wrapper: Sequence[str] = (),
    ) -> Proc:
        """``liveris ARGS`` as a process; ``file_size_limit`` (bytes, RLIMIT_FSIZE) makes
        a write past it fail with EFBIG, as a full disk would, and needs no privileges.
        ``wrapper`` goes before the command and must exec it (``ip netns exec NS``)."""
        # -P: the working directory is not put on the path, so a folder there named
        # schemas/ (liveris schema --out schemas/json makes one) cannot stand in for ours
        argv = [*wrapper, sys.executable, "-P", "-m", "liveris", *args]
        if file_size_limit is not None:
            argv = [*wrapper, sys.executable, "-P", "-c", _LIMITED, str(file_size_limit), *args]
        proc = self._spawn(name, argv, "wb")
        self.procs.append(proc)
        return proc

    def restart(self, proc: Proc) -> Proc:
        """Start a process that has exited again, in its place in the stop order; its
        log is appended to, so that what it printed before it died is kept."""
        if proc.popen.poll() is None:
            raise ValueError(f"{proc.name} is still running")
        # A full disk loses the mark, not the restart: the service's log is on it too.
        # What the log lost of the runs before is said in the next mark that is written.
        mark = f"{RESTART_MARK} after exit code {proc.popen.returncode}"
        lost, why = self._unsaid.pop(proc.name, (0, None))
        if proc.output is not None and proc.output.unsaid_bytes:
            lost, why = lost + proc.output.unsaid_bytes, proc.output.log_error
        if lost:
            mark += f"; {lost} bytes of its output not in this log ({why})"
            self._unsaid[proc.name] = (lost, why)
        with contextlib.suppress(OSError), open(proc.log_path, "ab") as log:
            log.write(f"{mark}\n".encode())
            log.flush()
            self._unsaid.pop(proc.name, None)
        new = self._spawn(proc.name, proc.argv, "ab")
        self.procs[self.procs.index(proc)] = new
        return new

    def _spawn(self, name: str, argv: list[str], log_mode: str) -> Proc:
        log_path = self.log_dir / f"{name}.log"
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        if self.die_with_owner:
            env[DIE_WITH_ENV] = str(os.getpid())
        if self.capture:
            read_fd, write_fd = os.pipe()
            with contextlib.suppress(OSError):  # a larger pipe: slack for a flood
                fcntl.fcntl(read_fd, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
            try:
                popen = subprocess.Popen(
                    argv,
                    stdout=write_fd,
                    stderr=write_fd,
                    env=env,
                    start_new_session=self.own_session,
                )
            except BaseException:
                os.close(read_fd)
                raise
            finally:
                os.close(write_fd)  # the child's alone: its exit is the pipe's end
            return Proc(name, argv, popen, log_path, Output(read_fd, log_path, log_mode))
        log = open(log_path, log_mode)  # noqa: SIM115 - owned by the child from here on
        popen = subprocess.Popen(
            argv,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=self.own_session,
        )
        log.close()
        return Proc(name, argv, popen, log_path)

    def dead(self) -> list[Proc]:
        return [p for p in self.procs if p.popen.poll() is not None]

    def wait_up(
        self,
        session: zenoh.Session,
        bus: BusOptions,
        names: Iterable[str] | None = None,
        timeout_s: float = 30.0,
    ) -> str | None:
        """Wait until the named processes (by default every one started) show their
        liveliness tokens, their subscriptions then in place; returns why not (one died,
        or the deadline passed), or None."""
        from liveris.kernel.service import wait_alive

        deadline = time.monotonic() + timeout_s
        missing = list(names if names is not None else (p.name for p in self.procs))
        while missing:
            if dead := self.dead():
                return f"{', '.join(p.name for p in dead)} died"
            if time.monotonic() > deadline:
                return f"{', '.join(missing)} did not come up within {timeout_s:.0f} s"
            missing = wait_alive(session, bus, missing, 0.5)
        return None

    def stop(self, timeout_s: float = 5.0, only: list[Proc] | None = None) -> dict[str, int]:
        """SIGTERM in reverse start order; returns each exit code (-9 when killed).

        A process still running at the deadline first gets SIGUSR1, on which liveris
        prints every thread's stack into its log, then SIGKILL."""
        targets = list(reversed(only or self.procs))
        for p in targets:
            if p.popen.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    p.popen.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        codes = {}
        for p in targets:
            try:
                codes[p.name] = p.popen.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    p.popen.send_signal(signal.SIGUSR1)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.popen.wait(1.0)
                p.popen.kill()
                codes[p.name] = p.popen.wait()
        for p in targets:  # the last of what each printed, into its log
            if p.output is not None:
                p.output.join(1.0)
        return codes

    def log_tails(self, lines: int = 40) -> str:
        """Every process's last log lines, for a failing test's message."""
        return "\n".join(f"--- {p.name}\n{p.log_tail(lines)}" for p in self.procs)
