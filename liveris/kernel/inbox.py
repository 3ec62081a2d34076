"""Inboxes between zenoh's threads and a service's own, and signal-safe waits.

Subscriptions use Python callbacks that feed one of two inboxes, chosen per consumer:
  Latest  latest-wins, one slot; an unread sample that is overwritten counts as
          dropped (optimizer, driver: an old pose or pattern is useless)
  Fifo    unbounded queue, never drops (predictor: the bias estimator needs every
          sample; recorder: nothing may be lost)
Both let the service loop wait with a deadline and see the stop event, which zenoh's
blocking ``recv`` would not.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

T = TypeVar("T")
T_contra = TypeVar("T_contra", contravariant=True)


@dataclass(frozen=True, slots=True)
class Received:
    """A sample as the inbox keeps it: key (namespace stripped), payload, local rx time,
    and the decoded message when the subscription names a message type."""

    key: str
    payload: bytes
    t_rx_ns: int
    msg: Any = None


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


class Serialised:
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
