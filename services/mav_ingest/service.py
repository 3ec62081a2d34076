"""mav_ingest shell: MAVLink 2 from the flight controller -> uav/state.

Reads the flight controller's link, hands each decoded message to the link's pure
core (``link.LinkSupervisor``: which flight controller, the rate requests and their
retries, TIMESYNC, the states), publishes the states it completes and sends what it
asks for. Bytes go through our own framer (``framing.FrameSync``) before pymavlink's
decoder; a device that vanishes is reopened when it comes back. With ``out``, every
byte from the flight controller goes on to the ground stations, after the states it
completed are published, and what they send back goes to the flight controller; this
one thread makes every write to the flight controller.
"""

from __future__ import annotations

import contextlib
import os
import select
import socket
import time
from collections.abc import Callable, Iterable
from typing import Any

from liveris.errors import UsageError
from liveris.kernel.config import is_file
from liveris.kernel.declare import ServiceSpec
from liveris.kernel.logs import log
from liveris.kernel.options import BusOptions
from liveris.kernel.service import Service
from schemas import UavState, keys
from services.mav_ingest.core import (
    MAV_CMD_SET_MESSAGE_INTERVAL,
    Backoff,
    Device,
    IngestConfig,
    UpstreamBudget,
    parse_device,
)
from services.mav_ingest.framing import FrameSync, frame_msgid
from services.mav_ingest.link import UPSTREAM_WATCHED, LinkSupervisor, Request, SetInterval
from services.mav_ingest.outputs import GroundLink, open_links

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported: MAVLink 2 framing
from pymavlink import mavutil

NAME = "mav-ingest"


def _crc_extra(msgid: int) -> int | None:
    entry = mavutil.mavlink.mavlink_map.get(msgid)
    return entry.crc_extra if entry is not None else None


# A device that is not there is looked for again after 0.5 s, then 1, 2, 4 and every
# 8 s: a cable plugged back in mid-flight is found in a second or two.
REOPEN_FIRST_S = 0.5
REOPEN_MAX_S = 8.0
RECV_TIMEOUT_S = 0.05
# pymavlink's UDP devices, opened as _UdpLink (udpbcast: stays pymavlink's own)
UDP_DEVICES = ("udpin", "udp", "udpout")


class _UdpLink(mavutil.mavudp):
    """pymavlink's UDP device with one peer. Its udpin (and udp) kept every sender in a
    set that never shrinks and sent each write to all of them: 34,000 spoofed senders
    made one write take 671 ms, and a stranger got our rate requests. Here a write goes
    to ``peer`` alone: a udpout's address, or on a listening device the flight
    controller's, once its heartbeat named it (``LinkSupervisor.fc_address``); until
    then it is dropped (``unsent``). ``source`` is the last datagram's sender; a udpout
    reads only what comes from its address (``foreign`` otherwise)."""

    def __init__(self, device: Device, source_system: int, source_component: int) -> None:
        listening = device.kind in LISTENING_DEVICES
        super().__init__(
            f"{device.host}:{device.port}",
            input=listening,
            source_system=source_system,
            source_component=source_component,
        )
        self.listening = listening
        self.peer: Any = None if listening else (socket.gethostbyname(device.host), device.port)
        self.source: Any = None
        self.unsent = 0
        self.send_errors = 0
        self.foreign = 0

    def recv(self, n: int | None = None) -> bytes:
        try:
            data, self.source = self.port.recvfrom(mavutil.UDP_MAX_PACKET_LEN)
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):
            return b""  # ICMP "port unreachable" of a udpout's flight controller not there
        if not self.listening and self.source[:2] != self.peer:
            self.foreign += 1
            return b""
        return data

    def write(self, buf: bytes | bytearray) -> None:
        if self.peer is None:
            self.unsent += 1
            return
        try:
            self.port.sendto(buf, self.peer)
        except OSError:  # a full buffer, no route: as a line that lost the bytes
            self.send_errors += 1


class MavIngestService(Service):
    def __init__(
        self,
        config: IngestConfig,
        bus: BusOptions,
        on_state: Callable[[UavState, int], None] | None = None,
    ) -> None:
        """``on_state``: a predictor in this process (liveris chain), given each state
        before it is published, without a bus hop."""
        self.device = parse_device(config.device)  # its form checked by IngestConfig
        if is_file(self.device.path):
            raise UsageError(
                f"--device {config.device}: a regular file, not a serial device, pty or "
                "address (a DataFlash log goes through liveris import --bin)"
            )
        if self.device.kind != "serial":
            _check_host(self.device.kind, self.device.host, config.device)
        super().__init__(NAME, bus)
        # at start, before any session: a bad --out is a usage error (exit 2)
        self.links: list[GroundLink] = open_links(config.outputs, config.allowed_networks)
        self.config = config
        self.backoff = Backoff(REOPEN_FIRST_S, REOPEN_MAX_S)
        self._retry_s = REOPEN_FIRST_S
        self.link = LinkSupervisor(config)
        self.clock = self.link.clock
        self.assembler = self.link.assembler
        self.conn: Any = None
        self.budget: UpstreamBudget | None = None  # a serial line's; a network takes all
        self._first_link = 0  # whose datagrams go up first this wake: each in turn
        self.sync = FrameSync(_crc_extra)
        self.up_sync = FrameSync(_crc_extra)  # the stations' datagrams, each on its own
        self.on_state = on_state
        self.shell_stats = {
            "reopened": 0,
            "bad_data": 0,
            # what ground stations sent while the link was down: never sent late
            "upstream_discarded": 0,
            "open_failed": 0,  # attempts to open the device, each one log line
            "upstream_undecodable": 0,  # a station's watched frame pymavlink could not read
        }

    def declare(self) -> None:
        self.pub = self.publisher(keys.UAV_STATE, lossless=True)
        self.add_status(self._status)
        # The recorder must get the first state too: settle the new publisher's routes.
        self.round_trip(1.0)

    @property
    def target(self) -> tuple[int, int] | None:
        """(system, component) of the flight controller, once its heartbeat came."""
        return self.link.target

    @property
    def stats(self) -> dict[str, int]:
        """The core's counters and the shell's."""
        return {**self.link.stats, **self.shell_stats}

    def _status(self) -> dict[str, Any]:
        return {
            "device": self.config.device,
            "connected": self.conn is not None,
            **self.link.status(),
            # "arrival": no TIMESYNC replies, sample times from the frames' earliest
            # arrivals (late by the link's least delay)
            "clock_source": self.clock.source,
            "clock_offset_ns": self.clock.offset_ns,
            "clock_rtt_ns": self.clock.rtt_ns,
            "clock_rejected": self.clock.rejected,
            "frames": self.sync.frames,
            "bad_bytes": self.sync.bad_bytes,
            "waiting_for_position": self.assembler.waiting_for_position,
            # a UDP device's writes before the flight controller's address was known, and
            # a udpout device's datagrams from another address than its own
            "unsent": getattr(self.conn, "unsent", 0),
            "device_foreign": getattr(self.conn, "foreign", 0),
            "outputs": [link.status() for link in self.links],
            **self.shell_stats,
        }

    def close(self) -> None:
        super().close()
        self._close_conn()
        for link in self.links:
            link.close()

    # --- link -----------------------------------------------------------------------
    def _close_conn(self) -> None:
        conn, self.conn = self.conn, None
        self.sync.buf.clear()  # a new link starts a new stream
        if conn is not None:
            with contextlib.suppress(Exception):
                conn.close()

    def _open_conn(self) -> bool:
        c, device = self.config, self.device
        if is_file(device.path):  # pymavlink would replay a file as a log, then fail
            self._open_failed("a regular file, not a serial device, pty or address")
            return False
        if device.kind == "serial" and not os.path.exists(device.path):
            self._open_failed("no such device (yet: it is looked for until it is there)")
            return False
        try:
            if device.kind == "serial":
                # pymavlink's own choice took a path with ":" (/dev/serial/by-path/...)
                # for a UDP address
                self.conn = mavutil.mavserial(
                    device.path,
                    baud=device.baud or c.baud,
                    source_system=c.source_system,
                    source_component=c.source_component,
                    autoreconnect=False,
                )
            elif device.kind in UDP_DEVICES:
                self.conn = _UdpLink(device, c.source_system, c.source_component)
            else:
                self.conn = mavutil.mavlink_connection(
                    device.address,
                    source_system=c.source_system,
                    source_component=c.source_component,
                    robust_parsing=True,
                    autoreconnect=False,
                )
        except Exception as exc:  # pymavlink raises anything from OSError to SerialException
            self.conn = None
            self._open_failed(_open_error_text(exc))
            return False
        self.link.opened()
        if device.kind == "serial":
            self.budget = UpstreamBudget(device.baud or c.baud, RECV_TIMEOUT_S)
        for link in self.links:  # an arm or a mode sent seconds ago is not sent now
            self.shell_stats["upstream_discarded"] += link.discard()
        return True

    def _open_failed(self, why: str) -> None:
        self.shell_stats["open_failed"] += 1
        self._retry_s = self.open_failed(self.config.device, why, self.backoff)

    def pause(self, seconds: float) -> None:
        """The wait between attempts (a test's own clock replaces it)."""
        self.stop.wait(seconds)

    def _send(self, conn: Any, requests: Iterable[Request], after: bytes = b"") -> None:
        """What the link's core asks for, to the flight controller, in one write behind
        ``after`` (a station's frames it follows); on a serial line counted in what the
        line carries, before the stations' datagrams. ``conn`` is the step's own:
        close() may clear ``self.conn`` meanwhile."""
        mav = conn.mav
        out = bytearray(after)
        for request in requests:
            if isinstance(request, SetInterval):
                # param3 must be 0 (docs/mavlink.md, Stream set-up); ArduPilot answers
                # COMMAND_ACK
                msg = mav.command_long_encode(
                    *request.target,
                    MAV_CMD_SET_MESSAGE_INTERVAL,
                    0,
                    float(request.msg_id),
                    float(request.interval_us),
                    0,
                    0,
                    0,
                    0,
                    0,
                )
            else:
                msg = mav.timesync_encode(0, request.ts1_ns)
            frame = msg.pack(mav)  # what mav.send does, but for the write
            mav.seq = (mav.seq + 1) % 256
            out += frame
            if self.budget is not None:
                self.budget.spend(len(frame), time.monotonic())
        if out:
            conn.write(bytes(out))
        for level, text in self.link.take_notes():
            if level == "error":
                self.error(text)
            else:
                log.info("%s: %s", self.name, text)

    def _handle(self, msg: Any, source: Any) -> None:
        if msg.get_type() == "BAD_DATA":
            self.shell_stats["bad_data"] += 1
            return
        t_steady_ns, t_wall_ns = time.monotonic_ns(), time.time_ns()
        state = self.link.on_message(msg, t_steady_ns, t_wall_ns, source)
        if state is not None:
            if self.on_state is not None:
                try:
                    self.on_state(state, t_wall_ns)
                except Exception as exc:  # the chain's fault must not stop the stream
                    self.error(f"in-process consumer failed: {type(exc).__name__}: {exc}")
            self.publish(self.pub, state)

    def _step(self) -> None:
        conn = self.conn
        fd = getattr(conn, "fd", None)
        if fd is None:
            fd = conn.port.fileno()
        ready = select.select([fd, *self.links], [], [], RECV_TIMEOUT_S)[0]
        if fd in ready:
            segments, source = self._receive(conn)
            for msg in self._decode(conn, segments):
                self._handle(msg, source)
            # after the states those bytes completed went out: never on their path
            for link in self.links:
                link.send(chunk for chunk, _ in segments)
        self._aim(conn)
        self._forward_up(conn, ready)
        # last, after what the stations sent (what they call for went at once)
        requests = self.link.poll(time.monotonic_ns())
        self._aim(conn)  # a lost link forgets the address
        self._send(conn, requests)

    def _aim(self, conn: Any) -> None:
        """A listening UDP device writes to the flight controller's address alone."""
        if isinstance(conn, _UdpLink) and conn.listening:
            conn.peer = self.link.fc_address

    def _forward_up(self, conn: Any, ready: list[Any]) -> None:
        """What the stations sent, to the flight controller, as much as the line takes
        (a flooding station first in the list would otherwise leave none for the next)."""
        n = len(self.links)
        self._first_link = (self._first_link + 1) % n if n else 0
        for k in [*range(self._first_link, n), *range(self._first_link)]:
            link = self.links[k]
            if link not in ready:
                continue
            for source, frames in link.receive(self.up_sync):
                size = sum(map(len, frames))
                if self.budget is None or self.budget.take(size, time.monotonic()):
                    self._up(conn, (k, source), frames)
                else:
                    link.upstream_dropped += 1

    def _up(self, conn: Any, station: Any, frames: list[bytes]) -> None:
        """One datagram's whole frames to the flight controller, as the watcher saw them
        (docs/mavlink.md, What a station may send up): a frame that would slow one of our
        streams goes within its station's limit and is followed at once, before the
        next frame, by our own request; over the limit it is dropped."""
        out = bytearray()
        for frame in frames:
            if frame_msgid(frame) in UPSTREAM_WATCHED:
                try:
                    msg = conn.mav.decode(bytearray(frame))
                except Exception:  # its CRC checked: a payload pymavlink cannot read
                    self.shell_stats["upstream_undecodable"] += 1
                    continue  # dropped: what the watcher cannot read does not go
                verdict = self.link.on_upstream(msg, station, time.monotonic_ns())
                if not verdict.forward:
                    continue
                if verdict.requests:  # the station's frames and ours in one write
                    self._send(conn, verdict.requests, after=bytes(out + frame))
                    out.clear()
                    continue
            out += frame
        if out:
            conn.write(bytes(out))

    def _receive(self, conn: Any) -> tuple[list[tuple[bytes, bool]], Any]:
        """The bytes read from the link, through the resynchronising framer, and on a UDP
        device the datagram's sender (a datagram holds whole frames: none goes on in the
        next, which may come from anyone)."""
        data = conn.recv(4096)
        if isinstance(conn, _UdpLink):
            segments = list(self.sync.segments(bytes(data)))
            rest = self.sync.flush()
            return ([*segments, (rest, False)] if rest else segments), conn.source
        if not data:
            if getattr(conn, "fd", None) is not None:
                # a tty that is readable but gives nothing has gone (EOF/EIO)
                raise OSError("the device returned no data")
            return [], None
        return list(self.sync.segments(bytes(data))), None

    def _decode(self, conn: Any, segments: list[tuple[bytes, bool]]) -> list[Any]:
        out = []
        for frame, is_frame in segments:
            if not is_frame:
                continue
            try:
                out.append(conn.mav.decode(bytearray(frame)))
            except Exception as exc:
                self.shell_stats["bad_data"] += 1
                self.error(f"undecodable frame: {exc}")
        return out

    def run(self) -> None:
        while not self.stop.is_set():
            if self.conn is None:
                if not self._open_conn():
                    self.pause(self._retry_s)
                    continue
                self.shell_stats["reopened"] += 1
            try:
                self._step()
            except (OSError, ValueError, TypeError) as exc:
                if self.stop.is_set():
                    break  # closed under our feet at shutdown
                # A vanished serial device surfaces as OSError (or a SerialException,
                # an OSError); pymavlink may wrap it oddly. Reopen when it is back.
                self.error(f"{self.config.device}: {exc}; reopening")
                self._close_conn()
                self.pause(self.backoff.next_s())
                continue
            if self.link.target is not None:
                self.backoff.reset()  # the flight controller answered: the link works


# pymavlink's network forms that bind HOST:PORT (its udp: listens, as udpin: does).
LISTENING_DEVICES = ("udpin", "udp", "tcpin")


def _check_host(kind: str, host: str, device: str) -> None:
    """A name that does not resolve, or a listening address not of this machine
    (EADDRNOTAVAIL), is a mistake to say at once, not a device to wait for: pymavlink
    would fail the same way at every reopen, forever."""
    try:
        family, _, _, _, address = socket.getaddrinfo(host, None, type=socket.SOCK_DGRAM)[0]
        if kind in LISTENING_DEVICES:
            # port 0: the address is checked, not whether the port is free now
            with socket.socket(family, socket.SOCK_DGRAM) as probe:
                probe.bind((address[0], 0))
    except (OSError, UnicodeError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise UsageError(f"--device {device}: {host}: {why}") from None


def _open_error_text(exc: BaseException) -> str:
    """pyserial's "[Errno 13] could not open port X: [Errno 13] Permission denied: 'X'"
    as its reason alone."""
    if isinstance(exc, OSError) and exc.errno is not None and exc.strerror:
        return exc.strerror
    text = str(exc)
    return text.rsplit(": [Errno", 1)[-1].split("] ", 1)[-1] if "[Errno" in text else text


SPEC = ServiceSpec(
    verb=NAME,
    summary="MAVLink from the flight controller -> uav/state",
    settings=IngestConfig,
    table="mav_ingest",
    publishes=(keys.UAV_STATE,),
    subscribes=(),
    make=MavIngestService,
)
