"""What every service shell shares: the Zenoh session, liveliness, status, and the
subscriptions that feed the inboxes (liveris.kernel.inbox)."""

from __future__ import annotations

import json
import logging
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from liveris import __version__
from liveris.kernel.backoff import Backoff
from liveris.kernel.config import public_settings
from liveris.kernel.inbox import Fifo, Inbox, Latest, Received, SequenceGaps, Serialised
from liveris.kernel.links import settle_links
from liveris.kernel.logs import log
from liveris.kernel.options import BusOptions
from liveris.kernel.rates import RateMeter
from schemas import keys
from schemas.base import ENCODING_JSON, INT64_MAX, INT64_MIN, Message, SchemaError
from schemas.messages import LOG_TEXT_MAX_CHARS, LogRecord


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


class BusLogHandler(logging.Handler):
    """A service's own warnings and errors (the lines it logs as ``"<name>: ..."``), also
    on liveris/log/<name>, so that a recorder keeps them with the flight and a view
    shows them. A DROP publisher at background priority: a log line never waits for,
    or delays, a sample of the critical path."""

    def __init__(self, name: str, publisher: zenoh.Publisher) -> None:
        super().__init__(logging.WARNING)
        self.prefix = f"{name}: "
        self.service = name
        self.publisher = publisher
        self.sent = 0
        self._busy = threading.local()  # a failing put that logs must not recurse

    def emit(self, record: logging.LogRecord) -> None:
        if getattr(self._busy, "on", False):
            return
        try:
            text = record.getMessage()
        except Exception:  # a bad format string is logging's to report, not ours
            return
        if not text.startswith(self.prefix):
            return  # another service's line, in a process that runs several
        self._busy.on = True
        try:
            msg = LogRecord(
                t_ns=int(record.created * 1e9),
                service=self.service,
                level=record.levelname.lower(),  # type: ignore[arg-type]
                text=text[len(self.prefix) :][:LOG_TEXT_MAX_CHARS],
            )
            self.publisher.put(msg.encode())
            self.sent += 1
        except Exception:  # closing, or a level logging invented: the line is on stderr
            pass
        finally:
            self._busy.on = False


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
        self._serialised: dict[int, Serialised] = {}  # handle_inline's, by their lock
        self._next_sn: dict[int, list[Any]] = {}  # id(publisher) -> [its id, next number]
        self._gaps = SequenceGaps()
        self._status_hooks: list[Callable[[], dict[str, Any]]] = []
        self._lock = threading.Lock()
        self._started_ns = time.time_ns()
        # On the monotonic clock: a wall-clock step must not read as a burst or a stall.
        self._rate_in = RateMeter(time.monotonic_ns())
        self._rate_out = RateMeter(time.monotonic_ns())
        self._malformed_logged = 0
        # What declare() put on the bus (relative keys): the tests hold them against
        # the service's declaration (ServiceSpec).
        self.published_keys: list[str] = []
        self.subscribed_keys: list[str] = []
        self._settings: dict[str, Any] | None = None
        self._log_handler: BusLogHandler | None = None

    def show_settings(self, settings: object) -> None:
        """Answer status queries with these settings too (secrets left out), and the
        bus this service is on: the recorder writes them into the flight's metadata."""
        bus = self.bus
        self._settings = {
            "settings": public_settings(settings),
            "bus": {
                "mode": bus.mode,
                "namespace": bus.namespace,
                "connect": list(bus.connect),
                "listen": list(bus.listen),
                "low_latency": bus.low_latency,
                "authenticated": bus.password is not None,
            },
            "host": socket.gethostname(),
            "liveris_version": __version__,
        }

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
        peer waits for its links to settle first (liveris.kernel.links): its first
        samples (the board's first pattern, the first state) would otherwise reach
        nobody it is not linked to yet. A failed declaration closes the session;
        nothing is left half-open."""
        self._session = self.bus.open()  # a failure is one line naming the flag
        try:
            self.declare()
            self._declare_log()
            settled = settle_links(self._session, self.bus, stop=self.stop)
            log.debug(
                "%s: linked to %d peer(s) of %s in %.3f s",
                self.name,
                len(settled.peers),
                "?" if settled.expected is None else len(settled.expected),
                settled.waited_s,
            )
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

    def _declare_log(self) -> None:
        pub = self.session.declare_publisher(
            self.bus.key(keys.log_key(self.name)),
            encoding=zenoh.Encoding(ENCODING_JSON),
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.BACKGROUND,
        )
        self._entities.append(pub)
        self._log_handler = BusLogHandler(self.name, pub)
        log.addHandler(self._log_handler)

    def alive_key(self) -> str:
        return self.bus.key(f"{keys.ALIVE_PREFIX}/{self.name}")

    def close(self) -> None:
        self.stop.set()
        handler, self._log_handler = self._log_handler, None
        if handler is not None:  # first: what closing logs goes to stderr only
            log.removeHandler(handler)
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
        self.published_keys.append(key)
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
        Returns who answered (this service aside), as the judge (``status_replies``)
        took them: a reply that is no service's status is counted as malformed and
        stops nobody. Also settles the routes of new publishers: samples put right
        after a publisher matched were sometimes lost. A service closed meanwhile has
        nobody left to wait for: no answer, no error."""
        try:
            answers = status_replies(
                self.session,
                self.bus,
                timeout_s,
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=priority,
            )
        except (RuntimeError, zenoh.ZError):
            if self.stop.is_set():
                return []
            raise
        for key, why in sorted(answers.skipped.items()):
            self.malformed(f"{key}: status answer {why}")
        return sorted(n for n in answers.answers if n != self.name)

    def count_in(self) -> None:
        with self._lock:
            self.counters.messages_in += 1
            self._rate_in.tick(time.monotonic_ns())

    def count_out(self) -> None:
        """A message sent other than by ``put`` (the view's, to Foxglove)."""
        with self._lock:
            self.counters.messages_out += 1
            self._rate_out.tick(time.monotonic_ns())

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
        self.subscribed_keys.append(key)
        # In zenoh's own thread: the callback only decodes and enqueues, and a hop
        # through a separate Python callback thread cost a scheduling delay.
        self._entities.append(
            self.session.declare_subscriber(
                self.bus.key(key), zenoh.handlers.Callback(on_sample, indirect=False)
            )
        )

    def serialised(self, lock: threading.Lock) -> Serialised:
        """The group of inline handlers that share ``lock``; code outside them that
        takes the lock must go through its ``run``, or what waits is left waiting."""
        return self._serialised.setdefault(id(lock), Serialised(lock))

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
        self.subscribed_keys.append(key)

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
        self.count_out()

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

    def open_failed(self, device: str, why: str, backoff: Backoff) -> float:
        """A device that would not open: counted, and one log line per attempt with the
        wait before the next, which it returns. Not ``error``: that thins its lines out
        after ten, and a device plugged in an hour later must still show it is looked for."""
        retry_s = backoff.next_s()
        text = f"cannot open {device}: {why}"
        with self._lock:
            self.counters.errors += 1
            self.counters.last_error = text
        log.warning("%s: %s (attempt %d; again in %g s)", self.name, text, backoff.attempt, retry_s)
        return retry_s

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
                **self._rates(),
            }
        if self._settings is not None:
            out.update(self._settings)
        for hook in self._status_hooks:
            out.update(hook())
        return out

    def _rates(self) -> dict[str, Any]:
        """Rates over the last seconds (liveris.kernel.rates) and the age of the last
        message each way (None before the first); under ``_lock``."""
        now = time.monotonic_ns()
        age_in, age_out = self._rate_in.age_s(now), self._rate_out.age_s(now)
        return {
            "rate_in_hz": round(self._rate_in.rate_hz(now), 3),
            "rate_out_hz": round(self._rate_out.rate_hz(now), 3),
            "last_in_age_s": None if age_in is None else round(age_in, 3),
            "last_out_age_s": None if age_out is None else round(age_out, 3),
        }

    def _on_status_query(self, query: zenoh.Query) -> None:
        try:
            query.reply(
                self.bus.key(f"{keys.STATUS_PREFIX}/{self.name}"),
                json.dumps(self.status(), default=str),
                encoding=zenoh.Encoding(ENCODING_JSON),
            )
        except Exception as exc:  # a failed reply must never take the service down
            log.warning("%s: status reply failed: %s", self.name, exc)


# A status is a few KB (the recorder's with its topics, the largest); a larger reply is
# no status, and is not parsed.
MAX_STATUS_BYTES = 1 << 20


class _PastInt64Error(ValueError):
    pass


def _int64(text: str) -> int:
    """An integer of a status, which must fit 64 bits as a message's must (README): a
    larger one fits no consumer (a float, numpy, MCAP's metadata readers)."""
    # 20 characters hold every int64, sign included; the length first, so that a
    # 5000-digit number costs no conversion
    value = int(text) if len(text) <= 20 else None
    if value is None or not INT64_MIN <= value <= INT64_MAX:
        raise _PastInt64Error(text)
    return value


@dataclass(frozen=True, slots=True)
class StatusAnswer:
    """One reply to a status query, judged (``judge_status``): ``status`` is the status
    of the service its key names, else None and ``why`` says why not. ``zid`` and
    ``eid`` are the zenoh id and entity of the queryable that answered ("" and -1 when
    zenoh did not say): which node it was, when two answer for one service."""

    key: str  # without the namespace
    status: dict[str, Any] | None
    why: str
    zid: str = ""
    eid: int = -1

    @property
    def service(self) -> str:
        return self.key.removeprefix(f"{keys.STATUS_PREFIX}/")

    def origin(self) -> str:
        """Where it came from, for a person: the node's zenoh id and, when the status
        says it, its host."""
        host = (self.status or {}).get("host")
        where = f"zenoh id {self.zid or '?'}"
        return f"{where}, host {host}" if isinstance(host, str) else where


def judge_status(reply: zenoh.Reply, bus: BusOptions) -> StatusAnswer | None:
    """The one judge of a status reply: the status of the service it names only if it
    is JSON whose integers fit 64 bits, an object, and its ``service`` is its key's (a
    node that answers under another's key, or not in JSON, must pass neither for a
    service nor stop whoever asks). None for an error reply, which carries no status at all."""
    sample = reply.ok
    if sample is None:
        return None
    key = bus.strip(str(sample.key_expr))
    rid = reply.replier_id
    zid, eid = ("", -1) if rid is None else (str(rid.zid), int(rid.eid))
    payload = sample.payload.to_bytes()
    if len(payload) > MAX_STATUS_BYTES:
        return StatusAnswer(key, None, f"larger than {MAX_STATUS_BYTES} bytes", zid, eid)
    try:
        st = json.loads(payload, parse_int=_int64)
    except _PastInt64Error:
        return StatusAnswer(key, None, "an integer past 64 bits", zid, eid)
    except (ValueError, RecursionError):  # not JSON, not UTF-8, nested too deep
        return StatusAnswer(key, None, "not JSON", zid, eid)
    name = st.get("service") if isinstance(st, dict) else None
    if not isinstance(name, str) or key != f"{keys.STATUS_PREFIX}/{name}":
        return StatusAnswer(key, None, "not the status of the service it names", zid, eid)
    return StatusAnswer(key, st, "", zid, eid)


@dataclass(slots=True)
class Statuses:
    """Judged status answers, by service. A service answered once has its status in
    ``one``; answered more than once (a second node under its name: a forger, another
    rig on the namespace, a copy never stopped) it is a conflict: every answer is kept
    and none is taken for the service (docs/security.md). Only the very same answer
    from the very same queryable (one reply over two routes) counts once."""

    answers: dict[str, list[StatusAnswer]] = field(default_factory=dict)
    # Replies that are no service's status, by their key: why each was left out
    skipped: dict[str, str] = field(default_factory=dict)

    def add(self, answer: StatusAnswer) -> None:
        if answer.status is None:
            self.skipped[answer.key] = answer.why
            return
        mine = self.answers.setdefault(answer.service, [])
        same = (answer.zid, answer.eid, answer.status)
        if not (answer.zid and any((a.zid, a.eid, a.status) == same for a in mine)):
            mine.append(answer)

    @property
    def one(self) -> dict[str, dict[str, Any]]:
        """The status of every service answered once."""
        return {
            n: a[0].status
            for n, a in self.answers.items()
            if len(a) == 1 and a[0].status is not None
        }

    @property
    def conflicts(self) -> dict[str, list[StatusAnswer]]:
        """Every service answered more than once, with all its answers."""
        return {n: a for n, a in self.answers.items() if len(a) > 1}


def status_replies(
    session: zenoh.Session,
    bus: BusOptions,
    timeout_s: float,
    name: str = "**",
    **get_options: Any,
) -> Statuses:
    """Ask the status of the service ``name`` (every one: ``**``) and judge every reply
    (``judge_status``), none consolidated away: the one way to read statuses (liveris
    status, the view, a round trip, the demo). zenoh get options pass through."""
    options: dict[str, Any] = {
        "target": zenoh.QueryTarget.ALL,
        "consolidation": zenoh.ConsolidationMode.NONE,
        **get_options,
    }
    out = Statuses()
    for reply in session.get(bus.key(f"{keys.STATUS_PREFIX}/{name}"), timeout=timeout_s, **options):
        answer = judge_status(reply, bus)
        if answer is not None:
            out.add(answer)
    return out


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
