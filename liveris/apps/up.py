"""``liveris up``: the services of compose.yaml as local processes, for machines
without Docker. Container paths are mapped back through the file's volumes and
devices, ``${VAR:-default}`` is expanded, and the eclipse/zenoh router becomes
``liveris router`` with the same configuration file.

Like compose's ``restart: unless-stopped`` it restarts a service that died, with
back-off, and keeps the others running; unlike compose it gives up on a service that
keeps dying (docs/deployment.md)."""

from __future__ import annotations

import contextlib
import io
import os
import queue
import re
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from liveris.errors import LiverisError, UsageError
from liveris.kernel.procs import Proc, ProcessGroup

_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::([-?])([^}]*))?\}")
MAX_VALUE_CHARS = 4096  # no path, image name or argument of a service is longer

# The RIS board keeps its last pattern while no driver runs, a pattern chosen for a pose
# the drone has since left: whatever drives the board restarts without back-off the
# first time.
DRIVES_THE_BOARD = frozenset({"ris-driver", "chain"})
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
LOG_TAIL_LINES = 3


def expand(text: str, env: dict[str, str]) -> str:
    """compose's ${VAR}, ${VAR:-default} and ${VAR:?message} (an error when unset)."""

    def one(m: re.Match[str]) -> str:
        name, op, arg = m.group(1), m.group(2), m.group(3) or ""
        value = env.get(name)
        if value:
            return value
        if op == "?":
            raise UsageError(f"{name}: {arg or 'must be set'}")
        return arg if op == "-" else ""

    out = _VAR.sub(one, text)
    if "${" in out:
        raise UsageError(f"cannot expand {text!r}: an unterminated or unknown ${{...}}")
    return out


def load_compose(path: Path) -> dict[str, Any]:
    import yaml

    try:
        with open(path, encoding="utf-8") as f:
            doc = yaml.safe_load(f)
    except yaml.YAMLError as exc:
        raise UsageError(f"{path}: not valid YAML ({' '.join(str(exc).split())})") from None
    except UnicodeDecodeError as exc:
        raise UsageError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except RecursionError:
        raise UsageError(f"{path}: nested too deep to be a compose file") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("services"), dict):
        raise UsageError(f"{path}: not a compose file (no services)")
    for name, svc in doc["services"].items():
        _check_service(path, name, svc)
    return doc


def _check_service(path: Path, name: object, svc: object) -> None:
    """The shapes this module reads, so that a wrong one is one line, not a traceback."""
    where = f"{path}: service {name!r}"
    if not isinstance(svc, dict):
        raise UsageError(f"{where}: expected a mapping, got {type(svc).__name__}")
    for key in ("command", "volumes", "devices", "profiles"):
        value = svc.get(key)
        if value is not None and not isinstance(value, list):
            raise UsageError(f"{where}: {key} must be a list, got {type(value).__name__}")

    def plain(key: str, value: object) -> None:
        # Checked before anything is turned into text: str() of a YAML alias bomb (a few
        # hundred bytes of anchors) never ends.
        if isinstance(value, dict | list) or len(str(value)) > MAX_VALUE_CHARS:
            raise UsageError(f"{where}: {key} must hold short plain values")

    for key in ("command", "profiles", "devices"):
        for item in svc.get(key) or []:
            plain(key, item)
    for item in svc.get("volumes") or []:
        for value in item.values() if isinstance(item, dict) else [item]:
            plain("volumes", value)
    if "image" in svc:
        plain("image", svc["image"])


def mounts(
    name: str, svc: dict[str, Any], base: Path, env: dict[str, str]
) -> list[tuple[str, str]]:
    """(container path, host path) for volumes and devices, longest container path first;
    a relative host path is relative to the compose file's folder, as in compose."""
    out = []
    for entry in [*svc.get("volumes", []), *svc.get("devices", [])]:
        if isinstance(entry, dict):  # the long syntax
            host = expand(str(entry.get("source", "")), env)
            container = expand(str(entry.get("target", "")), env)
        else:
            host, _, rest = expand(str(entry), env).partition(":")
            container = rest.split(":")[0]
        if not host or not container:
            raise UsageError(f"{name}: cannot read the mount {entry!r}")
        if not host.startswith(("/", ".", "~")):  # compose's rule, so no guessing here
            raise UsageError(
                f"{name}: {host!r} is a named volume to compose; give a path (/…, ./… or ~/…)"
            )
        host = os.path.expanduser(host)
        host_path = host if host.startswith("/") else str((base / host).resolve())
        out.append((container, host_path))
    return sorted(out, key=lambda m: -len(m[0]))


def local_argv(name: str, svc: dict[str, Any], base: Path, env: dict[str, str]) -> list[str]:
    """The liveris arguments that run this compose service here."""
    mapped = mounts(name, svc, base, env)

    def host(arg: str) -> str:
        for container, host_path in mapped:
            if arg == container or arg.startswith(container + "/"):
                return host_path + arg[len(container) :]
        return arg

    command = [expand(str(a), env) for a in svc.get("command", [])]
    if str(svc.get("image", "")).startswith("eclipse/zenoh"):
        args = ["router"]
        if "--config" in command:
            at = command.index("--config") + 1
            if at >= len(command):
                raise UsageError(f"{name}: --config without a file in {command}")
            args += ["--zenoh-config", host(command[at])]
        return args
    if len(command) < 2 or command[0] != "liveris":
        raise UsageError(f"{name}: command is not a liveris invocation: {command}")
    return [host(a) for a in command[1:]]


def selected(doc: dict[str, Any], *profiles: str) -> dict[str, dict[str, Any]]:
    """The services compose would start with these profiles (one without profiles
    always); ``all`` is every service."""
    return {
        n: s
        for n, s in doc["services"].items()
        if "all" in profiles or not s.get("profiles") or set(profiles) & set(s["profiles"])
    }


def start_order(plan: list[tuple[str, list[str]]]) -> list[tuple[str, list[str]]]:
    """The router, the recorder, then every consumer before the services that feed it:
    nothing a service publishes at start is lost for want of a subscriber, and stopping
    in the reverse order lets the recorder take the last of everything."""
    from liveris.apps.registry import topology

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
    from liveris.apps.cli import parse_args, router_config, router_file_listen, router_options
    from liveris.apps.registry import SERVICES, spec_of
    from liveris.kernel.runner import prepare

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            args = parse_args(argv)
    except SystemExit:
        lines = err.getvalue().strip().splitlines()
        raise UsageError(f"{name}: {lines[-1] if lines else argv}") from None
    try:
        if args.command == "router":
            options = router_options(args)
            if args.zenoh_config:
                conf = router_config(args.zenoh_config)
                if not args.listen:
                    router_file_listen(options, conf, args.zenoh_config)
        elif args.command in SERVICES:
            prepare(spec_of(args.command), args)  # a table no service reads included
    except LiverisError as exc:
        raise UsageError(f"{name}: {exc}") from None


@dataclass(frozen=True, slots=True)
class RestartPolicy:
    """Back-off that doubles from ``first_backoff_s`` up to ``max_backoff_s``, and more
    than ``max_restarts`` restarts of one service within ``window_s`` is giving up."""

    max_restarts: int = 5
    window_s: float = 60.0
    first_backoff_s: float = 0.5
    max_backoff_s: float = 8.0

    def __post_init__(self) -> None:
        if self.max_restarts < 0:
            raise UsageError(f"max restarts: must be >= 0, got {self.max_restarts}")
        if not self.window_s > 0:
            raise UsageError(f"restart window: must be > 0 s, got {self.window_s}")
        if not 0 <= self.first_backoff_s <= self.max_backoff_s:
            raise UsageError("back-off: need 0 <= first <= max")

    def delay_s(self, t_restarts_ns: Sequence[int], t_now_ns: int, immediate: bool) -> float | None:
        """Seconds to wait before the next restart of a service restarted at these
        times, or None to give up. ``immediate``: no back-off the first time."""
        window_ns = int(self.window_s * 1e9)
        recent = sum(1 for t in t_restarts_ns if t_now_ns - t < window_ns)
        if recent >= self.max_restarts:
            return None
        backoffs = recent - 1 if immediate else recent  # back-offs served already
        if backoffs < 0:
            return 0.0
        return min(self.first_backoff_s * 2.0**backoffs, self.max_backoff_s)


def _exit_text(proc: Proc) -> str:
    code = proc.popen.returncode
    if code is not None and code < 0:
        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-code).name}"
    return f"exit code {code}"


def _log_line(proc: Proc) -> str:
    """The end of a log on one line."""
    lines = [ln.strip() for ln in proc.log_tail(20, this_run=True).splitlines() if ln.strip()]
    tail = " | ".join(lines[-LOG_TAIL_LINES:])[-400:]
    return f"log {proc.log_path} ends: {tail or '(empty)'}"


class Supervisor:
    """Starts the plan, restarts what dies, stops everything in reverse start order on
    a stop signal or when a service keeps dying. Each child has a thread blocked in its
    wait(), so a death is seen the moment it happens; deaths, signals and restart
    deadlines all arrive through one queue (SimpleQueue: safe to put from a signal
    handler)."""

    def __init__(
        self, group: ProcessGroup, policy: RestartPolicy, err: TextIO = sys.stderr
    ) -> None:
        self.group = group
        self.policy = policy
        self.err = err
        self.events: queue.SimpleQueue[Proc | int] = queue.SimpleQueue()
        self.args: dict[str, list[str]] = {}  # each service's liveris arguments
        self.t_restarts_ns: dict[str, list[int]] = {}
        self.t_started_ns: dict[str, int] = {}
        self.due_ns: dict[str, tuple[int, Proc]] = {}  # pending restarts

    def _say(self, text: str) -> None:
        print(f"up: {text}", file=self.err, flush=True)

    def _start(self, proc: Proc) -> None:
        self.t_started_ns[proc.name] = time.monotonic_ns()

        def wait() -> None:
            proc.popen.wait()
            self.events.put(proc)

        threading.Thread(target=wait, name=f"watch-{proc.name}", daemon=True).start()

    def run(self, plan: list[tuple[str, list[str]]]) -> int:
        for sig in STOP_SIGNALS:
            signal.signal(sig, lambda signum, _frame: self.events.put(signum))
        for name, argv in plan:
            self.args[name] = argv
            self._start(self.group.start(name, *argv))
        code = self._loop()
        for p in reversed(self.group.procs):  # one at a time: sources first, recorder last
            self.group.stop(only=[p])
        return code

    def _loop(self) -> int:
        while True:
            timeout_s = None
            if self.due_ns:
                next_ns = min(t for t, _ in self.due_ns.values())
                timeout_s = max(0.0, (next_ns - time.monotonic_ns()) / 1e9)
            try:
                event = self.events.get(timeout=timeout_s)
            except queue.Empty:
                event = None
            if isinstance(event, int):
                return 0
            if isinstance(event, Proc) and not self._schedule_restart(event):
                return 1
            now_ns = time.monotonic_ns()
            for name, (t_due_ns, proc) in list(self.due_ns.items()):
                if t_due_ns <= now_ns:
                    del self.due_ns[name]
                    self.t_restarts_ns.setdefault(name, []).append(now_ns)
                    self._start(self.group.restart(proc))

    def _schedule_restart(self, proc: Proc) -> bool:
        """Schedule the restart of a service that died; False to give up."""
        now_ns = time.monotonic_ns()
        ran_s = (now_ns - self.t_started_ns[proc.name]) / 1e9
        what = (
            f"{proc.name} (pid {proc.popen.pid}) stopped, {_exit_text(proc)}, after {ran_s:.1f} s"
        )
        # A recorder restarts too: it never writes over a file (a taken --out becomes
        # <stem>-2, a folder gets a new flight-<time>.mcap).
        restarts = self.t_restarts_ns.get(proc.name, [])
        delay_s = self.policy.delay_s(restarts, now_ns, self.args[proc.name][0] in DRIVES_THE_BOARD)
        if delay_s is None:
            self._say(
                f"{what}; that would be more than {self.policy.max_restarts} restarts within "
                f"{self.policy.window_s:g} s: giving up, stopping the rest; {_log_line(proc)}"
            )
            return False
        when = "now" if delay_s == 0 else f"in {delay_s:g} s"
        self._say(f"{what}; restarting it {when}; {_log_line(proc)}")
        self.due_ns[proc.name] = (now_ns + int(delay_s * 1e9), proc)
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
    with ProcessGroup(log_dir, own_session=True) as group:
        return Supervisor(group, policy or RestartPolicy()).run(plan)
