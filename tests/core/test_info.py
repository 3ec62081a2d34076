"""liveris info against a recording whose rates, counts, gap and metadata are known by
construction, and on a cut file, a missing one and one that is no MCAP."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from liveris.analysis.info import recording_info
from liveris.apps.cli import main
from liveris.kernel.mcap_io import FlightWriter

T0_NS = 1_700_000_000 * 10**9
MS = 1_000_000
META = {"namespace": "lab", "started_ns": str(T0_NS)}
FLUSH_EVERY = 250
# a/fast: 100 Hz for 10 s with k = 300..349 left out (a 0.51 s silence after 2.99 s);
# b/slow: 20 Hz, no gap; ris/mode: plain text every 4 s (median 0.25 Hz, no gap).
FAST = [k * 10 * MS for k in range(1000) if not 300 <= k < 350]
SLOW = [k * 50 * MS for k in range(200)]
MODE = [0, 4000 * MS, 8000 * MS]


def planted(path: Path, finish: bool = True) -> Path:
    samples = sorted(
        [(t, "a/fast", b'{"x": 1}') for t in FAST]
        + [(t, "b/slow", b'{"y": 2}') for t in SLOW]
        + [(t, "ris/mode", b"active") for t in MODE]
    )
    with open(path, "wb") as f:
        w = FlightWriter(f, compression="lz4", metadata=META)
        for n, (t, topic, payload) in enumerate(samples, 1):
            w.add(topic, payload, T0_NS + t)
            if n % FLUSH_EVERY == 0:
                w.flush()
        if finish:
            w.finish()
        else:
            w.flush()
    return path


def test_info_gives_what_the_recording_was_made_with(tmp_path: Path) -> None:
    info = recording_info(planted(tmp_path / "f.mcap"))
    total = len(FAST) + len(SLOW) + len(MODE)
    assert info.messages == total == 1153 and info.salvage.intact
    assert info.size_bytes == (tmp_path / "f.mcap").stat().st_size
    assert info.start_ns == T0_NS and info.end_ns == T0_NS + 9990 * MS
    assert info.duration_s == pytest.approx(9.99)
    assert info.chunks == {"lz4": math.ceil(total / FLUSH_EVERY)}
    assert info.metadata == (("liveris", META),)
    by = {t.topic: t for t in info.topics}
    assert list(by) == ["a/fast", "b/slow", "ris/mode"]
    fast, slow, mode = by["a/fast"], by["b/slow"], by["ris/mode"]
    assert (fast.messages, slow.messages, mode.messages) == (950, 200, 3)
    assert fast.median_rate_hz == pytest.approx(100.0)
    assert slow.median_rate_hz == pytest.approx(20.0)
    assert mode.median_rate_hz == pytest.approx(0.25)
    assert fast.gap_count == 1 and fast.gaps[0].start_ns == T0_NS + 2990 * MS
    assert fast.gaps[0].length_ns == 510 * MS
    assert slow.gap_count == mode.gap_count == 0
    assert (fast.encoding, mode.encoding, fast.schema, mode.schema) == (
        "json",
        "text/plain",
        "",
        "",
    )


def test_gaps_are_listed_largest_first(tmp_path: Path) -> None:
    times = [k * 10 * MS for k in range(1000) if not (100 <= k < 120 or 500 <= k < 560)]
    with open(tmp_path / "f.mcap", "wb") as f:
        w = FlightWriter(f)
        for t in times:
            w.add("a/fast", b"{}", t)
        w.finish()
    (topic,) = recording_info(tmp_path / "f.mcap").topics
    assert [(g.start_ns, g.length_ns) for g in topic.gaps] == [
        (499 * 10 * MS, 610 * MS),
        (99 * 10 * MS, 210 * MS),
    ]


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_info_json_and_text(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = planted(tmp_path / "f.mcap")
    code, out, _ = run(capsys, "info", str(path), "--json")
    doc = json.loads(out)
    assert code == 0 and doc["messages"] == 1153 and doc["intact"] and doc["damage"] is None
    fast = next(t for t in doc["topics"] if t["topic"] == "a/fast")
    assert fast["gaps"] == [{"start_ns": T0_NS + 2990 * MS, "start_s": 2.99, "length_s": 0.51}]
    assert doc["metadata"] == [{"name": "liveris", "metadata": META}]
    code, out, _ = run(capsys, "info", str(path))
    assert code == 0 and "state:       intact" in out and "lz4: 5 chunks" in out
    assert "1 gap(s): 0.51 s at +2.99 s" in out and "namespace = lab" in out


def test_info_reads_a_cut_file_and_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    whole = planted(tmp_path / "f.mcap", finish=False).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole[: len(whole) * 2 // 3])
    info = recording_info(cut)
    assert not info.salvage.intact and info.salvage.cut_at is not None
    # whole chunks of FLUSH_EVERY messages survive the cut, the one it falls in does not
    assert 0 < info.messages < 1153 and info.messages % FLUSH_EVERY == 0
    assert info.metadata == (("liveris", META),)
    code, out, _ = run(capsys, "info", str(cut))
    assert code == 0 and "damaged" in out and "cut" in out


@pytest.mark.parametrize("kind", ["missing", "text", "empty"])
def test_info_refuses_what_is_not_a_recording_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], kind: str
) -> None:
    path = tmp_path / "x.mcap"
    if kind == "text":
        path.write_text("not a recording at all\n" * 100)
    elif kind == "empty":
        path.write_bytes(b"")
    code, out, err = run(capsys, "info", str(path))
    assert code == 2 and not out and len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err and str(path) in err
