"""MCAP files of LIVE-RIS flights: writing topics with their JSON Schema records,
reading them back, salvaging a file whose writer was killed. No zenoh here."""

from __future__ import annotations

import datetime
import itertools
import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from schemas import keys
from schemas.base import SCHEMA_ENCODING

MESSAGE_ENCODING_JSON = "json"
# Payloads that are not JSON (a plain-text put on ris/mode) keep their bytes as they came.
MESSAGE_ENCODING_TEXT = "text/plain"
PROFILE = ""  # no ROS profile: plain JSON messages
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
    path.parent.mkdir(parents=True, exist_ok=True)
    return open(path, "xb")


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


def open_recording(out: str) -> tuple[Path, IO[bytes]]:
    """A new recording file for ``--out``: a recorder restarted with the same arguments
    (compose does that) writes the next free name and never truncates a recording."""
    for path in recording_candidates(out, datetime.datetime.now()):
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
    ) -> None:
        # The MCAP writer never closes a chunk by itself: add() does it through flush().
        self._writer = Writer(out, chunk_size=1 << 62, compression=COMPRESSION[compression])
        self._writer.start(profile=PROFILE, library="live-ris")
        if metadata:
            self._writer.add_metadata("liveris", metadata)
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._chunk_size = chunk_size
        self._chunk_bytes = 0
        self.messages = 0
        self.on_disk = 0

    def channel_for(self, topic: str, payload: bytes) -> int:
        channel = self._channels.get(topic)
        if channel is not None:
            return channel
        cls = keys.MESSAGE_OF_KEY.get(topic)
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


def read_messages(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[Recorded]:
    """Messages of a finished file in log-time order."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages(
            topics=list(topics) if topics else None, log_time_order=True
        ):
            yield Recorded(channel.topic, message.data, message.log_time, message.publish_time)


def recover(src: str | Path, dst: str | Path) -> dict[str, Any]:
    """Copy every complete record of a possibly truncated file into a proper one."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    counts: dict[str, int] = {}
    error = None
    with open(src, "rb") as fin, open(dst, "wb") as fout:
        out = Writer(fout, compression=CompressionType.ZSTD)
        out.start(profile=PROFILE, library="live-ris recover")
        schema_map: dict[int, int] = {}
        channel_map: dict[int, int] = {}
        try:
            for record in StreamReader(fin, skip_magic=False).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                    schema_map[record.id] = out.register_schema(
                        record.name, record.encoding, record.data
                    )
                elif isinstance(record, Channel):
                    channels[record.id] = record
                    channel_map[record.id] = out.register_channel(
                        record.topic,
                        record.message_encoding,
                        schema_map.get(record.schema_id, 0),
                        record.metadata,
                    )
                elif isinstance(record, Message) and record.channel_id in channel_map:
                    out.add_message(
                        channel_map[record.channel_id],
                        record.log_time,
                        record.data,
                        record.publish_time,
                        record.sequence,
                    )
                    topic = channels[record.channel_id].topic
                    counts[topic] = counts.get(topic, 0) + 1
        except Exception as exc:
            # A cut or corrupt tail fails in whichever decoder meets it first (struct,
            # zstd, mcap's own checks); everything before it is kept.
            error = f"{type(exc).__name__}: {exc}"
        out.finish()
    return {"messages": sum(counts.values()), "topics": counts, "stopped_at": error}
