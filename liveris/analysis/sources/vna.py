"""S21 time series: CSV ``t_s,s21_db``; CSV ``t_s,freq_hz,re,im`` (complex per frequency
point, magnitude taken at the carrier); or Touchstone ``.s2p`` files, one sweep each,
time from a ``! t_s = ...`` comment or the sweep period times the file's index."""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from liveris.analysis.sources import SourceFormatError
from liveris.analysis.sources.rows import header_of, read_rows, row_floats, row_time_ns, seconds_ns
from liveris.kernel.ris import DEFAULT_CARRIER_HZ

_TS_TIME = re.compile(r"!\s*t_s\s*[=:]\s*([-+0-9.eE]+)")


def _touchstone_s21(path: Path, carrier_hz: float) -> tuple[float | None, float]:
    """(time from the comment, |S21| dB at the carrier) of one .s2p sweep."""
    unit, fmt = 1e9, "MA"
    t_s = None
    data: list[list[float]] = []
    try:
        text = path.read_text(encoding="utf-8-sig")  # a BOM, as Windows tools write
    except OSError as exc:
        raise SourceFormatError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise SourceFormatError(f"{path}: not UTF-8 text") from None
    for n, raw in enumerate(text.splitlines(), start=1):
        try:
            if m := _TS_TIME.match(raw.strip()):
                t_s = float(m.group(1))
            line = raw.split("!")[0].strip()
            if not line:
                continue
            if line.startswith("#"):
                opts = line[1:].upper().split() or ["GHZ"]
                unit = {"HZ": 1.0, "KHZ": 1e3, "MHZ": 1e6, "GHZ": 1e9}.get(opts[0], 1e9)
                fmt = next((o for o in opts if o in ("MA", "DB", "RI")), "MA")
                continue
            values = [float(x) for x in line.split()]
        except ValueError:
            raise SourceFormatError(f"{path}:{n}: expected numbers") from None
        if len(values) != 9 or not all(map(math.isfinite, values)):
            raise SourceFormatError(f"{path}:{n}: a 2-port line has 9 finite numbers")
        data.append(values)
    if not data:
        raise SourceFormatError(f"{path}: no data lines")
    arr = np.array(data)
    i = int(np.argmin(np.abs(arr[:, 0] * unit - carrier_hz)))
    a, b = arr[i, 3], arr[i, 4]  # S21 is the second pair in 2-port order S11 S21 S12 S22
    magnitude = math.hypot(a, b) if fmt == "RI" else a
    if fmt != "DB" and not magnitude > 0:
        raise SourceFormatError(f"{path}: |S21| at the carrier is {magnitude}, no level in dB")
    return t_s, a if fmt == "DB" else 20 * math.log10(magnitude)


class VnaSample(NamedTuple):
    """One sweep on the VNA's own clock, before alignment: a lab clock may start below
    zero (behind the RIS log's), where no bus message's time may be."""

    t_ns: int
    s21_db: float


def read_vna(
    paths: Sequence[str | Path], carrier_hz: float = DEFAULT_CARRIER_HZ, period_s: float = 0.02
) -> list[VnaSample]:
    paths = [Path(p) for p in paths]
    if all(p.suffix.lower() == ".s2p" for p in paths):
        out = []
        for k, p in enumerate(sorted(paths)):
            t_s, db = _touchstone_s21(p, carrier_hz)
            t_ns = seconds_ns(t_s if t_s is not None else k * period_s, p, 1)
            out.append(VnaSample(t_ns, db))
        return sorted(out, key=lambda v: v.t_ns)
    if len(paths) != 1:
        raise SourceFormatError("--vna: one CSV file, or any number of .s2p files")
    path = paths[0]
    rows = read_rows(path)
    header = header_of(rows, path)
    out = []
    if "s21_db" in header:
        i = header.index("s21_db")
        out = [
            VnaSample(row_time_ns(header, r, path), row_floats(r, [i], path)[0]) for r in rows[1:]
        ]
    elif {"freq_hz", "re", "im"} <= set(header):
        sweeps: dict[int, list[tuple[float, complex]]] = {}
        ifr, ire, iim = header.index("freq_hz"), header.index("re"), header.index("im")
        for r in rows[1:]:
            f, re_, im_ = row_floats(r, [ifr, ire, iim], path)
            if re_ == im_ == 0.0:
                raise SourceFormatError(f"{path}:{r[0]}: S21 of 0, no level in dB")
            sweeps.setdefault(row_time_ns(header, r, path), []).append((f, complex(re_, im_)))
        for t, pts in sorted(sweeps.items()):
            f, s = min(pts, key=lambda x: abs(x[0] - carrier_hz))
            out.append(VnaSample(t, 20 * math.log10(abs(s))))
    else:
        raise SourceFormatError(f"{path}: header needs s21_db, or freq_hz, re and im")
    if not out:
        raise SourceFormatError(f"{path}: no samples")
    return out
