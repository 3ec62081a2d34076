"""A byte-level fake of an ArduPilot flight controller on a pty (docs/mavlink.md).

Sends HEARTBEAT at 1 Hz; honours MAV_CMD_SET_MESSAGE_INTERVAL (param3 must be 0)
with COMMAND_ACK; answers TIMESYNC; streams LOCAL_POSITION_NED, ATTITUDE and
HIGHRES_IMU or SCALED_IMU at the requested rates (none until asked, as for
HIGHRES_IMU on ArduPilot) with its boot clock in the time fields. The vehicle state
comes from a scripted function of time. ``reboot()`` restarts the boot clock and
forgets the rates, like the real thing. A changed interval counts from the change, as
in ArduPilot (a message moved to another stream bucket is due at once);
SET_MESSAGE_INTERVAL comes by COMMAND_LONG or COMMAND_INT, each acked to its sender,
and REQUEST_DATA_STREAM resets the intervals of the messages it sends that are in the
stream (POSITION: LOCAL_POSITION_NED, EXTRA1: ATTITUDE, ALL: both).
"""

from __future__ import annotations

import math
import os
import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from liveris.lab.fakes.transport import PtyTransport, Transport

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink

G = 9.80665
# REQUEST_DATA_STREAM's streams, and the fake's messages in them (ArduCopter's: its
# LOCAL_POSITION_NED is in POSITION, its ATTITUDE in EXTRA1)
STREAM_MESSAGES = {
    mavlink.MAV_DATA_STREAM_ALL: (32, 30),
    mavlink.MAV_DATA_STREAM_POSITION: (32,),
    mavlink.MAV_DATA_STREAM_EXTRA1: (30,),
}


# The messages it streams when asked
STREAMED = {32: "LOCAL_POSITION_NED", 30: "ATTITUDE", 105: "HIGHRES_IMU", 26: "SCALED_IMU"}


@dataclass(frozen=True, slots=True)
class Kinematics:
    """What the flight controller reports: EKF state and filtered IMU."""

    position_ned_m: tuple[float, float, float]
    velocity_ned_m_s: tuple[float, float, float]
    attitude_ned_rad: tuple[float, float, float]
    accel_body_m_s2: tuple[float, float, float]
    gyro_body_rad_s: tuple[float, float, float]
    # ATTITUDE's bias-corrected rates; the raw gyro when not given
    rates_body_rad_s: tuple[float, float, float] | None = None


def hover(t_s: float) -> Kinematics:
    """Default script: a slow sway over the scenario (ii) target."""
    s = math.sin(2 * math.pi * 0.5 * t_s)
    return Kinematics(
        (1.2 + 0.02 * s, 0.0, -2.265),
        (0.02 * math.pi * math.cos(math.pi * t_s), 0.0, 0.0),
        (0.01 * s, -0.01, 0.05),
        (0.0, 0.0, -G),
        (0.0, 0.0, 0.001),
    )


def _c_int(value: float) -> int:
    """A float parameter as ArduPilot's C cast to an integer takes it (``(int32_t)
    packet.param2``): truncated toward zero, saturated, NaN as 0 (ARM's conversion);
    0.5 us is 0, the default rate."""
    if math.isnan(value):
        return 0
    return int(max(-(2.0**31), min(2.0**31 - 1, value)))


class _NoisyWriter:
    def __init__(self, transport: Transport, noise_bytes: int, seed: int) -> None:
        self.transport = transport
        self.noise_bytes = noise_bytes
        self.rng = random.Random(seed)
        self.noise_written = 0

    def write(self, data: bytes) -> None:
        if self.noise_bytes:
            n = self.rng.randint(0, self.noise_bytes)
            data = data + self.rng.randbytes(n)
            self.noise_written += n
        self.transport.write(data)


class FakeFlightController:
    def __init__(
        self,
        script: Callable[[float], Kinematics] = hover,
        highres_imu: bool = True,
        system_id: int = 1,
        noise_bytes: int = 0,
        seed: int = 0,
        transport: Transport | None = None,
        answers_timesync: bool = True,
    ) -> None:
        self.script = script
        # False: as a flight controller (or a one-way link) that never answers TIMESYNC
        self.answers_timesync = answers_timesync
        self.highres_imu = highres_imu
        self.transport = transport or PtyTransport()
        self.device = getattr(self.transport, "device", self.transport.description)
        # Line noise: up to noise_bytes random bytes after every frame.
        self._out = _NoisyWriter(self.transport, noise_bytes, seed)
        self.mav = mavlink.MAVLink(self._out, srcSystem=system_id, srcComponent=1)
        self.mav.robust_parsing = True
        self.intervals_us: dict[int, int] = {}
        self.commands: list[tuple[int, float, float, float]] = []  # (cmd, p1, p2, p3)
        self.data_stream_requests: list[tuple[int, int]] = []  # (stream id, rate Hz)
        self._rescheduled: set[int] = set()  # intervals changed since the last send
        self.timesync_replies = 0
        self.sent: dict[str, int] = {}
        # (msg id, its time field in ns, local ns once written) when a benchmark asks
        self.write_log: list[tuple[int, int, int]] | None = None
        self.paused = False  # stop streaming (link loss without closing the pty)
        self.changed = threading.Condition()
        self._boot_t0 = time.monotonic()
        self.boot_wall_ns = time.time_ns()  # the local time its boot clock counts from
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._rx, daemon=True),
            threading.Thread(target=self._tx, daemon=True),
        ]

    def __enter__(self) -> FakeFlightController:
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            if t.is_alive():
                t.join(timeout=2)
        self.transport.close()

    def boot_ms(self) -> int:
        return int((time.monotonic() - self._boot_t0) * 1000)

    def reboot(self) -> None:
        with self.changed:
            self._boot_t0 = time.monotonic()
            self.boot_wall_ns = time.time_ns()
            self.intervals_us.clear()

    # --- receive --------------------------------------------------------------------
    def _rx(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.transport.read(0.05)
            except OSError:
                return
            for msg in self.mav.parse_buffer(data) or []:
                self._handle(msg)

    def set_interval(self, msg_id: int, interval_us: int) -> None:
        """What SET_MESSAGE_INTERVAL does, also when it came where mav-ingest does not
        see it (another of the flight controller's links; a parameter): an interval
        ≤ 0 stops the stream."""
        with self.changed:
            if interval_us > 0:
                self.intervals_us[msg_id] = interval_us
            else:
                self.intervals_us.pop(msg_id, None)
            self._rescheduled.add(msg_id)
            self.changed.notify_all()

    def _handle(self, msg: mavlink.MAVLink_message) -> None:
        kind = msg.get_type()
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            self.commands.append((msg.command, msg.param1, msg.param2, msg.param3))
            if msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                msg_id, interval = _c_int(msg.param1), _c_int(msg.param2)
                ok = msg.param3 == 0 and (msg_id != 105 or self.highres_imu)
                if ok:
                    self.set_interval(msg_id, interval)
                result = mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED
                # addressed to the command's sender, as ArduPilot does
                sender = (msg.get_srcSystem(), msg.get_srcComponent())
                self.mav.command_ack_send(msg.command, result, 0, 0, *sender)
        elif kind == "REQUEST_DATA_STREAM":
            self.data_stream_requests.append((msg.req_stream_id, msg.req_message_rate))
            rate = msg.req_message_rate if msg.start_stop else 0
            for msg_id in STREAM_MESSAGES.get(msg.req_stream_id, ()):
                self.set_interval(msg_id, round(1e6 / rate) if rate > 0 else 0)
        elif kind == "TIMESYNC" and msg.tc1 == 0 and self.answers_timesync:
            # ArduPilot answers with its boot clock (us resolution, in ns) and ts1.
            boot_us = int((time.monotonic() - self._boot_t0) * 1e6)
            self.mav.timesync_send(boot_us * 1000, msg.ts1)
            self.timesync_replies += 1

    # --- transmit -------------------------------------------------------------------
    def _send_one(self, msg_id: int, t_s: float) -> None:
        k = self.script(t_s)
        ms = self.boot_ms()
        if msg_id == 32:
            self.mav.local_position_ned_send(ms, *k.position_ned_m, *k.velocity_ned_m_s)
        elif msg_id == 30:
            self.mav.attitude_send(
                ms, *k.attitude_ned_rad, *(k.rates_body_rad_s or k.gyro_body_rad_s)
            )
        elif msg_id == 105:
            self.mav.highres_imu_send(
                ms * 1000, *k.accel_body_m_s2, *k.gyro_body_rad_s, 0, 0, 0, 1013.0, 0, 0, 25.0, 0x3F
            )
        elif msg_id == 26:
            a = [round(v / G * 1000) for v in k.accel_body_m_s2]
            w = [round(v * 1000) for v in k.gyro_body_rad_s]
            self.mav.scaled_imu_send(ms, *a, *w, 0, 0, 0)
        if self.write_log is not None:
            self.write_log.append((msg_id, ms * 1_000_000, time.time_ns()))
        name = STREAMED[msg_id]
        self.sent[name] = self.sent.get(name, 0) + 1

    def _tx(self) -> None:
        next_due: dict[int, float] = {}
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                if now >= next_hb:
                    self.mav.heartbeat_send(
                        mavlink.MAV_TYPE_QUADROTOR,
                        mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                        0,
                        0,
                        mavlink.MAV_STATE_ACTIVE,
                    )
                    next_hb = now + 1.0
                with self.changed:
                    intervals = dict(self.intervals_us)
                    for msg_id in self._rescheduled:  # a new interval counts from now
                        next_due.pop(msg_id, None)
                    self._rescheduled.clear()
                if not self.paused:
                    t_s = now - self._boot_t0
                    # Same order as ArduPilot's stream: position, attitude, then IMU.
                    for msg_id in sorted(intervals, key=lambda m: (m != 32, m != 30, m)):
                        if msg_id not in STREAMED:
                            continue  # an interval it keeps, for a message it does not have
                        due = next_due.get(msg_id, now)
                        if now >= due:
                            self._send_one(msg_id, t_s)
                            next_due[msg_id] = max(due + intervals[msg_id] / 1e6, now - 0.1)
            except OSError:
                return
            wake = min([next_hb, *(next_due[m] for m in intervals if m in next_due)])
            self._stop.wait(max(0.0, min(wake - time.monotonic(), 0.02)))

    def wait_intervals(self, msg_ids: set[int], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self.changed:
            while not msg_ids <= set(self.intervals_us):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self.changed.wait(remaining)
        return True
