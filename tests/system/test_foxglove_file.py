"""`liveris eval FLIGHT.mcap --foxglove OUT.mcap` as users run it (the console script),
read back with mcap's own reader, not ours, and each well-known channel checked
against Foxglove's own schema definitions (tests/support/foxglove_schemas.py)."""

from __future__ import annotations

import errno
import hashlib
import io
import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import make_reader

from liveris.analysis import foxglove_file
from liveris.analysis.foxglove_file import METADATA_NAME, write_foxglove
from liveris.kernel.mcap_io import FlightWriter
from schemas import keys
from schemas.messages import RisApplied
from services.view import core
from tests.support import foxglove_schemas
from tests.support.recordings import LAST_BITS, N_STATES
from tests.support.recordings import drawn_flight as flight

LIVERIS = str(Path(sys.executable).with_name("liveris"))
WHOLE_FLIGHT = ("--skip-start-s", "0", "--skip-end-s", "0")


def read(path: Path) -> list[tuple[str, str, str, str, bytes, int]]:
    """(topic, schema name, schema encoding, message encoding, data, log time), by
    mcap's own reader."""
    with open(path, "rb") as f:
        return [
            (
                c.topic,
                s.name if s else "",
                s.encoding if s else "",
                c.message_encoding,
                m.data,
                m.log_time,
            )
            for s, c, m in make_reader(f).iter_messages(log_time_order=True)
        ]


def liveris(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([LIVERIS, *argv], capture_output=True, text=True, timeout=120)


def test_a_recorded_flight_opens_in_foxglove_with_what_the_view_draws(tmp_path: Path) -> None:
    src = flight(tmp_path / "flight.mcap")
    digest = hashlib.sha256(src.read_bytes()).hexdigest()
    dst = tmp_path / "flight.foxglove.mcap"
    r = liveris("eval", str(src), "--foxglove", str(dst), "--no-figures", *WHOLE_FLIGHT)
    assert r.returncode == 0, r.stderr
    assert f"foxglove: {dst}" in r.stderr
    assert hashlib.sha256(src.read_bytes()).hexdigest() == digest  # the recording untouched

    before, after = read(src), read(dst)
    # every message of the recording is there as it was: payload, log time, schema
    drawn_topics = set(core.DRAWN)
    assert Counter(m for m in after if m[0] not in drawn_topics) == Counter(before)

    by_topic: dict[str, list[tuple[str, str, str, bytes, int]]] = {}
    for topic, *rest in after:
        by_topic.setdefault(topic, []).append(tuple(rest))  # type: ignore[arg-type]
    expected = {
        core.TOPIC_TRANSFORMS: "foxglove.FrameTransforms",
        core.TOPIC_RIS: "foxglove.SceneUpdate",
        core.TOPIC_LINK: "foxglove.SceneUpdate",
        core.TOPIC_LOG: "foxglove.Log",
        core.TOPIC_PRED_ERROR: core.PRED_ERROR,
        core.TOPIC_LATENCY: core.LATENCY,
    }
    for topic, schema_name in expected.items():
        assert topic in by_topic, topic
        for name, schema_encoding, encoding, data, _ in by_topic[topic]:
            assert (name, schema_encoding, encoding) == (schema_name, "jsonschema", "json")
            if name.startswith("foxglove."):
                foxglove_schemas.check(name, json.loads(data))  # Foxglove's own definition

    # the frames: one per state, prediction and capture
    frames = Counter(
        tf["child_frame_id"]
        for *_, data, _ in by_topic[core.TOPIC_TRANSFORMS]
        for tf in json.loads(data)["transforms"]
    )
    assert frames == {"uav_ekf": N_STATES, "ris_pred": N_STATES, "ris_truth": 2 * N_STATES + 4}
    # 2 s of patterns at 50 Hz drawn at most at 20 Hz: 41 scenes at most; a pattern held
    # back goes out with the next message 50 ms on (one every 10 ms): 2000 / 60 at least
    scenes = by_topic[core.TOPIC_RIS]
    assert 33 <= len(scenes) <= 41
    # and the last one drawn is the last applied, bit for bit
    one = core.colour(core.COLOUR_BIT_1)
    (entity,) = json.loads(scenes[-1][3])["entities"]
    assert "".join("1" if c["color"] == one else "0" for c in entity["cubes"]) == LAST_BITS
    # every prediction 5 cm off the truth at its target time; the last one's target
    # (t + 13 ms after the last state) is still within the truth
    errors = [json.loads(x[3]) for x in by_topic[core.TOPIC_PRED_ERROR]]
    assert len(errors) == N_STATES
    assert all(e["position_error_cm"] == pytest.approx(5.0) for e in errors)
    assert all(e["yaw_error_deg"] == pytest.approx(0.0, abs=1e-9) for e in errors)
    # end to end: state received -> board's #OK, 4 ms each
    lat = [json.loads(x[3])["end_to_end_ms"] for x in by_topic[core.TOPIC_LATENCY]]
    assert lat == [4.0] * N_STATES
    (log,) = [json.loads(x[3]) for x in by_topic[core.TOPIC_LOG]]
    assert (log["name"], log["level"], log["message"]) == ("ris-driver", 3, "late [#OK]")


def test_foxglove_never_overwrites_and_takes_one_flight(tmp_path: Path) -> None:
    src = flight(tmp_path / "flight.mcap")
    dst = tmp_path / "taken.mcap"
    dst.write_bytes(b"the user's")
    for argv, says in (
        (("eval", str(src), "--foxglove", str(dst)), "exists"),
        (("eval", str(src), "--foxglove", str(src)), "exists"),
        (("eval", str(src), str(src), "--foxglove", str(tmp_path / "new.mcap")), "one flight"),
    ):
        r = liveris(*argv, "--no-figures")
        assert r.returncode == 2, r.stderr
        (line,) = r.stderr.splitlines()
        assert says in line and "Traceback" not in r.stderr
    assert dst.read_bytes() == b"the user's"
    assert not (tmp_path / "new.mcap").exists()


def test_a_drawn_file_drawn_again_has_each_drawing_once(tmp_path: Path) -> None:
    src = flight(tmp_path / "flight.mcap")
    once, twice = tmp_path / "once.mcap", tmp_path / "twice.mcap"
    write_foxglove(src, once)
    write_foxglove(once, twice)
    assert Counter(m[0] for m in read(twice)) == Counter(m[0] for m in read(once))
    with open(twice, "rb") as f:
        names = [m.name for m in make_reader(f).iter_metadata()]
    assert names.count(METADATA_NAME) == 1


def test_a_copy_that_fails_at_its_last_write_is_removed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A full disk at the last flush (on close): the half-written copy is not left to be
    taken for a drawing, nor to refuse the next try with "exists"."""
    src = flight(tmp_path / "flight.mcap")
    dst = tmp_path / "full.mcap"

    class FullAtClose(io.BufferedWriter):
        failed = False

        def close(self) -> None:
            if not FullAtClose.failed:
                FullAtClose.failed = True
                raise OSError(errno.ENOSPC, "No space left on device")
            super().close()

    monkeypatch.setattr(foxglove_file, "create_new", lambda p: FullAtClose(io.FileIO(p, "xb")))
    with pytest.raises(OSError, match="No space left"):
        write_foxglove(src, dst)
    assert not dst.exists()


def test_patterns_of_another_board_are_counted_not_silently_left_out(tmp_path: Path) -> None:
    """An imported flight of a 64-element board (its geometry not recorded) drawn on the
    default 120 elements: no tiles, and the note says why."""
    src = tmp_path / "small.mcap"
    with open(src, "wb") as f:
        w = FlightWriter(f)
        for k in range(3):
            a = RisApplied(
                seq=k, hex="F" * 16, t_sent_ns=k, t_applied_ns=k, rtt_ns=0, source="config"
            )
            w.add(keys.RIS_APPLIED, a.encode(), k)
        w.finish()
    d = write_foxglove(src, tmp_path / "out.mcap")
    assert "3 patterns not drawn: not of the 120 elements" in d.note


def test_a_drawing_keeps_every_settings_record_of_a_restarted_service(tmp_path: Path) -> None:
    """Two records of one service's settings (a restart with other settings): a copy
    that kept one a name lost the second."""
    from tests.support.recordings import tiny_flight

    records = [
        ("liveris.settings.optimizer", {"settings.ris.scenario": '"iii"', "zenoh_id": "a1"}),
        ("liveris.settings.optimizer", {"settings.ris.scenario": '"ii"', "zenoh_id": "c3"}),
    ]
    src = tiny_flight(tmp_path / "f.mcap", seconds=1, records=records)
    dst = tmp_path / "drawn.mcap"
    drawing = write_foxglove(src, dst)
    with open(dst, "rb") as f:
        kept = [(m.name, m.metadata) for m in make_reader(f).iter_metadata()]
    assert [r for r in kept if r[0] == "liveris.settings.optimizer"] == records
    assert "2 records of the optimizer's settings" in drawing.note  # drawn with the first
