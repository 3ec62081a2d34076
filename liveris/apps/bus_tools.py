"""The operator's view of a running bus: ``liveris status`` (who is alive, their
rates and counters, ``--watch`` like top, ``--expect`` for scripts and health checks),
``liveris echo KEY`` and ``liveris hz KEY`` (like ``ros2 topic echo`` and ``hz``).
Every figure of a service comes from its own status reply (liveris.kernel.service),
so every consumer of the status queryable sees the same."""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from liveris.errors import RunError, UsageError
from liveris.kernel.config import MAX_SECONDS, require_positive
from liveris.kernel.declare import ToolSpec, setting
from liveris.kernel.options import BusOptions
from liveris.kernel.runner import one_line

# Who `liveris status` is to a secure router: the operator, whose account may query
# every service's status and liveliness (deploy/zenoh/router-secure.json5).
STATUS_USER = "operator"
CLEAR = "\x1b[H\x1b[2J"  # cursor home, clear the screen: a refresh in place, as top does


def _seconds(obj: object, *names: str, allow_zero: bool = True) -> None:
    """Durations: a finite number of seconds, at most MAX_SECONDS (None: not given)."""
    given = [n for n in names if getattr(obj, n) is not None]
    require_positive(obj, *given, allow_zero=allow_zero, at_most=MAX_SECONDS)


# --- status ---------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class StatusSettings:
    timeout: float = setting(
        3.0, help="seconds to wait at most for the expected services and their answers"
    )
    expect: tuple[str, ...] = setting(
        (),
        metavar="NAME[,NAME]",
        append=True,
        help="services that must answer, else exit 1 (repeatable)",
    )
    expect_profile: tuple[str, ...] = setting(
        (),
        metavar="PROFILE",
        append=True,
        help="expect the liveris services of this profile of -f (repeatable; all: every one)",
    )
    file: str = setting("compose.yaml", short="-f", help="for --expect-profile")
    watch: bool = setting(False, help="refresh in place until Ctrl-C")
    interval: float = setting(1.0, help="seconds between --watch refreshes")
    json: bool = setting(False, help="one JSON object (per refresh)")
    up_logs: str = setting(
        "runs/up-logs",
        metavar="DIR",
        help="the --logs of a liveris up on this machine: show what it says of its "
        "services (failed, restarting); nothing when there is none",
    )

    def __post_init__(self) -> None:
        _seconds(self, "timeout")
        _seconds(self, "interval", allow_zero=False)


def expected_services(settings: StatusSettings) -> list[str]:
    """--expect's names, and the liveris services of --expect-profile's compose
    profiles (the file's router is no liveris service)."""
    names = [n.strip() for item in settings.expect for n in item.split(",") if n.strip()]
    if settings.expect_profile:
        from liveris.apps.compose import load_compose, local_argv, selected

        path = Path(settings.file)
        if not path.is_file():
            raise UsageError(f"-f {path}: no such file")
        doc = load_compose(path)
        services = selected(doc, *settings.expect_profile)
        if not services:
            raise UsageError(f"no service in profile {', '.join(settings.expect_profile)}")
        for name, svc in services.items():
            argv = local_argv(name, svc, path.parent, {})
            if argv[0] != "router":
                names.append(argv[0])
    return sorted(set(names))


def status(settings: StatusSettings, bus: BusOptions) -> int:
    from liveris.kernel.census import take_census

    expected = expected_services(settings)
    tty = sys.stdout.isatty()
    up_logs = Path(settings.up_logs)
    with bus.open() as session:
        if not settings.watch:
            census = take_census(session, bus, settings.timeout, expected)
            up = up_state(up_logs)
            _show(census, bus, expected, settings.json, up)
            sys.stdout.flush()  # here, where a reader gone away is caught (| head)
            return _verdict(census, expected, up)
        try:
            while True:
                t0 = time.monotonic()
                census = take_census(session, bus, settings.timeout, expected)
                up = up_state(up_logs)
                if tty and not settings.json:
                    sys.stdout.write(CLEAR)
                _show(census, bus, expected, settings.json, up)
                if not tty and not settings.json:
                    print()
                sys.stdout.flush()
                time.sleep(max(0.0, settings.interval - (time.monotonic() - t0)))
        except KeyboardInterrupt:  # how a watch ends: not a failure
            return 0


STATUS = ToolSpec(
    verb="status",
    summary="which services are alive, their rates and counters",
    description="Which liveris services are alive on the bus, and from each one's own "
    "status answer its rates, counters and last error; what a liveris up on this "
    "machine says of its services. With --expect, exit 1 unless every expected service "
    "answered, once (the compose health checks).",
    settings=StatusSettings,
    run=status,
    bus_user=STATUS_USER,
)


def _verdict(census: Any, expected: list[str], up: dict[str, Any] | None = None) -> int:
    """Exit 0 only if every expected service is alive and answered, once: a second
    answer under its name (a forged node, another rig on the namespace) is no proof
    that the service is there, so a health check fails on it."""
    missing = census.missing(expected)
    conflicting = census.conflicting(expected)
    if missing or conflicting:
        said = []
        if missing:
            by_up = up_services(up)
            said.append(
                "missing: " + ", ".join(_why_missing(census, n, by_up.get(n)) for n in missing)
            )
        if conflicting:
            said.append("conflict: " + "; ".join(_conflict(census, n) for n in conflicting))
        raise RunError(one_line("; ".join(said)))
    if not census.alive and not expected:
        raise RunError("no service is alive")
    return 0


def _why_missing(census: Any, name: str, up: dict[str, Any] | None = None) -> str:
    why = [] if name not in census.alive else ["alive, no status answer"]
    if up is not None and (said := up_detail(up)):
        why.append(said)
    return f"{name} ({'; '.join(why)})" if why else name


def _conflict(census: Any, name: str) -> str:
    answers = census.conflicts[name]
    return f"{name} answered {len(answers)} times, by " + " and by ".join(
        a.origin() for a in answers
    )


# --- what liveris up says of its services ----------------------------------------------
def up_state(log_dir: Path) -> dict[str, Any] | None:
    """The state of the ``liveris up`` whose log folder this is (liveris.apps.up), or
    None: none there, or one that cannot be read, said on stderr in one line (the bus's
    own answers are shown all the same)."""
    from liveris.apps.up import read_state
    from liveris.errors import LiverisError

    try:
        return read_state(log_dir)
    except LiverisError as exc:
        print(f"liveris status: {one_line(str(exc))}", file=sys.stderr)
        return None


def up_services(up: dict[str, Any] | None) -> dict[str, dict[str, Any]]:
    """A running up's services by name; none of an up that no longer runs."""
    if up is None or not up.get("running"):
        return {}
    return {s["name"]: s for s in up["services"]}


def up_detail(entry: dict[str, Any], now_ns: int | None = None) -> str:
    """What up says of one service, when there is anything to say: failed, waiting for
    its restart, restarted before; "" for one that runs and never died."""
    now_ns = time.time_ns() if now_ns is None else now_ns

    def ago_s(key: str) -> str:
        # read_state checks every time; here, whatever a caller gives, never a traceback
        t = entry.get(key)
        if type(t) is not int or not 0 <= t < 2**63:
            return "?"
        return f"{abs(t - now_ns) / 1e9:.0f} s"

    restarts = entry.get("restarts")
    state = entry.get("state")
    failed = entry.get("failed") is True
    if not failed and state == "running" and not restarts:
        return ""
    out = ["FAILED"] if failed else []
    if state == "restarting":
        out.append(f"restarting in {ago_s('t_next_start_ns')}")
    elif state == "running" and failed:
        out.append(f"running again for {ago_s('t_started_ns')}")
    elif state != "running":
        out.append(one_line(str(state)))
    out.append(f"{_count(restarts)} restarts")
    if entry.get("last_exit"):
        out.append(f"last {one_line(str(entry['last_exit']))} {ago_s('t_last_exit_ns')} ago")
    return "up: " + ", ".join(out)


def _up_line(up: dict[str, Any] | None) -> str | None:
    if up is None:
        return None
    where = one_line(str(up.get("path")))
    if not up.get("running"):
        return f"up: pid {up['up_pid']} is not running ({where} is what it left)"
    services = up["services"]
    failed = [one_line(s["name"]) for s in services if s.get("failed") is True]
    waiting = [
        one_line(s["name"])
        for s in services
        if s.get("state") != "running" and s.get("failed") is not True
    ]
    text = f"up (pid {up['up_pid']}, {where}): {len(services)} services"
    if failed:
        text += f", failed: {', '.join(failed)}"
    if waiting:
        text += f", restarting: {', '.join(waiting)}"
    return text


def _show(
    census: Any,
    bus: BusOptions,
    expected: list[str],
    as_json: bool,
    up: dict[str, Any] | None = None,
) -> None:
    from schemas import keys

    if as_json:
        _say_skipped(census.skipped)
        _say_conflicts(census, expected)
        alive = sorted(bus.key(f"{keys.ALIVE_PREFIX}/{n}") for n in census.alive)
        statuses = [census.statuses[n] for n in sorted(census.statuses)]
        conflicts = {
            name: [{"zid": a.zid, "eid": a.eid, "status": a.status} for a in answers]
            for name, answers in sorted(census.conflicts.items())
        }
        doc = {
            "alive": alive,
            "status": statuses,
            "missing": census.missing(expected),
            "conflicts": conflicts,
        }
        print(json.dumps({**doc, "up": up}, default=str))
        return
    print("\n".join(status_table(census.alive, census.statuses, expected, census.conflicts, up)))
    _say_skipped(census.skipped)
    _say_conflicts(census, expected)


def _say_skipped(skipped: dict[str, str]) -> None:
    """One line on stderr for the replies that were no service's status: a foreign or
    hostile node is named, and does not take the table (or a health check) down."""
    if skipped:
        what = "; ".join(f"{key}: {why}" for key, why in sorted(skipped.items()))
        print(
            f"liveris status: skipped {len(skipped)} status replies: {one_line(what)}",
            file=sys.stderr,
        )


def _say_conflicts(census: Any, expected: list[str]) -> None:
    """One line on stderr for the conflicts of services not expected (an expected
    one's is the error line of the exit code)."""
    names = sorted(set(census.conflicts) - set(expected))
    if names:
        what = "; ".join(_conflict(census, n) for n in names)
        print(f"liveris status: conflict: {one_line(what)}", file=sys.stderr)


COLUMNS = (
    ("service", 16),
    ("in_hz", 8),
    ("out_hz", 8),
    ("last_in", 8),
    ("last_out", 8),
    ("dropped", 8),
    ("lost", 6),
    ("malformed", 9),
    ("refused", 7),
    ("errors", 6),
)


def status_table(
    alive: Iterable[str],
    statuses: dict[str, dict[str, Any]],
    expected: Iterable[str] = (),
    conflicts: dict[str, list[Any]] | None = None,
    up: dict[str, Any] | None = None,
) -> list[str]:
    """The status as a terminal table: one row per service, its own details after
    the counters (the driver's board round trip and fallback), its last error below,
    what ``liveris up`` says of it after those (a row of its own for a service up has
    failed or is restarting); a service answered more than once (``conflicts``: the
    judged answers) has a row per answer, each saying where it came from, and none is
    its status. Every string from the bus is made printable: a name or an error holding
    escape codes or a newline would clear the terminal or forge a row."""
    alive = set(alive)
    conflicts = conflicts or {}
    of_up = up_services(up)
    troubled = {
        n for n, s in of_up.items() if s.get("failed") is True or s.get("state") != "running"
    }
    names = sorted(alive | set(statuses) | set(expected) | set(conflicts) | troubled)
    lines = ["alive: " + (", ".join(one_line(n) for n in sorted(alive)) or "none")]
    if (line := _up_line(up)) is not None:
        lines.append(line)
    lines.append(" ".join(f"{h:>{w}s}" if i else f"{h:{w}s}" for i, (h, w) in enumerate(COLUMNS)))
    for name in names:
        if name in conflicts:
            answers = conflicts[name]
            for k, answer in enumerate(answers, 1):
                origin = f"CONFLICT {k}/{len(answers)} from {answer.origin()}"
                lines += _rows(name, answer.status, alive, origin)
            continue
        st = statuses.get(name)
        by_up = up_detail(of_up[name]) if name in of_up else ""
        if st is None:
            what = "alive, no status answer" if name in alive else "MISSING"
            lines.append(f"{one_line(name):16s} {what}" + (f"  {by_up}" if by_up else ""))
            continue
        lines += _rows(name, st, alive, by_up=by_up)
    return lines


def _rows(
    name: str, st: dict[str, Any], alive: set[str], said: str = "", by_up: str = ""
) -> list[str]:
    """A service's row (and its last error's) from one status answer."""
    cells = [
        _hz(st.get("rate_in_hz")),
        _hz(st.get("rate_out_hz")),
        _age(st.get("last_in_age_s")),
        _age(st.get("last_out_age_s")),
        *(_count(st.get(k, 0)) for k in ("dropped", "lost", "malformed", "refused", "errors")),
    ]
    row = f"{one_line(name):16s} " + " ".join(
        f"{c:>{w}s}" for c, (_, w) in zip(cells, COLUMNS[1:], strict=True)
    )
    if name not in alive:
        row += "  (no token)"
    if said:
        row += "  " + one_line(said)
    if detail := _details(st):
        row += "  " + detail
    if by_up:
        row += "  " + by_up
    lines = [row]
    if st.get("last_error"):
        lines.append(f"{'':16s} last error: {one_line(str(st['last_error']))}")
    return lines


def _figure(v: object) -> float | None:
    """A figure of a status as a finite float, or None: any JSON value may come (a
    foreign or hostile node's), and True, NaN, an infinity or an integer past what a
    float holds (10**400: OverflowError) is no figure."""
    if not isinstance(v, int | float) or isinstance(v, bool):  # bool is an int to Python
        return None
    try:
        f = float(v)
    except OverflowError:
        return None
    return f if math.isfinite(f) else None


def _fixed(f: float) -> str:
    # one decimal, as a rate or a round trip is read; a figure of ten digits or more
    # (a node's nonsense, 1e300) in three, or it would take the row
    return f"{f:.1f}" if abs(f) < 1e9 else f"{f:.3g}"


def _hz(v: object) -> str:
    return "-" if (f := _figure(v)) is None else _fixed(f)


def _age(v: object) -> str:
    """Seconds since the last message, or - when there was none."""
    if (f := _figure(v)) is None:
        return "-"
    return f"{f * 1e3:.0f}ms" if 0 <= f < 1 else f"{_fixed(f)}s"


def _count(v: object) -> str:
    """A counter: an integer of 64 bits (the judge's bound), else ?."""
    if type(v) is int and -(2**63) <= v < 2**63:
        return str(v)
    return "?"


def _ms(v: object) -> str:
    return "-" if (f := _figure(v)) is None else _fixed(f)


def _details(st: dict[str, Any]) -> str:
    """What one service alone reports that an operator looks for; any value of any
    type (a foreign or older node's), numbers alone formatted as numbers."""
    out = []
    if "board_rtt_last_ms" in st:  # the driver: its board and its fallback
        rtt = st["board_rtt_last_ms"]
        out.append(
            f"board rtt {_ms(rtt)} ms (median {_ms(st.get('board_rtt_p50_ms'))}, "
            f"max {_ms(st.get('board_rtt_max_ms'))})"
            if _figure(rtt) is not None
            else "board rtt -"
        )
        out.append("fallback ON" if st.get("fallback_active") is True else "fallback off")
        out.append(f"fallbacks {_count(st.get('fallbacks', 0))}")
        if st.get("connected") is False:
            out.append("board NOT CONNECTED")
    if "clock_source" in st:  # mav-ingest
        out.append(f"clock {one_line(str(st['clock_source']))}")
    if "out" in st and isinstance(st["out"], str):  # the recorder's file
        out.append(one_line(st["out"]))
    return ", ".join(out)


# --- echo and hz ----------------------------------------------------------------------
KEY_HELP = "a key expression under the namespace, e.g. uav/state"


def _key(settings: EchoSettings | HzSettings) -> str:
    """The key, relative to the namespace as every key in README's table."""
    return settings.key.strip("/")


def _check_key(key: str) -> None:
    if not key.strip("/"):
        raise ValueError("key: an empty key expression")


def _decode(rel_key: str, payload: bytes) -> tuple[Any, str | None]:
    """(what to print, why it is malformed or None): a key of schemas.keys decoded and
    validated by its message type; on any other key strict JSON as it is, else UTF-8
    text as a JSON string (escaped, so no control code reaches the terminal), else
    malformed. NaN, 1e999 and nesting too deep for json are no strict JSON."""
    from schemas import keys
    from schemas.base import SchemaError

    cls = keys.MESSAGE_OF_KEY.get(rel_key)
    if cls is not None:
        try:
            return cls.decode(payload).to_dict(), None
        except SchemaError as exc:
            return None, str(exc)
        except RecursionError:
            return None, f"{cls.__name__}: nested too deep"
    try:
        msg = json.loads(payload)
        json.dumps(msg, allow_nan=False)  # what echo prints must parse again
        return msg, None
    except (ValueError, RecursionError):
        pass
    try:
        return payload.decode("utf-8"), None
    except UnicodeDecodeError:
        return None, f"neither JSON nor UTF-8 text ({len(payload)} bytes)"


def _line(rel_key: str, msg: Any, wildcard: bool) -> str:
    """One JSON line; ValueError or RecursionError when it cannot be one."""
    return json.dumps(
        {"key": rel_key, "message": msg} if wildcard else msg, allow_nan=False, default=str
    )


@dataclass(frozen=True, slots=True)
class EchoSettings:
    key: str = setting(positional=True, metavar="KEY", help=KEY_HELP)
    count: int | None = setting(None, help="stop after N samples")
    timeout: float | None = setting(
        None, help="exit 1 if --count samples took longer; without --count, stop after it"
    )

    def __post_init__(self) -> None:
        if self.count is not None and self.count < 1:
            raise ValueError(f"count: must be at least 1, got {self.count}")
        _seconds(self, "timeout")
        _check_key(self.key)


def echo(settings: EchoSettings, bus: BusOptions) -> int:
    from liveris.kernel.inbox import Fifo

    key, count, timeout = _key(settings), settings.count, settings.timeout
    wildcard = "*" in key
    inbox: Fifo[tuple[str, bytes]] = Fifo()
    deadline = None if timeout is None else time.monotonic() + timeout
    printed = 0
    with bus.open() as session:
        sub = session.declare_subscriber(
            bus.key(key),
            lambda s: inbox.put((bus.strip(str(s.key_expr)), s.payload.to_bytes())),
        )
        try:
            while count is None or printed < count:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0 and count is None:
                    # a time box, not a promise of samples: how many came is the answer
                    print(
                        f"liveris echo: {printed} samples of {key} in {timeout:g} s",
                        file=sys.stderr,
                    )
                    break
                if left is not None and left <= 0:
                    raise RunError(f"{printed} of {count} samples of {key} in {timeout:g} s")
                item = inbox.get(0.5 if left is None else min(0.5, left))
                if item is None:
                    continue
                rel, payload = item
                msg, bad = _decode(rel, payload)
                if bad is None:
                    try:
                        line = _line(rel, msg, wildcard)
                    except (ValueError, RecursionError) as exc:
                        bad = f"cannot be printed as JSON: {type(exc).__name__}"
                if bad is not None:  # said, not printed, not counted; echo goes on
                    print(
                        f"liveris echo: {one_line(rel)}: malformed: {one_line(bad)}",
                        file=sys.stderr,
                        flush=True,
                    )
                    continue
                print(line, flush=True)
                printed += 1
        except KeyboardInterrupt:
            pass
        finally:
            sub.undeclare()
    return 0


ECHO = ToolSpec(
    verb="echo",
    summary="print the samples of a key, decoded, one JSON line each",
    description="Print the samples of a key expression, like ros2 topic echo: each one "
    "decoded and checked by its message type on the keys of schemas/keys.py, one JSON "
    "line each; a malformed one is said on stderr, and echo goes on.",
    settings=EchoSettings,
    run=echo,
    bus_user=STATUS_USER,
)


@dataclass(frozen=True, slots=True)
class HzSettings:
    key: str = setting(positional=True, metavar="KEY", help=KEY_HELP)
    window: int = setting(10000, help="periods the figures are over")
    interval: float = setting(1.0, help="seconds between reports")
    reports: int | None = setting(None, help="stop after N reports")

    def __post_init__(self) -> None:
        if self.window < 1:
            raise ValueError(f"window: must be at least 1, got {self.window}")
        _seconds(self, "interval", allow_zero=False)
        _check_key(self.key)


def hz(settings: HzSettings, bus: BusOptions) -> int:
    import zenoh

    from liveris.kernel.rates import Periods

    key = _key(settings)
    periods = Periods(settings.window)
    lock = threading.Lock()
    got = threading.Event()

    def on_sample(_s: zenoh.Sample) -> None:
        with lock:
            periods.arrive(time.monotonic_ns())
        got.set()

    reports = 0
    with bus.open() as session:
        sub = session.declare_subscriber(bus.key(key), on_sample)
        try:
            next_at = time.monotonic() + settings.interval
            while settings.reports is None or reports < settings.reports:
                time.sleep(max(0.0, next_at - time.monotonic()))
                next_at += settings.interval
                with lock:
                    stats = periods.stats()
                reports += 1  # a silent key is reported too: --reports N ends after N
                if stats is None:
                    why = "one sample, no period yet" if got.is_set() else "no samples yet"
                    print(f"{key}: {why}", flush=True)
                    continue
                print(
                    f"{key}: average rate {stats.rate_hz:.3f} Hz  min {stats.min_s:.6f} s  "
                    f"max {stats.max_s:.6f} s  std dev {stats.std_s:.6f} s  "
                    f"window {stats.window}",
                    flush=True,
                )
        except KeyboardInterrupt:
            pass
        finally:
            sub.undeclare()
    return 0


HZ = ToolSpec(
    verb="hz",
    summary="the rate of a key, like ros2 topic hz",
    description="The rate of a key expression, like ros2 topic hz: every --interval "
    "seconds the average rate and the shortest, longest and spread of the periods "
    "between its samples, over the last --window of them.",
    settings=HzSettings,
    run=hz,
    bus_user=STATUS_USER,
)
