"""view shell: the bus, live, over the Foxglove WebSocket protocol (foxglove-sdk).

Every bus topic goes out as it came, JSON with its JSON Schema (schemas/), so that any
field can be plotted; beside them what the painter (core.py) draws: the frames as
``foxglove.FrameTransforms``, the RIS and the scenario's link as ``foxglove.SceneUpdate``,
the services' warnings and errors as ``foxglove.Log``, and for the plots the prediction
error, the latency and every service's status numbers. All are JSON-encoded channels:
Foxglove takes its well-known schemas by name in JSON as in protobuf.

Samples are handled in zenoh's thread: a foxglove log only queues the message for each
client, never blocks the bus. The clients connect through the gate (gate.py), which
bounds them in number (in all, from one address, and those whose request has not come
yet) and in the bytes each may fall behind, and closes a client past that; the SDK's
server listens on loopback behind it. The SDK's own log lines are
thinned (``sdk_log``): a client can make it log one per frame it sends. The loop
redraws what the scene throttle held back, says what the log throttles held back, and
asks for the status once a period.
"""

from __future__ import annotations

import functools
import json
import logging
import socket
import threading
import time
from typing import TYPE_CHECKING, Any

import zenoh

from liveris.errors import UsageError
from liveris.kernel.declare import ServiceSpec
from liveris.kernel.extras import require
from liveris.kernel.logs import log
from liveris.kernel.options import BusOptions, os_reason
from liveris.kernel.runner import one_line
from liveris.kernel.service import Received, Service, status_replies
from schemas import keys
from schemas.base import SchemaError
from schemas.messages import LogRecord
from services.view import core
from services.view.core import Drawn, LineThrottle, Painter, Suppressed, ViewConfig
from services.view.gate import CONNECTED, LEFT, Gate

if TYPE_CHECKING:
    import foxglove

NAME = "view"
STOP_POLL_S = 0.5
STATUS_TIMEOUT_S = 2.0  # for the status answers: a loaded service answers late, not never
LIVERIS_PREFIX = keys.ALIVE_PREFIX.split("/")[0] + "/"  # liveris/alive, status, log
MAX_CHANNELS = 256  # a flood of new keys must not grow the server without bound
# Connections the system holds before the gate takes them: a host re-opening hundreds
# at once overflowed 128 whenever the gate's thread waited ~13 ms for the CPU, and a
# connection that finds it full, anyone's, waits 1 s for its SYN to be sent again.
LISTEN_BACKLOG = 1024
CLIENT_LINE_KINDS = 256  # (kind, address) told apart in the clients' lines; the rest share
SDK_HOST = "127.0.0.1"  # the SDK's server, behind the gate
SDK_LOGGER = "foxglove"  # foxglove-sdk's log lines come from loggers under it (pyo3-log)


def _foxglove() -> Any:
    """foxglove-sdk, loaded when a view starts, not when its declaration is read: the
    CLI, `liveris up` and `liveris status` read every service's, and need not load a
    second Rust extension for it. Without it (the ``view`` extra) the view stops in one
    line before its session opens: ViewService() makes the SDK's context first."""
    return require("foxglove")


def _serve_failure(host: str, port: int, text: str) -> str:
    """The SDK's reason a server did not start, naming the flag (options.os_reason)."""
    reason = os_reason(text)
    if "lookup address" in text:
        flag, value, reason = "--host", host, "no such host"
    elif "os error 99" in text:
        flag, value = "--host", host
    elif reason is not None:
        flag, value = "--port", str(port)
    else:
        return f"--host {host} --port {port}: cannot serve Foxglove: {one_line(text)}"
    return f"{flag} {value}: cannot serve Foxglove on {host}:{port}: {reason}"


def _listen(host: str, port: int) -> socket.socket:
    """The socket the clients connect to, or the reason there is none, naming the flag."""
    try:
        family, _, _, _, address = socket.getaddrinfo(
            host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )[0]
    except (socket.gaierror, UnicodeError) as exc:
        raise UsageError(
            _serve_failure(host, port, f"failed to lookup address information: {exc}")
        ) from None
    try:
        return socket.create_server(address, family=family, backlog=LISTEN_BACKLOG)
    except OSError as exc:
        raise UsageError(
            _serve_failure(host, port, f"{exc.strerror or exc} (os error {exc.errno})")
        ) from None


def _client_level(kind: str) -> int:
    """Clients come and go (info); one dropped or refused is a warning, on the bus too."""
    return logging.INFO if kind in (CONNECTED, LEFT) else logging.WARNING


class SdkLog(logging.Handler):
    """foxglove-sdk's log lines, thinned: per logger and level the first few, then a
    count every period (core.LineThrottle), said by the view's loop (``due``). The SDK
    logs an ERROR line for each bad frame a client sends (thousands a second from one
    client), and under ``liveris up`` the log lives on the recordings' disk."""

    def __init__(self) -> None:
        super().__init__()
        self.throttle = LineThrottle(core.LOG_BURST, int(core.LOG_PERIOD_S * 1e9))

    def emit(self, record: logging.LogRecord) -> None:  # under self.lock (Handler.handle)
        try:
            text = record.getMessage()
        except Exception:  # a bad format string is logging's to report, not ours
            text = str(record.msg)
        if self.throttle.admit((record.name, record.levelno), text, time.monotonic_ns()):
            logging.getLogger().handle(record)  # on to the root's handlers, as before

    def due(self) -> list[Suppressed]:
        with self.lock:
            return self.throttle.due(time.monotonic_ns())


@functools.cache
def sdk_log() -> SdkLog:
    """The one SdkLog of the process, between the SDK's loggers and the root's
    handlers (a logger's filter would not see its children's lines)."""
    handler = SdkLog()
    sdk = logging.getLogger(SDK_LOGGER)
    sdk.addHandler(handler)
    sdk.propagate = False
    return handler


def _json_object(payload: bytes) -> bool:
    """A JSON object a browser parses as it is: no NaN or Infinity (Python's extension).
    Text (ris/mode) is for zenoh's tools."""
    try:
        return isinstance(json.loads(payload, parse_constant=_no_constant), dict)
    except (ValueError, RecursionError):  # not JSON, not UTF-8, nested past the limit
        return False


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def _channel(ctx: foxglove.Context, topic: str, name: str, schema: dict[str, Any]) -> Any:
    foxglove = _foxglove()
    return foxglove.Channel(
        topic,
        schema=foxglove.Schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode()),
        message_encoding="json",
        context=ctx,
    )


class ViewService(Service):
    def __init__(self, config: ViewConfig, bus: BusOptions) -> None:
        super().__init__(NAME, bus)
        self.config = config
        self.geometry = config.ris.geometry
        self.painter = Painter(
            self.geometry,
            config.ris.link(),
            config.ris.preset.ris_target_nwu_m,
            max_scene_hz=config.max_scene_hz,
        )
        self._state_lock = threading.Lock()  # the handlers' and the loop's (painter, channels)
        self._context = _foxglove().Context()  # its own: two views in one process stay apart
        self._server: Any = None
        self._gate: Gate | None = None
        self._channels: dict[str, Any] = {}
        self._message_clock: tuple[int, int] | None = None  # (its time, monotonic ns)
        self.too_large = 0  # bus messages over max_message_kib, not sent
        self._sdk_log = sdk_log()
        # the gate's lines of clients come, go, dropped, refused, thinned per address: a
        # host that reconnects or floods must not flood the log, nor hide another's
        self._client_lines = LineThrottle(
            core.LOG_BURST, int(core.LOG_PERIOD_S * 1e9), max_kinds=CLIENT_LINE_KINDS
        )
        self._client_lines_lock = threading.Lock()
        self.add_status(self._clients_status)
        self.show_settings(config)

    @property
    def port(self) -> int:
        """The port the clients connect to (the one asked for, or the free one taken)."""
        if self._gate is None:
            raise RuntimeError(f"{self.name}: server is not running")
        return self._gate.port

    def _clients_status(self) -> dict[str, Any]:
        gate = self._gate
        return {
            "clients": gate.clients if gate else 0,
            "clients_pending": gate.pending if gate else 0,
            "clients_refused": gate.refused if gate else 0,
            "clients_dropped": gate.dropped if gate else 0,
            "client_backlog_bytes": gate.backlog_bytes() if gate else 0,
            "client_backlog_peak_bytes": gate.peak_backlog_bytes if gate else 0,
            "too_large": self.too_large,
            "sdk_log_suppressed": self._sdk_log.throttle.suppressed_total,
        }

    def _client_event(self, kind: str, peer: str, address: str, text: str) -> None:
        """What the gate saw of a client (its thread): logged, thinned per address."""
        line = f"{self.name}: Foxglove client {peer} {text}"
        with self._client_lines_lock:
            logged = self._client_lines.admit((kind, address), line, time.monotonic_ns())
        if logged:
            log.log(_client_level(kind), "%s", line)

    def _channel_for(self, topic: str) -> Any:
        """The channel of a topic, advertised the first time it has something; None past
        MAX_CHANNELS (a flood of log or status names must not grow the server)."""
        channel = self._channels.get(topic)
        if channel is None:
            if len(self._channels) >= MAX_CHANNELS:
                self.refused(f"{topic}: more than {MAX_CHANNELS} topics, not shown")
                return None
            cls = keys.message_of(topic)
            name, schema = (
                (cls.SCHEMA_NAME, cls.json_schema()) if cls is not None else core.schema_of(topic)
            )
            channel = self._channels[topic] = _channel(self._context, topic, name, schema)
        return channel

    def open(self) -> None:
        # The fixed ones from the start, so that a client sees them before data comes.
        for topic in (*keys.MESSAGE_OF_KEY, *core.DRAWN):
            self._channel_for(topic)
        cfg = self.config
        listener = _listen(cfg.host, cfg.port)
        try:
            self._server = _foxglove().start_server(
                name=f"liveris {self.bus.namespace or ''}".strip(),
                host=SDK_HOST,
                port=0,
                context=self._context,
            )
        except Exception as exc:  # the SDK's own error: no loopback, no free port
            listener.close()
            raise UsageError(f"cannot start the Foxglove server: {one_line(str(exc))}") from None
        self._gate = Gate(
            listener,
            (SDK_HOST, int(self._server.port)),
            max_clients=cfg.max_clients,
            max_clients_per_address=cfg.max_clients_per_address,
            max_backlog_bytes=cfg.max_client_backlog_bytes,
            report=self._client_event,
        )
        self._gate.start()
        log.info(
            "%s: Foxglove WebSocket on ws://%s:%d (at most %d clients, %d from one address, "
            "each at most %d MiB behind)",
            self.name,
            cfg.host,
            self.port,
            cfg.max_clients,
            min(cfg.max_clients, cfg.max_clients_per_address),
            cfg.max_client_backlog_mib,
        )
        try:
            super().open()
        except BaseException:
            self._stop_server()
            raise

    def declare(self) -> None:
        # One subscription to everything, dispatched here: one delivery per sample (a
        # subscription per key beside a catch-all took each sample twice, and the view's
        # CPU is what a shared host's flight loses).
        self.handle_inline("**", None, self._on_any, policy="fifo", lock=self._state_lock)

    def _on_any(self, item: Received) -> None:
        key = item.key
        cls = keys.message_of(key)
        if cls is not None:
            self.count_in()
            try:
                msg = cls.decode(item.payload)
            except SchemaError as exc:
                self.malformed(f"{key}: {exc}")
                return
            if isinstance(msg, LogRecord) and msg.service != keys.log_service(key):
                self.malformed(f"{key}: a log record of {msg.service!r}, not of its key's")
                return
            self._on_message(Received(key, item.payload, item.t_rx_ns, msg))
            return
        if key.startswith(LIVERIS_PREFIX):
            return  # the services' liveliness and status
        if not self._small(key, item.payload):
            return
        if not _json_object(item.payload):
            return  # Foxglove takes JSON (each sample: a key carries what it likes)
        channel = self._channels.get(key)
        if channel is None:
            if len(self._channels) >= MAX_CHANNELS:
                self.refused(f"{key}: more than {MAX_CHANNELS} topics, not shown")
                return
            channel = self._channels[key] = _foxglove().Channel(
                key, schema=None, message_encoding="json", context=self._context
            )
        channel.log(item.payload, log_time=item.t_rx_ns)

    def _small(self, key: str, payload: bytes) -> bool:
        """Whether a message is small enough to send: a larger one is counted."""
        if len(payload) <= self.config.max_message_bytes:
            return True
        self.too_large += 1
        self.refused(
            f"{key}: {len(payload)} bytes, more than --max-message-kib "
            f"{self.config.max_message_kib}: not shown"
        )
        return False

    def _on_message(self, item: Received) -> None:
        t_ns = core.own_time_ns(item.msg) or item.t_rx_ns
        self._message_clock = (t_ns, time.monotonic_ns())
        raw = self._channel_for(item.key)
        if raw is not None and self._small(item.key, item.payload):
            raw.log(item.payload, log_time=t_ns)  # drawn all the same: what it draws is small
        refused = self.painter.refused
        self._send(self.painter.take(item.msg, t_ns))
        if self.painter.refused != refused:
            self.malformed(f"{item.key}: pattern of the wrong length for this RIS")

    def _send(self, drawn: list[Drawn]) -> None:
        for d in drawn:
            channel = self._channel_for(d.topic)
            if channel is not None:
                channel.log(d.obj, log_time=d.t_ns)
            self.count_out()

    def run(self) -> None:
        # The handlers run in zenoh's thread; this loop redraws held-back scenes (on
        # the bus's clock: the messages' times are this host's), and its own thread
        # asks for the status, whose answers take up to their timeout to gather.
        poller = None
        if self.config.status_period_s:
            poller = threading.Thread(target=self._status_loop, name="view-status", daemon=True)
            poller.start()
        tick_s = min(STOP_POLL_S, 1.0 / self.config.max_scene_hz)
        while not self.stop.wait(tick_s):
            self._locked(self._flush)
            self._say_suppressed()
        if poller is not None:
            poller.join(timeout=STATUS_TIMEOUT_S + 1)

    def _say_suppressed(self) -> None:
        """The counts of the log lines the throttles held back, once a period each."""
        for s in self._sdk_log.due():
            name, level = s.kind if isinstance(s.kind, tuple) else ("foxglove", logging.WARNING)
            log.log(
                max(level, logging.INFO),
                "%s: foxglove-sdk: %d more %s lines of %s in %.0f s, not logged; the first: %s",
                self.name,
                s.count,
                logging.getLevelName(level),
                name,
                s.period_ns / 1e9,
                s.example[:200],
            )
        with self._client_lines_lock:
            due = self._client_lines.due(time.monotonic_ns())
        for s in due:
            if isinstance(s.kind, tuple):  # (kind, address)
                level, what = _client_level(s.kind[0]), f"{s.kind[0]} from {s.kind[1]}"
            else:  # past CLIENT_LINE_KINDS: all the others in one count
                level, what = logging.WARNING, "of further addresses"
            log.log(
                level,
                "%s: %d more lines of Foxglove clients %s in %.0f s, not logged; the first: %s",
                self.name,
                s.count,
                what,
                s.period_ns / 1e9,
                s.example.removeprefix(f"{self.name}: ")[:200],
            )

    def _flush(self) -> None:
        """What the throttle held, on the messages' own clock: the last message's time
        plus what has passed since it came. Not this host's clock, which a Pi's may be
        seconds from: the last pattern would wait for the difference."""
        if self._message_clock is not None:
            t_ns, at_ns = self._message_clock
            self._send(self.painter.flush(t_ns + time.monotonic_ns() - at_ns))

    def _status_loop(self) -> None:
        period_s = self.config.status_period_s
        while not self.stop.is_set():
            t0 = time.monotonic()
            try:
                self._poll_status(STATUS_TIMEOUT_S)
            except Exception as exc:  # the plots' thread must outlive any answer
                self.error(f"status poll failed: {type(exc).__name__}: {exc}")
            self.stop.wait(max(0.0, period_s - (time.monotonic() - t0)))

    def _poll_status(self, timeout_s: float) -> None:
        """Each service's answer on its own, as the judge took it (status_replies): a
        reply that is no status is counted, a service answered twice (two nodes under
        one name) is refused and neither answer plotted, the others are plotted."""
        try:
            answers = status_replies(self.session, self.bus, timeout_s)
        except (RuntimeError, zenoh.ZError) as exc:  # closing
            if not self.stop.is_set():
                self.error(f"status query failed: {exc}")
            return
        for key, why in sorted(answers.skipped.items()):
            self.malformed(f"{key}: status answer {why}")
        for name, conflict in sorted(answers.conflicts.items()):
            origins = "; ".join(a.origin() for a in conflict)
            self.refused(f"{name}: {len(conflict)} status answers ({origins}), none plotted")
        statuses = list(answers.one.values())
        self._locked(lambda: self._send(self.painter.status(statuses, time.time_ns())))

    def _locked(self, fn: Any) -> None:
        # Through the handlers' group: a sample that waited meanwhile is handled after.
        self.serialised(self._state_lock).run(fn)

    def _stop_server(self) -> None:
        gate, self._gate = self._gate, None
        if gate is not None:
            gate.stop()
        server, self._server = self._server, None
        if server is not None:
            server.stop()

    def close(self) -> None:
        super().close()
        self._stop_server()
        for channel in self._channels.values():
            channel.close()
        self._channels.clear()


SPEC = ServiceSpec(
    verb=NAME,
    summary="the bus, live, in Foxglove (WebSocket, default ws://127.0.0.1:8765)",
    settings=ViewConfig,
    table=NAME,
    publishes=(),
    subscribes=(),  # whatever there is, nothing it needs
    make=ViewService,
    without=frozenset({"--solver", "--carrier-hz"}),  # it draws the RIS, it solves nothing
    nice=10,  # it must never slow the critical path on a host they share (BENCHMARKS.md)
)
