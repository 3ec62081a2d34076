"""A byte-level fake of the RIS board on a pty (docs/ris-board.md), quirks included.

- commands end in ``\\n`` only; ``\\r`` or any character outside 0-9, A-Z, ``-``, ``=``
  (after case folding; ``!``/``?`` start a command) clears the 128-character buffer,
  so ``...\\r\\n`` is silently lost;
- ``!0x`` + exactly the board's hex digit count latches and answers ``#OK``; a wrong
  length or bad hex answers nothing and leaves the pattern;
- whatever arrives while a command is processed is dropped (never pipeline);
- with ``model_wire_time`` the command's bytes and the reply take their serial time at
  ``baud`` (10 bits a byte), plus an optional FTDI ``latency_timer_s`` on the reply.
"""

from __future__ import annotations

import os
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from liveris.lab.fakes.transport import PtyTransport

BUFFER_CHARS = 128
ALLOWED = set(b"0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZ-=!?")


@dataclass(slots=True)
class BoardLog:
    latched: list[tuple[int, str]] = field(default_factory=list)  # (t_ns, hex)
    lines: list[bytes] = field(default_factory=list)  # every complete line seen
    dropped_busy: int = 0
    ignored: int = 0


class FakeRisBoard:
    def __init__(
        self,
        n_elements: int = 120,
        baud: int = 115200,
        model_wire_time: bool = True,
        latency_timer_s: float = 0.0,
        processing_s: float = 0.0002,
        link: str | None = None,
        on_latch: Callable[[int, str], None] | None = None,
    ) -> None:
        self.n_digits = -(-n_elements // 4)
        self.baud = baud
        self.model_wire_time = model_wire_time
        self.latency_timer_s = latency_timer_s
        self.processing_s = processing_s
        self._replied = False  # whether the command being processed was answered
        self.pattern = "0" * self.n_digits  # boots all off
        self.log = BoardLog()
        self.silent = False  # answer nothing at all (fault injection)
        self.garbage = False  # answer line noise instead of #OK (fault injection)
        self.changed = threading.Condition()
        self._stop = threading.Event()
        self.on_latch = on_latch
        self._pty = PtyTransport(link)
        self._master = self._pty._master
        self.device = self._pty.description
        self._thread = threading.Thread(target=self._run, name="fake-ris-board", daemon=True)

    def __enter__(self) -> FakeRisBoard:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2)
        self._pty.close()

    def _wire_s(self, n_bytes: int) -> float:
        return n_bytes * 10 / self.baud if self.model_wire_time else 0.0

    def _reply(self, text: bytes) -> None:
        # Busy until the reply: what came meanwhile is dropped, what comes after the
        # reply is the next command (a driver may answer an #OK at once).
        self._drain_while_busy()
        self._replied = True
        if self.silent:
            return
        if self.garbage:
            text = bytes((b * 37 + 11) % 256 for b in text) + b"\n"
        time.sleep(self._wire_s(len(text)) + self.latency_timer_s)
        os.write(self._master, text)

    def _drain_while_busy(self) -> None:
        while select.select([self._master], [], [], 0)[0]:
            try:
                data = os.read(self._master, 4096)
            except OSError:
                return
            self.log.dropped_busy += data.count(b"\n")

    def _execute(self, line: bytes, t_first_ns: int) -> None:
        self._replied = False
        # The last byte arrives one wire time after the first.
        done_at = t_first_ns / 1e9 + self._wire_s(len(line) + 1)
        wait_s = max(0.0, done_at - time.time()) + self.processing_s
        if wait_s > 0:  # not even sleep(0): at 0 the latch is the time the line was read
            time.sleep(wait_s)
        self.log.lines.append(line)
        if line.startswith(b"!0X"):
            digits = line[3:].decode()
            if len(digits) == self.n_digits and all(c in "0123456789ABCDEF" for c in digits):
                t_ns = time.time_ns()
                with self.changed:
                    self.pattern = digits
                    self.log.latched.append((t_ns, digits))
                    self.changed.notify_all()
                # The board answers as it latches; telling the bus is the sim's business
                # and must not lengthen the driver's round trip.
                self._reply(b"#OK\n")
                if self.on_latch is not None:
                    self.on_latch(t_ns, digits)
            else:
                self.log.ignored += 1
        elif line == b"?PATTERN":
            self._reply(b"#0X" + self.pattern.encode() + b"\n")
        elif line == b"?VEXT":
            self._reply(b"#12.03 V\n")
        elif line == b"?SERIALNO":
            self._reply(b"#SerNo:   0\n")
        elif line == b"!RESET":
            self.pattern = "0" * self.n_digits
            time.sleep(0.55)
            self._reply(b"Firmware version: 1.1\nRow count: 16\nColumn count: 16\n#READY!\n")
        else:
            self.log.ignored += 1
        if not self._replied:  # silently processed: busy until now
            self._drain_while_busy()

    def _run(self) -> None:
        buf = bytearray()
        t_first_ns = 0
        while not self._stop.is_set():
            if not select.select([self._master], [], [], 0.05)[0]:
                continue
            try:
                data = os.read(self._master, 4096)
            except OSError:
                return
            for i, byte in enumerate(data):
                if byte == ord("\n"):
                    if buf:
                        line = bytes(buf)
                        buf.clear()
                        rest = data[i + 1 :]
                        self.log.dropped_busy += rest.count(b"\n")  # arrived while busy
                        self._execute(line, t_first_ns)
                        break
                    continue
                c = ord(chr(byte).upper()) if 97 <= byte <= 122 else byte
                if c not in ALLOWED or len(buf) >= BUFFER_CHARS:
                    buf.clear()
                    continue
                if not buf:
                    t_first_ns = time.time_ns()
                buf.append(c)

    def wait_latched(self, count: int, timeout_s: float) -> bool:
        """Wait until at least ``count`` patterns have been latched."""
        deadline = time.monotonic() + timeout_s
        with self.changed:
            while len(self.log.latched) < count:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self.changed.wait(remaining)
        return True
