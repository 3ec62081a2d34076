"""Bus options: how a process joins the Zenoh bus (mode, endpoints, namespace,
credentials), read from the command line over the ``[zenoh]`` table of the config file."""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import ipaddress
import json
import re
import socket
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Literal

import zenoh

from liveris.errors import UsageError
from liveris.kernel.config import HOST_NAME, printable
from liveris.kernel.logs import log, zenoh_error_text

# Where a peer listens unless told: zenoh's own default is every interface, and a peer
# that anyone on the network could connect to takes their puts past any router's access
# control. On loopback, peers on one host link to each other directly (the short path
# the critical path wants). See peer_listen_default for peers on two hosts.
PEER_LISTEN_DEFAULT = ("tcp/127.0.0.1:0",)


def peer_listen_default(connect: Iterable[str]) -> tuple[str, ...]:
    """Loopback, and for each router on another host the local address this host reaches
    it by. A zenoh router never forwards between two peers: peers on loopback alone, on
    the Pi and on the laptop, never linked, and a recorder on the laptop received
    nothing. The address faces the router's network, whose members may join the bus
    through the router anyway (docs/security.md)."""
    out = list(PEER_LISTEN_DEFAULT)
    for endpoint in connect:
        local = _local_address_towards(endpoint)
        if local == "":
            log.warning(
                "no local address towards %s: listening on loopback only, so peers on "
                "other hosts cannot link to this one (--listen says where)",
                endpoint,
            )
        elif local is not None:
            listen = f"tcp/[{local}]:0" if ":" in local else f"tcp/{local}:0"
            if listen not in out:
                out.append(listen)
    return tuple(out)


def _local_address_towards(endpoint: str) -> str | None:
    """This host's address on the route to an endpoint's host (any of zenoh's IP
    protocols: tcp, udp, tls, quic, ws); None for a loopback one, "" when there is
    none to be found (a name that does not resolve, no route)."""
    proto, _, rest = endpoint.partition("/")
    if proto not in ("tcp", "udp", "tls", "quic", "ws") or not rest:
        return None
    rest = rest.split("#", 1)[0].split("?", 1)[0]
    host, _, port = rest.rpartition(":")
    host = host.strip("[]")
    try:
        family, _, _, _, address = socket.getaddrinfo(host, int(port), type=socket.SOCK_DGRAM)[0]
        if _loopback(address[0]):
            return None
        with socket.socket(family, socket.SOCK_DGRAM) as probe:
            probe.connect(address)  # a UDP connect sends nothing: it only picks the route
            local = probe.getsockname()[0]
    except (OSError, ValueError, IndexError):
        return ""
    if _loopback(local) or local.split("%")[0] == address[0].split("%")[0]:
        return None  # the router is this host (named by its own address)
    if ipaddress.ip_address(local.split("%")[0]).is_link_local:
        return ""  # a listener needs the scope zenoh's endpoint cannot carry here
    return local


def _loopback(address: str) -> bool:
    ip = ipaddress.ip_address(address.split("%")[0])
    mapped = getattr(ip, "ipv4_mapped", None)
    return ip.is_loopback or (mapped is not None and mapped.is_loopback)


_NAMESPACE = re.compile(r"[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*")

# The link protocols of the zenoh build installed (eclipse-zenoh 1.x from PyPI): its
# serial, unixpipe and vsock links are left out of that build, and an endpoint of
# theirs only failed when the session opened. The IP ones take HOST:PORT.
IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
PROTOCOLS = (*IP_PROTOCOLS, "unixsock-stream")


def endpoint_problem(endpoint: str, listen: bool = False) -> str | None:
    """What is wrong with a zenoh endpoint, ``PROTO/ADDRESS[?METADATA][#CONFIG]``, or
    None. Checked before the session opens: zenoh said "invalid port value" without
    naming the endpoint, or a peer went on retrying a port that cannot exist. A listener
    may take port 0 (any free one); a connection needs a port."""
    proto, sep, rest = endpoint.partition("/")
    address = rest.split("#", 1)[0].split("?", 1)[0]
    if proto.endswith(":") and rest.startswith("/"):  # tcp://host:port, as a URL
        return f"not a URL: did you mean {proto[:-1]}/{rest.lstrip('/')}?"
    if not sep or not proto or not address or any(c.isspace() for c in endpoint):
        guess = f"tcp/{endpoint}" if _host_port_problem(endpoint, listen) is None else None
        hint = f": did you mean {guess}?" if guess else ", e.g. tcp/127.0.0.1:7447"
        return f"not a zenoh endpoint (PROTO/ADDRESS){hint}"
    if proto in ("serial", "unixpipe", "vsock"):
        return f"this zenoh build has no {proto} links (it has {', '.join(PROTOCOLS)})"
    if proto not in PROTOCOLS:
        close = difflib.get_close_matches(proto, PROTOCOLS, n=1)
        hint = f"did you mean {close[0]}/{rest}?" if close else f"known: {', '.join(PROTOCOLS)}"
        return f"unknown protocol {proto!r}: {hint}"
    if proto in IP_PROTOCOLS:
        return _host_port_problem(address, listen, proto)
    return None


def _host_port_problem(address: str, listen: bool, proto: str = "tcp") -> str | None:
    host, sep, port = address.rpartition(":")
    if not sep or not host:
        return "expected HOST:PORT"
    if host.startswith("["):
        ip = host[1:-1].split("%", 1)[0] if host.endswith("]") else ""
        try:
            if ipaddress.ip_address(ip).version != 6:
                raise ValueError
        except ValueError:
            return f"not an IPv6 address in brackets: {host[:60]!r}"
    elif ":" in host:  # an IPv6 address and a port cannot be told apart unbracketed
        return f"an IPv6 address goes in brackets: did you mean {proto}/[{host}]:{port}?"
    elif not HOST_NAME.fullmatch(host):
        return f"not a host name or address: {host[:60]!r}"
    lowest = 0 if listen else 1
    if not (port.isascii() and port.isdigit() and lowest <= int(port) <= 65535):
        any_free = " (0: any free one)" if listen else ""
        return f"the port must be {lowest} to 65535{any_free}, got {port[:20]!r}"
    return None


@dataclass(frozen=True, slots=True)
class BusOptions:
    """How a process joins the bus (the common command-line options)."""

    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    mode: str = "peer"
    namespace: str = ""
    # None: on only without an endpoint to connect to. Peers find each other through
    # a router they are given; scouting as well would have them connect out to any peer
    # that announces itself on the LAN (one that did had its pattern latched).
    multicast_scouting: bool | None = None
    # zenoh's low-latency unicast transport (no batching, no QoS lanes); every node
    # on a link must agree, router included.
    low_latency: bool = False
    # user/password authentication against a router (deploy/zenoh/router-secure.json5)
    user: str | None = None
    password: str | None = None
    # Where connect and listen were given, for the errors: their flags, or the [zenoh]
    # table's keys for endpoints from a config file.
    named: tuple[str, str] = dataclasses.field(default=("--connect", "--listen"), compare=False)

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client", "router"):
            raise ValueError(f"zenoh.mode: must be peer, client or router, got {self.mode!r}")
        if self.namespace.startswith("/") or self.namespace.endswith("/"):
            raise ValueError("zenoh.namespace: no leading or trailing '/'")
        # A namespace is a plain prefix: with a wildcard a service would publish on,
        # and listen to, every rig's keys; zenoh refuses other odd ones only later.
        if self.namespace and not _NAMESPACE.fullmatch(self.namespace):
            raise ValueError(
                f"zenoh.namespace: letters, digits and - _ . chunks between '/', "
                f"got {self.namespace[:40]!r}"
            )
        for name, endpoints, listen in (
            (self.named[0], self.connect, False),
            (self.named[1], self.listen, True),
        ):
            for e in endpoints:
                if (problem := endpoint_problem(e, listen)) is not None:
                    raise ValueError(f"{name} {printable(e)}: {problem}")
        if self.mode == "client" and not self.connect:
            raise ValueError("zenoh.mode: client needs at least one --connect endpoint")
        if self.low_latency and self.mode == "peer":
            # Peers that link to each other left the mesh with dead links in zenoh's
            # low-latency transport (bench/pipeline.py: 1 run in 3 to 8 carried nothing).
            raise ValueError("zenoh.low_latency: needs mode client (peers lose links with it)")
        if self.user is not None and self.mode == "peer":
            # Peers link to each other directly: past the router's access control, and
            # with a password (peers keep no dictionary) nothing reaches them at all.
            raise ValueError(
                "zenoh.mode: with authentication a service must be a client of the router, "
                "not a peer"
            )

    @property
    def scouts(self) -> bool:
        """Whether this session looks for others by multicast."""
        return not self.connect if self.multicast_scouting is None else self.multicast_scouting

    def key(self, key: str) -> str:
        return f"{self.namespace}/{key}" if self.namespace else key

    def strip(self, key: str) -> str:
        prefix = f"{self.namespace}/" if self.namespace else ""
        return key[len(prefix) :] if prefix and key.startswith(prefix) else key

    def zenoh_config(self) -> zenoh.Config:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        listen = self.listen or (peer_listen_default(self.connect) if self.mode == "peer" else ())
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.scouts))
        if self.connect:
            # A restarted router is rejoined within a second: zenoh's default back-off
            # grows to 4 s, longer than a flight can wait for its link.
            conf.insert_json5(
                "connect/retry",
                json.dumps(
                    {"period_init_ms": 200, "period_max_ms": 1000, "period_increase_factor": 1.5}
                ),
            )
        if self.mode == "router" and self.user is None:
            # Its sessions, read-only: a peer that joins waits until it is linked to
            # every peer listed there before its first sample (liveris.kernel.links).
            conf.insert_json5(
                "adminspace", json.dumps({"enabled": True, "permissions": {"read": True}})
            )
        if self.user is not None:
            conf.insert_json5("transport/auth/usrpwd/user", json.dumps(self.user))
            conf.insert_json5("transport/auth/usrpwd/password", json.dumps(self.password or ""))
        if self.low_latency:
            conf.insert_json5("transport/unicast/lowlatency", "true")
            conf.insert_json5("transport/unicast/qos/enabled", "false")
        return conf

    def listening(self) -> tuple[str, ...]:
        """The endpoints the session listens on (given, or a peer's default)."""
        if self.listen:
            return self.listen
        return peer_listen_default(self.connect) if self.mode == "peer" else ()

    def open(self, conf: zenoh.Config | None = None) -> zenoh.Session:
        """The zenoh session (of ``conf``, by default these options' own): a failure
        is one line naming the endpoint and its flag, not zenoh's text with its
        build's source paths (a port in use, a router not there)."""
        try:
            return zenoh.open(self.zenoh_config() if conf is None else conf)
        except zenoh.ZError as exc:
            raise UsageError(self.open_failure(zenoh_error_text(exc))) from None

    def open_failure(self, text: str) -> str:
        """zenoh's reason a session did not open, as the user's endpoint and flag."""
        if "listener" in text or "bind" in text.lower():
            what, endpoints, verb = self.named[1], self.listening(), "cannot listen"
        elif "Unable to connect" in text:
            what, endpoints, verb = self.named[0], self.connect, "cannot connect"
        else:
            return f"cannot open the zenoh session: {text}"
        named = [e for e in endpoints if _mentions(text, e)] or list(endpoints)
        reason = os_reason(text)
        if verb == "cannot connect":
            # zenoh says the same of a router that refused the credentials
            # and of one whose authentication wants what was not given
            reason = "nothing answers there (is the router running? does it want a password?)"
            if self.user is not None:
                reason = f"no router answers there, or it refused the password of {self.user!r}"
        return f"{what} {printable(', '.join(named))}: {verb}: {reason or text}"


# The socket errors zenoh passes on, in the words of the user's setting.
_OS_REASONS = {
    "os error 98": "address in use (another router or service on that port?)",
    "os error 99": "not an address of this host",
    "os error 13": "permission denied (a port below 1024 needs privileges)",
    "Missing TLS": "no TLS certificate and key configured",
}


def os_reason(text: str) -> str | None:
    """The socket error in a library's text (zenoh's, foxglove-sdk's), in the words of a
    user's setting."""
    return next((r for k, r in _OS_REASONS.items() if k in text), None)


def _mentions(text: str, endpoint: str) -> bool:
    """Whether zenoh's error names this endpoint (or its address, as it may)."""
    address = endpoint.partition("/")[2].split("#", 1)[0].split("?", 1)[0]
    return any(re.search(re.escape(a) + r"(?![\w.])", text) for a in (endpoint, address) if a)


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("bus")
    g.add_argument("--config", help="TOML configuration file")
    g.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    g.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint to listen on (repeatable)",
    )
    g.add_argument(
        "--mode",
        choices=("peer", "client"),
        default=None,
        help="zenoh session mode (default peer; client with a password_file)",
    )
    g.add_argument("--namespace", default=None, help="prefix of every key expression")
    g.add_argument(
        "--no-multicast-scouting",
        action="store_true",
        help="do not look for peers by multicast (the default with --connect; "
        "[zenoh] multicast_scouting = true turns it on)",
    )
    g.add_argument(
        "--low-latency",
        action="store_true",
        help="zenoh's low-latency transport (clients only; the router needs it too)",
    )


@dataclass(frozen=True, slots=True)
class ZenohTable:
    """The [zenoh] table of a config file, as written (the command line goes over it)."""

    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    # a service is a peer or a client; only `liveris router` is a router
    mode: Literal["peer", "client"] | None = None
    namespace: str = ""
    multicast_scouting: bool | None = None
    low_latency: bool = False
    user: str | None = None
    password_file: str | None = None


def bus_options(
    args: argparse.Namespace,
    doc: dict[str, Any],
    service: str = "",
    client_with_router: bool = False,
) -> BusOptions:
    """Command line over the [zenoh] table of the config file over defaults. With a
    ``password_file`` the zenoh user defaults to the service's name, and "{service}" in
    the path is replaced by it, so one file serves every service on a host; the mode
    then defaults to client, as authentication and access control live in the router.
    ``client_with_router``: given a router (``connect``) and no mode, a client (a tool
    that asks the router, and scouts nothing)."""
    from liveris.kernel.config import ConfigError, build, section

    z = build(ZenohTable, dict(section(doc, "zenoh")), "zenoh")  # types checked, one line
    scouting = z.multicast_scouting
    user = z.user or (service if z.password_file else None)
    connect = tuple(args.connect or z.connect)
    client_by_default = user is not None or (client_with_router and bool(connect))
    try:
        return BusOptions(
            named=(
                "zenoh.connect" if z.connect and not args.connect else "--connect",
                "zenoh.listen" if z.listen and not args.listen else "--listen",
            ),
            connect=connect,
            listen=tuple(args.listen or z.listen),
            mode=args.mode or z.mode or ("client" if client_by_default else "peer"),
            namespace=args.namespace if args.namespace is not None else z.namespace,
            multicast_scouting=False if args.no_multicast_scouting else scouting,
            low_latency=args.low_latency or z.low_latency,
            user=user,
            password=_read_password(z.password_file, service),
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _read_password(path: str | None, service: str) -> str | None:
    """Passwords live in their own file (mode 600), never in the config or the command."""
    from liveris.kernel.config import ConfigError

    if path is None:
        return None
    path = path.replace("{service}", service)
    try:
        with open(path, encoding="utf-8") as f:
            return f.read(4096).strip()
    except OSError as exc:
        raise ConfigError(f"zenoh.password_file: cannot read {path} ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"zenoh.password_file: {path} is not UTF-8 text") from None
