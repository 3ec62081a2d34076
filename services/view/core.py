"""view core: bus messages as Foxglove's well-known schemas, as plain JSON objects.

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

from dataclasses import dataclass
from typing import Any

from liveris.kernel.declare import setting, table
from liveris.kernel.frames import V3, euler_ned_to_nwu, euler_zyx_to_quat, ned_to_nwu
from liveris.kernel.ris import RisGeometry, RisSettings
from schemas.base import Message, stamp_of
from schemas.messages import McsPose, RisPose, UavState

WORLD = "world"  # NWU, the motion capture's frame
UAV_EKF = "uav_ekf"  # the body as the EKF has it (uav/state), FLU
RIS_PRED = "ris_pred"  # the RIS centre as predicted (ris/pose_pred), FLU
RIS_TRUTH = "ris_truth"  # the RIS centre as captured (mcs/pose), FLU

FRAME_TRANSFORMS = "foxglove.FrameTransforms"
SCENE_UPDATE = "foxglove.SceneUpdate"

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
    ris: RisSettings = table("ris", RisSettings)

    def __post_init__(self) -> None:
        if not (0 <= self.port <= 65535):
            raise ValueError(f"port: must be in 0..65535, got {self.port}")
        if not self.host:
            raise ValueError("host: must not be empty")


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


def _entity(t_ns: int, frame: str, entity_id: str, **primitives: Any) -> dict[str, Any]:
    return {
        "timestamp": stamp(t_ns),
        "frame_id": frame,
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},  # stays until replaced
        "frame_locked": True,  # follows its frame as the frame moves
        "metadata": [],
        **primitives,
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
