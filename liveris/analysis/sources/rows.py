"""What the CSV sources share: their rows with line numbers, for errors that name
``file:line``, and their times as int nanoseconds."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path

from liveris.analysis.sources import SourceFormatError
from schemas.base import NS_PER_S as S

Row = tuple[int, list[str]]  # (line number in the file, cells)
# Times every source must keep to: MCAP stores unsigned nanoseconds, and the evaluation
# holds them in int64 arrays.
TIME_END_NS = 1 << 63


def read_rows(path: str | Path) -> list[Row]:
    """The non-blank rows with their line numbers, for errors that name file:line."""
    try:
        # utf-8-sig: a spreadsheet's export starts with a byte-order mark, which would
        # otherwise be part of the first column's name
        with open(path, newline="", encoding="utf-8-sig") as f:
            reader = csv.reader(f)
            return [(reader.line_num, r) for r in reader if r and any(c.strip() for c in r)]
    except OSError as exc:
        raise SourceFormatError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise SourceFormatError(f"{path}: not UTF-8 text") from None
    except csv.Error as exc:  # a NUL byte, a field past csv's size limit
        raise SourceFormatError(f"{path}: not CSV ({exc})") from None


def header_of(rows: list[Row], path: Path) -> list[str]:
    if not rows:
        raise SourceFormatError(f"{path}: empty, no header line")
    return [c.strip() for c in rows[0][1]]


def seconds_ns(seconds: float, path: Path, line: int) -> int:
    """seconds as int ns, refused with file:line past what int64 ns hold (292 years).
    Negative is fine here: a source's clock may be offset; write() checks the result."""
    if not (math.isfinite(seconds) and abs(seconds * S) < TIME_END_NS):
        raise SourceFormatError(f"{path}:{line}: time {seconds!r} s out of range")
    return round(seconds * S)


def row_time_ns(header: list[str], row: Row, path: Path) -> int:
    line, cells = row
    try:
        if "t_ns" in header:
            t = int(cells[header.index("t_ns")])
            if not abs(t) < TIME_END_NS:
                raise SourceFormatError(f"{path}:{line}: t_ns {t} out of range")
            return t
        for name in ("t_s", "time_s", "time"):
            if name in header:
                return seconds_ns(float(cells[header.index(name)]), path, line)
    except (ValueError, IndexError) as exc:
        if isinstance(exc, SourceFormatError):
            raise
        raise SourceFormatError(f"{path}:{line}: no time in this row") from None
    raise SourceFormatError(f"{path}: no t_s or t_ns column")


def row_floats(row: Row, idx: Sequence[int], path: Path) -> list[float]:
    line, cells = row
    try:
        out = [float(cells[i]) for i in idx]
    except (ValueError, IndexError):
        raise SourceFormatError(f"{path}:{line}: expected numbers in columns {list(idx)}") from None
    if not all(map(math.isfinite, out)):
        raise SourceFormatError(f"{path}:{line}: non-finite value")
    return out
