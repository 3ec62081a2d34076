"""The messages that travel on the bus. Units and frames are in every field name;
times are integer nanoseconds. ``t_fc_*`` fields are the flight controller's boot
clock, every other ``t_*`` field is the local clock (``time.time_ns``) of the host
that wrote it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Literal

from schemas.base import _ENCODER, BITS_RE, HEX_RE, Message, SchemaError, Vec3, describe

PoseMethod = Literal["forward", "last_ekf"]
RisMode = Literal["active", "off", "static", "alternate"]
Solver = Literal["paper", "exact"]
# What a config actually is, whatever the mode: alternate toggles optimal and off.
ConfigKind = Literal["optimal", "off", "static"]


# Messages that carry a pattern: 65536 bytes hold the bits and hex of a board of
# 50 000 elements, 400 times the paper's.
PATTERN_PAYLOAD_BYTES = 65536

TWO_PI = 2 * 3.141592653589793
POSITION_LIMIT_M = 1e5  # 100 km from the origin: no indoor or field flight goes further
LEVEL_LIMIT_DB = 1000.0  # a gain or level past +-1000 dB is no measurement


@dataclass(frozen=True, slots=True)
class UavState(Message):
    """The flight controller's EKF state and filtered IMU sample (key uav/state)."""

    SCHEMA_NAME = "liveris.UavState"
    STAMP_FIELD = "t_rx_ns"

    seq: int = field(metadata=describe("Sample counter of the publishing mav_ingest"))
    t_rx_ns: int = field(metadata=describe("Local time the newest part was received"))
    position_ned_m: Vec3 = field(metadata=describe("EKF position from the EKF origin, NED"))
    velocity_ned_m_s: Vec3 = field(metadata=describe("EKF velocity, NED"))
    attitude_ned_rad: Vec3 = field(
        metadata=describe("EKF ZYX Euler angles [roll, pitch, yaw] of FRD body in NED")
    )
    accel_body_m_s2: Vec3 = field(
        metadata=describe("Filtered IMU specific force, body FRD (level at rest: z = -g)")
    )
    gyro_body_rad_s: Vec3 = field(metadata=describe("Filtered IMU angular rate, body FRD"))
    t_fc_position_ns: int | None = field(
        default=None, metadata=describe("Flight-controller time of the position/velocity part")
    )
    t_fc_attitude_ns: int | None = field(
        default=None, metadata=describe("Flight-controller time of the attitude part")
    )
    t_fc_imu_ns: int | None = field(
        default=None, metadata=describe("Flight-controller time of the IMU part")
    )
    t_sample_ns: int | None = field(
        default=None,
        metadata=describe(
            "Local time of the newest EKF/IMU sample (flight-controller time mapped by "
            "TIMESYNC); consumers fall back to t_rx_ns when absent"
        ),
    )

    LIMITS = (
        ("position_ned_m", POSITION_LIMIT_M),
        ("velocity_ned_m_s", 100.0),
        ("attitude_ned_rad", TWO_PI),
        ("accel_body_m_s2", 1000.0),  # ~100 g: no IMU on a quadcopter reads more
        ("gyro_body_rad_s", 100.0),
    )

    @property
    def t_ref_ns(self) -> int:
        """The local time the state describes: the start of the prediction horizon."""
        return self.t_sample_ns if self.t_sample_ns is not None else self.t_rx_ns


@dataclass(frozen=True, slots=True)
class RisPose(Message):
    """Predicted pose of the RIS centre at t_target_ns (key ris/pose_pred)."""

    SCHEMA_NAME = "liveris.RisPose"
    STAMP_FIELD = "t_target_ns"  # the time the pose is for
    LIMITS = (
        ("position_nwu_m", POSITION_LIMIT_M),
        ("attitude_nwu_rad", TWO_PI),
        ("position_ned_m", POSITION_LIMIT_M),
        ("attitude_ned_rad", TWO_PI),
    )

    seq: int = field(metadata=describe("seq of the UavState this prediction came from"))
    t_target_ns: int = field(metadata=describe("Local time the pose is predicted for"))
    position_nwu_m: Vec3 = field(metadata=describe("RIS centre position, NWU"))
    attitude_nwu_rad: Vec3 = field(
        metadata=describe("ZYX Euler angles [roll, pitch, yaw] of FLU body in NWU")
    )
    position_ned_m: Vec3 = field(metadata=describe("RIS centre position, NED"))
    attitude_ned_rad: Vec3 = field(
        metadata=describe("ZYX Euler angles [roll, pitch, yaw] of FRD body in NED")
    )
    method: PoseMethod = field(metadata=describe("forward propagation or the last EKF estimate"))
    t_pred_ns: int = field(default=0, metadata=describe("Prediction horizon used"))
    t_rx_ns: int | None = field(default=None, metadata=describe("t_rx_ns of the source state"))
    stationary: bool = field(default=False, metadata=describe("Vehicle judged stationary"))
    gyro_bias_body_rad_s: Vec3 | None = field(
        default=None, metadata=describe("Gyro bias estimate applied, body FRD")
    )
    accel_bias_body_m_s2: Vec3 | None = field(
        default=None, metadata=describe("Accelerometer bias estimate applied, body FRD")
    )

    def check(self) -> None:
        if self.t_pred_ns > self.t_target_ns:  # its source would lie before any time
            raise SchemaError("RisPose", "t_pred_ns", "longer than t_target_ns")


@dataclass(frozen=True, slots=True)
class RisConfig(Message):
    """A RIS pattern chosen for a pose (key ris/config)."""

    SCHEMA_NAME = "liveris.RisConfig"
    STAMP_FIELD = "t_target_ns"  # none on a config without a pose (off, static)
    LIMITS = (("h_eff_db", LEVEL_LIMIT_DB), ("c_rad", TWO_PI))
    MAX_PAYLOAD_BYTES = PATTERN_PAYLOAD_BYTES

    seq: int = field(metadata=describe("seq of the source UavState"))
    bits: str = field(metadata=describe("Element states, '0'/'1', element 0 first; 1 = 180 deg"))
    hex: str = field(
        metadata=describe(
            "bits as upper-case hex, element 0 the most significant bit, "
            "zero-padded at the end to whole digits"
        )
    )
    mode: RisMode = field(metadata=describe("Optimizer mode that produced this config"))
    solver: Solver = field(metadata=describe("Solver used for the optimal pattern"))
    h_eff_db: float = field(
        metadata=describe("20 log10 |h_eff| of eqs. (1)-(2) at the pose, no antenna gains")
    )
    c_rad: float = field(metadata=describe("Common phase C of the pattern, [0, 2 pi)"))
    kind: ConfigKind = field(default="optimal", metadata=describe("optimal, off or static"))
    t_target_ns: int | None = field(default=None, metadata=describe("t_target_ns of the pose"))
    t_source_ns: int | None = field(
        default=None, metadata=describe("Local time of the uav/state sample it came from")
    )

    def check(self) -> None:
        if not BITS_RE.fullmatch(self.bits):
            raise SchemaError("RisConfig", "bits", "must be a non-empty string of 0 and 1")
        if not HEX_RE.fullmatch(self.hex):
            raise SchemaError("RisConfig", "hex", "must be upper-case hex digits")
        if self.hex != bits_to_hex(self.bits):
            raise SchemaError("RisConfig", "hex", f"does not match bits ({bits_to_hex(self.bits)})")


AppliedSource = Literal["config", "fallback", "startup"]


@dataclass(frozen=True, slots=True)
class RisApplied(Message):
    """A pattern the RIS board acknowledged with #OK (key ris/applied)."""

    SCHEMA_NAME = "liveris.RisApplied"
    STAMP_FIELD = "t_applied_ns"
    MAX_PAYLOAD_BYTES = PATTERN_PAYLOAD_BYTES

    seq: int = field(metadata=describe("seq of the config it came from (-1: none)"))
    hex: str = field(metadata=describe("Pattern as sent to the board, element 0 = MSB"))
    t_sent_ns: int = field(metadata=describe("Local time the command's first byte was written"))
    t_applied_ns: int = field(metadata=describe("Local time the board's #OK was read"))
    rtt_ns: int = field(metadata=describe("t_applied_ns - t_sent_ns"))
    source: AppliedSource = field(
        metadata=describe("config, fallback (no fresh config) or startup")
    )
    kind: ConfigKind | None = field(default=None, metadata=describe("kind of the source config"))
    mode: RisMode | None = field(default=None, metadata=describe("mode of the source config"))
    t_target_ns: int | None = field(default=None, metadata=describe("t_target_ns of the config"))
    t_source_ns: int | None = field(default=None, metadata=describe("t_source_ns of the config"))
    delay_ns: int | None = field(
        default=None,
        metadata=describe(
            "Source sample to latch: t_sent_ns plus the command's wire time at the "
            "baud rate, minus t_source_ns (what t_pred should be)"
        ),
    )

    def check(self) -> None:
        if not HEX_RE.fullmatch(self.hex):
            raise SchemaError("RisApplied", "hex", "must be upper-case hex digits")


@dataclass(frozen=True, slots=True)
class RisLatched(Message):
    """A pattern the (simulated) board latched (key ris/latched)."""

    SCHEMA_NAME = "liveris.RisLatched"
    STAMP_FIELD = "t_ns"
    MAX_PAYLOAD_BYTES = PATTERN_PAYLOAD_BYTES

    t_ns: int = field(metadata=describe("Local time the board latched the pattern"))
    hex: str = field(metadata=describe("The latched pattern, element 0 = MSB"))

    def check(self) -> None:
        if not HEX_RE.fullmatch(self.hex):
            raise SchemaError("RisLatched", "hex", "must be upper-case hex digits")


@dataclass(frozen=True, slots=True)
class McsPose(Message):
    """Motion-capture truth of the RIS centre (key mcs/pose)."""

    SCHEMA_NAME = "liveris.McsPose"
    STAMP_FIELD = "t_ns"
    LIMITS = (
        ("position_nwu_m", POSITION_LIMIT_M),
        ("attitude_nwu_rad", TWO_PI),
        ("body_position_nwu_m", POSITION_LIMIT_M),
    )

    t_ns: int = field(metadata=describe("Local time of the capture"))
    position_nwu_m: Vec3 = field(metadata=describe("RIS centre position, NWU"))
    attitude_nwu_rad: Vec3 = field(
        metadata=describe("ZYX Euler angles [roll, pitch, yaw] of FLU body in NWU")
    )
    body_position_nwu_m: Vec3 | None = field(
        default=None,
        metadata=describe(
            "Tracked body origin, NWU (the RIS is carried through the lever arm, eq. 13)"
        ),
    )


@dataclass(frozen=True, slots=True)
class VnaS21(Message):
    """One VNA sweep of the time-gated RIS path (key vna/s21)."""

    SCHEMA_NAME = "liveris.VnaS21"
    STAMP_FIELD = "t_ns"
    LIMITS = (("s21_db", LEVEL_LIMIT_DB), ("s21_band_avg_db", LEVEL_LIMIT_DB))

    t_ns: int = field(metadata=describe("Local time of the sweep"))
    s21_db: float = field(metadata=describe("|S21| at the carrier, dB"))
    s21_band_avg_db: float | None = field(
        default=None, metadata=describe("|S21| power-averaged over the band, dB")
    )


LogLevel = Literal["debug", "info", "warning", "error", "critical"]
LOG_TEXT_MAX_CHARS = 1000  # a line, not a dump: the payload limit is 4 KiB
SERVICE_NAME_RE = re.compile(r"[a-z][a-z0-9_-]{0,63}")


@dataclass(frozen=True, slots=True)
class LogRecord(Message):
    """A service's warning or error, as it logged it (key liveris/log/<service>)."""

    SCHEMA_NAME = "liveris.LogRecord"
    STAMP_FIELD = "t_ns"

    t_ns: int = field(metadata=describe("Local time the line was logged"))
    service: str = field(metadata=describe("Name of the service that logged it"))
    level: LogLevel = field(metadata=describe("Python logging level, lower case"))
    text: str = field(metadata=describe("The line, without the service's name before it"))

    def check(self) -> None:
        if not SERVICE_NAME_RE.fullmatch(self.service):
            raise SchemaError("LogRecord", "service", "must be a service name ([a-z0-9_-])")
        if len(self.text) > LOG_TEXT_MAX_CHARS:
            raise SchemaError("LogRecord", "text", f"longer than {LOG_TEXT_MAX_CHARS} characters")

    def encode(self) -> bytes:
        # The decoder counts brackets to refuse deep nesting before parsing (schemas/base.py);
        # a line's own brackets go as \u escapes, which every JSON reader reads as the same text.
        out = Message.encode(self).decode()  # (slots dataclass: no zero-argument super)
        plain = _ENCODER.encode(self.text)
        head, sep, tail = out.rpartition(plain)  # after service and level, before the stamp
        escaped = plain.replace("[", "\\u005b").replace("{", "\\u007b")
        return (head + escaped + tail).encode() if sep else out.encode()


def bits_to_hex(bits: str) -> str:
    """'0'/'1' string (element 0 = MSB) to upper-case hex, zero-padded on the right."""
    padded = bits + "0" * (-len(bits) % 4)
    return f"{int(padded, 2):0{len(padded) // 4}X}"


def hex_to_bits(hex_digits: str, n_elements: int) -> str:
    """Inverse of bits_to_hex for a board of n_elements."""
    n_digits = -(-n_elements // 4)
    if len(hex_digits) != n_digits:
        raise ValueError(f"expected {n_digits} hex digits for {n_elements} elements")
    return f"{int(hex_digits, 16):0{n_digits * 4}b}"[:n_elements]


ALL_MESSAGES: tuple[type[Message], ...] = (
    UavState,
    RisPose,
    RisConfig,
    RisApplied,
    RisLatched,
    McsPose,
    VnaS21,
)
