"""A MAVLink 2 stream with line noise, for the fault tests and bench/faults.py."""

from __future__ import annotations

import os
import random
from dataclasses import dataclass

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink

G = 9.80665


@dataclass
class NoisyStream:
    data: bytes
    cycles: int
    intact: set[int]  # time_boot_ms of cycles whose three frames all came through whole
    noise_bytes: int


def noisy_stream(
    total_bytes: int = 1_200_000,
    corrupt_share: float = 0.1,
    noise_share: float = 0.5,
    seed: int = 1,
) -> NoisyStream:
    """50 Hz cycles of LOCAL_POSITION_NED, ATTITUDE, HIGHRES_IMU; a share of frames get
    one bit flipped, and runs of random bytes (up to 60) fall between frames. A whole
    HEARTBEAT comes first and every 50 cycles: only the flight controller it names
    feeds mav-ingest's states (docs/mavlink.md)."""
    rng = random.Random(seed)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    out = bytearray()
    intact: set[int] = set()
    noise = 0
    cycle = 0
    while len(out) < total_bytes:
        cycle += 1
        t_ms = cycle * 20
        if cycle % 50 == 1:  # outside the random draws: the damage is as it was
            out += mav.heartbeat_encode(2, 3, 0, 0, 4).pack(mav)  # a quadrotor, ArduPilot
        frames = [
            mav.local_position_ned_encode(t_ms, 1.0, 2.0, -3.0, 0.1, 0.0, 0.0).pack(mav),
            mav.attitude_encode(t_ms, 0.01, -0.02, 1.5, 0.0, 0.0, 0.0).pack(mav),
            mav.highres_imu_encode(
                t_ms * 1000, 0.1, 0.0, -G, 0.0, 0.0, 0.01, 0, 0, 0, 1013.0, 0, 0, 25.0, 0x3F
            ).pack(mav),
        ]
        whole = True
        for f in frames:
            if rng.random() < corrupt_share:
                b = bytearray(f)
                b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
                f = bytes(b)
                whole = False
            out += f
            if rng.random() < noise_share:
                n = rng.randint(1, 60)
                out += rng.randbytes(n)
                noise += n
        if whole:
            intact.add(t_ms)
    return NoisyStream(bytes(out), cycle, intact, noise)
