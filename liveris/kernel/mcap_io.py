"""MCAP files of LIVE-RIS flights: writing topics with their JSON Schema records,
reading them back and salvaging damaged ones, both through the lenient reader
(liveris/kernel/mcap_lenient.py). No zenoh here."""

from __future__ import annotations

import contextlib
import datetime
import errno
import itertools
import json
import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from mcap.records import Channel, Metadata, Schema
from mcap.writer import CompressionType, Writer

from liveris.kernel.mcap_lenient import Entry, LenientReader, RecordingError, Salvage
from schemas import keys
from schemas.base import SCHEMA_ENCODING

MESSAGE_ENCODING_JSON = "json"
# Payloads that are not JSON (a plain-text put on ris/mode) keep their bytes as they came.
MESSAGE_ENCODING_TEXT = "text/plain"
PROFILE = ""  # no ROS profile: plain JSON messages
# Metadata record names: the run, one per service and node whose settings the recorder
# saw, and one per service that more than one node answered for at once
RUN_RECORD = "liveris"
SETTINGS_RECORD = "liveris.settings."  # + the service's name
CONFLICT_RECORD = "liveris.conflict."  # + the service's name
COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}
# The field holding each message's own time, used as MCAP publish_time.
OWN_TIME_FIELD = {
    keys.UAV_STATE: "t_rx_ns",
    keys.RIS_POSE_PRED: "t_rx_ns",
    keys.RIS_CONFIG: "t_target_ns",
    keys.RIS_APPLIED: "t_applied_ns",
    keys.MCS_POSE: "t_ns",
    keys.VNA_S21: "t_ns",
}


# MCAP times are unsigned 64-bit: anything else cannot be framed as a time.
MCAP_TIME_END = 1 << 64


def mcap_time(value: object) -> int | None:
    """value when it can be an MCAP time (an int in 0..2**64-1, not a bool), else None."""
    if type(value) is int and 0 <= value < MCAP_TIME_END:
        return value
    return None


def own_time_ns(topic: str, payload: bytes, default_ns: int) -> int:
    """The message's own time (OWN_TIME_FIELD) when it has a usable one, else default_ns.
    Any payload at all may arrive here: the recorder keeps what services reject."""
    name = OWN_TIME_FIELD.get(topic)
    if name is None:
        return default_ns
    try:
        value = json.loads(payload).get(name)
    except (ValueError, AttributeError, RecursionError):  # not JSON, not an object, too deep
        return default_ns
    own = mcap_time(value)
    return default_ns if own is None else own


def create_new(path: str | Path) -> IO[bytes]:
    """Open a new file for writing, its folder created if missing. Never an existing
    file: O_EXCL refuses one even when it appears between a check and the open."""
    path = Path(path)
    if path.is_symlink() and not path.exists():  # a link to a disk not mounted
        raise FileNotFoundError(errno.ENOENT, "a link to nothing (a disk not mounted?)", str(path))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except FileExistsError:  # a file where the folder would be: not "this name is taken"
        raise NotADirectoryError(errno.ENOTDIR, "not a folder", str(path.parent)) from None
    return open(path, "xb")


def remove_new(path: Path, out: IO[bytes]) -> bool:
    """Close a file ``create_new`` made and remove it: for one that holds nothing of a
    flight yet (a full disk at its header). Only while ``path`` still names that very
    file, so nothing put there since is touched. True when it is gone."""
    try:
        ours = os.fstat(out.fileno())
    except (OSError, ValueError):  # closed already: which file it was is unknown
        ours = None
    with contextlib.suppress(OSError):
        out.close()  # its buffered bytes cannot be written either
    if ours is None:
        return False
    try:
        there = os.stat(path, follow_symlinks=False)
        if (there.st_dev, there.st_ino) != (ours.st_dev, ours.st_ino):
            return False
        path.unlink()
    except OSError:
        return False
    return True


def recording_candidates(out: str, now: datetime.datetime) -> Iterator[Path]:
    """Where ``--out`` may write, in order: ``out`` itself, or ``flight-<local time>.mcap``
    in it when it is a folder (or ends with "/"); then ``<stem>-2<suffix>``, ``-3``, ..."""
    if out.endswith(("/", "\\")) or Path(out).is_dir():
        first = Path(out) / f"flight-{now.strftime('%Y%m%d-%H%M%S')}.mcap"
    else:
        first = Path(out)
    yield first
    for k in itertools.count(2):
        yield first.with_name(f"{first.stem}-{k}{first.suffix}")


def part_path(first: Path, index: int) -> Path:
    """Part ``index`` (1, 2, ...) of a split recording: ``<stem>-0001<suffix>``, so that
    the parts sort in order (up to 9999 of them)."""
    return first.with_name(f"{first.stem}-{index:04d}{first.suffix}")


def open_recording(out: str, split: bool = False) -> tuple[Path, IO[bytes]]:
    """A new recording file for ``--out``: a recorder restarted with the same arguments
    (compose does that) writes the next free name and never truncates a recording.
    ``split``: the first part of a split recording (``part_path``) under the first free
    name."""
    for path in recording_candidates(out, datetime.datetime.now()):
        if split:
            path = part_path(path, 1)
        try:
            return path, create_new(path)
        except FileExistsError:
            continue
    raise AssertionError("unreachable: the candidates never end")


def open_next_part(previous: Path) -> tuple[Path, IO[bytes]]:
    """The part after ``previous`` (``-0001`` -> ``-0002``), or the first free one after
    it: never a file that exists, and still in order."""
    stem, _, number = previous.stem.rpartition("-")
    for k in itertools.count(int(number) + 1):
        path = previous.with_name(f"{stem}-{k:04d}{previous.suffix}")
        try:
            return path, create_new(path)
        except FileExistsError:
            continue
    raise AssertionError("unreachable: the candidates never end")


# Message record framing around the payload (opcode, length, channel, sequence, times).
MESSAGE_OVERHEAD_BYTES = 31


class FlightWriter:
    """An MCAP writer that registers a channel per topic on first sight, with the
    topic's JSON Schema from ``schemas/`` when the topic has a message type.

    Chunks close in ``flush`` only (when due by size, in ``add``): so ``on_disk``, the
    messages of every chunk written whole, is exact when a write fails."""

    def __init__(
        self,
        out: IO[bytes],
        compression: str = "zstd",
        chunk_size: int = 1 << 20,
        metadata: dict[str, str] | None = None,
        sequence: dict[str, int] | None = None,
    ) -> None:
        """``sequence``: each topic's next sequence number (a split recording's next
        part goes on counting where the last one stopped)."""
        self._out = out
        # The MCAP writer never closes a chunk by itself: add() does it through flush().
        self._writer = Writer(out, chunk_size=1 << 62, compression=COMPRESSION[compression])
        self._writer.start(profile=PROFILE, library="live-ris")
        if metadata:
            self._writer.add_metadata(RUN_RECORD, metadata)
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = dict(sequence or {})
        self._chunk_size = chunk_size
        self._chunk_bytes = 0
        self.messages = 0
        self.on_disk = 0

    def channel_for(self, topic: str, payload: bytes) -> int:
        channel = self._channels.get(topic)
        if channel is not None:
            return channel
        cls = keys.message_of(topic)
        if cls is not None:
            schema_id = self._writer.register_schema(
                cls.SCHEMA_NAME, SCHEMA_ENCODING, json.dumps(cls.json_schema()).encode()
            )
            encoding = MESSAGE_ENCODING_JSON
        else:
            schema_id = 0
            try:
                json.loads(payload)
                encoding = MESSAGE_ENCODING_JSON
            except (ValueError, RecursionError):  # nested past the parser's limit counts too
                encoding = MESSAGE_ENCODING_TEXT
        channel = self._writer.register_channel(topic, encoding, schema_id)
        self._channels[topic] = channel
        return channel

    def register(self, topic: str, schema_name: str, schema: bytes) -> None:
        """A JSON channel whose JSON Schema is not from schemas/ (what a view draws)."""
        if topic in self._channels:
            raise ValueError(f"{topic}: already has a channel")
        schema_id = self._writer.register_schema(schema_name, SCHEMA_ENCODING, schema)
        self._channels[topic] = self._writer.register_channel(
            topic, MESSAGE_ENCODING_JSON, schema_id
        )

    def add(
        self, topic: str, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        # Checked before the MCAP writer sees them: it would fail halfway into a record.
        for what, t in (("log time", log_time_ns), ("publish time", publish_time_ns)):
            if t is not None and mcap_time(t) is None:
                raise ValueError(f"{topic}: {what} {t!r} is not an MCAP time (0 to 2**64-1 ns)")
        channel = self.channel_for(topic, payload)
        seq = self._sequence.get(topic, 0)
        self._sequence[topic] = seq + 1
        self._writer.add_message(
            channel,
            log_time=log_time_ns,
            data=payload,
            sequence=seq,
            publish_time=own_time_ns(topic, payload, log_time_ns)
            if publish_time_ns is None
            else publish_time_ns,
        )
        self.messages += 1
        self._chunk_bytes += len(payload) + MESSAGE_OVERHEAD_BYTES
        if self._chunk_bytes > self._chunk_size:
            self.flush()

    @property
    def sequence(self) -> dict[str, int]:
        """Each topic's next sequence number."""
        return dict(self._sequence)

    @property
    def pending_bytes(self) -> int:
        """About what the chunk in progress will add to the file, uncompressed."""
        return self._chunk_bytes

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        """A Metadata record, pushed to the file at once (a killed recorder keeps it);
        the chunk in progress stays open and comes after it."""
        self._writer.add_metadata(name, values)
        self._out.flush()

    def flush(self) -> None:
        """Close the chunk in progress and push it to the file: a killed recorder
        then loses at most what came after the last flush."""
        self._writer.flush()
        self._chunk_bytes = 0
        self.on_disk = self.messages

    def finish(self) -> None:
        self._writer.finish()
        self.on_disk = self.messages


@dataclass(frozen=True, slots=True)
class Recorded:
    topic: str
    payload: bytes
    log_time_ns: int
    publish_time_ns: int


def read_recording(
    path: str | Path,
    topics: Iterable[str] | None = None,
    progress: Callable[[int, int], None] | None = None,
    sort: bool = True,
    metadata: list[tuple[str, dict[str, str]]] | None = None,
) -> tuple[list[Recorded], Salvage]:
    """The messages of a recording in log-time order (file order without ``sort``), read
    leniently: a cut or damaged file gives what is left of it, and the Salvage says what
    was skipped. Raises RecordingError (one line) when the file is not a recording.
    ``metadata``, when given, receives the file's metadata records, (name, values) in
    file order: every one, two of a name too (a service's settings, once a restart)."""
    wanted = set(topics) if topics else None
    reader = LenientReader(path, progress)
    out = []
    for item in reader:
        if isinstance(item, Entry):
            if wanted is None or item.channel.topic in wanted:
                m = item.message
                out.append(Recorded(item.channel.topic, m.data, m.log_time, m.publish_time))
        elif isinstance(item, Metadata) and metadata is not None:
            metadata.append((item.name, dict(item.metadata)))
    if sort:
        out.sort(key=lambda m: m.log_time_ns)  # stable: file order among equal times
    return out, reader.salvage


def read_messages(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[Recorded]:
    """Messages in log-time order (read_recording without its report)."""
    yield from read_recording(path, topics)[0]


def recover(
    src: str | Path, dst: str | Path, progress: Callable[[int, int], None] | None = None
) -> Salvage:
    """Copy every record that checks out of a damaged or unfinished file into a new,
    finished one. dst must not exist (nothing is ever overwritten); it is removed again
    when nothing could be recovered (RecordingError). ``progress(bytes read, size)``."""
    reader = LenientReader(src, progress)
    with create_new(dst) as fout:
        try:
            out = Writer(fout, compression=CompressionType.ZSTD)
            out.start(profile=PROFILE, library="live-ris recover")
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            for item in reader:
                if isinstance(item, Entry):
                    m = item.message
                    out.add_message(
                        channel_ids[item.channel.id], m.log_time, m.data, m.publish_time, m.sequence
                    )
                elif isinstance(item, Schema):
                    schema_ids[item.id] = out.register_schema(item.name, item.encoding, item.data)
                elif isinstance(item, Channel):
                    channel_ids[item.id] = out.register_channel(
                        item.topic,
                        item.message_encoding,
                        schema_ids.get(item.schema_id, 0),
                        item.metadata,
                    )
                else:
                    out.add_metadata(item.name, item.metadata)
            if reader.salvage.messages == 0:
                raise RecordingError(f"{src}: no messages to recover ({reader.salvage.describe()})")
            out.finish()
        except BaseException:
            Path(dst).unlink(missing_ok=True)  # created above: ours to remove
            raise
    return reader.salvage
