"""What every service shell shares: the Zenoh session, liveliness, status, inboxes.

Subscriptions use Python callbacks that feed one of two inboxes, chosen per consumer:
  Latest  latest-wins, one slot; an unread sample that is overwritten counts as
          dropped (optimizer, driver: an old pose or pattern is useless)
  Fifo    unbounded queue, never drops (predictor: the bias estimator needs every
          sample; recorder: nothing may be lost)
Both let the service loop wait with a deadline and see the stop event, which zenoh's
blocking ``recv`` would not.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import logging
import re
import signal
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any, Generic, Protocol, TypeVar

import zenoh

from schemas import keys
from schemas.base import ENCODING_JSON, Message, SchemaError

log = logging.getLogger("liveris")
T = TypeVar("T")
T_contra = TypeVar("T_contra", contravariant=True)


# Where a peer listens unless told: zenoh's own default is every interface, and a peer
# that anyone on the network could connect to takes their puts past any router's access
# control. On loopback, peers on one host link to each other directly (the short path
# the critical path wants). See peer_listen_default for peers on two hosts.
PEER_LISTEN_DEFAULT = ("tcp/127.0.0.1:0",)


def peer_listen_default(connect: Iterable[str]) -> tuple[str, ...]:
    """Loopback, and for each router on another host the local address this host reaches
    it by. A zenoh router never forwards between two peers: peers on loopback alone, on
    the Pi and on the laptop, never linked, and a recorder on the laptop received
    nothing. The address faces the router's network, whose members may join the bus
    through the router anyway (docs/security.md)."""
    out = list(PEER_LISTEN_DEFAULT)
    for endpoint in connect:
        local = _local_address_towards(endpoint)
        if local == "":
            log.warning(
                "no local address towards %s: listening on loopback only, so peers on "
                "other hosts cannot link to this one (--listen says where)",
                endpoint,
            )
        elif local is not None:
            listen = f"tcp/[{local}]:0" if ":" in local else f"tcp/{local}:0"
            if listen not in out:
                out.append(listen)
    return tuple(out)


def _local_address_towards(endpoint: str) -> str | None:
    """This host's address on the route to an endpoint's host (any of zenoh's IP
    protocols: tcp, udp, tls, quic, ws); None for a loopback one, "" when there is
    none to be found (a name that does not resolve, no route)."""
    proto, _, rest = endpoint.partition("/")
    if proto not in ("tcp", "udp", "tls", "quic", "ws") or not rest:
        return None
    rest = rest.split("#", 1)[0].split("?", 1)[0]
    host, _, port = rest.rpartition(":")
    host = host.strip("[]")
    try:
        family, _, _, _, address = socket.getaddrinfo(host, int(port), type=socket.SOCK_DGRAM)[0]
        if _loopback(address[0]):
            return None
        with socket.socket(family, socket.SOCK_DGRAM) as probe:
            probe.connect(address)  # a UDP connect sends nothing: it only picks the route
            local = probe.getsockname()[0]
    except (OSError, ValueError, IndexError):
        return ""
    if _loopback(local) or local.split("%")[0] == address[0].split("%")[0]:
        return None  # the router is this host (named by its own address)
    if ipaddress.ip_address(local.split("%")[0]).is_link_local:
        return ""  # a listener needs the scope zenoh's endpoint cannot carry here
    return local


def _loopback(address: str) -> bool:
    ip = ipaddress.ip_address(address.split("%")[0])
    mapped = getattr(ip, "ipv4_mapped", None)
    return ip.is_loopback or (mapped is not None and mapped.is_loopback)


@dataclass(frozen=True, slots=True)
class BusOptions:
    """How a process joins the bus (the common command-line options)."""

    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    mode: str = "peer"
    namespace: str = ""
    # None: on only without an endpoint to connect to. Peers find each other through
    # a router they are given; scouting as well would have them connect out to any peer
    # that announces itself on the LAN (one that did had its pattern latched).
    multicast_scouting: bool | None = None
    # zenoh's low-latency unicast transport (no batching, no QoS lanes); every node
    # on a link must agree, router included.
    low_latency: bool = False
    # user/password authentication against a router (deploy/zenoh/router-secure.json5)
    user: str | None = None
    password: str | None = None

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client", "router"):
            raise ValueError(f"zenoh.mode: must be peer, client or router, got {self.mode!r}")
        if self.namespace.startswith("/") or self.namespace.endswith("/"):
            raise ValueError("zenoh.namespace: no leading or trailing '/'")
        if self.mode == "client" and not self.connect:
            raise ValueError("zenoh.mode: client needs at least one --connect endpoint")
        if self.low_latency and self.mode == "peer":
            # Peers that link to each other left the mesh with dead links in zenoh's
            # low-latency transport (bench/pipeline.py: 1 run in 3 to 8 carried nothing).
            raise ValueError("zenoh.low_latency: needs mode client (peers lose links with it)")
        if self.user is not None and self.mode == "peer":
            # Peers link to each other directly: past the router's access control, and
            # with a password (peers keep no dictionary) nothing reaches them at all.
            raise ValueError(
                "zenoh.mode: with authentication a service must be a client of the router, "
                "not a peer"
            )

    @property
    def scouts(self) -> bool:
        """Whether this session looks for others by multicast."""
        return not self.connect if self.multicast_scouting is None else self.multicast_scouting

    def key(self, key: str) -> str:
        return f"{self.namespace}/{key}" if self.namespace else key

    def strip(self, key: str) -> str:
        prefix = f"{self.namespace}/" if self.namespace else ""
        return key[len(prefix) :] if prefix and key.startswith(prefix) else key

    def zenoh_config(self) -> zenoh.Config:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        listen = self.listen or (peer_listen_default(self.connect) if self.mode == "peer" else ())
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.scouts))
        if self.connect:
            # A restarted router is rejoined within a second: zenoh's default back-off
            # grows to 4 s, longer than a flight can wait for its link.
            conf.insert_json5(
                "connect/retry",
                json.dumps(
                    {"period_init_ms": 200, "period_max_ms": 1000, "period_increase_factor": 1.5}
                ),
            )
        if self.user is not None:
            conf.insert_json5("transport/auth/usrpwd/user", json.dumps(self.user))
            conf.insert_json5("transport/auth/usrpwd/password", json.dumps(self.password or ""))
        if self.low_latency:
            conf.insert_json5("transport/unicast/lowlatency", "true")
            conf.insert_json5("transport/unicast/qos/enabled", "false")
        return conf


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("bus")
    g.add_argument("--config", help="TOML configuration file")
    g.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    g.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint to listen on (repeatable)",
    )
    g.add_argument(
        "--mode",
        choices=("peer", "client"),
        default=None,
        help="zenoh session mode (default peer; client with a password_file)",
    )
    g.add_argument("--namespace", default=None, help="prefix of every key expression")
    g.add_argument(
        "--no-multicast-scouting",
        action="store_true",
        help="do not look for peers by multicast (the default with --connect; "
        "[zenoh] multicast_scouting = true turns it on)",
    )
    g.add_argument(
        "--low-latency",
        action="store_true",
        help="zenoh's low-latency transport (clients only; the router needs it too)",
    )


def add_lossless_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--lossless",
        action="store_true",
        help="never shed outputs under load (replays); live flights want the newest",
    )


def bus_options(
    args: argparse.Namespace,
    doc: dict[str, Any],
    service: str = "",
    client_with_router: bool = False,
) -> BusOptions:
    """Command line over the [zenoh] table of the config file over defaults. With a
    ``password_file`` the zenoh user defaults to the service's name, and "{service}" in
    the path is replaced by it, so one file serves every service on a host; the mode
    then defaults to client, as authentication and access control live in the router.
    ``client_with_router``: given a router (``connect``) and no mode, a client (a tool
    that asks the router, and scouts nothing)."""
    from liveris.config import ConfigError, section

    table = section(doc, "zenoh")
    known = {
        "connect",
        "listen",
        "mode",
        "namespace",
        "multicast_scouting",
        "low_latency",
        "user",
        "password_file",
    }
    for k in table:
        if k not in known:
            raise ConfigError(f"zenoh.{k}: unknown setting (known: {', '.join(sorted(known))})")
    scouting = table.get("multicast_scouting")
    if scouting is not None and not isinstance(scouting, bool):
        raise ConfigError(f"zenoh.multicast_scouting: expected true or false, got {scouting!r}")
    user = table.get("user") or (service if table.get("password_file") else None)
    connect = tuple(args.connect or table.get("connect", ()))
    client_by_default = user is not None or (client_with_router and bool(connect))
    try:
        return BusOptions(
            connect=connect,
            listen=tuple(args.listen or table.get("listen", ())),
            mode=args.mode or table.get("mode") or ("client" if client_by_default else "peer"),
            namespace=args.namespace if args.namespace is not None else table.get("namespace", ""),
            multicast_scouting=False if args.no_multicast_scouting else scouting,
            low_latency=args.low_latency or bool(table.get("low_latency", False)),
            user=user,
            password=_read_password(table.get("password_file"), service),
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _read_password(path: str | None, service: str) -> str | None:
    """Passwords live in their own file (mode 600), never in the config or the command."""
    from liveris.config import ConfigError

    if path is None:
        return None
    path = path.replace("{service}", service)
    try:
        return open(path).read().strip()
    except OSError as exc:
        raise ConfigError(f"zenoh.password_file: cannot read {path} ({exc.strerror})") from None


# How long a main thread blocks at a time. CPython runs a signal's Python handler in
# the main thread, at its next bytecode. The kernel may deliver SIGTERM to any thread
# (one of zenoh's, say): then only the C handler runs there, and a main thread in an
# untimed wait never wakes to run the Python one. Seen: a service that ignored SIGTERM.
STOP_POLL_S = 0.2


def wait_until_set(event: threading.Event) -> None:
    """event.wait() for a main thread: in slices, so that signal handlers get to run."""
    while not event.wait(STOP_POLL_S):
        pass


class Latest(Generic[T]):
    """Latest-wins slot. ``put`` from any thread, ``get`` waits with a deadline."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: T | None = None
        self._has = False
        self.overwritten = 0

    def put(self, item: T) -> None:
        with self._cond:
            if self._has:
                self.overwritten += 1
            self._item, self._has = item, True
            self._cond.notify()

    def has_items(self) -> bool:
        return self._has

    def head_rx_ns(self) -> int:
        """Receive time of the waiting sample (Received items), for ordering queues."""
        item = self._item
        return getattr(item, "t_rx_ns", 0) if self._has else 2**63

    def get(self, timeout_s: float) -> T | None:
        with self._cond:
            if not self._has and timeout_s > 0:
                self._cond.wait(timeout_s)
            if not self._has:
                return None
            item, self._item, self._has = self._item, None, False
            return item

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()


class Backlog:
    """Whether a sample for a latest-wins consumer is already superseded.

    zenoh hands a backlog over one sample at a time (a frozen process resumed, a
    stalled link drained), so the latest-wins slot never holds two and discards
    nothing. Its samples give themselves away by their lag: receive time minus their
    own time stamp jumps by the length of the stall. A sample is skipped when its lag
    exceeds the last taken sample's by more than ``max_jump_s``. Relative, not
    absolute: a replay's time stamps are hours old and another host's clock may be
    off, but neither changes from one sample to the next.

    A lag that went up and stays up is a new normal (a clock stepped, a route changed),
    not a backlog: a backlog comes bunched, faster than its own times advance, while
    a late sample that came at its pace with the lag of the one before is taken. A lag
    that stays up for ``settle_s`` of arrivals is taken whatever its pace. Pure.
    """

    def __init__(self, max_jump_s: float = 0.05, settle_s: float = 1.0) -> None:
        self.max_jump_ns = round(max_jump_s * 1e9)
        self.settle_ns = round(settle_s * 1e9)
        self._lag_ns: int | None = None  # of the last sample taken
        self._late_since_ns: int | None = None
        self._prev: tuple[int, int, int] | None = None  # own, rx, lag of the one before
        self.skipped = 0

    def take(self, own_ns: int, rx_ns: int) -> bool:
        lag = rx_ns - own_ns
        prev, self._prev = self._prev, (own_ns, rx_ns, lag)
        if self._lag_ns is not None and lag > self._lag_ns + self.max_jump_ns:
            if self._late_since_ns is None:
                self._late_since_ns = rx_ns
            at_pace = (
                prev is not None
                and abs(lag - prev[2]) <= self.max_jump_ns
                and 2 * (rx_ns - prev[1]) >= own_ns - prev[0] > 0
            )
            if not at_pace and rx_ns - self._late_since_ns < self.settle_ns:
                self.skipped += 1
                return False
        self._lag_ns, self._late_since_ns = lag, None
        return True


class SequenceGaps:
    """Samples lost on the way, from the numbers publishers give them: per key, the sum
    of the gaps in each publisher's numbering. A number at or below one already seen is
    a repeat or a reordering and counts nothing. Pure; the caller serialises."""

    def __init__(self) -> None:
        self._last: dict[tuple[str, Any], int] = {}
        self.lost: dict[str, int] = {}

    def see(self, key: str, source: Any, sn: int) -> None:
        k = (key, source)
        last = self._last.get(k)
        if last is None or sn > last:
            if last is not None and sn > last + 1:
                self.lost[key] = self.lost.get(key, 0) + sn - last - 1
            self._last[k] = sn


class Inbox(Protocol[T_contra]):
    """What a subscription feeds: ``put`` from zenoh's thread, ``wake`` on close (a
    loop waiting on it sees the stop event), ``overwritten`` for the status."""

    overwritten: int

    def put(self, item: T_contra) -> None: ...

    def wake(self) -> None: ...


class Fifo(Generic[T]):
    """Lossless queue: nothing is dropped, memory is the only bound.

    Not queue.SimpleQueue: in CPython 3.11 its timed get, interrupted by a signal whose
    handler outlasts the timeout, waits forever (a negative remaining timeout means
    "block"), so a service's loop never saw its stop event after SIGTERM. A
    Condition's timed wait recomputes its deadline correctly.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._q: deque[T] = deque()
        self.overwritten = 0  # never; same interface as Latest

    def put(self, item: T) -> None:
        with self._cond:
            self._q.append(item)
            self._cond.notify()

    def has_items(self) -> bool:
        return bool(self._q)

    def head_rx_ns(self) -> int:
        """Receive time of the oldest waiting sample (Received items)."""
        try:
            return getattr(self._q[0], "t_rx_ns", 0)
        except IndexError:
            return 2**63

    def get(self, timeout_s: float) -> T | None:
        with self._cond:
            if not self._q and timeout_s > 0:
                self._cond.wait(timeout_s)
            return self._q.popleft() if self._q else None

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def qsize(self) -> int:
        return len(self._q)


class _Serialised:
    """Inline handlers that share a lock, and the samples waiting for it.

    Whoever holds the lock handles what waits in every queue of the group, not only
    its own key's: a mode switch that came while a pose was being handled was once left
    in its slot until the next switch overwrote it (the holder drained poses only, and
    the mode's own thread had found the lock taken). Drain, release, look again: a
    sample put while the holder was finishing is either seen by the holder's second
    look or taken by its own thread."""

    def __init__(self, lock: threading.Lock) -> None:
        self.lock = lock
        self.queues: list[tuple[Latest[Received] | Fifo[Received], Callable[[Received], None]]] = []

    def add(
        self, pending: Latest[Received] | Fifo[Received], run: Callable[[Received], None]
    ) -> None:
        self.queues.append((pending, run))

    def _waiting(self) -> bool:
        return any(q.has_items() for q, _ in self.queues)

    def run(self, fn: Callable[[], None]) -> None:
        """fn under the lock, from a thread that is not a subscription's (a predictor in
        this process handing a pose over); then what came meanwhile, as a holder must."""
        with self.lock:
            fn()
        self.drain()

    def drain(self) -> None:
        while self._waiting():
            if not self.lock.acquire(blocking=False):
                return  # the holder will handle it
            try:
                while self._waiting():
                    # The oldest waiting sample first, whichever key it came on.
                    q, run = (
                        self.queues[0]
                        if len(self.queues) == 1
                        else min(self.queues, key=lambda qr: qr[0].head_rx_ns())
                    )
                    if (item := q.get(0.0)) is not None:
                        run(item)
            finally:
                self.lock.release()


@dataclass(slots=True)
class Counters:
    messages_in: int = 0
    messages_out: int = 0
    dropped: int = 0
    malformed: int = 0
    refused: int = 0
    errors: int = 0  # handlers that failed, devices that would not open, timeouts
    last_error: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class Received:
    """A sample as the inbox keeps it: key (namespace stripped), payload, local rx time,
    and the decoded message when the subscription names a message type."""

    key: str
    payload: bytes
    t_rx_ns: int
    msg: Any = None


class Service:
    """A running service: session, liveliness token, status queryable, stop event.

    Use as a context manager; ``close`` is safe twice. Subclasses' loops run
    ``while not self.stop.is_set()`` and wait on inboxes with a deadline.
    """

    def __init__(self, name: str, bus: BusOptions) -> None:
        self.name = name
        self.bus = bus
        self.counters = Counters()
        self.stop = threading.Event()
        self._session: zenoh.Session | None = None
        self._entities: list[Any] = []
        self._inboxes: list[Inbox[Any]] = []
        self._serialised: dict[int, _Serialised] = {}  # handle_inline's, by their lock
        self._next_sn: dict[int, list[Any]] = {}  # id(publisher) -> [its id, next number]
        self._gaps = SequenceGaps()
        self._status_hooks: list[Callable[[], dict[str, Any]]] = []
        self._lock = threading.Lock()
        self._started_ns = time.time_ns()
        self._malformed_logged = 0

    # --- lifetime -------------------------------------------------------------------
    def __enter__(self) -> Service:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        """Open the session, let the subclass declare its publishers and subscriptions
        (``declare``), then declare the status queryable and, last, the liveliness token.

        Declarations leave a session in order on each link, so whoever sees the token
        (or gets a status answer) has already seen every subscription: from then on
        nothing it publishes to this service is lost to a route not yet in place. A
        failed declaration closes the session; nothing is left half-open."""
        self._session = zenoh.open(self.bus.zenoh_config())
        try:
            self.declare()
            self._entities.append(
                self._session.declare_queryable(
                    self.bus.key(f"{keys.STATUS_PREFIX}/{self.name}"), self._on_status_query
                )
            )
            self._entities.append(self._session.liveliness().declare_token(self.alive_key()))
        except BaseException:
            self.close()
            raise

    def declare(self) -> None:
        """Declare the service's publishers and subscriptions (the session is open)."""

    def alive_key(self) -> str:
        return self.bus.key(f"{keys.ALIVE_PREFIX}/{self.name}")

    def close(self) -> None:
        self.stop.set()
        session, self._session = self._session, None
        try:
            for inbox in self._inboxes:
                inbox.wake()
        finally:
            # Whatever failed above, the session closes: its callback threads are not
            # daemons, and one left running keeps the process from ever exiting.
            if session is not None:
                self._close_session(session)

    def _close_session(self, session: zenoh.Session) -> None:
        t0 = time.monotonic()
        for entity in reversed(self._entities):
            try:
                entity.undeclare()
            except Exception as exc:  # closing goes on; a stop must not fail halfway
                log.warning("%s: undeclare failed: %s", self.name, exc)
        self._entities.clear()
        t1 = time.monotonic()
        try:
            session.close()
        except Exception as exc:
            log.warning("%s: session close failed: %s", self.name, exc)
        t2 = time.monotonic()
        # zenoh gives a close up to 10 s: say so when a stop was slow, and where.
        (log.warning if t2 - t0 > 1.0 else log.debug)(
            "%s: closed (undeclare %.3f s, session %.3f s)", self.name, t1 - t0, t2 - t1
        )

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError(f"{self.name}: session is not open")
        return self._session

    def install_signal_handlers(self) -> None:
        """SIGINT/SIGTERM set the stop event; the loop leaves its blocks cleanly."""

        def handler(signum: int, _frame: object) -> None:
            log.info("%s: %s, stopping", self.name, signal.Signals(signum).name)
            self.stop.set()

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)

    # --- bus ------------------------------------------------------------------------
    def publisher(
        self, key: str, *, express: bool = True, lossless: bool = False
    ) -> zenoh.Publisher:
        """express: no batching, each sample leaves at once (latency over throughput).
        lossless: BLOCK rather than DROP when the network is congested, for streams
        every consumer needs whole (uav/state, ris/applied); latest-wins streams drop."""
        pub = self.session.declare_publisher(
            self.bus.key(key),
            encoding=zenoh.Encoding(ENCODING_JSON),
            congestion_control=zenoh.CongestionControl.BLOCK
            if lossless
            else zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=express,
        )
        self._entities.append(pub)
        return self.numbered(pub)

    def numbered(self, pub: zenoh.Publisher) -> zenoh.Publisher:
        """Number the samples ``put``/``publish`` send on pub: zenoh's source info then
        carries the publisher's id and each sample's number, and every subscriber
        counts the gaps (status ``lost``). A DROP publisher sheds under congestion and
        says nothing, so this is where what it shed becomes visible."""
        self._next_sn[id(pub)] = [pub.id, 0]
        return pub

    def round_trip(
        self, timeout_s: float, priority: zenoh.Priority = zenoh.Priority.REAL_TIME
    ) -> list[str]:
        """Ask every liveris service's status, behind everything this session has
        published at that priority (same links, same lane), and wait for the answers: a
        service answers only after its zenoh thread has handled what came before.
        Returns who answered (this service aside). Also settles the routes of new
        publishers: samples put right after a publisher matched were sometimes lost.
        A service closed meanwhile has nobody left to wait for: no answer, no error."""
        try:
            statuses = query_status(
                self.session,
                self.bus.key(f"{keys.STATUS_PREFIX}/**"),
                timeout_s,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=priority,
            )
            return sorted(st["service"] for st in statuses if st.get("service") != self.name)
        except (RuntimeError, zenoh.ZError):
            if self.stop.is_set():
                return []
            raise

    def count_in(self) -> None:
        with self._lock:
            self.counters.messages_in += 1

    def _receive(self, sample: zenoh.Sample, cls: type[Message] | None) -> Received | None:
        """A sample as services see it: stamped, namespace stripped, and decoded when
        the key has a message type; a malformed one is counted and goes no further."""
        t_rx_ns = time.time_ns()
        key_rel = self.bus.strip(str(sample.key_expr))
        payload = sample.payload.to_bytes()
        info = sample.source_info
        if info is not None:
            source = info.source_id
            with self._lock:
                self._gaps.see(key_rel, (str(source.zid), source.eid), info.source_sn)
        msg = None
        if cls is not None:
            self.count_in()
            try:
                msg = cls.decode(payload)
            except SchemaError as exc:
                self.malformed(f"{key_rel}: {exc}")
                return None
        return Received(key_rel, payload, t_rx_ns, msg)

    def subscribe(
        self,
        key: str,
        inbox: Inbox[Received],
        cls: type[Message] | None = None,
    ) -> None:
        """Feed samples of key into inbox. With cls, decoding happens here, at the edge:
        a malformed sample is counted even if a latest-wins inbox would have dropped it,
        and never reaches the service loop."""

        def on_sample(sample: zenoh.Sample) -> None:
            item = self._receive(sample, cls)
            if item is not None:
                try:
                    inbox.put(item)
                except Exception as exc:  # an inbox that handles at once must not kill
                    self.error(f"{key}: handler failed: {type(exc).__name__}: {exc}")

        self._inboxes.append(inbox)
        # In zenoh's own thread: the callback only decodes and enqueues, and a hop
        # through a separate Python callback thread cost a scheduling delay.
        self._entities.append(
            self.session.declare_subscriber(
                self.bus.key(key), zenoh.handlers.Callback(on_sample, indirect=False)
            )
        )

    def serialised(self, lock: threading.Lock) -> _Serialised:
        """The group of inline handlers that share ``lock``; code outside them that
        takes the lock must go through its ``run``, or what waits is left waiting."""
        return self._serialised.setdefault(id(lock), _Serialised(lock))

    def handle_inline(
        self,
        key: str,
        cls: type[Message] | None,
        handler: Callable[[Received], None],
        policy: str = "latest",
        lock: threading.Lock | None = None,
        throughput: bool = False,
    ) -> None:
        """Handle samples of key in zenoh's delivery thread: no hand-off to another
        Python thread, so a hop costs zenoh's own latency plus the handler's. For short
        handlers only (the predictor, the optimizer), never for blocking I/O.

        A sample that arrives while another is being handled waits in a latest-wins
        slot (``policy="latest"``: an older waiting one is dropped and counted) or a
        lossless FIFO, and is handled right after. ``lock`` serialises handlers that
        share state across keys.

        ``throughput``: handle in zenoh-python's own Python thread instead (replays).
        Under a flood that takes 25-30 % less CPU per message and raises a service's
        rate 1.3-1.4 times (bench/flood.py); when idle the hand-off costs a thread
        wake-up per sample, which is why the latency path does not use it.
        """
        pending: Latest[Received] | Fifo[Received] = Latest() if policy == "latest" else Fifo()
        group = self.serialised(lock or threading.Lock())
        self._inboxes.append(pending)

        def run(item: Received) -> None:
            try:
                handler(item)
            except SchemaError as exc:  # valid, but what it makes is no message (a pose
                self.malformed(f"{key}: {exc}")  # whose config would be out of range)
            except Exception as exc:  # a bad sample must never kill zenoh's thread
                self.error(f"{key}: handler failed: {type(exc).__name__}: {exc}")

        group.add(pending, run)

        def on_sample(sample: zenoh.Sample) -> None:
            item = self._receive(sample, cls)
            if item is not None:
                pending.put(item)
                group.drain()

        self._entities.append(
            self.session.declare_subscriber(
                self.bus.key(key), zenoh.handlers.Callback(on_sample, indirect=throughput)
            )
        )

    def publish(self, pub: zenoh.Publisher, msg: Message) -> None:
        self.put(pub, msg.encode())

    def put(self, pub: zenoh.Publisher, payload: bytes | str) -> None:
        numbering = self._next_sn.get(id(pub))
        info = None
        if numbering is not None:
            with self._lock:
                sn = numbering[1]
                numbering[1] = sn + 1
            info = zenoh.SourceInfo(numbering[0], sn)
        try:
            pub.put(payload, source_info=info)
        except (zenoh.ZError, RuntimeError):
            # closing: the publisher went away under this last sample, or is being
            # undeclared by close() on another thread ("Already mutably borrowed")
            if self.stop.is_set():
                return
            raise
        with self._lock:
            self.counters.messages_out += 1

    def malformed(self, text: str) -> None:
        with self._lock:
            self.counters.malformed += 1
            self.counters.last_error = text
            n = self.counters.malformed
        self._log_some(n, "malformed message", text)

    def refused(self, text: str) -> None:
        """A valid message the service would not act on (a stale or future config)."""
        with self._lock:
            self.counters.refused += 1
            self.counters.last_error = text
            n = self.counters.refused
        self._log_some(n, "refused", text)

    def _log_some(self, n: int, what: str, text: str) -> None:
        # First ten, then every hundredth: a flood must not flood the log.
        if n <= 10 or n % 100 == 0:
            log.warning("%s: %s #%d: %s", self.name, what, n, text)

    def error(self, text: str) -> None:
        with self._lock:
            self.counters.errors += 1
            self.counters.last_error = text
            n = self.counters.errors
        self._log_some(n, "error", text)

    # --- status ---------------------------------------------------------------------
    def add_status(self, hook: Callable[[], dict[str, Any]]) -> None:
        self._status_hooks.append(hook)

    def status(self) -> dict[str, Any]:
        with self._lock:
            c = self.counters
            out: dict[str, Any] = {
                "service": self.name,
                "uptime_s": round((time.time_ns() - self._started_ns) / 1e9, 3),
                "messages_in": c.messages_in,
                "messages_out": c.messages_out,
                "dropped": c.dropped + sum(i.overwritten for i in self._inboxes),
                "malformed": c.malformed,
                "refused": c.refused,
                "errors": c.errors,
                # what publishers numbered and never reached this service, per key
                "lost": sum(self._gaps.lost.values()),
                "lost_by_key": dict(self._gaps.lost),
                "last_error": c.last_error,
            }
        for hook in self._status_hooks:
            out.update(hook())
        return out

    def _on_status_query(self, query: zenoh.Query) -> None:
        try:
            query.reply(
                self.bus.key(f"{keys.STATUS_PREFIX}/{self.name}"),
                json.dumps(self.status(), default=str),
                encoding=zenoh.Encoding(ENCODING_JSON),
            )
        except Exception as exc:  # a failed reply must never take the service down
            log.warning("%s: status reply failed: %s", self.name, exc)


def query_status(
    session: zenoh.Session, selector: str, timeout_s: float = 2.0, **get_options: Any
) -> Iterator[dict]:
    """The JSON status of every service that answers (zenoh get options pass through)."""
    for reply in session.get(selector, timeout=timeout_s, **get_options):
        if reply.ok is not None:
            yield json.loads(reply.ok.payload.to_bytes())


def wait_alive(
    session: zenoh.Session, bus: BusOptions, names: Iterable[str], timeout_s: float
) -> list[str]:
    """Wait until the named services' liveliness tokens are seen from this session:
    their subscriptions are then in place (``Service.open``). Returns the names still
    missing at the deadline, so a caller can say who did not come up."""
    prefix = bus.key(f"{keys.ALIVE_PREFIX}/")
    missing = set(names)
    cond = threading.Condition()

    def on_token(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            with cond:
                missing.discard(str(sample.key_expr).removeprefix(prefix))
                cond.notify_all()

    sub = session.liveliness().declare_subscriber(f"{prefix}**", on_token, history=True)
    try:
        with cond:
            cond.wait_for(lambda: not missing, timeout_s)
            return sorted(missing)
    finally:
        sub.undeclare()


_RUST_LOCATION = re.compile(r"\s+at /\S+\.rs:\d+\.?")
_JSON5_MESSAGE = re.compile(r'Json5Err\(Message \{ msg: "(.*?)"')


def zenoh_error_text(exc: BaseException) -> str:
    """zenoh's error as one readable line: without the Rust source paths it appends and
    the parser's wrapping (what a user needs is the message, not zenoh's build tree)."""
    text = str(exc)
    m = _JSON5_MESSAGE.search(text)
    if m:
        text = m.group(1)
    text = _RUST_LOCATION.sub("", text).strip()
    return " ".join(text.split()) or type(exc).__name__


def setup_logging(verbose: bool = False) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(message)s",
    )
