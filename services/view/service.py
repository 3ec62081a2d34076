"""view shell: the bus, live, over the Foxglove WebSocket protocol (foxglove-sdk).

Every bus topic goes out as it came, JSON with its JSON Schema (schemas/), so that any
field can be plotted; the poses also as ``foxglove.FrameTransforms`` and the RIS, its
pattern on the board and the scenario's link as ``foxglove.SceneUpdate`` (core.py).
All are JSON-encoded channels: Foxglove takes its well-known schemas by name in JSON as
in protobuf. Services log with Python's logging and put no log on the bus, so there is
no ``foxglove.Log`` channel.

Samples are handled in zenoh's thread: a foxglove log only queues the message for each
client (a slow client loses its oldest data, never blocks the bus).
"""

from __future__ import annotations

import json
import threading
from typing import TYPE_CHECKING, Any

from liveris.errors import RunError
from liveris.kernel.declare import ServiceSpec
from liveris.kernel.logs import log
from liveris.kernel.options import BusOptions
from liveris.kernel.service import Received, Service
from schemas import keys
from schemas.messages import RisApplied, RisPose, hex_to_bits
from services.view import core
from services.view.core import ViewConfig

if TYPE_CHECKING:
    import foxglove

NAME = "view"
TOPIC_TRANSFORMS = "view/transforms"
TOPIC_RIS = "view/ris"
TOPIC_LINK = "view/link"
STOP_POLL_S = 0.5


def _foxglove() -> Any:
    """foxglove-sdk, loaded when a view starts, not when its declaration is read: the
    CLI, `liveris up` and `liveris status` read every service's, and need not load a
    second Rust extension for it."""
    import foxglove

    return foxglove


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
        self.link = config.ris.link()
        self._ris_nwu_m = config.ris.preset.ris_target_nwu_m  # until a pose comes
        self._bits: str | None = None
        self._state_lock = threading.Lock()  # the handlers' (Service._lock is the counters')
        self._context = _foxglove().Context()  # its own: two views in one process stay apart
        self._server: Any = None
        self._channels: dict[str, Any] = {}
        self.show_settings(config)

    @property
    def port(self) -> int:
        """The port the server listens on (the one asked for, or the free one taken)."""
        if self._server is None:
            raise RuntimeError(f"{self.name}: server is not running")
        return int(self._server.port)

    def open(self) -> None:
        ctx = self._context
        for key, cls in keys.MESSAGE_OF_KEY.items():
            self._channels[key] = _channel(ctx, key, cls.SCHEMA_NAME, cls.json_schema())
        self._channels[TOPIC_TRANSFORMS] = _channel(
            ctx, TOPIC_TRANSFORMS, core.FRAME_TRANSFORMS, core.FRAME_TRANSFORMS_SCHEMA
        )
        self._channels[TOPIC_RIS] = _channel(
            ctx, TOPIC_RIS, core.SCENE_UPDATE, core.SCENE_UPDATE_SCHEMA
        )
        self._channels[TOPIC_LINK] = _channel(
            ctx, TOPIC_LINK, core.SCENE_UPDATE, core.SCENE_UPDATE_SCHEMA
        )
        try:
            self._server = _foxglove().start_server(
                name=f"liveris {self.bus.namespace or ''}".strip(),
                host=self.config.host,
                port=self.config.port,
                context=ctx,
            )
        except Exception as exc:  # the SDK's own error: a port taken, an address not ours
            raise RunError(
                f"cannot serve on {self.config.host}:{self.config.port}: {exc}"
            ) from None
        log.info("%s: Foxglove WebSocket on ws://%s:%d", self.name, self.config.host, self.port)
        try:
            super().open()
        except BaseException:
            self._stop_server()
            raise

    def declare(self) -> None:
        for key, cls in keys.MESSAGE_OF_KEY.items():
            self.handle_inline(key, cls, self._on_message, policy="fifo", lock=self._state_lock)

    def _on_message(self, item: Received) -> None:
        t_ns = core.own_time_ns(item.msg) or item.t_rx_ns
        self._channels[item.key].log(item.payload, log_time=t_ns)
        tf = core.transforms_of(item.msg)
        if tf is not None:
            self._log(TOPIC_TRANSFORMS, tf, t_ns)
        if isinstance(item.msg, RisPose):
            self._ris_nwu_m = item.msg.position_nwu_m
            link = core.link_scene(self.link.tx_nwu_m, self.link.rx_nwu_m, self._ris_nwu_m, t_ns)
            self._log(TOPIC_LINK, link, t_ns)
        elif isinstance(item.msg, RisApplied):
            try:
                self._bits = hex_to_bits(item.msg.hex, self.geometry.n_elements)
            except ValueError as exc:
                self.malformed(f"{item.key}: {exc}")
                return
            self._log(TOPIC_RIS, core.ris_scene(self.geometry, self._bits, t_ns), t_ns)

    def _log(self, topic: str, obj: dict[str, Any], t_ns: int) -> None:
        self._channels[topic].log(obj, log_time=t_ns)
        self.count_out()

    def run(self) -> None:
        # Nothing to do but serve: the handlers run in zenoh's thread.
        while not self.stop.is_set():
            self.stop.wait(STOP_POLL_S)

    def _stop_server(self) -> None:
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
)
