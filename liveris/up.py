"""``liveris up``: the services of compose.yaml as local processes, for machines
without Docker. Container paths are mapped back through the file's volumes and
devices, ``${VAR:-default}`` is expanded, and the eclipse/zenoh router becomes
``liveris router`` with the same configuration file."""

from __future__ import annotations

import os
import re
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from liveris.procs import ProcessGroup

_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}")


def expand(text: str, env: dict[str, str]) -> str:
    return _VAR.sub(lambda m: env.get(m.group(1)) or (m.group(2) or ""), text)


def load_compose(path: Path) -> dict[str, Any]:
    import yaml

    with open(path) as f:
        doc = yaml.safe_load(f)
    if not isinstance(doc, dict) or "services" not in doc:
        raise ValueError(f"{path}: not a compose file (no services)")
    return doc


def _mounts(svc: dict[str, Any], base: Path) -> list[tuple[str, str]]:
    """(container path, host path) for volumes and devices, longest container path first."""
    out = []
    for entry in [*svc.get("volumes", []), *svc.get("devices", [])]:
        host, container = entry.split(":")[:2]
        host_path = host if host.startswith("/") else str((base / host).resolve())
        out.append((container, host_path))
    return sorted(out, key=lambda m: -len(m[0]))


def local_argv(name: str, svc: dict[str, Any], base: Path, env: dict[str, str]) -> list[str]:
    """The liveris arguments that run this compose service here."""
    mounts = _mounts(svc, base)

    def host(arg: str) -> str:
        for container, host_path in mounts:
            if arg == container or arg.startswith(container + "/"):
                return host_path + arg[len(container) :]
        return arg

    command = [expand(str(a), env) for a in svc.get("command", [])]
    if str(svc.get("image", "")).startswith("eclipse/zenoh"):
        args = ["router"]
        if "--config" in command:
            args += ["--zenoh-config", host(command[command.index("--config") + 1])]
        return args
    if not command or command[0] != "liveris":
        raise ValueError(f"{name}: command is not a liveris invocation: {command}")
    return [host(a) for a in command[1:]]


def selected(doc: dict[str, Any], profile: str) -> dict[str, dict[str, Any]]:
    return {
        n: s
        for n, s in doc["services"].items()
        if profile == "all" or profile in s.get("profiles", [profile])
    }


def start_order(plan: list[tuple[str, list[str]]]) -> list[tuple[str, list[str]]]:
    """The router, the recorder, then every consumer before the services that feed it:
    nothing a service publishes at start is lost for want of a subscriber, and stopping
    in the reverse order lets the recorder take the last of everything."""
    from schemas import keys

    publisher: dict[str, str] = {}  # the first (single-service) publisher of each key
    for verb, (outs, _) in keys.TOPOLOGY.items():
        for k in outs:
            publisher.setdefault(k, verb)

    def depth(verb: str) -> int:  # hops from the flight controller
        ins = [k for k in keys.TOPOLOGY.get(verb, ((), ()))[1] if k in publisher]
        return 1 + max((depth(publisher[k]) for k in ins if publisher[k] != verb), default=-1)

    def rank(item: tuple[str, list[str]]) -> tuple[int, int]:
        verb = item[1][0]
        if verb == "router":
            return (0, 0)
        if verb == "recorder":
            return (1, 0)
        return (2, -depth(verb))

    return sorted(plan, key=rank)  # stable: file order among equals


def run_up(path: Path, profile: str, dry_run: bool, log_dir: Path) -> int:
    doc = load_compose(path)
    env = dict(os.environ)
    services = selected(doc, profile)
    if not services:
        raise ValueError(f"no service in profile {profile!r}")
    plan = start_order([(n, local_argv(n, services[n], path.parent, env)) for n in services])
    for name, argv in plan:
        print(f"{name}: liveris {' '.join(argv)}")
    if dry_run:
        return 0
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with ProcessGroup(log_dir) as group:
        for name, argv in plan:
            group.start(name, *argv)
        while not stop.wait(0.5):
            dead = group.dead()
            if dead:
                for p in dead:
                    print(
                        f"up: {p.name} exited with {p.popen.returncode}; its log "
                        f"{p.log_path}:\n{p.log_tail(5)}",
                        file=sys.stderr,
                    )
                return 1
        for p in reversed(group.procs):  # one at a time: sources first, recorder last
            group.stop(only=[p])
    return 0
