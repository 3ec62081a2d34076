"""recorder, recover and replay: round trips through real files and a real bus."""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from mcap.records import Metadata

from liveris.errors import RunError
from liveris.kernel.mcap_io import FlightWriter, RecordingError, read_messages, recover
from liveris.kernel.mcap_lenient import LenientReader
from liveris.kernel.options import BusOptions
from liveris.kernel.service import Received, Service
from schemas import RisConfig, UavState, keys
from services.recorder import service as recorder_service
from services.recorder.replay import ReplayService, ReplaySettings
from services.recorder.service import RecorderConfig, RecorderService
from tests.support import Bus, fill, running, small_tmpfs, until
from tests.support.recordings import config as support_config

G = 9.80665


def state(seq: int) -> UavState:
    return UavState(
        seq=seq,
        t_rx_ns=1_000 + seq,
        position_ned_m=(0, 0, -2),
        velocity_ned_m_s=(0, 0, 0),
        attitude_ned_rad=(0, 0, 0),
        accel_body_m_s2=(0, 0, -G),
        gyro_body_rad_s=(0, 0, 0),
    )


def config(seq: int) -> RisConfig:
    return support_config(seq, "1" + "0" * 119, t_target_ns=5_000 + seq)


def test_recorder_writes_every_topic_with_schemas(bus: Bus, tmp_path: Path) -> None:
    out = tmp_path / "flight.mcap"
    rec = RecorderService(RecorderConfig(out=str(out)), bus.options)
    with running(rec):
        k = 0
        while not until(lambda: rec.writer is not None and rec.writer.messages > 0, 0.02):
            bus.put("uav/state", state(k).encode())  # until the route is up
            k += 1
        first = rec.writer.messages  # type: ignore[union-attr]
        for i in range(k, k + 100):
            bus.put("uav/state", state(i).encode())
            bus.put("ris/config", config(i).encode())
        bus.put("ris/mode", "alternate")
        assert until(lambda: rec.status()["recorded"] >= first + 201, 5.0)
    # closed as SIGTERM would: the file is finished, with a summary
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        counts = {
            summary.channels[c].topic: n
            for c, n in summary.statistics.channel_message_counts.items()
        }
        schemas = {s.name: s for s in summary.schemas.values()}
    assert counts["uav/state"] >= 100 and counts["ris/config"] == 100 and counts["ris/mode"] == 1
    assert json.loads(schemas["liveris.UavState"].data)["title"] == "liveris.UavState"
    assert schemas["liveris.UavState"].encoding == "jsonschema"
    msgs = list(read_messages(out, ["ris/config"]))
    assert msgs[0].publish_time_ns == RisConfig.decode(msgs[0].payload).t_target_ns
    assert [RisConfig.decode(m.payload).seq for m in msgs] == list(range(k, k + 100))
    mode = next(iter(read_messages(out, ["ris/mode"])))
    assert mode.payload == b"alternate"


def _state_with(**patch: object) -> bytes:
    obj = state(7).to_dict()
    obj.update(patch)
    return json.dumps(obj).encode()


# Payloads no service would accept; the recorder keeps each one, byte for byte, in the
# order given (the first on ris/mode and on sim/phase decides those topics' encoding).
HOSTILE = [
    ("uav/state", b"[" * 100_000 + b"]" * 100_000),  # deep nesting
    ("uav/state", _state_with(t_rx_ns=-1)),  # MCAP times are unsigned
    ("uav/state", _state_with(t_rx_ns=2**64)),
    ("uav/state", _state_with(t_rx_ns=10**30)),
    ("uav/state", _state_with(t_rx_ns=1.5e9)),
    ("uav/state", _state_with(t_rx_ns=True)),
    ("ris/config", b'{"t_target_ns": -5, "seq": 1}'),
    ("mcs/pose", b'{"t_ns": 1, "pad": "' + b"x" * 5_000_000 + b'"}'),  # 5 MB
    ("vna/s21", b"not json"),
    ("ris/applied", b"\xff\xfe\x00\x80"),  # not UTF-8
    ("ris/mode", b"{" * 50_000),  # not JSON, and nested past the recursion limit
    ("ris/mode", b"[" * 100_000 + b"]" * 100_000),
    ("sim/phase", b"\xc3\x28"),
    ("rogue/topic", b"[[[[1]]]]"),
]


def test_recorder_keeps_every_hostile_payload_and_keeps_running(bus: Bus, tmp_path: Path) -> None:
    out = tmp_path / "flight.mcap"
    rec = RecorderService(RecorderConfig(out=str(out)), bus.options)
    with running(rec):
        k = 0
        while not until(lambda: rec.status()["recorded"] > 0, 0.02):
            bus.put("uav/state", state(k).encode())  # until the route is up
            k += 1
        first = rec.status()["recorded"]
        for key, payload in HOSTILE:
            bus.put(key, payload)
        bus.put("uav/state", state(10_000).encode())  # and life goes on
        assert until(lambda: rec.status()["recorded"] == first + len(HOSTILE) + 1, 10.0), (
            rec.status()
        )
        assert not rec.stop.is_set()
    got = [(m.topic, m.payload) for m in read_messages(out)]
    for item in HOSTILE:
        assert item in got, item[0]
    assert got[-1] == ("uav/state", state(10_000).encode())
    # an unusable own time leaves the receive time as publish time
    for m in read_messages(out, ["uav/state", "ris/config"]):
        if m.payload in (HOSTILE[1][1], HOSTILE[2][1], HOSTILE[6][1]):
            assert m.publish_time_ns == m.log_time_ns


def test_recover_salvages_all_flushed_chunks(bus: Bus, tmp_path: Path) -> None:
    out = tmp_path / "flight.mcap"
    rec = RecorderService(RecorderConfig(out=str(out), flush_s=0.1), bus.options)
    with running(rec):
        k = 0
        while not until(lambda: rec.writer is not None and rec.writer.messages > 0, 0.02):
            bus.put("uav/state", state(k).encode())
            k += 1
        for i in range(k, k + 50):
            bus.put("uav/state", state(i).encode())
        assert until(lambda: rec.status()["recorded"] >= k + 1 + 49, 5.0)
        recorded = rec.status()["recorded"]
        # What a SIGKILL leaves behind: the bytes on disk, no footer, no summary.
        # Within a flush period (0.1 s) every message is on disk.
        broken, fixed = tmp_path / "broken.mcap", tmp_path / "fixed.mcap"

        def salvaged() -> int:
            shutil.copyfile(out, broken)
            fixed.unlink(missing_ok=True)
            try:
                return recover(broken, fixed).topics.get("uav/state", 0)
            except RecordingError:  # nothing flushed yet
                return 0

        assert until(lambda: salvaged() == recorded, 1.0)
    assert len(list(read_messages(fixed))) == recorded
    # a file cut in the middle of a chunk still gives what came before
    data = broken.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) - 7])
    report = recover(tmp_path / "cut.mcap", tmp_path / "cut_fixed.mcap")
    assert 0 < report.messages <= recorded and report.cut_at is not None


def test_replay_publishes_with_original_timing(bus: Bus, tmp_path: Path) -> None:
    src = tmp_path / "src.mcap"
    with open(src, "wb") as f:
        w = FlightWriter(f)
        for i in range(20):  # 50 Hz for 0.4 s
            w.add("uav/state", state(i).encode(), log_time_ns=10**9 + i * 20_000_000)
        w.finish()
    got = bus.collect("uav/state")
    replay = ReplayService(ReplaySettings(str(src), topics=("uav/state",)), bus.options)
    with running(replay):
        assert until(lambda: len(got) == 20, 5.0)
    assert [UavState.decode(p).seq for _, p in got] == list(range(20))
    span_s = (got[-1][0] - got[0][0]) / 1e9
    assert 0.35 < span_s < 0.6  # 19 intervals of 20 ms at real time
    got.clear()
    fast = ReplayService(ReplaySettings(str(src), speed="max"), bus.options)
    with running(fast):
        assert until(lambda: len(got) == 20, 5.0)
    assert (got[-1][0] - got[0][0]) / 1e9 < 0.2


class SlowConsumer(Service):
    """A service that takes 0.3 ms per state: a replay at full speed outruns it."""

    def __init__(self, bus: Bus) -> None:
        super().__init__("slow-consumer", bus.options)
        self.handled = 0

    def declare(self) -> None:
        self.handle_inline("uav/state", UavState, self.handle, policy="fifo")

    def handle(self, _item: Received) -> None:
        t_end = time.perf_counter() + 0.0003  # work, not synchronisation
        while time.perf_counter() < t_end:
            pass
        self.handled += 1

    def run(self) -> None:
        self.stop.wait()


def test_replay_ends_only_when_the_services_have_taken_every_sample(
    bus: Bus, tmp_path: Path
) -> None:
    n = 2000  # 0.6 s of the consumer's work; the replay puts them in a fraction of that
    src = tmp_path / "src.mcap"
    with open(src, "wb") as f:
        w = FlightWriter(f)
        for i in range(n):
            w.add("uav/state", state(i).encode(), log_time_ns=10**9 + i * 20_000_000)
        w.finish()
    # A node that answers status queries with no status: the replay stopped at its
    # first round trip with a traceback (exit 1), before it published anything.
    key = bus.key(f"{keys.STATUS_PREFIX}/stranger")
    stranger = bus.session.declare_queryable(key, lambda q: q.reply(key, b"not json"))
    with running(SlowConsumer(bus)) as consumer:
        replay = ReplayService(
            ReplaySettings(str(src), speed="max", topics=("uav/state",)), bus.options
        )
        with replay:
            replay.run()  # returns after its end-of-replay round trip
            assert consumer.handled == n  # at once: nothing is still in flight
            assert replay.flushed_by == ["slow-consumer"]
            assert replay.status()["malformed"] == 2  # one a round trip
    stranger.undeclare()


def test_status_is_one_consistent_snapshot_while_the_writer_adds_topics(
    bus: Bus, tmp_path: Path
) -> None:
    """The status hook runs in zenoh's thread while the writer thread adds messages and
    new topics: every answer is whole (recorded == the sum over topics), none raises."""
    import sys
    import threading

    rec = RecorderService(RecorderConfig(out=str(tmp_path / "f.mcap")), bus.options)
    bad: list[object] = []
    done = threading.Event()

    def poll() -> None:  # as the status queryable's callback does, as often as it can
        while not done.is_set():
            try:
                st = rec.status()
            except Exception as exc:
                bad.append(exc)
                return
            if st["recorded"] != sum(st["topics"].values()):
                bad.append(st)
                return

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as the interpreter can
    poller = threading.Thread(target=poll)
    try:
        with running(rec):
            poller.start()
            n = 20_000
            for i in range(n):
                bus.put(f"t/{i % 3000}", b"{}")
            assert until(lambda: rec.status()["recorded"] == n or bool(bad), 30.0)
    finally:
        done.set()
        if poller.is_alive():
            poller.join()
        sys.setswitchinterval(old)
    assert not bad, bad[0]


def test_out_names_a_new_file_every_time(tmp_path: Path) -> None:
    import datetime
    import re

    from liveris.kernel.mcap_io import open_recording, recording_candidates

    taken = tmp_path / "f.mcap"
    taken.write_bytes(b"an earlier flight")
    got = []
    for _ in range(3):
        path, f = open_recording(str(taken))
        f.close()
        got.append(path)
    assert got == [tmp_path / "f-2.mcap", tmp_path / "f-3.mcap", tmp_path / "f-4.mcap"]
    assert taken.read_bytes() == b"an earlier flight"
    # a folder, existing or to be created (a trailing "/"), gets a time-stamped name
    now = datetime.datetime(2025, 3, 4, 5, 6, 7)
    assert (
        next(recording_candidates(str(tmp_path), now)) == tmp_path / "flight-20250304-050607.mcap"
    )
    path, f = open_recording(f"{tmp_path}/runs/")
    f.close()
    assert path.parent == tmp_path / "runs"
    assert re.fullmatch(r"flight-\d{8}-\d{6}\.mcap", path.name), path.name


def test_replay_reads_its_file_before_opening_a_session(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import zenoh

    from liveris.apps.cli import main

    def no_session(*_: object) -> None:
        raise AssertionError("a zenoh session was opened for a file that is no recording")

    monkeypatch.setattr(zenoh, "open", no_session)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"")
    assert main(["replay", str(bad), "--no-multicast-scouting"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"liveris replay: error: {bad}: empty file, not a recording"]


def test_replay_of_a_cut_recording_publishes_what_is_left(bus: Bus, tmp_path: Path) -> None:
    src = tmp_path / "killed.mcap"
    with open(src, "wb") as f:
        w = FlightWriter(f)
        for i in range(40):
            w.add("uav/state", state(i).encode(), log_time_ns=10**9 + i * 20_000_000)
            if i == 19:
                w.flush()  # the first chunk is whole on disk
                second_chunk = f.tell()
        w.flush()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(src.read_bytes()[: second_chunk + 50])  # killed while writing it
    got = bus.collect("uav/state")
    replay = ReplayService(ReplaySettings(str(cut), speed="max"), bus.options)
    with running(replay):
        assert until(lambda: len(got) == 20, 5.0)
    assert [UavState.decode(p).seq for _, p in got] == list(range(20))


def test_replay_skips_a_gap_where_the_recording_clock_stepped(bus: Bus, tmp_path: Path) -> None:
    """A recording whose clock jumped 30 days (a Pi without a real-time clock syncing in
    flight) made a replay at real time wait 30 days."""
    src = tmp_path / "stepped.mcap"
    day = 86_400 * 10**9
    with open(src, "wb") as f:
        w = FlightWriter(f)
        for i in range(20):  # 0.2 s at 50 Hz, 30 days of silence, 0.2 s more
            t = 10**9 + i * 20_000_000 + (30 * day if i >= 10 else 0)
            w.add("uav/state", state(i).encode(), log_time_ns=t)
        w.finish()
    got = bus.collect("uav/state")
    replay = ReplayService(ReplaySettings(str(src), max_gap_s=1.0), bus.options)
    with running(replay):
        assert until(lambda: len(got) == 20, 10.0)
    assert [UavState.decode(p).seq for _, p in got] == list(range(20))
    # the gap shrank to max_gap_s (1 s), the rest kept its timing: 18 intervals of 20 ms
    span_s = (got[-1][0] - got[0][0]) / 1e9
    assert 1.3 < span_s < 3.0, span_s


def test_replay_keeps_file_order_and_pace_where_the_recording_clock_stepped_back(
    bus: Bus, tmp_path: Path
) -> None:
    """Sorted by log time, a recording whose clock stepped back 5 s was replayed with
    its second stretch first. In file order and re-paced at the step, each stretch
    keeps its 20 ms intervals."""
    src = tmp_path / "back.mcap"
    with open(src, "wb") as f:
        w = FlightWriter(f)
        for i in range(30):
            t = 100 * 10**9 + i * 20_000_000 - (5 * 10**9 if i >= 15 else 0)
            w.add("uav/state", state(i).encode(), log_time_ns=t)
        w.finish()
    got = bus.collect("uav/state")
    replay = ReplayService(ReplaySettings(str(src)), bus.options)
    with running(replay):
        assert until(lambda: len(got) == 30, 10.0)
    assert [UavState.decode(p).seq for _, p in got] == list(range(30))
    # after the step, 14 intervals of 20 ms (0.28 s), not a burst
    second_s = (got[-1][0] - got[15][0]) / 1e9
    assert second_s > 0.2, second_s


def test_pacing_keeps_each_topic_on_its_own_clock() -> None:
    """One clock for all topics: a topic whose log clock ran 2 s ahead made each sample
    of the others a step back (a 60 s file took 1 248 s, with 600 warnings)."""
    from services.recorder.replay import Pacing

    ms = 1_000_000
    pace = Pacing(speed=1.0, max_gap_ns=10_000 * ms)
    assert pace.due("a", 0, now_s=100.0) == 100.0
    # its own clock, 2 s ahead: due with the sample before it in the file
    assert pace.due("b", 2_000 * ms, now_s=100.001) == 100.0
    # by hand: each topic due at its first sample's due time plus its own log interval
    assert pace.due("a", 20 * ms, now_s=100.0) == pytest.approx(100.02)
    assert pace.due("b", 2_100 * ms, now_s=100.0) == pytest.approx(100.1)
    assert pace.due("a", 18 * ms, now_s=100.0) == pytest.approx(100.018)  # disorder: at once
    assert pace.warned == 0
    # a back step of 5 s: on at pace from the newest sample's due time
    assert pace.due("a", -4_980 * ms, now_s=100.0) == pytest.approx(100.02)
    assert pace.said is not None and "back 5.0 s" in pace.said
    assert pace.due("a", -4_960 * ms, now_s=100.0) == pytest.approx(100.04)
    # a gap of an hour: shrunk to max_gap (10 s)
    assert pace.due("b", 2_100 * ms + 3_600_000 * ms, now_s=100.0) == pytest.approx(110.1)
    assert pace.warned == 2


def test_a_stall_as_a_topic_first_appears_does_not_hold_it_late() -> None:
    """A topic's clock was set from the wall time its first sample was reached: a 0.4 s
    stall just then held it late for good, and 1 448 of 1 737 sends went in bursts."""
    from services.recorder.replay import Pacing

    ms = 1_000_000
    pace = Pacing(speed=1.0, max_gap_ns=100_000 * ms)
    assert pace.due("a", 0, now_s=0.0) == 0.0
    assert pace.due("a", 30_000 * ms, now_s=30.0) == pytest.approx(30.0)
    # b first comes right after, but the loop stalled 0.4 s before reaching it
    assert pace.due("b", 30_000 * ms, now_s=30.4) == pytest.approx(30.0)
    assert pace.due("b", 30_100 * ms, now_s=30.4) == pytest.approx(30.1)  # b keeps a's time


def test_a_dropout_in_one_topic_comes_back_on_the_others_schedule() -> None:
    """A gap longer than max_gap in one topic alone re-paced it from its own clock, 5 s
    ahead of the others: its samples went out in bursts, up to 100 ms off."""
    from services.recorder.replay import Pacing

    ms = 1_000_000
    a = [("a", k * 20 * ms) for k in range(2000) if not 20_000 <= k * 20 < 35_000]
    b = [("b", k * 100 * ms) for k in range(400)]
    pace, now, late = Pacing(speed=1.0, max_gap_ns=10_000 * ms), 0.0, 0.0
    for topic, t_ns in sorted(a + b, key=lambda m: m[1]):
        due = pace.due(topic, t_ns, now)
        now = max(now, due)
        late = max(late, abs(due - t_ns / 1e9))  # by hand: due at its own log time
    # back on the schedule as of the sample before it: off by at most that sample's
    # interval (b's 100 ms), not 5 s
    assert pace.warned == 1 and late <= 0.1 + 1e-9, late


# --- splits, exclusions, the run's settings as metadata ---------------------------------
def _warm_up(bus: Bus, rec: RecorderService) -> int:
    """Put on warm/up until the recorder has one: the route is then in place, and what
    follows on the bus is recorded whole. Returns how many it recorded."""
    while not until(lambda: rec.status()["recorded"] > 0, 0.02):
        bus.put("warm/up", b"{}")
    return rec.status()["recorded"]


def _states_in(part: Path) -> list[int]:
    """The uav/state seqs of one part, read with mcap's own reader (not ours)."""
    with open(part, "rb") as f:
        reader = make_reader(f)
        return [
            json.loads(m.data)["seq"]
            for _, ch, m in reader.iter_messages(log_time_order=False)
            if ch.topic == "uav/state"
        ]


def _finished_with_metadata(part: Path) -> list[str]:
    with open(part, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()  # a finished file: its summary is there
        assert summary is not None and summary.statistics is not None
        return [m.name for m in reader.iter_metadata()]


def test_a_split_recording_holds_every_message_once_in_finished_parts(
    bus: Bus, tmp_path: Path
) -> None:
    n = 600
    cfg = RecorderConfig(
        out=str(tmp_path) + "/", split_size_mb=0.1, chunk_size=16_384, compression="none"
    )
    rec = RecorderService(cfg, bus.options)
    with running(rec):
        warm = _warm_up(bus, rec)
        pad = "x" * 600  # ~1 KB a state: 0.1 MB parts of about 100
        for seq in range(n):
            obj = state(seq).to_dict()
            obj["pad"] = pad
            bus.put("uav/state", json.dumps(obj).encode())
        assert until(lambda: rec.status()["recorded"] >= warm + n, 10.0)
    parts = sorted(tmp_path.glob("*.mcap"))
    assert parts == rec.parts and len(parts) >= 4, parts
    assert all(p.name.endswith(f"-{k:04d}.mcap") for k, p in enumerate(parts, 1))
    seqs = [_states_in(p) for p in parts]
    assert [s for part in seqs for s in part] == list(range(n))  # in order, each once
    for p in parts:
        assert _finished_with_metadata(p)[:2] == ["liveris", "liveris.settings.recorder"]
        assert p.stat().st_size < 0.1e6 + 20_000  # a part is cut at its size, about


def test_parts_by_duration_follow_the_receive_times(bus: Bus, tmp_path: Path) -> None:
    out = tmp_path / "f.mcap"
    rec = RecorderService(RecorderConfig(out=str(out), split_duration_s=1.0), bus.options)
    with running(rec):
        # scripted arrivals 0.1 s apart: parts of exactly ten
        for seq in range(35):
            rec.inbox.put(Received("uav/state", state(seq).encode(), 10**18 + seq * 10**8))
        assert until(lambda: rec.status()["recorded"] == 35, 5.0)
    assert [p.name for p in rec.parts] == [f"f-{k:04d}.mcap" for k in (1, 2, 3, 4)]
    assert [_states_in(p) for p in rec.parts] == [
        list(range(0, 10)),
        list(range(10, 20)),
        list(range(20, 30)),
        list(range(30, 35)),
    ]
    with open(rec.parts[1], "rb") as f:  # sequence numbers go on across the parts
        assert [m.sequence for _, _, m in make_reader(f).iter_messages()] == list(range(10, 20))


def test_a_split_recording_never_writes_over_a_part(bus: Bus, tmp_path: Path) -> None:
    taken = tmp_path / "f-0001.mcap"
    taken.write_bytes(b"somebody's flight")
    (tmp_path / "f-2-0002.mcap").write_bytes(b"another one")
    out = tmp_path / "f.mcap"
    rec = RecorderService(RecorderConfig(out=str(out), split_duration_s=1.0), bus.options)
    with running(rec):
        for seq in range(25):
            rec.inbox.put(Received("uav/state", state(seq).encode(), 10**18 + seq * 10**8))
        assert until(lambda: rec.status()["recorded"] == 25, 5.0)
    assert [p.name for p in rec.parts] == ["f-2-0001.mcap", "f-2-0003.mcap", "f-2-0004.mcap"]
    assert taken.read_bytes() == b"somebody's flight"
    assert (tmp_path / "f-2-0002.mcap").read_bytes() == b"another one"


def test_excluded_keys_are_not_recorded(bus: Bus, tmp_path: Path) -> None:
    out = tmp_path / "f.mcap"
    cfg = RecorderConfig(out=str(out), exclude=("sim/**", "ris/mode"))
    rec = RecorderService(cfg, bus.options)
    with running(rec):
        warm = _warm_up(bus, rec)
        for seq in range(20):
            bus.put("sim/phase", b'{"phase": "hover"}')
            bus.put("ris/mode", "active")
            bus.put("uav/state", state(seq).encode())
        assert until(lambda: rec.status()["recorded"] >= warm + 20, 5.0)
        assert until(lambda: rec.status()["excluded"] == 40, 5.0)
    topics = {m.topic for m in read_messages(out)}
    assert topics == {"warm/up", "uav/state"}


@dataclass(frozen=True)
class _Settings:
    solver: str = "paper"
    t_pred_s: float = 0.05
    password: str = "hunter2"
    password_file: str = "/run/secrets/zenoh"


def test_every_services_settings_are_in_the_recording_as_soon_as_seen(
    bus: Bus, tmp_path: Path
) -> None:
    out = tmp_path / "f.mcap"
    before = Service("early", bus.options)
    before.show_settings(_Settings(solver="gradient"))
    after = Service("late", bus.options)
    after.show_settings(_Settings(t_pred_s=0.1))
    rec = RecorderService(RecorderConfig(out=str(out)), bus.options)
    with before, running(rec):
        names = ("liveris.settings.early", "liveris.settings.late")
        assert until(lambda: names[0] in dict(rec.metadata), 5.0)
        with after:  # a service that comes up after the recorder: its token is seen
            assert until(lambda: names[1] in dict(rec.metadata), 5.0)
        # already in the file while the recorder runs: a SIGKILL now would keep them
        live = {m.name: m.metadata for m in LenientReader(out) if isinstance(m, Metadata)}
        assert set(names) <= set(live)
    with open(out, "rb") as f:
        records = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert records == live
    early, late = records[names[0]], records[names[1]]
    assert early["settings.solver"] == "gradient" and late["settings.t_pred_s"] == "0.1"
    assert early["bus.namespace"] == bus.namespace and "host" in early
    assert not any(
        "password" in k or "hunter2" in v for r in records.values() for k, v in r.items()
    )
    run = records["liveris"]
    assert {
        "namespace",
        "liveris_version",
        "zenoh_version",
        "mcap_version",
        "python_version",
        "host",
        "started_ns",
    } <= set(run)
    own = records["liveris.settings.recorder"]
    assert own["settings.out"] == str(out) and own["settings.exclude"] == "[]"


class _Nodes:
    """Nodes on the test's bus as any session may make them: a liveliness token and a
    status queryable under a name, answering whatever ``answer`` returns."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self.entities: dict[str, list[Any]] = {}

    def add(self, name: str, answer: Any) -> None:
        key = self.bus.key(f"{keys.STATUS_PREFIX}/{name}")
        self.entities[name] = [
            self.bus.session.declare_queryable(key, lambda q: q.reply(key, answer())),
            self.bus.session.liveliness().declare_token(self.bus.key(f"liveris/alive/{name}")),
        ]

    def token_again(self, name: str) -> None:
        """As a restarted service's: the token goes and comes back."""
        token = self.entities[name].pop()
        token.undeclare()
        self.entities[name].append(
            self.bus.session.liveliness().declare_token(self.bus.key(f"liveris/alive/{name}"))
        )

    def close(self) -> None:
        for entities in self.entities.values():
            for entity in entities:
                entity.undeclare()


def _settings_of(name: str, **settings: Any) -> Any:
    body = json.dumps({"service": name, "host": "here", "settings": settings}).encode()
    return lambda: body


def _settings_records(path: Path) -> list[tuple[str, dict[str, str]]]:
    with open(path, "rb") as f:
        return [
            (m.name, m.metadata)
            for m in make_reader(f).iter_metadata()
            if m.name.startswith("liveris.settings.") and m.name != "liveris.settings.recorder"
        ]


def test_settings_are_taken_from_the_services_own_key_and_bounded(
    bus: Bus, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A node answering under its own key as the optimizer, with a forged host, was
    recorded as a second liveris.settings.optimizer; every name's settings were kept,
    whatever their size: 500 names of 20 KB added 10 MB to the file, and as much again
    to each part."""
    caplog.set_level("WARNING", logger="liveris")
    out = tmp_path / "f.mcap"
    rec = RecorderService(RecorderConfig(out=str(out)), bus.options)
    nodes = _Nodes(bus)
    big = recorder_service.MAX_SETTINGS_RECORD_BYTES
    many = recorder_service.MAX_SETTINGS_SERVICES
    try:
        with running(rec):
            nodes.add("evil", _settings_of("optimizer", solver="forged"))
            nodes.add("huge", _settings_of("huge", pad="x" * big))
            assert until(lambda: sum(rec.status()["settings_refused"].values()) == 2, 5)
            # their queries over (answered and refused), each name is a service's slot
            for k in range(many + 8):
                nodes.add(f"s{k:02d}", _settings_of(f"s{k:02d}", k=k))
            assert until(lambda: len(rec.metadata) == 2 + many, 5)
            assert until(lambda: rec.status()["settings_refused"].get("services") == 8, 5)
            assert rec.status()["settings_refused"] == {
                "not_its_status": 1,
                "too_large": 1,
                "services": 8,
            }
    finally:
        nodes.close()
    records = _settings_records(out)
    names = [n.removeprefix("liveris.settings.") for n, _ in records]
    assert len(names) == many and len(set(names)) == many, names
    assert set(names) <= {f"s{k:02d}" for k in range(many + 8)}
    assert all(r["host"] == "here" and len(r["zenoh_id"]) >= 16 for _, r in records)
    refused = [r.getMessage() for r in caplog.records if "settings refused" in r.getMessage()]
    assert len(refused) == 3, refused  # once per reason, in the order the answers came
    assert any("liveris/status/evil: not the status of the service it names" in r for r in refused)


def test_a_restarted_service_with_other_settings_is_recorded_again_up_to_a_bound(
    bus: Bus, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each distinct answer was kept, and written into every later part, without end."""
    monkeypatch.setattr(recorder_service, "SETTINGS_MIN_GAP_S", 0.02)  # a token: ask at once
    out = tmp_path / "f.mcap"
    rec = RecorderService(RecorderConfig(out=str(out)), bus.options)
    nodes = _Nodes(bus)
    run = [0]
    nodes.add("predictor", lambda: _settings_of("predictor", t_pred_s=run[0] * 0.001)())
    versions = recorder_service.MAX_SETTINGS_VERSIONS
    try:
        with running(rec):
            assert until(lambda: len(rec.metadata) == 3, 5)
            nodes.token_again("predictor")  # the same settings: nothing new
            for k in range(1, versions + 2):
                run[0] = k
                nodes.token_again("predictor")
                done = min(k + 1, versions)
                assert until(
                    lambda done=done, k=k: (
                        len(rec.metadata) == 2 + done
                        and rec.status()["settings_refused"].get("versions", 0)
                        == max(0, k + 1 - done)
                    ),
                    5,
                ), (k, rec.status()["settings_refused"])
    finally:
        nodes.close()
    t_preds = [r["settings.t_pred_s"] for _, r in _settings_records(out)]
    assert t_preds == [json.dumps(k * 0.001) for k in range(versions)]


def _zid(session: Any) -> str:
    return str(session.info.zid())


def test_a_service_whose_token_another_node_held_is_recorded_and_the_conflict_said(
    bus: Bus, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A forger declared the predictor's and the optimizer's tokens before the real ones
    started: theirs were then no new token (zenoh tells of a key once, whoever holds
    it), the recorder never asked them, and the recording held the forged settings
    alone, as if they were the services'. Now every node that answers is recorded, and
    two at once are a conflict the recording says, also where the forger filled the
    room of the service's records (the optimizer's: one record of 16 KB)."""
    monkeypatch.setattr(recorder_service, "SETTINGS_POLL_S", 0.2, raising=False)
    out = tmp_path / "f.mcap"
    rec = RecorderService(RecorderConfig(out=str(out)), bus.options)
    nodes = _Nodes(bus)
    forged = {"host": "forger", "settings": {"lever_arm_frd_m": [1.0, 0.0, 0.0]}}
    room = 16 * 1024  # what each of ours may hold, as docs/security.md says
    big = {**forged, "settings": {"pad": "x" * (room - 200)}}
    real = {name: Service(name, bus.options) for name in ("predictor", "optimizer")}
    for svc in real.values():
        svc.show_settings(_Settings(t_pred_s=0.013))
    try:
        with running(rec):
            nodes.add("predictor", lambda: json.dumps({"service": "predictor", **forged}))
            nodes.add("optimizer", lambda: json.dumps({"service": "optimizer", **big}))
            assert until(lambda: len(rec.metadata) == 4, 5)
            with real["predictor"], real["optimizer"]:
                ids = {n: _zid(svc.session) for n, svc in real.items()}
                said = {"liveris.conflict.predictor", "liveris.conflict.optimizer"}
                assert until(lambda: said <= {n for n, _ in rec.metadata}, 5)
            assert sorted(rec.status()["settings_conflicts"]) == ["optimizer", "predictor"]
            assert rec.status()["settings_refused"] == {"total": 1}  # the real optimizer's
    finally:
        nodes.close()
    forger = _zid(bus.session)
    with open(out, "rb") as f:
        records = [(m.name, m.metadata) for m in make_reader(f).iter_metadata()]
    predictor = [r for n, r in records if n == "liveris.settings.predictor"]
    assert [(r["zenoh_id"], r["host"]) for r in predictor[:1]] == [(forger, "forger")]
    assert [r["zenoh_id"] for r in predictor[1:]] == [ids["predictor"]]
    assert predictor[1]["settings.t_pred_s"] == "0.013"
    assert [r["zenoh_id"] for n, r in records if n == "liveris.settings.optimizer"] == [forger]
    conflicts = {n: r for n, r in records if n.startswith("liveris.conflict.")}
    assert set(conflicts) == {"liveris.conflict.predictor", "liveris.conflict.optimizer"}
    for name, r in conflicts.items():
        real_id = ids[name.rsplit(".", 1)[1]]
        assert r["nodes"] == "2" and set(json.loads(r["zenoh_ids"])) == {forger, real_id}
        pairs = dict(zip(json.loads(r["zenoh_ids"]), json.loads(r["hosts"]), strict=True))
        assert pairs[forger] == "forger" and pairs[real_id] != "forger"


def test_made_up_names_cannot_take_the_room_of_liverises_own_services(
    bus: Bus, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """40 made-up names took the 32 places of services, first come, and their records
    the bytes there were: the real optimizer and predictor, coming after, were refused
    ("past 32 services"). Each of ours has room of its own now."""
    monkeypatch.setattr(recorder_service, "SETTINGS_POLL_S", 0.2, raising=False)
    out = tmp_path / "f.mcap"
    rec = RecorderService(RecorderConfig(out=str(out)), bus.options)
    nodes = _Nodes(bus)
    places, pool = 32, 64 * 1024  # the bounds of other names, as docs/security.md says
    pad = ["x" * 1000]
    for k in range(places + 8):
        name = f"fake{k:02d}"
        body = {"service": name, "host": "here"}
        nodes.add(name, lambda body=body: json.dumps({**body, "settings": {"pad": pad[0]}}))
    # a record's bytes by hand: each key and value with its 4-byte length
    zid = len(_zid(bus.session))
    first = (8 + 4 + 4) + (8 + 12 + 1000) + (8 + 8 + zid)
    second = first + 1000
    fit = (pool - places * first) // second  # of the second records, in what is left
    real = [Service(name, bus.options) for name in ("predictor", "optimizer")]
    for svc in real:
        svc.show_settings(_Settings())
    try:
        with running(rec):
            assert until(lambda: rec.status()["settings_refused"] == {"services": 8}, 5)
            pad[0] = "y" * 2000  # each a second record, until the bytes are taken too
            done = {"services": 16, "total": places - fit}
            assert until(lambda: rec.status()["settings_refused"] == done, 5)
            assert len(rec.metadata) == 2 + places + fit
            with real[0], real[1]:
                assert until(lambda: len(rec.metadata) == 2 + places + fit + 2, 5)
            assert rec.status()["settings_refused"] == done
    finally:
        nodes.close()
    names = [n.removeprefix("liveris.settings.") for n, _ in _settings_records(out)]
    assert sorted(names[-2:]) == ["optimizer", "predictor"]


def test_parts_are_cut_by_their_messages_not_by_their_metadata(bus: Bus, tmp_path: Path) -> None:
    """Settings records past the split size made every message a part of its own (69
    parts of one message each filled a 200 MB disk in 0.3 s)."""
    cfg = RecorderConfig(out=str(tmp_path) + "/", split_size_mb=0.1, compression="none")
    rec = RecorderService(cfg, bus.options)
    nodes = _Nodes(bus)
    names = sorted(keys.SERVICE_NAMES - {"recorder"})  # each has room of its own
    n = len(names)  # 11 of 12 KB each: 0.13 MB of settings, past the 0.1 MB of a part
    try:
        with running(rec):
            for name in names:
                nodes.add(name, _settings_of(name, pad="x" * 12_000))
            assert until(lambda: len(rec.metadata) == 2 + n, 5)
            for seq in range(30):  # 30 states of 0.3 KB: 9 KB, a tenth of a part
                rec.inbox.put(Received("uav/state", state(seq).encode(), 10**18 + seq))
            assert until(lambda: rec.status()["recorded"] == 30, 5)
    finally:
        nodes.close()
    assert len(rec.parts) == 1, rec.parts
    assert _states_in(rec.parts[0]) == list(range(30))


def test_a_part_that_cannot_be_made_stops_the_recorder_in_one_line(
    bus: Bus, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def full_disk(previous: Path) -> tuple[Path, Any]:
        nxt = previous.with_name("f-0002.mcap")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(nxt))

    monkeypatch.setattr(recorder_service, "open_next_part", full_disk)
    out = tmp_path / "f.mcap"
    rec = RecorderService(RecorderConfig(out=str(out), split_duration_s=1.0), bus.options)
    fails = pytest.raises(RunError, match=r"^cannot create .*f-0002.mcap: No space .*1 finished")
    with fails, running(rec):
        for seq in range(15):
            rec.inbox.put(Received("uav/state", state(seq).encode(), 10**18 + seq * 10**8))
        until(lambda: rec.writer is None, 5.0)
    assert _states_in(tmp_path / "f-0001.mcap") == list(range(10))


def _no_room(*_: object) -> None:
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


@pytest.mark.parametrize("out", ["folder/", "flight.mcap"])
def test_a_recorder_that_cannot_write_its_first_record_says_so_and_leaves_no_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, out: str
) -> None:
    """A full disk at the start: before, an ENOSPC traceback and an empty file per
    start (liveris up starts it again and again); now one line and no file, and the
    flight already there is untouched."""
    earlier = tmp_path / ("folder/flight-earlier.mcap" if out.endswith("/") else out)
    earlier.parent.mkdir(exist_ok=True)
    earlier.write_bytes(b"an earlier flight")
    monkeypatch.setattr(FlightWriter, "add_metadata", _no_room)
    rec = RecorderService(RecorderConfig(out=str(tmp_path / out)), BusOptions(namespace="x"))
    with pytest.raises(RunError) as raised:
        rec.open()
    assert re.fullmatch(
        rf"cannot write {re.escape(str(earlier.parent))}/flight-[-\d]+\.mcap: \[Errno 28\] "
        "No space left on device; nothing recorded, the file is removed",
        str(raised.value),
    ), raised.value
    assert sorted(earlier.parent.iterdir()) == [earlier]
    assert earlier.read_bytes() == b"an earlier flight"
    assert rec.parts == [] and rec._session is None  # nothing opened on the bus either


def test_settings_that_cannot_be_written_before_any_message_leave_no_file(
    bus: Bus, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    written = FlightWriter.add_metadata
    calls = []

    def room_for_two(writer: FlightWriter, name: str, values: dict[str, str]) -> None:
        calls.append(name)
        if len(calls) > 2:  # the recorder's own two fit, a service's settings do not
            _no_room()
        written(writer, name, values)

    monkeypatch.setattr(FlightWriter, "add_metadata", room_for_two)
    out = tmp_path / "f.mcap"
    early = Service("early", bus.options)
    early.show_settings(_Settings())
    rec = RecorderService(RecorderConfig(out=str(out)), bus.options)
    fails = pytest.raises(RunError, match=r"f\.mcap: .*No space .*; nothing recorded, the file is")
    with fails, early, running(rec):
        assert until(lambda: rec.writer is None, 5.0)
    assert not out.exists()


def test_a_part_whose_first_records_cannot_be_written_is_removed(
    bus: Bus, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    written = FlightWriter.add_metadata

    def full_at_the_second_part(writer: FlightWriter, name: str, values: dict[str, str]) -> None:
        if writer._out.name.endswith("-0002.mcap"):  # type: ignore[attr-defined]
            _no_room()
        written(writer, name, values)

    monkeypatch.setattr(FlightWriter, "add_metadata", full_at_the_second_part)
    out = tmp_path / "f.mcap"
    rec = RecorderService(RecorderConfig(out=str(out), split_duration_s=1.0), bus.options)
    fails = pytest.raises(
        RunError,
        match=r"^cannot write .*f-0002\.mcap: \[Errno 28\] No space left on device; "
        r"1 finished part\(s\) before it, the file is removed$",
    )
    with fails, running(rec):
        for seq in range(15):
            rec.inbox.put(Received("uav/state", state(seq).encode(), 10**18 + seq * 10**8))
        until(lambda: rec.writer is None, 5.0)
    assert sorted(tmp_path.iterdir()) == [tmp_path / "f-0001.mcap"]
    assert _states_in(tmp_path / "f-0001.mcap") == list(range(10))


# --- a real disk with no room for the first chunk (tmpfs, as root) ----------------------
def _blob(seq: int, size: int = 9000) -> Received:
    """An incompressible message of ``size`` bytes: a chunk of its own at chunk_size 1024."""
    return Received("lab/blob", os.urandom(size), 10**18 + seq * 10**8)


@pytest.mark.parametrize(("free", "kept"), [(4096, 0), (8192, 0), (16384, 1)])
def test_a_file_with_no_message_on_disk_is_removed_one_with_any_is_kept(
    bus: Bus, tmp_path: Path, free: int, kept: int
) -> None:
    """Room for the header and the settings, not for the first chunk: the file held 0
    messages on disk, and was kept, because the recorder counted the messages it had
    taken (the first chunk's), not those on disk. With room for one chunk of 9 KB the
    file holds that message, and stays."""
    with small_tmpfs(tmp_path / "disk", "256k") as disk:
        filler = fill(disk)
        os.truncate(filler, filler.stat().st_size - free)
        cfg = RecorderConfig(out=f"{disk}/", chunk_size=1024, flush_s=10)
        rec = RecorderService(cfg, bus.options)
        for seq in range(5):  # each message a chunk of its own, written as it is taken
            rec.inbox.put(_blob(seq))
        with pytest.raises(RunError) as raised, running(rec):
            assert until(lambda: rec.writer is None, 10.0)
        said = str(raised.value)
        files = sorted(disk.glob("flight-*.mcap"))
        head = rf"cannot write {re.escape(str(disk))}/flight-[-\d]+\.mcap: \[Errno 28\] No space"
        if kept:
            assert re.fullmatch(rf"{head} left on device; 1 messages recorded up to there", said)
            assert len(files) == 1
            recover(files[0], tmp_path / "fixed.mcap")
            assert len(list(read_messages(tmp_path / "fixed.mcap"))) == 1
        else:
            assert re.fullmatch(
                rf"{head} left on device; nothing recorded, the file is removed \(its \d+ "
                r"messages received never reached the disk\)",
                said,
            ), said
            assert files == []
        assert sorted(disk.iterdir()) == sorted([filler, *files])


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_a_split_part_with_no_message_on_disk_is_removed(
    bus: Bus, tmp_path: Path, compression: Any
) -> None:
    """The next part made, its header and settings written, then the disk full: the
    part held no message and was kept (a 45 KB file no reader finds a message in).
    Uncompressed, its first chunk cut after the first message still holds that one:
    the part stays, and says so."""
    with small_tmpfs(tmp_path / "disk", "256k") as disk:
        out = disk / "f.mcap"
        cfg = RecorderConfig(
            out=str(out), split_duration_s=1.0, chunk_size=1024, compression=compression
        )
        rec = RecorderService(cfg, bus.options)
        with pytest.raises(RunError) as raised, running(rec):
            for seq in range(11):  # 0.1 s apart: the 11th begins part 2, in its chunk
                rec.inbox.put(Received("uav/state", state(seq).encode(), 10**18 + seq * 10**8))
            assert until(lambda: len(rec.parts) == 2, 5.0)
            filler = fill(disk)  # after part 2's header and settings, before its chunk
            for seq in range(11, 16):
                rec.inbox.put(_blob(seq))
            assert until(lambda: rec.writer is None, 10.0)
        head = rf"cannot write {re.escape(str(disk))}/f-0002\.mcap: \[Errno 28\] No space left on "
        if compression == "zstd":
            assert re.fullmatch(
                rf"{head}device; 1 finished part\(s\) before it, the file is removed \(its \d+ "
                r"messages received never reached the disk\)",
                str(raised.value),
            ), raised.value
            assert sorted(disk.iterdir()) == [disk / "f-0001.mcap", filler]
        else:
            assert re.fullmatch(
                rf"{head}device; 1 messages recorded up to there", str(raised.value)
            )
            recover(disk / "f-0002.mcap", tmp_path / "fixed.mcap")
            assert [
                json.loads(m.payload)["seq"] for m in read_messages(tmp_path / "fixed.mcap")
            ] == [10]
        assert _states_in(disk / "f-0001.mcap") == list(range(10))
