"""MAVLink frame synchronisation that keeps every undamaged frame. Pure: no I/O.

pymavlink's robust parser drops whatever it consumed for a frame that fails its
CRC, so a noise byte that looks like a start byte (a 1-in-128 chance) swallows up
to 255 bytes of good frames behind it (docs/mavlink.md, Framing and
resynchronisation). Here a candidate is only accepted when its CRC (with the
message's CRC_EXTRA) checks; otherwise the search resumes one byte after the false
start, so a good frame is lost only if noise overwrote it.
"""

from __future__ import annotations

import binascii
from collections.abc import Callable, Iterator

STX_V2 = 0xFD
STX_V1 = 0xFE
HEADER_V2 = 10  # STX, len, incompat, compat, seq, sysid, compid, msgid x3
HEADER_V1 = 6  # STX, len, seq, sysid, compid, msgid
SIGNED = 0x01  # incompat flag: a 13-byte signature follows the checksum
SIGNATURE_LEN = 13
# False starts looked past in one datagram from a ground station before the rest of it
# is given up: a station's datagram has none (whole frames, back to back), and a
# datagram made of them must not cost a check per byte.
MAX_FALSE_STARTS = 8


# Bit reversal of a byte: CRC-16/MCRF4XX is CRC-CCITT (polynomial 0x1021) with its
# input and output reflected, so it is binascii's CRC-CCITT in C over the bit-reversed
# bytes, reversed: 25 times faster than a loop in Python over the bytes (3.5 against
# 85 us for a 265-byte frame), which is what every frame a ground station sends up costs.
_REV8 = bytes(int(f"{b:08b}"[::-1], 2) for b in range(256))


def _rev16(x: int) -> int:
    return _REV8[x & 0xFF] << 8 | _REV8[x >> 8]


def x25(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """MAVLink's CRC-16/MCRF4XX (X.25)."""
    return _rev16(binascii.crc_hqx(bytes(data).translate(_REV8), _rev16(crc)))


def frame_msgid(frame: bytes, i: int = 0) -> int:
    """The message id in the header of the frame at ``frame[i]`` (v2 or v1)."""
    if frame[i] == STX_V1:
        return frame[i + 5]
    return frame[i + 7] | frame[i + 8] << 8 | frame[i + 9] << 16


class FrameSync:
    """Feed bytes, get whole validated frames. ``crc_extra(msgid)`` gives the
    message's CRC_EXTRA, or None for an unknown message (treated as damage)."""

    def __init__(self, crc_extra: Callable[[int], int | None]) -> None:
        self.crc_extra = crc_extra
        self.buf = bytearray()
        self.frames = 0
        self.bad_bytes = 0  # skipped: noise, or frames that failed their check

    def _check(self, buf: bytes | bytearray, i: int, n: int) -> tuple[str, int]:
        """("ok" | "bad" | "short", frame length) of the candidate frame at buf[i]."""
        stx = buf[i]
        if stx not in (STX_V2, STX_V1):
            return "bad", 0
        header = HEADER_V2 if stx == STX_V2 else HEADER_V1
        if n - i < header:
            return "short", 0
        length = buf[i + 1]
        total = header + length + 2
        if stx == STX_V2:
            flags = buf[i + 2]
            if flags & ~SIGNED:  # an incompat flag we do not know: not a frame
                return "bad", 0
            if flags & SIGNED:
                total += SIGNATURE_LEN
            msgid = buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16
        else:
            msgid = buf[i + 5]
        if n - i < total:
            return "short", total
        extra = self.crc_extra(msgid)
        if extra is None:
            return "bad", 0
        end = i + header + length
        crc = x25(bytes((extra,)), x25(memoryview(buf)[i + 1 : end]))
        return ("ok" if crc == (buf[end] | buf[end + 1] << 8) else "bad"), total

    def frame_at(self, data: bytes, i: int = 0) -> int | None:
        """The message id of the whole validated frame that starts at ``data[i]``, if one
        does."""
        if self._check(data, i, len(data))[0] != "ok":
            return None
        return frame_msgid(data, i)

    def datagram(self, data: bytes) -> tuple[list[bytes], int]:
        """The whole validated frames of one datagram, and how many of its bytes are in
        none (a frame cut short, noise, a message this dialect does not know). MAVLink
        over UDP carries whole frames, one or more a datagram: nothing is kept for the
        next one. After a false start the search resumes at the next start byte, at most
        ``MAX_FALSE_STARTS`` times; the rest is then given up."""
        frames: list[bytes] = []
        n, i, false_starts, good = len(data), 0, 0, 0
        while i < n:
            if data[i] in (STX_V2, STX_V1):
                status, total = self._check(data, i, n)
                if status == "ok":
                    frames.append(data[i : i + total])
                    good += total
                    i += total
                    continue
                false_starts += 1
                if false_starts > MAX_FALSE_STARTS:
                    break
            starts = [j for j in (data.find(STX_V2, i + 1), data.find(STX_V1, i + 1)) if j >= 0]
            i = min(starts) if starts else n
        self.frames += len(frames)
        self.bad_bytes += n - good
        return frames, n - good

    def flush(self) -> bytes:
        """The bytes still waiting for the rest of a frame, given up (a datagram link's
        frame never continues in the next datagram)."""
        rest = bytes(self.buf)
        self.buf.clear()
        self.bad_bytes += len(rest)
        return rest

    def feed(self, data: bytes) -> Iterator[bytes]:
        """The whole validated frames in ``data`` (and what came before it)."""
        for chunk, is_frame in self.segments(data):
            if is_frame:
                yield chunk

    def segments(self, data: bytes) -> Iterator[tuple[bytes, bool]]:
        """Every byte fed, in order, once it is decided: ``(frame, True)`` for each
        validated frame, ``(run, False)`` for a run of bytes that are none (noise, a
        damaged frame, a frame of a message this dialect does not know). Joined they
        are the stream as it came, but for an incomplete frame still waiting in the
        buffer: what mav-ingest forwards to ground stations (docs/mavlink.md)."""
        buf = self.buf
        buf += data
        i, n = 0, len(buf)
        skipped = 0  # start of the run of bytes that are no frame, up to i
        while i < n:
            status, total = self._check(buf, i, n)
            if status == "ok":
                if skipped < i:
                    yield bytes(buf[skipped:i]), False
                self.frames += 1
                yield bytes(buf[i : i + total]), True
                i += total
                skipped = i
                continue
            if status == "bad":
                i += 1  # a false start or noise: look again one byte on
                self.bad_bytes += 1
                continue
            # Incomplete. If a whole valid frame already starts further on, this was a
            # false start: take that frame now instead of waiting up to 255 bytes.
            for j in range(i + 1, n):
                if buf[j] in (STX_V2, STX_V1) and self._check(buf, j, n)[0] == "ok":
                    self.bad_bytes += j - i
                    i = j
                    break
            else:
                break  # wait for more bytes
        if skipped < i:
            yield bytes(buf[skipped:i]), False
        del buf[:i]
