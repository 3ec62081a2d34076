"""A minimal client of the Foxglove WebSocket protocol, on the standard library: the
RFC 6455 handshake and framing, the ``advertise`` and ``subscribe`` ops and the binary
message frames (opcode 1, subscription id uint32 LE, log time uint64 LE, payload). No
websockets package: nothing the project installs brings one."""

from __future__ import annotations

import base64
import json
import os
import re
import socket
import struct
import time
from dataclasses import dataclass
from typing import Any

# Offered in this order: foxglove-sdk 0.30 accepts only foxglove.sdk.v1 (a handshake
# offering foxglove.websocket.v1 alone is answered 400), older servers the other.
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
OP_TEXT, OP_BINARY, OP_CLOSE, OP_PING = 0x1, 0x2, 0x8, 0x9
MESSAGE_DATA = 0x01  # the server's binary opcode for a message on a subscription
UNKNOWN_CHANNEL = re.compile(r"Unknown channel ID: (\d+)")  # foxglove-sdk's status text


@dataclass(frozen=True, slots=True)
class MessageData:
    subscription_id: int
    log_time_ns: int
    payload: bytes


class FoxgloveClient:
    """``rcvbuf_bytes``: the socket's receive buffer, set before it connects, so that a
    client that stops reading is soon behind (after the connection the system has
    offered the server a larger window already). ``source``: the local address it
    connects from (IPv4)."""

    def __init__(
        self,
        host: str,
        port: int,
        timeout_s: float = 5.0,
        rcvbuf_bytes: int | None = None,
        source: str | None = None,
    ) -> None:
        if rcvbuf_bytes is None and source is None:
            self.sock = socket.create_connection((host, port), timeout=timeout_s)
        else:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            if rcvbuf_bytes is not None:
                self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
            self.sock.settimeout(timeout_s)
            try:
                if source is not None:
                    self.sock.bind((source, 0))
                self.sock.connect((host, port))
            except OSError:
                self.sock.close()
                raise
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                f"Sec-WebSocket-Version: 13\r\n"
                f"Sec-WebSocket-Protocol: {', '.join(SUBPROTOCOLS)}\r\n\r\n"
            ).encode()
        )
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(1)
            if not chunk:
                raise ConnectionError("closed during the handshake")
            head += chunk
        status = head.split(b"\r\n", 1)[0]
        if b" 101 " not in status:
            raise ConnectionError(f"handshake refused: {status!r}")
        self.subprotocol = next(
            (
                line.split(b":", 1)[1].strip().decode()
                for line in head.split(b"\r\n")
                if line.lower().startswith(b"sec-websocket-protocol:")
            ),
            None,
        )
        self.channels: dict[int, dict[str, Any]] = {}  # advertised, by channel id
        self._next_sub = 1  # subscription ids are the client's, unique per connection
        self._pending = bytearray()  # read, not yet a whole frame
        self._subscriptions: dict[int, int] = {}  # subscription id -> channel id

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> FoxgloveClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _fill(self, n: int) -> None:
        """At least n bytes in the pending buffer (a timeout leaves what came in it)."""
        while len(self._pending) < n:
            chunk = self.sock.recv(max(1 << 16, n - len(self._pending)))
            if not chunk:
                raise ConnectionError("closed by the server")
            self._pending += chunk

    def _frame(self) -> tuple[int, bytes]:
        """One whole message: (opcode, payload), continuation frames joined. Taken from
        the pending bytes only once whole: a deadline that falls inside a frame loses
        nothing, the next call reads it from its start."""
        buf, pos, opcode, data = self._pending, 0, -1, b""
        while True:
            self._fill(pos + 2)
            b0, b1 = buf[pos], buf[pos + 1]
            pos += 2
            n = b1 & 0x7F
            if n in (126, 127):
                size = 2 if n == 126 else 8
                self._fill(pos + size)
                n = int.from_bytes(buf[pos : pos + size], "big")
                pos += size
            mask = b""
            if b1 & 0x80:
                self._fill(pos + 4)
                mask = bytes(buf[pos : pos + 4])
                pos += 4
            self._fill(pos + n)
            body = bytes(buf[pos : pos + n])
            pos += n
            if mask:
                body = bytes(c ^ mask[i % 4] for i, c in enumerate(body))
            if b0 & 0x0F:
                opcode = b0 & 0x0F
            data += body
            if b0 & 0x80:
                del buf[:pos]
                return opcode, data

    def send_json(self, obj: dict[str, Any]) -> None:
        body = json.dumps(obj).encode()
        mask = os.urandom(4)  # a client's frames are masked (RFC 6455, 5.3)
        n = len(body)
        head = bytes([0x80 | OP_TEXT])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 1 << 16:
            head += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack(">Q", n)
        self.sock.sendall(head + mask + bytes(c ^ mask[i % 4] for i, c in enumerate(body)))

    def receive(self, deadline: float) -> dict[str, Any] | MessageData:
        """The next op (a JSON object) or message frame, before the monotonic deadline."""
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("nothing from the server before the deadline")
            self.sock.settimeout(left)
            opcode, data = self._frame()
            if opcode == OP_TEXT:
                op = json.loads(data)
                if op.get("op") == "advertise":
                    self.channels.update({c["id"]: c for c in op["channels"]})
                unknown = UNKNOWN_CHANNEL.fullmatch(str(op.get("message", "")))
                if op.get("op") == "status" and unknown:
                    self._subscribe_again(int(unknown[1]))
                return op
            if opcode == OP_BINARY and data[0] == MESSAGE_DATA:
                sub_id, t_ns = struct.unpack_from("<IQ", data, 1)
                return MessageData(sub_id, t_ns, data[13:])
            if opcode == OP_CLOSE:
                raise ConnectionError("closed by the server")
            # pings (answered by nobody: tests are short) and other binary ops: skipped

    def channel_of(self, topic: str) -> dict[str, Any]:
        return next(c for c in self.channels.values() if c["topic"] == topic)

    def subscribe(self, topics: list[str]) -> dict[int, str]:
        """Subscribe to advertised topics; returns subscription id -> topic."""
        subs = {self._next_sub + i: t for i, t in enumerate(topics)}
        self._next_sub += len(topics)
        wanted = {i: self.channel_of(t)["id"] for i, t in subs.items()}
        self._subscriptions.update(wanted)
        self._send_subscribe(wanted)
        return subs

    def _send_subscribe(self, subs: dict[int, int]) -> None:
        self.send_json(
            {
                "op": "subscribe",
                "subscriptions": [{"id": i, "channelId": c} for i, c in subs.items()],
            }
        )

    def _subscribe_again(self, channel_id: int) -> None:
        """foxglove-sdk 0.30 queues a channel's advertisement to a client before it
        records the channel as the client's: a subscription that comes in between is
        answered "Unknown channel ID" and dropped (a flake of these tests, 1 in 8 runs
        of one). The channel was advertised, so it is asked for again."""
        again = {i: c for i, c in self._subscriptions.items() if c == channel_id}
        if again and channel_id in self.channels:
            self._send_subscribe(again)
