"""What forged input costs: forged recordings, ``liveris recover``'s wall time and peak
memory; forged settings on the bus, the recorder's file and memory.

    python bench/forged.py [--only KIND ...] [--names N] [--kb K] [--json]

Each file is small on disk and built to make a reader hold a lot:
  zip-bomb    three zstd chunks of zeros, each claiming 2 GiB uncompressed
  schemas     six chunks, each one Schema of ~256 MiB of zeros (just under the chunk bound)
  channels    two chunks, each one Channel whose topic is ~256 MiB
  orphans     one chunk of ~256 MiB of empty messages on a channel never defined
  unchunked   3 M messages written without chunks (99 MB on disk)
recover runs in a child process, which reports its own peak resident set (ru_maxrss).

On the bus, a recorder process (``liveris recorder``) beside a router, and one session
declaring N tokens and status queryables (``--names``, default 500), each answering K KB
of settings (``--kb``, default 20) under its own key, and one answering under its own
key as the optimizer, with a forged host:
  settings        twice (other names the second time), then 10 states; the file's
                  growth and the recorder's resident set's, each time, the settings
                  records written and the forged one's fate
  settings-split  the same with --split-size-mb 2: how many parts 10 states make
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
from collections.abc import Callable, Iterable, Iterator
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
SETTINGS_KINDS = ("settings", "settings-split")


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


def _settled(sizes: Callable[[], int], quiet_s: float, timeout_s: float) -> int:
    """Wait until ``sizes()`` has not changed for ``quiet_s`` (what the recorder writes
    has stopped coming), at most ``timeout_s``; returns the last value."""
    last, since, deadline = sizes(), time.monotonic(), time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        time.sleep(0.1)  # a bench polling the disk, not a test's synchronisation
        now = sizes()
        if now != last:
            last, since = now, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            break
    return last


def measure_settings(kind: str, tmp: Path, names: int, kb: int) -> dict[str, object]:
    import zenoh
    from mcap.reader import make_reader

    from liveris.kernel.options import BusOptions
    from liveris.kernel.procs import ProcessGroup, free_port, open_session, rss_mb

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = BusOptions(
        connect=(endpoint,), mode="client", namespace=f"forged-{kind}", multicast_scouting=False
    )
    folder = tmp / kind
    folder.mkdir()
    split = ["--split-size-mb", "2"] if kind == "settings-split" else []
    flags = ["--connect", endpoint, "--namespace", bus.namespace, "--no-multicast-scouting"]
    with ProcessGroup(folder / "logs") as group:
        group.start("router", "router", "--listen", endpoint, "--no-multicast-scouting")
        me = open_session(bus)
        rec = group.start("recorder", "recorder", "--out", f"{folder}/", *split, *flags)
        if (why := group.wait_up(me, bus, ["recorder"])) is not None:
            raise SystemExit(f"{why}\n{group.log_tails()}")

        def on_disk() -> int:
            return sum(p.stat().st_size for p in folder.glob("*.mcap"))

        entities: list[object] = []

        def flood(first: int) -> None:
            for k in range(first, first + names + 1):
                name = f"forged{k:05d}"
                body = {
                    "service": name,
                    "host": f"host{k}",
                    "settings": {"pad": "x" * (kb * 1000)},
                }
                if k == first + names:  # under its own key, saying it is the optimizer
                    body = {"service": "optimizer", "host": "forged", "settings": {"x": 1}}
                key = bus.key(f"liveris/status/{name}")
                payload = json.dumps(body).encode()
                entities.append(
                    me.declare_queryable(key, lambda q, k=key, p=payload: q.reply(k, p))
                )
                entities.append(me.liveliness().declare_token(bus.key(f"liveris/alive/{name}")))

        # Twice, other names each time: the first also grows the allocators' pools (about
        # 20-40 MB in zenoh's threads, whatever is kept), the second shows what is kept.
        rss0, size0 = rss_mb(rec.popen.pid), _settled(on_disk, 1.0, 10)
        t0 = time.perf_counter()
        flood(0)
        size1 = _settled(on_disk, 2.0, 120)
        flood_s = time.perf_counter() - t0
        rss1 = rss_mb(rec.popen.pid)
        flood(names + 1)
        size1b = _settled(on_disk, 2.0, 120)
        rss2 = rss_mb(rec.popen.pid)
        pub = me.declare_publisher(
            bus.key("uav/state"), congestion_control=zenoh.CongestionControl.BLOCK
        )
        for seq in range(10):
            pub.put(json.dumps({"seq": seq, "pad": "x" * 1000}).encode())
        size2 = _settled(on_disk, 2.0, 120)
        for entity in entities:
            entity.undeclare()  # type: ignore[attr-defined]
        me.close()
        group.stop(timeout_s=30)
    parts = sorted(folder.glob("*.mcap"))
    records, forged = 0, 0
    for part in parts:
        with open(part, "rb") as f:
            for m in make_reader(f).iter_metadata():
                records += m.name.startswith("liveris.settings.")
                forged += m.name == "liveris.settings.optimizer"
    return {
        "kind": kind,
        "names": names,
        "kb": kb,
        "flood_s": round(flood_s, 1),
        "file_growth_mb": round((size1 - size0) / 1e6, 2),
        "file_growth_2_mb": round((size1b - size1) / 1e6, 2),
        "recorder_rss_growth_mb": round(rss1 - rss0, 1),
        "recorder_rss_growth_2_mb": round(rss2 - rss1, 1),
        "parts": len(parts),
        "on_disk_mb": round(size2 / 1e6, 2),
        "settings_records": records,
        "forged_optimizer_records": forged,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    every = (*KINDS, *SETTINGS_KINDS)
    parser.add_argument("--only", nargs="+", choices=every, default=list(every))
    parser.add_argument("--names", type=int, default=500, help="forged services (settings)")
    parser.add_argument("--kb", type=int, default=20, help="KB of settings each (settings)")
    parser.add_argument("--json", action="store_true")
    if sys.argv[1:2] == ["--child"]:
        return child(sys.argv[2:])
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="liveris-forged-"))
    rows = [
        measure_settings(kind, tmp, args.names, args.kb)
        if kind in SETTINGS_KINDS
        else measure(kind, tmp)
        for kind in args.only
    ]
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    for r in rows:
        if r["kind"] in SETTINGS_KINDS:
            print(
                f"{r['kind']:14} {r['names']} x {r['kb']} KB: file +{r['file_growth_mb']} MB "
                f"(again: +{r['file_growth_2_mb']}), recorder +{r['recorder_rss_growth_mb']} "
                f"MB (again: +{r['recorder_rss_growth_2_mb']}) in {r['flood_s']} s; "
                f"10 states: {r['parts']} part(s), {r['on_disk_mb']} MB; "
                f"{r['settings_records']} settings records, "
                f"{r['forged_optimizer_records']} as the optimizer"
            )
            continue
        print(
            f"{r['kind']:10} {r['file_bytes']:>10} B  {r['seconds']:6.2f} s  "
            f"peak {r['peak_mb']} MB  exit {r['exit']}  {str(r['said'])[:90]}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
