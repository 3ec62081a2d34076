"""Rates of a stream, pure (times are passed in): what a service reports of its own
inputs and outputs in its status (``rate_in_hz``), and what ``liveris hz`` prints of a
key, after ``ros2 topic hz`` (average rate, and the spread of the periods)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

# A service's rates are over the last 5 s: long enough that a 1 Hz stream reads as
# 1 Hz, short enough that a stream that stopped reads as stopped within seconds.
RATE_WINDOW_S = 5.0
RATE_BUCKET_S = 0.25


class RateMeter:
    """Events per second over the last ``window_s``, in buckets: O(1) per event and in
    memory, whatever the rate (a replay at full speed puts thousands a second)."""

    __slots__ = ("_bucket_ns", "_counts", "_ids", "_n", "_started_ns", "last_ns")

    def __init__(
        self, started_ns: int, window_s: float = RATE_WINDOW_S, bucket_s: float = RATE_BUCKET_S
    ) -> None:
        self._bucket_ns = round(bucket_s * 1e9)
        self._n = max(1, round(window_s / bucket_s))
        self._counts = [0] * self._n
        self._ids = [-1] * self._n  # which bucket (time // bucket) each slot counts
        self._started_ns = started_ns
        self.last_ns: int | None = None  # the last event's time

    def tick(self, now_ns: int) -> None:
        b = now_ns // self._bucket_ns
        i = b % self._n
        if self._ids[i] != b:
            self._ids[i], self._counts[i] = b, 0
        self._counts[i] += 1
        self.last_ns = now_ns

    def rate_hz(self, now_ns: int) -> float:
        """Events in the buckets of the window, over the time those buckets span (the
        current one only up to now; none before the meter started)."""
        b = now_ns // self._bucket_ns
        first = b - self._n + 1
        n = sum(c for c, i in zip(self._counts, self._ids, strict=True) if first <= i <= b)
        span_ns = now_ns - max(first * self._bucket_ns, self._started_ns)
        return n / (span_ns / 1e9) if span_ns > 0 else 0.0

    def age_s(self, now_ns: int) -> float | None:
        """Seconds since the last event; None if there was none."""
        return None if self.last_ns is None else max(0, now_ns - self.last_ns) / 1e9


@dataclass(frozen=True, slots=True)
class PeriodStats:
    """What ``ros2 topic hz`` prints of a window of arrivals."""

    rate_hz: float
    min_s: float
    max_s: float
    std_s: float
    window: int  # periods the figures are over


class Periods:
    """The last ``window`` periods between arrivals (times in ns)."""

    def __init__(self, window: int = 1000) -> None:
        self._periods_ns: deque[int] = deque(maxlen=window)
        self._last_ns: int | None = None

    def arrive(self, t_ns: int) -> None:
        if self._last_ns is not None:
            self._periods_ns.append(t_ns - self._last_ns)
        self._last_ns = t_ns

    def stats(self) -> PeriodStats | None:
        """None until two samples have arrived."""
        p = self._periods_ns
        if not p:
            return None
        mean_ns = sum(p) / len(p)
        var = sum((x - mean_ns) ** 2 for x in p) / len(p)
        return PeriodStats(
            rate_hz=1e9 / mean_ns if mean_ns > 0 else math.inf,
            min_s=min(p) / 1e9,
            max_s=max(p) / 1e9,
            std_s=math.sqrt(var) / 1e9,
            window=len(p),
        )
