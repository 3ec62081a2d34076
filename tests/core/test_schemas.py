"""Messages: round trips, rejection of bad shapes and non-finite numbers, JSON Schema."""

from __future__ import annotations

import json
import re
from typing import Any

import pytest

from schemas import (
    ALL_MESSAGES,
    McsPose,
    RisApplied,
    RisConfig,
    RisLatched,
    RisPose,
    SchemaError,
    UavState,
    VnaS21,
    bits_to_hex,
    hex_to_bits,
)

STATE = {
    "seq": 7,
    "t_rx_ns": 1_000_000_000,
    "position_ned_m": [1.0, 2.0, -3.0],
    "velocity_ned_m_s": [0.1, 0.0, 0.0],
    "attitude_ned_rad": [0.01, -0.02, 1.5],
    "accel_body_m_s2": [0.0, 0.0, -9.81],
    "gyro_body_rad_s": [0.0, 0.0, 0.1],
    "t_fc_imu_ns": 123_000,
}


def test_uav_state_round_trip() -> None:
    state = UavState.from_dict(STATE)
    again = UavState.decode(state.encode())
    assert again == state
    assert again.position_ned_m == (1.0, 2.0, -3.0)
    assert again.t_ref_ns == STATE["t_rx_ns"]  # no t_sample_ns: falls back to receive time


@pytest.mark.parametrize(
    ("field", "value", "needle"),
    [
        ("position_ned_m", [1.0, 2.0], "UavState.position_ned_m: expected 3 numbers, got 2"),
        ("position_ned_m", [1, 2, 3, 4], "expected 3 numbers, got 4"),
        ("velocity_ned_m_s", 1.0, "UavState.velocity_ned_m_s: expected 3 numbers"),
        ("velocity_ned_m_s", "abc", "expected 3 numbers"),
        ("gyro_body_rad_s", [0, "x", 0], "gyro_body_rad_s[1]: expected a number"),
        ("seq", 1.5, "UavState.seq: expected an integer"),
        ("seq", True, "UavState.seq: expected an integer"),
        ("t_rx_ns", None, "UavState.t_rx_ns: is required"),
    ],
)
def test_wrong_shapes_are_rejected_with_the_field_named(
    field: str, value: object, needle: str
) -> None:
    with pytest.raises(SchemaError) as err:
        UavState.decode(json.dumps({**STATE, field: value}))
    assert needle in str(err.value)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity"])
def test_non_finite_json_is_rejected(token: str) -> None:
    text = json.dumps(STATE).replace("-9.81", token)
    with pytest.raises(SchemaError, match="non-finite"):
        UavState.decode(text)


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_values_are_rejected_when_built(value: float) -> None:
    with pytest.raises(SchemaError, match=r"accel_body_m_s2\[2\]: must be finite"):
        UavState.from_dict({**STATE, "accel_body_m_s2": [0.0, 0.0, value]})


def test_missing_unknown_and_garbage() -> None:
    with pytest.raises(SchemaError, match="UavState.gyro_body_rad_s: is missing"):
        UavState.from_dict({k: v for k, v in STATE.items() if k != "gyro_body_rad_s"})
    with pytest.raises(SchemaError, match="UavState.speed: unknown field"):
        UavState.from_dict({**STATE, "speed": 1.0})
    with pytest.raises(SchemaError, match="not valid JSON"):
        UavState.decode(b"\xff{")
    with pytest.raises(SchemaError, match="expected a JSON object"):
        UavState.decode(b"[1, 2, 3]")


def test_encoding_refuses_non_finite_and_is_compact_json() -> None:
    payload = UavState.from_dict(STATE).encode()
    assert json.loads(payload)["accel_body_m_s2"] == [0.0, 0.0, -9.81]


def _config(**kw: object) -> dict:
    base = {
        "seq": 1,
        "bits": "1" + "0" * 119,
        "hex": "8" + "0" * 29,
        "mode": "active",
        "solver": "paper",
        "h_eff_db": -60.0,
        "c_rad": 0.5,
    }
    return {**base, **kw}


def test_ris_config_checks_bits_and_hex_agree() -> None:
    assert RisConfig.from_dict(_config()).hex == "8" + "0" * 29
    with pytest.raises(SchemaError, match="RisConfig.hex: does not match bits"):
        RisConfig.from_dict(_config(hex="4" + "0" * 29))
    with pytest.raises(SchemaError, match="RisConfig.bits"):
        RisConfig.from_dict(_config(bits="0120"))
    with pytest.raises(SchemaError, match="RisConfig.mode: expected one of"):
        RisConfig.from_dict(_config(mode="sleepy"))
    with pytest.raises(SchemaError, match="RisConfig.hex: must be upper-case"):
        RisConfig.from_dict(_config(hex="8" + "0" * 28 + "g"))


def test_hex_is_msb_first_and_padded_on_the_right() -> None:
    assert bits_to_hex("1000") == "8"
    assert bits_to_hex("0001") == "1"
    assert bits_to_hex("101") == "A"  # 101 + pad 0 = 1010
    assert bits_to_hex("1" * 120) == "F" * 30
    assert hex_to_bits("A", 3) == "101"
    assert hex_to_bits("8" + "0" * 29, 120) == "1" + "0" * 119


def test_json_schema_matches_the_contract() -> None:
    contract = {
        UavState: {
            "seq",
            "t_rx_ns",
            "position_ned_m",
            "velocity_ned_m_s",
            "attitude_ned_rad",
            "accel_body_m_s2",
            "gyro_body_rad_s",
        },
        RisPose: {
            "seq",
            "t_target_ns",
            "position_nwu_m",
            "attitude_nwu_rad",
            "position_ned_m",
            "attitude_ned_rad",
            "method",
        },
        RisConfig: {"seq", "bits", "hex", "mode", "solver", "h_eff_db", "c_rad"},
        RisApplied: {"seq", "hex", "t_sent_ns", "t_applied_ns", "rtt_ns", "source"},
        RisLatched: {"t_ns", "hex"},
        McsPose: {"t_ns", "position_nwu_m", "attitude_nwu_rad"},  # what import writes, eval reads
        VnaS21: {"t_ns", "s21_db"},
    }
    for cls in ALL_MESSAGES:
        schema = cls.json_schema()
        assert schema["type"] == "object"
        assert schema["additionalProperties"] is False
        assert contract[cls] <= set(schema["properties"])
        assert contract[cls] == set(schema["required"])
        json.dumps(schema)  # serialisable as an MCAP schema record
    vec = UavState.json_schema()["properties"]["position_ned_m"]
    assert vec["type"] == "array" and vec["minItems"] == vec["maxItems"] == 3
    assert RisPose.json_schema()["properties"]["method"]["enum"] == ["forward", "last_ekf"]
    assert UavState.json_schema()["properties"]["t_fc_imu_ns"]["type"] == ["integer", "null"]


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("position_ned_m", [2e5, 0, 0]),
        ("velocity_ned_m_s", [0, 0, 150]),
        ("attitude_ned_rad", [0, 0, 7.0]),
        ("accel_body_m_s2", [0, 0, -2000]),
        ("gyro_body_rad_s", [500, 0, 0]),
    ],
)
def test_out_of_range_states_are_rejected(field: str, value: list) -> None:
    with pytest.raises(SchemaError, match=f"UavState.{field}: out of range"):
        UavState.from_dict({**STATE, field: value})


# --- hostile payloads: refused as SchemaError, before parsing where they would cost ----
DEEP = b"[" * 100_000 + b"]" * 100_000  # RecursionError in the json parser


@pytest.mark.parametrize("cls", ALL_MESSAGES)
@pytest.mark.parametrize(
    "payload",
    [
        DEEP,
        b"[" * 3000,  # unbalanced, still deep
        b'{"seq": ' + b"[" * 500 + b"]" * 500 + b"}",  # deep inside a field
        b"[" + b"0," * 2_500_000 + b"0]",  # 5 MB
        b'{"seq": 1' + b"0" * 5000 + b"}",  # an integer of 5000 digits
        b'{"position_ned_m": [1' + b"0" * 400 + b", 0, 0]}",  # no float can hold it
        b"\xff\xfe",
    ],
    ids=["deep", "unbalanced", "deep-field", "5MB", "5000-digits", "float-overflow", "not-utf8"],
)
def test_hostile_payloads_raise_schema_error_only(cls: type, payload: bytes) -> None:
    with pytest.raises(SchemaError, match=f"^{cls.__name__}[.:]"):
        cls.decode(payload)


def test_a_payload_is_bounded_by_its_shape() -> None:
    ok = UavState.from_dict(STATE).encode()
    assert UavState.decode(ok)  # seven arrays/objects: the object, five vectors, the stamp
    with pytest.raises(SchemaError, match="8 arrays/objects, at most 7"):
        UavState.decode(ok.replace(b'"seq":7', b'"seq":[7]'))
    with pytest.raises(SchemaError, match="more than 4096"):
        UavState.decode(ok + b" " * 4096)
    # a pattern message takes a large board: 4096 elements is 4096 + 1024 characters
    bits = "1" * 4096
    big = RisLatched(t_ns=1, hex=bits_to_hex(bits))
    assert RisLatched.decode(big.encode()) == big


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("t_rx_ns", -1),  # what killed the recorder: MCAP times are unsigned
        ("t_fc_imu_ns", -5),
        ("t_rx_ns", 2**63),
        ("t_rx_ns", 2**62 + 1),  # its prediction, 13 ms later, overflowed near 2**63
        ("seq", 2**63),
        ("seq", -(2**63) - 1),
        ("t_sample_ns", 10**30),  # what made eval overflow
    ],
)
def test_integers_are_int64_and_times_within_0_and_2_pow_62(field: str, value: int) -> None:
    with pytest.raises(SchemaError, match=f"UavState.{field}: out of range"):
        UavState.from_dict({**STATE, field: value})
    with pytest.raises(SchemaError, match=f"UavState.{field}: out of range"):
        UavState.decode(json.dumps({**STATE, field: value}))


def test_integer_bounds_are_in_the_json_schema() -> None:
    props = UavState.json_schema()["properties"]
    assert (props["t_rx_ns"]["minimum"], props["t_rx_ns"]["maximum"]) == (0, 2**62)
    assert UavState.from_dict({**STATE, "t_rx_ns": 2**62}).t_rx_ns == 2**62  # year 2116
    assert (props["seq"]["minimum"], props["seq"]["maximum"]) == (-(2**63), 2**63 - 1)
    assert RisApplied.json_schema()["properties"]["delay_ns"]["minimum"] == -(2**63)


VALID = {
    UavState: STATE,
    RisPose: {
        "seq": 1,
        "t_target_ns": 5,
        "position_nwu_m": [0.0, 0.0, 2.0],
        "attitude_nwu_rad": [0.0, 0.0, 0.0],
        "position_ned_m": [0.0, 0.0, -2.0],
        "attitude_ned_rad": [0.0, 0.0, 0.0],
        "method": "forward",
    },
    McsPose: {"t_ns": 5, "position_nwu_m": [0.0, 0.0, 2.0], "attitude_nwu_rad": [0.0, 0.0, 0.0]},
    VnaS21: {"t_ns": 5, "s21_db": -60.0},
}


@pytest.mark.parametrize(
    ("cls", "field"),
    [
        (UavState, "position_ned_m"),
        (RisPose, "position_nwu_m"),
        (McsPose, "attitude_nwu_rad"),
        (VnaS21, "s21_db"),
    ],
)
def test_an_integer_too_large_for_a_float_is_a_schema_error(cls: type, field: str) -> None:
    """float(10**400) raises OverflowError: it escaped decoding, a callback traceback per
    sample in four services and a traceback from eval."""
    huge = 10**400
    value = [huge, 0, 0] if isinstance(VALID[cls][field], list) else huge
    obj = {**VALID[cls], field: value}
    assert cls.from_dict(VALID[cls])  # the rest is valid
    with pytest.raises(SchemaError, match=f"^{cls.__name__}.{field}.*out of range"):
        cls.from_dict(obj)
    with pytest.raises(SchemaError, match=f"^{cls.__name__}.{field}.*out of range"):
        cls.decode(json.dumps(obj))


def _examples() -> dict[type, Any]:
    from tests.support.recordings import config

    def state(t: int) -> UavState:
        return UavState.from_dict({**STATE, "t_rx_ns": t})

    def pose(t: int) -> RisPose:
        return RisPose(
            seq=1,
            t_target_ns=t,
            position_nwu_m=(1.2, 0.0, 2.0),
            attitude_nwu_rad=(0.0, 0.0, 0.0),
            position_ned_m=(1.2, 0.0, -2.0),
            attitude_ned_rad=(0.0, 0.0, 0.0),
            method="forward",
        )

    def applied(t: int) -> RisApplied:
        return RisApplied(
            seq=1, hex="0" * 30, t_sent_ns=t - 5, t_applied_ns=t, rtt_ns=5, source="config"
        )

    return {
        UavState: state,
        RisPose: pose,
        RisConfig: lambda t: config(1, t_target_ns=t),
        RisApplied: applied,
        RisLatched: lambda t: RisLatched(t_ns=t, hex="0" * 30),
        McsPose: lambda t: McsPose(
            t_ns=t, position_nwu_m=(0.0, 0.0, 2.0), attitude_nwu_rad=(0.0, 0.0, 0.0)
        ),
        VnaS21: lambda t: VnaS21(t_ns=t, s21_db=-60.0),
    }


EXAMPLES = _examples()


@pytest.mark.parametrize("cls", list(EXAMPLES), ids=lambda c: c.__name__)
def test_every_message_has_a_stamp_a_double_only_reader_reads_exactly(cls: type) -> None:
    """JavaScript's JSON (and so Foxglove's) has doubles only: a time of 2026 in ns,
    1.78e18, is past 2**53 and comes back rounded; its stamp's sec and nsec do not."""
    field = cls.STAMP_FIELD
    t_ns = 1_781_234_567_891_234_567  # 2026-06-12, odd to the last nanosecond
    assert field is not None and t_ns > 2**53
    msg = EXAMPLES[cls](t_ns)
    as_js = json.loads(msg.encode(), parse_int=float)  # every number a double
    assert int(as_js[field]) != t_ns  # what the issue saw: rounded
    stamp = as_js["stamp"]
    assert int(stamp["sec"]) * 1_000_000_000 + int(stamp["nsec"]) == t_ns
    assert stamp == {"sec": 1_781_234_567, "nsec": 891_234_567}
    # read back: the stamp is checked against its field, and a message without one
    # (a recording made before stamps) still reads
    assert cls.decode(msg.encode()) == msg
    assert cls.from_dict(msg.to_dict()) == msg
    schema = cls.json_schema()
    assert "stamp" in schema["properties"] and "stamp" not in schema["required"]


def test_a_config_without_a_target_time_has_no_stamp() -> None:
    from tests.support.recordings import config

    off = config(1)  # an off or static config is for no pose
    assert "stamp" not in json.loads(off.encode())
    with pytest.raises(SchemaError, match="says another time than t_target_ns"):
        RisConfig.from_dict({**off.to_dict(), "stamp": {"sec": 1, "nsec": 0}})


@pytest.mark.parametrize(
    ("stamp", "needle"),
    [
        ({"sec": 5, "nsec": 1}, "says another time than t_rx_ns"),
        ({"sec": 4, "nsec": 1_000_000_000}, "nsec must be in"),
        ({"sec": 5}, "expected {sec, nsec}"),
        ({"sec": 5.0, "nsec": 0}, "expected {sec, nsec}"),
        ([5, 0], "expected {sec, nsec}"),
        ({"sec": True, "nsec": 0}, "expected {sec, nsec}"),
    ],
)
def test_a_stamp_that_disagrees_is_refused(stamp: object, needle: str) -> None:
    obj = {**STATE, "stamp": stamp}
    with pytest.raises(SchemaError, match=f"UavState.stamp: {re.escape(needle)}"):
        UavState.decode(json.dumps(obj))
