"""ris_driver shell: ris/config -> RIS board (serial) -> ris/applied."""

from __future__ import annotations

import argparse
import contextlib
import time
from typing import Any

import serial

from liveris.bus import BusOptions, Latest, Received, Service
from liveris.config import build, section
from liveris.scenarios import get_scenario
from schemas import keys
from schemas.messages import RisConfig, bits_to_hex
from services.optimizer.core import Link, Optimizer, OptimizerConfig, RisGeometry, bits_to_str
from services.ris_driver.core import (
    QUERY_PATTERN,
    RESYNC,
    DriverConfig,
    DriverCore,
    n_hex_digits,
    parse_pattern_reply,
)

NAME = "ris-driver"
REOPEN_S = 0.5  # how often a vanished serial device is looked for again


def fallback_hex(config: DriverConfig) -> str:
    if config.fallback == "off":
        return "0" * n_hex_digits(config.n_elements)
    if config.fallback != "static":
        return config.fallback.upper()
    s = get_scenario(config.scenario)
    if config.n_elements != RisGeometry().n_elements:
        raise ValueError("fallback: static needs the default 120-element geometry; give hex")
    opt = Optimizer(
        OptimizerConfig(link=Link(s.tx_nwu_m, s.rx_nwu_m), static_position_nwu_m=s.ris_target_nwu_m)
    )
    return bits_to_hex(bits_to_str(opt.static_bits))


class RisDriverService(Service):
    def __init__(self, config: DriverConfig, bus: BusOptions) -> None:
        super().__init__(NAME, bus)
        self.config = config
        self.core = DriverCore(config, fallback_hex(config), time.time_ns())
        # Latest-wins: only the newest pattern is worth the serial line's time.
        self.inbox: Latest[Received] = Latest()
        self.port: serial.Serial | None = None

    def open(self) -> None:
        super().open()
        self.pub = self.publisher(keys.RIS_APPLIED, lossless=True)
        self.subscribe(keys.RIS_CONFIG, self.inbox, RisConfig)
        self.add_status(
            lambda: {
                "device": self.config.device,
                "connected": self.port is not None,
                "board_hex": self.core.board_hex,
                "fallback_active": self.core.fallback_applied,
                **self.core.stats,
            }
        )

    def close(self) -> None:
        super().close()
        port, self.port = self.port, None
        if port is not None:
            with contextlib.suppress(Exception):
                port.close()

    # --- serial ---------------------------------------------------------------------
    def _open_port(self) -> bool:
        try:
            # RTS stays asserted (pyserial's default); opening does not reset the board.
            self.port = serial.Serial(
                self.config.device,
                self.config.baud,
                timeout=self.config.reply_timeout_s,
                write_timeout=1.0,
            )
        except (serial.SerialException, OSError) as exc:
            self.error(f"cannot open {self.config.device}: {exc}")
            self.port = None
            return False
        if self.config.query_on_start:
            self._query_pattern()
        return True

    def _lost_port(self, exc: Exception) -> None:
        self.error(f"{self.config.device}: {exc}; reopening")
        with contextlib.suppress(Exception):
            if self.port is not None:
                self.port.close()
        self.port = None
        self.core.in_flight = None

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

    def _transact(self) -> None:
        cmd = self.core.next_command(time.time_ns())
        if cmd is None:
            return
        assert self.port is not None
        t_sent_ns = time.time_ns()
        self.port.write(cmd.wire)
        deadline = time.monotonic() + self.config.reply_timeout_s
        while (line := self._read_line(deadline)) is not None:
            if line.strip().upper() == b"#OK":
                self.publish(self.pub, self.core.on_ok(t_sent_ns, time.time_ns()))
                return
            # Anything else (a banner after a reset, noise) is not our answer: keep reading.
        self.core.on_timeout()
        self.error(f"no #OK within {self.config.reply_timeout_s * 1e3:.0f} ms; resynchronising")
        self.port.write(RESYNC)
        self.port.reset_input_buffer()

    def handle(self, item: Received) -> None:
        why = self.core.offer(item.msg, time.time_ns())
        if why is not None:
            self.malformed(why)

    def run(self) -> None:
        while not self.stop.is_set():
            if self.port is None and not self._open_port():
                self.stop.wait(REOPEN_S)
                continue
            now = time.time_ns()
            wait_s = max(0.0, (self.core.next_deadline_ns(now) - now) / 1e9)
            item = self.inbox.get(min(wait_s, 0.1))
            if item is not None:
                self.handle(item)
            try:
                self._transact()
            except (serial.SerialException, OSError) as exc:
                self._lost_port(exc)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", help="RIS board serial device (default /dev/ttyUSB0)")
    p.add_argument("--baud", type=int, help="default 115200")
    p.add_argument("--n-elements", type=int, help="element count of the board (default 120)")
    p.add_argument("--max-rate-hz", type=float, help="default 50")
    p.add_argument("--fallback", help="static, off or hex digits (default static)")
    p.add_argument("--scenario", help="scenario of the static fallback (default ii)")


def make(args: argparse.Namespace, doc: dict[str, Any], bus: BusOptions) -> RisDriverService:
    table = dict(section(doc, "ris_driver"))
    for arg in ("device", "baud", "n_elements", "max_rate_hz", "fallback", "scenario"):
        if getattr(args, arg) is not None:
            table[arg] = getattr(args, arg)
    return RisDriverService(build(DriverConfig, table, "ris_driver"), bus)
