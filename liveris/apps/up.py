"""``liveris up``: the services of compose.yaml as local processes, for machines
without Docker; the file is read as liveris.apps.compose reads it (container paths
mapped back, ``${VAR:-default}`` expanded, the eclipse/zenoh router as ``liveris
router``).

Like compose's ``restart: unless-stopped`` it restarts a service that died, with
back-off, and keeps the others running; a service that keeps dying is marked failed and
tried again less often, and never stops the others (docs/deployment.md)."""

from __future__ import annotations

import contextlib
import fcntl
import io
import json
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from liveris.apps.compose import load_compose, local_argv, selected
from liveris.apps.registry import SERVICES, parse_args, spec_of, topology
from liveris.errors import LiverisError, UsageError
from liveris.kernel.config import MAX_SECONDS, file_in_the_way, is_file, require_positive
from liveris.kernel.declare import ToolSpec, setting
from liveris.kernel.procs import Proc, ProcessGroup
from liveris.kernel.runner import one_line, prepare

# The RIS board keeps its last pattern while no driver runs, a pattern chosen for a pose
# the drone has since left: whatever drives the board restarts without back-off the
# first time.
DRIVES_THE_BOARD = frozenset({"ris-driver", "chain"})
LOG_TAIL_LINES = 3
STATE_FILE = "up-state.json"  # in the log folder: what `liveris status` shows of up
# In the log folder too: locked (flock) by the up that runs on it, for its life, and
# holding its pid. The kernel drops the lock when up ends, however it ends.
LOCK_FILE = "up.lock"
# `liveris status` takes the lock shared for an instant to see whether an up holds it;
# an up starting at that instant tries again for this long before it refuses.
LOCK_RETRY_S = 0.5
MAX_STATE_BYTES = 1 << 20  # a state is a few hundred bytes a service
MAX_TEXT_CHARS = 256  # a name or an exit in the state file
SERVICE_STATES = ("running", "restarting", "stopped")


def stop_signals() -> list[int]:
    """Every signal whose default action would end up (and leave its services, in
    sessions of their own, running): each one makes it stop them in order instead.
    Not the faults (SIGSEGV, SIGBUS, SIGFPE, SIGILL, SIGABRT, SIGTRAP, SIGSYS), which
    no Python handler can recover from; not SIGUSR1, on which up prints its stacks as
    every liveris process does (liveris.kernel.runner.guarded); not SIGPIPE and
    SIGXFSZ, which Python ignores. SIGKILL cannot be caught: the services then get
    SIGTERM from the kernel (liveris.kernel.procs, die_with_owner)."""
    names = ("SIGINT", "SIGTERM", "SIGHUP", "SIGQUIT", "SIGUSR2", "SIGALRM", "SIGVTALRM")
    names += ("SIGPROF", "SIGXCPU", "SIGIO", "SIGPWR", "SIGSTKFLT")
    out: list[int] = [getattr(signal, n) for n in names if hasattr(signal, n)]
    if hasattr(signal, "SIGRTMIN"):  # real-time signals end a process too
        out += range(signal.SIGRTMIN, signal.SIGRTMAX + 1)
    return out


def start_order(plan: list[tuple[str, list[str]]]) -> list[tuple[str, list[str]]]:
    """The router, the recorder, then every consumer before the services that feed it:
    nothing a service publishes at start is lost for want of a subscriber, and stopping
    in the reverse order lets the recorder take the last of everything."""
    graph = topology()
    publisher: dict[str, str] = {}  # the first (single-service) publisher of each key
    for verb, (outs, _) in graph.items():
        for k in outs:
            publisher.setdefault(k, verb)

    def depth(verb: str) -> int:  # hops from the flight controller
        ins = [k for k in graph.get(verb, ((), ()))[1] if k in publisher]
        return 1 + max((depth(publisher[k]) for k in ins if publisher[k] != verb), default=-1)

    def rank(item: tuple[str, list[str]]) -> tuple[int, int]:
        verb = item[1][0]
        if verb == "router":
            return (0, 0)
        if verb == "recorder":
            return (1, 0)
        return (2, -depth(verb))

    return sorted(plan, key=rank)  # stable: file order among equals


def check_command(name: str, argv: list[str]) -> None:
    """The service's arguments parsed, and its settings and bus options read from them
    and its config file, as the service will: a bad one is one line before anything
    starts (not five restarts of a service that exits at once). Nothing is opened."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            args = parse_args(argv)
    except SystemExit:
        lines = err.getvalue().strip().splitlines()
        raise UsageError(f"{name}: {lines[-1] if lines else argv}") from None
    try:
        if args.command in SERVICES:
            # a table no service reads included; the router's configuration file too
            prepare(spec_of(args.command), args)
    except LiverisError as exc:
        raise UsageError(f"{name}: {exc}") from None


@dataclass(frozen=True, slots=True)
class Restart:
    """What the policy says of a service that died: start it again in ``delay_s``; and
    whether it is failed (then up says so, and ``liveris status`` shows it)."""

    delay_s: float
    failed: bool


@dataclass(frozen=True, slots=True)
class RestartPolicy:
    """When a service that died starts again. The back-off doubles from
    ``first_backoff_s`` to ``max_backoff_s`` with each restart within the last
    ``window_s``; more than ``max_restarts`` of them mark the service failed, and a
    failed one is tried again every ``failed_retry_s`` until a run of it lasts
    ``window_s``. Nothing here stops a service: one that keeps dying never takes the
    critical path or the recorder down with it (docs/deployment.md)."""

    max_restarts: int = 5
    window_s: float = 60.0
    first_backoff_s: float = 0.5
    max_backoff_s: float = 8.0
    failed_retry_s: float = 30.0

    def __post_init__(self) -> None:
        if self.max_restarts < 0:
            raise UsageError(f"max restarts: must be >= 0, got {self.max_restarts}")
        if not self.window_s > 0:
            raise UsageError(f"restart window: must be > 0 s, got {self.window_s}")
        if not 0 <= self.first_backoff_s <= self.max_backoff_s:
            raise UsageError("back-off: need 0 <= first <= max")
        if not self.failed_retry_s > 0:  # 0 would start a failed service in a spin
            raise UsageError(f"failed retry: must be > 0 s, got {self.failed_retry_s}")

    def recent(self, t_restarts_ns: Sequence[int], t_now_ns: int) -> int:
        """The restarts within the window."""
        window_ns = int(self.window_s * 1e9)
        return sum(1 for t in t_restarts_ns if t_now_ns - t < window_ns)

    def failed(self, t_restarts_ns: Sequence[int], t_now_ns: int, was_failed: bool) -> bool:
        """A service is failed from its ``max_restarts + 1``-th restart within the
        window until no restart is within it: its last run has lasted ``window_s``
        (asked when it dies, and while it runs)."""
        recent = self.recent(t_restarts_ns, t_now_ns)
        return recent > 0 if was_failed else recent >= self.max_restarts

    def next_restart(
        self, t_restarts_ns: Sequence[int], t_now_ns: int, immediate: bool, was_failed: bool
    ) -> Restart:
        """For a service restarted at these times that died at ``t_now_ns``.
        ``immediate``: no back-off the first time."""
        if self.failed(t_restarts_ns, t_now_ns, was_failed):
            return Restart(self.failed_retry_s, True)
        recent = self.recent(t_restarts_ns, t_now_ns)
        backoffs = recent - 1 if immediate else recent  # back-offs served already
        if backoffs < 0:
            return Restart(0.0, False)
        return Restart(min(self.first_backoff_s * 2.0**backoffs, self.max_backoff_s), False)


def _exit_text(proc: Proc) -> str:
    code = proc.popen.returncode
    if code is not None and code < 0:
        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-code).name}"
    return f"exit code {code}"


def _log_line(proc: Proc) -> str:
    """The end of what a service printed, on one line: from up's memory of it, so a
    log on a full disk (the default runs/up-logs shares one with the recordings)
    still has its say."""
    lines = [ln.strip() for ln in proc.log_tail(20, this_run=True).splitlines() if ln.strip()]
    tail = one_line(" | ".join(lines[-LOG_TAIL_LINES:])[-400:]) or "(empty)"
    out = proc.output
    if out is not None and out.lost_bytes:
        lost = f"{out.lost_bytes} B of it not in {proc.log_path}: {out.log_error}"
        return f"its output ends: {tail} ({lost})"
    return f"log {proc.log_path} ends: {tail}"


@dataclass(slots=True)
class Child:
    """What up knows of one service across its runs (times monotonic, ns)."""

    name: str
    command: str  # its liveris verb
    proc: Proc
    t_started_ns: int = 0
    t_restarts_ns: list[int] = field(default_factory=list)  # those within the window
    restarts: int = 0
    failed: bool = False
    last_exit: str | None = None
    t_last_exit_ns: int | None = None
    t_due_ns: int | None = None  # a restart is pending

    def state(self) -> str:
        if self.t_due_ns is not None:
            return "restarting"
        return "running" if self.proc.popen.poll() is None else "stopped"


class Supervisor:
    """Starts the plan, restarts what dies, stops everything in reverse start order on
    a stop signal, and nothing else stops a service. Each child has a thread blocked in
    its wait(), so a death is seen the moment it happens; deaths, signals and restart
    deadlines all arrive through one queue (SimpleQueue: safe to put from a signal
    handler). What it knows of each child is in ``<logs>/up-state.json`` (``state``).
    ``run`` is called from the main thread, which alone receives signals and starts
    every child: the kernel's SIGTERM to the children (die_with_owner) follows the
    thread that started them."""

    def __init__(
        self, group: ProcessGroup, policy: RestartPolicy, err: TextIO = sys.stderr
    ) -> None:
        self.group = group
        self.policy = policy
        self.err = err
        self.events: queue.SimpleQueue[Proc | int] = queue.SimpleQueue()
        self.children: dict[str, Child] = {}
        self.state_path = group.log_dir / STATE_FILE
        self._state_error: str | None = None  # said once, until a write works again
        # monotonic -> wall clock, taken once: the same start is the same in every write
        self._wall_offset_ns = time.time_ns() - time.monotonic_ns()

    def _say(self, text: str) -> None:
        # stderr in a file on the full disk, or a terminal gone: the line is lost, and
        # the services go on
        with contextlib.suppress(OSError, ValueError):
            print(f"up: {text}", file=self.err, flush=True)

    def _watch(self, child: Child, proc: Proc) -> None:
        child.proc = proc
        child.t_started_ns = time.monotonic_ns()

        def wait() -> None:
            proc.popen.wait()
            if proc.output is not None:  # its last words read, for the line of its death
                proc.output.join(1.0)
            self.events.put(proc)

        threading.Thread(target=wait, name=f"watch-{proc.name}", daemon=True).start()

    def run(self, plan: list[tuple[str, list[str]]]) -> int:
        for sig in stop_signals():
            signal.signal(sig, lambda signum, _frame: self.events.put(signum))
        try:
            self.start(plan)
            self.loop()
        finally:
            self.stop()
        return 0

    def start(self, plan: list[tuple[str, list[str]]]) -> None:
        for name, argv in plan:
            proc = self.group.start(name, *argv)
            self.children[name] = child = Child(name, argv[0], proc)
            self._watch(child, proc)
        self._write_state()

    def stop(self) -> None:
        for p in reversed(self.group.procs):  # one at a time: sources first, recorder last
            self.group.stop(only=[p])
        with contextlib.suppress(OSError):
            self.state_path.unlink(missing_ok=True)  # nothing of up's runs any more

    def loop(self) -> None:
        """Until a stop signal (its number put in ``events``)."""
        while True:
            deadlines = [
                t for c in self.children.values() if (t := self._deadline_ns(c)) is not None
            ]
            timeout_s = None
            if deadlines:
                timeout_s = max(0.0, (min(deadlines) - time.monotonic_ns()) / 1e9)
            try:
                event = self.events.get(timeout=timeout_s)
            except queue.Empty:
                event = None
            if isinstance(event, int):
                with contextlib.suppress(ValueError):
                    event = signal.Signals(event).name
                self._say(f"{event} received: the services stop one by one, the recorder last")
                return
            now_ns = time.monotonic_ns()
            if isinstance(event, Proc):
                self._died(self.children[event.name], event, now_ns)
            for child in self.children.values():
                if child.t_due_ns is not None and child.t_due_ns <= now_ns:
                    self._restart(child, now_ns)
                elif child.failed and child.t_due_ns is None:
                    self._maybe_well(child, now_ns)
            self._write_state()

    def _restart(self, child: Child, now_ns: int) -> None:
        try:
            proc = self.group.restart(child.proc)
        except OSError as exc:  # out of processes or files: not the end of up
            retry_s = self.policy.failed_retry_s
            self._say(f"cannot restart {child.name}: {exc}; trying again in {retry_s:g} s")
            child.t_due_ns = now_ns + int(retry_s * 1e9)
            return
        child.t_due_ns = None
        child.t_restarts_ns.append(now_ns)
        child.restarts += 1
        self._watch(child, proc)

    def _maybe_well(self, child: Child, now_ns: int) -> None:
        """A failed service that has run the window since its last restart is well."""
        if child.proc.popen.poll() is None and not self.policy.failed(
            child.t_restarts_ns, now_ns, was_failed=True
        ):
            child.failed = False
            self._say(
                f"{child.name} has run {self.policy.window_s:g} s since its last restart: "
                "no longer failed"
            )

    def _deadline_ns(self, child: Child) -> int | None:
        """When the loop must look at this child again: its restart, or the end of the
        window of a failed one that runs."""
        if child.t_due_ns is not None:
            return child.t_due_ns
        if child.failed and child.t_restarts_ns:
            return max(child.t_restarts_ns) + int(self.policy.window_s * 1e9)
        return None

    def _died(self, child: Child, proc: Proc, now_ns: int) -> None:
        """Say so, and schedule its restart."""
        ran_s = (now_ns - child.t_started_ns) / 1e9
        exit_text = _exit_text(proc)
        what = f"{proc.name} (pid {proc.popen.pid}) stopped, {exit_text}, after {ran_s:.1f} s"
        window_ns = int(self.policy.window_s * 1e9)
        child.t_restarts_ns = [t for t in child.t_restarts_ns if now_ns - t < window_ns]
        # A recorder restarts too: it never writes over a file (a taken --out becomes
        # <stem>-2, a folder gets a new flight-<time>.mcap).
        restart = self.policy.next_restart(
            child.t_restarts_ns, now_ns, child.command in DRIVES_THE_BOARD, child.failed
        )
        when = "now" if restart.delay_s == 0 else f"in {restart.delay_s:g} s"
        p = self.policy
        if restart.failed and not child.failed:
            self._say(
                f"{what}; {len(child.t_restarts_ns)} restarts within {p.window_s:g} s: marked "
                f"failed, tried again every {p.failed_retry_s:g} s, the others run on; "
                f"{_log_line(proc)}"
            )
        elif restart.failed:
            self._say(f"{what}; failed, trying again {when}; {_log_line(proc)}")
        else:
            self._say(f"{what}; restarting it {when}; {_log_line(proc)}")
        child.failed = restart.failed
        child.last_exit = exit_text
        child.t_last_exit_ns = now_ns
        child.t_due_ns = now_ns + int(restart.delay_s * 1e9)

    def state(self) -> dict[str, Any]:
        """What ``liveris status`` shows of up: each service's state, restarts and
        last exit; times are wall-clock ns, for another process to compare."""

        def wall(t_ns: int | None) -> int | None:
            return None if t_ns is None else t_ns + self._wall_offset_ns

        services = []
        for c in self.children.values():
            state = c.state()
            services.append(
                {
                    "name": c.name,
                    "command": c.command,
                    "state": state,
                    "failed": c.failed,
                    "pid": c.proc.popen.pid if state == "running" else None,
                    "restarts": c.restarts,
                    "last_exit": c.last_exit,
                    "t_last_exit_ns": wall(c.t_last_exit_ns),
                    "t_started_ns": wall(c.t_started_ns),
                    "t_next_start_ns": wall(c.t_due_ns),
                }
            )
        return {"up_pid": os.getpid(), "t_ns": time.time_ns(), "services": services}

    def _write_state(self) -> None:
        """Replaced whole (a reader never sees half of it); a disk that is full or gone
        is said once and never stops up."""
        tmp = self.state_path.with_name(f".{STATE_FILE}.tmp")
        try:
            tmp.write_text(json.dumps(self.state()) + "\n")
            os.replace(tmp, self.state_path)
        except OSError as exc:
            if self._state_error is None:
                self._say(f"cannot write {self.state_path} (liveris status uses it): {exc}")
            self._state_error = str(exc)
            with contextlib.suppress(OSError):
                tmp.unlink(missing_ok=True)
            return
        self._state_error = None


def take_log_folder(log_dir: Path, names: Iterable[str]) -> int:
    """The log folder, before anything starts: made, locked for this up's life (the fd
    of its lock, which the kernel releases when up ends, however it ends), each
    service's log made, a killed up's state removed. A folder that cannot be made or
    written in (read-only, out of inodes, a path under /proc) is a UsageError, and so
    is one another up runs on (its services would be started twice: two recorders, a
    router whose port is taken), named by its pid. A disk with no byte free is no
    reason to stop the flight: up runs, and keeps what the logs cannot take in memory
    (liveris.kernel.procs, capture)."""
    where = f"--logs {log_dir}"
    try:
        log_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(log_dir / LOCK_FILE, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError as exc:
        raise UsageError(f"{where}: cannot write in it: {exc.strerror or exc}") from None
    deadline = time.monotonic() + LOCK_RETRY_S
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            if time.monotonic() > deadline:
                pid = _pid_in(fd)
                os.close(fd)
                raise UsageError(
                    f"{where}: another liveris up runs on it (pid {pid or '?'}): stop it, "
                    "or give this one a --logs of its own"
                ) from None
            time.sleep(0.01)
    try:
        with contextlib.suppress(OSError):  # no byte free: the pid unsaid, the lock held
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
        for name in names:  # each an inode: out of them, nothing starts
            with open(log_dir / f"{name}.log", "ab"):
                pass
        (log_dir / STATE_FILE).unlink(missing_ok=True)  # what a killed up left
    except OSError as exc:
        os.close(fd)
        raise UsageError(f"{where}: cannot write in it: {exc.strerror or exc}") from None
    return fd


def _pid_in(fd: int) -> int | None:
    """The pid a lock file holds, if it holds one."""
    with contextlib.suppress(OSError, ValueError):
        text = os.pread(fd, 32, 0).decode().strip()
        pid = int(text)
        return pid if 0 < pid < 2**31 else None
    return None


def up_holds(log_dir: Path) -> tuple[bool | None, int | None]:
    """Whether a liveris up runs on this log folder: whether its lock is held (taken
    shared for an instant, which fails while an up holds it), and the pid the lock
    file names; None when it cannot be told (the lock file unreadable)."""
    try:
        fd = os.open(log_dir / LOCK_FILE, os.O_RDONLY | os.O_CLOEXEC)
    except FileNotFoundError:
        return False, None
    except OSError:
        return None, None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True, _pid_in(fd)
    except OSError:
        return None, None
    finally:
        os.close(fd)  # and with it the shared lock, when taken
    return False, None


def _why_not_a_state(doc: object) -> str | None:
    """Why a document is not a state ``Supervisor.state`` writes, or None: every field
    of it is checked, as a message's are (a hostile or damaged file must neither crash
    ``liveris status`` nor say what is not so)."""

    def pid(v: object) -> bool:
        return type(v) is int and 0 < v < 2**31

    def time_ns(v: object) -> bool:
        return v is None or (type(v) is int and 0 <= v < 2**63)

    def text(v: object, optional: bool = False) -> bool:
        return (optional and v is None) or (type(v) is str and 0 < len(v) <= MAX_TEXT_CHARS)

    fields: dict[str, Callable[[object], bool]] = {
        "name": text,
        "command": text,
        "state": lambda v: type(v) is str and v in SERVICE_STATES,
        "failed": lambda v: type(v) is bool,
        "pid": lambda v: v is None or pid(v),
        "restarts": lambda v: type(v) is int and 0 <= v < 2**63,
        "last_exit": lambda v: text(v, optional=True),
        "t_last_exit_ns": time_ns,
        "t_started_ns": time_ns,
        "t_next_start_ns": time_ns,
    }
    if not isinstance(doc, dict):
        return "not an object"
    if not pid(doc.get("up_pid")):
        return "up_pid: not a pid"
    if doc.get("t_ns") is None or not time_ns(doc.get("t_ns")):
        return "t_ns: not a time in ns"
    services = doc.get("services")
    if not isinstance(services, list):
        return "services: not a list"
    for i, entry in enumerate(services):
        if not isinstance(entry, dict):
            return f"services[{i}]: not an object"
        for key, ok in fields.items():
            if not ok(entry.get(key)):
                return f"services[{i}].{key}: not what up writes"
    return None


def read_state(log_dir: Path) -> dict[str, Any] | None:
    """The state a ``liveris up`` keeps in its log folder, with ``running``: whether
    that up still runs (it holds the folder's lock; killed, it leaves the file behind,
    and its pid may be another process's by now); None without one. A file that is
    not one is a UsageError."""
    path = log_dir / STATE_FILE
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_STATE_BYTES + 1)
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise UsageError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    if len(data) > MAX_STATE_BYTES:
        raise UsageError(f"{path}: not a state of liveris up (larger than {MAX_STATE_BYTES} B)")
    try:
        doc = json.loads(data)
    except (ValueError, RecursionError):
        raise UsageError(f"{path}: not a state of liveris up (not JSON)") from None
    if (why := _why_not_a_state(doc)) is not None:
        raise UsageError(f"{path}: not a state of liveris up ({why})")
    held, holder = up_holds(log_dir)
    if held is None:  # the lock unreadable (another user's up): its pid is all there is
        doc["running"] = _pid_alive(doc["up_pid"])
    else:  # held by the up that wrote the state (a new one replaces it at its start)
        doc["running"] = held and holder in (None, doc["up_pid"])
    doc["path"] = str(path)
    return doc


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's: it runs
        return True
    return True


def run_up(
    path: Path,
    profiles: Sequence[str],
    dry_run: bool,
    log_dir: Path,
    policy: RestartPolicy | None = None,
) -> int:
    doc = load_compose(path)
    env = dict(os.environ)
    services = selected(doc, *profiles)
    if not services:
        raise UsageError(f"no service in profile {', '.join(profiles)}")
    plan = start_order([(n, local_argv(n, services[n], path.parent, env)) for n in services])
    for name, argv in plan:
        print(f"{name}: liveris {' '.join(argv)}")
    for name, argv in plan:
        check_command(name, argv)
    if dry_run:
        return 0
    lock = take_log_folder(log_dir, [name for name, _ in plan])
    try:
        with ProcessGroup(log_dir, own_session=True, die_with_owner=True, capture=True) as group:
            return Supervisor(group, policy or RestartPolicy()).run(plan)
    finally:
        os.close(lock)  # last: the services have stopped


@dataclass(frozen=True, slots=True)
class UpSettings:
    file: str = setting("compose.yaml", short="-f", help="the compose file")
    profile: tuple[str, ...] = setting(
        (),
        metavar="PROFILE",
        append=True,
        help="a profile of the file, or all (the default); may be repeated",
    )
    dry_run: bool = setting(False, help="print the commands only")
    logs: str = setting("runs/up-logs", help="folder for each service's log")
    max_restarts: int = setting(
        5,
        help="mark a service failed when it needs more restarts than this within "
        "--restart-window (the others run on)",
    )
    restart_window: float = setting(
        60.0, help="seconds; a failed service that runs this long is no longer failed"
    )
    failed_retry: float = setting(30.0, help="seconds between the tries of a failed service")

    def __post_init__(self) -> None:
        if self.max_restarts < 0:
            raise ValueError(f"max_restarts: must be >= 0, got {self.max_restarts}")
        # 0 would start a failed service in a spin, or never forgive one
        require_positive(self, "restart_window", "failed_retry", at_most=MAX_SECONDS)


def up(settings: UpSettings) -> int:
    path = Path(settings.file)
    if not is_file(path):
        raise UsageError(f"no such file: {path}")
    # By name at each run: tests/support/up.py scales the policy's timings down.
    policy = RestartPolicy(
        max_restarts=settings.max_restarts,
        window_s=settings.restart_window,
        failed_retry_s=settings.failed_retry,
    )
    logs = Path(settings.logs)
    # made only once every service is checked; a file in the way is said before
    if (in_the_way := file_in_the_way(logs)) is not None:
        raise UsageError(f"--logs {logs}: {in_the_way} is a file, not a folder")
    return run_up(path, settings.profile or ["all"], settings.dry_run, logs, policy)


UP = ToolSpec(
    verb="up",
    summary="the services of compose.yaml as local processes (no Docker)",
    description="The services of compose.yaml's profiles as local processes, for "
    "machines without Docker: each command checked before anything starts, started in "
    "an order that loses nothing, restarted when it dies; one that keeps dying is "
    "marked failed and tried again less often, and never stops the others "
    "(docs/deployment.md).",
    settings=UpSettings,
    run=up,
)
