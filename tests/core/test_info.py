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


# --- events have no gaps; the settings only with --settings ---------------------------
def _write(
    path: Path,
    topics: dict[str, list[int]],
    metadata: tuple[tuple[str, dict[str, str]], ...] = (),
) -> Path:
    samples = sorted((t, topic) for topic, times in topics.items() for t in times)
    with open(path, "wb") as f:
        w = FlightWriter(f, metadata=META)
        for name, values in metadata:
            w.add_metadata(name, values)
        for t, topic in samples:
            w.add(topic, b"{}", T0_NS + t)
        w.finish()
    return path


S = 1000 * MS
# uav/state: 50 Hz for 10 s but for a hole after 5 s (a stream: one gap, 1.02 s).
STATE = [k * 20 * MS for k in range(500) if not 250 < k < 301]
# Silences that the gap rule would call gaps in a stream, each well past 5 median periods
# and 0.1 s: ris/mode put 4 times 0.1 s apart, again 5.7 s later (the demo puts it so);
# sim/phase after 1, 1 and 7 s; a service's log, a burst of 3 lines and one 8 s later.
EVENTS = {
    "ris/mode": [0, S // 10, 2 * S // 10, 3 * S // 10, 6 * S, 6 * S + S // 10],
    "sim/phase": [0, S, 2 * S, 9 * S],
    "liveris/log/predictor": [0, MS, 2 * MS, 8 * S],
}


def test_events_have_no_gaps(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _write(tmp_path / "f.mcap", {"uav/state": STATE, **EVENTS})
    by = {t.topic: t for t in recording_info(path).topics}
    state = by["uav/state"]
    assert state.periodic and state.gap_count == 1
    assert (state.gaps[0].start_ns, state.gaps[0].length_ns) == (T0_NS + 5 * S, 1020 * MS)
    for topic, times in EVENTS.items():
        assert not by[topic].periodic and by[topic].gap_count == 0 and not by[topic].gaps
        assert by[topic].messages == len(times)
    code, out, _ = run(capsys, "info", str(path))
    assert code == 0
    lines = out.splitlines()
    for topic in EVENTS:
        [i] = [k for k, ln in enumerate(lines) if ln.startswith(f"  {topic} ")]
        assert " events " in lines[i] and "gap" not in lines[i + 1], lines[i : i + 2]
    assert out.count("gap(s)") == 1 and "1 gap(s): 1.02 s at +5.00 s" in out
    doc = json.loads(run(capsys, "info", str(path), "--json")[1])
    periodic = {t["topic"]: (t["periodic"], t["gap_count"]) for t in doc["topics"]}
    assert periodic == {"uav/state": (True, 1), **dict.fromkeys(EVENTS, (False, 0))}


def test_other_topics_are_streams_when_their_timing_is(tmp_path: Path) -> None:
    """Topics that are not ours: 100 Hz with 1 ms of jitter (periods 11, 11, 8 ms: none
    off the median 11 ms by a factor 2) and a 1 s hole is a stream with its gap; clicks
    0.1 s and 1 s apart (median 0.55 s: half the periods under 0.275 s) and bursts of 3
    lines 1 ms apart every 2 s (median 1 ms: a third over 2 ms) are events, although
    the 10 s silence in the clicks is a gap by the stream's rule."""
    imu = [10 * MS * k + (k % 3 - 1) * MS + MS for k in range(600) if not 300 < k < 400]
    clicks, t = [], 0
    for k in range(40):
        clicks.append(t)
        t += (S // 10 if k % 2 else S) + (10 * S if k == 20 else 0)
    bursts = [2 * S * k + j * MS for k in range(10) for j in range(3)]
    path = _write(tmp_path / "f.mcap", {"lab/imu": imu, "lab/clicks": clicks, "lab/bursts": bursts})
    by = {t.topic: t for t in recording_info(path).topics}
    assert by["lab/imu"].periodic and by["lab/imu"].gap_count == 1
    assert by["lab/imu"].gaps[0].start_ns == T0_NS + imu[300]
    assert by["lab/imu"].gaps[0].length_ns == imu[301] - imu[300] == 1001 * MS  # k 300, 400
    assert not by["lab/clicks"].periodic and by["lab/clicks"].gap_count == 0
    assert not by["lab/bursts"].periodic and by["lab/bursts"].gap_count == 0


SETTINGS = (
    ("liveris.settings.predictor", {"settings.t_pred_s": "0.013", "zenoh_id": "a1"}),
    ("liveris.settings.optimizer", {"settings.ris.solver": "exact", "zenoh_id": "b2"}),
    ("liveris.settings.predictor", {"settings.t_pred_s": "0.02", "zenoh_id": "c3"}),
)


def test_the_settings_are_shown_only_when_asked_for(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _write(tmp_path / "f.mcap", {"uav/state": STATE}, SETTINGS)
    code, out, _ = run(capsys, "info", str(path))
    assert code == 0 and "settings.t_pred_s" not in out and "zenoh_id" not in out
    tail = out.splitlines()[-len(META) - 3 :]
    assert tail == [
        "metadata:    1",
        "  liveris:",
        *(f"    {k} = {v}" for k, v in META.items()),
        "settings:    3 records, of optimizer, predictor (--settings shows them)",
    ]
    code, shown, _ = run(capsys, "info", str(path), "--settings")
    assert code == 0 and shown.startswith(out.rsplit("settings:", 1)[0])
    assert shown.splitlines()[len(out.splitlines()) - 1 :] == [
        "settings:    3 records, of optimizer, predictor",
        "  liveris.settings.predictor:",
        "    settings.t_pred_s = 0.013",
        "    zenoh_id = a1",
        "  liveris.settings.optimizer:",
        "    settings.ris.solver = exact",
        "    zenoh_id = b2",
        "  liveris.settings.predictor:",
        "    settings.t_pred_s = 0.02",
        "    zenoh_id = c3",
    ]
    doc = json.loads(run(capsys, "info", str(path), "--json")[1])  # --json: every record
    assert [m["name"] for m in doc["metadata"]] == ["liveris", *(n for n, _ in SETTINGS)]
    path = _write(tmp_path / "none.mcap", {"uav/state": STATE})
    assert run(capsys, "info", str(path))[1].splitlines()[-1] == "settings:    none recorded"


def test_a_conflict_is_always_said(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The forged settings were shown as the flight's, with nothing to say that two
    nodes had answered for the predictor."""
    conflict = {"nodes": "3", "zenoh_ids": '["f0", "p1"]', "hosts": '["forger", "pi"]'}
    records = (*SETTINGS, ("liveris.conflict.predictor", conflict))
    path = _write(tmp_path / "f.mcap", {"uav/state": STATE}, records)
    code, out, _ = run(capsys, "info", str(path))
    assert code == 0 and out.splitlines()[-3:] == [
        "settings:    3 records, of optimizer, predictor (--settings shows them)",
        "conflicts:   1: nothing tells which node flew, any may be forged (docs/security.md)",
        "  predictor: 3 nodes answered for the predictor at once (zenoh id f0, host forger; "
        "zenoh id p1, host pi; 1 more)",
    ]
    assert "metadata:    1" in out  # the conflict is not among the other records
    doc = json.loads(run(capsys, "info", str(path), "--json")[1])
    assert doc["conflicts"] == [
        {"service": "predictor", "nodes": 3, "zenoh_ids": ["f0", "p1"], "hosts": ["forger", "pi"]}
    ]
