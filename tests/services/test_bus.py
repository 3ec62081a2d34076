"""The services' inboxes: order, loss accounting, and stopping on a signal; what a
service's liveliness token promises."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from typing import Any

import pytest

from liveris.kernel.inbox import Fifo, Latest
from liveris.kernel.service import Received, Service, wait_alive
from schemas import UavState, keys
from tests.support import ROOT, Bus, running, until


def test_fifo_keeps_every_item_in_order_across_threads() -> None:
    fifo: Fifo[int] = Fifo()
    threading.Thread(target=lambda: [fifo.put(k) for k in range(10_000)]).start()
    got = [item for _ in range(10_000) if (item := fifo.get(5.0)) is not None]
    assert got == list(range(10_000))
    assert fifo.get(0.0) is None and fifo.overwritten == 0


def test_latest_keeps_the_newest_and_counts_the_rest() -> None:
    slot: Latest[int] = Latest()
    for k in range(5):
        slot.put(k)
    assert slot.get(0.0) == 4 and slot.overwritten == 4
    assert slot.get(0.01) is None


# A service loop: wait on the inbox with a deadline until a signal sets the stop flag.
# The handler outlasts the wait's timeout, as logging does on a loaded machine; with
# queue.SimpleQueue (CPython 3.11) the interrupted get then blocks forever.
LOOP = """
import signal, sys, threading, time
sys.path.insert(0, {root!r})
from liveris.kernel.inbox import Fifo
inbox, stop = Fifo(), threading.Event()
def handler(*_):
    time.sleep(0.05)
    stop.set()
signal.signal(signal.SIGALRM, handler)
signal.setitimer(signal.ITIMER_REAL, 0.2)
while not stop.is_set():
    inbox.get(0.01)
print("stopped")
"""


def stops(script: str) -> None:
    """Run a script that must print "stopped" (a hang fails on the timeout)."""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=20)
    assert out.stdout.strip() == "stopped", out.stderr


def test_a_signal_during_a_timed_fifo_wait_stops_the_loop() -> None:
    stops(LOOP.format(root=str(ROOT)))


# SIGTERM delivered to a thread other than the main one (the kernel may pick any, e.g.
# one of zenoh's): its Python handler runs only when the main thread runs bytecode.
STOP_WAIT = """
import signal, sys, threading
sys.path.insert(0, {root!r})
from liveris.kernel.inbox import wait_until_set
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())

def kill_self_once_main_sleeps():
    # the main thread's state in /proc: S once it blocks in its wait
    stat = f"/proc/self/task/{{threading.main_thread().native_id}}/stat"
    while open(stat).read().rsplit(")", 1)[1].split()[0] != "S":
        pass
    signal.pthread_kill(threading.get_ident(), signal.SIGTERM)

threading.Thread(target=kill_self_once_main_sleeps).start()
{wait}
print("stopped")
"""


def test_sigterm_taken_by_another_thread_still_stops_the_main_thread() -> None:
    stops(STOP_WAIT.format(root=str(ROOT), wait="wait_until_set(stop)"))


class GatedService(Service):
    """Subscribes to one key, then holds open() until the test lets it go on."""

    def __init__(self, bus: Bus) -> None:
        super().__init__("gated", bus.options)
        self.subscribed, self.go = threading.Event(), threading.Event()
        self.got: Fifo[Received] = Fifo()

    def declare(self) -> None:
        self.subscribe("probe", self.got)
        self.subscribed.set()
        assert self.go.wait(5.0)


def alive(bus: Bus) -> list[str]:
    replies = bus.session.liveliness().get(bus.key(f"{keys.ALIVE_PREFIX}/**"), timeout=0.5)
    return [str(r.ok.key_expr) for r in replies if r.ok is not None]


def test_the_token_appears_only_once_the_subscriptions_are_in_place(bus: Bus) -> None:
    svc = GatedService(bus)
    opener = threading.Thread(target=svc.open)
    opener.start()
    try:
        assert svc.subscribed.wait(5.0)
        assert alive(bus) == []  # subscribed, but open() has not finished
        svc.go.set()
        opener.join(5.0)
        assert until(lambda: alive(bus) == [svc.alive_key()])
        # One sample right after the token: it must arrive, with no retry.
        bus.put("probe", b"1")
        item = svc.got.get(5.0)
        assert item is not None and item.payload == b"1"
    finally:
        svc.go.set()
        opener.join(5.0)
        svc.close()


class FailingService(Service):
    def declare(self) -> None:
        self.opened = self.session
        self.publisher("probe")
        raise OSError("no such device: /dev/ttyRIS")


def test_a_failed_declaration_closes_the_session(bus: Bus) -> None:
    svc = FailingService("failing", bus.options)
    with pytest.raises(OSError, match="no such device"):
        svc.open()
    # Closed, not leaked: its threads would keep the process from exiting.
    assert svc.opened.is_closed() and svc.stop.is_set()
    assert alive(bus) == []


def test_a_round_trip_after_close_returns_nobody_and_before_open_fails(bus: Bus) -> None:
    svc = Service("closing", bus.options)
    with pytest.raises(RuntimeError, match="not open"):
        svc.round_trip(0.1)
    svc.open()
    svc.close()  # as a test's close lands while the replay's run does its last flush
    assert svc.round_trip(0.1) == []


def test_a_round_trip_takes_only_status_answers_and_counts_the_rest(bus: Bus) -> None:
    """One reply of "not json" under liveris/status/** (any node may declare one) was a
    traceback in round_trip: mav-ingest and replay, which make one as they start,
    exited 1, and `liveris up` restarted mav-ingest until it gave up."""
    bad = {
        "not-json": b"not json",
        "a-list": b"[1, 2]",
        "shadow": b'{"service": "predictor"}',  # a name that is not its key's
        "nameless": b"{}",
        # its own name, but no status is a MiB: not parsed
        "too-big": b'{"service": "too-big", "pad": "' + b"x" * (1 << 20) + b'"}',
    }

    def answering(name: str, payload: bytes) -> Any:
        key = bus.key(f"{keys.STATUS_PREFIX}/{name}")
        return bus.session.declare_queryable(key, lambda q: q.reply(key, payload))

    entities = {name: answering(name, payload) for name, payload in bad.items()}
    try:
        with Service("asker", bus.options) as asker, Service("peer", bus.options):
            # the peer's queryable is routed to once its token is seen (declared before it)
            assert not wait_alive(asker.session, bus.options, ["peer"], 5)
            assert asker.round_trip(2.0) == ["peer"]
            assert asker.status()["malformed"] == len(bad)
            # the replies come in any order: the too big one alone, to read its error
            for name in set(bad) - {"too-big"}:
                entities.pop(name).undeclare()
            assert asker.round_trip(2.0) == ["peer"]
            assert asker.status()["malformed"] == len(bad) + 1
            assert asker.status()["last_error"] == (
                f"liveris/status/too-big: status answer larger than {1 << 20} bytes"
            )
    finally:
        for entity in entities.values():
            entity.undeclare()


def test_backlog_skips_what_a_stall_released_and_nothing_else() -> None:
    from liveris.kernel.inbox import Backlog

    ms = 1_000_000
    b = Backlog(max_jump_s=0.05, settle_s=1.0)
    # 50 Hz, 3 ms from each sample to its arrival: all taken
    assert all(b.take(k * 20 * ms, k * 20 * ms + 3 * ms) for k in range(50))
    # frozen from 1 s to 6 s: samples 50..300 made meanwhile arrive from 6 s on, one
    # every 0.1 ms. Sample k's lag is 6000 + 0.1 (k - 50) - 20 k ms, within 50 ms of
    # the last taken (3 ms) for 19.9 k >= 5942: k = 299 and 300 only.
    taken = [b.take(k * 20 * ms, 6000 * ms + (k - 50) * ms // 10) for k in range(50, 301)]
    assert taken[-2:] == [True, True] and taken.count(True) == 2 and b.skipped == 249
    assert b.take(301 * 20 * ms, 301 * 20 * ms + 3 * ms)  # live again
    # a replay: time stamps three days old, the same lag throughout: all taken
    r = Backlog()
    day = 86_400 * 10**9
    assert all(r.take(k * 20 * ms, 3 * day + k * 20 * ms + 2 * ms) for k in range(100))
    # a replay at half speed: the lag grows 20 ms a sample: all taken
    h = Backlog()
    assert all(h.take(k * 20 * ms, 4 * day + k * 40 * ms) for k in range(100))
    # a clock stepped by a second: the first late sample is skipped, the next, at its
    # pace with the same lag, is the new normal
    c = Backlog(max_jump_s=0.05, settle_s=1.0)
    assert c.take(0, 3 * ms)
    late = [c.take(k * 20 * ms, k * 20 * ms + 1003 * ms) for k in range(1, 60)]
    assert late == [False] + [True] * 58
    # a backlog drained slowly: arrivals from 5001 ms, 1 ms apart, while own times
    # advance 20 ms; skipped until the lag is back within 50 ms of 3 ms:
    # 5000 + k - 20 k <= 53 for k >= 260.4
    d = Backlog(max_jump_s=0.05, settle_s=1.0)
    assert d.take(0, 3 * ms)
    bunched = [d.take(k * 20 * ms, 5000 * ms + k * ms) for k in range(1, 300)]
    assert bunched.index(True) == 260 and not any(bunched[:260])  # k = 261
    # a time stamp that stopped (the same own time on every sample) with a lag jump: not
    # at any pace; taken once the lag has stayed up for settle_s of arrivals
    e = Backlog(max_jump_s=0.05, settle_s=1.0)
    assert e.take(0, 3 * ms)
    stuck = [e.take(20 * ms, 1000 * ms + k * 20 * ms) for k in range(60)]
    assert stuck.index(True) == 50 and not any(stuck[:50])


def test_sequence_gaps_count_what_a_publisher_numbered_and_never_came() -> None:
    from liveris.kernel.inbox import SequenceGaps

    g = SequenceGaps()
    for sn in (0, 1, 2, 5, 6, 6, 4, 10):  # 3, 4 lost; 6 again, 4 late: nothing; 7-9 lost
        g.see("k", "a", sn)
    for sn in (0, 2):  # another publisher on the same key: its own numbering
        g.see("k", "b", sn)
    g.see("other", "a", 0)
    assert g.lost == {"k": 2 + 3 + 1}


class _Flooder(Service):
    def declare(self) -> None:
        self.pub = self.publisher("flood")  # DROP, as the latest-wins outputs are

    def run(self) -> None:
        self.stop.wait()


class _Slow(Service):
    """Takes 0.5 ms per sample in zenoh's thread: the link backs up, the queue sheds."""

    def declare(self) -> None:
        self.last = -1
        self.handle_inline("flood", UavState, self.handle, policy="fifo")

    def handle(self, item: Received) -> None:
        t_end = time.perf_counter() + 0.0005  # work, not synchronisation
        while time.perf_counter() < t_end:
            pass
        self.last = item.msg.seq

    def run(self) -> None:
        self.stop.wait()


def test_what_a_drop_publisher_sheds_is_counted_by_its_subscriber(bus: Bus) -> None:
    """The predictor's and optimizer's publishers lost 101-127 samples per 30 s at
    200-500 Hz while every counter read 0: DROP sheds silently. Now received plus lost
    is what was published, to the sample."""
    state = UavState(
        seq=0,
        t_rx_ns=1,
        position_ned_m=(0, 0, 0),
        velocity_ned_m_s=(0, 0, 0),
        attitude_ned_rad=(0, 0, 0),
        accel_body_m_s2=(0, 0, 0),
        gyro_body_rad_s=(0, 0, 0),
    )
    with running(_Slow("slow", bus.options)) as slow, running(_Flooder("flood", bus.options)) as f:
        assert until(lambda: f.pub.matching_status.matching, 5)
        n = 0
        for _ in range(10_000):
            f.publish(f.pub, UavState(**{**state.to_dict(), "seq": n}))
            n += 1
        # The end, slowly, until the last one is through: a lost tail has no gap.
        while not until(lambda n=n: slow.last == n - 1, 0.2):
            f.publish(f.pub, UavState(**{**state.to_dict(), "seq": n}))
            n += 1
        st = slow.status()
    assert f.status()["messages_out"] == n
    assert st["lost_by_key"].get("flood", 0) > 0, "nothing was shed: the test shows nothing"
    assert st["messages_in"] + st["lost"] == n, st


class _Echo(Service):
    """Counts what it gets on "in" and puts it back on "out"."""

    def declare(self) -> None:
        # Every one, both ways: a DROP publisher sheds a sample that waits 1 ms for room in
        # its queue of two batches, each express sample a batch (8 of 10 came when the
        # machine was busy); a latest-wins slot drops inputs that come during a handling.
        self.pub = self.publisher("out", lossless=True)
        self.handle_inline("in", None, self.on_in, policy="fifo")

    def on_in(self, item: Received) -> None:
        self.count_in()
        self.put(self.pub, item.payload)

    def run(self) -> None:
        while not self.stop.wait(0.1):
            pass


def test_the_status_reply_has_the_rates_and_ages_every_consumer_sees(bus: Bus) -> None:
    """rate_in_hz, rate_out_hz, last_in_age_s, last_out_age_s: computed in the service,
    read here through its status queryable as `liveris status` and the view read it."""
    from liveris.kernel.service import status_replies

    t_made = time.monotonic()
    with running(_Echo("echo", bus.options)) as svc:
        [before] = status_replies(bus.session, bus.options, 5.0, "echo").one.values()
        assert before["last_in_age_s"] is None and before["last_out_age_s"] is None
        assert before["rate_in_hz"] == 0.0 and before["rate_out_hz"] == 0.0
        got = bus.collect("out")
        # the service's publisher knows of the new subscriber (a client's publisher puts
        # only where it knows of one): else its first outputs went nowhere under load
        assert until(lambda: svc.pub.matching_status.matching, 5)
        t_open = time.monotonic()
        for _ in range(10):
            bus.put("in", b"x")
        assert until(lambda: len(got) == 10, 5), (len(got), svc.status())
        [st] = status_replies(bus.session, bus.options, 5.0, "echo").one.values()
        t_reply = time.monotonic()
        assert svc.status()["messages_out"] == 10
    # 10 each way within the 5 s window, over at most the service's age and at least
    # the time it had been open by the first put (or the window's 4.75 s)
    for key in ("rate_in_hz", "rate_out_hz"):
        assert 10 / min(5.0, t_reply - t_made) <= st[key] <= 10 / min(4.75, t_open - t_made), st
    for key in ("last_in_age_s", "last_out_age_s"):  # the last came after the first put
        assert 0 <= st[key] <= t_reply - t_open, st
