"""ArduPilot DataFlash (``.bin``) logs, read through numpy over a memory map.

A log is a run of records: the bytes ``0xA3 0x95``, a type id, then that type's fields
packed little-endian without padding. Type 128 (FMT) defines a type: its id, its record
length (the three head bytes included), its name, a format string with one character
per field (``FORMAT_CHARS``) and the comma-separated column names.

Our own reader, not pymavlink's ``DFReader``: that one makes a Python object of every
record and filters them in Python, about 5 MB/s (97 s and 1.6 GB for a 500 MB log,
BENCHMARKS.md). Here a short loop over the mapped file only notes where each wanted
record starts; every 16 MiB those records' bytes are gathered at once and viewed
through a numpy structured dtype built from the format string, and the pages behind
are handed back, so memory holds one window and the wanted columns, never the file.

Damage is read past the way pymavlink does: where the bytes are not the head of a
record of a known type, the reader moves to the next ``0xA3 0x95`` whose type is known;
the bytes passed over, a last record cut short and FMT records that define no usable
layout are counted in ``Damage``, for one warning line, not an error. The records of a
layout gather across redefinitions of their type (an FMT before every record costs no
memory per record), and a name has at most ``MAX_LAYOUTS_PER_NAME`` layouts read.
"""

from __future__ import annotations

import mmap
import struct
import sys
from array import array
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from liveris.errors import LiverisError

HEAD = b"\xa3\x95"
HEAD_BYTES = 3  # 0xA3 0x95 and the type id, counted in every FMT length
FMT_TYPE = 128
FMT_LENGTH = 89
_FMT_BODY = struct.Struct("<BB4s16s64s")  # Type, Length, Name, Format, Columns
# Decode the records found so far and release the pages behind them this often: the
# reader's memory is this window, whatever the size of the log.
WINDOW_BYTES = 1 << 24
# Records gathered at once: the gather's index is 8 bytes per byte gathered, so that a
# window of nothing but wanted records does not need eight windows of index.
GATHER_RECORDS = 1 << 15
MAX_REASONS = 8  # bad FMT records described; the rest only counted
# Definitions of one wanted name read (ArduPilot writes a type's once, again on a new
# log): past this, a name's new layouts define nothing usable, as a file made to hold a
# new layout before every record would otherwise cost memory and time per record.
MAX_LAYOUTS_PER_NAME = 16

# Format character -> (numpy type, multiplier), as pymavlink's DFReader.FORMAT_TO_STRUCT
# (and ArduPilot's AP_Logger LogStructure.h): c/C/e/E are hundredths, L is 1e-7 degrees.
FORMAT_CHARS: dict[str, tuple[str, float | None]] = {
    "a": ("(32,)<i2", None),  # int16[32]
    "b": ("i1", None),
    "B": ("u1", None),
    "g": ("<f2", None),
    "h": ("<i2", None),
    "H": ("<u2", None),
    "i": ("<i4", None),
    "I": ("<u4", None),
    "f": ("<f4", None),
    "d": ("<f8", None),
    "n": ("S4", None),
    "N": ("S16", None),
    "Z": ("S64", None),
    "c": ("<i2", 0.01),
    "C": ("<u2", 0.01),
    "e": ("<i4", 0.01),
    "E": ("<u4", 0.01),
    "L": ("<i4", 1.0e-7),
    "M": ("i1", None),  # flight mode, int8 in pymavlink
    "q": ("<i8", None),
    "Q": ("<u8", None),
}

# What a wanted column may be declared as, by the format characters that give it: a
# number to compute with (scaled ones included), an integer (times, instance and core
# numbers, compared exactly), or text. An array (``a``) is none of them.
Kind = Literal["number", "integer", "text"]
KIND_CHARS: dict[str, frozenset[str]] = {
    "number": frozenset("bBghHiIfdcCeELMqQ"),
    "integer": frozenset("bBhHiIMqQ"),
    "text": frozenset("nNZ"),
}
_CHAR_KIND = {"a": "an array", "n": "text", "N": "text", "Z": "text"}
# A wanted type's columns (None: all of them); given as {column: kind}, each is checked
Wanted = Mapping[str, Kind] | Collection[str] | None

ProgressFn = Callable[[int, int], None]  # (bytes scanned, bytes in the file)


class DataFlashError(LiverisError, ValueError):
    """A file that cannot be read as a DataFlash log at all; one line, names the file."""


@dataclass(frozen=True)
class Layout:
    """One FMT definition: a record of ``length`` bytes with these columns."""

    type_id: int
    length: int
    name: str
    format: str
    columns: tuple[str, ...]

    def dtype(self) -> np.dtype:
        """The whole record, head bytes unnamed, fields at their packed offsets."""
        formats, offsets, offset = [], [], HEAD_BYTES
        for c in self.format:
            dt = np.dtype(FORMAT_CHARS[c][0])
            formats.append(dt)
            offsets.append(offset)
            offset += dt.itemsize
        return np.dtype(
            {
                "names": list(self.columns),
                "formats": formats,
                "offsets": offsets,
                "itemsize": self.length,
            }
        )

    def misdeclared(self, kinds: Mapping[str, Kind]) -> str | None:
        """Why a column this layout has is not of the kind wanted of it, or None: a log
        that gives PN as text or TimeUS as an array holds no value the reader can use
        (numpy would turn text "1.5" into a number without a word)."""
        for column, kind in kinds.items():
            if column not in self.columns:
                continue  # missing columns are the importer's to name
            char = self.format[self.columns.index(column)]
            if char not in KIND_CHARS[kind]:
                what = _CHAR_KIND.get(char, "a scaled or floating-point number")
                return (
                    f"{self.name}: column {column} is declared {char!r} ({what}), "
                    f"{'an' if kind == 'integer' else 'a'} {kind} expected"
                )
        return None

    def divisor(self, column: str) -> float | None:
        """pymavlink divides by 1/multiplier rather than multiplying (its note: more
        accurate); the same here, so that the values are the same floats."""
        mult = FORMAT_CHARS[self.format[self.columns.index(column)]][1]
        return None if mult is None else 1 / mult


def layout(type_id: int, length: int, name: bytes, fmt: bytes, columns: bytes) -> Layout:
    """The layout an FMT record describes; ValueError saying why it describes none."""
    try:
        name_s, fmt_s, cols_s = (_cstr(b) for b in (name, fmt, columns))
    except UnicodeDecodeError:
        raise ValueError(f"type {type_id}: name, format or columns not ASCII") from None
    cols = tuple(cols_s.split(",")) if cols_s else ()
    what = f"{name_s or type_id}"
    unknown = sorted(set(fmt_s) - FORMAT_CHARS.keys())
    if unknown:
        raise ValueError(f"{what}: unknown format character {unknown[0]!r}")
    size = HEAD_BYTES + sum(np.dtype(FORMAT_CHARS[c][0]).itemsize for c in fmt_s)
    if size != length:
        raise ValueError(f"{what}: format {fmt_s!r} is {size} bytes, its length says {length}")
    if len(cols) != len(fmt_s) or len(set(cols)) != len(cols) or "" in cols:
        raise ValueError(f"{what}: {len(fmt_s)} fields but columns {cols_s[:60]!r}")
    return Layout(type_id, length, name_s, fmt_s, cols)


def _cstr(b: bytes) -> str:
    return b.split(b"\0", 1)[0].decode("ascii")


@dataclass(frozen=True)
class Damage:
    skipped_bytes: int = 0  # bytes that were no record of a known type, passed over
    skipped_runs: int = 0  # in this many places
    truncated_bytes: int = 0  # a last record cut short by the end of the file
    bad_formats: int = 0  # FMT records that define no usable layout
    bad_format_reasons: tuple[str, ...] = ()  # why, for the first MAX_REASONS of them

    def __bool__(self) -> bool:
        return bool(self.skipped_bytes or self.truncated_bytes or self.bad_formats)

    def describe(self) -> str:
        parts = []
        if self.skipped_bytes:
            where = "one place" if self.skipped_runs == 1 else f"{self.skipped_runs} places"
            parts.append(f"skipped {self.skipped_bytes} bytes that are no record ({where})")
        if self.truncated_bytes:
            parts.append(f"dropped a last record cut short after {self.truncated_bytes} bytes")
        if self.bad_formats:
            n = self.bad_formats
            parts.append(
                f"{n} FMT record{'s' * (n > 1)} defining no usable layout "
                f"({self.bad_format_reasons[0]}{', ...' * (n > 1)})"
            )
        return "; ".join(parts)


@dataclass
class DataFlashLog:
    size_bytes: int
    records: int  # walked, FMT records included
    columns: dict[str, dict[str, np.ndarray]]  # wanted name -> column -> one value a record
    layouts: dict[str, Layout]  # wanted name -> its last definition
    damage: Damage


@dataclass
class _Chunk:
    offsets: np.ndarray
    columns: dict[str, np.ndarray]


@dataclass
class _Walk:
    """The walk's state: which types are known, and the wanted records not yet decoded."""

    buf: np.ndarray
    wanted: Mapping[str, Wanted]
    keep: Mapping[str, tuple[str, int]]
    lengths: list[int] = field(default_factory=lambda: [0] * 256)
    layouts: list[Layout | None] = field(default_factory=lambda: [None] * 256)
    # The offsets of each wanted type's records not yet decoded, by the layout they were
    # written with (records of one layout gather across redefinitions, so that a layout
    # put back costs nothing); ``pending`` is the list of each type's current layout.
    pending: list[array | None] = field(default_factory=lambda: [None] * 256)
    by_layout: dict[Layout, array] = field(default_factory=dict)
    chunks: dict[str, list[_Chunk]] = field(default_factory=dict)
    bad_formats: int = 0
    bad_format_reasons: list[str] = field(default_factory=list)
    last: dict[str, Layout] = field(default_factory=dict)  # each wanted name's newest
    released: int = 0  # the pages before this byte are handed back

    def __post_init__(self) -> None:
        self.lengths[FMT_TYPE] = FMT_LENGTH

    def define(self, pos: int) -> None:
        type_id, length, name, fmt, cols = _FMT_BODY.unpack_from(self.buf, pos + HEAD_BYTES)
        if type_id == FMT_TYPE:
            return  # FMT's own layout is fixed (89 bytes, BBnNZ): never redefined
        try:
            new = layout(type_id, length, name, fmt, cols)
        except ValueError as exc:
            # Defines nothing: a definition from damaged bytes must not change how the
            # records of a type that is known are walked (pymavlink ignores it too).
            self._bad_format(str(exc))
            return
        if new == self.layouts[type_id]:
            return  # the same definition again
        self.layouts[type_id] = new
        self.lengths[type_id] = new.length
        self.pending[type_id] = self._offsets_of(new)
        if self.pending[type_id] is not None:
            self.last[new.name] = new

    def _offsets_of(self, new: Layout) -> array | None:
        """Where the records of a new layout are noted, or None: not wanted, or no usable
        layout (its records are then walked over and left out, the others of the name
        read)."""
        if new.name not in self.wanted:
            return None
        if (offsets := self.by_layout.get(new)) is not None:
            return offsets
        wanted = self.wanted[new.name]
        why = new.misdeclared(wanted) if isinstance(wanted, Mapping) else None
        if why is None and sum(lay.name == new.name for lay in self.by_layout) >= (
            MAX_LAYOUTS_PER_NAME
        ):
            why = f"{new.name}: more than {MAX_LAYOUTS_PER_NAME} layouts, this one not read"
        if why is not None:
            self._bad_format(why)
            return None
        offsets = self.by_layout[new] = array("q")
        return offsets

    def _bad_format(self, why: str) -> None:
        self.bad_formats += 1
        if len(self.bad_format_reasons) < MAX_REASONS:
            self.bad_format_reasons.append(why)

    def decode(self, lay: Layout, offs: array) -> None:
        if not offs:
            return
        dtype, within = lay.dtype(), np.arange(lay.length)
        wanted = self.wanted[lay.name]
        cols = lay.columns if wanted is None else [c for c in wanted if c in lay.columns]
        keep = self.keep.get(lay.name)
        offsets = np.array(offs, dtype=np.int64)  # a copy: the list is emptied below
        for start in range(0, len(offsets), GATHER_RECORDS):
            o = offsets[start : start + GATHER_RECORDS]
            rec = self.buf[o[:, None] + within].view(dtype)[:, 0]
            if keep is not None and keep[0] in lay.columns:
                mask = rec[keep[0]] == keep[1]
                rec, o = rec[mask], o[mask]
            out = {}
            for c in cols:
                div = lay.divisor(c)
                out[c] = rec[c].astype(np.float64) / div if div else np.ascontiguousarray(rec[c])
            self.chunks.setdefault(lay.name, []).append(_Chunk(o.copy(), out))
        del offs[:]  # in place: the type's pending list may still be this one

    def release(self, mm: mmap.mmap, pos: int) -> None:
        """The pages before ``pos`` out of this process's memory (they stay in the page
        cache): read once, and every record in them decoded."""
        end = pos // mmap.PAGESIZE * mmap.PAGESIZE
        if end > self.released and hasattr(mm, "madvise"):
            mm.madvise(mmap.MADV_DONTNEED, self.released, end - self.released)
            self.released = end

    def decode_all(self) -> None:
        for lay, offs in self.by_layout.items():
            self.decode(lay, offs)

    def result(self) -> dict[str, dict[str, np.ndarray]]:
        out = {}
        for name, chunks in self.chunks.items():
            common = set.intersection(*(set(c.columns) for c in chunks))
            offsets = np.concatenate([c.offsets for c in chunks])
            order = None if np.all(np.diff(offsets) > 0) else np.argsort(offsets, kind="stable")
            out[name] = {}
            for col in [c for c in chunks[-1].columns if c in common]:
                parts = [c.columns[col] for c in chunks]
                if len({p.dtype for p in parts}) > 1 and all(p.dtype.kind in "iu" for p in parts):
                    # integers of two definitions (TimeUS as Q in one, q in the other):
                    # numpy would join uint64 and int64 as floats. One past int64 turns
                    # negative, which the reader of times leaves out as damage.
                    parts = [p.astype(np.int64) for p in parts]
                v = np.concatenate(parts)
                out[name][col] = v if order is None else v[order]
        return out


def read(
    path: str | Path,
    wanted: Mapping[str, Wanted],
    *,
    keep: Mapping[str, tuple[str, int]] | None = None,
    progress: ProgressFn | None = None,
) -> DataFlashLog:
    """The ``wanted`` message types' columns (None: all of them) of a log, each in file
    order; columns given with their kind ({column: "number"}) are checked against the
    type's format, and a definition of the wrong kind is a bad format (its records left
    out, counted in ``Damage``); ``keep`` = {name: (column, value)} keeps only the
    records with that value (where the type has the column: EKF core 0, IMU instance 0).
    Scaled formats come back as float64 in their units, like pymavlink's; strings as
    numpy bytes."""
    try:
        with open(path, "rb") as f:
            size = f.seek(0, 2)
            if size < len(HEAD) or f.seek(0) != 0 or f.read(len(HEAD)) != HEAD:
                raise DataFlashError(f"{path}: not a DataFlash log (no record header at its start)")
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    except OSError as exc:
        raise DataFlashError(f"{path}: cannot read ({exc.strerror or exc})") from None
    try:
        buf = np.frombuffer(mm, dtype=np.uint8)
        walk = _Walk(buf, wanted, keep or {})
        try:
            records, damage = _scan(mm, size, walk, progress)
            columns, layouts = walk.result(), walk.last
        finally:
            del buf, walk  # the buffer exported from the map: released before it closes
    finally:
        try:
            mm.close()
        except BufferError:
            # A view of the map is still held by the traceback of an error under way:
            # raising here would hide that error. The map closes when it is collected.
            if sys.exc_info()[0] is None:
                raise
    return DataFlashLog(size, records, columns, layouts, damage)


def _scan(mm: mmap.mmap, size: int, walk: _Walk, progress: ProgressFn | None) -> tuple[int, Damage]:
    """Record to record from the start, by each type's FMT length (the one loop in
    Python here: it only notes offsets)."""
    lengths, pending = walk.lengths, walk.pending
    pos = records = skipped = runs = truncated = 0
    skip_end = -1
    flush_at = WINDOW_BYTES
    last = size - HEAD_BYTES
    while pos <= last:
        if mm[pos] == 0xA3 and mm[pos + 1] == 0x95:
            t = mm[pos + 2]
            n = lengths[t]
            if n:
                if pos + n > size:
                    truncated = size - pos
                    pos = size
                    break
                if t == FMT_TYPE:
                    walk.define(pos)
                else:
                    p = pending[t]
                    if p is not None:
                        p.append(pos)
                records += 1
                pos += n
                if pos >= flush_at:
                    walk.decode_all()
                    walk.release(mm, pos)
                    if progress is not None:
                        progress(pos, size)
                    flush_at = pos + WINDOW_BYTES
                continue
        nxt = mm.find(HEAD, pos + 1)
        nxt = size if nxt < 0 else nxt
        if pos != skip_end:
            runs += 1
        skipped += nxt - pos
        pos = skip_end = nxt
    if pos < size:  # one or two bytes: a head cut short, or more damage
        if mm[pos] == 0xA3:
            truncated = size - pos
        else:
            skipped += size - pos
            runs += 1 if pos != skip_end else 0
    walk.decode_all()
    if progress is not None:
        progress(size, size)
    reasons = tuple(walk.bad_format_reasons)
    return records, Damage(skipped, runs, truncated, walk.bad_formats, reasons)
