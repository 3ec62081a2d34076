"""``liveris router``: a zenoh router (zenoh-python in router mode), where the peers
and clients of a rig meet (docs/deployment.md); the compose file's eclipse/zenoh router
as a process of its own (``liveris up``).

Its bus is its own flags', or a zenoh configuration file (``--zenoh-config``: the
secure router's authentication and access control, deploy/zenoh/router-secure.json5),
not the ``[zenoh]`` table of a service. It is the bus, not a service on it: no
liveliness token, status or log of its own, so ``liveris status`` lists the services
alone."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any

from liveris.errors import UsageError
from liveris.kernel.config import is_file
from liveris.kernel.declare import ServiceSpec, setting
from liveris.kernel.inbox import wait_until_set
from liveris.kernel.logs import log, zenoh_error_text
from liveris.kernel.options import BusOptions
from liveris.kernel.service import Service

DEFAULT_LISTEN = ("tcp/0.0.0.0:7447",)


@dataclass(frozen=True, slots=True)
class RouterSettings:
    listen: tuple[str, ...] = setting(
        (), metavar="ENDPOINT", append=True, help=f"default {DEFAULT_LISTEN[0]} (repeatable)"
    )
    connect: tuple[str, ...] = setting(
        (), metavar="ENDPOINT", append=True, help="another router to join (repeatable)"
    )
    multicast_scouting: bool = setting(
        True, flag="--no-multicast-scouting", help="do not look for peers by multicast"
    )
    low_latency: bool = setting(False, help="zenoh's low-latency transport")
    zenoh_config: str | None = setting(
        None,
        help="a zenoh json5 configuration (e.g. deploy/zenoh/router-secure.json5 with "
        "authentication and access control)",
    )


def router_bus(settings: RouterSettings) -> BusOptions:
    """The router's bus options from its flags, and with ``--zenoh-config`` the listen
    endpoints of that file; the file read as the router will read it and every
    endpoint checked, so that a bad one is one line before anything opens (``liveris
    up`` checks them so before it starts anything)."""
    try:
        options = BusOptions(
            connect=settings.connect,
            listen=settings.listen or DEFAULT_LISTEN,
            mode="router",
            multicast_scouting=settings.multicast_scouting,
            low_latency=settings.low_latency,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if settings.zenoh_config:
        conf = config_file(settings.zenoh_config)
        if not settings.listen:  # its endpoints checked, and named in a failure, as the file's
            options = _file_listen(options, conf, settings.zenoh_config)
    return options


def _file_listen(options: BusOptions, conf: Any, path: str) -> BusOptions:
    """The router's options with the listen endpoints of its zenoh configuration file."""
    listen = json.loads(conf.get_json("listen/endpoints"))
    if not (isinstance(listen, list) and all(isinstance(e, str) for e in listen)):
        return options  # per-mode endpoints: zenoh's own error names them
    named = (options.named[0], f"--zenoh-config {path}: listen")
    try:
        return dataclasses.replace(options, listen=tuple(listen), named=named)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def config_file(path: str) -> Any:
    """A router's zenoh configuration file (a zenoh.Config), read as zenoh reads it."""
    import zenoh

    if not is_file(path):
        raise UsageError(f"--zenoh-config {path}: no such file")
    try:
        return zenoh.Config.from_file(path)
    except Exception as exc:  # zenoh reports parse errors as its own exception type
        raise UsageError(f"--zenoh-config {path}: {zenoh_error_text(exc)}") from None


class Router(Service):
    """A session in router mode, open until stopped; nothing declared on it."""

    def __init__(self, settings: RouterSettings, bus: BusOptions) -> None:
        super().__init__("router", bus)
        self.settings = settings

    def open(self) -> None:
        path = self.settings.zenoh_config
        conf = self.bus.zenoh_config()
        if path:  # a full zenoh configuration (auth, access control): the file decides
            conf = config_file(path)
            if self.settings.listen:
                conf.insert_json5("listen/endpoints", json.dumps(list(self.settings.listen)))
        self._session = self.bus.open(conf)  # a failure is one line naming the endpoint
        log.info("router %s up (%s)", self._session.zid(), path or ", ".join(self.bus.listen))

    def run(self) -> None:
        wait_until_set(self.stop)


SPEC = ServiceSpec(
    verb="router",
    summary="a Zenoh router (zenoh-python in router mode)",
    settings=RouterSettings,
    table=None,
    publishes=(),
    subscribes=(),
    make=Router,
    own_bus=router_bus,
)
