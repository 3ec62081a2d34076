"""replay: a recording back onto the bus with its original timing, or as fast as possible,
so a recorded flight can be re-run through a new predictor or optimizer.

Closing a zenoh session discards whatever still waits in its transmit queue, and with
BLOCK under a flood that is the tail of the replay (hundreds to thousands of samples
on the benchmark machine). So before it closes, the replay asks every liveris
service's status queryable and waits for the answers: the query travels behind the
samples on the same links and priority, and a service answers only after its zenoh
thread has handled all of them. The same round trip before the first sample settles
the routes (samples put right after the publisher matched were sometimes lost).
Subscribers without a status queryable (zenoh-cli, third-party tools) are not waited
for.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import zenoh

from liveris.kernel.config import MAX_SECONDS, is_file, require_positive
from liveris.kernel.declare import ServiceSpec, setting
from liveris.kernel.logs import log
from liveris.kernel.mcap_io import RecordingError, read_recording
from liveris.kernel.mcap_lenient import LOST_CHANNEL_PREFIX
from liveris.kernel.options import BusOptions
from liveris.kernel.progress import Progress
from liveris.kernel.service import Service
from schemas.base import ENCODING_JSON

NAME = "replay"
# Samples and the flush query must share one priority lane to stay in order.
PRIORITY = zenoh.Priority.DATA


MAX_PACING_WARNINGS = 3  # then one count at the end
BACKWARD_STEP_NS = 1_000_000_000  # log times further back than this: a clock step


class Pacing:
    """When each sample is due, each topic on its own clock. Log times may be each
    source's own (the VNA's, the motion capture's), offset from one another: paced on
    one clock for all, a topic 2 s ahead made every sample of the others look like a
    step back, and a 60 s file took 21 minutes. A topic is paced from the time its
    first sample was due (the previous sample's due time); a sample a few ms out of
    order is due at once; a step back over BACKWARD_STEP_NS, or a gap over max_gap_ns,
    goes on at pace from there, and says so (``said``)."""

    def __init__(self, speed: float, max_gap_ns: int) -> None:
        self.speed = speed
        self.max_gap_ns = max_gap_ns
        self._topics: dict[str, list] = {}  # topic -> [base wall s, base log ns, newest ns]
        self._last_due: float | None = None
        self.said: str | None = None  # what the last call skipped, if it did
        self.warned = 0

    def due(self, topic: str, log_time_ns: int, now_s: float) -> float:
        """The monotonic time (s) at which the sample is due."""
        self.said = None
        due = self._due(topic, log_time_ns, now_s)
        self._last_due = due
        return due

    def _due(self, topic: str, log_time_ns: int, now_s: float) -> float:
        clock = self._topics.get(topic)
        if clock is None:
            # from the schedule, not the wall time it is reached at: a stall just then
            # held the topic 0.4 s late for good, and the others went out in bursts
            base_s = now_s if self._last_due is None else self._last_due
            self._topics[topic] = [base_s, log_time_ns, log_time_ns]
            return base_s
        base_s, base_ns, newest = clock
        t = log_time_ns
        if t < newest - BACKWARD_STEP_NS or t - newest > self.max_gap_ns:
            if t < newest:
                self.said = f"{topic}: the clock stepped back {(newest - t) / 1e9:.1f} s"
            else:
                self.said = f"{topic}: a gap of {(t - newest) / 1e9:.0f} s (at most max-gap waited)"
            self.warned += 1
            # On from the schedule (where the other topics are), or from this topic's
            # newest due time (and max_gap after it, for a gap) when that is later: a
            # dropout in one topic alone re-paced it 5 s ahead of the others, in bursts.
            gap_ns = self.max_gap_ns if t > newest else 0
            own_s = base_s + (newest - base_ns + gap_ns) / 1e9 / self.speed
            clock[0] = max(own_s, self._last_due if self._last_due is not None else own_s)
            clock[1] = t
            clock[2] = t
            return clock[0]
        clock[2] = max(newest, t)
        return base_s + (t - base_ns) / 1e9 / self.speed


@dataclass(frozen=True, slots=True)
class ReplaySettings:
    file: str = setting(positional=True, help="MCAP recording")
    speed: float | Literal["max"] = setting(1.0, help="1.0 = real time, or max")
    topics: tuple[str, ...] | None = setting(None, help="only these topics, e.g. uav/state")
    wait_subscribers_s: float = setting(
        2.0,
        flag="--wait-subscribers",
        metavar="S",
        help="wait up to S seconds for a subscriber of each topic",
    )
    max_gap_s: float = setting(
        10.0,
        flag="--max-gap",
        metavar="S",
        help="a longer silence in the recording (a clock that stepped) is skipped",
    )
    flush_timeout_s: float = setting(
        60.0,
        flag="--flush-timeout",
        metavar="S",
        help="at the end, wait up to S seconds for the services to take every sample",
    )

    def __post_init__(self) -> None:
        if not is_file(self.file):  # read when the service is built; said before
            raise ValueError(f"file: no such file: {self.file}")
        if self.speed != "max" and not 1e-3 <= self.speed <= 1e6:
            raise ValueError(f"speed: from 0.001 to 1e6, or max, got {self.speed}")
        require_positive(
            self,
            "wait_subscribers_s",
            "max_gap_s",
            "flush_timeout_s",
            allow_zero=True,
            at_most=MAX_SECONDS,
        )


class ReplayService(Service):
    def __init__(self, settings: ReplaySettings, bus: BusOptions) -> None:
        path, topics = settings.file, list(settings.topics) if settings.topics else None
        super().__init__(NAME, bus)
        self.path, self.topics = path, topics
        self.speed = None if settings.speed == "max" else settings.speed
        self.max_gap_s = settings.max_gap_s  # a longer silence in the recording is skipped
        # Read and checked here, before any session opens: a bad file is one line.
        # In file order, as the recorder took them: sorted by log time, a clock that
        # stepped back interleaved two stretches of the flight.
        messages, salvage = read_recording(path, topics, sort=False)
        # A lost channel's messages have no key to go back to.
        self.messages = [m for m in messages if not m.topic.startswith(LOST_CHANNEL_PREFIX)]
        if not self.messages:
            what = f" on {', '.join(topics)}" if topics else ""
            raise RecordingError(f"{path}: no messages{what} to replay ({salvage.describe()})")
        if not salvage.intact:
            log.warning("%s: read past damage in %s: %s", NAME, path, salvage.describe())
        self.wait_subscribers_s = settings.wait_subscribers_s
        self.flush_timeout_s = settings.flush_timeout_s
        self.flushed_by: list[str] = []  # services that confirmed the end
        self.published = 0
        self._pubs: dict[str, zenoh.Publisher] = {}

    def _publisher(self, topic: str) -> zenoh.Publisher:
        pub = self._pubs.get(topic)
        if pub is None:
            # BLOCK, not DROP: a replay exists to deliver every recorded sample.
            pub = self.session.declare_publisher(
                self.bus.key(topic),
                encoding=zenoh.Encoding(ENCODING_JSON),
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=PRIORITY,
                express=self.speed is not None,
            )
            self._entities.append(pub)
            self._pubs[topic] = self.numbered(pub)  # the services count what never came
            deadline = time.monotonic() + self.wait_subscribers_s
            while not pub.matching_status and time.monotonic() < deadline:
                if self.stop.wait(0.01):
                    break
        return pub

    def run(self) -> None:
        messages = self.messages
        progress = Progress(len(messages), f"replay {self.path}")
        for m in messages:
            self._publisher(m.topic)  # declare all first: subscribers match before t0
        self.round_trip(min(self.wait_subscribers_s, 5.0), PRIORITY)
        pace = Pacing(self.speed or 1.0, round(self.max_gap_s * 1e9))
        for i, m in enumerate(messages):
            if self.stop.is_set():
                break
            if self.speed is not None:
                due = pace.due(m.topic, m.log_time_ns, time.monotonic())
                if pace.said is not None and pace.warned <= MAX_PACING_WARNINGS:
                    log.warning("%s: before sample %d: %s", self.name, i, pace.said)
                delay = due - time.monotonic()
                if delay > 0 and self.stop.wait(delay):
                    break
            self.put(self._pubs[m.topic], m.payload)
            self.published += 1
            progress.update(i + 1)
        if pace.warned > MAX_PACING_WARNINGS:
            log.warning("%s: %d clock steps and gaps in all, skipped", self.name, pace.warned)
        progress.update(self.published, force=True)
        t0 = time.monotonic()
        self.flushed_by = self.round_trip(self.flush_timeout_s, PRIORITY)
        log.info(
            "%s: %d samples; taken by %s within %.2f s of the last",
            self.name,
            self.published,
            ", ".join(self.flushed_by) or "no liveris service",
            time.monotonic() - t0,
        )


# Through a router, as a client unless told otherwise: as a peer it would link to each
# service directly once it heard of them, and the samples it put while the routes moved
# to those links were lost (the first 0.1 s of a replay started right after the file
# was read, once in three short runs of bench/replay.py).
SPEC = ServiceSpec(
    verb=NAME,
    summary="an MCAP recording back onto the bus",
    settings=ReplaySettings,
    table=NAME,
    publishes=(),  # whatever the recording holds
    subscribes=(),
    make=ReplayService,
    client_with_router=True,
)
