"""Waiting between attempts to open a device that is not there (yet)."""

from __future__ import annotations


class Backoff:
    """Seconds to wait before each next attempt to open a device: doubling from
    ``first_s`` to ``max_s``, and from ``first_s`` again once a link has worked. A
    device plugged in late is found within a second or two; one never plugged in costs
    a log line every ``max_s``, not two a second."""

    def __init__(self, first_s: float = 0.5, max_s: float = 8.0) -> None:
        self.first_s = first_s
        self.max_s = max_s
        self.attempt = 0  # failed attempts since the link last worked

    def next_s(self) -> float:
        self.attempt += 1
        return min(self.first_s * 2.0 ** (self.attempt - 1), self.max_s)

    def reset(self) -> None:
        self.attempt = 0
