"""Start one service: its flags, its settings and its bus read once at the edge, then
its process; and the one place that turns a failure into an exit code.

``python -m services.<name>`` runs ``main(SPEC)`` with that service's declaration
alone, so a service process imports the kernel and its own package, nothing of the
analysis, the lab or the apps (docs/layout.md); ``liveris <verb>`` runs the same
``run``, and a tool's declaration (``ToolSpec``) with ``run_tool``."""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import os
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from liveris.errors import LiverisError, UsageError
from liveris.kernel.config import load_toml
from liveris.kernel.declare import ServiceSpec, ToolSpec
from liveris.kernel.logs import init_zenoh_log, setup_logging, zenoh_error_text
from liveris.kernel.options import BusOptions, add_bus_arguments, bus_options

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE, as a shell reports a writer killed by it


def add_process_arguments(p: argparse.ArgumentParser, scheduling: bool = True) -> None:
    p.add_argument("-v", "--verbose", action="store_true")
    if not scheduling:  # the router's: it never had --rt-priority or --nice
        p.set_defaults(rt_priority=None, nice=None)
        return
    p.add_argument(
        "--rt-priority",
        type=_priority,
        metavar="N",
        help="run under SCHED_FIFO at priority N (1-99): real-time scheduling",
    )
    p.add_argument(
        "--nice",
        type=_niceness,
        metavar="N",
        help="run N steps nicer (0-19): yield the CPU to the flight's services on a "
        "shared host (the view's default is 10, the others' 0)",
    )


def _int_within(lo: int, hi: int) -> Callable[[str], int]:
    """argparse type of an int in lo..hi, refused while parsing (so liveris up refuses
    it before it starts anything)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be within {lo}..{hi}, got {value}")
        return value

    return parse


_priority = _int_within(1, 99)  # SCHED_FIFO's
_niceness = _int_within(0, 19)


def add_service_arguments(p: argparse.ArgumentParser, spec: ServiceSpec[Any]) -> None:
    spec.add_arguments(p)
    if spec.own_bus is None:
        add_bus_arguments(p)
    add_process_arguments(p, scheduling=spec.own_bus is None)
    p.set_defaults(zenoh_log=True)


def prepare(spec: ServiceSpec[Any], args: argparse.Namespace) -> tuple[Any, BusOptions]:
    """The settings and the bus options, every value checked: what ``liveris up``
    checks before it starts anything, and what ``run`` starts the service with."""
    if spec.own_bus is not None:  # the router: its flags alone
        settings = spec.load({}, args)
        return settings, spec.own_bus(settings)
    doc = load_toml(args.config)
    settings = spec.load(doc, args)
    bus = bus_options(args, doc, spec.verb, client_with_router=spec.client_with_router)
    return settings, bus


def add_tool_arguments(p: argparse.ArgumentParser, spec: ToolSpec[Any]) -> None:
    if spec.bus_user is not None:
        add_bus_arguments(p)  # first: the usage line as it always was
    spec.add_arguments(p)


def run_tool(spec: ToolSpec[Any], args: argparse.Namespace) -> int:
    """A tool: its settings from its flags, every value checked, and for one on the bus
    its bus options (the flags over ``[zenoh]`` of ``--config``); then its run."""
    settings = spec.load(args)
    if spec.bus_user is None:
        return spec.run(settings)
    # Given a router, ask it: a peer would also scout the LAN by multicast and list
    # another rig's services as if they were this one's.
    doc = load_toml(args.config)
    return spec.run(settings, bus_options(args, doc, spec.bus_user, client_with_router=True))


def run(spec: ServiceSpec[Any], args: argparse.Namespace) -> int:
    setup_logging(args.verbose)
    settings, bus = prepare(spec, args)
    set_rt_priority(args.rt_priority)
    set_nicer(spec.nice if args.nice is None else args.nice)
    service = spec.make(settings, bus)
    service.show_settings(settings)  # before open: the first status answer has them
    # Before open, which may wait up to 10 s for the router: a stop meanwhile ends the
    # wait, and the service closes as after a run (a recording finished, exit 0).
    service.install_signal_handlers()
    with service:
        service.run()
    return 0


def set_rt_priority(priority: int | None) -> None:
    """SCHED_FIFO for this process, before any thread exists, so that zenoh's threads
    (started with the session) inherit it: a busy core then delays the service by a
    wake-up, not by other processes' time slices."""
    if priority is None:
        return
    if not 1 <= priority <= 99:
        raise UsageError(f"--rt-priority must be within 1..99, got {priority}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        raise UsageError(
            "--rt-priority: not permitted (needs CAP_SYS_NICE or an rtprio ulimit)"
        ) from None


def set_nicer(steps: int) -> None:
    """Every thread of this process ``steps`` nicer, before zenoh's and the SDK's threads
    exist (they inherit it). Linux keeps a niceness per thread, and numpy's BLAS has
    started its own at import: each is set, not only the calling one."""
    if not steps:
        return
    tasks = Path("/proc/self/task")
    tids = [int(t.name) for t in tasks.iterdir()] if tasks.is_dir() else [0]
    for tid in tids:
        with contextlib.suppress(OSError):  # a thread that ended meanwhile
            now = os.getpriority(os.PRIO_PROCESS, tid)
            os.setpriority(os.PRIO_PROCESS, tid, min(now + steps, 19))


def one_line(text: str) -> str:
    """An error as one line, whatever the user's values in it hold: a newline in a path
    or a host name would otherwise forge a second line of the log."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def guarded(command: str, fn: Callable[[], int], zenoh_log: bool = False) -> int:
    """``fn()``'s exit code; a ``LiverisError`` (the user's) is one line and its
    code, anything else a traceback (a bug, shown as one)."""
    # `kill -USR1 <pid>` prints every thread's Python stack to stderr: how a service
    # that does not stop is diagnosed (ProcessGroup does it before SIGKILL).
    with contextlib.suppress(OSError, ValueError):  # stderr without a file (in tests)
        faulthandler.register(signal.SIGUSR1, all_threads=True)
    import zenoh  # loaded already, by the parser's imports

    try:  # a Ctrl-C from here on is an interruption, not a traceback
        if zenoh_log:
            init_zenoh_log()
        return fn()
    except LiverisError as exc:
        print(f"liveris {command}: error: {one_line(str(exc))}", file=sys.stderr)
        return exc.exit_code
    except zenoh.ZError as exc:
        # A router that is not there, credentials it refuses, an endpoint it cannot
        # parse: the user's setting is wrong, and zenoh's text says which.
        print(f"liveris {command}: error: zenoh: {zenoh_error_text(exc)}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:
        # the reader of the output went away (| head): nothing more to say to it, and
        # the interpreter's own flush at exit must not fail on it either
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED


def main(spec: ServiceSpec[Any], argv: Sequence[str] | None = None) -> int:
    """``python -m services.<name>``: this one service."""
    parser = argparse.ArgumentParser(prog=f"liveris {spec.verb}", description=spec.summary)
    add_service_arguments(parser, spec)
    try:
        args = parser.parse_args(argv)
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    return guarded(spec.verb, lambda: run(spec, args), zenoh_log=True)
