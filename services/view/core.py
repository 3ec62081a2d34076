"""view core: bus messages as Foxglove's well-known schemas, as plain JSON objects
(docs/foxglove.md).

Pure: no zenoh, no foxglove. The objects are the JSON encoding of Foxglove's schemas
(``foxglove.FrameTransforms``, ``foxglove.SceneUpdate``; times as ``{sec, nsec}``,
quaternions ``{x, y, z, w}``), which Foxglove renders as it renders the SDK's protobuf
ones. Plain dicts rather than ``foxglove.messages`` objects: those encode to protobuf
only, so what the service sends could not be read back without a protobuf decoder,
and this core could not be tested against numbers without the SDK.

Frames (docs/frames.md): ``world`` is NWU, the motion capture's; each body frame is
FLU at its origin. The flight controller's NED/FRD state is turned over by
T = diag(1, -1, -1): position ``(x, -y, -z)``, ZYX angles ``(roll, -pitch, -yaw)``.
"""

from __future__ import annotations

import bisect
import ipaddress
import math
from collections import deque
from dataclasses import dataclass
from typing import Any, NamedTuple

from liveris.kernel.declare import setting, table
from liveris.kernel.frames import V3, euler_ned_to_nwu, euler_zyx_to_quat, ned_to_nwu
from liveris.kernel.ris import Link, RisGeometry, RisSettings
from schemas.base import Message, stamp_of
from schemas.messages import (
    SERVICE_NAME_RE,
    LogRecord,
    McsPose,
    RisApplied,
    RisPose,
    UavState,
    hex_to_bits,
)

WORLD = "world"  # NWU, the motion capture's frame
UAV_EKF = "uav_ekf"  # the body as the EKF has it (uav/state), FLU
RIS_PRED = "ris_pred"  # the RIS centre as predicted (ris/pose_pred), FLU
RIS_TRUTH = "ris_truth"  # the RIS centre as captured (mcs/pose), FLU

FRAME_TRANSFORMS = "foxglove.FrameTransforms"
SCENE_UPDATE = "foxglove.SceneUpdate"
LOG = "foxglove.Log"

# What the view draws, beside the bus's own topics (which go out as they came).
TOPIC_TRANSFORMS = "view/transforms"
TOPIC_RIS = "view/ris"
TOPIC_LINK = "view/link"
TOPIC_LOG = "view/log"
TOPIC_PRED_ERROR = "view/pred_error"
TOPIC_LATENCY = "view/latency"
STATUS_TOPIC_PREFIX = "view/status"  # view/status/<service>, one per service that answers
PRED_ERROR = "liveris.view.PredError"
LATENCY = "liveris.view.Latency"
STATUS = "liveris.view.Status"

# Scenes are redrawn at most this often: a pattern comes at up to 100 Hz (the driver's
# cap), a pose at 50 Hz, faster than any screen needs and 120 cubes each.
MAX_SCENE_HZ = 20.0
# Truth samples further apart than this are a gap: no error is read across one.
MAX_TRUTH_GAP_NS = 100_000_000
TRUTH_KEPT_NS = 1_000_000_000  # predictions older than the truth kept are dropped
MAX_TRUTH_KEPT = 1024  # and at most this many captures (1 s of a 1 kHz capture)
NEW_TIMELINE_NS = 1_000_000_000  # a time this far behind the last starts afresh
MAX_PENDING_PREDICTIONS = 1000
# The clients' limits (ViewConfig): a few people watch a flight; a client that falls
# 16 MiB behind is 30 s of everything a flight draws (~0.5 MB/s, the RIS scene most).
MAX_CLIENTS = 8
# One host (loopback is one) holds at most half of them: the others stay for the rest
# (docs/foxglove.md, "Who gets in").
MAX_CLIENTS_PER_ADDRESS = 4
MAX_CLIENTS_LIMIT = 1024  # each client is two sockets of the view's
MAX_CLIENT_BACKLOG_MIB = 16
MAX_MESSAGE_KIB = 1024
# Log lines of one kind (the SDK's, the gate's): the first few, then a count a period
LOG_BURST = 5
LOG_PERIOD_S = 10.0
# foxglove.Log levels (LogLevel enum)
LOG_LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4, "critical": 5}

# Tile colours (r, g, b, a): bit 1 is the 180 deg state.
COLOUR_BIT_1 = (0.95, 0.55, 0.1, 1.0)
COLOUR_BIT_0 = (0.15, 0.35, 0.85, 1.0)
COLOUR_UNKNOWN = (0.5, 0.5, 0.5, 0.6)  # no ris/applied yet: what the board holds is unknown
COLOUR_TX = (0.85, 0.1, 0.1, 1.0)
COLOUR_RX = (0.1, 0.7, 0.2, 1.0)
COLOUR_PATH = (1.0, 1.0, 1.0, 0.8)
# A tile fills 90 % of its pitch so that neighbours stay apart on screen.
TILE_FILL = 0.9
TILE_THICKNESS_M = 0.002
ANTENNA_DIAMETER_M = 0.06
PATH_THICKNESS_M = 0.01
LINE_STRIP = 0  # foxglove.LinePrimitive type


@dataclass(frozen=True, slots=True)
class ViewConfig:
    host: str = setting("127.0.0.1", help="address the Foxglove WebSocket server binds to")
    port: int = setting(8765, help="its TCP port (0: any free one)")
    max_scene_hz: float = setting(
        MAX_SCENE_HZ, help="most redraws a second of the RIS tiles and the link"
    )
    status_period_s: float = setting(
        1.0, help="how often the services' status is asked for the plots (0: never)"
    )
    # What the view may hold for its clients (docs/foxglove.md, "Memory"): at most
    # max_clients x max_client_backlog_mib, whatever the clients and the bus do.
    max_clients: int = setting(
        MAX_CLIENTS, help="most Foxglove clients at once; one more is refused (HTTP 503)"
    )
    max_clients_per_address: int = setting(
        MAX_CLIENTS_PER_ADDRESS,
        help="most Foxglove clients from one address (an IPv6 /64; all of loopback is "
        "one); one more is refused (HTTP 503)",
    )
    max_client_backlog_mib: int = setting(
        MAX_CLIENT_BACKLOG_MIB,
        help="most a client may fall behind (MiB sent to it, not yet read); past it, "
        "it is disconnected",
    )
    max_message_kib: int = setting(
        MAX_MESSAGE_KIB, help="largest bus message shown (KiB); a larger one is counted, not sent"
    )
    ris: RisSettings = table("ris", RisSettings)

    def __post_init__(self) -> None:
        if not (0 <= self.port <= 65535):
            raise ValueError(f"port: must be in 0..65535, got {self.port}")
        if not self.host:
            raise ValueError("host: must not be empty")
        if not (0.1 <= self.max_scene_hz <= 1000.0):
            raise ValueError(f"max_scene_hz: must be in 0.1..1000, got {self.max_scene_hz:g}")
        if not (self.status_period_s == 0 or 0.1 <= self.status_period_s <= 3600):
            raise ValueError(
                f"status_period_s: must be 0 or in 0.1..3600, got {self.status_period_s:g}"
            )
        if not (1 <= self.max_clients <= MAX_CLIENTS_LIMIT):
            raise ValueError(
                f"max_clients: must be in 1..{MAX_CLIENTS_LIMIT}, got {self.max_clients}"
            )
        if not (1 <= self.max_clients_per_address <= MAX_CLIENTS_LIMIT):
            raise ValueError(
                f"max_clients_per_address: must be in 1..{MAX_CLIENTS_LIMIT}, got "
                f"{self.max_clients_per_address}"
            )
        if not (1 <= self.max_client_backlog_mib <= 4096):
            raise ValueError(
                f"max_client_backlog_mib: must be in 1..4096, got {self.max_client_backlog_mib}"
            )
        # A message must fit in a client's backlog, or every client would be dropped by it.
        if not (1 <= self.max_message_kib <= self.max_client_backlog_mib * 1024):
            raise ValueError(
                f"max_message_kib: must be in 1..{self.max_client_backlog_mib * 1024} (the "
                f"client backlog), got {self.max_message_kib}"
            )

    @property
    def max_client_backlog_bytes(self) -> int:
        return self.max_client_backlog_mib << 20

    @property
    def max_message_bytes(self) -> int:
        return self.max_message_kib << 10


stamp = stamp_of  # the bus's own {sec, nsec} (schemas/base.py)


def own_time_ns(msg: Message) -> int | None:
    """The time a message is stamped with on the bus (its ``stamp``)."""
    return None if msg.STAMP_FIELD is None else getattr(msg, msg.STAMP_FIELD)


def vector(v: V3) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def quaternion(attitude_rad: V3) -> dict[str, float]:
    """ZYX Euler angles (paper eq. 10) as Foxglove's {x, y, z, w}."""
    w, x, y, z = euler_zyx_to_quat(*attitude_rad)
    return {"x": x, "y": y, "z": z, "w": w}


def colour(rgba: tuple[float, float, float, float]) -> dict[str, float]:
    return dict(zip("rgba", rgba, strict=True))


def transform(t_ns: int, child: str, position_nwu_m: V3, attitude_nwu_rad: V3) -> dict[str, Any]:
    """A foxglove.FrameTransform world -> child: the child's FLU axes in NWU."""
    return {
        "timestamp": stamp(t_ns),
        "parent_frame_id": WORLD,
        "child_frame_id": child,
        "translation": vector(position_nwu_m),
        "rotation": quaternion(attitude_nwu_rad),
    }


def uav_transform(state: UavState) -> dict[str, Any]:
    """world -> uav_ekf: the EKF's NED position and FRD-in-NED attitude turned to NWU/FLU."""
    return transform(
        state.t_rx_ns,
        UAV_EKF,
        ned_to_nwu(state.position_ned_m),
        euler_ned_to_nwu(state.attitude_ned_rad),
    )


def pose_transform(pose: RisPose) -> dict[str, Any]:
    return transform(pose.t_target_ns, RIS_PRED, pose.position_nwu_m, pose.attitude_nwu_rad)


def truth_transform(pose: McsPose) -> dict[str, Any]:
    return transform(pose.t_ns, RIS_TRUTH, pose.position_nwu_m, pose.attitude_nwu_rad)


def transforms_of(msg: Message) -> dict[str, Any] | None:
    """The foxglove.FrameTransforms a message gives, if it is a pose of something."""
    if isinstance(msg, UavState):
        return {"transforms": [uav_transform(msg)]}
    if isinstance(msg, RisPose):
        return {"transforms": [pose_transform(msg)]}
    if isinstance(msg, McsPose):
        return {"transforms": [truth_transform(msg)]}
    return None


def _pose(position: V3) -> dict[str, Any]:
    return {"position": vector(position), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


# foxglove.SceneEntity's primitive lists: each is there, empty when unused, since a
# JSON reader has no protobuf defaults to fall back on.
PRIMITIVES = ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models")


def _entity(t_ns: int, frame: str, entity_id: str, **primitives: Any) -> dict[str, Any]:
    unknown = primitives.keys() - set(PRIMITIVES)
    if unknown:
        raise ValueError(f"not a scene primitive: {sorted(unknown)}")
    return {
        "timestamp": stamp(t_ns),
        "frame_id": frame,
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},  # stays until replaced
        "frame_locked": True,  # follows its frame as the frame moves
        "metadata": [],
        **{name: primitives.get(name, []) for name in PRIMITIVES},
    }


def tile_colours(bits: str | None, n_elements: int) -> list[tuple[float, float, float, float]]:
    if bits is None:
        return [COLOUR_UNKNOWN] * n_elements
    return [COLOUR_BIT_1 if b == "1" else COLOUR_BIT_0 for b in bits]


def ris_scene(geometry: RisGeometry, bits: str | None, t_ns: int) -> dict[str, Any]:
    """foxglove.SceneUpdate: one cube per element, in ris_pred at its FLU offset
    (liveris/kernel/ris.py, RisGeometry), coloured by its state on the board."""
    if bits is not None and len(bits) != geometry.n_elements:
        raise ValueError(f"bits: {len(bits)} elements, the RIS has {geometry.n_elements}")
    size = {
        "x": geometry.pitch_x_m * TILE_FILL,
        "y": geometry.pitch_y_m * TILE_FILL,
        "z": TILE_THICKNESS_M,
    }
    cubes = [
        {"pose": _pose(tuple(offset)), "size": size, "color": colour(rgba)}
        for offset, rgba in zip(
            geometry.element_offsets_flu_m().tolist(),
            tile_colours(bits, geometry.n_elements),
            strict=True,
        )
    ]
    return {"deletions": [], "entities": [_entity(t_ns, RIS_PRED, "ris/elements", cubes=cubes)]}


def link_scene(tx_nwu_m: V3, rx_nwu_m: V3, ris_nwu_m: V3, t_ns: int) -> dict[str, Any]:
    """foxglove.SceneUpdate in world: the Tx and Rx antennas and the Tx -> RIS -> Rx path."""
    d = ANTENNA_DIAMETER_M
    spheres = [
        {"pose": _pose(p), "size": vector((d, d, d)), "color": colour(c)}
        for p, c in ((tx_nwu_m, COLOUR_TX), (rx_nwu_m, COLOUR_RX))
    ]
    path = {
        "type": LINE_STRIP,
        "pose": _pose((0.0, 0.0, 0.0)),
        "thickness": PATH_THICKNESS_M,
        "scale_invariant": False,
        "points": [vector(p) for p in (tx_nwu_m, ris_nwu_m, rx_nwu_m)],
        "color": colour(COLOUR_PATH),
        "colors": [],
        "indices": [],
    }
    texts = [
        {
            "pose": _pose((p[0], p[1], p[2] + d)),
            "billboard": True,
            "font_size": 14.0,
            "scale_invariant": True,
            "color": colour(c),
            "text": name,
        }
        for name, p, c in (("Tx", tx_nwu_m, COLOUR_TX), ("Rx", rx_nwu_m, COLOUR_RX))
    ]
    entity = _entity(t_ns, WORLD, "scenario/link", spheres=spheres, lines=[path], texts=texts)
    entity["frame_locked"] = False
    return {"deletions": [], "entities": [entity]}


# --- JSON Schemas of what is sent (Foxglove WebSocket wants one per channel) -----------
def _object(props: dict[str, Any], title: str | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {"type": "object", "properties": props, "required": list(props)}
    if title:
        out["title"] = title
    return out


_NUMBER = {"type": "number"}
_TIME = _object({"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer"}}, "time")
_VEC3 = _object({k: _NUMBER for k in "xyz"}, "foxglove.Vector3")
_QUAT = _object({k: _NUMBER for k in "xyzw"}, "foxglove.Quaternion")
_COLOR = _object({k: _NUMBER for k in "rgba"}, "foxglove.Color")
_POSE = _object({"position": _VEC3, "orientation": _QUAT}, "foxglove.Pose")


def _array(items: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": items}


FRAME_TRANSFORM_SCHEMA = _object(
    {
        "timestamp": _TIME,
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": _VEC3,
        "rotation": _QUAT,
    },
    "foxglove.FrameTransform",
)
FRAME_TRANSFORMS_SCHEMA = _object({"transforms": _array(FRAME_TRANSFORM_SCHEMA)}, FRAME_TRANSFORMS)
_SHAPE = _object({"pose": _POSE, "size": _VEC3, "color": _COLOR})
_LINE = _object(
    {
        "type": {"type": "integer"},
        "pose": _POSE,
        "thickness": _NUMBER,
        "scale_invariant": {"type": "boolean"},
        "points": _array(_VEC3),
        "color": _COLOR,
        "colors": _array(_COLOR),
        "indices": _array({"type": "integer"}),
    },
    "foxglove.LinePrimitive",
)
_TEXT = _object(
    {
        "pose": _POSE,
        "billboard": {"type": "boolean"},
        "font_size": _NUMBER,
        "scale_invariant": {"type": "boolean"},
        "color": _COLOR,
        "text": {"type": "string"},
    },
    "foxglove.TextPrimitive",
)
_ENTITY = {
    "title": "foxglove.SceneEntity",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "id": {"type": "string"},
        "lifetime": _TIME,
        "frame_locked": {"type": "boolean"},
        "metadata": _array(_object({"key": {"type": "string"}, "value": {"type": "string"}})),
        "cubes": _array(_SHAPE),
        "spheres": _array(_SHAPE),
        "lines": _array(_LINE),
        "texts": _array(_TEXT),
        # always empty here: foxglove.ArrowPrimitive, CylinderPrimitive, ...
        **{k: _array({"type": "object"}) for k in ("arrows", "cylinders", "triangles", "models")},
    },
    "required": ["timestamp", "frame_id", "id"],
}
SCENE_UPDATE_SCHEMA = _object(
    {
        "deletions": _array(
            _object({"timestamp": _TIME, "type": {"type": "integer"}, "id": {"type": "string"}})
        ),
        "entities": _array(_ENTITY),
    },
    SCENE_UPDATE,
)
LOG_SCHEMA = _object(
    {
        "timestamp": _TIME,
        "level": {"type": "integer", "minimum": 0, "maximum": 5},
        "message": {"type": "string"},
        "name": {"type": "string"},
        "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0},
    },
    LOG,
)
_DEG = {"type": "number", "description": "degrees"}
PRED_ERROR_SCHEMA = _object(
    {
        "timestamp": _TIME,
        "method": {"type": "string", "enum": ["forward", "last_ekf"]},
        "position_error_cm": {"type": "number", "description": "|predicted - true| RIS centre"},
        "roll_error_deg": _DEG,
        "pitch_error_deg": _DEG,
        "yaw_error_deg": _DEG,
    },
    PRED_ERROR,
)
_MS = {"type": ["number", "null"], "description": "milliseconds"}
LATENCY_SCHEMA = _object(
    {
        "timestamp": _TIME,
        "source": {"type": "string"},
        "end_to_end_ms": _MS | {"description": "source sample received -> board's #OK read"},
        "delay_ms": _MS | {"description": "source sample -> latch (what t_pred should be)"},
        "board_rtt_ms": _MS | {"description": "command's first byte -> board's #OK"},
    },
    LATENCY,
)
STATUS_SCHEMA = {
    "title": STATUS,
    "type": "object",
    "description": "A service's status answer, its numbers only (liveris status --json)",
    "properties": {"timestamp": _TIME, "service": {"type": "string"}},
    "additionalProperties": {"type": ["number", "integer"]},
    "required": ["timestamp", "service"],
}
# Topic -> (schema name, JSON Schema) of everything the painter draws. Status topics
# are made as services answer: STATUS_TOPIC_PREFIX/<service>, all with STATUS_SCHEMA.
DRAWN: dict[str, tuple[str, dict[str, Any]]] = {
    TOPIC_TRANSFORMS: (FRAME_TRANSFORMS, FRAME_TRANSFORMS_SCHEMA),
    TOPIC_RIS: (SCENE_UPDATE, SCENE_UPDATE_SCHEMA),
    TOPIC_LINK: (SCENE_UPDATE, SCENE_UPDATE_SCHEMA),
    TOPIC_LOG: (LOG, LOG_SCHEMA),
    TOPIC_PRED_ERROR: (PRED_ERROR, PRED_ERROR_SCHEMA),
    TOPIC_LATENCY: (LATENCY, LATENCY_SCHEMA),
}


def schema_of(topic: str) -> tuple[str, dict[str, Any]]:
    if topic.startswith(STATUS_TOPIC_PREFIX + "/"):
        return STATUS, STATUS_SCHEMA
    return DRAWN[topic]


# --- the painter: bus messages in, what Foxglove draws out --------------------------
class Drawn(NamedTuple):
    topic: str
    obj: dict[str, Any]
    t_ns: int  # the log time: the bus message's own time


def log_entry(record: LogRecord) -> dict[str, Any]:
    """foxglove.Log of a service's warning or error."""
    return {
        "timestamp": stamp(record.t_ns),
        "level": LOG_LEVELS.get(record.level, 0),
        "message": record.text,
        "name": record.service,
        "file": "",
        "line": 0,
    }


def _ms(t_ns: int | None) -> float | None:
    return None if t_ns is None else t_ns / 1e6


def latency_entry(applied: RisApplied) -> dict[str, Any]:
    end_to_end = None if applied.t_source_ns is None else applied.t_applied_ns - applied.t_source_ns
    return {
        "timestamp": stamp(applied.t_applied_ns),
        "source": applied.source,
        "end_to_end_ms": _ms(end_to_end),
        "delay_ms": _ms(applied.delay_ns),
        "board_rtt_ms": _ms(applied.rtt_ns),
    }


MAX_STATUS_FIELDS = 200  # a service's own are a few dozen


def _plottable(v: Any) -> bool:
    """A number a JSON reader holds as it is: a finite float, an int within 2**53."""
    if isinstance(v, float):
        return math.isfinite(v)
    return isinstance(v, int) and abs(v) < 2**53


def status_entry(status: Any, t_ns: int) -> dict[str, Any] | None:
    """A status answer's numbers, nested ones as ``outer.inner``, for the plots; the
    settings and bus description are left out (they are text, and do not move). None
    for what is no service's answer: not an object, or no service name."""
    if not isinstance(status, dict):
        return None
    service = status.get("service")
    if not isinstance(service, str) or not SERVICE_NAME_RE.fullmatch(service):
        return None
    out: dict[str, Any] = {"timestamp": stamp(t_ns), "service": service}

    def walk(obj: dict[str, Any], prefix: str, depth: int) -> None:
        for k, v in obj.items():
            name = prefix + str(k)
            if name in out or len(out) >= MAX_STATUS_FIELDS:
                continue  # "timestamp" and "service" are the answer's own, not its fields
            if k in ("settings", "bus") and not prefix:
                continue
            if isinstance(v, bool):
                out[name] = int(v)
            elif _plottable(v):
                out[name] = v
            elif isinstance(v, dict) and depth < 2:
                walk(v, f"{name}.", depth + 1)

    walk(status, "", 0)
    return out


def _wrapped(d: float) -> float:
    return (d + math.pi) % (2 * math.pi) - math.pi


class _Truth(NamedTuple):
    t_ns: int
    position_nwu_m: V3
    attitude_nwu_rad: V3


def truth_at(a: _Truth, b: _Truth, t_ns: int) -> tuple[V3, V3]:
    """The truth between two captures, linear in time; angles along the short way."""
    f = (t_ns - a.t_ns) / (b.t_ns - a.t_ns) if b.t_ns != a.t_ns else 0.0
    pos = tuple(
        pa + f * (pb - pa) for pa, pb in zip(a.position_nwu_m, b.position_nwu_m, strict=True)
    )
    att = tuple(
        ea + f * _wrapped(eb - ea)
        for ea, eb in zip(a.attitude_nwu_rad, b.attitude_nwu_rad, strict=True)
    )
    return pos, att  # type: ignore[return-value]


def pred_error_entry(pose: RisPose, pos_true: V3, att_true: V3) -> dict[str, Any]:
    """The paper's absolute errors (Table I) of one prediction at its target time."""
    d_att = [abs(_wrapped(p - t)) for p, t in zip(pose.attitude_nwu_rad, att_true, strict=True)]
    return {
        "timestamp": stamp(pose.t_target_ns),
        "method": pose.method,
        "position_error_cm": math.dist(pose.position_nwu_m, pos_true) * 100,
        "roll_error_deg": math.degrees(d_att[0]),
        "pitch_error_deg": math.degrees(d_att[1]),
        "yaw_error_deg": math.degrees(d_att[2]),
    }


class _Throttled:
    """Latest wins, at most once a period of message time; what a period held back
    goes out when the next message or ``flush`` finds the period over."""

    def __init__(self, period_ns: int) -> None:
        self.period_ns = period_ns
        self.last_ns: int | None = None
        self.pending: Drawn | None = None

    def _over(self, t_ns: int) -> bool:
        # Times of different topics go back a little (a pose is for 13 ms ahead); a second
        # back is a new timeline (a clock stepped back, or the last one was stamped in the
        # future), and waiting for the old one would hold every scene back.
        if self.last_ns is None:
            return True
        return t_ns - self.last_ns >= self.period_ns or self.last_ns - t_ns > NEW_TIMELINE_NS

    def offer(self, drawn: Drawn) -> Drawn | None:
        if self._over(drawn.t_ns):
            self.last_ns, self.pending = drawn.t_ns, None
            return drawn
        self.pending = drawn
        return None

    def due(self, t_ns: int) -> Drawn | None:
        p = self.pending
        if p is None or not self._over(t_ns):
            return None
        self.last_ns, self.pending = t_ns, None
        return p


class Painter:
    """What the view draws from the bus: one object, fed every message in order, for
    the live view and for a recording alike (``liveris eval --foxglove``), so both give
    the same picture. Pure: no clock of its own, times are the messages'."""

    def __init__(
        self, geometry: RisGeometry, link: Link, ris_nwu_m: V3, max_scene_hz: float = MAX_SCENE_HZ
    ) -> None:
        self.geometry = geometry
        self.link = link
        self.ris_nwu_m = ris_nwu_m  # the link's RIS end until a prediction comes
        self.bits: str | None = None
        period_ns = round(1e9 / max_scene_hz)
        self._scenes = {TOPIC_RIS: _Throttled(period_ns), TOPIC_LINK: _Throttled(period_ns)}
        self._truth: deque[_Truth] = deque(maxlen=MAX_TRUTH_KEPT)
        self._pending: deque[RisPose] = deque(maxlen=MAX_PENDING_PREDICTIONS)
        self.refused = 0  # patterns of the wrong length for this board

    def take(self, msg: Message, t_ns: int) -> list[Drawn]:
        """What one bus message adds; t_ns is its own time (or its receipt's)."""
        out: list[Drawn] = []
        tf = transforms_of(msg)
        if tf is not None:
            out.append(Drawn(TOPIC_TRANSFORMS, tf, t_ns))
        if isinstance(msg, RisPose):
            self.ris_nwu_m = msg.position_nwu_m
            link = link_scene(self.link.tx_nwu_m, self.link.rx_nwu_m, self.ris_nwu_m, t_ns)
            out += self._scene(Drawn(TOPIC_LINK, link, t_ns))
            self._pending.append(msg)
            out += self._errors()
        elif isinstance(msg, McsPose):
            self._add_truth(msg)
            out += self._errors()
        elif isinstance(msg, RisApplied):
            out.append(Drawn(TOPIC_LATENCY, latency_entry(msg), t_ns))
            try:
                self.bits = hex_to_bits(msg.hex, self.geometry.n_elements)
            except ValueError:
                self.refused += 1
                return out
            out += self._scene(Drawn(TOPIC_RIS, ris_scene(self.geometry, self.bits, t_ns), t_ns))
        elif isinstance(msg, LogRecord):
            out.append(Drawn(TOPIC_LOG, log_entry(msg), t_ns))
        out += self.flush(t_ns)
        return out

    def flush(self, t_ns: int) -> list[Drawn]:
        """Scenes held back whose period is over by t_ns (the live view calls this as
        time passes, so that the last pattern shows when the patterns stop)."""
        return [d for th in self._scenes.values() if (d := th.due(t_ns)) is not None]

    def status(self, statuses: list[dict[str, Any]], t_ns: int) -> list[Drawn]:
        out = []
        for st in statuses:
            entry = status_entry(st, t_ns)
            if entry is not None:
                out.append(Drawn(f"{STATUS_TOPIC_PREFIX}/{entry['service']}", entry, t_ns))
        return out

    def _scene(self, drawn: Drawn) -> list[Drawn]:
        d = self._scenes[drawn.topic].offer(drawn)
        return [] if d is None else [d]

    def _add_truth(self, m: McsPose) -> None:
        truth = self._truth
        if truth and m.t_ns <= truth[-1].t_ns:
            if truth[-1].t_ns - m.t_ns <= NEW_TIMELINE_NS:
                return  # out of order or repeated: the truth must go forward in time
            truth.clear()  # a new timeline (see _Throttled)
        truth.append(_Truth(m.t_ns, m.position_nwu_m, m.attitude_nwu_rad))
        while truth[-1].t_ns - truth[0].t_ns > TRUTH_KEPT_NS:
            truth.popleft()

    def _errors(self) -> list[Drawn]:
        """Errors of the predictions whose target time the truth now brackets."""
        truth, out = self._truth, []
        if len(truth) < 2:
            return out
        times = [x.t_ns for x in truth]
        waiting: deque[RisPose] = deque(maxlen=MAX_PENDING_PREDICTIONS)
        for pose in self._pending:
            t = pose.t_target_ns
            if t > times[-1]:
                waiting.append(pose)  # its truth has not come yet
                continue
            i = bisect.bisect_left(times, t)
            if i == 0 and t < times[0]:
                continue  # older than the truth kept: never to be known
            a, b = truth[max(i - 1, 0)], truth[i]
            if b.t_ns - a.t_ns > MAX_TRUTH_GAP_NS:
                continue  # inside a gap of the capture: interpolation, not truth
            pos, att = truth_at(a, b, t)
            out.append(Drawn(TOPIC_PRED_ERROR, pred_error_entry(pose, pos, att), t))
        self._pending = waiting
        return out


# --- log lines of a flood: the first few, then a count -------------------------------
class Suppressed(NamedTuple):
    kind: Any
    count: int  # lines of this kind not logged over the period
    example: str  # the first of them
    period_ns: int


class LineThrottle:
    """Lines by kind: the first ``burst`` of a kind pass; while more keep coming, only
    their count, once a period (``due``). A whole period without one gives the kind its
    ``burst`` again. At most ``max_kinds`` kinds are told apart (the rest share one), so
    a flood of ever-new texts cannot grow it. Pure: fed ``now_ns``; not thread-safe."""

    OTHER = "other"

    def __init__(self, burst: int, period_ns: int, max_kinds: int = 64) -> None:
        if burst < 1 or period_ns <= 0 or max_kinds < 1:
            raise ValueError("burst and max_kinds must be >= 1, period_ns > 0")
        self.burst = burst
        self.period_ns = period_ns
        self.max_kinds = max_kinds
        self.suppressed_total = 0
        # kind -> [period start, passed, suppressed in this period, first of them]
        self._kinds: dict[Any, list[Any]] = {}

    def admit(self, kind: Any, text: str, now_ns: int) -> bool:
        """Whether this line is to be logged; if not, it is counted."""
        state = self._kinds.get(kind)
        if state is None:
            if len(self._kinds) >= self.max_kinds:
                kind = self.OTHER
                state = self._kinds.get(kind)
            if state is None:
                state = self._kinds[kind] = [now_ns, 0, 0, ""]
        if state[2] == 0 and now_ns - state[0] >= self.period_ns:
            state[:] = [now_ns, 0, 0, ""]  # a quiet period since: its burst again
        if state[1] < self.burst:
            state[1] += 1
            return True
        if state[2] == 0:
            state[3] = text
        state[2] += 1
        self.suppressed_total += 1
        return False

    def due(self, now_ns: int) -> list[Suppressed]:
        """The counts of the periods that ended by now_ns with lines not logged."""
        out = []
        for kind, state in list(self._kinds.items()):
            start, _passed, n, example = state
            if now_ns - start < self.period_ns:
                continue
            if n:
                out.append(Suppressed(kind, n, example, now_ns - start))
                self._kinds[kind] = [now_ns, self.burst, 0, ""]  # still flooding: counts only
            else:
                del self._kinds[kind]  # a quiet period: its burst again
        return out


# --- the clients' places (docs/foxglove.md, "Who gets in") ---------------------------
LOOPBACK = "loopback"


def address_key(host: str) -> str:
    """The host a connection comes from, as the per-address bounds count it: an IPv4
    address; an IPv6 /64, which one host on a LAN may fill with addresses of its own;
    loopback as one address (every 127/8 address and ::1 is the same host)."""
    try:
        ip = ipaddress.ip_address(host.split("%", 1)[0])  # a link-local scope: one host
    except ValueError:
        return host
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped  # a dual-stack listener's IPv4 client
    if ip.is_loopback:
        return LOOPBACK
    if isinstance(ip, ipaddress.IPv6Address):
        return str(ipaddress.IPv6Network((ip, 64), strict=False))
    return str(ip)


NO_ROOM, NO_ROOM_FOR_ADDRESS = "no room", "no room for its address"


class Admission:
    """Who holds the view's places. A connection is pending until its HTTP request has
    come, then a client. Pending ones have places of their own (``max_pending``, at
    most ``max_pending_per_address`` from one address), so that connections that never
    ask take no client's place; when an address has no pending place left, its newest
    connection takes the place of its oldest, and when all are taken, that of the
    oldest of the address holding the most. A real client asks within a round trip, a
    connection held open without asking is the one that has waited longest: so a new
    connection always gets a pending place, and one host's connections only ever push
    out each other while another host holds fewer. Clients: at most ``max_clients``,
    ``max_per_address`` from one address; one more is refused (``join``): a client
    that is in is never pushed out by a newcomer. Pure: fed ``now_ns``; connections
    are any hashable ids."""

    def __init__(
        self,
        max_clients: int,
        max_per_address: int,
        max_pending: int,
        max_pending_per_address: int,
        pending_timeout_ns: int,
    ) -> None:
        if min(max_clients, max_per_address, max_pending, max_pending_per_address) < 1:
            raise ValueError("every bound must be >= 1")
        self.max_clients = max_clients
        self.max_per_address = max_per_address
        self.max_pending = max_pending
        self.max_pending_per_address = max_pending_per_address
        self.pending_timeout_ns = pending_timeout_ns
        self._pending: dict[Any, tuple[str, int]] = {}  # id -> (address, since): oldest first
        self._pending_of: dict[str, dict[Any, None]] = {}  # address -> its ids, oldest first
        self._clients: dict[Any, str] = {}  # id -> address
        self._clients_of: dict[str, int] = {}  # address -> clients from it

    @property
    def pending(self) -> int:
        return len(self._pending)

    @property
    def clients(self) -> int:
        return len(self._clients)

    def clients_of(self, address: str) -> int:
        return self._clients_of.get(address, 0)

    def arrive(self, conn: Any, address: str, now_ns: int) -> Any:
        """A new connection, pending: the pending one whose place it took, or None."""
        same = self._pending_of.get(address)
        victim = None
        if same is not None and len(same) >= self.max_pending_per_address:
            victim = next(iter(same))
        elif len(self._pending) >= self.max_pending:
            # the address holding the most; of several, the one waiting longest
            most = max(len(c) for c in self._pending_of.values())
            victim = min(
                (next(iter(c)) for c in self._pending_of.values() if len(c) == most),
                key=lambda c: self._pending[c][1],
            )
        if victim is not None:
            self._unpend(victim)
        self._pending[conn] = (address, now_ns)
        self._pending_of.setdefault(address, {})[conn] = None
        return victim

    def _unpend(self, conn: Any) -> str | None:
        """Forget a pending connection: its address, or None if it was not pending."""
        entry = self._pending.pop(conn, None)
        if entry is None:
            return None
        address = entry[0]
        same = self._pending_of[address]
        del same[conn]
        if not same:
            del self._pending_of[address]
        return address

    def join(self, conn: Any) -> str | None:
        """A pending connection has asked: None if it is now a client, else why not
        (NO_ROOM, NO_ROOM_FOR_ADDRESS), and it is gone."""
        address = self._unpend(conn)
        if address is None:
            raise KeyError(conn)
        if len(self._clients) >= self.max_clients:
            return NO_ROOM
        if self._clients_of.get(address, 0) >= self.max_per_address:
            return NO_ROOM_FOR_ADDRESS
        self._clients[conn] = address
        self._clients_of[address] = self._clients_of.get(address, 0) + 1
        return None

    def leave(self, conn: Any) -> None:
        """A connection is gone, pending or client (or neither: nothing happens)."""
        self._unpend(conn)
        address = self._clients.pop(conn, None)
        if address is not None:
            left = self._clients_of[address] - 1
            if left:
                self._clients_of[address] = left
            else:
                del self._clients_of[address]

    def expired(self, now_ns: int) -> list[Any]:
        """The pending connections that have not asked within the timeout, now gone."""
        out = []
        for conn, (_, since_ns) in self._pending.items():
            if now_ns - since_ns < self.pending_timeout_ns:
                break  # oldest first: the rest are younger
            out.append(conn)
        for conn in out:
            self._unpend(conn)
        return out
