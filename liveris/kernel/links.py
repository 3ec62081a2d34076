"""A peer session's links settle after it opens.

``zenoh.open`` returns once the session's own listeners are up and, given one, the
router joined; the peers it learns of from the router (gossip) are linked a few
milliseconds later, on a loaded machine several hundred. A zenoh router never forwards
between two peers, so until that link is made a peer's samples reach nobody behind it:
a put right after open was lost to a peer already on the bus 15 to 21 times in 30
(``bench/first_samples.py``), and a test saw a ris-driver's first pattern latched and
never reported. A peer that opens before its router listens (started beside it) is not
even linked to the router: zenoh retries in the background, open returns at once, and
its first samples were lost every time. So a service waits, before its first sample,
for ``settle_links``:

1. given endpoints to connect to, a link to one of them (up to ``CONNECT_MAX_S``);
2. the peers to link to: the router's (its admin space lists its sessions: a
   ``liveris router`` answers it, read-only); with no router, or one that does not
   answer, links are waited for until none has come for ``SETTLE_S``;
3. every one of them linked;
4. a liveliness get, which every linked node answers after what it declared on the link
   before: their subscriptions are then known here, and a first sample is routed to
   them.

Whatever is still missing ``SETTLE_MAX_S`` after that is named in a warning, and the
service goes on: nothing it publishes reaches a node it is not linked to. It costs a
joining peer 3-5 ms (the router's list, one round trip)."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh

from liveris.kernel.logs import log
from liveris.kernel.options import BusOptions
from schemas import keys

# The last link after open came 6-11 ms after it (medians), 41 ms at worst in 40 runs
# (bench/census.py, BENCHMARKS.md); 0.3 s of nothing new leaves room for a loaded
# machine. What a settle costs at least when the peers to expect are not known.
SETTLE_S = 0.3
# However long the links take (a peer that cannot be reached, a peer flapping), a
# service opens this long after its first link.
SETTLE_MAX_S = 2.0
# A router started beside the service (compose starts both at once) listens 1-2 s
# after it on this machine; nothing published before it is there reaches anybody.
CONNECT_MAX_S = 10.0


class LinkWatch:
    """The session's transports as they come, and when anything last changed."""

    def __init__(self, session: zenoh.Session) -> None:
        self.cond = threading.Condition()
        self.changed = time.monotonic()
        self.peers: set[str] = set()  # the peers linked now, by zid
        self.routers: set[str] = set()
        self._entities: list[zenoh.TransportEventsListener | zenoh.LivelinessSubscriber] = [
            session.info.declare_transport_events_listener(self._on_transport, history=True)
        ]
        # zenoh's own view too: the listener's history of the links already open came
        # a moment late (asked outside the lock, which zenoh's callbacks take)
        routers = {str(z) for z in session.info.routers_zid()}
        peers = {str(z) for z in session.info.peers_zid()}
        with self.cond:
            self.routers |= routers
            self.peers |= peers

    def touch(self) -> None:
        """Something new came (the caller holds ``cond``)."""
        self.changed = time.monotonic()
        self.cond.notify_all()

    def _on_transport(self, event: zenoh.TransportEvent) -> None:
        zid = str(event.transport.zid)
        whatami = event.transport.whatami  # zenoh's WhatAmI is not hashable
        nodes = (
            self.peers
            if whatami == zenoh.WhatAmI.PEER
            else self.routers
            if whatami == zenoh.WhatAmI.ROUTER
            else None
        )
        with self.cond:
            if nodes is not None:
                if event.kind == zenoh.SampleKind.PUT:
                    nodes.add(zid)
                else:
                    nodes.discard(zid)
            self.touch()  # a new link: its declarations are on their way

    def settle(
        self,
        start: float,
        settle_s: float,
        deadline: float,
        ready: Callable[[], bool] = lambda: True,
        stop: threading.Event | None = None,
    ) -> float:
        """Wait until nothing new has come for settle_s and ``ready()`` holds (called
        with ``cond`` held), or the deadline (monotonic s), or ``stop`` is set (looked
        at every 0.1 s: a signal handler sets it); returns the time of the last
        change."""
        with self.cond:
            while True:
                now = time.monotonic()
                quiet_at = max(self.changed, start) + settle_s
                if now >= deadline or (now >= quiet_at and ready()):
                    return self.changed
                if stop is not None and stop.is_set():
                    return self.changed
                until = min(deadline, quiet_at if now < quiet_at else deadline)
                self.cond.wait(min(until - now, 0.1) if stop is not None else until - now)

    def close(self) -> None:
        for entity in self._entities:
            entity.undeclare()


@dataclass(frozen=True, slots=True)
class Settled:
    peers: frozenset[str]  # linked
    expected: frozenset[str] | None  # the router's peers; None: not known
    waited_s: float
    unlinked: frozenset[str] = field(default=frozenset())  # expected, never linked
    connected: bool = True  # linked to a node it was told to connect to (if told)


def router_peers(session: zenoh.Session, timeout_s: float) -> set[str] | None:
    """The peers of the routers this session is linked to, itself left out; None when
    it has no router or none answers its admin space. Only the router's own answer
    counts (any session may answer on its key), and only as a list of sessions."""
    own = str(session.zid())
    peers: set[str] | None = None
    for router in session.info.routers_zid():
        # every answer: zenoh's default keeps one per key, maybe not the router's
        answers = session.get(
            f"@/{router}/router",
            timeout=timeout_s,
            consolidation=zenoh.ConsolidationMode.NONE,
        )
        for reply in answers:
            replier = reply.replier_id
            if reply.ok is None or replier is None or str(replier.zid) != str(router):
                continue
            found = _listed_peers(reply.ok.payload.to_bytes())
            if found is not None:
                peers = (peers or set()) | (found - {own})
    return peers


def _listed_peers(payload: bytes) -> set[str] | None:
    """The zids of the peers in a router's admin answer; None if it is not one."""
    try:
        sessions = json.loads(payload)["sessions"]
    except (ValueError, KeyError, TypeError, RecursionError):
        return None
    if not isinstance(sessions, list) or not all(
        isinstance(s, dict) and isinstance(s.get("peer"), str) for s in sessions
    ):
        return None
    return {s["peer"] for s in sessions if s.get("whatami") == "peer"}


def settle_links(
    session: zenoh.Session,
    bus: BusOptions,
    max_s: float = SETTLE_MAX_S,
    connect_max_s: float = CONNECT_MAX_S,
    stop: threading.Event | None = None,
) -> Settled:
    """Block until this session (of ``bus``) is linked to every peer it will be, and
    knows what they declared; a link to one of ``bus.connect`` is waited for up to
    ``connect_max_s``, the peers then up to ``max_s``. A client's one link, its
    router's, is up once open returns: nothing to wait for. ``stop`` set (a signal)
    ends the wait."""
    if bus.mode == "client":
        return Settled(frozenset(), None, 0.0)
    connect = bus.connect
    flush_key = bus.key(f"{keys.ALIVE_PREFIX}/**")  # the services' tokens
    start = time.monotonic()
    watch = LinkWatch(session)
    try:
        linked = lambda: bool(watch.peers or watch.routers)  # noqa: E731
        if connect:
            with watch.cond:
                waits = not linked()
            if waits:
                log.info("waiting for %s (up to %.0f s)", ", ".join(connect), connect_max_s)
            watch.settle(start, 0.0, start + connect_max_s, linked, stop)
        with watch.cond:
            connected = linked() or not connect
        deadline = time.monotonic() + max_s
        expected = router_peers(session, max(0.05, deadline - time.monotonic()))
        if expected is None:
            watch.settle(start, SETTLE_S, deadline, stop=stop)
        else:
            watch.settle(start, 0.0, deadline, lambda: expected <= watch.peers, stop)
        left = max(0.05, deadline - time.monotonic())
        for _ in session.liveliness().get(flush_key, timeout=left):
            pass  # the answers are not the point: that they all came is
        with watch.cond:
            peers = frozenset(watch.peers)
    finally:
        watch.close()
    unlinked = frozenset(expected - peers) if expected is not None else frozenset()
    if stop is not None and stop.is_set():
        return Settled(peers, None, time.monotonic() - start, frozenset(), connected)
    if not connected:
        log.warning(
            "nothing answers at %s after %.1f s: going on, linked to nobody (the link is "
            "made when it answers; what is published before reaches nobody)",
            ", ".join(connect),
            connect_max_s,
        )
    if unlinked:
        log.warning(
            "not linked to %d peer(s) of the router after %.1f s (%s): nothing published "
            "here reaches them (can they be reached at their --listen address?)",
            len(unlinked),
            max_s,
            ", ".join(sorted(unlinked)),
        )
    expected_set = frozenset(expected) if expected is not None else None
    return Settled(peers, expected_set, time.monotonic() - start, unlinked, connected)
