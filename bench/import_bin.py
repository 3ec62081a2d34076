"""How ``liveris import --bin`` scales with the size of a DataFlash log.

    python bench/import_bin.py [--sizes-mb 10 100 500] [--log ../shared/data/ardupilot-test.BIN]

Writes logs of each size by repeating the data records of a real log with their
``TimeUS`` shifted past the previous copy (the format records once, at the start), then
times ``read_bin`` on each and reports seconds, MB/s, states and peak memory (each size
in its own process, so the peaks do not mix). The target of the lab data path is
linear time and a 500 MB log in under a minute.
"""

from __future__ import annotations

import argparse
import json
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HEAD = b"\xa3\x95"
FMT_ID = 128


def records(data: bytes) -> tuple[dict[int, tuple[int, str, str]], list[tuple[int, int, int]]]:
    """The formats (id -> length, name, format) and every record (offset, id, length)."""
    formats: dict[int, tuple[int, str, str]] = {FMT_ID: (89, "FMT", "BBnNZ")}
    out = []
    pos = 0
    while pos + 3 <= len(data):
        if data[pos : pos + 2] != HEAD:
            pos += 1  # what pymavlink skips as a bad header
            continue
        msg_id = data[pos + 2]
        if msg_id not in formats:
            pos += 1
            continue
        length = formats[msg_id][0]
        if msg_id == FMT_ID:
            t, ln = data[pos + 3], data[pos + 4]
            name = data[pos + 5 : pos + 9].rstrip(b"\0").decode()
            fmt = data[pos + 9 : pos + 25].rstrip(b"\0").decode()
            formats[t] = (ln, name, fmt)
        out.append((pos, msg_id, length))
        pos += length
    return formats, out


def grow(src: Path, dst: Path, size_bytes: int) -> int:
    """A log of about ``size_bytes`` from ``src``'s records, times shifted per copy."""
    data = src.read_bytes()
    formats, recs = records(data)
    timed = {i for i, (_, _, f) in formats.items() if f.startswith("Q")}  # TimeUS first
    head = b"".join(data[p : p + n] for p, i, n in recs if i == FMT_ID or i not in timed)
    body = [(data[p : p + n], i in timed) for p, i, n in recs if i != FMT_ID and i in timed]
    times = [struct.unpack_from("<Q", rec, 3)[0] for rec, t in body if t]
    span_us = max(times) - min(times) + 20_000  # one copy after the other
    copies = 0
    with open(dst, "wb") as f:
        f.write(head)
        while f.tell() < size_bytes:
            shift = copies * span_us
            for rec, _ in body:
                t = struct.unpack_from("<Q", rec, 3)[0] + shift
                f.write(rec[:3] + struct.pack("<Q", t) + rec[11:])
            copies += 1
    return copies


PROBE = """
import json, resource, sys, time
sys.path.insert(0, {root!r})
from liveris.analysis.importer import read_bin
t0 = time.perf_counter()
states = read_bin({path!r})
print(json.dumps({{"seconds": time.perf_counter() - t0, "states": len(states),
                  "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}}))
"""


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes-mb", type=float, nargs="+", default=[10, 100, 500])
    p.add_argument("--log", default=str(ROOT.parent / "shared" / "data" / "ardupilot-test.BIN"))
    p.add_argument("--timeout-s", type=float, default=900.0, help="per size")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for mb in args.sizes_mb:
            path = Path(tmp) / f"log-{mb:g}MB.BIN"
            copies = grow(Path(args.log), path, int(mb * 1e6))
            size_mb = path.stat().st_size / 1e6
            code = PROBE.format(root=str(ROOT), path=str(path))
            t0 = time.perf_counter()
            try:
                out = subprocess.run(
                    [sys.executable, "-c", code],
                    capture_output=True,
                    text=True,
                    check=True,
                    timeout=args.timeout_s,
                )
                row = json.loads(out.stdout.strip().splitlines()[-1])
            except subprocess.TimeoutExpired:
                row = {"seconds": None, "states": None, "peak_mb": None}
            row |= {"size_mb": round(size_mb, 1), "copies": copies}
            row["wall_s"] = time.perf_counter() - t0
            row["mb_per_s"] = size_mb / row["seconds"] if row["seconds"] else None
            rows.append(row)
            path.unlink()
            if not args.json:
                secs = f"{row['seconds']:.1f} s" if row["seconds"] else f"> {args.timeout_s:g} s"
                rate = f"{row['mb_per_s']:.2f} MB/s" if row["mb_per_s"] else "-"
                print(
                    f"{row['size_mb']:7.1f} MB  {secs:>10s}  {rate:>11s}  "
                    f"states {row['states']}  peak {row['peak_mb']} MB",
                    flush=True,
                )
    if args.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
