"""recorder shell: every key under the namespace -> MCAP.

Lossless by design: the subscription feeds an unbounded FIFO that the writer drains;
chunks are flushed at least every ``flush_s`` so a recorder killed with SIGKILL loses
at most that much, and SIGTERM/SIGINT drain the queue and finish the file properly.
"""

from __future__ import annotations

import contextlib
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import zenoh

from liveris import __version__
from liveris.errors import RunError, UsageError
from liveris.kernel.config import file_in_the_way
from liveris.kernel.declare import ServiceSpec, setting
from liveris.kernel.inbox import Fifo
from liveris.kernel.logs import log
from liveris.kernel.mcap_io import FlightWriter, open_recording
from liveris.kernel.options import BusOptions
from liveris.kernel.service import Received, Service

NAME = "recorder"
POLL_S = 0.05


@dataclass(frozen=True, slots=True)
class RecorderConfig:
    out: str = setting(
        "flight.mcap",
        help="MCAP file to write (if taken, flight-2.mcap, ...), or a folder for "
        "flight-<date-time>.mcap",
    )
    flush_s: float = setting(1.0, help="chunk flush period, s")
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    chunk_size: int = 1 << 20
    key: str = "**"  # what to record, relative to the namespace

    def __post_init__(self) -> None:
        if not (0 < self.flush_s <= 10):
            raise ValueError(f"flush_s: must be in (0, 10], got {self.flush_s}")
        out = Path(self.out)
        folder = out if self.out.endswith(("/", "\\")) else out.parent
        if (in_the_way := file_in_the_way(folder)) is not None:  # said before it starts
            raise ValueError(f"out: {in_the_way} is a file, not a folder")
        if self.chunk_size < 1024:
            raise ValueError(f"chunk_size: must be at least 1024, got {self.chunk_size}")
        try:
            zenoh.KeyExpr(self.key)
        except Exception:  # zenoh's own error type: not a key expression
            raise ValueError(f"key: not a key expression: {self.key[:60]!r}") from None


class RecorderService(Service):
    def __init__(self, config: RecorderConfig, bus: BusOptions) -> None:
        super().__init__(NAME, bus)
        self.config = config
        self.inbox: Fifo[Received] = Fifo()
        self.writer: FlightWriter | None = None
        self._file: Any = None
        self.path: Path | None = None  # the file actually written (config.out may be taken)
        self._last_flush = time.monotonic()
        # Written by the writer thread, read by the status queryable in zenoh's thread:
        # both under this lock, so an answer is one consistent snapshot.
        self._counts_lock = threading.Lock()
        self.per_topic: dict[str, int] = {}
        self.recorded = 0

    def open(self) -> None:
        try:
            self.path, self._file = open_recording(self.config.out)
        except OSError as exc:
            raise UsageError(
                f"cannot create a recording for --out {self.config.out}: {exc}"
            ) from None
        log.info("%s: recording to %s", self.name, self.path)
        self.writer = FlightWriter(
            self._file,
            self.config.compression,
            self.config.chunk_size,
            metadata={
                "namespace": self.bus.namespace,
                "liveris_version": __version__,
                "started_ns": str(time.time_ns()),
            },
        )
        try:
            super().open()
        except BaseException:
            self._file.close()  # the header alone: still a readable recording
            raise

    def declare(self) -> None:
        self.subscribe(self.config.key, self.inbox)
        self.add_status(self._status)

    def _status(self) -> dict[str, Any]:
        with self._counts_lock:
            recorded, topics = self.recorded, dict(self.per_topic)
        return {
            "out": str(self.path),
            "recorded": recorded,
            "queued": self.inbox.qsize(),
            "topics": topics,
        }

    def _write(self, item: Received) -> None:
        assert self.writer is not None
        self.writer.add(item.key, item.payload, item.t_rx_ns)
        with self._counts_lock:
            self.per_topic[item.key] = self.per_topic.get(item.key, 0) + 1
            self.recorded += 1
        self.count_in()

    def run(self) -> None:
        assert self.writer is not None
        try:
            while not self.stop.is_set():
                item = self.inbox.get(POLL_S)
                if item is not None:
                    self._write(item)
                if time.monotonic() - self._last_flush >= self.config.flush_s:
                    self.writer.flush()
                    self._last_flush = time.monotonic()
        except OSError as exc:
            raise self._run_error(exc) from None

    def _run_error(self, exc: OSError) -> RunError:
        """A full disk (or a file grown past its limit): what is on it stays readable by
        recover, the rest cannot be kept, and the recorder stops rather than pretend."""
        writer, self.writer = self.writer, None
        with contextlib.suppress(OSError):
            self._file.close()  # its buffered tail cannot be written either
        on_disk = writer.on_disk if writer is not None else 0
        return RunError(f"cannot write {self.path}: {exc}; {on_disk} messages recorded up to there")

    def close(self) -> None:
        super().close()  # no new samples after this
        writer = self.writer
        if writer is None:
            return  # closed already, or failed and said so
        try:
            while (item := self.inbox.get(0.0)) is not None:
                self._write(item)
            writer.finish()
            self._file.close()
        except OSError as exc:
            raise self._run_error(exc) from None
        self.writer = None
        log.info("%s: %d messages in %s", self.name, writer.messages, self.path)


SPEC = ServiceSpec(
    verb=NAME,
    summary="everything on the bus -> MCAP file",
    settings=RecorderConfig,
    table=NAME,
    publishes=(),
    subscribes=(),  # everything there is, nothing it needs
    make=RecorderService,
)
