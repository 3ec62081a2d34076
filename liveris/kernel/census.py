"""Who is on the bus: every service's liveliness token and status, complete in peer
mode too (``liveris status``, compose health checks).

A peer session opens before its links to the other peers: open returns once its own
listeners are up (and, given one, the router joined), and the peers it learns of by
scouting or from the router are linked a few milliseconds later. A liveliness get or
a status get sent at once reaches only the nodes linked by then, and ``liveris status``
listed a random subset. So the census watches the links (transport events) and the
tokens (a liveliness subscriber with history, which is also told of the tokens behind
a link made later), and asks only once nothing new has come for ``settle_s``: then a
liveliness get (answered by every linked node, after its current tokens) and a status
get; a service whose token was seen and whose status did not come is asked again until
the deadline. Given the services expected, it waits for them too, up to the deadline.

Every reply is judged (liveris.kernel.service.status_replies): a service answered by
two queryables is a conflict, both answers kept, neither taken for it. A later round
adds only the services not answered yet: a service restarted meanwhile (a new zenoh id)
is no conflict."""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from liveris.kernel.links import SETTLE_S, LinkWatch
from liveris.kernel.options import BusOptions
from liveris.kernel.service import StatusAnswer, Statuses, status_replies
from schemas import keys


@dataclass(slots=True)
class Census:
    alive: set[str] = field(default_factory=set)  # names of the tokens seen
    answers: Statuses = field(default_factory=Statuses)  # judged, by service

    @property
    def statuses(self) -> dict[str, dict[str, Any]]:
        """The status of each service that answered once."""
        return self.answers.one

    @property
    def conflicts(self) -> dict[str, list[StatusAnswer]]:
        """Services answered by more than one queryable, with every answer."""
        return self.answers.conflicts

    @property
    def skipped(self) -> dict[str, str]:
        """Replies that are no service's status, by their key: why each was left out."""
        return self.answers.skipped

    def missing(self, expected: Iterable[str]) -> list[str]:
        """Expected services with no token, or no status answer."""
        return sorted(n for n in expected if n not in self.alive or n not in self.answers.answers)

    def conflicting(self, expected: Iterable[str]) -> list[str]:
        """Expected services that more than one queryable answered for."""
        conflicts = self.conflicts
        return sorted(n for n in expected if n in conflicts)


class _Watch(LinkWatch):
    """Transports and tokens as they come, and when anything last changed."""

    def __init__(self, session: zenoh.Session, bus: BusOptions) -> None:
        super().__init__(session)
        self.prefix = bus.key(f"{keys.ALIVE_PREFIX}/")
        self.alive: set[str] = set()
        self._entities.append(
            session.liveliness().declare_subscriber(
                f"{self.prefix}**", self._on_token, history=True
            )
        )

    def _on_token(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).removeprefix(self.prefix)
        with self.cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(name)
            else:
                self.alive.discard(name)
            self.touch()


def take_census(
    session: zenoh.Session,
    bus: BusOptions,
    timeout_s: float,
    expected: Iterable[str] = (),
    settle_s: float = SETTLE_S,
) -> Census:
    """Every service on the bus with its status, once the links have settled; the
    expected ones waited for up to ``timeout_s`` (then ``Census.missing`` names them)."""
    start = time.monotonic()
    deadline = start + max(timeout_s, settle_s)
    expected = set(expected)
    census = Census()
    watch = _Watch(session, bus)
    try:
        while True:
            asked_at = watch.settle(start, settle_s, deadline, lambda: expected <= watch.alive)
            left = max(0.05, deadline - time.monotonic())
            census.alive = _tokens(session, watch, left) | watch.alive
            names = census.alive - set(census.answers.answers)
            got = _statuses(session, bus, names, left)
            census.skipped.update(got.skipped)
            for name, answers in got.answers.items():
                census.answers.answers.setdefault(name, answers)  # answered before: kept
            if time.monotonic() >= deadline:
                return census
            with watch.cond:
                settled = watch.changed == asked_at
            if settled and not census.missing(census.alive | expected):
                return census
            with watch.cond:  # missing answers are asked again, not in a spin
                watch.cond.wait(min(settle_s, max(0.0, deadline - time.monotonic())))
    finally:
        watch.close()


def _tokens(session: zenoh.Session, watch: _Watch, timeout_s: float) -> set[str]:
    replies = session.liveliness().get(f"{watch.prefix}**", timeout=timeout_s)
    return {str(r.ok.key_expr).removeprefix(watch.prefix) for r in replies if r.ok is not None}


def _statuses(
    session: zenoh.Session, bus: BusOptions, names: set[str], timeout_s: float
) -> Statuses:
    """Every status reply, judged: the services without a token answer too, and the
    caller shows them."""
    name = next(iter(names)) if len(names) == 1 else "**"
    return status_replies(session, bus, timeout_s, name)
