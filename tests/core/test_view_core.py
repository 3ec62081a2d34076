"""services/view/core.py against numbers derived by hand: NED -> NWU (docs/frames.md),
ZYX Euler angles as a product of axis quaternions, the element grid of the 10 x 12
RIS (liveris/kernel/ris.py) and its colours from the bits."""

from __future__ import annotations

import math

import pytest

from liveris.kernel.ris import RisGeometry
from schemas.messages import McsPose, RisPose, UavState
from services.view import core


def axis_quat(axis: str, angle: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a rotation by angle about one axis."""
    s = math.sin(angle / 2)
    return (math.cos(angle / 2), s * (axis == "x"), s * (axis == "y"), s * (axis == "z"))


def hamilton(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return (
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    )


def zyx(roll: float, pitch: float, yaw: float) -> dict[str, float]:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (eq. 10) as Foxglove's {x, y, z, w}."""
    w, x, y, z = hamilton(
        hamilton(axis_quat("z", yaw), axis_quat("y", pitch)), axis_quat("x", roll)
    )
    return {"x": x, "y": y, "z": z, "w": w}


def close(a: dict[str, float], b: dict[str, float]) -> bool:
    return a.keys() == b.keys() and all(math.isclose(a[k], b[k], abs_tol=1e-12) for k in a)


def test_uav_state_is_turned_from_ned_frd_to_nwu_flu() -> None:
    state = UavState(
        seq=1,
        t_rx_ns=1_700_000_000_123_456_789,
        position_ned_m=(1.0, 2.0, -3.0),
        velocity_ned_m_s=(0.0, 0.0, 0.0),
        attitude_ned_rad=(0.1, 0.2, 0.3),
        accel_body_m_s2=(0.0, 0.0, -9.8),
        gyro_body_rad_s=(0.0, 0.0, 0.0),
    )
    (tf,) = core.transforms_of(state)["transforms"]
    assert tf["parent_frame_id"] == "world" and tf["child_frame_id"] == "uav_ekf"
    assert tf["timestamp"] == {"sec": 1_700_000_000, "nsec": 123_456_789}
    # north stays, east 2 is west -2, down -3 (3 m up) is up 3
    assert tf["translation"] == {"x": 1.0, "y": -2.0, "z": 3.0}
    # T Rz(y) Ry(p) Rx(r) T = Rz(-y) Ry(-p) Rx(r)
    assert close(tf["rotation"], zyx(0.1, -0.2, -0.3))


def test_a_pure_yaw_is_a_rotation_about_up() -> None:
    q = core.quaternion((0.0, 0.0, math.pi / 2))
    assert close(q, {"x": 0.0, "y": 0.0, "z": math.sqrt(0.5), "w": math.sqrt(0.5)})


def test_predicted_and_captured_poses_are_taken_as_nwu() -> None:
    pose = RisPose(
        seq=3,
        t_target_ns=2_000_000_005,
        position_nwu_m=(1.2, -0.1, 2.0),
        attitude_nwu_rad=(0.05, -0.04, 1.0),
        position_ned_m=(1.2, 0.1, -2.0),
        attitude_ned_rad=(0.05, 0.04, -1.0),
        method="forward",
    )
    (tf,) = core.transforms_of(pose)["transforms"]
    assert tf["child_frame_id"] == "ris_pred" and tf["timestamp"] == {"sec": 2, "nsec": 5}
    assert tf["translation"] == {"x": 1.2, "y": -0.1, "z": 2.0}
    assert close(tf["rotation"], zyx(0.05, -0.04, 1.0))
    truth = McsPose(t_ns=7, position_nwu_m=(0.0, 1.0, 2.0), attitude_nwu_rad=(0.0, 0.0, 0.0))
    (tf,) = core.transforms_of(truth)["transforms"]
    assert tf["child_frame_id"] == "ris_truth" and tf["translation"] == {"x": 0, "y": 1, "z": 2}
    assert close(tf["rotation"], {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0})


def test_tiles_sit_on_the_element_grid_coloured_by_their_bit() -> None:
    g = RisGeometry()
    bits = "1" + "0" * 10 + "1" + "0" * 107 + "1"  # elements 0, 11 and 119
    (entity,) = core.ris_scene(g, bits, 5)["entities"]
    assert entity["frame_id"] == "ris_pred" and entity["frame_locked"]
    cubes = entity["cubes"]
    assert len(cubes) == 120
    pos = [c["pose"]["position"] for c in cubes]
    # element 0: rear-left corner; 10 columns 20 mm apart along x, 12 rows 13 mm apart
    # along FRD +y (right), so FLU y = +5.5 * 13 mm on the left
    assert pos[0] == pytest.approx({"x": -0.09, "y": 0.0715, "z": 0.0})
    assert pos[1] == pytest.approx({"x": -0.07, "y": 0.0715, "z": 0.0})  # row-major: next column
    assert pos[10] == pytest.approx({"x": -0.09, "y": 0.0585, "z": 0.0})  # next row, to the right
    assert pos[119] == pytest.approx({"x": 0.09, "y": -0.0715, "z": 0.0})
    one, zero = core.colour(core.COLOUR_BIT_1), core.colour(core.COLOUR_BIT_0)
    assert [i for i, c in enumerate(cubes) if c["color"] == one] == [0, 11, 119]
    assert all(c["color"] == zero for i, c in enumerate(cubes) if i not in (0, 11, 119))
    assert cubes[0]["size"] == pytest.approx({"x": 0.018, "y": 0.0117, "z": 0.002})


def test_no_pattern_yet_is_grey_and_a_wrong_length_refused() -> None:
    g = RisGeometry()
    (entity,) = core.ris_scene(g, None, 0)["entities"]
    assert {tuple(c["color"].values()) for c in entity["cubes"]} == {core.COLOUR_UNKNOWN}
    with pytest.raises(ValueError, match="bits: 3 elements, the RIS has 120"):
        core.ris_scene(g, "101", 0)


def test_the_link_runs_tx_ris_rx_in_world() -> None:
    (entity,) = core.link_scene((-1.36, 0.0, 0.66), (1.55, 0.0, 0.75), (1.2, 0.0, 2.0), 9)[
        "entities"
    ]
    assert entity["frame_id"] == "world"
    assert [s["pose"]["position"] for s in entity["spheres"]] == [
        {"x": -1.36, "y": 0.0, "z": 0.66},
        {"x": 1.55, "y": 0.0, "z": 0.75},
    ]
    (line,) = entity["lines"]
    assert line["points"] == [
        {"x": -1.36, "y": 0.0, "z": 0.66},
        {"x": 1.2, "y": 0.0, "z": 2.0},
        {"x": 1.55, "y": 0.0, "z": 0.75},
    ]
