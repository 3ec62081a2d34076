"""recorder shell: every key under the namespace (but the excluded) -> MCAP.

Lossless by design: the subscription feeds an unbounded FIFO that the writer drains;
chunks are flushed at least every ``flush_s`` so a recorder killed with SIGKILL loses
at most that much, and SIGTERM/SIGINT drain the queue and finish the file properly.

A recording may be split by size or duration: each part is a finished MCAP of its own
(its schemas, its channels, every metadata record known when it began), and each
message is in exactly one part (README.md, "recorder"). The run's settings go in as
metadata the moment they are known: the recorder's own at the start, then each node's
that answers for a service, as the one judge of status answers takes them
(liveris.kernel.service.judge_status) and within bounds: any node may declare a token
and answer (docs/security.md), and every record is written again into every part. Two
nodes answering for one service at once are a conflict, which the recording says
(a ``liveris.conflict.<service>`` record) rather than keep one of them unsaid.
"""

from __future__ import annotations

import contextlib
import json
import math
import platform
import socket
import threading
import time
from dataclasses import dataclass
from importlib import metadata as package_metadata
from pathlib import Path
from typing import Any, Literal

import zenoh

from liveris import __version__
from liveris.errors import RunError, UsageError
from liveris.kernel.config import file_in_the_way, public_settings
from liveris.kernel.declare import ServiceSpec, setting
from liveris.kernel.inbox import Fifo
from liveris.kernel.logs import log
from liveris.kernel.mcap_io import (
    CONFLICT_RECORD,
    RUN_RECORD,
    SETTINGS_RECORD,
    FlightWriter,
    open_next_part,
    open_recording,
    remove_new,
)
from liveris.kernel.mcap_lenient import LenientReader, RecordingError
from liveris.kernel.options import BusOptions
from liveris.kernel.service import Received, Service, StatusAnswer, judge_status
from schemas import keys

NAME = "recorder"
POLL_S = 0.05
STATUS_TIMEOUT_S = 5.0  # a round's answers: a loaded service answers late, not never
# Every service's status is asked (one query, ``**``) this often, and soon after a token
# is seen, no sooner than SETTINGS_MIN_GAP_S after the last: a node whose token came
# while another node held the same (zenoh tells of a key once, whoever holds it) is no
# token seen, and is found by the next round all the same.
SETTINGS_POLL_S = 2.0
SETTINGS_MIN_GAP_S = 0.5  # a node that declares tokens over and over: 2 rounds a second
# What a recording keeps of the services' settings. A real record is under 3 KB (the
# simulated vehicle's, 3.0 KB; the others' 0.5 to 1.5 KB) and a rig runs about ten
# services; each record is written into every later part. Each of liveris's own
# services (keys.SERVICE_NAMES) has room of its own, which no other name can take;
# other names share the rest, first come. Past these, an answer is refused, counted in
# the status (settings_refused, by reason) and said once per reason.
MAX_SETTINGS_RECORD_BYTES = 16 * 1024
MAX_SETTINGS_VERSIONS = 8  # records a service: its nodes (restarts), its settings
MAX_SETTINGS_BYTES = 256 * 1024  # every service's records together
MAX_OWN_SETTINGS_BYTES = 16 * 1024  # each of ours
MAX_SETTINGS_SERVICES = 32  # other names, sharing what ours leave
MAX_OTHER_SETTINGS_BYTES = MAX_SETTINGS_BYTES - len(keys.SERVICE_NAMES) * MAX_OWN_SETTINGS_BYTES
# A conflict record a service (under 1 KiB): the first nodes' ids and hosts, how many
MAX_CONFLICT_NODES = 8
MAX_HOST_CHARS = 64
MAX_REFUSALS_SEEN = 4096  # distinct answers refused, each counted once


@dataclass(frozen=True, slots=True)
class RecorderConfig:
    out: str = setting(
        "./",
        help="a folder for flight-<date-time>.mcap, or the MCAP file to write (if "
        "taken, flight-2.mcap, ...); split parts add -0001, -0002, ...",
    )
    flush_s: float = setting(1.0, help="chunk flush period, s")
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    chunk_size: int = 1 << 20
    key: str = setting("**", help="what to record: a key expression relative to the namespace")
    exclude: tuple[str, ...] = setting(
        (),
        metavar="KEYEXPR",
        help="key expressions (relative to the namespace) not to record, e.g. 'sim/**'",
    )
    split_size_mb: float = setting(
        0.0, help="start a new part when this one reaches this many MB (0: never)"
    )
    split_duration_s: float = setting(
        0.0, help="start a new part after this many seconds of messages (0: never)"
    )

    def __post_init__(self) -> None:
        if not (0 < self.flush_s <= 10):
            raise ValueError(f"flush_s: must be in (0, 10], got {self.flush_s}")
        for name in ("split_size_mb", "split_duration_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0 <= value <= 1e9):
                raise ValueError(f"{name}: must be 0 (off) or positive, got {value}")
        if 0 < self.split_size_mb < 0.1:
            raise ValueError(f"split_size_mb: at least 0.1 MB, got {self.split_size_mb}")
        if 0 < self.split_duration_s < 1:
            raise ValueError(f"split_duration_s: at least 1 s, got {self.split_duration_s}")
        out = Path(self.out)
        folder = out if self.out.endswith(("/", "\\")) else out.parent
        if (in_the_way := file_in_the_way(folder)) is not None:  # said before it starts
            raise ValueError(f"out: {in_the_way} is a file, not a folder")
        if self.chunk_size < 1024:
            raise ValueError(f"chunk_size: must be at least 1024, got {self.chunk_size}")
        for name, exprs in (("key", (self.key,)), ("exclude", self.exclude)):
            for expr in exprs:
                try:
                    zenoh.KeyExpr(expr)
                except Exception:  # zenoh's own error type: not a key expression
                    raise ValueError(f"{name}: not a key expression: {expr[:60]!r}") from None

    @property
    def split(self) -> bool:
        return bool(self.split_size_mb or self.split_duration_s)


def _version(package: str) -> str:
    try:
        return package_metadata.version(package)
    except package_metadata.PackageNotFoundError:
        return "unknown"


def flatten(values: dict[str, Any], prefix: str = "") -> dict[str, str]:
    """A nested JSON object as the string map of an MCAP Metadata record: ``ris.solver``
    for nested keys, strings as they are, anything else as JSON."""
    out: dict[str, str] = {}
    for k, v in values.items():
        if isinstance(v, dict) and v:
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v if isinstance(v, str) else json.dumps(v)
    return out


def settings_record(status: dict[str, Any]) -> dict[str, str]:
    """What a service's status answer says about how it runs (Service.show_settings),
    without its counters."""
    return flatten(
        {k: status[k] for k in ("host", "liveris_version", "bus", "settings") if k in status}
    )


def record_bytes(values: dict[str, str]) -> int:
    """A metadata record's size as MCAP writes it: each key and value, UTF-8 with its
    4-byte length."""
    return sum(8 + len(k.encode()) + len(v.encode()) for k, v in values.items())


# The end of a round's answers, in the queue behind them
_ROUND_OVER = StatusAnswer("", None, "the round is over")


class _Excluding(Fifo[Received]):
    """The recorder's inbox: what an exclude pattern matches is never queued."""

    def __init__(self, bus: BusOptions, exclude: tuple[str, ...]) -> None:
        super().__init__()
        self._exclude = [zenoh.KeyExpr(bus.key(e)) for e in exclude]
        self._bus = bus
        self._verdict: dict[str, bool] = {}  # key -> excluded (a flight has few keys)
        self.excluded = 0

    def put(self, item: Received) -> None:
        out = self._verdict.get(item.key)
        if out is None:
            full = zenoh.KeyExpr(self._bus.key(item.key))
            if len(self._verdict) > 10_000:  # a flood of made-up keys: bounded
                self._verdict.clear()
            out = self._verdict[item.key] = any(e.includes(full) for e in self._exclude)
        if out:
            self.excluded += 1
            return
        super().put(item)


class RecorderService(Service):
    def __init__(self, config: RecorderConfig, bus: BusOptions) -> None:
        super().__init__(NAME, bus)
        self.config = config
        self.inbox = _Excluding(bus, config.exclude)
        self.writer: FlightWriter | None = None
        self._file: Any = None
        self.path: Path | None = None  # the file being written (config.out may be taken)
        self.parts: list[Path] = []  # every file of this recording, in order
        self._part_first_ns: int | None = None  # receive time of the part's first message
        self._last_flush = time.monotonic()
        # Metadata records in the order they were written, each one into every part.
        self.metadata: list[tuple[str, dict[str, str]]] = []
        # The rounds of status queries (_ask_settings), asked and taken by the loop
        self._token_seen = threading.Event()  # set in zenoh's thread: ask soon
        self._polling = False  # a round's query is out
        self._last_poll = -math.inf  # monotonic
        self._next_poll = 0.0
        self._answers: Fifo[StatusAnswer] = Fifo()  # judged, then _ROUND_OVER
        self._round: dict[str, dict[str, str]] = {}  # service -> {zenoh id: host}, this round
        self._zid = ""  # this session's: its own answer is in the file from the start
        # service -> its records, zenoh_id among the values; bytes of ours, of the others
        self._versions: dict[str, list[dict[str, str]]] = {}
        self._own_bytes: dict[str, int] = {}
        self._other_bytes = 0
        self.settings_conflicts: list[str] = []  # services whose conflict is recorded
        self.settings_refused: dict[str, int] = {}  # reason -> answers refused
        self._refusals_seen: set[tuple[object, ...]] = set()  # each answer counted once
        self._part_head = 0  # bytes of the part that are its metadata, not messages
        # Written by the writer thread, read by the status queryable in zenoh's thread:
        # both under this lock, so an answer is one consistent snapshot.
        self._counts_lock = threading.Lock()
        # One pass of the loop at a time with close(): a close from another thread (a
        # test's, a chain's) waits for the pass in progress (at most POLL_S), never
        # pulls the writer from under it.
        self._loop_lock = threading.Lock()
        self.per_topic: dict[str, int] = {}
        self.recorded = 0

    def open(self) -> None:
        try:
            self.path, self._file = open_recording(self.config.out, self.config.split)
        except OSError as exc:
            raise UsageError(
                f"cannot create a recording for --out {self.config.out}: {exc}"
            ) from None
        self.metadata = [
            (RUN_RECORD, self._run_record()),
            (SETTINGS_RECORD + NAME, flatten({"settings": public_settings(self.config)})),
        ]
        self._begin_part({})
        log.info("%s: recording to %s", self.name, self.path)
        try:
            super().open()
        except BaseException:
            self._file.close()  # the header alone: still a readable recording
            raise

    def _run_record(self) -> dict[str, str]:
        return {
            "namespace": self.bus.namespace,
            "liveris_version": __version__,
            "zenoh_version": _version("eclipse-zenoh"),
            "mcap_version": _version("mcap"),
            "python_version": platform.python_version(),
            "host": socket.gethostname(),
            "started_ns": str(time.time_ns()),
        }

    def _new_writer(self, sequence: dict[str, int]) -> FlightWriter:
        writer = FlightWriter(
            self._file, self.config.compression, self.config.chunk_size, sequence=sequence
        )
        for name, values in self.metadata:
            writer.add_metadata(name, values)
        # A part's metadata is not what a split measures: records past the split size
        # made every message a part of its own.
        self._part_head = self._file.tell() + writer.pending_bytes
        return writer

    def _add_metadata(self, name: str, values: dict[str, str]) -> None:
        """A record into the part being written (its bytes are no message's)."""
        assert self.writer is not None
        before = self._file.tell() + self.writer.pending_bytes
        self.writer.add_metadata(name, values)
        self._part_head += self._file.tell() + self.writer.pending_bytes - before

    def _begin_part(self, sequence: dict[str, int]) -> None:
        """A writer on the file just made, every metadata record in it. A disk too full
        for that is one line (RunError), and the file, which holds nothing of the flight
        yet, is removed: a recorder restarted on a full disk leaves none per try."""
        assert self.path is not None
        try:
            self.writer = self._new_writer(sequence)
        except OSError as exc:
            raise self._nothing_recorded(exc) from None
        self.parts.append(self.path)

    def _nothing_recorded(self, exc: OSError, received: int = 0) -> RunError:
        """The part being written cannot be, and has no message on disk: this process
        made it and wrote its header and metadata, and no chunk of it whole, so it goes
        (the parts before it are finished and stay). ``received``: the messages taken
        for it, which never reached the disk."""
        assert self.path is not None
        removed = self._file is not None and remove_new(self.path, self._file)
        self._file = None
        if self.path in self.parts:
            self.parts.remove(self.path)
        kept = f"{len(self.parts)} finished part(s) before it" if self.parts else "nothing recorded"
        gone = "the file is removed" if removed else "the file holds no message"
        lost = f" (its {received} messages received never reached the disk)" if received else ""
        return RunError(f"cannot write {self.path}: {exc}; {kept}, {gone}{lost}")

    def _messages_on_disk(self) -> int | None:
        """What a reader finds in the part being written (the lenient one, as recover
        reads it): every message it can read there (a chunk written whole, the head of
        an uncompressed one cut); 0 in a file cut before its first record; None when it
        cannot be read at all (then it is kept)."""
        assert self.path is not None
        reader = LenientReader(self.path)
        try:
            for _ in reader:
                pass
        except RecordingError:  # empty, or its magic cut: no message either
            return 0
        except OSError:
            return None
        return reader.salvage.messages

    def declare(self) -> None:
        self.subscribe(self.config.key, self.inbox)
        self.add_status(self._status)
        self._zid = str(self.session.info.zid())
        # A token seen (those up before this one too: history) brings the next round of
        # status queries forward; the writer loop asks (never zenoh's thread).
        prefix = self.bus.key(f"{keys.ALIVE_PREFIX}/")

        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                self._token_seen.set()

        self._entities.append(
            self.session.liveliness().declare_subscriber(f"{prefix}**", on_token, history=True)
        )

    def _status(self) -> dict[str, Any]:
        with self._counts_lock:
            recorded, topics = self.recorded, dict(self.per_topic)
            refused = dict(self.settings_refused)
            conflicts = list(self.settings_conflicts)
        return {
            "out": str(self.path),
            "parts": len(self.parts),
            "recorded": recorded,
            "queued": self.inbox.qsize(),
            "excluded": self.inbox.excluded,
            "topics": topics,
            "settings_refused": refused,
            "settings_conflicts": conflicts,
        }

    def _ask_settings(self) -> None:
        """A round: every service's status asked (one query, ``**``), every
        SETTINGS_POLL_S and soon after a token is seen; one round at a time. Every node
        that answers for a service is seen so, whenever it came: one whose token was
        no token seen (another node held the same) too."""
        if self._polling:
            return
        if self._token_seen.is_set():
            self._next_poll = min(self._next_poll, self._last_poll + SETTINGS_MIN_GAP_S)
        now = time.monotonic()
        if now < self._next_poll:
            return
        self._token_seen.clear()
        self._polling, self._last_poll, self._next_poll = True, now, now + SETTINGS_POLL_S
        own = self.bus.key(f"{keys.STATUS_PREFIX}/{self.name}")

        def on_reply(reply: zenoh.Reply) -> None:
            rid = reply.replier_id
            if rid is not None and str(rid.zid) == self._zid:  # our own, not parsed
                mine = StatusAnswer(self.bus.strip(own), {"service": self.name}, "", self._zid)
                self._answers.put(mine)
                return
            answer = judge_status(reply, self.bus)
            if answer is not None:
                self._answers.put(answer)

        def done() -> None:
            self._answers.put(_ROUND_OVER)  # after its replies

        try:
            self.session.get(
                self.bus.key(f"{keys.STATUS_PREFIX}/**"),
                zenoh.handlers.Callback(on_reply, done),
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,  # a second node is seen
                timeout=STATUS_TIMEOUT_S,
            )
        except (RuntimeError, zenoh.ZError) as exc:  # closing
            done()
            log.debug("%s: statuses not asked: %s", self.name, exc)

    def _take_answers(self) -> None:
        """The answers of the rounds, as they come: a metadata record per service,
        node (zenoh id) and settings, into the part being written and every later one;
        at a round's end, a conflict record per service that two nodes answered for."""
        assert self.writer is not None
        while (answer := self._answers.get(0.0)) is not None:
            if answer is _ROUND_OVER:
                self._end_round()
            else:
                self._take(answer)

    def _take(self, answer: StatusAnswer) -> None:
        status = answer.status
        if status is None:  # not a status of the service its key names (the judge's)
            why = f"{answer.key}: {answer.why}"
            self._refuse("not_its_status", why, (answer.key, answer.zid, answer.why))
            return
        name = answer.service
        host = status.get("host")
        self._round.setdefault(name, {})[answer.zid] = host if isinstance(host, str) else ""
        if answer.zid == self._zid or "settings" not in status:
            return  # ours, written at the start; a service started without its declaration
        try:
            values = {**settings_record(status), "zenoh_id": answer.zid}
        except RecursionError:  # nested past what can be flattened
            self._refuse("too_large", f"settings of {name}: nested too deep", (name, answer.zid))
            return
        versions = self._versions.get(name, [])
        if values in versions:
            return  # recorded already: once per service, node and settings
        record = (SETTINGS_RECORD + name, values)
        size = record_bytes(values)
        refused = self._no_room(name, size)
        if refused is not None:
            reason, why = refused
            self._refuse(reason, why, (name, answer.zid, hash(tuple(values.items()))))
            return
        self._versions[name] = [*versions, values]
        if name in keys.SERVICE_NAMES:
            self._own_bytes[name] = self._own_bytes.get(name, 0) + size
        else:
            self._other_bytes += size
        self.metadata.append(record)
        self._add_metadata(*record)
        again = f" (record {len(versions) + 1})" if versions else ""
        log.info("%s: settings of %s recorded%s", self.name, name, again)

    def _no_room(self, name: str, size: int) -> tuple[str, str] | None:
        """(reason, why) when a record of ``size`` bytes for ``name`` is past a bound."""
        ours = name in keys.SERVICE_NAMES
        versions = self._versions.get(name, [])
        if not ours and not versions:
            others = sum(1 for n in self._versions if n not in keys.SERVICE_NAMES)
            if others >= MAX_SETTINGS_SERVICES:
                return "services", f"{name}: past {MAX_SETTINGS_SERVICES} services of other names"
        if size > MAX_SETTINGS_RECORD_BYTES:
            why = f"{size} bytes, past {MAX_SETTINGS_RECORD_BYTES}"
            return "too_large", f"settings of {name}: {why}"
        if len(versions) >= MAX_SETTINGS_VERSIONS:
            return "versions", f"settings of {name}: past {MAX_SETTINGS_VERSIONS} records"
        if ours and self._own_bytes.get(name, 0) + size > MAX_OWN_SETTINGS_BYTES:
            return "total", f"settings of {name}: past its {MAX_OWN_SETTINGS_BYTES} bytes"
        if not ours and self._other_bytes + size > MAX_OTHER_SETTINGS_BYTES:
            why = f"past {MAX_OTHER_SETTINGS_BYTES} bytes of other names' settings"
            return "total", f"settings of {name}: {why}"
        return None

    def _end_round(self) -> None:
        """A round's query is over: each service that more than one node answered for
        (by zenoh id) is a conflict, recorded once a service with the nodes of that
        round, for a service that has room (ours, or another name recorded)."""
        self._polling = False
        answered, self._round = self._round, {}
        for name, nodes in answered.items():
            if len(nodes) < 2 or name in self.settings_conflicts:
                continue
            if name not in keys.SERVICE_NAMES and name not in self._versions:
                continue
            ids = list(nodes)[:MAX_CONFLICT_NODES]
            hosts = [nodes[z][:MAX_HOST_CHARS] for z in ids]
            values = {
                "nodes": str(len(nodes)),
                "zenoh_ids": json.dumps(ids),
                "hosts": json.dumps(hosts),
                "seen_ns": str(time.time_ns()),
            }
            with self._counts_lock:
                self.settings_conflicts.append(name)
            self.metadata.append((CONFLICT_RECORD + name, values))
            self._add_metadata(CONFLICT_RECORD + name, values)
            pairs = zip(ids, hosts, strict=True)
            who = ", ".join(f"zenoh id {z or '?'} (host {h or '?'})" for z, h in pairs)
            log.warning(
                "%s: conflict: %d nodes answer for %s at once: %s; the recording says so",
                self.name,
                len(nodes),
                name,
                who,
            )

    def _refuse(self, reason: str, text: str, answer: tuple[object, ...]) -> None:
        """A service's settings not recorded: counted by reason, once per distinct
        ``answer`` (each round asks again; under the first reason it met), the first of
        each reason said."""
        if answer in self._refusals_seen:
            return
        if len(self._refusals_seen) >= MAX_REFUSALS_SEEN:  # bounded: counted again after
            self._refusals_seen.clear()
        self._refusals_seen.add(answer)
        with self._counts_lock:
            n = self.settings_refused.get(reason, 0) + 1
            self.settings_refused[reason] = n
        if n == 1:
            log.warning(
                "%s: settings refused: %s (the next ones are counted in settings_refused)",
                self.name,
                text,
            )

    def _split_due(self, t_rx_ns: int) -> bool:
        assert self.writer is not None
        c = self.config
        if self._part_first_ns is None:
            return False  # nothing in this part yet
        if c.split_duration_s and t_rx_ns - self._part_first_ns >= c.split_duration_s * 1e9:
            return True
        size = self._file.tell() + self.writer.pending_bytes - self._part_head
        return bool(c.split_size_mb) and size >= c.split_size_mb * 1e6

    def _next_part(self) -> None:
        """Finish this part and go on in the next: the message that made it due is the
        next part's first, so none is in two parts or in none."""
        assert self.writer is not None and self.path is not None
        sequence = self.writer.sequence
        self.writer.finish()
        self._file.close()
        log.info("%s: %d messages in %s", self.name, self.writer.messages, self.path)
        self.writer = None
        self.path, self._file = open_next_part(self.path)  # OSError: _run_error says so
        self._begin_part(sequence)
        self._part_first_ns = None
        self._last_flush = time.monotonic()

    def _write(self, item: Received) -> None:
        assert self.writer is not None
        if self.config.split and self._split_due(item.t_rx_ns):
            self._next_part()
            assert self.writer is not None
        self.writer.add(item.key, item.payload, item.t_rx_ns)
        if self._part_first_ns is None:
            self._part_first_ns = item.t_rx_ns
        with self._counts_lock:
            self.per_topic[item.key] = self.per_topic.get(item.key, 0) + 1
            self.recorded += 1
        self.count_in()

    def run(self) -> None:
        assert self.writer is not None
        try:
            while not self.stop.is_set():
                # the take too: an item taken here is written before close() drains the rest
                with self._loop_lock:
                    if self.writer is None:
                        break  # closed while this pass waited
                    item = self.inbox.get(POLL_S)
                    if item is not None:
                        self._write(item)
                    self._ask_settings()
                    self._take_answers()
                    if time.monotonic() - self._last_flush >= self.config.flush_s:
                        self.writer.flush()
                        self._last_flush = time.monotonic()
        except OSError as exc:
            raise self._run_error(exc) from None

    def _run_error(self, exc: OSError) -> RunError:
        """A full disk (or a file grown past its limit): what is on it stays readable by
        recover, the rest cannot be kept, and the recorder stops rather than pretend."""
        writer, self.writer = self.writer, None
        on_disk = None if writer is None else writer.on_disk
        if on_disk == 0:  # no chunk written whole, by the writer's count: by the file's?
            on_disk = self._messages_on_disk()
            if on_disk == 0:  # its header, settings, a chunk cut: none a reader finds
                assert writer is not None
                return self._nothing_recorded(exc, writer.messages)
        with contextlib.suppress(OSError):
            if self._file is not None:
                self._file.close()  # its buffered tail cannot be written either
        if writer is None:  # between two parts: the ones before are finished
            kept = f"{len(self.parts)} finished part(s) before it"
        else:
            kept = f"{on_disk or 0} messages recorded up to there"
        if exc.filename:  # the next part could not be made
            return RunError(f"cannot create {exc.filename}: {exc.strerror}; {kept}")
        return RunError(f"cannot write {self.path}: {exc}; {kept}")

    def close(self) -> None:
        super().close()  # no new samples after this
        with self._loop_lock:
            self._finish()

    def _finish(self) -> None:
        writer = self.writer
        if writer is None:
            return  # closed already, or failed and said so
        try:
            self._take_answers()
            if self._round:  # a round cut short: the conflicts it saw are
                self._end_round()
            while (item := self.inbox.get(0.0)) is not None:
                self._write(item)
            writer = self.writer
            assert writer is not None
            writer.finish()
            self._file.close()
        except OSError as exc:
            raise self._run_error(exc) from None
        self.writer = None
        log.info("%s: %d messages in %s", self.name, writer.messages, self.path)


SPEC = ServiceSpec(
    verb=NAME,
    summary="everything on the bus -> MCAP file",
    settings=RecorderConfig,
    table=NAME,
    publishes=(),
    subscribes=(),  # everything there is, nothing it needs
    make=RecorderService,
)
