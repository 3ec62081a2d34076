"""ris_driver: the pure decisions, then the service against the fake board on a pty."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import pytest
import serial

from liveris.lab.fakes.ris_board import FakeRisBoard
from schemas import RisApplied, RisConfig
from services.ris_driver.core import DriverConfig, DriverCore
from services.ris_driver.service import RisDriverService
from tests.support import Bus, running, until
from tests.support.recordings import config

MS = 1_000_000


def cfg(seq: int, bits: str | None = None, t_target_ns: int | None = None) -> RisConfig:
    return config(seq, bits, t_target_ns=t_target_ns)


def test_core_sends_newest_never_pipelines_and_caps_the_rate() -> None:
    core = DriverCore(DriverConfig(max_rate_hz=50.0), "F" * 30, now_ns=0)
    core.offer(cfg(1), 1 * MS)
    core.offer(cfg(2), 2 * MS)  # replaces 1 before it was sent
    cmd = core.next_command(3 * MS)
    assert cmd is not None and cmd.config is not None and cmd.config.seq == 2
    core.offer(cfg(3), 4 * MS)
    assert core.next_command(5 * MS) is None  # 2 not yet answered: never pipeline
    applied = core.on_ok(3 * MS, 6 * MS)
    assert applied.seq == 2 and applied.rtt_ns == 3 * MS and applied.source == "config"
    assert core.next_command(10 * MS) is None  # 50 Hz: not before 3 + 20 ms
    assert core.next_command(23 * MS).config.seq == 3  # type: ignore[union-attr]
    assert core.stats["superseded"] == 1


def test_core_rate_never_exceeds_the_cap_over_a_second() -> None:
    core = DriverCore(DriverConfig(max_rate_hz=50.0), "0" * 30, now_ns=0)
    sent = []
    for t_ms in range(1000):  # a config every millisecond, answered at once
        core.offer(cfg(t_ms), t_ms * MS)
        cmd = core.next_command(t_ms * MS)
        if cmd is not None:
            sent.append(t_ms)
            core.on_ok(t_ms * MS, t_ms * MS)
    assert len(sent) <= 50 + 2  # 50 Hz, plus the two-token burst at the start
    assert len(sent) >= 49
    assert min(b - a for a, b in itertools.pairwise(sent)) >= 19


def test_core_default_cap_never_exceeds_100_per_second() -> None:
    core = DriverCore(DriverConfig(), "0" * 30, now_ns=0)
    sent = 0
    for t_ms in range(1000):  # a config every millisecond, answered at once
        core.offer(cfg(t_ms), t_ms * MS)
        if core.next_command(t_ms * MS) is not None:
            sent += 1
            core.on_ok(t_ms * MS, t_ms * MS)
    assert 99 <= sent <= 100 + 2  # 100 Hz from one token, at most two more in a burst


def sends_at_offer(core: DriverCore, arrivals_ms: list[float]) -> list[float]:
    """How long each config of a stream waited for the line or a token, ms; each is
    answered 3.3 ms after it goes out (the wire time of command and reply)."""
    waits, t_free_ns = [], 0
    for k, t_ms in enumerate(arrivals_ms):
        t = round(t_ms * MS)
        if core.in_flight is not None and t_free_ns <= t:
            core.on_ok(t_free_ns - 3_300_000, t_free_ns)  # the reply came first
        core.offer(cfg(k), t)
        if core.in_flight is not None:  # it came while the line was busy
            core.on_ok(t_free_ns - 3_300_000, t_free_ns)
        t_send = max(t, t_free_ns)
        while core.next_command(t_send) is None:
            t_send = core.next_deadline_ns(t_send)
        t_free_ns = t_send + 3_300_000
        waits.append((t_send - t) / MS)
    return waits


def test_an_early_sample_waited_for_a_token_at_an_equal_cap_and_no_longer() -> None:
    # 50 Hz, the third sample 3 ms early. Old cap 50 Hz, burst 2, one token at start:
    # 1 -> 0 at 0 ms; 0 + 20 ms x 0.05/ms = 1 -> 0 at 20 ms; at 37 ms 0.85: it waits
    # until 40 ms, 3 ms. New default 100 Hz: 1 -> 0, then 2 -> 1 at 20 ms, 2 at 37 ms.
    arrivals = [0.0, 20.0, 37.0, 60.0]
    old = sends_at_offer(DriverCore(DriverConfig(max_rate_hz=50.0), "0" * 30, 0), arrivals)
    assert old == pytest.approx([0, 0, 3, 0], abs=1e-5)  # to the ns the deadline rounds up
    assert sends_at_offer(DriverCore(DriverConfig(), "0" * 30, 0), arrivals) == [0, 0, 0, 0]


def test_a_jittery_50_hz_stream_never_waits_at_the_default_cap() -> None:
    # Arrivals on a 20 ms grid moved by up to +-4.9 ms, the bucket at its floor after
    # the first (as after two configs at once, or once a stream a little faster than
    # the cap by the driver's clock has drained it). At the default 100 Hz consecutive
    # arrivals are at least 10.2 ms apart, and 10 ms refill a whole token after any
    # send: none waits (brute force over 3000 samples). At an equal 50 Hz cap a sample
    # earlier on the grid than the one before finds less than a token and waits.
    import random

    rng = random.Random(7)
    arrivals = [20.0 * k + rng.uniform(-4.9, 4.9) for k in range(1, 3001)]
    t0 = round(arrivals[0] * MS)
    assert max(sends_at_offer(DriverCore(DriverConfig(), "0" * 30, t0), arrivals)) == 0
    old = sends_at_offer(DriverCore(DriverConfig(max_rate_hz=50.0), "0" * 30, t0), arrivals)
    assert sum(w > 1e-5 for w in old) > 300 and max(old) <= 9.8 + 1e-5


def test_core_fallback_after_100_ms_without_config_and_only_once() -> None:
    core = DriverCore(DriverConfig(fallback_after_s=0.1), "F" * 30, now_ns=0)
    core.offer(cfg(1), 0)
    core.next_command(0)
    core.on_ok(0, 1 * MS)
    assert core.next_command(99 * MS) is None
    assert core.next_deadline_ns(50 * MS) == 100 * MS
    cmd = core.next_command(100 * MS)
    assert cmd is not None and cmd.source == "fallback" and cmd.hex == "F" * 30
    core.on_ok(100 * MS, 101 * MS)
    assert core.fallback_applied
    assert core.next_command(500 * MS) is None  # applied once, not repeated
    core.offer(cfg(2), 600 * MS)
    assert not core.fallback_applied


def test_core_timeout_retries_unless_newer_waits() -> None:
    core = DriverCore(DriverConfig(max_retries=1), "0" * 30, now_ns=0)
    core.offer(cfg(1), 0)
    core.next_command(0)
    core.on_timeout()
    retry = core.next_command(20 * MS)
    assert retry is not None and retry.config.seq == 1 and retry.attempt == 1  # type: ignore[union-attr]
    core.on_timeout()
    assert core.pending is None  # out of retries
    core.offer(cfg(2), 40 * MS)
    core.next_command(40 * MS)
    core.offer(cfg(3), 41 * MS)
    core.on_timeout()
    assert core.pending.config.seq == 3  # type: ignore[union-attr]


def timed(seq: int, t_source_ms: float, t_pred_ms: float = 13.0) -> RisConfig:
    """A config whose source sample was taken at t_source_ms (target t_pred_ms later)."""
    return config(
        seq, t_source_ns=round(t_source_ms * MS), t_target_ns=round((t_source_ms + t_pred_ms) * MS)
    )


def test_core_refuses_wrong_element_count_stale_and_future_configs() -> None:
    core = DriverCore(DriverConfig(fallback_after_s=0.08, max_lead_s=0.25), "0" * 30, now_ns=0)
    assert core.offer(cfg(1, bits="1" * 64), 0).kind == "rejected"  # type: ignore[union-attr]
    # 80 ms after its source sample a config is still sent; a nanosecond later never
    assert core.offer(timed(2, 100.0), 180 * MS) is None
    refusal = core.offer(timed(3, 100.0), 180 * MS + 1)
    assert refusal is not None and refusal.kind == "stale" and "80 ms old" in refusal.text
    # a target 250 ms ahead is taken, one further ahead is not (10^18 ns: 9 of 20 latched)
    assert core.offer(cfg(4, t_target_ns=1000 * MS + 250 * MS), 1000 * MS) is None
    for t in (1000 * MS + 250 * MS + 1, 10**18):
        refusal = core.offer(cfg(5, t_target_ns=t), 1000 * MS)
        assert refusal is not None and refusal.kind == "future"
    assert core.offer(config(6, t_source_ns=1300 * MS), 1000 * MS).kind == "future"  # type: ignore[union-attr]
    assert (core.stats["rejected"], core.stats["stale"], core.stats["future"]) == (1, 1, 3)


def test_core_checks_the_age_again_when_it_would_send() -> None:
    """A config that waited (for the line, a retry, a frozen process) past the fallback
    deadline is never sent: the fallback goes out instead."""
    core = DriverCore(DriverConfig(fallback_after_s=0.08), "F" * 30, now_ns=0)
    assert core.offer(timed(1, 90.0), 140 * MS) is None
    assert core.next_command(140 * MS).config.seq == 1  # type: ignore[union-attr]
    assert core.offer(timed(2, 100.0), 150 * MS) is None  # waits: 1 is not yet answered
    core.on_ok(140 * MS, 185 * MS)  # a slow answer: 2 is now 85 ms old
    cmd = core.next_command(185 * MS)
    assert cmd is not None and cmd.source == "fallback" and core.stats["stale"] == 1
    # a retry keeps the config's own time
    core.on_ok(185 * MS, 186 * MS)
    assert core.offer(timed(3, 190.0), 200 * MS) is None
    assert core.next_command(230 * MS).config.seq == 3  # type: ignore[union-attr]
    core.on_timeout()
    retry = core.next_command(271 * MS)  # 81 ms after its source: not retried
    assert retry is not None and retry.source == "fallback" and core.stats["stale"] == 2


def test_core_fallback_counts_from_the_newest_source_not_the_arrival() -> None:
    """Under load the last config came late, and the fallback 80 ms after it: 102-138 ms
    after the last state. Counted from the source sample it is due at 80 ms."""
    core = DriverCore(DriverConfig(fallback_after_s=0.08), "F" * 30, now_ns=0)
    assert core.offer(timed(1, 1000.0), 1030 * MS) is None  # arrives 30 ms after its sample
    core.next_command(1030 * MS)
    core.on_ok(1030 * MS, 1031 * MS)
    assert core.next_deadline_ns(1031 * MS) == 1080 * MS
    assert core.next_command(1079 * MS) is None
    assert core.next_command(1080 * MS).source == "fallback"  # type: ignore[union-attr]


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        ({"max_rate_hz": 0}, "max_rate_hz"),
        ({"fallback": "XYZ"}, "fallback"),
        ({"n_elements": 0}, "n_elements"),
    ],
)
def test_driver_config_is_validated(kw: dict, needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        DriverConfig(**kw)


def test_fake_board_quirks() -> None:
    with (
        FakeRisBoard(model_wire_time=False) as board,
        serial.Serial(board.device, 115200, timeout=0.3) as port,
    ):
        port.write(b"!0x" + b"F" * 30 + b"\r\n")  # CR clears the buffer: silently lost
        assert port.read_until(b"\n") == b""
        port.write(b"!0x" + b"F" * 29 + b"\n")  # bad length: silence, pattern unchanged
        assert port.read_until(b"\n") == b""
        port.write(b"!0x" + b"a" * 30 + b"\n")  # case-folded
        assert port.read_until(b"\n") == b"#OK\n"
        port.write(b"?Pattern\n")
        assert port.read_until(b"\n") == b"#0X" + b"A" * 30 + b"\n"
        # Two commands back to back: the second arrives while the first is processed.
        port.write(b"!0x" + b"1" * 30 + b"\n" + b"!0x" + b"2" * 30 + b"\n")
        assert port.read_until(b"\n") == b"#OK\n"
        assert port.read_until(b"\n") == b""
        assert board.pattern == "1" * 30 and board.log.dropped_busy == 1


def test_driver_applies_configs_and_publishes_applied(bus: Bus) -> None:
    applied = bus.collect("ris/applied")
    with FakeRisBoard() as board:
        conf = DriverConfig(device=board.device, fallback="off", fallback_after_s=5.0)
        with running(RisDriverService(conf, bus.options)) as svc:
            assert until(lambda: svc.core.board_hex == "0" * 30)  # learned by ?Pattern
            sent: list[RisConfig] = []
            for seq in range(1, 200):
                c = cfg(seq)
                bus.put("ris/config", c.encode())
                sent.append(c)
                if until(lambda: len(applied) >= 5, 0.02):
                    break
            assert until(lambda: len(applied) >= 5)
            records = [RisApplied.decode(p) for _, p in applied]
            by_seq = {c.seq: c.hex for c in sent}
            for r in records:
                assert r.source == "config" and r.hex == by_seq[r.seq]
                # 34 bytes out and 4 back at 115200 Bd: at least 3.3 ms of wire time
                assert r.rtt_ns >= 3.2 * MS
            latched = [h for _, h in board.log.latched]
            assert latched[: len(records)] == [r.hex for r in records]
            assert board.log.dropped_busy == 0  # the driver never pipelined
            status = svc.status()
            assert status["acked"] >= 5 and status["connected"]
            # the board's round trip as the status shows it: at least the wire time
            assert status["board_rtt_last_ms"] >= 3.2 and status["board_rtt_p50_ms"] >= 3.2
            assert status["board_rtt_max_ms"] >= status["board_rtt_p50_ms"]
            assert status["fallback_active"] is False


def test_driver_rejects_malformed_and_applies_fallback(bus: Bus) -> None:
    applied = bus.collect("ris/applied")
    with FakeRisBoard(model_wire_time=False) as board:
        conf = DriverConfig(device=board.device, fallback_after_s=0.1)
        with running(RisDriverService(conf, bus.options)) as svc:
            bus.put("ris/config", b'{"seq": 1, "bits": "01"}')
            bus.put("ris/config", b"\xff\xfe")
            bus.put("ris/config", json.dumps({**json.loads(cfg(2).encode()), "h_eff_db": None}))
            assert until(lambda: svc.status()["malformed"] >= 3)
            assert until(lambda: any(RisApplied.decode(p).source == "fallback" for _, p in applied))
            fb = [
                RisApplied.decode(p)
                for _, p in applied
                if RisApplied.decode(p).source == "fallback"
            ]
            assert fb[0].hex == conf.fallback_hex()  # the scenario (ii) static pattern
            assert board.pattern == conf.fallback_hex()
            assert svc.status()["fallback_active"]


def test_core_measures_the_delay_from_sample_to_latch() -> None:
    core = DriverCore(DriverConfig(), "0" * 30, now_ns=0)
    c = cfg(1)
    c = RisConfig(**{**c.to_dict(), "t_source_ns": 100 * MS})
    core.offer(c, 105 * MS)
    core.next_command(105 * MS)
    # #OK read 20 ms after the write (a 16 ms latency timer held it): the board latched
    # when the 34-byte command ("!0x", 30 digits, "\n") had arrived, 34 * 10 / 115200 s
    # = 2.951389 ms after the write at 105 ms, whenever its reply came.
    a = core.on_ok(105 * MS, 125 * MS)
    assert a.delay_ns == 5 * MS + 2_951_389
    assert a.t_source_ns == 100 * MS
    assert core.delay_stats_ms()["delay_p50_ms"] == pytest.approx(7.951389, abs=1e-6)


def test_core_keeps_the_boards_round_trips() -> None:
    core = DriverCore(DriverConfig(), "0" * 30, now_ns=0)
    assert core.rtt_stats_ms()["board_rtt_last_ms"] is None
    for sent_ms, rtt_ms in ((100, 20), (200, 10), (300, 30)):
        core.offer(cfg(sent_ms), sent_ms * MS)
        assert core.next_command(sent_ms * MS) is not None
        core.on_ok(sent_ms * MS, (sent_ms + rtt_ms) * MS)
    assert core.rtt_stats_ms() == {
        "board_rtt_last_ms": 30.0,
        "board_rtt_p50_ms": 20.0,  # the middle of 10, 20, 30
        "board_rtt_max_ms": 30.0,
    }


def test_a_13_byte_command_at_115200_baud_adds_its_wire_time() -> None:
    # 36 elements: "!0x" + 9 digits + "\n" = 13 bytes, 13 * 10 / 115200 s = 1.128472 ms.
    core = DriverCore(DriverConfig(n_elements=36, fallback="off"), "0" * 9, now_ns=0)
    c = RisConfig(**{**config(1, "1" * 36).to_dict(), "t_source_ns": 100 * MS})
    assert core.offer(c, 103 * MS) is None
    cmd = core.next_command(103 * MS)
    assert cmd is not None and len(cmd.wire) == 13
    assert core.on_ok(104 * MS, 110 * MS).delay_ns == 4 * MS + 1_128_472
    # at 9600 Bd the same command takes 13.541667 ms on the wire
    slow = DriverCore(DriverConfig(n_elements=36, fallback="off", baud=9600), "0" * 9, now_ns=0)
    slow.offer(c, 103 * MS)
    slow.next_command(103 * MS)
    assert slow.on_ok(104 * MS, 130 * MS).delay_ns == 4 * MS + 13_541_667


def test_driver_refuses_configs_from_the_future_and_the_past(bus: Bus) -> None:
    """A target 10^18 ns ahead was accepted (9 of 20 latched), so was one a second old."""
    import time

    with FakeRisBoard(model_wire_time=False) as board:
        conf = DriverConfig(device=board.device, fallback="off", fallback_after_s=5.0)
        with running(RisDriverService(conf, bus.options)) as svc:
            assert until(lambda: svc.core.board_hex is not None)
            now = time.time_ns()
            for seq in range(20):
                bus.put("ris/config", cfg(seq, "1" * 120, t_target_ns=now + 10**18).encode())
                old = config(100 + seq, "01" * 60, t_source_ns=now - 6 * 10**9)
                bus.put("ris/config", old.encode())
            assert until(lambda: svc.status()["refused"] == 40)
            st = svc.status()
            assert (st["future"], st["stale"], st["malformed"]) == (20, 20, 0)
            assert not board.log.latched  # nothing reached the board


def test_a_board_not_there_yet_is_looked_for_with_back_off(
    bus: Bus, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Looked for after 0.5, 1, 2, 4, then every 8 s, one log line each (it was every
    0.5 s, its lines thinned out after ten). The waits are the test's own."""
    link = tmp_path / "ttyRIS"  # a udev name, there once the cable is in
    svc = RisDriverService(DriverConfig(device=str(link)), bus.options)
    waits: list[float] = []
    boards: list[FakeRisBoard] = []

    def pause(seconds: float) -> None:
        waits.append(seconds)
        if len(waits) == 7:  # plugged in during the seventh wait
            boards.append(FakeRisBoard().__enter__())
            link.symlink_to(boards[0].device)

    svc.pause = pause  # type: ignore[method-assign]
    caplog.set_level("WARNING", logger="liveris")
    try:
        with running(svc):
            assert until(lambda: svc.port is not None, 10.0)
            assert svc.backoff.attempt == 0  # the port works: from 0.5 s again next time
    finally:
        for b in boards:
            b.close()
    assert waits == [0.5, 1.0, 2.0, 4.0, 8.0, 8.0, 8.0]
    lines = [r.getMessage() for r in caplog.records if "cannot open" in r.getMessage()]
    assert len(lines) == 7, lines
    assert lines[0].startswith(f"ris-driver: cannot open {link}: ")
    assert lines[0].endswith("(attempt 1; again in 0.5 s)")
