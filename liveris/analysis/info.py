"""What a recording holds, like ``mcap info`` and ``ros2 bag info``: its span, per topic
the count, schema, encoding, median rate and gaps, the chunks' compression, the
metadata records, and what the lenient reader had to skip on a damaged file. The
services' settings records (a few hundred lines in a flight) are counted in one line
unless asked for; a conflict (two nodes that answered for one service at once, whose
settings records nothing tells apart) is always said.

A gap is a silence in a periodic stream (analysis/gaps.py). Events have none: a mode
put by hand, a flight phase begun, a warning logged come when they come. Our keys say
which they are (schemas/keys.py, ``is_event``; the view's, services/view/core.py); any
other topic is events when its timing says so: more than a quarter of its periods under
half or over twice the median period. A stream's periods sit at the median (jitter),
over twice it only where samples were lost; of periods between times at random
(exponential) 54 % are outside, and of bursts of 2 or 3 one in 2 or 3 (bursts of 4 or
more read as a stream with a gap after each: the rule's blind spot).

One pass through the lenient reader (liveris/kernel/mcap_lenient.py); only the log
times are kept, 8 bytes a message, never the payloads. No zenoh here."""

from __future__ import annotations

import datetime
from array import array
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.records import Channel, Metadata, Schema

from liveris.analysis.gaps import silences
from liveris.analysis.provenance import Conflict, Provenance
from liveris.kernel.mcap_io import CONFLICT_RECORD, SETTINGS_RECORD
from liveris.kernel.mcap_lenient import Entry, LenientReader, Salvage
from schemas import keys
from services.view import core as view

MOST_GAPS = 5  # per topic, the largest; the rest are counted
# Another topic is events when more than EVENT_SHARE of its periods are off the median
# period by more than a factor EVENT_SPREAD
EVENT_SHARE = 0.25
EVENT_SPREAD = 2.0
# What liveris view draws, in a recording eval --foxglove wrote: streams, as the keys it
# draws them from, but for its log
VIEW_EVENTS = frozenset({view.TOPIC_LOG})
VIEW_STREAMS = frozenset(view.DRAWN) - VIEW_EVENTS


@dataclass(frozen=True, slots=True)
class Gap:
    start_ns: int  # log time of the last message before the silence
    length_ns: int


@dataclass(frozen=True, slots=True)
class TopicInfo:
    topic: str
    messages: int
    schema: str  # "" without one
    encoding: str
    first_ns: int
    last_ns: int
    median_rate_hz: float | None  # None under two messages, or all at one time
    gaps: tuple[Gap, ...]  # the largest first, at most MOST_GAPS; none on events
    gap_count: int
    periodic: bool = True  # a stream, or events (is_periodic)


@dataclass(frozen=True, slots=True)
class RecordingInfo:
    path: str
    size_bytes: int
    messages: int
    start_ns: int | None
    end_ns: int | None
    topics: tuple[TopicInfo, ...]
    chunks: dict[str, int]  # compression -> chunks read
    metadata: tuple[tuple[str, dict[str, str]], ...]
    salvage: Salvage = field(repr=False)

    @property
    def settings(self) -> tuple[tuple[str, dict[str, str]], ...]:
        """The services' settings records (liveris.settings.<service>)."""
        return tuple(m for m in self.metadata if m[0].startswith(SETTINGS_RECORD))

    @property
    def conflicts(self) -> list[Conflict]:
        """The services that more than one node answered for at once."""
        return Provenance.of(self.metadata).conflicts()

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9

    def to_dict(self) -> dict[str, Any]:
        s = self.salvage
        t0 = self.start_ns or 0
        return {
            "path": self.path,
            "size_bytes": self.size_bytes,
            "messages": self.messages,
            "start_ns": self.start_ns,
            "end_ns": self.end_ns,
            "duration_s": self.duration_s,
            "compression": self.chunks,
            "topics": [
                {
                    "topic": t.topic,
                    "messages": t.messages,
                    "schema": t.schema,
                    "encoding": t.encoding,
                    "first_ns": t.first_ns,
                    "last_ns": t.last_ns,
                    "median_rate_hz": t.median_rate_hz,
                    "periodic": t.periodic,
                    "gap_count": t.gap_count,
                    "gaps": [
                        {
                            "start_ns": g.start_ns,
                            "start_s": (g.start_ns - t0) / 1e9,
                            "length_s": g.length_ns / 1e9,
                        }
                        for g in t.gaps
                    ],
                }
                for t in self.topics
            ],
            "metadata": [{"name": n, "metadata": m} for n, m in self.metadata],
            "conflicts": [
                {
                    "service": c.service,
                    "nodes": c.nodes,
                    "zenoh_ids": list(c.zenoh_ids),
                    "hosts": list(c.hosts),
                }
                for c in self.conflicts
            ],
            "intact": s.intact,
            "finished": s.finished,
            "damage": s.describe() if not s.intact else None,
            "skipped": [
                {"offset": d.offset, "bytes": d.length, "reason": d.reason} for d in s.damage
            ],
            "lost_channels": {str(k): v for k, v in s.lost_channels.items()},
        }


def is_periodic(topic: str, times_ns: np.ndarray) -> bool:
    """Whether a topic's silences are gaps: by what it carries for our keys, by its
    timing for any other (the module's docstring)."""
    if keys.is_event(topic) or topic in VIEW_EVENTS:
        return False
    if topic in keys.MESSAGE_OF_KEY or topic in VIEW_STREAMS or len(times_ns) < 3:
        return True
    periods = np.diff(times_ns)  # sorted: never negative, in uint64 too
    positive = periods[periods > 0]
    if len(positive) == 0:
        return True
    median = float(np.median(positive))
    off = (positive < median / EVENT_SPREAD) | (positive > median * EVENT_SPREAD)
    return bool(np.count_nonzero(off) <= EVENT_SHARE * len(positive))


def gaps_of(times_ns: np.ndarray) -> tuple[float | None, list[Gap], int]:
    """(median rate in Hz, the largest gaps first, how many) of sorted log times."""
    median_ns, longer = silences(times_ns)  # the rule eval uses too (analysis/gaps.py)
    if median_ns is None:
        return None, [], 0
    periods = np.diff(times_ns)  # sorted: never negative, in uint64 too
    order = longer[np.argsort(-periods[longer], kind="stable")][:MOST_GAPS]
    gaps = [Gap(int(times_ns[i]), int(periods[i])) for i in order]
    return 1e9 / median_ns, gaps, len(longer)


def recording_info(
    path: str | Path, progress: Callable[[int, int], None] | None = None
) -> RecordingInfo:
    """One lenient pass over the file; RecordingError (one line) when it is no recording."""
    reader = LenientReader(path, progress)
    schemas: dict[int, str] = {}
    channels: dict[str, tuple[str, str]] = {}  # topic -> (schema name, encoding)
    times: dict[str, array] = {}
    metadata: list[tuple[str, dict[str, str]]] = []
    for item in reader:
        if isinstance(item, Entry):
            topic = item.channel.topic
            got = times.get(topic)
            if got is None:
                got = times[topic] = array("Q")  # MCAP times are u64
                ch = item.channel
                channels.setdefault(topic, (schemas.get(ch.schema_id, ""), ch.message_encoding))
            got.append(item.message.log_time)
        elif isinstance(item, Schema):
            schemas[item.id] = item.name
        elif isinstance(item, Channel):
            channels.setdefault(
                item.topic, (schemas.get(item.schema_id, ""), item.message_encoding)
            )
        elif isinstance(item, Metadata):
            metadata.append((item.name, dict(item.metadata)))
    topics = []
    start = end = None
    for topic in sorted(times):
        t = np.sort(np.frombuffer(times.pop(topic), dtype=np.uint64))
        rate, gaps, count = gaps_of(t)
        periodic = is_periodic(topic, t)
        if not periodic:
            gaps, count = [], 0
        schema, encoding = channels[topic]
        first, last = int(t[0]), int(t[-1])
        start = first if start is None else min(start, first)
        end = last if end is None else max(end, last)
        topics.append(
            TopicInfo(
                topic, len(t), schema, encoding, first, last, rate, tuple(gaps), count, periodic
            )
        )
    s = reader.salvage
    return RecordingInfo(
        str(path),
        s.size,
        s.messages,
        start,
        end,
        tuple(topics),
        dict(s.chunks),
        tuple(metadata),
        s,
    )


def _clock(t_ns: int) -> str:
    try:
        when = datetime.datetime.fromtimestamp(t_ns / 1e9, datetime.UTC)
    except (OverflowError, ValueError, OSError):
        return f"{t_ns} ns"
    return when.strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] + " UTC"


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n} B" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024  # type: ignore[assignment]
    raise AssertionError("unreachable")


def describe(info: RecordingInfo, settings: bool = False) -> list[str]:
    """The text of ``liveris info``, one list item a line; the settings records only
    counted unless ``settings``."""
    s = info.salvage
    out = [f"file:        {info.path} ({_size(info.size_bytes)})"]
    out.append(f"messages:    {info.messages}")
    if info.start_ns is not None and info.end_ns is not None:
        out.append(f"start:       {_clock(info.start_ns)} ({info.start_ns} ns)")
        out.append(f"end:         {_clock(info.end_ns)} ({info.end_ns} ns)")
        out.append(f"duration:    {info.duration_s:.3f} s")
    chunks = ", ".join(f"{k}: {n} chunks" for k, n in sorted(info.chunks.items()))
    out.append(f"compression: {chunks or 'no chunks'}")
    out.append("state:       " + ("intact" if s.intact else f"damaged: {s.describe()}"))
    if not s.intact:
        if len(s.damage) > 3:  # describe() names the first three
            out += [f"  skipped {line}" for line in s.damage_lines()]
        out.append("  (read leniently; liveris recover FILE -o FIXED.mcap writes what is left)")
    width = max((len(t.topic) for t in info.topics), default=5)
    out.append(f"topics:      {len(info.topics)}")
    t0 = info.start_ns or 0
    for t in info.topics:
        if not t.periodic:
            rate = "   events   "
        elif t.median_rate_hz is not None:
            rate = f"{t.median_rate_hz:9.2f} Hz"
        else:
            rate = "        - Hz"
        out.append(
            f"  {t.topic:<{width}}  {t.messages:8d} msgs {rate}  "
            f"{t.schema or '(no schema)'}  [{t.encoding or '?'}]"
        )
        if t.gap_count:
            shown = ", ".join(
                f"{g.length_ns / 1e9:.2f} s at {(g.start_ns - t0) / 1e9:+.2f} s" for g in t.gaps
            )
            more = f" and {t.gap_count - len(t.gaps)} more" if t.gap_count > len(t.gaps) else ""
            out.append(f"  {'':<{width}}  {t.gap_count} gap(s): {shown}{more}")
    records = info.settings
    others = [m for m in info.metadata if not m[0].startswith((SETTINGS_RECORD, CONFLICT_RECORD))]
    out.append(f"metadata:    {len(others)}")
    out += _records(others)
    services = sorted({name.removeprefix(SETTINGS_RECORD) for name, _ in records})
    if not records:
        out.append("settings:    none recorded")
    elif not settings:
        out.append(
            f"settings:    {len(records)} records, of {', '.join(services)} (--settings shows them)"
        )
    else:
        out.append(f"settings:    {len(records)} records, of {', '.join(services)}")
        out += _records(records)
    conflicts = info.conflicts
    if conflicts:
        out.append(
            f"conflicts:   {len(conflicts)}: nothing tells which node flew, any may be "
            "forged (docs/security.md)"
        )
        out += [f"  {c.service}: {c.describe()}" for c in conflicts]
    return out


def _records(records: list[tuple[str, dict[str, str]]] | tuple[Any, ...]) -> list[str]:
    out = []
    for name, values in records:
        out.append(f"  {name}:")
        out += [f"    {k} = {v}" for k, v in values.items()]
    return out
