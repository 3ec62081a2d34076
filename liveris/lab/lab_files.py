"""A simulated lab flight as the lab's own files: an ArduPilot DataFlash log and a
motion-capture CSV, each on its own clock, for ``liveris import`` (docs/simulation.md,
Lab files). Pure but for ``write``: the flight is a function of its settings.

The flight is the simulated vehicle of docs/simulation.md (VehicleSim): its EKF trails
the truth by ``ekf_lag_s``, its IMU is filtered at ``imu_filter_hz`` as ArduPilot's
INS_GYRO_FILTER does. The log holds what ArduPilot logs: XKF1 (core 0) at
``ekf_rate_hz``, IMU (instance 0) at ``imu_rate_hz``, the gyro filter as a PARM record.
The motion capture sees the body (origin of the body frame) at ``mcs_rate_hz`` with
Vicon-like noise. The flight controller's clock reads the simulation's time plus
``fc_clock_s`` (its boot before the flight), the motion capture's plus
``mcs_clock_s``: the offset an import should find is ``mcs_clock_s - fc_clock_s``.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from liveris.kernel.frames import euler_ned_to_nwu, ned_to_nwu
from liveris.lab.sim.vehicle import VehicleConfig, VehicleSim

HEAD = b"\xa3\x95"
FMT_ID = 128
# id, name, DataFlash format, columns: as ArduPilot 4.x logs them
FORMATS: dict[str, tuple[int, str, str]] = {
    "FMT": (FMT_ID, "BBnNZ", "Type,Length,Name,Format,Columns"),
    "PARM": (64, "QNf", "TimeUS,Name,Value"),
    "IMU": (
        133,
        "QBffffffIIfBBHH",
        "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ,EG,EA,T,GH,AH,GHz,AHz",
    ),
    "XKF1": (
        212,
        "QBccCfffffffccce",
        "TimeUS,C,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD,GX,GY,GZ,OH",
    ),
}
# DataFlash format characters as struct codes; c/C/e are scaled by 100 (centi-units).
_STRUCT = {
    "B": "B", "b": "b", "H": "H", "h": "h", "I": "I", "i": "i", "Q": "Q", "q": "q",
    "f": "f", "d": "d", "c": "h", "C": "H", "e": "i", "E": "I",
    "n": "4s", "N": "16s", "Z": "64s",
}  # fmt: skip


def _struct_of(fmt: str) -> struct.Struct:
    return struct.Struct("<" + "".join(_STRUCT[c] for c in fmt))


def _record(name: str, *values: object) -> bytes:
    msg_id, fmt, _ = FORMATS[name]
    return HEAD + bytes([msg_id]) + _struct_of(fmt).pack(*values)


def _fmt_record(name: str) -> bytes:
    msg_id, fmt, columns = FORMATS[name]
    length = 3 + _struct_of(fmt).size
    return _record("FMT", msg_id, length, name.encode(), fmt.encode(), columns.encode())


@dataclass(frozen=True, slots=True)
class LabFlightConfig:
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    fc_clock_s: float = 20.0  # the flight controller booted this long before the flight
    mcs_clock_s: float = 19.987  # motion capture's clock: 13 ms behind the FC's
    ekf_rate_hz: float = 50.0
    imu_rate_hz: float = 500.0  # every other step of the 1 kHz simulation
    mcs_rate_hz: float = 100.0
    mcs_position_noise_m: float = 0.0002  # as the simulated lab's (docs/simulation.md)
    mcs_attitude_noise_rad: float = 0.0005

    @property
    def true_fc_offset_s(self) -> float:
        """What ``liveris import`` should add to the log's times: FC -> mocap clock."""
        return self.mcs_clock_s - self.fc_clock_s


@dataclass
class LabFlight:
    bin_bytes: bytes
    mcs_csv: str


def simulate(config: LabFlightConfig = LabFlightConfig()) -> LabFlight:
    """The flight's log and motion capture, sampled from one run of the vehicle."""
    c = config
    sim = VehicleSim(c.vehicle)
    dt_s = c.vehicle.dt_s
    steps = round(sim.duration_s / dt_s)  # with its trajectory, if it flies one
    every = {
        "ekf": max(1, round(1 / (c.ekf_rate_hz * dt_s))),
        "imu": max(1, round(1 / (c.imu_rate_hz * dt_s))),
        "mcs": max(1, round(1 / (c.mcs_rate_hz * dt_s))),
    }
    out = bytearray()
    for name in FORMATS:
        out += _fmt_record(name)
    t0_us = round(c.fc_clock_s * 1e6)
    out += _record("PARM", t0_us, b"INS_GYRO_FILTER", float(c.vehicle.imu_filter_hz))
    rng = np.random.default_rng(c.vehicle.seed + 1)
    rows = ["t_s,x_m,y_m,z_m,roll_rad,pitch_rad,yaw_rad"]
    for k in range(steps):
        sim.advance_to(k * dt_s)
        o = sim.outputs()
        t_us = t0_us + round(o.t_s * 1e6)
        if k % every["imu"] == 0:
            g, a = o.imu_gyro_body_rad_s, o.imu_accel_body_m_s2
            out += _record("IMU", t_us, 0, *g, *a, 0, 0, 25.0, 1, 1, 1000, 1000)
        if k % every["ekf"] == 0:
            e = np.degrees(o.ekf_attitude_ned_rad)
            p, v = o.ekf_position_ned_m, o.ekf_velocity_ned_m_s
            w = np.degrees(o.ekf_rates_body_rad_s)
            out += _record(
                "XKF1",
                t_us,
                0,
                round(e[0] * 100),
                round(e[1] * 100),
                round((e[2] % 360) * 100) % 36000,
                *v,
                0.0,
                *p,
                *(round(x * 100) for x in w),
                0,
            )
        if k % every["mcs"] == 0:
            n = rng.standard_normal(6)
            pos = np.array(ned_to_nwu(tuple(o.true_position_ned_m)))
            att = np.array(euler_ned_to_nwu(tuple(o.true_attitude_ned_rad)))
            pos = pos + c.mcs_position_noise_m * n[:3]
            att = att + c.mcs_attitude_noise_rad * n[3:]
            t_s = o.t_s + c.mcs_clock_s
            rows.append(f"{t_s:.6f}," + ",".join(f"{x:.6f}" for x in (*pos, *att)))
    return LabFlight(bytes(out), "\n".join(rows) + "\n")


def write(flight: LabFlight, folder: Path) -> tuple[Path, Path]:
    """The log and the CSV into ``folder`` (made if missing), as flight.bin, mcs.csv."""
    folder.mkdir(parents=True, exist_ok=True)
    bin_path, csv_path = folder / "flight.bin", folder / "mcs.csv"
    bin_path.write_bytes(flight.bin_bytes)
    csv_path.write_text(flight.mcs_csv)
    return bin_path, csv_path
