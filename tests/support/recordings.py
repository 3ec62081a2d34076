"""Small synthetic recordings for tests (not a test module)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from liveris.kernel.mcap_io import FlightWriter
from schemas import McsPose, RisApplied, RisConfig, RisLatched, UavState, VnaS21, bits_to_hex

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
    metadata: dict[str, str] | None = None,
) -> Path:
    """A still hover 1 cm off the truth, alternating optimal (-60 dB) and off (-75 dB);
    extra samples (topic, payload) go in first. Without finish, what a killed recorder
    leaves (every chunk flushed, no summary)."""
    n = int(seconds * 50)
    with open(path, "wb") as f:
        w = FlightWriter(f, chunk_size=chunk_size, metadata=metadata)
        for topic, payload in extra:
            w.add(topic, payload, 0)
        for k in range(2 * n):
            t = k * 10 * MS
            w.add(
                "mcs/pose",
                McsPose(
                    t_ns=t, position_nwu_m=(0.0, 0.0, 2.0), attitude_nwu_rad=(0.0, 0.0, 0.0)
                ).encode(),
                t,
            )
        for k in range(n):
            t = k * 20 * MS
            w.add(
                "uav/state",
                UavState(
                    seq=k,
                    t_rx_ns=t,
                    position_ned_m=(0.01, 0.0, -2.265),
                    velocity_ned_m_s=(0.0, 0.0, 0.0),
                    attitude_ned_rad=(0.0, 0.0, 0.0),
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
