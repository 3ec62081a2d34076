"""services/view/core.py against numbers derived by hand: NED -> NWU (docs/frames.md),
ZYX Euler angles as a product of axis quaternions, the element grid of the 10 x 12
RIS (liveris/kernel/ris.py) and its colours from the bits."""

from __future__ import annotations

import math

import pytest

from liveris.kernel.ris import Link, RisGeometry
from schemas.messages import LogRecord, McsPose, RisApplied, RisPose, UavState, bits_to_hex
from services.view import core
from tests.support import foxglove_schemas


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


# --- the painter -------------------------------------------------------------------
LINK = Link(tx_nwu_m=(-1.0, 0.0, 1.0), rx_nwu_m=(1.0, 0.0, 1.0))
MS = 1_000_000


def painter(max_scene_hz: float = core.MAX_SCENE_HZ) -> core.Painter:
    return core.Painter(RisGeometry(), LINK, (0.0, 0.0, 2.0), max_scene_hz=max_scene_hz)


def predicted(t_ns: int, position: tuple[float, float, float], yaw: float = 0.0) -> RisPose:
    return RisPose(
        seq=1,
        t_target_ns=t_ns,
        position_nwu_m=position,
        attitude_nwu_rad=(0.0, 0.0, yaw),
        position_ned_m=(position[0], -position[1], -position[2]),
        attitude_ned_rad=(0.0, 0.0, -yaw),
        method="forward",
    )


def captured(t_ns: int, position: tuple[float, float, float], yaw: float = 0.0) -> McsPose:
    return McsPose(t_ns=t_ns, position_nwu_m=position, attitude_nwu_rad=(0.0, 0.0, yaw))


def errors(drawn: list[core.Drawn]) -> list[dict]:
    return [d.obj for d in drawn if d.topic == core.TOPIC_PRED_ERROR]


def test_a_prediction_is_scored_against_the_truth_at_its_target_time() -> None:
    p = painter()
    # truth moves 1 cm north in 10 ms and yaws across +-pi (3.1 -> -3.1 rad: 0.083 the
    # short way); at 5 ms it is at 0.5 cm north, yaw 3.1 + 0.0416 = 3.1416
    assert errors(p.take(captured(1000 * MS, (0.0, 0.0, 2.0), 3.1), 1000 * MS)) == []
    # predicted before its truth came: scored when the truth brackets it
    assert errors(p.take(predicted(1005 * MS, (0.035, 0.04, 2.0), -3.13), 1005 * MS)) == []
    (err,) = errors(p.take(captured(1010 * MS, (0.01, 0.0, 2.0), -3.1), 1010 * MS))
    assert err["timestamp"] == {"sec": 1, "nsec": 5 * MS}
    assert err["position_error_cm"] == pytest.approx(5.0)  # (3 cm, 4 cm, 0): 5 cm
    # -3.13 - 3.14159 = -6.27159, wrapped +0.011593 rad = 0.6642 deg
    assert err["yaw_error_deg"] == pytest.approx(0.6642, abs=1e-4)
    assert err["roll_error_deg"] == 0 and err["method"] == "forward"
    # a prediction whose truth is already kept is scored at once
    (err,) = errors(p.take(predicted(1002 * MS, (0.002, 0.0, 2.0), 3.1), 1011 * MS))
    assert err["position_error_cm"] == pytest.approx(0.0, abs=1e-12)


def test_no_error_is_read_across_a_gap_of_the_truth_or_before_it() -> None:
    p = painter()
    p.take(captured(1000 * MS, (0.0, 0.0, 2.0)), 1000 * MS)
    p.take(captured(1200 * MS, (0.0, 0.0, 2.0)), 1200 * MS)  # 200 ms: a gap
    assert errors(p.take(predicted(1100 * MS, (0.0, 0.0, 2.0)), 1200 * MS)) == []
    assert errors(p.take(predicted(900 * MS, (0.0, 0.0, 2.0)), 1200 * MS)) == []  # before it
    assert errors(p.take(captured(1210 * MS, (0.0, 0.0, 2.0)), 1210 * MS)) == []  # not kept


def test_scenes_are_throttled_and_the_last_pattern_always_shows() -> None:
    p = painter(max_scene_hz=20.0)  # at most one scene per 50 ms
    bits = ["1" * k + "0" * (120 - k) for k in range(100)]
    shown = []
    for k, b in enumerate(bits):  # 100 patterns at 100 Hz (message time)
        applied = RisApplied(
            seq=k,
            hex=bits_to_hex(b),
            t_sent_ns=0,
            t_applied_ns=k * 10 * MS,
            rtt_ns=0,
            source="config",
        )
        shown += [d for d in p.take(applied, k * 10 * MS) if d.topic == core.TOPIC_RIS]
    # at 0, 50, ..., 950 ms: 20 of 100, each the pattern of its time
    assert [d.t_ns // MS for d in shown] == list(range(0, 1000, 50))
    one = core.colour(core.COLOUR_BIT_1)
    cubes = shown[-1].obj["entities"][0]["cubes"]
    assert sum(c["color"] == one for c in cubes) == 95
    # the last (99 ones, at 990 ms) was held back: out once its period is over
    assert p.flush(999 * MS) == []
    (last,) = p.flush(1000 * MS)
    cubes = last.obj["entities"][0]["cubes"]
    assert last.topic == core.TOPIC_RIS and sum(c["color"] == one for c in cubes) == 99
    assert p.flush(2000 * MS) == []  # and only once


def test_logs_latency_and_status_for_the_plots() -> None:
    p = painter()
    (log,) = p.take(LogRecord(t_ns=3 * MS, service="ris-driver", level="error", text="no #OK"), 3)
    assert log.topic == core.TOPIC_LOG
    assert log.obj == {
        "timestamp": {"sec": 0, "nsec": 3 * MS},
        "level": 4,  # foxglove.LogLevel ERROR
        "message": "no #OK",
        "name": "ris-driver",
        "file": "",
        "line": 0,
    }
    applied = RisApplied(
        seq=1,
        hex="0" * 30,
        t_sent_ns=20 * MS,
        t_applied_ns=31 * MS,
        rtt_ns=11 * MS,
        source="config",
        t_source_ns=2 * MS,
        delay_ns=19 * MS,
    )
    lat = next(d.obj for d in p.take(applied, 31 * MS) if d.topic == core.TOPIC_LATENCY)
    assert (lat["end_to_end_ms"], lat["delay_ms"], lat["board_rtt_ms"]) == (29.0, 19.0, 11.0)
    status = {
        "service": "predictor",
        "messages_in": 10,
        "rate_in_hz": 50.1,
        "last_error": "x",
        "fallback": True,
        "settings": {"t_pred_s": 0.013},
        "bus": {"namespace": "demo"},
        "board": {"rtt_ms": 11.5, "deep": {"deeper": {"x": 1}}},
        "nan": float("nan"),
    }
    (st,) = p.status([status, {"no": "service"}], 5 * MS)
    assert st.topic == "view/status/predictor"
    assert st.obj == {
        "timestamp": {"sec": 0, "nsec": 5 * MS},
        "service": "predictor",
        "messages_in": 10,
        "rate_in_hz": 50.1,
        "fallback": 1,
        "board.rtt_ms": 11.5,
    }


def _check_against(schema: dict, desc: object, where: str) -> None:
    """Every property of our JSON Schema is a field of Foxglove's definition, of its kind."""
    from google.protobuf.descriptor import FieldDescriptor as F

    numbers = {F.TYPE_DOUBLE, F.TYPE_FLOAT}
    integers = {
        F.TYPE_INT32,
        F.TYPE_INT64,
        F.TYPE_UINT32,
        F.TYPE_UINT64,
        F.TYPE_FIXED32,
        F.TYPE_ENUM,
    }
    for name, sub in schema.get("properties", {}).items():
        field = desc.fields_by_name.get(name)  # type: ignore[attr-defined]
        assert field is not None, f"{where}.{name}: not in Foxglove's definition"
        if sub.get("type") == "array":
            assert foxglove_schemas._repeated(field), f"{where}.{name}: not repeated"
            sub = sub["items"]
        kind = sub.get("type")
        if kind == "object":
            assert field.message_type is not None, f"{where}.{name}: not a message"
            if field.message_type.full_name in (
                "google.protobuf.Timestamp",
                "google.protobuf.Duration",
            ):
                assert set(sub["properties"]) == {"sec", "nsec"}
            else:
                _check_against(sub, field.message_type, f"{where}.{name}")
        else:
            want = {
                "number": numbers,
                "integer": integers,
                "string": {F.TYPE_STRING},
                "boolean": {F.TYPE_BOOL},
            }
            assert field.type in want[kind], f"{where}.{name}: {kind} is not its type {field.type}"


def test_our_json_schemas_of_foxglove_types_agree_with_foxglove() -> None:
    checked = set()
    for name, schema in core.DRAWN.values():
        if name.startswith("foxglove."):
            _check_against(schema, foxglove_schemas.message_class(name).DESCRIPTOR, name)
            checked.add(name)
    assert checked == {"foxglove.FrameTransforms", "foxglove.SceneUpdate", "foxglove.Log"}


def test_what_the_painter_draws_is_valid_for_foxglove() -> None:
    """Each drawn message parsed by protobuf against Foxglove's own definitions."""
    p = painter()
    drawn = p.take(predicted(1000 * MS, (0.0, 0.0, 2.0), 0.3), 1000 * MS)
    drawn += p.take(captured(1000 * MS, (0.0, 0.0, 2.0)), 1000 * MS)
    applied = RisApplied(
        seq=1, hex="F" * 30, t_sent_ns=0, t_applied_ns=0, rtt_ns=0, source="config"
    )
    drawn += p.take(applied, 1000 * MS)
    drawn += p.flush(2000 * MS)
    drawn += p.take(LogRecord(t_ns=1, service="view", level="critical", text="x"), 1)
    kinds = set()
    for d in drawn:
        name = core.schema_of(d.topic)[0]
        if name.startswith("foxglove."):
            foxglove_schemas.check(name, d.obj)
            kinds.add(d.topic)
    assert kinds == {core.TOPIC_TRANSFORMS, core.TOPIC_RIS, core.TOPIC_LINK, core.TOPIC_LOG}
    with pytest.raises(Exception, match="no field named"):  # the check does refuse
        foxglove_schemas.check("foxglove.Log", {"bogus": 1})


def test_what_is_no_service_s_status_is_left_out() -> None:
    p = painter()
    bogus: list = [
        [1, 2],  # not an object
        {"service": "x/../y"},  # no service's name
        {"no": "service"},
    ]
    assert p.status(bogus, 0) == []
    (st,) = p.status(
        [{"service": "x", "timestamp": 5, "big": 10**400, "inf": float("inf"), "n": 3}], 7
    )
    # its own timestamp and name stay; numbers no JSON reader holds are left out
    assert st.obj == {"timestamp": {"sec": 0, "nsec": 7}, "service": "x", "n": 3}


def test_one_message_stamped_in_the_future_does_not_freeze_the_drawing() -> None:
    p = painter()
    hour = 3600 * 10**9
    ones, zeros = "F" * 30, "0" * 30

    def applied(hex_: str, t_ns: int) -> list[core.Drawn]:
        a = RisApplied(seq=1, hex=hex_, t_sent_ns=0, t_applied_ns=t_ns, rtt_ns=0, source="config")
        return [d for d in p.take(a, t_ns) if d.topic == core.TOPIC_RIS]

    assert applied(ones, 1000 * MS + hour)  # a clock an hour ahead, once
    (scene,) = applied(zeros, 1000 * MS)  # then the real one: drawn at once
    assert {c["color"]["r"] for c in scene.obj["entities"][0]["cubes"]} == {core.COLOUR_BIT_0[0]}
    # the truth likewise: one capture an hour ahead, then the real ones go on
    p.take(captured(1000 * MS + hour, (0.0, 0.0, 2.0)), 0)
    p.take(captured(1000 * MS, (0.0, 0.0, 2.0)), 0)
    p.take(predicted(1005 * MS, (0.0, 0.03, 2.0)), 0)
    (err,) = errors(p.take(captured(1010 * MS, (0.0, 0.0, 2.0)), 0))
    assert err["position_error_cm"] == pytest.approx(3.0)


S = 1_000_000_000


def test_a_flood_of_lines_passes_a_few_then_a_count_a_period() -> None:
    t = core.LineThrottle(burst=3, period_ns=10 * S)
    passed = [t.admit("a", f"line {i}", i * S // 100) for i in range(100)]  # 100 in 1 s
    assert passed == [True] * 3 + [False] * 97
    assert t.due(9 * S) == []  # the period is not over
    assert t.due(10 * S) == [core.Suppressed("a", 97, "line 3", 10 * S)]
    # still coming: no new burst, only the count of the next period
    assert not any(t.admit("a", f"late {i}", 11 * S + i) for i in range(5))
    assert t.due(20 * S) == [core.Suppressed("a", 5, "late 0", 10 * S)]
    assert t.due(30 * S) == []  # a quiet period...
    assert t.admit("a", "again", 31 * S)  # ...and it has its burst again
    assert t.suppressed_total == 102


def test_a_quiet_kind_gets_its_burst_back_without_a_due() -> None:
    t = core.LineThrottle(burst=1, period_ns=10 * S)
    assert t.admit("a", "x", 0) and t.admit("a", "y", 10 * S)


def test_kinds_past_the_limit_share_one() -> None:
    t = core.LineThrottle(burst=1, period_ns=10 * S, max_kinds=2)
    assert t.admit("a", "", 0) and t.admit("b", "", 0)
    assert t.admit("c", "", 0)  # the first of the shared kind
    assert not t.admit("d", "d1", 0)  # shares c's burst
    assert t.due(10 * S) == [core.Suppressed(core.LineThrottle.OTHER, 1, "d1", 10 * S)]


def test_the_clients_limits_are_checked() -> None:
    with pytest.raises(ValueError, match="max_clients"):
        core.ViewConfig(max_clients=0)
    with pytest.raises(ValueError, match="max_clients_per_address: must be in 1..1024, got 0"):
        core.ViewConfig(max_clients_per_address=0)
    with pytest.raises(ValueError, match="max_client_backlog_mib"):
        core.ViewConfig(max_client_backlog_mib=0)
    with pytest.raises(ValueError, match="max_message_kib: must be in 1..2048"):
        core.ViewConfig(max_client_backlog_mib=2, max_message_kib=2049)
    cfg = core.ViewConfig(max_client_backlog_mib=2, max_message_kib=2048)
    assert (cfg.max_client_backlog_bytes, cfg.max_message_bytes) == (2 * 2**20, 2 * 2**20)


# --- who gets in (docs/foxglove.md, "Who gets in") --------------------------------------
@pytest.mark.parametrize(
    ("host", "address"),
    [
        ("127.0.0.1", "loopback"),
        ("127.200.3.4", "loopback"),  # all of 127/8 is this host
        ("::1", "loopback"),
        ("::ffff:127.0.0.1", "loopback"),  # a dual-stack listener's
        ("::ffff:192.0.2.7", "192.0.2.7"),
        ("192.0.2.7", "192.0.2.7"),
        ("2001:db8:0:1::5", "2001:db8:0:1::/64"),
        ("2001:db8:0:1:aaaa:bbbb:cccc:dddd", "2001:db8:0:1::/64"),  # the same host's /64
        ("2001:db8:0:2::5", "2001:db8:0:2::/64"),
        ("fe80::1%eth0", "fe80::/64"),
    ],
)
def test_the_address_a_host_is_counted_by(host: str, address: str) -> None:
    assert core.address_key(host) == address


def admission(**bounds: int) -> core.Admission:
    kw = dict(max_clients=2, max_per_address=2, max_pending=4, max_pending_per_address=2)
    return core.Admission(**{**kw, **bounds}, pending_timeout_ns=3 * S)


def test_pending_connections_hold_no_client_s_place() -> None:
    a = admission(max_clients=1, max_pending=8, max_pending_per_address=8)
    for i in range(7):  # seven that never ask
        assert a.arrive(i, "loopback", i) is None
    assert a.arrive("real", "loopback", 7) is None
    assert a.join("real") is None  # in: the seven took no place of a client's
    assert (a.clients, a.pending) == (1, 7)


def test_a_newcomer_takes_the_place_of_its_own_address_s_oldest_pending() -> None:
    a = admission()
    for c, t in (("a1", 0), ("b1", 1), ("a2", 2)):
        assert a.arrive(c, c[0].upper(), t) is None
    assert a.arrive("a3", "A", 3) == "a1"  # A had its 2: its oldest goes, B's stays
    assert a.arrive("a4", "A", 4) == "a2"
    assert a.arrive("b2", "B", 5) is None  # B had one of its 2
    assert a.pending == 4
    # all 4 taken: a third host's newcomer takes the place of the oldest of the address
    # that holds the most (A and B 2 each: the oldest of them, b1)
    assert a.arrive("c1", "C", 6) == "b1"
    assert a.arrive("c2", "C", 7) == "a3"  # now A 2, B 1, C 1
    assert a.join("c1") is None and a.join("b2") is None  # neither pushed out


def test_one_address_holds_at_most_its_share_of_the_clients() -> None:
    a = admission(max_clients=3, max_per_address=2, max_pending=8, max_pending_per_address=8)
    for c in ("a1", "a2", "a3", "b1", "c1"):
        a.arrive(c, c[0].upper(), 0)
    assert [a.join(c) for c in ("a1", "a2", "a3")] == [None, None, core.NO_ROOM_FOR_ADDRESS]
    assert a.join("b1") is None  # another host: the third place
    assert a.join("c1") == core.NO_ROOM  # all 3 taken
    assert (a.clients, a.clients_of("A"), a.pending) == (3, 2, 0)
    a.leave("a1")
    a.leave("a1")  # twice: nothing more
    a.arrive("a4", "A", 1)
    assert a.join("a4") is None  # A's place again
    assert a.clients_of("A") == 2


def test_a_pending_connection_expires_after_its_timeout() -> None:
    a = admission(max_pending=8, max_pending_per_address=8)
    for i, t in enumerate((0, 1 * S, 2 * S)):
        a.arrive(i, "A", t)
    assert a.expired(3 * S - 1) == []
    assert a.expired(3 * S) == [0]
    assert a.expired(5 * S) == [1, 2]
    assert a.pending == 0
