"""Small synthetic recordings for tests (not a test module)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from liveris.kernel.mcap_io import FlightWriter
from schemas import McsPose, RisApplied, RisConfig, RisLatched, UavState, VnaS21, bits_to_hex, keys
from schemas.messages import LogRecord, RisPose

MS = 1_000_000
G = 9.80665

# A UavState as a JSON object (liveris propagate --state reads one).
STATE = {
    "seq": 3,
    "t_rx_ns": 5_000_000_000,
    "position_ned_m": [1.2, 0.0, -2.265],
    "velocity_ned_m_s": [0.2, 0.0, 0.0],
    "attitude_ned_rad": [0.0, 0.0, 0.0],
    "accel_body_m_s2": [0.0, 0.0, -9.80665],
    "gyro_body_rad_s": [0.0, 0.0, 0.0],
}


def config(seq: int, bits: str | None = None, **kw: object) -> RisConfig:
    """A valid 120-element ris/config; bits default to a pattern unique to seq."""
    bits = bits or format(seq % (1 << 16), "016b") + "0" * 104
    return RisConfig(
        seq=seq,
        bits=bits,
        hex=bits_to_hex(bits),
        mode="active",
        solver="paper",
        h_eff_db=-60.0,
        c_rad=0.0,
        **kw,
    )  # type: ignore[arg-type]


def tiny_flight(
    path: Path,
    seconds: float = 3.0,
    extra: Iterable[tuple[str, bytes]] = (),
    chunk_size: int = 1 << 20,
    finish: bool = True,
    start_ns: int = 0,
    north_m: float = 0.01,
    yaw_ned_rad: float = 0.0,
    metadata: dict[str, str] | None = None,
    records: Iterable[tuple[str, dict[str, str]]] = (),
) -> Path:
    """A still hover north_m (1 cm) north of the truth, yawed yaw_ned_rad from it,
    alternating optimal (-60 dB) and off (-75 dB), its first state at start_ns; extra
    samples (topic, payload) go in first. Without finish, what a killed recorder leaves
    (every chunk flushed, no summary). ``records``: metadata records besides the run's
    (a service's settings)."""
    n = int(seconds * 50)
    with open(path, "wb") as f:
        w = FlightWriter(f, chunk_size=chunk_size, metadata=metadata)
        for name, values in records:
            w.add_metadata(name, values)
        for topic, payload in extra:
            w.add(topic, payload, 0)
        for k in range(2 * n):
            t = start_ns + k * 10 * MS
            w.add(
                "mcs/pose",
                McsPose(
                    t_ns=t, position_nwu_m=(0.0, 0.0, 2.0), attitude_nwu_rad=(0.0, 0.0, 0.0)
                ).encode(),
                t,
            )
        for k in range(n):
            t = start_ns + k * 20 * MS
            w.add(
                "uav/state",
                UavState(
                    seq=k,
                    t_rx_ns=t,
                    position_ned_m=(north_m, 0.0, -2.265),
                    velocity_ned_m_s=(0.0, 0.0, 0.0),
                    attitude_ned_rad=(0.0, 0.0, yaw_ned_rad),
                    accel_body_m_s2=(0.0, 0.0, -G),
                    gyro_body_rad_s=(0.0, 0.0, 0.0),
                ).encode(),
                t,
            )
            hex_ = "F" * 30 if k % 2 == 0 else "0" * 30
            kind = "optimal" if k % 2 == 0 else "off"
            w.add("ris/latched", RisLatched(t_ns=t + 1 * MS, hex=hex_).encode(), t + MS)
            w.add(
                "ris/applied",
                RisApplied(
                    seq=k,
                    hex=hex_,
                    t_sent_ns=t,
                    t_applied_ns=t + 2 * MS,
                    rtt_ns=2 * MS,
                    source="config",
                    kind=kind,
                    mode="alternate",
                ).encode(),
                t + 2 * MS,
            )
            w.add(
                "vna/s21",
                VnaS21(t_ns=t + 10 * MS, s21_db=-60.0 if k % 2 == 0 else -75.0).encode(),
                t + 10 * MS,
            )
        if finish:
            w.finish()
        else:
            w.flush()
    return path


# --- a flight for what liveris view draws (eval --foxglove, replay into a view) ----
DRAWN_T0_NS = 1_765_000_000_000_000_000  # a flight in December 2025
N_STATES = 100  # 2 s at 50 Hz
OFFSET_NWU_M = (0.03, -0.04, 0.0)  # each prediction 5 cm from the truth (3-4-5)
LAST_BITS = "1" * 7 + "0" * 100 + "1" * 13


def bits_of(k: int) -> str:
    return LAST_BITS if k == N_STATES - 1 else format(k, "b").rjust(120, "0")


def drawn_flight(path: Path) -> Path:
    """A 2 s hover, truth at 100 Hz, every prediction 5 cm off the truth at its target
    time, a pattern per state, and a warning from the driver; in log-time order, as a
    recorder writes (a replay at full speed goes in file order)."""
    out: list[tuple[int, str, bytes]] = []
    for k in range(2 * N_STATES + 4):
        t = DRAWN_T0_NS + k * 10 * MS
        truth = McsPose(t_ns=t, position_nwu_m=(0.0, 0.0, 2.0), attitude_nwu_rad=(0, 0, 0.5))
        out.append((t, keys.MCS_POSE, truth.encode()))
    for k in range(N_STATES):
        t = DRAWN_T0_NS + k * 20 * MS
        state = UavState(
            seq=k,
            t_rx_ns=t,
            position_ned_m=(0.0, 0.0, -2.0),
            velocity_ned_m_s=(0.0, 0.0, 0.0),
            attitude_ned_rad=(0.0, 0.0, -0.5),
            accel_body_m_s2=(0.0, 0.0, -G),
            gyro_body_rad_s=(0.0, 0.0, 0.0),
        )
        out.append((t, keys.UAV_STATE, state.encode()))
        x, y, z = OFFSET_NWU_M
        pose = RisPose(
            seq=k,
            t_target_ns=t + 13 * MS,
            position_nwu_m=(x, y, 2.0 + z),
            attitude_nwu_rad=(0.0, 0.0, 0.5),
            position_ned_m=(x, -y, -2.0 - z),
            attitude_ned_rad=(0.0, 0.0, -0.5),
            method="forward",
        )
        out.append((t + 1 * MS, keys.RIS_POSE_PRED, pose.encode()))
        applied = RisApplied(
            seq=k,
            hex=bits_to_hex(bits_of(k)),
            t_sent_ns=t + 2 * MS,
            t_applied_ns=t + 4 * MS,
            rtt_ns=2 * MS,
            source="config",
            t_source_ns=t,
        )
        out.append((t + 4 * MS, keys.RIS_APPLIED, applied.encode()))
    warning = LogRecord(
        t_ns=DRAWN_T0_NS + 5 * MS, service="ris-driver", level="warning", text="late [#OK]"
    )
    out.append((DRAWN_T0_NS + 5 * MS, keys.log_key("ris-driver"), warning.encode()))
    out.append((DRAWN_T0_NS, "other/topic", b'{"x": 1}'))  # of no schema: copied
    with open(path, "wb") as f:
        w = FlightWriter(f)
        for t, topic, payload in sorted(out, key=lambda m: m[0]):
            w.add(topic, payload, t)
        w.finish()
    return path
