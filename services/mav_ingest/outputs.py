"""mav_ingest's ground-station links (``--out``): the flight controller's bytes out,
unchanged, and what the ground stations send back, for the flight controller.

Sockets are non-blocking and a send that would block is dropped and counted: a ground
station that is slow, gone or unreachable never holds up the loop that publishes
uav/state (docs/mavlink.md, Ground stations). Sockets are unconnected, so the ICMP
"port unreachable" of a station not yet listening never surfaces as an error.
"""

from __future__ import annotations

import contextlib
import ipaddress
import socket
import struct
import time
from collections.abc import Iterable, Sequence
from typing import Any

from liveris.errors import UsageError
from services.mav_ingest.core import MAX_UPSTREAM_DATAGRAM_BYTES, Output, Stations
from services.mav_ingest.framing import FrameSync

# Datagrams (and bytes) taken from the stations per wake-up, so that a flood from a
# ground station cannot keep the loop from the flight controller's next frames; and
# datagrams read at most per wake-up, the rest of them dropped cheaply (no place, not
# MAVLink), before the flight controller's link is looked at again.
MAX_UPSTREAM_PER_WAKE = 64
MAX_UPSTREAM_BYTES_PER_WAKE = 16384
MAX_READ_PER_WAKE = 256
MAX_DATAGRAM = 65535
MSG_HEARTBEAT = 0
# A udpin's receive buffer, as asked for (the kernel holds it to net.core.rmem_max):
# a burst of strangers' datagrams between two wake-ups must not overflow it and take
# a station's heartbeat with it.
UDPIN_RECEIVE_BUFFER_BYTES = 4 << 20
# Linux: each datagram read carries the socket's count of datagrams the kernel dropped
# for want of room (socket(7))
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)
OVERFLOW_CMSG = socket.CMSG_SPACE(4)


class GroundLink:
    """One ``--out``: a UDP socket and its counters."""

    def __init__(self, output: Output, allow: Sequence[Any] = ()) -> None:
        """``allow``: the networks (ipaddress) whose stations a udpin hears; any if none."""
        self.output = output
        self.allow = tuple(allow)
        try:
            family, _, _, _, address = socket.getaddrinfo(
                output.host, output.port, type=socket.SOCK_DGRAM
            )[0]
        except socket.gaierror as exc:
            raise UsageError(f"--out {output}: {exc.strerror}") from None
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.stations: Stations | None = None  # a udpin's; a udpout has its one station
        try:
            if output.kind == "udpin":
                self.sock.setsockopt(
                    socket.SOL_SOCKET, socket.SO_RCVBUF, UDPIN_RECEIVE_BUFFER_BYTES
                )
                _count_overflow(self.sock)
                self.sock.bind(address)
                self.stations = Stations()  # nothing goes out before one has sent
            else:
                self.udpout_peer = address
        except OSError as exc:
            self.sock.close()
            raise UsageError(f"--out {output}: {exc.strerror or exc}") from None
        self.sock.setblocking(False)
        # what the kernel gave (twice what is asked, up to net.core.rmem_max)
        self.receive_buffer_bytes = self.sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        self.sent = 0  # datagrams
        self.dropped = 0  # a full socket buffer, or no station yet on a udpin
        self.errors = 0  # any other failed send (no route to the host ...)
        self.received = 0  # datagrams taken from the station for the flight controller
        self.upstream_dropped = 0  # of those, over what the line could take (UpstreamBudget)
        # datagrams from another address than the station's (udpout), or from a sender
        # without a place while the stations that have one still talk (udpin)
        self.foreign = 0
        self.oversize = 0  # over MAX_UPSTREAM_DATAGRAM_BYTES: no station's frames
        # bytes of the stations' datagrams in no whole, CRC-valid frame: not sent up
        self.upstream_bad_bytes = 0
        # datagrams the kernel dropped, the receive buffer full (udpin, on Linux)
        self.overflowed = 0
        self.last_error: str | None = None

    def fileno(self) -> int:
        return self.sock.fileno()

    @property
    def peers(self) -> list[Any]:
        """Where the downlink goes."""
        return list(self.stations.addresses) if self.stations else [self.udpout_peer]

    @property
    def peer(self) -> Any:
        """The first of them (a udpout's station; on a udpin, the one longest there)."""
        peers = self.peers
        return peers[0] if peers else None

    def send(self, chunks: Iterable[bytes]) -> None:
        peers = self.peers
        for chunk in chunks:
            if not peers:
                self.dropped += 1
                continue
            for peer in peers:
                try:
                    self.sock.sendto(chunk, peer)
                    self.sent += 1
                except BlockingIOError:
                    self.dropped += 1
                except OSError as exc:
                    self.errors += 1
                    self.last_error = exc.strerror or str(exc)

    def _read(self) -> tuple[bytes, Any]:
        if self.stations is None:
            return self.sock.recvfrom(MAX_DATAGRAM)
        data, ancillary, _, source = self.sock.recvmsg(MAX_DATAGRAM, OVERFLOW_CMSG)
        for level, kind, value in ancillary:
            if (level, kind) == (socket.SOL_SOCKET, SO_RXQ_OVFL) and len(value) >= 4:
                total = struct.unpack("=I", value[:4])[0]
                if total != self.overflowed:  # some were dropped before this one
                    self.overflowed = total
                    self.stations.overflowed(time.monotonic_ns())
        return data, source

    def _allowed(self, source: Any) -> bool:
        if not self.allow:
            return True
        try:
            address = ipaddress.ip_address(source[0].partition("%")[0])
        except ValueError:
            return False
        return any(address in network for network in self.allow)

    def receive(self, sync: FrameSync) -> list[tuple[Any, list[bytes]]]:
        """What the stations sent since the last call (a bounded amount): per datagram,
        its sender and its whole, CRC-valid frames (``sync.datagram``), the only bytes
        that go up (docs/mavlink.md, Ground stations)."""
        out: list[tuple[Any, list[bytes]]] = []
        taken_bytes = 0
        for _ in range(MAX_READ_PER_WAKE):
            try:
                read = self._read()
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # an ICMP error reported on a later receive
                self.errors += 1
                self.last_error = exc.strerror or str(exc)
                break
            data, source = read
            if self.stations is not None:
                if not self._allowed(source):
                    self.foreign += 1
                    continue
            elif source[:2] != self.udpout_peer[:2]:
                # a udpout takes only its own station's replies: the port is open to
                # anyone who finds it, and what comes in goes to the flight controller
                self.foreign += 1
                continue
            if len(data) > MAX_UPSTREAM_DATAGRAM_BYTES:
                self.oversize += 1
                continue
            now_ns = time.monotonic_ns()
            if (
                self.stations is not None
                and not self.stations.has(source)
                # a place only for a datagram that begins with a HEARTBEAT, one frame
                # checked: a flood of junk costs little and takes nothing
                and not (
                    sync.frame_at(data) == MSG_HEARTBEAT
                    and self.stations.heard(source, now_ns, heartbeat=True)
                )
            ):
                self.foreign += 1  # the places are the talking stations'
                continue
            frames, bad_bytes = sync.datagram(data)
            self.upstream_bad_bytes += bad_bytes
            if not frames:
                continue
            if self.stations is not None:
                self.stations.heard(source, now_ns, heartbeat=False)
            self.received += 1
            out.append((source, frames))
            taken_bytes += len(data)
            if len(out) >= MAX_UPSTREAM_PER_WAKE or taken_bytes >= MAX_UPSTREAM_BYTES_PER_WAKE:
                break
        return out

    def discard(self) -> int:
        """Drop everything queued, however much (the link to the flight controller was
        down: an arm from seconds ago must not be sent now); how many datagrams."""
        n = 0
        while True:
            try:
                self.sock.recv(1)  # a datagram is taken whole whatever the size asked
            except BlockingIOError:
                return n
            except OSError as exc:  # an ICMP error reported on a later receive
                self.errors += 1
                self.last_error = exc.strerror or str(exc)
                continue
            n += 1

    def status(self) -> dict[str, Any]:
        return {
            "out": str(self.output),
            "peer": None if self.peer is None else f"{self.peer[0]}:{self.peer[1]}",
            "peers": [f"{p[0]}:{p[1]}" for p in self.peers],
            "sent": self.sent,
            "dropped": self.dropped,
            "errors": self.errors,
            "received": self.received,
            "foreign": self.foreign,
            "oversize": self.oversize,
            "upstream_dropped": self.upstream_dropped,
            "upstream_bad_bytes": self.upstream_bad_bytes,
            "overflowed": self.overflowed,
            "receive_buffer_bytes": self.receive_buffer_bytes,
            "last_error": self.last_error,
        }

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.close()


def _count_overflow(sock: socket.socket) -> bool:
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
    except OSError:  # not Linux: drops are not seen, a quiet station's silence counts
        return False
    return True


def open_links(outputs: Iterable[Output], allow: Sequence[Any] = ()) -> list[GroundLink]:
    """Every output's socket, or a UsageError (a name that does not resolve, a port
    taken) with none left open."""
    links: list[GroundLink] = []
    try:
        for output in outputs:
            links.append(GroundLink(output, allow))
    except UsageError:
        for link in links:
            link.close()
        raise
    return links
