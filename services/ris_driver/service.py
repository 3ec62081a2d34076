"""ris_driver shell: ris/config -> RIS board (serial) -> ris/applied."""

from __future__ import annotations

import contextlib
import threading
import time

import serial

from liveris.kernel.backoff import Backoff
from liveris.kernel.declare import ServiceSpec
from liveris.kernel.options import BusOptions
from liveris.kernel.service import Received, Service
from schemas import keys
from schemas.messages import RisConfig
from services.ris_driver.core import (
    QUERY_PATTERN,
    RESYNC,
    DriverConfig,
    DriverCore,
    parse_pattern_reply,
)

NAME = "ris-driver"
# A board not there (yet) is looked for after 0.5, 1, 2, 4, then every 8 s; a port that
# worked and vanished (a USB glitch) from 0.5 s again.
REOPEN_FIRST_S = 0.5
REOPEN_MAX_S = 8.0


class RisDriverService(Service):
    """A command is written by whichever thread finds the line free: the thread that
    brought the config (zenoh's, or mav-ingest's in ``liveris chain``) when it is free
    at once, which saves a hand-off to this service's thread (a wake-up of 0.3-0.4 ms on
    the benchmark machine); this service's loop otherwise (rate-limited configs,
    fallbacks, retries). Only the loop reads replies. ``_line`` serialises the core and
    every write, and nothing is written while a command waits for its ``#OK``."""

    def __init__(
        self, config: DriverConfig, bus: BusOptions, subscribe_configs: bool = True
    ) -> None:
        """``subscribe_configs`` False: an optimizer in this process hands the configs
        over (``take_config``, liveris chain)."""
        super().__init__(NAME, bus)
        self.config = config
        self.core = DriverCore(config, config.fallback_hex(), time.time_ns())
        self.port: serial.Serial | None = None
        self.subscribe_configs = subscribe_configs
        self._line = threading.Lock()
        self.backoff = Backoff(REOPEN_FIRST_S, REOPEN_MAX_S)
        self._retry_s = REOPEN_FIRST_S
        self._wake = threading.Event()  # a command went out, or a config came in
        self._sent_ns: int | None = None  # when the command in flight was written
        self._write_error: Exception | None = None

    def declare(self) -> None:
        self.pub = self.publisher(keys.RIS_APPLIED, lossless=True)
        if self.subscribe_configs:
            # In zenoh's thread; a config that comes while one is being handled waits
            # latest-wins (the core keeps only the newest unsent one anyway).
            self.handle_inline(keys.RIS_CONFIG, RisConfig, self.handle, "latest")
        self.add_status(
            lambda: {
                "device": self.config.device,
                "connected": self.port is not None,
                "board_hex": self.core.board_hex,
                "fallback_active": self.core.fallback_applied,
                **self.core.rtt_stats_ms(),
                **self.core.stats,
            }
        )

    def close(self) -> None:
        super().close()
        self._wake.set()
        with self._line:
            port, self.port = self.port, None
            self._sent_ns = None
        if port is not None:
            with contextlib.suppress(Exception):
                port.close()

    # --- serial ---------------------------------------------------------------------
    def _open_port(self) -> bool:
        try:
            # RTS stays asserted (pyserial's default); opening does not reset the board.
            port = serial.Serial(
                self.config.device,
                self.config.baud,
                timeout=self.config.reply_timeout_s,
                write_timeout=1.0,
            )
        except (serial.SerialException, OSError) as exc:
            self._retry_s = self.open_failed(self.config.device, str(exc), self.backoff)
            return False
        self.backoff.reset()  # from REOPEN_FIRST_S again when this one goes
        with self._line:
            self.port = port
            if self.config.query_on_start:
                self._query_pattern()
        return True

    def pause(self, seconds: float) -> None:
        """The wait between attempts (a test's own clock replaces it)."""
        self.stop.wait(seconds)

    def _lost_port(self, exc: Exception) -> None:
        self.error(f"{self.config.device}: {exc}; reopening")
        with self._line:
            with contextlib.suppress(Exception):
                if self.port is not None:
                    self.port.close()
            self.port = None
            self.core.in_flight = None
            self._sent_ns = None

    def _read_line(self, deadline: float) -> bytes | None:
        """One reply line before the deadline (monotonic s), or None."""
        assert self.port is not None
        buf = b""
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            self.port.timeout = remaining
            chunk = self.port.read_until(b"\n")
            buf += chunk
            if buf.endswith(b"\n"):
                return buf[:-1]

    def _query_pattern(self) -> None:
        assert self.port is not None
        self.port.reset_input_buffer()
        self.port.write(QUERY_PATTERN)
        deadline = time.monotonic() + self.config.reply_timeout_s
        while (line := self._read_line(deadline)) is not None:
            board = parse_pattern_reply(line)
            if board is not None:
                self.core.board_hex = board
                return
        self.error("board did not answer ?Pattern")

    def _start_locked(self) -> None:
        """Write the next command if the core has one now. Caller holds ``_line``."""
        if self.port is None or self._sent_ns is not None or self.stop.is_set():
            return
        cmd = self.core.next_command(time.time_ns())
        if cmd is None:
            return
        self._sent_ns = time.time_ns()
        try:
            self.port.write(cmd.wire)
        except (serial.SerialException, OSError) as exc:
            self._write_error = exc  # the loop reopens the port
        self._wake.set()

    def _await_reply(self, t_sent_ns: int) -> None:
        """Read until the ``#OK`` of the command in flight, or its timeout. Loop only:
        no other thread reads, and none writes while a command is in flight."""
        waited_s = (time.time_ns() - t_sent_ns) / 1e9
        deadline = time.monotonic() + self.config.reply_timeout_s - waited_s
        while (line := self._read_line(deadline)) is not None:
            if line.strip().upper() == b"#OK":
                with self._line:
                    applied = self.core.on_ok(t_sent_ns, time.time_ns())
                    self._sent_ns = None
                    self._start_locked()  # a config that waited goes out before the report
                self.publish(self.pub, applied)
                return
            # Anything else (a banner after a reset, noise) is not our answer: keep reading.
        with self._line:
            self.core.on_timeout()
            self._sent_ns = None
            assert self.port is not None
            self.port.write(RESYNC)
            self.port.reset_input_buffer()
        self.error(f"no #OK within {self.config.reply_timeout_s * 1e3:.0f} ms; resynchronising")

    def handle(self, item: Received) -> None:
        self.offer(item.msg)

    def take_config(self, config: RisConfig, _t_rx_ns: int) -> None:
        """A config from an optimizer in this process (no bus hop, no decoding)."""
        self.count_in()
        self.offer(config)

    def offer(self, config: RisConfig) -> None:
        """Written at once when the line is free and the rate cap allows, else left to
        the loop."""
        with self._line:
            why = self.core.offer(config, time.time_ns())
            if why is None:
                self._start_locked()
        if why is not None:
            text = f"{keys.RIS_CONFIG} {why.text}"
            # A config for another board is a malformed message; a stale or future one
            # is well-formed but must not reach the board.
            (self.malformed if why.kind == "rejected" else self.refused)(text)
        self._wake.set()

    def run(self) -> None:
        # On stop, the command in flight still gets its #OK read and its ris/applied
        # published: the board holds that pattern, and the record must say so.
        while not self.stop.is_set() or self._sent_ns is not None:
            if self.port is None and not self._open_port():
                self.pause(self._retry_s)
                continue
            try:
                with self._line:
                    self._start_locked()  # a fallback, a retry, a rate-limited config
                    t_sent_ns, error = self._sent_ns, self._write_error
                    self._write_error = None
                    if t_sent_ns is None:
                        now = time.time_ns()
                        wait_s = max(0.0, (self.core.next_deadline_ns(now) - now) / 1e9)
                        self._wake.clear()
                if error is not None:
                    raise error
                if t_sent_ns is None and self.stop.is_set():
                    break
                if t_sent_ns is None:
                    self._wake.wait(min(wait_s, 0.1))
                else:
                    self._await_reply(t_sent_ns)
            except (serial.SerialException, OSError) as exc:
                if self.stop.is_set():
                    break
                self._lost_port(exc)


SPEC = ServiceSpec(
    verb=NAME,
    summary="ris/config -> RIS board over serial -> ris/applied",
    settings=DriverConfig,
    table="ris_driver",
    publishes=(keys.RIS_APPLIED,),
    subscribes=(keys.RIS_CONFIG,),
    make=RisDriverService,
)
