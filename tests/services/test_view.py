"""liveris view over a real in-process bus, read by a Foxglove WebSocket client
(tests/support/foxglove_ws.py): what it advertises, and what it sends for scripted
uav/state, ris/pose_pred and ris/applied."""

from __future__ import annotations

import json
import math
import time
from typing import Any

from schemas import keys
from schemas.messages import RisApplied, RisPose, UavState, bits_to_hex
from services.view import core
from services.view.service import TOPIC_LINK, TOPIC_RIS, TOPIC_TRANSFORMS, ViewService
from tests.support import Bus, free_port, running
from tests.support.foxglove_ws import FoxgloveClient, MessageData

DEADLINE_S = 10.0
ATTITUDE_NWU_RAD = (0.1, -0.2, 0.7)


def state(t_ns: int) -> UavState:
    return UavState(
        seq=1,
        t_rx_ns=t_ns,
        position_ned_m=(0.5, 0.25, -1.5),
        velocity_ned_m_s=(0.0, 0.0, 0.0),
        attitude_ned_rad=(0.0, 0.0, 0.0),
        accel_body_m_s2=(0.0, 0.0, -9.8),
        gyro_body_rad_s=(0.0, 0.0, 0.0),
    )


def pose(t_ns: int) -> RisPose:
    return RisPose(
        seq=1,
        t_target_ns=t_ns,
        position_nwu_m=(1.2, -0.3, 2.1),
        attitude_nwu_rad=ATTITUDE_NWU_RAD,
        position_ned_m=(1.2, 0.3, -2.1),
        attitude_ned_rad=(0.1, 0.2, -0.7),
        method="forward",
    )


def applied(bits: str, t_ns: int) -> RisApplied:
    return RisApplied(
        seq=1, hex=bits_to_hex(bits), t_sent_ns=t_ns, t_applied_ns=t_ns, rtt_ns=0, source="config"
    )


def by_hand_quat(roll: float, pitch: float, yaw: float) -> dict[str, float]:
    """Rz(yaw) Ry(pitch) Rx(roll) (eq. 10) multiplied out by hand for half angles."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    # (cy + sy k)(cp + sp j)(cr + sr i), with ij = k, jk = i, ki = j
    return {
        "w": cy * cp * cr + sy * sp * sr,
        "x": cy * cp * sr - sy * sp * cr,
        "y": cy * sp * cr + sy * cp * sr,
        "z": sy * cp * cr - cy * sp * sr,
    }


def test_view_serves_the_bus_to_a_foxglove_client(bus: Bus) -> None:
    port = free_port()
    view = ViewService(core.ViewConfig(port=port), bus.options)
    with running(view), FoxgloveClient("127.0.0.1", port) as client:
        assert client.subprotocol == "foxglove.sdk.v1"  # what foxglove-sdk 0.30 speaks
        deadline = time.monotonic() + DEADLINE_S
        wanted = {*keys.MESSAGE_OF_KEY, TOPIC_TRANSFORMS, TOPIC_RIS, TOPIC_LINK}
        while not wanted <= {c["topic"] for c in client.channels.values()}:
            client.receive(deadline)
        for key, cls in keys.MESSAGE_OF_KEY.items():
            ch = client.channel_of(key)
            assert (ch["encoding"], ch["schemaName"], ch["schemaEncoding"]) == (
                "json",
                cls.SCHEMA_NAME,
                "jsonschema",
            )
            assert json.loads(ch["schema"]) == cls.json_schema()
        assert client.channel_of(TOPIC_TRANSFORMS)["schemaName"] == "foxglove.FrameTransforms"
        assert client.channel_of(TOPIC_RIS)["schemaName"] == "foxglove.SceneUpdate"
        assert client.channel_of(TOPIC_LINK)["schemaName"] == "foxglove.SceneUpdate"

        subs = client.subscribe([TOPIC_TRANSFORMS, TOPIC_RIS, keys.RIS_APPLIED])
        first = "10" * 60
        last = "1" * 7 + "0" * 100 + "1" * 13
        got: dict[str, list[tuple[int, Any]]] = {t: [] for t in subs.values()}
        frames: dict[str, dict[str, Any]] = {}

        def take(until_done: Any) -> None:
            # A subscription takes effect when the server has read it: until then what
            # is published is not sent, so the script publishes again until it shows.
            while not until_done():
                t_ns = time.time_ns()
                bus.put(keys.UAV_STATE, state(t_ns).encode())
                bus.put(keys.RIS_POSE_PRED, pose(t_ns + 13_000_000).encode())
                bus.put(keys.RIS_APPLIED, applied(first, t_ns).encode())
                bus.put(keys.RIS_APPLIED, applied(last, t_ns + 1).encode())
                round_end = time.monotonic() + 0.2
                while time.monotonic() < min(round_end, deadline):
                    try:
                        m = client.receive(min(round_end, deadline))
                    except TimeoutError:
                        break
                    if isinstance(m, MessageData):
                        topic = subs[m.subscription_id]
                        got[topic].append((m.log_time_ns, json.loads(m.payload)))
                        if topic == TOPIC_TRANSFORMS:
                            for tf in got[topic][-1][1]["transforms"]:
                                frames[tf["child_frame_id"]] = tf
                assert time.monotonic() < deadline, f"not all came: {list(frames)}"

        take(lambda: {"uav_ekf", "ris_pred"} <= frames.keys() and len(got[keys.RIS_APPLIED]) >= 2)

        # the pattern on the board is the last ris/applied: each scene follows its own
        scenes = got[TOPIC_RIS]
        assert scenes
        (entity,) = scenes[-1][1]["entities"]
        one = core.colour(core.COLOUR_BIT_1)
        assert "".join("1" if c["color"] == one else "0" for c in entity["cubes"]) == last
        assert entity["frame_id"] == "ris_pred"
        # the JSON channel carries the bus's payload as it came, stamp and all
        assert got[keys.RIS_APPLIED][-1][1]["hex"] == bits_to_hex(last)

        tf = frames["ris_pred"]
        assert tf["parent_frame_id"] == "world"
        assert tf["translation"] == {"x": 1.2, "y": -0.3, "z": 2.1}
        q = by_hand_quat(*ATTITUDE_NWU_RAD)
        assert all(math.isclose(tf["rotation"][k], q[k], abs_tol=1e-12) for k in "xyzw")
        t_ns = tf["timestamp"]["sec"] * 10**9 + tf["timestamp"]["nsec"]
        assert [m for m in got[TOPIC_TRANSFORMS] if m[0] == t_ns]  # logged at the pose's time
        # uav/state: NED (0.5, 0.25, -1.5) is NWU (0.5, -0.25, 1.5)
        assert frames["uav_ekf"]["translation"] == {"x": 0.5, "y": -0.25, "z": 1.5}
