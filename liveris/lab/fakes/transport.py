"""Byte transports for the fakes and simulators: a pty (with an optional stable
symlink), a real serial device, UDP (send to a ground station, like SITL's 14550),
or a TCP server (like SITL's 5760)."""

from __future__ import annotations

import contextlib
import os
import select
import socket
import threading
import tty
from pathlib import Path

from liveris.errors import UsageError


class Transport:
    description = ""

    def read(self, timeout_s: float) -> bytes:
        raise NotImplementedError

    def write(self, data: bytes) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


PTY_FOLDER = "/dev/pts/"


def check_pty_link(link: Path) -> None:
    """Only a link to a pty (an earlier run's, left behind) may be replaced: a file, a
    folder or another link at that path (a /dev/serial/by-id name) is someone's."""
    try:
        if link.is_symlink():
            if os.readlink(link).startswith(PTY_FOLDER):
                return
            raise UsageError(f"--link {link}: a link to {os.readlink(link)}; not replacing it")
        if link.exists():
            raise UsageError(f"--link {link}: exists and is not a pty link; not replacing it")
    except OSError as exc:  # a name too long, a folder we may not look into
        raise UsageError(f"--link {link}: {exc.strerror or exc}") from None


class PtyTransport(Transport):
    def __init__(self, link: str | None = None) -> None:
        self.link = Path(link) if link else None
        if self.link is not None:
            check_pty_link(self.link)
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.device = os.ttyname(self._slave)
        if self.link is not None:
            try:
                with contextlib.suppress(FileNotFoundError):
                    if self.link.is_symlink():
                        self.link.unlink()
                self.link.symlink_to(self.device)
            except OSError as exc:
                self.close()
                raise UsageError(f"--link {link}: cannot make the link ({exc.strerror})") from None
        self.description = str(self.link or self.device)
        self._lock = threading.Lock()

    def read(self, timeout_s: float) -> bytes:
        if not select.select([self._master], [], [], timeout_s)[0]:
            return b""
        return os.read(self._master, 4096)

    def write(self, data: bytes) -> None:
        with self._lock:
            os.write(self._master, data)

    def close(self) -> None:
        if self.link is not None:
            with contextlib.suppress(OSError):
                if self.link.is_symlink() and os.readlink(self.link) == self.device:
                    self.link.unlink()
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)


class SerialTransport(Transport):
    def __init__(self, device: str, baud: int) -> None:
        import serial

        self._port = serial.Serial(device, baud, timeout=0)
        self.description = device
        self._lock = threading.Lock()

    def read(self, timeout_s: float) -> bytes:
        self._port.timeout = timeout_s
        first = self._port.read(1)
        return first + self._port.read(self._port.in_waiting) if first else b""

    def write(self, data: bytes) -> None:
        with self._lock:
            self._port.write(data)

    def close(self) -> None:
        self._port.close()


def _resolve(flag: str, address: str) -> tuple[str, int]:
    """HOST:PORT as an IPv4 address: a name that does not resolve is a one-line usage
    error at start (every later send would fail, silently)."""
    host, port = address.rsplit(":", 1)
    try:
        return socket.getaddrinfo(host, int(port), socket.AF_INET)[0][4][:2]
    except (OSError, UnicodeError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise UsageError(f"{flag} {address}: {host}: {why}") from None


class UdpTransport(Transport):
    """Sends to host:port; answers come back to the same socket (mav-ingest: udpin)."""

    def __init__(self, address: str) -> None:
        self._peer = _resolve("--udp", address)
        host = self._peer[0]
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1" if host.startswith("127.") else "0.0.0.0", 0))
        self.description = f"udp to {address}"

    def read(self, timeout_s: float) -> bytes:
        if not select.select([self._sock], [], [], timeout_s)[0]:
            return b""
        data, _ = self._sock.recvfrom(65536)
        return data

    def write(self, data: bytes) -> None:
        with contextlib.suppress(OSError):  # nobody listening yet: like a real radio
            self._sock.sendto(data, self._peer)

    def close(self) -> None:
        self._sock.close()


class TcpServerTransport(Transport):
    """Listens on host:port for one client at a time (mav-ingest: tcp:host:port)."""

    def __init__(self, address: str) -> None:
        server = _resolve("--tcp", address)
        try:
            self._server = socket.create_server(server)
        except OSError as exc:  # the address not of this machine, the port taken
            # create_server's strerror carries the address again: the errno's text alone
            why = os.strerror(exc.errno) if exc.errno else str(exc)
            raise UsageError(f"--tcp {address}: {why}") from None
        self._client: socket.socket | None = None
        self.description = f"tcp server {address}"
        self._lock = threading.Lock()

    def read(self, timeout_s: float) -> bytes:
        sock = self._client or self._server
        if not select.select([sock], [], [], timeout_s)[0]:
            return b""
        if self._client is None:
            self._client, _ = self._server.accept()
            return b""
        data = self._client.recv(65536)
        if not data:  # client left: wait for the next
            self._client.close()
            self._client = None
        return data

    def write(self, data: bytes) -> None:
        with self._lock:
            if self._client is not None:
                with contextlib.suppress(OSError):
                    self._client.sendall(data)

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
        self._server.close()


def open_transport(
    pty_link: str | None = None,
    device: str | None = None,
    baud: int = 500000,
    udp: str | None = None,
    tcp: str | None = None,
) -> Transport:
    if sum(x is not None for x in (device, udp, tcp)) > 1:
        raise ValueError("choose one of --device, --udp, --tcp")
    if device:
        return SerialTransport(device, baud)
    if udp:
        return UdpTransport(udp)
    if tcp:
        return TcpServerTransport(tcp)
    return PtyTransport(pty_link)
