"""An MCAP reader for files as they are, not as they should be: cut by a killed writer,
bit-flipped, zero-filled, or not MCAP at all. No zenoh, no numpy.

mcap's own StreamReader, like the ``mcap recover`` of mcap's Rust CLI, stops at the first
record that does not decode. This reader walks the records in file order and skips what
is damaged instead: a record whose fields do not fill its length exactly, and a chunk
whose compression is unknown, that does not decompress to its stated size or whose CRC
does not match. It then resynchronises on the next offset where a
plausible record starts: a known opcode, a length under 4 GiB that fits the file, and a
body that parses; after damage it also wants a chunk that checks out in full, or a next
record that parses as well. Each skipped region is reported (offset, bytes, why, and a
chunk's log-time span when its header was readable).

Messages whose Channel record was lost are kept: when a later copy of the channel turns
up (a finished file repeats every channel in its summary section) they take its topic,
otherwise they go under ``lost-channel/<id>``; they are counted either way.
"""

from __future__ import annotations

import contextlib
import io
import mmap
import os
import re
import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from mcap.opcode import Opcode
from mcap.records import Channel, Message, Metadata, Schema

from liveris.errors import LiverisError

MAGIC = b"\x89MCAP0\r\n"
FRAME_BYTES = 9  # opcode (1) and record length (8)
# Ours are chunks of about 1 MB; a length of 4 GiB or more is damage, not data, and the
# resynchronising search below relies on it.
MAX_RECORD_BYTES = 1 << 32
# What a chunk header may claim before it is damage rather than a reason to allocate:
# ours hold about 1 MB, other writers' a few MB. At 2 GiB a 197 KB file of three forged
# chunks (zstd of zeros) took eval to 4.2 GB of memory, and a Pi's OOM killer took eval.
MAX_UNCOMPRESSED_BYTES = 1 << 28
LOST_CHANNEL_PREFIX = "lost-channel/"  # + the channel id: a topic no publisher has
# What is kept in memory for what a file might be: schemas and channels (ours are a few
# KB; protobuf descriptor sets some 100 KB), messages whose channel has not turned up
# (yet), records waiting to know whether the file is chunked. Past these a file is
# forged or hopeless; what does not fit is counted, not kept.
MAX_DEFINITION_BYTES = 64 << 20
MAX_ORPHAN_BYTES = 256 << 20
# What a held message costs besides its payload (its record object and bytes header,
# ~160 B by tracemalloc, rounded up): 8.7 M empty orphans took recover to 2.9 GB.
HELD_MESSAGE_OVERHEAD_BYTES = 256
MAX_HELD_RECORDS = 100_000
MAX_HELD_BYTES = 32 << 20
# The walked part of a mapped file is let go of every so often (LenientReader._release).
RELEASE_BYTES = 64 << 20
MAX_PARSED_CHUNK_BYTES = 8 << 20  # a chunk kept parsed: at most some 60 MB of records
COMPRESSIONS = ("", "zstd", "lz4")

# Record body layouts (MCAP specification): B/H/I/Q little-endian integers, s a string
# (u32 length, UTF-8), b4/b8 bytes with a u32/u64 length, m a string map (u32 byte
# length), a10/a16 an array of 10/16-byte entries (u32 byte length). A Message's data
# is the rest of its body.
LAYOUTS: dict[int, tuple[str, ...]] = {
    Opcode.HEADER: ("s", "s"),
    Opcode.FOOTER: ("Q", "Q", "I"),
    Opcode.SCHEMA: ("H", "s", "s", "b4"),
    Opcode.CHANNEL: ("H", "H", "s", "s", "m"),
    Opcode.MESSAGE: ("H", "I", "Q", "Q"),
    Opcode.CHUNK: ("Q", "Q", "Q", "I", "s", "b8"),
    Opcode.MESSAGE_INDEX: ("H", "a16"),
    Opcode.CHUNK_INDEX: ("Q", "Q", "Q", "Q", "a10", "Q", "s", "Q", "Q"),
    Opcode.ATTACHMENT: ("Q", "Q", "s", "s", "b8", "I"),
    Opcode.ATTACHMENT_INDEX: ("Q", "Q", "Q", "Q", "Q", "s", "s"),
    Opcode.STATISTICS: ("Q", "H", "I", "I", "I", "I", "Q", "Q", "a10"),
    Opcode.METADATA: ("s", "m"),
    Opcode.METADATA_INDEX: ("Q", "Q", "s"),
    Opcode.SUMMARY_OFFSET: ("B", "Q", "Q"),
    Opcode.DATA_END: ("I",),
}
IN_CHUNK = (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE)
_INT = {code: struct.Struct("<" + code) for code in "BHIQ"}
_FRAME = struct.Struct("<BQ")
# Where a record may start: a known opcode and a length whose upper four bytes are zero.
# Zero-width, so that every offset is tried, overlapping ones included.
_CANDIDATE = re.compile(rb"(?=[\x01-\x0f][\x00-\xff]{4}\x00\x00\x00\x00)", re.DOTALL)


class RecordingError(LiverisError, ValueError):
    """A file that cannot be read as a recording at all; the text is one line naming it."""


class _BadRecordError(Exception):
    """A record that does not check out; ``frame_end`` when its frame is still sound (a
    chunk with consistent lengths but bad content) and can be stepped over whole."""

    def __init__(self, reason: str, frame_end: int | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.frame_end = frame_end


def _held_bytes(opcode: int, values: list) -> int:
    """What holding a parsed record costs, roughly: its variable fields and overhead."""
    if opcode == Opcode.MESSAGE:
        return len(values[-1]) + HELD_MESSAGE_OVERHEAD_BYTES
    return sum(len(v) for v in values if isinstance(v, (bytes, str))) + HELD_MESSAGE_OVERHEAD_BYTES


_COMPRESSED_MAGIC = {"zstd": b"\x28\xb5\x2f\xfd", "lz4": b"\x04\x22\x4d\x18"}


def _chunk_fields(view: memoryview, pos: int) -> tuple[list, int, int] | None:
    """A chunk header at pos read by its fields, whatever its record length says:
    ([start, end, uncompressed size, crc, compression], where its stored bytes start,
    where they end by its own records length); None unless that fits the file."""
    head = pos + FRAME_BYTES + 28  # start, end, uncompressed size (Q), crc (I)
    if view[pos] != Opcode.CHUNK or head + 4 > len(view):
        return None
    start, end, size, crc = struct.unpack_from("<QQQI", view, pos + FRAME_BYTES)
    (n,) = struct.unpack_from("<I", view, head)
    data_at = head + 4 + n + 8
    if start > end or n not in (0, 3, 4) or data_at > len(view):
        return None
    compression = bytes(view[head + 4 : head + 4 + n]).decode("latin-1")
    (stored,) = struct.unpack_from("<Q", view, data_at - 8)
    if compression not in COMPRESSIONS or data_at + stored > len(view):
        return None
    return [start, end, size, crc, compression], data_at, data_at + stored


def _chunk_header_at(view: memoryview, pos: int) -> bool:
    """Whether a chunk's header starts at pos, beyond chance: its stored bytes begin as
    its compression's do (a zstd or lz4 frame's magic; uncompressed, as many bytes as
    it claims, starting with a record a chunk may hold). A message's payload read as a
    header (start <= end and four zero bytes for "") once made a file lose all 20 000."""
    found = _chunk_fields(view, pos)
    if found is None:
        return False
    (_, _, size, _, compression), data_at, data_end = found
    if size == 0:
        return False
    if compression:
        magic = _COMPRESSED_MAGIC[compression]
        return bytes(view[data_at : data_at + len(magic)]) == magic
    if data_end - data_at != size or data_at + FRAME_BYTES > len(view):
        return False
    opcode, length = _FRAME.unpack_from(view, data_at)
    return opcode in IN_CHUNK and FRAME_BYTES + length <= size


@dataclass(frozen=True, slots=True)
class Damage:
    offset: int
    length: int
    reason: str
    log_time_ns: tuple[int, int] | None = None  # a skipped chunk's span, header readable


@dataclass
class Salvage:
    """What a lenient read found, as it went."""

    path: str
    size: int = 0
    magic: bool = False
    finished: bool = False  # a footer and the closing magic: the writer finished the file
    messages: int = 0
    topics: dict[str, int] = field(default_factory=dict)
    damage: list[Damage] = field(default_factory=list)
    lost_channels: dict[int, int] = field(default_factory=dict)  # id -> messages kept
    orphans_dropped: int = 0  # messages of an unknown channel past MAX_ORPHAN_BYTES
    definitions_dropped: int = 0  # schemas and channels past MAX_DEFINITION_BYTES
    cut_at: int | None = None  # where a record that runs past the end of the file starts
    first_log_time_ns: int | None = None
    chunks: dict[str, int] = field(default_factory=dict)  # compression ("none") -> taken

    @property
    def intact(self) -> bool:
        return (
            self.finished
            and not self.damage
            and not self.lost_channels
            and not (self.orphans_dropped or self.definitions_dropped)
        )

    @property
    def skipped_bytes(self) -> int:
        return sum(d.length for d in self.damage)

    def describe(self, most: int = 3) -> str:
        """One line (without the path): what was wrong with the file and what was done
        about it."""
        parts = []
        if not self.magic:
            parts.append("no MCAP magic at the start")
        if self.damage:
            where = "; ".join(self.damage_lines()[:most])
            more = f"; {len(self.damage) - most} more" if len(self.damage) > most else ""
            parts.append(
                f"skipped {len(self.damage)} damaged region(s), {self.skipped_bytes} bytes "
                f"({where}{more})"
            )
        if self.lost_channels:
            n = sum(self.lost_channels.values())
            ids = ", ".join(map(str, sorted(self.lost_channels)))
            parts.append(f"{n} messages of lost channel(s) {ids} kept as lost-channel/<id>")
        if self.orphans_dropped or self.definitions_dropped:
            parts.append(
                f"{self.orphans_dropped} messages of unknown channels and "
                f"{self.definitions_dropped} schemas/channels past the memory bounds, left out"
            )
        if not self.finished and self.cut_at is None:
            parts.append("not finished (no footer, as a killed writer leaves it)")
        return "; ".join(parts) or "intact"

    def damage_lines(self) -> list[str]:
        """Each skipped region: bytes, offset, why, and a chunk's log time from the first
        message (s) when its header could be read."""
        out = []
        for d in self.damage:
            text = f"{d.length} bytes at {d.offset}: {d.reason}"
            if d.log_time_ns is not None:
                text += f", log time {self._span(d.log_time_ns)}"
            out.append(text)
        return out

    def _span(self, span: tuple[int, int]) -> str:
        t0 = self.first_log_time_ns
        if t0 is None:
            return f"{span[0]}..{span[1]} ns"
        return f"{(span[0] - t0) / 1e9:+.1f}..{(span[1] - t0) / 1e9:+.1f} s"


class Entry(NamedTuple):
    """A message with the channel it belongs to (a placeholder when that was lost)."""

    channel: Channel
    message: Message


Item = Schema | Channel | Metadata | Entry


def _fields(view: memoryview, pos: int, end: int, layout: tuple[str, ...]) -> tuple[list, int]:
    """The values of a body's fields and where they end; _BadRecordError if any runs past end."""
    out: list[Any] = []
    for code in layout:
        if code in _INT:
            st = _INT[code]
            if pos + st.size > end:
                raise _BadRecordError("a field runs past the record's end")
            out.append(st.unpack_from(view, pos)[0])
            pos += st.size
            continue
        size_st = _INT["Q"] if code == "b8" else _INT["I"]
        if pos + size_st.size > end:
            raise _BadRecordError("a field runs past the record's end")
        n = size_st.unpack_from(view, pos)[0]
        pos += size_st.size
        if n > end - pos:
            raise _BadRecordError("a length runs past the record's end")
        raw = view[pos : pos + n]
        pos += n
        if code == "s":
            out.append(_text(raw))
        elif code == "m":
            out.append(_string_map(raw))
        elif code in ("a10", "a16"):
            if n % int(code[1:]):
                raise _BadRecordError("an index array of a wrong length")
            out.append(None)  # indexes are rebuilt, never read
        else:
            out.append(bytes(raw))
    return out, pos


def _text(raw: memoryview) -> str:
    try:
        return str(raw, "utf-8")
    except UnicodeDecodeError:
        raise _BadRecordError("a string that is not UTF-8") from None


def _string_map(raw: memoryview) -> dict[str, str]:
    out: dict[str, str] = {}
    pos = 0
    while pos < len(raw):
        (key, value), pos = _fields(raw, pos, len(raw), ("s", "s"))
        out[key] = value
    return out


def _decompress(compression: str, data: bytes, size: int) -> bytes | bytearray:
    """At most size + 1 bytes out, whatever the stream claims: damage is not allocated."""
    try:
        if compression == "zstd":
            import zstandard

            out = bytearray()
            with zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data)) as r:
                while len(out) <= size and (piece := r.read(size + 1 - len(out))):
                    out += piece
            return out  # not copied into bytes: a chunk may be hundreds of MB
        if compression == "lz4":
            import lz4.frame  # type: ignore[import-untyped]

            return lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=size + 1)
    except ImportError:
        raise _BadRecordError(f"no {compression} decompressor installed") from None
    except Exception as exc:  # each codec raises its own error type on a damaged stream
        raise _BadRecordError(f"does not decompress ({type(exc).__name__})") from None
    return data


class LenientReader:
    """Records of one MCAP file in file order, damage skipped: Schema, Channel and
    Metadata records as they appear (each id once), and an ``Entry`` per message, after
    its channel. ``salvage`` reports what was found; it is complete once iterated."""

    def __init__(self, path: str | Path, progress: Callable[[int, int], None] | None = None):
        self.path = Path(path)
        self.salvage = Salvage(str(path))
        self._progress = progress
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._orphans: dict[int, list[Message]] = {}
        # The parse of the record a resync settled on: not decompressed twice.
        self._checked: tuple[int, tuple[int, list, int]] | None = None
        # Is the file chunked? Decided by its first sound data record (a chunk, or a
        # message, schema or channel outside one). In a chunked file such records outside
        # the chunks, before its summary, are the stored bytes of a damaged chunk (zstd
        # and "none" keep them verbatim) that a resynchronisation walked into: unchecked
        # (one held a flipped bit, another a flipped topic that then won over the
        # summary's), so left out. Found after damage and before the question is
        # settled, they wait for the answer: a chunk's header where the walk met damage
        # (its length was what broke) says chunked; past MAX_HELD_RECORDS or
        # MAX_HELD_BYTES with no chunk anywhere, the file is taken as one written
        # without chunks (more than any chunk's stored bytes could hold).
        self._chunked: bool | None = None
        self._damaged = False
        self._summary = False  # past DataEnd: schemas and channels there are copies
        self._undecided: list[tuple[int, int, list]] = []  # (offset, opcode, values)
        self._undecided_bytes = 0
        self._outside = 0  # records outside the chunks of a chunked file, left out
        self._definition_bytes = 0  # schemas' and channels' bytes kept (bounded)
        self._buf: mmap.mmap | None = None  # the mapping, while walked
        self._released = 0  # pages before this offset let go of
        self._orphan_bytes = 0

    def __iter__(self) -> Iterator[Item]:
        with self._mapped() as view:
            yield from self._walk(view)
        if self._progress is not None:
            self._progress(self.salvage.size, self.salvage.size)
        yield from self._settle(chunked=bool(self._chunked))
        if self._outside:
            self._damage(
                0,
                0,
                f"{self._outside} record(s) outside the chunks of a chunked file "
                "(a damaged chunk's stored bytes): unchecked, left out",
                None,
            )
        yield from self._leftover_orphans()

    @contextlib.contextmanager
    def _mapped(self) -> Iterator[memoryview]:
        """The file as one buffer, mapped rather than read: recover streams a flight of
        any size through it."""
        with contextlib.ExitStack() as stack:
            try:
                f = stack.enter_context(open(self.path, "rb"))
                size = os.fstat(f.fileno()).st_size
            except OSError as exc:
                raise RecordingError(f"cannot read {self.path}: {exc.strerror}") from None
            self.salvage.size = size
            if size == 0:
                raise RecordingError(f"{self.path}: empty file, not a recording")
            try:
                buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
            except (OSError, ValueError) as exc:  # a pipe or a device cannot be mapped
                raise RecordingError(f"cannot read {self.path}: {exc}") from None
            # A slice still referenced somewhere would make close() raise: then the
            # mapping goes with its last reference instead.
            stack.callback(_close_quietly, buf)
            self._buf, self._released = buf, 0
            with memoryview(buf) as view:
                yield view
            self._buf = None

    # --- the walk ---------------------------------------------------------------------
    def _walk(self, view: memoryview) -> Iterator[Item]:
        size = len(view)
        pos = 0
        if bytes(view[:8]) == MAGIC:
            self.salvage.magic = True
            pos = 8
        else:
            pos = self._resync(view, 0)
            if pos >= size:
                raise RecordingError(
                    f"{self.path}: not an MCAP file (no MCAP magic, and no record in {size} bytes)"
                )
            if pos:
                self._damage(0, pos, "not an MCAP record", None)
        done = shown = 0
        while pos < size:
            if bytes(view[pos : pos + 8]) == MAGIC:  # the closing magic, or a second file
                pos += 8
                continue
            try:
                opcode, values, end = self._record(view, pos)
            except _BadRecordError as bad:
                pos = self._skip(view, pos, bad)
                continue
            yield from self._top_level(pos, opcode, values)
            if opcode == Opcode.FOOTER and size - end == 8 and bytes(view[end:]) == MAGIC:
                self.salvage.finished = True
                return
            pos = end
            done += 1
            # every 256 records, or every MiB: a recorder's chunk is about one
            if self._progress is not None and (done % 256 == 0 or pos - shown >= 1 << 20):
                self._progress(pos, size)
                shown = pos
            if pos - self._released >= RELEASE_BYTES:
                self._release(pos)

    def _release(self, pos: int) -> None:
        """Let go of the pages of the file already walked: they stay in the page cache,
        but counted in this process's memory a 1 GB file read as 1.1 GB of RSS. The walk
        never goes back; were it to, the pages would be read in again."""
        end = pos - pos % mmap.PAGESIZE
        if self._buf is not None and end > self._released and hasattr(mmap, "MADV_DONTNEED"):
            with contextlib.suppress(OSError, ValueError):
                self._buf.madvise(mmap.MADV_DONTNEED, self._released, end - self._released)
        self._released = end

    def _skip(self, view: memoryview, pos: int, bad: _BadRecordError) -> int:
        """Step over a damaged record: by its own frame when that is sound, else to the
        next offset where a plausible record starts."""
        # A chunk's log times are worth reporting when its header can be trusted: its
        # frame was sound, or the file simply ends inside it.
        span = self._chunk_span(view, pos)
        reframed = self._reframed_chunk(view, pos) if bad.frame_end is None else None
        if reframed is not None:
            # its record length broke, its content checks out: taken, framed by its own
            # records length (the walk reads it again from the parse kept here)
            self._damage(pos, 0, f"{bad.reason}; framed by its content, which checks", span)
            self._checked = (pos, reframed)
            return pos
        if self._chunked is None and _chunk_header_at(view, pos):
            # a chunk whose frame broke: the file is chunked, and what a resync finds
            # next may be its stored bytes (a one-chunk file's were kept unchecked)
            self._chunked = True
            self._outside += len(self._undecided)
            self._undecided, self._undecided_bytes = [], 0
        if bad.frame_end is not None:
            self._damage(pos, bad.frame_end - pos, bad.reason, span)
            return bad.frame_end
        nxt = self._resync(view, pos + 1)
        if nxt >= len(view) and bad.reason.startswith("runs past the end"):
            self.salvage.cut_at = pos
            self._damage(pos, nxt - pos, f"cut: the file ends inside a {_name(view[pos])}", span)
        else:
            self._damage(pos, nxt - pos, bad.reason, None)
        return nxt

    def _reframed_chunk(self, view: memoryview, pos: int) -> tuple[int, list, int] | None:
        """A chunk whose record length broke, by its own records length, when its
        content checks out: its CRC, or (written without one) its decompressed size.
        A flipped bit in a chunk's length cost the whole chunk."""
        found = _chunk_fields(view, pos)
        if found is None:
            return None
        fields, data_at, data_end = found
        if fields[3] == 0 and not fields[4]:
            return None  # no CRC and stored as is: nothing would check it
        if fields[2] > MAX_UNCOMPRESSED_BYTES or data_end - data_at > MAX_UNCOMPRESSED_BYTES:
            return None  # never copied: a forged records length could span the file
        values = [*fields, bytes(view[data_at:data_end])]
        try:
            values[5] = self._chunk_records(values, data_end)
            # and a record (or the end) where it now ends: lz4 ignores what follows its
            # frame, so a records length that swallowed 16 later chunks still checked
            if data_end < len(view) and bytes(view[data_end : data_end + 8]) != MAGIC:
                self._parse(view, data_end, deep=False)
        except _BadRecordError:
            return None
        return Opcode.CHUNK, values, data_end

    def _damage(self, offset: int, length: int, reason: str, span: tuple[int, int] | None) -> None:
        self._damaged = True
        self.salvage.damage.append(Damage(offset, length, reason, span))

    def _chunk_span(self, view: memoryview, pos: int) -> tuple[int, int] | None:
        if view[pos] != Opcode.CHUNK or pos + FRAME_BYTES + 16 > len(view):
            return None
        start, end = struct.unpack_from("<QQ", view, pos + FRAME_BYTES)
        return (start, end) if start <= end else None

    def _resync(self, view: memoryview, start: int) -> int:
        for m in _CANDIDATE.finditer(view, start):
            p = m.start()
            try:
                opcode, values, end = self._parse(view, p, deep=True)
                self._plausible_after_damage(view, opcode, values, end)
            except _BadRecordError:
                continue
            self._checked = (p, (opcode, values, end))
            return p
        return len(view)

    def _plausible_after_damage(
        self, view: memoryview, opcode: int, values: list, end: int
    ) -> None:
        """A record found by searching damaged bytes: a chunk whose CRC matched is its
        own proof; anything else needs a sound next record (or the file's end) too."""
        if opcode == Opcode.CHUNK and values[3] != 0:
            return
        if end == len(view) or bytes(view[end : end + 8]) == MAGIC:
            return
        self._parse(view, end, deep=False)

    # --- one record -------------------------------------------------------------------
    def _frame(self, view: memoryview, pos: int) -> int:
        """The end of the record at pos; _BadRecordError unless its opcode is known and
        it fits."""
        if pos + FRAME_BYTES > len(view):
            raise _BadRecordError("runs past the end of the file")
        opcode, length = _FRAME.unpack_from(view, pos)
        if opcode not in LAYOUTS:
            raise _BadRecordError(f"unknown opcode 0x{opcode:02x}")
        if length >= MAX_RECORD_BYTES:
            raise _BadRecordError(f"implausible record length {length}")
        end = pos + FRAME_BYTES + length
        if end > len(view):
            raise _BadRecordError("runs past the end of the file")
        return end

    def _record(self, view: memoryview, pos: int) -> tuple[int, list, int]:
        if self._checked is not None and self._checked[0] == pos:
            parsed, self._checked = self._checked[1], None
            return parsed
        return self._parse(view, pos, deep=True)

    def _parse(self, view: memoryview, pos: int, deep: bool) -> tuple[int, list, int]:
        """(opcode, field values, end) of the record at pos; deep: a chunk's content too,
        its values[5] then the records inside it."""
        end = self._frame(view, pos)
        opcode = view[pos]
        values, body_end = _fields(view, pos + FRAME_BYTES, end, LAYOUTS[opcode])
        if opcode == Opcode.MESSAGE:
            values.append(bytes(view[body_end:end]))
        elif body_end != end:
            # The specification lets records grow fields at the end, but no writer adds
            # any: trailing bytes mean a damaged length, which would swallow what follows.
            raise _BadRecordError(f"{_name(opcode)} lengths disagree")
        if opcode == Opcode.CHUNK and deep:
            values[5] = self._chunk_records(values, end)
        return opcode, values, end

    def _chunk_records(self, values: list, end: int) -> list[tuple[int, list]] | memoryview:
        """The records inside a chunk, every one checked; _BadRecordError stepping over
        the chunk. A large chunk gives its checked bytes, parsed again as they are taken:
        kept parsed, 256 MiB of small messages took 2.9 GB. Small chunks (the recorder's
        are a second of flight) stay parsed: a second parse of every chunk made reading a
        10-minute flight 1.5 times slower."""
        start_ns, end_ns, size, crc, compression, data = values
        if compression not in COMPRESSIONS:
            raise _BadRecordError(f"chunk of unknown compression {compression[:20]!r}", end)
        if size > MAX_UNCOMPRESSED_BYTES or start_ns > end_ns:
            raise _BadRecordError("chunk header out of bounds", end)
        raw = _decompress(compression, data, size)
        if len(raw) != size:
            raise _BadRecordError(f"chunk decompresses to {len(raw)} bytes, not {size}", end)
        if crc != 0 and zlib.crc32(raw) != crc:
            raise _BadRecordError("chunk CRC mismatch", end)
        inner = memoryview(raw)
        try:
            if size <= MAX_PARSED_CHUNK_BYTES:
                return list(self._inner_records(inner))
            for _record in self._inner_records(inner):
                pass
        except _BadRecordError as bad:
            raise _BadRecordError(bad.reason, end) from None
        return inner

    def _inner_records(self, inner: memoryview) -> Iterator[tuple[int, list]]:
        pos = 0
        while pos < len(inner):
            try:
                opcode, fields_, pos = self._parse(inner, pos, deep=False)
            except _BadRecordError as bad:
                raise _BadRecordError(f"chunk content: {bad.reason}") from None
            if opcode not in IN_CHUNK:
                raise _BadRecordError(f"chunk content: a {_name(opcode)}")
            yield opcode, fields_

    # --- what a record means ----------------------------------------------------------
    def _top_level(self, pos: int, opcode: int, values: list) -> Iterator[Item]:
        if opcode == Opcode.DATA_END:
            self._summary = True
        if opcode == Opcode.CHUNK:
            if self._chunked is None:
                yield from self._settle(chunked=True)
        elif opcode in IN_CHUNK and not (self._summary and opcode != Opcode.MESSAGE):
            if self._chunked is None and not self._damaged:
                yield from self._settle(chunked=False)  # a file written without chunks
            if self._chunked is None:
                self._undecided.append((pos, opcode, values))
                self._undecided_bytes += _held_bytes(opcode, values)
                if (
                    len(self._undecided) >= MAX_HELD_RECORDS
                    or self._undecided_bytes >= MAX_HELD_BYTES
                ):
                    yield from self._settle(chunked=False)
                return
            if self._chunked:
                self._outside += 1
                return
        yield from self._take(opcode, values)

    def _settle(self, chunked: bool) -> Iterator[Item]:
        """The file is (or is not) chunked: what waited for that is taken or left out."""
        self._chunked = chunked
        held, self._undecided = self._undecided, []
        self._undecided_bytes = 0
        if chunked:
            self._outside += len(held)
            return
        for _pos, opcode, values in held:
            yield from self._take(opcode, values)

    def _take(self, opcode: int, values: list) -> Iterator[Item]:
        if opcode == Opcode.CHUNK:
            kind = values[4] or "none"
            self.salvage.chunks[kind] = self.salvage.chunks.get(kind, 0) + 1
            content = values[5]
            if isinstance(content, memoryview):
                content = self._inner_records(content)
            for inner_op, inner_values in content:
                yield from self._take(inner_op, inner_values)
        elif opcode == Opcode.SCHEMA:
            sid, name, encoding, data = values
            if sid != 0 and sid not in self._schemas and self._budget(len(data) + len(name)):
                schema = Schema(id=sid, name=name, encoding=encoding, data=data)
                self._schemas[sid] = schema
                yield schema
        elif opcode == Opcode.CHANNEL:
            cid, schema_id, topic, encoding, metadata = values
            size = len(topic) + sum(len(k) + len(v) for k, v in metadata.items())
            if cid not in self._channels and self._budget(size):
                channel = Channel(
                    id=cid,
                    topic=topic,
                    message_encoding=encoding,
                    metadata=metadata,
                    schema_id=schema_id,
                )
                self._channels[cid] = channel
                yield channel
                for message in self._orphans.pop(cid, []):  # a later copy: its topic back
                    yield self._entry(channel, message)
        elif opcode == Opcode.MESSAGE:
            cid, sequence, log_time, publish_time, data = values
            message = Message(
                channel_id=cid,
                sequence=sequence,
                log_time=log_time,
                publish_time=publish_time,
                data=data,
            )
            channel = self._channels.get(cid)
            if channel is None:
                self._orphan_bytes += _held_bytes(opcode, values)
                if self._orphan_bytes > MAX_ORPHAN_BYTES:  # held in memory: bounded
                    self.salvage.orphans_dropped += 1
                else:
                    self._orphans.setdefault(cid, []).append(message)
            else:
                yield self._entry(channel, message)
        elif opcode == Opcode.METADATA:
            yield Metadata(name=values[0], metadata=values[1])

    def _budget(self, size: int) -> bool:
        """Whether one more schema or channel fits in what definitions may take: a
        50 KB file of forged schemas otherwise took recover to 3.1 GB."""
        if self._definition_bytes + size > MAX_DEFINITION_BYTES:
            self.salvage.definitions_dropped += 1
            return False
        self._definition_bytes += size
        return True

    def _entry(self, channel: Channel, message: Message) -> Entry:
        s = self.salvage
        s.messages += 1
        s.topics[channel.topic] = s.topics.get(channel.topic, 0) + 1
        if s.first_log_time_ns is None or message.log_time < s.first_log_time_ns:
            s.first_log_time_ns = message.log_time
        return Entry(channel, message)

    def _leftover_orphans(self) -> Iterator[Item]:
        for cid, messages in sorted(self._orphans.items()):
            placeholder = Channel(
                id=cid,
                topic=f"{LOST_CHANNEL_PREFIX}{cid}",
                message_encoding="",
                metadata={},
                schema_id=0,
            )
            yield placeholder
            self.salvage.lost_channels[cid] = len(messages)
            for message in messages:
                yield self._entry(placeholder, message)
        self._orphans.clear()


def _close_quietly(buf: mmap.mmap) -> None:
    with contextlib.suppress(BufferError):
        buf.close()


def _name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.replace("_", " ").title().replace(" ", "") + " record"
    except ValueError:
        return f"record of opcode 0x{opcode:02x}"
