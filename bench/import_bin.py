"""How ``liveris import --bin`` scales with the size of a DataFlash log.

    python bench/import_bin.py [--sizes-mb 10 100 500] [--runs 3]
                               [--log ../shared/data/ardupilot-test.BIN]

Writes logs of each size by repeating the data records of a real log with their
``TimeUS`` shifted past the previous copy (the format records once, at the start), then
times ``read_bin`` on each (the reader: states from the log) and the whole
``liveris import --bin`` (reader, alignment, the MCAP written), and reports seconds
(the median of ``--runs``), MB/s, states and peak memory (each run in its own process,
so the peaks do not mix). The target of the lab data path is linear time and a 500 MB
log in under a minute.
"""

from __future__ import annotations

import argparse
import json
import statistics
import struct
import subprocess
import sys
import tempfile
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
        msg_id = data[pos + 2]
        if data[pos : pos + 2] != HEAD:
            pos += 1  # what pymavlink skips as a bad header
            continue
        if msg_id not in formats:
            pos += 1
            continue
        length = formats[msg_id][0]
        if pos + length > len(data):
            break  # the source's last record, cut short: copied, it was damage in every copy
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
import contextlib, io, json, resource, sys, time
sys.path.insert(0, {root!r})
from liveris.analysis.sources.dataflash_states import read_bin
from liveris.apps.cli import main
t0 = time.perf_counter()
if {what!r} == "read_bin":
    states = len(read_bin({path!r}))
else:
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["import", "--bin", {path!r}, "-o", {out!r}]) == 0
    states = None
print(json.dumps({{"seconds": time.perf_counter() - t0, "states": states,
                  "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}}))
"""
WHAT = ("read_bin", "import")


def probe(what: str, path: Path, out: Path, timeout_s: float) -> dict:
    code = PROBE.format(root=str(ROOT), path=str(path), out=str(out), what=what)
    try:
        run = subprocess.run(
            [sys.executable, "-c", code],
            capture_output=True,
            text=True,
            check=True,
            timeout=timeout_s,
        )
        return json.loads(run.stdout.strip().splitlines()[-1])
    except subprocess.TimeoutExpired:
        return {"seconds": None, "states": None, "peak_mb": None}
    finally:
        out.unlink(missing_ok=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes-mb", type=float, nargs="+", default=[10, 100, 500])
    p.add_argument("--log", default=str(ROOT.parent / "shared" / "data" / "ardupilot-test.BIN"))
    p.add_argument("--runs", type=int, default=1, help="per size and measure; the median")
    p.add_argument("--timeout-s", type=float, default=900.0, help="per run")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for mb in args.sizes_mb:
            path = Path(tmp) / f"log-{mb:g}MB.BIN"
            copies = grow(Path(args.log), path, int(mb * 1e6))
            size_mb = path.stat().st_size / 1e6
            for what in WHAT:
                runs = [probe(what, path, Path(tmp) / "out.mcap", args.timeout_s)]
                runs += [
                    probe(what, path, Path(tmp) / "out.mcap", args.timeout_s)
                    for _ in range(args.runs - 1)
                    if runs[-1]["seconds"]
                ]
                times = [r["seconds"] for r in runs if r["seconds"]]
                row = {
                    "what": what,
                    "size_mb": round(size_mb, 1),
                    "copies": copies,
                    "runs": len(times),
                    "seconds": statistics.median(times) if times else None,
                    "seconds_all": times,
                    "states": runs[0]["states"],
                    "peak_mb": max((r["peak_mb"] for r in runs if r["peak_mb"]), default=None),
                }
                row["mb_per_s"] = size_mb / row["seconds"] if row["seconds"] else None
                rows.append(row)
                if not args.json:
                    secs = (
                        f"{row['seconds']:.2f} s" if row["seconds"] else f"> {args.timeout_s:g} s"
                    )
                    rate = f"{row['mb_per_s']:.1f} MB/s" if row["mb_per_s"] else "-"
                    print(
                        f"{row['size_mb']:7.1f} MB  {what:8s}  {secs:>10s}  {rate:>11s}  "
                        f"median of {row['runs']}  states {row['states']}  "
                        f"peak {row['peak_mb']:.0f} MB",
                        flush=True,
                    )
            path.unlink()
    if args.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
