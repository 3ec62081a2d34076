"""What forged recordings cost ``liveris recover``: wall time and peak memory.

    python bench/forged.py [--only KIND ...] [--json]

Each file is small on disk and built to make a reader hold a lot:
  zip-bomb    three zstd chunks of zeros, each claiming 2 GiB uncompressed
  schemas     six chunks, each one Schema of ~256 MiB of zeros (just under the chunk bound)
  channels    two chunks, each one Channel whose topic is ~256 MiB
  orphans     one chunk of ~256 MiB of empty messages on a channel never defined
  unchunked   3 M messages written without chunks (99 MB on disk)
recover runs in a child process, which reports its own peak resident set (ru_maxrss).
"""

from __future__ import annotations

import argparse
import io
import json
import resource
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

import zstandard

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

MAGIC = b"\x89MCAP0\r\n"
CHUNK_BOUND = (1 << 28) - 64  # under the reader's 256 MiB per-chunk bound


def record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def string(text: str) -> bytes:
    return struct.pack("<I", len(text)) + text.encode()


def zstd_of(pieces: Iterable[bytes], size: int) -> bytes:
    buf = io.BytesIO()
    with zstandard.ZstdCompressor(level=1).stream_writer(buf, closefd=False, size=size) as w:
        for piece in pieces:
            w.write(piece)
    return buf.getvalue()


def chunk(pieces: Iterable[bytes], size: int, claim: int | None = None) -> bytes:
    data = zstd_of(pieces, size)
    head = struct.pack("<QQQI", 0, 0, size if claim is None else claim, 0)
    return record(0x06, head + string("zstd") + struct.pack("<Q", len(data)) + data)


def zeros(n: int) -> Iterator[bytes]:
    block = bytes(1 << 20)
    while n:
        k = min(n, len(block))
        yield block[:k]
        n -= k


def forged(kind: str) -> Iterator[bytes]:
    yield MAGIC + record(0x01, string("") + string("forged"))
    if kind == "zip-bomb":
        data = b"\x28\xb5\x2f\xfd" + bytes(60)
        head = struct.pack("<QQQI", 0, 0, 2 << 30, 0) + string("zstd")
        for _ in range(3):
            yield record(0x06, head + struct.pack("<Q", len(data)) + data)
    elif kind == "schemas":
        for k in range(6):
            n = CHUNK_BOUND - 40
            prefix = struct.pack("<H", k + 1) + string("x") + string("jsonschema")
            prefix += struct.pack("<I", n)
            frame = struct.pack("<BQ", 0x03, len(prefix) + n) + prefix
            yield chunk([frame, *zeros(n)], len(frame) + n)
    elif kind == "channels":
        for k in range(2):
            n = CHUNK_BOUND - 60
            prefix = struct.pack("<HH", k + 1, 0) + struct.pack("<I", n)
            tail = string("") + struct.pack("<I", 0)
            frame = struct.pack("<BQ", 0x04, len(prefix) + n + len(tail)) + prefix
            yield chunk([frame, *zeros(n), tail], len(frame) + n + len(tail))
    elif kind == "orphans":
        message = record(0x05, struct.pack("<HIQQ", 7, 0, 1, 1))
        count = CHUNK_BOUND // len(message)
        block = message * 65536

        def pieces() -> Iterator[bytes]:
            left = count
            while left:
                k = min(left, 65536)
                yield block[: k * len(message)]
                left -= k

        yield chunk(pieces(), count * len(message))
    elif kind == "unchunked":
        yield record(0x04, struct.pack("<HH", 1, 0) + string("t") + string("json") + bytes(4))
        message = record(0x05, struct.pack("<HIQQ", 1, 0, 1, 1) + b"{}")
        for _ in range(30):
            yield message * 100_000
    else:
        raise ValueError(f"unknown kind {kind}")
    yield MAGIC


KINDS = ("zip-bomb", "schemas", "channels", "orphans", "unchunked")


def child(argv: list[str]) -> int:
    """recover in this process, then its own peak resident set on the last line."""
    from liveris.apps.cli import main as liveris

    try:
        rc = liveris(["recover", *argv])
    except SystemExit as stop:
        rc = stop.code if isinstance(stop.code, int) else 1
    print(f"peak_kb {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}", file=sys.stderr)
    return rc


def measure(kind: str, tmp: Path) -> dict[str, object]:
    src = tmp / f"{kind}.mcap"
    with open(src, "wb") as f:
        for piece in forged(kind):
            f.write(piece)
    t = time.perf_counter()
    cmd = [sys.executable, __file__, "--child", str(src), "-o", str(tmp / f"{kind}-out.mcap")]
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    seconds = time.perf_counter() - t
    lines = (done.stdout + done.stderr).strip().splitlines()
    peak = [int(x.split()[1]) for x in lines if x.startswith("peak_kb ")]
    said = [x for x in lines if not x.startswith("peak_kb ")]
    return {
        "kind": kind,
        "file_bytes": src.stat().st_size,
        "seconds": round(seconds, 2),
        "peak_mb": round(peak[0] / 1024) if peak else None,
        "exit": done.returncode,
        "said": said[0] if said else "",
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", choices=KINDS, default=list(KINDS))
    parser.add_argument("--json", action="store_true")
    if sys.argv[1:2] == ["--child"]:
        return child(sys.argv[2:])
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="liveris-forged-"))
    rows = [measure(kind, tmp) for kind in args.only]
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        for r in rows:
            print(
                f"{r['kind']:10} {r['file_bytes']:>10} B  {r['seconds']:6.2f} s  "
                f"peak {r['peak_mb']} MB  exit {r['exit']}  {str(r['said'])[:90]}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
