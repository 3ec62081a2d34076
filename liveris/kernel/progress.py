"""Progress of a long job (a replay, an evaluation, an import) on stderr."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable


class Progress:
    """One status line on stderr, redrawn at most 4 times a second."""

    def __init__(self, total: int, label: str) -> None:
        self.total, self.label = total, label
        self._last = 0.0
        self.tty = sys.stderr.isatty()

    def update(self, done: int, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last < 0.25:
            return
        self._last = now
        frac = done / self.total if self.total else 1.0
        bar = "#" * int(30 * frac)
        line = f"{self.label} [{bar:<30}] {100 * frac:5.1f}% {done}/{self.total}"
        if self.tty:
            sys.stderr.write("\r" + line + ("\n" if force else ""))
        elif force:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()


class ReadProgress:
    """A reader's progress callback (bytes read, file size): a bar on a terminal only,
    cleared when done so that what follows (an error among them) is the one line left."""

    def __init__(self, name: str, verb: str = "read") -> None:
        self.label = f"{verb} {name}"
        self.bar: Progress | None = None

    def __call__(self, done: int, total: int) -> None:
        if self.bar is None:
            self.bar = Progress(total, self.label)
        if self.bar.tty:
            self.bar.update(done)

    def clear(self) -> None:
        if self.bar is not None and self.bar.tty:
            sys.stderr.write("\r\x1b[K")
            sys.stderr.flush()


class PhaseProgress:
    """The bars of a job in phases on stderr, one per phase (an import: the .bin's bytes
    scanned, the messages written): on a terminal one line redrawn in place. The final
    lines are drawn by ``finish`` once the job has succeeded, and a line cut short by an
    error is wiped on leaving the ``with`` block, so that an error is the one line left."""

    def __init__(self) -> None:
        self.bars: dict[str, Progress] = {}

    def phase(self, label: str) -> Callable[[int, int], None]:
        def update(done: int, total: int) -> None:
            bar = self.bars.get(label)
            if bar is None:
                self.clear()  # the last phase's line, longer than this one's may be
                bar = self.bars[label] = Progress(total, label)
            bar.total = total
            if bar.tty:
                bar.update(done)

        return update

    def clear(self) -> None:
        if self.bars and sys.stderr.isatty():
            sys.stderr.write("\r\x1b[K")
            sys.stderr.flush()

    def finish(self) -> None:
        self.clear()
        for bar in self.bars.values():
            bar.update(bar.total, force=True)
        self.bars.clear()

    def __enter__(self) -> PhaseProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.clear()
