"""recover and the lenient reader on damaged files: what they keep is derived from the
file's own chunk index, read by mcap's reader on the intact file."""

from __future__ import annotations

import random
from pathlib import Path

import pytest
from mcap.reader import make_reader

from liveris.apps.cli import main
from liveris.kernel.mcap_io import FlightWriter, read_recording, recover
from schemas import UavState
from tests.support.recordings import tiny_flight

PER_CHUNK = 50
G = 9.80665


def state(seq: int) -> bytes:
    return UavState(
        seq=seq,
        t_rx_ns=10**18 + seq * 20_000_000,
        position_ned_m=(0.01 * seq, 0.0, -2.0),
        velocity_ned_m_s=(0.0, 0.0, 0.0),
        attitude_ned_rad=(0.0, 0.0, 0.0),
        accel_body_m_s2=(0.0, 0.0, -G),
        gyro_body_rad_s=(0.0, 0.0, 0.0),
    ).encode()


def flight(path: Path, chunks: int = 20, finish: bool = True) -> Path:
    """Chunk j holds states PER_CHUNK * j .. PER_CHUNK * (j + 1) - 1 (one flush each)."""
    with open(path, "wb") as f:
        w = FlightWriter(f)
        for seq in range(chunks * PER_CHUNK):
            w.add("uav/state", state(seq), 10**18 + seq * 20_000_000)
            if seq % PER_CHUNK == PER_CHUNK - 1:
                w.flush()
        if finish:
            w.finish()
    return path


def chunk_spans(path: Path) -> list[tuple[int, int, int, int]]:
    """(offset, length, first log time, last log time) of each chunk, from the index."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return [
        (c.chunk_start_offset, c.chunk_length, c.message_start_time, c.message_end_time)
        for c in summary.chunk_indexes
    ]


def seqs(path: Path) -> list[int]:
    msgs, _ = read_recording(path, ["uav/state"])
    return [UavState.decode(m.payload).seq for m in msgs]


def damaged(tmp_path: Path, data: bytes | bytearray, name: str = "broken.mcap") -> Path:
    p = tmp_path / name
    p.write_bytes(bytes(data))
    return p


def kept_chunks(spans: list[tuple[int, int, int, int]], lo: int, hi: int) -> list[int]:
    """The states of every chunk that does not touch bytes lo..hi-1."""
    out = []
    for j, (off, length, _, _) in enumerate(spans):
        if off + length <= lo or off >= hi:
            out += list(range(j * PER_CHUNK, (j + 1) * PER_CHUNK))
    return out


def test_a_flipped_bit_costs_its_own_chunk_and_nothing_else(tmp_path: Path) -> None:
    src = flight(tmp_path / "f.mcap")
    spans = chunk_spans(src)
    data = bytearray(src.read_bytes())
    off, length, t0, t1 = spans[7]
    data[off + length // 2] ^= 0x10  # inside the compressed records
    broken = damaged(tmp_path, data)
    assert seqs(broken) == kept_chunks(spans, off, off + length)
    report = recover(broken, tmp_path / "fixed.mcap")
    assert report.messages == 19 * PER_CHUNK and report.finished
    (d,) = report.damage
    assert (d.offset, d.length, d.log_time_ns) == (off, length, (t0, t1))
    assert "CRC" in d.reason or "decompress" in d.reason
    assert seqs(tmp_path / "fixed.mcap") == kept_chunks(spans, off, off + length)


def test_a_zeroed_block_is_stepped_over_and_reading_resumes_after_it(tmp_path: Path) -> None:
    src = flight(tmp_path / "f.mcap", chunks=40)
    spans = chunk_spans(src)
    data = bytearray(src.read_bytes())
    lo = spans[10][0] + 3  # from inside chunk 10's header: its frame is gone
    data[lo : lo + 5120] = bytes(5120)
    broken = damaged(tmp_path, data)
    expected = kept_chunks(spans, lo, lo + 5120)
    assert len(expected) < 40 * PER_CHUNK
    assert seqs(broken) == expected
    _, salvage = read_recording(broken)
    assert salvage.damage and salvage.damage[0].offset == spans[10][0]
    assert sum(d.length for d in salvage.damage) >= 5120


@pytest.mark.parametrize("seed", range(4))
def test_bit_flips_anywhere_lose_at_most_their_chunks(tmp_path: Path, seed: int) -> None:
    src = flight(tmp_path / "f.mcap", chunks=30, finish=False)
    spans = chunk_spans(flight(tmp_path / "index.mcap", chunks=30))  # same bytes, finished
    rng = random.Random(seed)
    data = bytearray(src.read_bytes())
    flips = sorted(rng.randrange(len(data)) for _ in range(5))
    for i in flips:
        data[i] ^= 1 << rng.randrange(8)
    got = set(seqs(damaged(tmp_path, data)))
    # every chunk no flip touched is kept whole (a flip between chunks costs nothing)
    for j, (off, length, _, _) in enumerate(spans):
        if not any(off <= i < off + length for i in flips):
            assert set(range(j * PER_CHUNK, (j + 1) * PER_CHUNK)) <= got, (j, flips)


def test_a_cut_keeps_every_chunk_before_it(tmp_path: Path) -> None:
    src = flight(tmp_path / "f.mcap", finish=False)
    spans = chunk_spans(flight(tmp_path / "index.mcap"))
    data = src.read_bytes()
    for j in (0, 5, 19):
        off, length, _, _ = spans[j]
        cut = off + length // 3
        broken = damaged(tmp_path, data[:cut], f"cut{j}.mcap")
        if j == 0:
            with pytest.raises(ValueError, match="no messages"):
                recover(broken, tmp_path / f"fixed{j}.mcap")
            assert not (tmp_path / f"fixed{j}.mcap").exists()
            continue
        assert seqs(broken) == list(range(j * PER_CHUNK))
        report = recover(broken, tmp_path / f"fixed{j}.mcap")
        assert report.cut_at == off and "cut" in report.damage[-1].reason


def test_messages_whose_channel_record_was_lost_are_kept(tmp_path: Path) -> None:
    spans = chunk_spans(flight(tmp_path / "f.mcap"))
    off, length, _, _ = spans[0]  # the chunk with the Schema and Channel records
    for finish in (True, False):
        data = bytearray(flight(tmp_path / "f.mcap", finish=finish).read_bytes())
        data[off + length // 2] ^= 0x01
        msgs, salvage = read_recording(damaged(tmp_path, data))
        assert len(msgs) == 19 * PER_CHUNK
        if finish:  # the summary section repeats the channel: its topic comes back
            assert {m.topic for m in msgs} == {"uav/state"} and not salvage.lost_channels
        else:  # nothing names it: kept under a placeholder, and counted
            assert {m.topic for m in msgs} == {"lost-channel/1"}
            assert salvage.lost_channels == {1: 19 * PER_CHUNK}
            assert "lost channel" in salvage.describe()


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("kind", ["empty", "random", "magic", "header"])
def test_recover_refuses_a_file_with_nothing_in_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], kind: str
) -> None:
    whole = flight(tmp_path / "f.mcap").read_bytes()
    content = {
        "empty": b"",
        "random": random.Random(3).randbytes(50_000),
        "magic": whole[:8],
        "header": whole[: spans_first(tmp_path / "f.mcap")],
    }[kind]
    src = damaged(tmp_path, content)
    code, out, err = run(capsys, "recover", str(src), "-o", str(tmp_path / "out.mcap"))
    assert code == 2 and not out and len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err and not (tmp_path / "out.mcap").exists()


def spans_first(path: Path) -> int:
    return chunk_spans(path)[0][0]


def test_recover_never_overwrites_and_makes_its_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = flight(tmp_path / "f.mcap", finish=False)
    taken = tmp_path / "taken.mcap"
    taken.write_bytes(b"somebody's recording")
    code, _, err = run(capsys, "recover", str(src), "-o", str(taken))
    assert code == 2 and "exists" in err and len(err.strip().splitlines()) == 1
    assert taken.read_bytes() == b"somebody's recording"
    code, out, _ = run(capsys, "recover", str(src), "-o", str(tmp_path / "new" / "fixed.mcap"))
    assert code == 0 and f"recovered {20 * PER_CHUNK} messages" in out
    assert "not finished" in out


def test_a_chunk_that_claims_hundreds_of_megabytes_is_damage_not_an_allocation(
    tmp_path: Path,
) -> None:
    """A 197 KB file of three chunks of zstd'd zeros claiming 2 GiB each took eval to
    4.2 GB of memory (a Pi's OOM killer ended it). A claim past 256 MiB is refused from
    the header alone."""
    import struct

    def record(opcode: int, body: bytes) -> bytes:
        return struct.pack("<BQ", opcode, len(body)) + body

    def string(text: str) -> bytes:
        return struct.pack("<I", len(text)) + text.encode()

    claim = (1 << 28) + 1  # one byte past the bound; what follows is never decompressed
    data = b"\x28\xb5\x2f\xfd" + bytes(60)
    chunk = struct.pack("<QQQI", 0, 0, claim, 0) + string("zstd") + struct.pack("<Q", len(data))
    magic = b"\x89MCAP0\r\n"
    path = tmp_path / "bomb.mcap"
    path.write_bytes(magic + record(0x01, string("") + string("x")) + record(0x06, chunk + data))
    messages, salvage = read_recording(path)
    assert messages == [] and "chunk header out of bounds" in salvage.describe()


def test_messages_found_in_a_damaged_chunks_stored_bytes_are_left_out(tmp_path: Path) -> None:
    """zstd stores incompressible data raw, so a chunk's own records sit verbatim in
    the file. With its length damaged as well as a payload, the resynchronisation
    walked into them and kept 91 changed messages as if they were intact."""
    rng = random.Random(3)
    payloads = [rng.randbytes(1000) for _ in range(3000)]
    src = tmp_path / "noise.mcap"
    with open(src, "wb") as f:
        w = FlightWriter(f)
        for k, b in enumerate(payloads):
            w.add("lab/noise", b, 1_000_000_000 + k * 1_000_000)
        w.finish()
    data = bytearray(src.read_bytes())
    target = payloads[1500]
    i = bytes(data).find(target[100:140])
    assert i > 0, "the payload is not stored verbatim: the test shows nothing"
    data[i + 5] ^= 0x10  # a bit of one message
    pos = 8  # the records of the intact file, by their lengths, to the chunk holding it
    while not (
        data[pos] == 0x06 and pos < i < pos + 9 + int.from_bytes(data[pos + 1 : pos + 9], "little")
    ):
        pos += 9 + int.from_bytes(data[pos + 1 : pos + 9], "little")
    data[pos + 1 + 6] ^= 0x01  # and a high byte of that chunk's length
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    messages, salvage = read_recording(damaged)
    originals = set(payloads)
    assert all(m.payload in originals for m in messages), "a changed message was kept"
    assert len(messages) >= 1900
    assert any("outside the chunks of a chunked file" in d.reason for d in salvage.damage)


def test_a_flipped_topic_in_a_damaged_uncompressed_chunk_does_not_rename_a_channel(
    tmp_path: Path,
) -> None:
    """Uncompressed chunks keep their records verbatim in the file. With the first
    chunk's length and one bit of its uav/state Channel topic damaged, the walk took
    that Channel ("uav/qtate") from the chunk's stored bytes, and every state after it
    was recorded under the wrong topic. The summary's own copy names the channel."""
    src = tmp_path / "none.mcap"
    with open(src, "wb") as f:
        w = FlightWriter(f, compression="none", chunk_size=4096)
        for seq in range(600):
            w.add("uav/state", state(seq), 10**18 + seq * 20_000_000)
        w.finish()
    data = bytearray(src.read_bytes())
    chunk_at = data.index(b"\x06", 8)  # the first record after the header is a chunk
    assert data[chunk_at] == 0x06 and chunk_at < 40
    topic_at = data.index(b"\x09\x00\x00\x00uav/state", chunk_at) + 4
    data[topic_at + 4] ^= 0x02  # "uav/state" -> "uav/qtate"
    data[chunk_at + 1] ^= 0x01  # the chunk's record length
    messages, salvage = read_recording(damaged(tmp_path, data))
    topics = {m.topic for m in messages}
    assert topics == {"uav/state"}, topics
    assert len(messages) >= 500  # what the chunks after the first hold
    assert not salvage.intact


def test_an_unchunked_file_is_read_as_it_is_walked(tmp_path: Path) -> None:
    """A file written without chunks was held in memory whole until the walk ended (3 M
    messages: 963 MB); its messages come as they are found."""
    from mcap.writer import Writer

    from liveris.kernel.mcap_lenient import Entry, LenientReader

    path = tmp_path / "unchunked.mcap"
    with open(path, "wb") as f:
        w = Writer(f, use_chunking=False)
        w.start()
        cid = w.register_channel("uav/state", "json", w.register_schema("s", "jsonschema", b"{}"))
        for seq in range(200):
            w.add_message(cid, 10**18 + seq, state(seq), 10**18 + seq)
        w.finish()
    reader = LenientReader(path)
    items = iter(reader)
    first = next(item for item in items if isinstance(item, Entry))
    assert UavState.decode(first.message.data).seq == 0
    assert not reader.salvage.finished, "the whole file was walked before the first message"
    rest = [item for item in items if isinstance(item, Entry)]
    assert len(rest) == 199 and reader.salvage.intact


def _raw_record(opcode: int, body: bytes) -> bytes:
    import struct

    return struct.pack("<BQ", opcode, len(body)) + body


def test_what_a_forged_file_would_make_recover_hold_is_bounded(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Messages of a channel that never turns up are held to the end, and so are
    schemas and channels: 50 KB of forged chunks took recover to 3.1 GB. Past the
    bounds (made small here) they are counted and left out, and the file is not
    called intact."""
    import struct

    from liveris.kernel import mcap_lenient as lenient

    monkeypatch.setattr(lenient, "MAX_ORPHAN_BYTES", 10 * (lenient.HELD_MESSAGE_OVERHEAD_BYTES + 2))
    monkeypatch.setattr(lenient, "MAX_DEFINITION_BYTES", 100)

    def string(text: str) -> bytes:
        return struct.pack("<I", len(text)) + text.encode()

    header = _raw_record(0x01, string("") + string("x"))
    orphans = b"".join(
        _raw_record(0x05, struct.pack("<HIQQ", 7, k, 1 + k, 1 + k) + b"{}") for k in range(25)
    )
    channels = b"".join(
        _raw_record(0x04, struct.pack("<HH", cid, 0) + string("t" * 40) + string("json") + bytes(4))
        for cid in range(1, 5)
    )
    path = tmp_path / "forged.mcap"
    path.write_bytes(b"\x89MCAP0\r\n" + header + channels + orphans)
    messages, salvage = read_recording(path)
    assert len(messages) == 10  # held within the bound, kept as lost-channel/7
    assert salvage.orphans_dropped == 15
    # each channel costs its 40-byte topic: two fit in 100 bytes
    assert salvage.definitions_dropped == 2
    assert not salvage.intact and "past the memory bounds" in salvage.describe()


def test_large_chunks_checked_then_read_again_keep_what_small_ones_keep(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Chunks past MAX_PARSED_CHUNK_BYTES are checked whole, then parsed again as they
    are taken (made 0 here so every chunk goes that way): a flipped bit still costs
    exactly its chunk."""
    from liveris.kernel import mcap_lenient as lenient

    path = flight(tmp_path / "f.mcap")
    spans = chunk_spans(path)
    data = bytearray(path.read_bytes())
    off, length, _, _ = spans[7]
    data[off + length // 2] ^= 0x04
    monkeypatch.setattr(lenient, "MAX_PARSED_CHUNK_BYTES", 0)
    assert seqs(damaged(tmp_path, data)) == kept_chunks(spans, off, off + length)
    assert seqs(path) == list(range(20 * PER_CHUNK))


def _unchunked(path: Path, n: int) -> Path:
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f, use_chunking=False)
        w.start()
        cid = w.register_channel("uav/state", "json", w.register_schema("s", "jsonschema", b"{}"))
        for seq in range(n):
            w.add_message(cid, 10**18 + seq, state(seq), 10**18 + seq)
        w.finish()
    return path


def test_a_damaged_header_costs_an_unchunked_file_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With damage before its first message, a file without chunks kept 100 000
    messages waiting for a chunk that never came, then dropped every later one as
    "outside the chunks of a chunked file" (50 002 of 150 000 lost). Past the bound on
    what waits, the file is taken as unchunked (the bound made small here)."""
    from liveris.kernel import mcap_lenient as lenient

    monkeypatch.setattr(lenient, "MAX_HELD_RECORDS", 50)
    data = bytearray(_unchunked(tmp_path / "u.mcap", 300).read_bytes())
    data[9] ^= 0xFF  # the Header record's length
    assert seqs(damaged(tmp_path, data)) == list(range(300))


def test_a_one_chunk_file_whose_chunk_length_broke_keeps_no_unchecked_message(
    tmp_path: Path,
) -> None:
    """No sound chunk anywhere, so the file was taken as unchunked and the damaged
    chunk's stored records kept unchecked: a changed payload was recovered as data."""
    src = tmp_path / "one.mcap"
    with open(src, "wb") as f:
        w = FlightWriter(f, compression="none", chunk_size=1 << 20)
        for seq in range(50):
            w.add("uav/state", state(seq), 10**18 + seq * 20_000_000)
        w.finish()
    data = bytearray(src.read_bytes())
    chunk_at = data.index(b"\x06", 8)
    assert chunk_at < 40
    data[chunk_at + 1] ^= 0x01  # the chunk's length
    target = state(7)
    i = bytes(data).index(target)
    data[i + target.index(b'"seq":7') + 6] = ord("9")  # seq 7 -> 9, still valid JSON
    messages, salvage = read_recording(damaged(tmp_path, data))
    originals = {state(k) for k in range(50)}
    assert all(m.payload in originals for m in messages), "a changed message was kept"
    assert not salvage.intact


def test_a_chunk_whose_length_broke_is_framed_by_its_content(tmp_path: Path) -> None:
    """A flipped bit in a chunk's record length cost the whole chunk: its own records
    length frames it, and its CRC proves it."""
    path = flight(tmp_path / "f.mcap")
    spans = chunk_spans(path)
    data = bytearray(path.read_bytes())
    off = spans[4][0]
    data[off + 1] ^= 0x01  # the record length of chunk 4
    messages, salvage = read_recording(damaged(tmp_path, data))
    assert [UavState.decode(m.payload).seq for m in messages] == list(range(20 * PER_CHUNK))
    assert not salvage.intact and "framed by its content" in salvage.describe()


def test_a_message_that_reads_like_a_chunk_header_does_not_make_a_file_chunked(
    tmp_path: Path,
) -> None:
    """Damage before the first message, then a message's opcode turned into a chunk's
    (0x05 -> 0x06): its payload read as a chunk header (start <= end, four zero bytes
    as the compression "") and all 20 000 messages of an unchunked file were lost."""
    import struct

    from mcap.writer import Writer

    path = tmp_path / "u.mcap"
    with open(path, "wb") as f:
        w = Writer(f, use_chunking=False)
        w.start()
        cid = w.register_channel("imu", "cdr", w.register_schema("s", "ros2msg", b"x"))
        for k in range(2000):  # binary payloads: small ints, zeros, a float
            payload = b"\x00\x01\x00\x00" + struct.pack("<IIId", 0, 0, k, 0.5 * k)
            w.add_message(cid, 10**18 + k, payload, 10**18 - k)
        w.finish()
    intact = path.read_bytes()

    def reads_as_a_header(pos: int) -> bool:  # what alone decided "chunked" before
        start, end = struct.unpack_from("<QQ", intact, pos + 9)
        (n,) = struct.unpack_from("<I", intact, pos + 9 + 28)
        return start <= end and n == 0

    pos, target = 8, None
    while target is None:  # the records of the intact file, by their lengths
        opcode, length = struct.unpack_from("<BQ", intact, pos)
        if opcode == 0x05 and pos > 20_000 and reads_as_a_header(pos):
            target = pos
        pos += 9 + length
    data = bytearray(intact)
    data[9] ^= 0x01  # the Header record's length
    data[target] = 0x06
    kept = read_recording(damaged(tmp_path, data))[0]
    assert len(kept) >= 1998, len(kept)


def test_a_records_length_that_swallows_later_chunks_is_not_taken(tmp_path: Path) -> None:
    """lz4 ignores what follows its frame, so a chunk whose records length gained a bit
    (swallowing the 16 chunks after it) still decompressed and checked, and was taken
    as framed by its content: 5 600 of 12 000 messages kept instead of 11 600."""
    import struct

    path = tmp_path / "lz4.mcap"
    with open(path, "wb") as f:
        w = FlightWriter(f, compression="lz4")
        for seq in range(20 * PER_CHUNK):
            w.add("uav/state", state(seq), 10**18 + seq * 20_000_000)
            if seq % PER_CHUNK == PER_CHUNK - 1:
                w.flush()
        w.finish()
    spans = chunk_spans(path)
    data = bytearray(path.read_bytes())
    off, length, _, _ = spans[3]
    (n,) = struct.unpack_from("<I", data, off + 9 + 28)
    stored_at = off + 9 + 28 + 4 + n  # the chunk's records length
    (stored,) = struct.unpack_from("<Q", data, stored_at)
    struct.pack_into("<Q", data, stored_at, stored + (length * 16))
    got = seqs(damaged(tmp_path, data))
    assert got == kept_chunks(spans, off, off + length), len(got)


RUN = {"namespace": "lab", "liveris_version": "0.1.0", "started_ns": "5"}


def contents(path: Path) -> tuple[list, list, list, list]:
    """What mcap's own reader sees: schemas, channels (by content, not id), metadata
    records and messages (topic, log time, publish time, sequence, payload)."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        schemas = sorted((s.name, s.encoding, s.data) for s in summary.schemas.values())
        by_id = {s.id: s.name for s in summary.schemas.values()}
        channels = sorted(
            (c.topic, c.message_encoding, by_id.get(c.schema_id, ""))
            for c in summary.channels.values()
        )
        metadata = [(m.name, m.metadata) for m in reader.iter_metadata()]
        messages = sorted(
            (ch.topic, m.log_time, m.publish_time, m.sequence, m.data)
            for _, ch, m in reader.iter_messages()
        )
    return schemas, channels, metadata, messages


def test_recover_of_an_intact_file_is_the_same_recording(tmp_path: Path) -> None:
    src = tiny_flight(
        tmp_path / "f.mcap", extra=[("ris/mode", b"alternate")], chunk_size=4096, metadata=RUN
    )
    schemas, channels, metadata, messages = contents(src)
    # by construction: 5 typed topics and ris/mode (plain text, no schema); 6 x 150 + 1
    assert (len(schemas), len(channels), len(messages)) == (5, 6, 901)
    assert metadata == [("liveris", RUN)]
    report = recover(src, tmp_path / "fixed.mcap")
    assert report.intact
    assert contents(tmp_path / "fixed.mcap") == (schemas, channels, metadata, messages)


def test_recover_of_a_cut_file_keeps_the_metadata_written_before_the_cut(tmp_path: Path) -> None:
    src = tiny_flight(tmp_path / "f.mcap", chunk_size=4096, finish=False, metadata=RUN)
    cut = damaged(tmp_path, src.read_bytes()[: src.stat().st_size * 2 // 3])
    report = recover(cut, tmp_path / "fixed.mcap")
    assert report.cut_at is not None and report.messages > 0
    _, _, metadata, messages = contents(tmp_path / "fixed.mcap")
    assert metadata == [("liveris", RUN)] and len(messages) == report.messages


def test_recover_shows_its_progress_over_the_bytes_read(tmp_path: Path) -> None:
    src = tiny_flight(tmp_path / "f.mcap", chunk_size=4096)
    seen: list[tuple[int, int]] = []
    recover(src, tmp_path / "fixed.mcap", progress=lambda done, total: seen.append((done, total)))
    size = src.stat().st_size
    assert seen and all(total == size for _, total in seen)
    assert [d for d, _ in seen] == sorted(d for d, _ in seen) and seen[-1][0] <= size
