"""RIS board protocol and the driver's decisions (docs/ris-board.md). Pure: no I/O.

The board takes ``!0x<hex>\\n`` and answers ``#OK\\n``; it drops a command that
arrives while it is busy and answers nothing to a bad one, so the driver sends one
command, waits for the reply or a timeout, and only then the next. It always sends
the newest config (older unsent ones are replaced), at most ``max_rate_hz``.

Freshness is judged by a config's own time, its source sample's (``t_source_ns``),
not by when it arrived: a backlog that a frozen or overloaded upstream releases at
once is old however new its arrival. A config older than ``fallback_after_s`` is
never sent, checked when it arrives and again when it would be sent; when the
newest config's source is that old, the fallback pattern goes out once instead, so a
dead upstream never leaves a stale beam, and the deadline does not wait for a late
last message. A config whose target lies more than ``max_lead_s`` ahead is refused.
Configs without times (a hand-made one) count from their arrival.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections import deque
from dataclasses import dataclass
from typing import Literal

from liveris.kernel.config import MAX_BAUD, require_positive
from liveris.kernel.declare import setting, table
from liveris.kernel.ris import MAX_ELEMENTS, RisSettings, bits_to_str
from schemas.messages import RisApplied, RisConfig, bits_to_hex

OK_REPLY = b"#OK"
PATTERN_REPLY_RE = re.compile(rb"#0X([0-9A-F]+)")
HEX_RE = re.compile(r"[0-9A-F]+")


def n_hex_digits(n_elements: int) -> int:
    return -(-n_elements // 4)


def set_pattern_command(hex_digits: str) -> bytes:
    return b"!0x" + hex_digits.encode("ascii") + b"\n"


QUERY_PATTERN = b"?Pattern\n"
# A lone CR makes the board clear its input buffer: the resynchronisation after a
# timeout, whatever half-command it may hold.
RESYNC = b"\r"


@dataclass(frozen=True, slots=True)
class DriverConfig:
    device: str = setting("/dev/ttyUSB0", help="RIS board serial device")
    baud: int = setting(115200, help="serial line rate")
    n_elements: int = setting(120, help="element count of the board")
    # Twice the 50 Hz stream: the bucket (burst 2) then refills a whole token in half a
    # period, so a sample that comes up to 10 ms early, or two in one period, never waits
    # for one. At an equal cap the bucket sat at its floor and every early sample waited
    # (FC frame to command p99 8.0 ms against 2.4 ms; BENCHMARKS.md, The driver's rate
    # cap). The board is protected by the handshake (one command in flight, each
    # exchange at least 3.3 ms of wire time; docs/ris-board.md, Timing); the cap bounds
    # a backlog or a faster stream at 100 patterns a second.
    max_rate_hz: float = setting(100.0, help="most patterns a second sent to the board")
    # The board answers in about 3.3 ms of wire time plus up to the 16 ms FTDI latency
    # timer; 100 ms is far beyond a healthy answer.
    reply_timeout_s: float = 0.1
    # 80 ms after the newest config's source sample (four missed samples at 50 Hz):
    # with the command's 3 ms on the wire the board then holds the fallback within
    # 100 ms of the last state. Also the age past which a config is never sent. Source
    # times are mav-ingest's host clock: run it beside the driver (as compose does) or
    # keep the clocks synchronised (chrony) well within this.
    fallback_after_s: float = 0.08
    # "static" (the optimizer's static pattern: both from [ris]), "off", or hex digits
    fallback: str = setting(
        "static", help="static (the optimizer's static pattern), off, or hex digits"
    )
    # A target (or source) time further ahead than this is refused: no pose is
    # predicted that far (t_pred is 13 ms; auto gives 10-30 ms), so it is a bad clock
    # or a forged message, and would keep its pattern "fresh" for that long.
    max_lead_s: float = 0.25
    # Retries of a command that timed out when nothing newer is waiting.
    max_retries: int = 2
    query_on_start: bool = True
    # The RIS and its link: the static fallback is the optimizer's static pattern.
    ris: RisSettings = table("ris", RisSettings)

    def __post_init__(self) -> None:
        if not 1 <= self.n_elements <= MAX_ELEMENTS:
            raise ValueError(f"n_elements: must be in 1..{MAX_ELEMENTS}, got {self.n_elements}")
        if not 0 < self.baud <= MAX_BAUD:
            raise ValueError(f"baud: must be in 1..{MAX_BAUD}, got {self.baud}")
        require_positive(self, "max_rate_hz", at_most=10_000.0)
        if self.max_rate_hz < 0.1:  # a token every 10 s at the slowest
            raise ValueError(f"max_rate_hz: must be at least 0.1, got {self.max_rate_hz}")
        if self.reply_timeout_s < 0.005:  # the shortest reply takes 0.35 ms on the wire
            raise ValueError(f"reply_timeout_s: must be at least 0.005, got {self.reply_timeout_s}")
        # seconds, all far beyond a healthy board's; each becomes nanoseconds
        require_positive(self, "reply_timeout_s", "fallback_after_s", "max_lead_s", at_most=10.0)
        if self.fallback not in ("static", "off"):
            digits = self.fallback.upper()
            if not HEX_RE.fullmatch(digits) or len(digits) != n_hex_digits(self.n_elements):
                raise ValueError(
                    f"fallback: static, off, or {n_hex_digits(self.n_elements)} hex digits"
                )
        if self.max_retries < 0:
            raise ValueError("max_retries: must be >= 0")
        if self.fallback == "static" and self.n_elements != self.ris.geometry.n_elements:
            raise ValueError(
                f"fallback: static is a pattern of the [ris] geometry's "
                f"{self.ris.geometry.n_elements} elements, the board has {self.n_elements}; "
                "give hex digits"
            )

    def fallback_hex(self) -> str:
        if self.fallback == "off":
            return "0" * n_hex_digits(self.n_elements)
        if self.fallback == "static":
            return bits_to_hex(bits_to_str(self.ris.static_bits()))
        return self.fallback.upper()


@dataclass(frozen=True, slots=True)
class Refusal:
    """Why a config was not taken: ``rejected`` (not for this board), ``stale`` (older
    than the fallback deadline) or ``future`` (a target too far ahead)."""

    kind: Literal["rejected", "stale", "future"]
    text: str


@dataclass(frozen=True, slots=True)
class Command:
    hex: str
    source: Literal["config", "fallback", "startup"]
    config: RisConfig | None
    attempt: int = 0
    t_fresh_ns: int | None = None  # a config's own time: its age is counted from here

    @property
    def wire(self) -> bytes:
        return set_pattern_command(self.hex)


class DriverCore:
    """Decides what to send when; the shell does the serial I/O and the clock."""

    def __init__(self, config: DriverConfig, fallback_hex: str, now_ns: int) -> None:
        self.config = config
        self.fallback_hex = fallback_hex
        # A token bucket, not a minimum interval: with 50 Hz in and a 50 Hz cap, a strict
        # 20 ms gap made every sample that came a little early wait for its slot (the
        # measured sample-to-latch delay was 16 ms instead of 7). Two tokens absorb the
        # jitter only while the bucket refills faster than the stream spends it: at equal
        # rates it sits at its floor, hence the default cap of twice the stream's rate.
        # The long-run rate never exceeds max_rate_hz.
        self.rate_per_ns = config.max_rate_hz / 1e9
        self.burst = 2.0
        self.tokens = 1.0
        self._token_t_ns = now_ns
        self.fallback_after_ns = round(config.fallback_after_s * 1e9)
        self.max_lead_ns = round(config.max_lead_s * 1e9)
        self.pending: Command | None = None
        self.in_flight: Command | None = None
        # The own time of the freshest config taken; start counts as one, so the
        # fallback goes on if none comes.
        self.last_config_ns = now_ns
        self.fallback_applied = False
        self.board_hex: str | None = None
        # One byte is 10 bits on the wire (8N1, docs/ris-board.md, Serial link).
        self.ns_per_byte = 10 / config.baud * 1e9
        self.delays_ns: deque[int] = deque(maxlen=500)
        self.rtts_ns: deque[int] = deque(maxlen=500)  # command written to its #OK read
        self.stats = {
            "sent": 0,
            "acked": 0,
            "timeouts": 0,
            "rejected": 0,
            "stale": 0,
            "future": 0,
            "superseded": 0,
            "fallbacks": 0,
            "resyncs": 0,
        }

    def offer(self, cfg: RisConfig, now_ns: int) -> Refusal | None:
        """A new config; returns why it was refused, or None."""
        n = self.config.n_elements
        if len(cfg.bits) != n:
            self.stats["rejected"] += 1
            return Refusal(
                "rejected", f"seq {cfg.seq}: {len(cfg.bits)} elements, the board has {n}"
            )
        for name in ("t_target_ns", "t_source_ns"):
            t = getattr(cfg, name)
            if t is not None and t - now_ns > self.max_lead_ns:
                self.stats["future"] += 1
                return Refusal("future", f"seq {cfg.seq}: {name} {(t - now_ns) / 1e6:.0f} ms ahead")
        t_fresh = self._own_time_ns(cfg, now_ns)
        if now_ns - t_fresh > self.fallback_after_ns:
            self.stats["stale"] += 1
            return Refusal("stale", f"seq {cfg.seq}: {(now_ns - t_fresh) / 1e6:.0f} ms old")
        if self.pending is not None and self.pending.source == "config":
            self.stats["superseded"] += 1
        self.pending = Command(cfg.hex, "config", cfg, t_fresh_ns=t_fresh)
        self.last_config_ns = max(self.last_config_ns, t_fresh)
        self.fallback_applied = False
        return None

    @staticmethod
    def _own_time_ns(cfg: RisConfig, now_ns: int) -> int:
        """When a config's information is from: its source sample, else its target,
        else its arrival; never later than now (a clock a little ahead)."""
        t = cfg.t_source_ns if cfg.t_source_ns is not None else cfg.t_target_ns
        return now_ns if t is None else min(t, now_ns)

    def _stale(self, cmd: Command, now_ns: int) -> bool:
        return cmd.t_fresh_ns is not None and now_ns - cmd.t_fresh_ns > self.fallback_after_ns

    def _refill(self, now_ns: int) -> None:
        elapsed = max(0, now_ns - self._token_t_ns)
        self.tokens = min(self.burst, self.tokens + elapsed * self.rate_per_ns)
        self._token_t_ns = max(now_ns, self._token_t_ns)

    def next_command(self, now_ns: int) -> Command | None:
        if self.in_flight is not None:
            return None
        self._refill(now_ns)
        if self.tokens < 1.0:
            return None
        if self.pending is not None and self._stale(self.pending, now_ns):
            # It waited too long (for the line, a token, a retry, a frozen process):
            # never sent; the fallback is due now instead, as its source is the newest.
            self.pending = None
            self.stats["stale"] += 1
        cmd = None
        if self.pending is not None:
            cmd, self.pending = self.pending, None
        elif not self.fallback_applied and now_ns - self.last_config_ns >= self.fallback_after_ns:
            cmd = Command(self.fallback_hex, "fallback", None)
        if cmd is not None:
            self.in_flight = cmd
            self.tokens -= 1.0
            self.stats["sent"] += 1
        return cmd

    def next_deadline_ns(self, now_ns: int) -> int:
        """When next_command could next return something without new input."""
        self._refill(now_ns)
        # Rounded up: a token 1e-10 short rounded to "now", and the loop asked again at
        # once without time having passed for the refill.
        slot = now_ns + max(0, math.ceil((1.0 - self.tokens) / self.rate_per_ns))
        if self.pending is not None:
            return max(now_ns, slot)
        if not self.fallback_applied:
            return max(slot, self.last_config_ns + self.fallback_after_ns)
        return now_ns + 10**9

    def on_ok(self, t_sent_ns: int, now_ns: int) -> RisApplied:
        cmd = self.in_flight
        assert cmd is not None, "on_ok without a command in flight"
        self.in_flight = None
        self.board_hex = cmd.hex
        self.stats["acked"] += 1
        self.rtts_ns.append(now_ns - t_sent_ns)
        if cmd.source == "fallback":
            self.fallback_applied = True
            self.stats["fallbacks"] += 1
        cfg = cmd.config
        delay = None
        if cfg is not None and cfg.t_source_ns is not None:
            delay = self.latch_ns(cmd, t_sent_ns) - cfg.t_source_ns
            self.delays_ns.append(delay)
        return RisApplied(
            seq=cfg.seq if cfg else -1,
            hex=cmd.hex,
            t_sent_ns=t_sent_ns,
            t_applied_ns=now_ns,
            rtt_ns=now_ns - t_sent_ns,
            source=cmd.source,
            kind=cfg.kind if cfg else None,
            mode=cfg.mode if cfg else None,
            t_target_ns=cfg.t_target_ns if cfg else None,
            t_source_ns=cfg.t_source_ns if cfg else None,
            delay_ns=delay,
        )

    def latch_ns(self, cmd: Command, t_sent_ns: int) -> int:
        """When the board latched a command written at t_sent_ns: it latches once the
        whole command has arrived, its wire time at the baud rate after the write
        (docs/ris-board.md, Timing). Not the #OK's arrival less the reply's wire time:
        the adapter's latency timer holds the reply back up to 16 ms after the latch."""
        return t_sent_ns + round(len(cmd.wire) * self.ns_per_byte)

    def delay_stats_ms(self) -> dict[str, float | None]:
        """The measured sample-to-latch delay: what t_pred should be."""
        d = sorted(self.delays_ns)
        if not d:
            return {"delay_p50_ms": None, "delay_p90_ms": None, "delay_p99_ms": None}
        return {f"delay_p{q}_ms": d[min(len(d) - 1, len(d) * q // 100)] / 1e6 for q in (50, 90, 99)}

    def rtt_stats_ms(self) -> dict[str, float | None]:
        """The board's round trip, write to #OK, over the last acks: the serial link's
        health at a glance (docs/ris-board.md, Timing)."""
        r = self.rtts_ns
        if not r:
            return {"board_rtt_last_ms": None, "board_rtt_p50_ms": None, "board_rtt_max_ms": None}
        return {
            "board_rtt_last_ms": r[-1] / 1e6,
            "board_rtt_p50_ms": sorted(r)[len(r) // 2] / 1e6,
            "board_rtt_max_ms": max(r) / 1e6,
        }

    def on_timeout(self) -> None:
        """No #OK in time: the shell resynchronises; retry unless something newer waits."""
        cmd = self.in_flight
        self.in_flight = None
        self.stats["timeouts"] += 1
        self.stats["resyncs"] += 1
        if cmd is not None and self.pending is None and cmd.attempt < self.config.max_retries:
            self.pending = dataclasses.replace(cmd, attempt=cmd.attempt + 1)


def parse_pattern_reply(line: bytes) -> str | None:
    m = PATTERN_REPLY_RE.fullmatch(line.strip().upper())
    return m.group(1).decode() if m else None
