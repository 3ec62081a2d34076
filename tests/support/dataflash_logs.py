"""DataFlash logs written here byte by byte, for the reader's tests: FMT records and data
records packed with ``struct`` from ArduPilot's format characters (AP_Logger's
LogStructure.h), not from the reader's own table."""

from __future__ import annotations

import struct

HEAD = b"\xa3\x95"
FMT_TYPE = 128
# ArduPilot's format characters as struct codes: the stored integers, before any scaling
STRUCT = {
    "a": "32h",
    "b": "b",
    "B": "B",
    "g": "e",
    "h": "h",
    "H": "H",
    "i": "i",
    "I": "I",
    "f": "f",
    "d": "d",
    "n": "4s",
    "N": "16s",
    "Z": "64s",
    "c": "h",
    "C": "H",
    "e": "i",
    "E": "I",
    "L": "i",
    "M": "b",
    "q": "q",
    "Q": "Q",
}

# EKF3 and EKF2 as ArduPilot 4 logs them, and the IMU
XKF1 = (
    "QBccCfffffffccce",
    "TimeUS,C,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD,GX,GY,GZ,OH",
)
NKF1 = ("QccCfffffffccce", "TimeUS,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD,GX,GY,GZ,OH")
IMU = ("QBffffffIIfBBHH", "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ,EG,EA,T,GH,AH,GHz,AHz")


def packing(fmt: str) -> struct.Struct:
    return struct.Struct("<" + "".join(STRUCT[c] for c in fmt))


class LogBytes:
    """A log built record by record; ``offsets`` keeps where each record starts."""

    def __init__(self) -> None:
        self.data = bytearray()
        self.formats: dict[int, struct.Struct] = {}
        self.offsets: list[int] = []

    def fmt(
        self, type_id: int, name: str, fmt: str, columns: str, length: int | None = None
    ) -> int:
        if length is None:  # a length of one's own: a hostile record, its type not defined
            self.formats[type_id] = packing(fmt)
            length = 3 + self.formats[type_id].size
        body = struct.pack(
            "<BB4s16s64s", type_id, length, name.encode(), fmt.encode(), columns.encode()
        )
        return self._add(bytes([FMT_TYPE]) + body)

    def rec(self, type_id: int, *values: object) -> int:
        """A data record; an int16[32] field (``a``) given as one list."""
        flat = [x for v in values for x in (v if isinstance(v, list) else [v])]
        body = self.formats[type_id].pack(*flat)
        # a head inside a record would be a second place to resync at: the damage
        # tests count skipped bytes exactly
        assert HEAD not in bytes([type_id]) + body, values
        return self._add(bytes([type_id]) + body)

    def raw(self, data: bytes) -> int:
        offset = len(self.data)
        self.data += data
        return offset

    def _add(self, typed_body: bytes) -> int:
        offset = len(self.data)
        self.offsets.append(offset)
        self.data += HEAD + typed_body
        return offset
