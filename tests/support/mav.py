"""Decoded MAVLink messages as pymavlink gives them (type, source ids, fields), for
the cores of mav-ingest, which take anything of that shape."""

from __future__ import annotations

from typing import Any

QUADROTOR, GCS, GIMBAL = 2, 6, 26  # MAV_TYPE
ARDUPILOTMEGA, INVALID = 3, 8  # MAV_AUTOPILOT
FC = (1, 1)  # the flight controller's (system, component)
GIMBAL_IDS = (1, 154)
OURS = (255, 190)  # mav-ingest's own ids


class Mav:
    """A decoded MAVLink message: its type, source and fields."""

    def __init__(self, kind: str, source: tuple[int, int], **fields: Any) -> None:
        self._kind, self._source = kind, source
        self.__dict__.update(fields)

    def get_type(self) -> str:
        return self._kind

    def get_srcSystem(self) -> int:
        return self._source[0]

    def get_srcComponent(self) -> int:
        return self._source[1]


def heartbeat(source: tuple[int, int] = FC, mav_type: int = QUADROTOR) -> Mav:
    autopilot = INVALID if mav_type in (GCS, GIMBAL) else ARDUPILOTMEGA
    return Mav("HEARTBEAT", source, type=mav_type, autopilot=autopilot)


def ack(result: int = 0, to: tuple[int, int] = OURS, source: tuple[int, int] = FC) -> Mav:
    return Mav(
        "COMMAND_ACK",
        source,
        command=511,
        result=result,
        target_system=to[0],
        target_component=to[1],
    )


def position(t_ms: int, source: tuple[int, int] = FC) -> Mav:
    return Mav("LOCAL_POSITION_NED", source, time_boot_ms=t_ms, x=1, y=2, z=-3, vx=0, vy=0, vz=0)


def attitude(t_ms: int, source: tuple[int, int] = FC, roll: float = 0.1) -> Mav:
    return Mav("ATTITUDE", source, time_boot_ms=t_ms, roll=roll, pitch=-0.2, yaw=3.0)


def highres_imu(t_ms: int, source: tuple[int, int] = FC) -> Mav:
    return Mav(
        "HIGHRES_IMU",
        source,
        time_usec=t_ms * 1000,
        xacc=0.0,
        yacc=0.0,
        zacc=-9.8,
        xgyro=0.0,
        ygyro=0.0,
        zgyro=0.0,
    )


def command(
    command_id: int, *params: float, to: tuple[int, int] = FC, kind: str = "COMMAND_LONG"
) -> Mav:
    """A station's COMMAND_LONG (or COMMAND_INT: its first four params) from 255/230."""
    p = [*params, *[0.0] * (7 - len(params))]
    fields = {f"param{i + 1}": p[i] for i in range(4 if kind == "COMMAND_INT" else 7)}
    return Mav(
        kind, (255, 230), command=command_id, target_system=to[0], target_component=to[1], **fields
    )
