"""view's gate: the Foxglove clients' TCP connections, between them and foxglove-sdk.

foxglove-sdk queues for each client a number of messages (``message_backlog_size``,
1024), not of bytes, takes any number of clients, and its Python API can neither count
a client nor close one: one client that did not read held 1024 messages of 1 MB
(docs/foxglove.md, "Memory"). The gate listens where the view serves and passes each
connection on, byte for byte, to the SDK's server on loopback. It reads what the SDK
sends as it comes, so the SDK's queues stay empty, and holds for each client what the
client has not yet read: past ``max_backlog_bytes`` the client is closed. What it holds
is freed when a client goes, and given back to the system (glibc's ``malloc_trim``: the
freed memory of many small buffers otherwise stays in the process).

A connection reaches the SDK only once its HTTP request has come whole (a few KiB, in a
few seconds): until then it is pending, in places of its own, and holds no client's
(docs/foxglove.md, "Who gets in"; core.Admission decides). Past ``max_clients``, or
``max_clients_per_address`` from its address, a request is answered HTTP 503.

One thread, one selector; it never blocks the bus (the view's handlers only hand
messages to the SDK).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import itertools
import selectors
import socket
import threading
import time
from collections import deque
from collections.abc import Callable

from services.view.core import NO_ROOM, Admission, address_key

CHUNK_BYTES = 256 << 10  # one read from a socket
# A client's socket buffer, fixed: what the system holds for a client is then small and
# known (Linux doubles it), not grown up to 4 MB (tcp_wmem), and the gate's count is
# what a client is behind. 0.5 MB carries a flight's drawing (~0.5 MB/s) over a link
# with a 1 s round trip.
CLIENT_SNDBUF_BYTES = 256 << 10
MAX_IOV = 64  # buffers in one sendmsg
# A connection's HTTP request (line and headers): a client sends it with its
# connection, whole within a round trip; one that has not by then holds a place for
# nothing. A browser's is under 2 KiB, cookies and all; Node's own limit is 16 KiB.
REQUEST_TIMEOUT_S = 3.0
MAX_REQUEST_BYTES = 16 << 10
# Connections whose request has not come yet: at most so many, and from one address
# (core.Admission: a newcomer takes the place of the oldest). Each holds a socket and
# at most MAX_REQUEST_BYTES (4 MiB for all). Many from one address: each one pushed
# out makes a client that re-opens when closed come back and push out the next, so a
# real client from that address must have sent its request before that many came
# after it (with 8 places, 8 such re-openers pushed a real client out 4 times in 29).
MAX_PENDING = 256
MAX_PENDING_PER_ADDRESS = 64
ANSWER_TIMEOUT_S = 10.0  # a whole request the SDK has not answered by then: it never will
# Memory is given back this long after a client went, and again each such period for
# TRIM_FOR_S: the SDK frees a client's state on its own threads, at times of its own,
# and one trim that came first left 72 of 390 MiB where the next would have left 25.
TRIM_AFTER_S = 1.0
TRIM_FOR_S = 10.0
REFUSED_LINGER_S = 2.0  # a refused client has this long to read its answer
MAX_REFUSED_LINGERING = 64
SELECT_TIMEOUT_S = 0.5
# Connections taken from the listener in one round of the loop: a stream of them (one
# each time one is closed, from clients that re-open) must leave the clients served.
ACCEPTS_PER_ROUND = 16
HOUSEKEEPING_S = 0.25  # deadlines and the trim are looked at this often

# kinds of what the gate reports (its ``report`` callback: kind, peer, address, text)
CONNECTED, LEFT, DROPPED, REFUSED = "connected", "left", "dropped", "refused"


def _malloc_trim() -> Callable[[], None]:
    """glibc's malloc_trim(0), or nothing where there is none (musl, macOS)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return lambda: None
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int

    def trim_all() -> None:
        trim(0)

    return trim_all


def peer_of(sock: socket.socket) -> tuple[str, str]:
    """(host:port, the host's address as the per-address bounds count it)."""
    try:
        host, port = sock.getpeername()[:2]
    except OSError:
        return "?", "?"
    return (f"[{host}]:{port}" if ":" in host else f"{host}:{port}"), address_key(host)


class _Buffer:
    """Bytes on their way to one socket: chunks as they were read, and their total."""

    __slots__ = ("chunks", "n_bytes")

    def __init__(self) -> None:
        self.chunks: deque[memoryview] = deque()
        self.n_bytes = 0

    def add(self, data: bytes) -> None:
        self.chunks.append(memoryview(data))
        self.n_bytes += len(data)

    def send_to(self, sock: socket.socket) -> None:
        """As much as the socket takes now (raises what the socket raises)."""
        while self.chunks:
            try:
                sent = sock.sendmsg(itertools.islice(self.chunks, MAX_IOV))
            except (BlockingIOError, InterruptedError):
                return
            self.n_bytes -= sent
            while sent:
                head = self.chunks[0]
                if sent >= len(head):
                    sent -= len(head)
                    self.chunks.popleft()
                else:
                    self.chunks[0] = head[sent:]
                    sent = 0
            if self.chunks:  # the socket's buffer is full: wait until it is writable
                return

    def clear(self) -> None:
        self.chunks.clear()
        self.n_bytes = 0


class _Pending:
    """A connection whose HTTP request has not come whole yet, and what has come."""

    __slots__ = ("address", "peer", "request", "sock")

    def __init__(self, sock: socket.socket, peer: str, address: str) -> None:
        self.sock = sock
        self.peer = peer
        self.address = address
        self.request = bytearray()


class _Pair:
    """One client and its connection to the SDK's server."""

    __slots__ = (
        "address",
        "answered",
        "client",
        "opened",
        "peer",
        "server",
        "to_client",
        "to_server",
    )

    def __init__(
        self, client: socket.socket, server: socket.socket, peer: str, address: str
    ) -> None:
        self.client = client
        self.server = server
        self.peer = peer
        self.address = address
        self.to_client = _Buffer()
        self.to_server = _Buffer()
        self.opened = time.monotonic()
        self.answered = False  # the SDK has sent something: the handshake was made


class Gate:
    """Serve ``listener``'s clients through to ``upstream`` (the SDK's address)."""

    def __init__(
        self,
        listener: socket.socket,
        upstream: tuple[str, int],
        max_clients: int,
        max_clients_per_address: int,
        max_backlog_bytes: int,
        report: Callable[[str, str, str, str], None],
    ) -> None:
        """``report(kind, peer, address, text)``: what became of a connection."""
        self.listener = listener
        self.upstream = upstream
        self.max_clients = max_clients
        self.max_clients_per_address = max_clients_per_address
        self.max_backlog_bytes = max_backlog_bytes
        self.report = report
        self.admission = Admission(
            max_clients,
            max_clients_per_address,
            MAX_PENDING,
            MAX_PENDING_PER_ADDRESS,
            int(REQUEST_TIMEOUT_S * 1e9),
        )
        self.answer_timeout_s = ANSWER_TIMEOUT_S
        self.refused = 0
        self.dropped = 0
        self.peak_backlog_bytes = 0  # the most one client was behind
        self._pending: dict[socket.socket, _Pending] = {}
        self._pairs: dict[socket.socket, tuple[_Pair, bool]] = {}  # sock -> (pair, is client)
        self._lingering: dict[socket.socket, float] = {}  # refused, until their deadline
        self._sel = selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        self._stop = threading.Event()
        self._chunk = bytearray(CHUNK_BYTES)
        self._chunk_view = memoryview(self._chunk)
        self._trim = _malloc_trim()
        self._trim_at: float | None = None
        self._trim_until = 0.0
        self._thread = threading.Thread(target=self._run, name="view-gate", daemon=True)

    @property
    def port(self) -> int:
        return int(self.listener.getsockname()[1])

    @property
    def clients(self) -> int:
        return len(self._pairs) // 2

    @property
    def pending(self) -> int:
        """Connections whose request has not come yet."""
        return len(self._pending)

    def backlog_bytes(self) -> int:
        """What the gate holds now for all its clients (both ways)."""
        pairs = {id(p): p for p, _ in list(self._pairs.values())}.values()
        return sum(p.to_client.n_bytes + p.to_server.n_bytes for p in pairs)

    def start(self) -> None:
        self.listener.setblocking(False)
        self._sel.register(self.listener, selectors.EVENT_READ, "accept")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        for pair, _ in list(self._pairs.values()):
            self._close(pair)
        for pending in list(self._pending.values()):
            self._forget(pending)
        for sock in list(self._lingering):
            sock.close()
        self._lingering.clear()
        self._sel.close()
        for sock in (self.listener, self._wake_r, self._wake_w):
            sock.close()

    # --- the loop ---------------------------------------------------------------------
    def _run(self) -> None:
        next_housekeeping = 0.0
        while not self._stop.is_set():
            for key, mask in self._sel.select(SELECT_TIMEOUT_S):
                if key.data == "accept":
                    self._accept()
                elif key.data == "wake":
                    key.fileobj.recv(64)  # type: ignore[union-attr]
                elif key.data == "refused":
                    self._linger_read(key.fileobj)  # type: ignore[arg-type]
                elif isinstance(key.data, _Pending):
                    if key.data.sock in self._pending:
                        self._read_request(key.data)
                else:
                    pair, is_client = key.data
                    if pair.client in self._pairs:
                        self._serve(pair, is_client, mask)
            now = time.monotonic()
            if now >= next_housekeeping:
                next_housekeeping = now + HOUSEKEEPING_S
                self._housekeeping(now)

    def _accept(self) -> None:
        for _ in range(ACCEPTS_PER_ROUND):
            try:
                client, _ = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # out of descriptors, a connection reset before accept
                return
            peer, address = peer_of(client)
            pending = _Pending(client, peer, address)
            pushed_out = self.admission.arrive(client, address, time.monotonic_ns())
            if pushed_out is not None:
                self._refuse(
                    self._pending[pushed_out],
                    "408 Request Timeout",
                    f"its request not sent while a newer connection from {address} waited "
                    f"(at most {self.admission.max_pending_per_address} from one address, "
                    f"{self.admission.max_pending} in all)",
                )
            client.setblocking(False)
            self._pending[client] = pending
            self._sel.register(client, selectors.EVENT_READ, pending)
            self._read_request(pending)  # it usually came with the connection

    def _read_request(self, pending: _Pending) -> None:
        """Read what came of a pending connection's request; once whole, let it in."""
        request = pending.request
        try:
            data = pending.sock.recv(MAX_REQUEST_BYTES - len(request))
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:  # gone before it asked: it never was a client
            self._forget(pending)
            return
        seen = max(0, len(request) - 3)  # the end may straddle two reads
        request += data
        if not request.startswith(b"GET "[: len(request)]):
            self._refuse(pending, "400 Bad Request", "not a WebSocket request (GET)")
            return
        end = request.find(b"\r\n\r\n", seen)
        if end < 0:
            if len(request) >= MAX_REQUEST_BYTES:
                self._refuse(
                    pending,
                    "431 Request Header Fields Too Large",
                    f"a request over {MAX_REQUEST_BYTES >> 10} KiB",
                )
            return
        del self._pending[pending.sock]
        self._sel.unregister(pending.sock)
        why = self.admission.join(pending.sock)
        if why is None:
            self._let_in(pending)
        elif why == NO_ROOM:
            self._refuse(
                pending,
                "503 Service Unavailable",
                f"{self.max_clients} clients already (--max-clients)",
            )
        else:
            self._refuse(
                pending,
                "503 Service Unavailable",
                f"{self.max_clients_per_address} clients from {pending.address} already "
                "(--max-clients-per-address)",
            )

    def _let_in(self, pending: _Pending) -> None:
        """A connection with its whole request: to the SDK's server, the request first."""
        client, peer = pending.sock, pending.peer
        try:
            server = socket.create_connection(self.upstream, timeout=1.0)
        except OSError as exc:
            self.admission.leave(client)
            client.close()
            self.report(DROPPED, peer, pending.address, f"cannot reach the Foxglove server: {exc}")
            return
        for s in (client, server):
            s.setblocking(False)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        client.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, CLIENT_SNDBUF_BYTES)
        pair = _Pair(client, server, peer, pending.address)
        self._pairs[client] = (pair, True)
        self._pairs[server] = (pair, False)
        self._sel.register(client, selectors.EVENT_READ, (pair, True))
        self._sel.register(server, selectors.EVENT_READ, (pair, False))
        at = server.getsockname()
        self.report(
            CONNECTED,
            peer,
            pending.address,
            f"connected (at the server as {at[0]}:{at[1]}; {self.clients} of at most "
            f"{self.max_clients}, {self.admission.clients_of(pending.address)} of at most "
            f"{self.max_clients_per_address} from {pending.address})",
        )
        if self._forward(pair, True, bytes(pending.request)):
            self._watch(pair)

    def _forget(self, pending: _Pending) -> None:
        """A pending connection closed, without a word."""
        if self._pending.pop(pending.sock, None) is not None:
            with contextlib.suppress(KeyError, ValueError):
                self._sel.unregister(pending.sock)
        self.admission.leave(pending.sock)
        pending.sock.close()

    def _refuse(self, pending: _Pending, status: str, why: str) -> None:
        """A connection that is no client: answered ``status`` (its body says why),
        counted, reported, closed."""
        client = pending.sock
        if self._pending.pop(client, None) is not None:
            with contextlib.suppress(KeyError, ValueError):
                self._sel.unregister(client)
        self.admission.leave(client)
        self.refused += 1
        self.report(REFUSED, pending.peer, pending.address, f"refused: {why} (HTTP {status[:3]})")
        body = f"liveris view: {why}\n".encode()
        head = (
            f"HTTP/1.1 {status}\r\nContent-Type: text/plain\r\n"
            f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n"
        ).encode()
        try:
            client.setblocking(False)
            client.send(head + body)
            client.shutdown(socket.SHUT_WR)
        except OSError:
            client.close()
        else:
            # Kept until the client closes or a deadline: closed now, with bytes of it
            # unread, the system would reset the connection and the answer be lost.
            if len(self._lingering) < MAX_REFUSED_LINGERING:
                self._lingering[client] = time.monotonic() + REFUSED_LINGER_S
                self._sel.register(client, selectors.EVENT_READ, "refused")
            else:
                client.close()

    def _linger_read(self, sock: socket.socket) -> None:
        try:
            data = sock.recv(CHUNK_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._unlinger(sock)

    def _unlinger(self, sock: socket.socket) -> None:
        self._lingering.pop(sock, None)
        self._sel.unregister(sock)
        sock.close()

    def _serve(self, pair: _Pair, is_client: bool, mask: int) -> None:
        sock = pair.client if is_client else pair.server
        if mask & selectors.EVENT_WRITE:
            buf = pair.to_client if is_client else pair.to_server
            if not self._send(pair, buf, to_client=is_client):
                return
        if mask & selectors.EVENT_READ:
            try:
                n = sock.recv_into(self._chunk)
            except (BlockingIOError, InterruptedError):
                n = -1
            except OSError as exc:
                self._lost(pair, is_client, exc)
                return
            if n == 0:
                if is_client:
                    self._close(pair, LEFT, "left")
                else:  # the SDK's own doing (its control queue full): its last words on
                    self._flush_and_close(pair)
                return
            # a copy of what came: the chunk is read into again
            if n > 0 and not self._forward(pair, is_client, bytes(self._chunk_view[:n])):
                return
        self._watch(pair)

    def _forward(self, pair: _Pair, from_client: bool, data: bytes) -> bool:
        """Pass data on; False if the pair is closed."""
        out = pair.to_server if from_client else pair.to_client
        if not from_client:
            pair.answered = True
        if out.n_bytes + len(data) > self.max_backlog_bytes:
            self.dropped += 1
            behind = out.n_bytes + len(data)
            self.peak_backlog_bytes = max(self.peak_backlog_bytes, out.n_bytes)
            who = "the Foxglove server" if from_client else "it"
            self._close(
                pair,
                DROPPED,
                f"dropped: {behind / 2**20:.1f} MiB not read by {who}, more than "
                f"--max-client-backlog-mib {self.max_backlog_bytes >> 20}",
            )
            return False
        out.add(data)
        sent = self._send(pair, out, to_client=not from_client)
        self.peak_backlog_bytes = max(self.peak_backlog_bytes, out.n_bytes)
        return sent

    def _send(self, pair: _Pair, buf: _Buffer, to_client: bool) -> bool:
        """As much of buf as its socket takes now; False if that closed the pair."""
        try:
            buf.send_to(pair.client if to_client else pair.server)
        except OSError as exc:
            self._lost(pair, to_client, exc)
            return False
        return True

    def _lost(self, pair: _Pair, client_side: bool, exc: OSError) -> None:
        why = exc.strerror or str(exc)
        if client_side:
            self._close(pair, LEFT, f"left ({why})")
        else:
            self.dropped += 1
            self._close(pair, DROPPED, f"closed by the Foxglove server ({why})")

    def _watch(self, pair: _Pair) -> None:
        """Each socket wants writing only while something waits for it."""
        for sock, buf, is_client in (
            (pair.client, pair.to_client, True),
            (pair.server, pair.to_server, False),
        ):
            events = selectors.EVENT_READ | (selectors.EVENT_WRITE if buf.n_bytes else 0)
            if self._sel.get_key(sock).events != events:
                self._sel.modify(sock, events, (pair, is_client))

    def _flush_and_close(self, pair: _Pair) -> None:
        """The server's last words (a status saying why) to the client, if it takes them.
        The gate stops before the server does: a server that closes while it runs has
        dropped the client itself (a control queue of 1024 messages full)."""
        with contextlib.suppress(OSError):
            pair.to_client.send_to(pair.client)
        self.dropped += 1
        self._close(pair, DROPPED, "closed by the Foxglove server")

    def _close(self, pair: _Pair, kind: str | None = None, text: str = "") -> None:
        self.admission.leave(pair.client)
        for sock in (pair.client, pair.server):
            if self._pairs.pop(sock, None) is not None:
                with contextlib.suppress(KeyError, ValueError):
                    self._sel.unregister(sock)
            sock.close()
        pair.to_client.clear()
        pair.to_server.clear()
        self._trim_at = time.monotonic() + TRIM_AFTER_S
        self._trim_until = self._trim_at + TRIM_FOR_S
        if kind is not None:
            self.report(kind, pair.peer, pair.address, text)

    def _housekeeping(self, now: float) -> None:
        for sock, deadline in list(self._lingering.items()):
            if now > deadline:
                self._unlinger(sock)
        for sock in self.admission.expired(time.monotonic_ns()):
            self._refuse(
                self._pending[sock],
                "408 Request Timeout",
                f"no whole request in {REQUEST_TIMEOUT_S:g} s",
            )
        for pair, is_client in list(self._pairs.values()):
            if is_client and not pair.answered and now - pair.opened > self.answer_timeout_s:
                self.dropped += 1
                self._close(
                    pair,
                    DROPPED,
                    f"dropped: not answered by the server in {self.answer_timeout_s:g} s",
                )
        if self._trim_at is not None and now >= self._trim_at:
            self._trim_at = now + TRIM_AFTER_S if now < self._trim_until else None
            self._trim()
