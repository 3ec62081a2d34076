"""mav-ingest's supervision of the flight controller's link (docs/mavlink.md, Stream
set-up). Pure: no I/O, no pymavlink.

Told of each decoded message (pymavlink's attribute names and source ids) and of the
steady time (``time.monotonic_ns()``), it says which flight controller is on the link
and which state a message completes, and, from ``poll``, what to send the flight
controller: the rate requests, their retries, TIMESYNC. The shell sends that, logs
``take_notes()``, and decides nothing of its own.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

from liveris.kernel.backoff import Backoff
from schemas.messages import UavState
from services.mav_ingest.core import (
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MAV_RESULT_ACCEPTED,
    MSG_ATTITUDE,
    MSG_HIGHRES_IMU,
    MSG_LOCAL_POSITION_NED,
    MSG_SCALED_IMU,
    ClockSync,
    IngestConfig,
    StateAssembler,
    TokenBucket,
)

STREAM_IDS = {
    "LOCAL_POSITION_NED": MSG_LOCAL_POSITION_NED,
    "ATTITUDE": MSG_ATTITUDE,
    "HIGHRES_IMU": MSG_HIGHRES_IMU,
    "SCALED_IMU": MSG_SCALED_IMU,
}
STREAM_NAMES = {v: k for k, v in STREAM_IDS.items()}
MSG_REQUEST_DATA_STREAM = 66
MSG_COMMAND_INT = 75
MSG_COMMAND_LONG = 76
# What a ground station sends up that can change the rates of our streams: the shell
# decodes these and tells ``on_upstream`` (docs/mavlink.md, Ground stations).
UPSTREAM_WATCHED = frozenset((MSG_REQUEST_DATA_STREAM, MSG_COMMAND_INT, MSG_COMMAND_LONG))
MAV_TYPE_GCS = 6
MAV_AUTOPILOT_INVALID = 8
# MAV_TYPEs of nodes that are no vehicle (common.xml): a ground station, a companion
# computer, a gimbal, a camera, ADS-B, a battery ... Whatever its autopilot field says,
# none of them is the flight controller.
NOT_VEHICLES = frozenset((6, 18, 26, 27, 30, 31, 32, 33, 34, 36, 37, 38, 39, 40, 41, 42, 44, 48))
# REQUEST_DATA_STREAM's streams that hold one of our messages, as ArduPilot's stream
# tables have them (GCS_Common.cpp, every vehicle): LOCAL_POSITION_NED in POSITION,
# ATTITUDE in EXTRA1, both in ALL; HIGHRES_IMU and SCALED_IMU in none.
MAV_DATA_STREAM_ALL, MAV_DATA_STREAM_POSITION, MAV_DATA_STREAM_EXTRA1 = 0, 6, 10
STREAMS_HOLDING = {
    MAV_DATA_STREAM_ALL: (MSG_LOCAL_POSITION_NED, MSG_ATTITUDE),
    MAV_DATA_STREAM_POSITION: (MSG_LOCAL_POSITION_NED,),
    MAV_DATA_STREAM_EXTRA1: (MSG_ATTITUDE,),
}

S = 1_000_000_000
# A request not acknowledged ACCEPTED is sent again after this long.
REQUEST_RETRY_NS = 1 * S
# Each accepted stream's rate is measured over back-to-back windows of 0.5 s, or of 10
# intervals when that is longer (at 1 Hz half a second holds one frame or none); under
# half of rate_hz is slow (ArduPilot asked for 50 Hz sends 48-50).
RATE_WINDOW_S = 0.5
RATE_WINDOW_INTERVALS = 10
SLOW_FRACTION = 0.5
# A slow stream is asked for again at once, then, while it stays slow, no sooner than
# 1, 2, 4 ... 30 s after the last time: a flight controller that cannot do the rate (a
# slow line, a busy scheduler) gets one request per 30 s, not one per window.
SLOW_RETRY_FIRST_S = 1.0
SLOW_RETRY_MAX_S = 30.0
# A station's commands that would slow a stream of ours go to the flight controller at
# most 4 at once and then one a second, per station (a token bucket): a ground
# station's connection sends two or three (QGroundControl's REQUEST_DATA_STREAM of
# POSITION and EXTRA1, MAVProxy's of ALL); the rest are dropped. Each one that goes is
# followed on the line at once by our own request, and can cost the stream at most the
# one frame the flight controller is due to send between the two: a station's flood
# costs ATTITUDE at most 5 frames in any second, 45 Hz of 50 (docs/mavlink.md).
STATION_RATE_COMMANDS_BURST = 4
STATION_RATE_COMMANDS_PER_S = 1.0
# Stations whose buckets are kept before the full ones are forgotten (a full bucket is
# one never used)
STATION_BUCKETS_KEPT = 64
TIMESYNC_KEPT = 8  # ts1 of the requests whose answers are still taken
# Sources listed by id in the status; the rest are counted under "other".
MAX_SOURCES_LISTED = 16


@dataclass(frozen=True, slots=True)
class SetInterval:
    """MAV_CMD_SET_MESSAGE_INTERVAL to ``target`` (system, component): ``msg_id`` every
    ``interval_us``."""

    target: tuple[int, int]
    msg_id: int
    interval_us: int


@dataclass(frozen=True, slots=True)
class TimesyncRequest:
    """TIMESYNC with tc1 = 0 and ``ts1_ns`` (a steady time, echoed by the reply)."""

    ts1_ns: int


Request = SetInterval | TimesyncRequest


@dataclass(frozen=True, slots=True)
class Upstream:
    """What to do with a frame a station sent up: ``forward`` it or not, and what to send
    the flight controller right after it."""

    forward: bool
    requests: tuple[Request, ...] = ()


FORWARD = Upstream(True)


def _source(msg: Any) -> tuple[int, int]:
    return (msg.get_srcSystem(), msg.get_srcComponent())


def _int32(value: float) -> int:
    """A float parameter as the flight controller's ``(int32_t)`` cast takes it:
    truncated toward zero, saturated (ARM's conversion), NaN as 0."""
    if math.isnan(value):
        return 0
    return int(max(-(2**31), min(2**31 - 1, value)))


def _interval_ms(interval_us: int) -> int | None:
    """The interval ArduPilot keeps for a SET_MESSAGE_INTERVAL's ``interval_us``
    (set_message_interval, GCS_Common.cpp): None for 0 (the message's default rate),
    0 for -1 (off), 1 ms under 1000 us, at most 60 s, else whole milliseconds."""
    if interval_us == 0:
        return None
    if interval_us == -1:
        return 0
    if interval_us < 1000:
        return 1
    return min(interval_us, 60_000_000) // 1000


def _address_text(address: Any) -> str:
    return f"{address[0]}:{address[1]}" if isinstance(address, tuple) else str(address)


class LinkSupervisor:
    """The flight controller's link: who it is, what was asked of it and what came."""

    def __init__(self, config: IngestConfig) -> None:
        self.config = config
        self.clock = ClockSync()
        self.assembler = StateAssembler(self.clock)
        self.imu_msg = MSG_SCALED_IMU if config.imu == "scaled" else MSG_HIGHRES_IMU
        self.target: tuple[int, int] | None = None  # (system, component) of the FC
        # where its naming heartbeat came from on a datagram device (the shell's
        # source address), None on a serial line or TCP: only what comes from there is
        # the flight controller's, and only there do mav-ingest's writes go
        self.fc_address: Any = None
        self._parts_of: tuple[int, int] | None = None  # whose parts the assembler holds
        self.last_heartbeat_ns = 0
        self.last_stream_ns = 0
        self.acked: dict[int, int] = {}  # msg id -> MAV_RESULT
        self.requested_at: dict[int, int] = {}  # msg id -> steady ns of the last request
        self._imu_asked_ns: int | None = None  # the first request of HIGHRES_IMU
        self._window_ns = round(max(RATE_WINDOW_S, RATE_WINDOW_INTERVALS / config.rate_hz) * S)
        self._windows: dict[int, list[int]] = {}  # msg id -> [start ns, frames since]
        self.measured_hz: dict[int, float] = {}  # over each stream's last whole window
        self._slow_backoff: dict[int, Backoff] = {}
        self._slow_retry_ns: dict[int, int] = {}  # no request for slowness before this
        self._station_buckets: dict[Any, TokenBucket] = {}  # station -> its rate commands
        self._timesync_sent: deque[int] = deque(maxlen=TIMESYNC_KEPT)
        self._next_timesync_ns = 0
        self.by_source: dict[str, int] = {}  # stream frames not the flight controller's
        self._notes: list[tuple[str, str]] = []
        self.stats = {
            "heartbeats": 0,
            "reboots": 0,
            "link_lost": 0,
            "timesync": 0,
            "timesync_ignored": 0,  # not ours: another sender, or no request of ours
            "stream_lost": 0,
            "acks_not_ours": 0,  # interval acks from another node or to another sender
            # stream frames not from the flight controller, or before it is known
            "not_flight_controller": 0,
            "other_heartbeats": 0,  # another autopilot's, while ours is heard
            "flight_controller_changed": 0,
            "rate_rerequests": 0,  # a stream under half its rate, asked for again
            "station_rate_changes": 0,  # a station's command that would slow our streams
            "rates_reasserted": 0,  # our requests that followed one
            "rate_commands_dropped": 0,  # such commands over a station's limit: not sent
        }

    # --- what the shell reads ---------------------------------------------------------
    def streams(self) -> tuple[int, int, int]:
        return (MSG_LOCAL_POSITION_NED, MSG_ATTITUDE, self.imu_msg)

    def take_notes(self) -> list[tuple[str, str]]:
        """("info" | "error", text) of what happened since the last call, to log."""
        notes, self._notes = self._notes, []
        return notes

    def status(self) -> dict[str, Any]:
        return {
            "flight_controller": list(self.target) if self.target else None,
            "flight_controller_address": (
                None if self.fc_address is None else _address_text(self.fc_address)
            ),
            "imu_message": self.assembler.imu_source,
            # a copy first: the loop's thread clears and fills it while this answers
            "rates_acked": {str(k): v for k, v in dict(self.acked).items()},
            "rates_hz": {STREAM_NAMES[k]: round(v, 1) for k, v in dict(self.measured_hz).items()},
            "not_flight_controller_by_source": dict(self.by_source),
            **self.stats,
        }

    # --- events -----------------------------------------------------------------------
    def opened(self) -> None:
        """A new connection: whoever is on it is known by its heartbeat."""
        self.target = self.fc_address = None
        self._forget_rates()

    def on_message(
        self, msg: Any, t_steady_ns: int, t_wall_ns: int, address: Any = None
    ) -> UavState | None:
        """A decoded message from the link, read at these times (from ``address``, the
        datagram's source on a UDP device); the state it completes."""
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self._on_heartbeat(msg, t_steady_ns, address)
        elif kind == "COMMAND_ACK":
            self._on_ack(msg, t_steady_ns, address)
        elif kind == "TIMESYNC":
            self._on_timesync(msg, t_steady_ns, t_wall_ns, address)
        elif kind in STREAM_IDS:
            return self._on_stream(msg, kind, t_steady_ns, t_wall_ns, address)
        return None

    def on_upstream(self, msg: Any, station: Any, now_ns: int) -> Upstream:
        """A decoded frame ``station`` (any key: its output and address) sent up for the
        flight controller. One that would slow a stream of ours (``slowed_by``) goes
        within the station's limit, each followed at once by our own request for what it
        touched; over the limit it is dropped. Anything else goes as it came."""
        if self.target is None or not self._for_target(msg):
            return FORWARD  # nobody asked yet, or another system: our own requests come after
        slowed = self.slowed_by(msg)
        if not slowed:
            return FORWARD
        self.stats["station_rate_changes"] += 1
        if not self._station_bucket(station, now_ns).take(1, now_ns / S):
            self.stats["rate_commands_dropped"] += 1
            return Upstream(False)
        requests = []
        for msg_id in slowed:
            requests.append(SetInterval(self.target, msg_id, self.config.interval_us))
            self.acked.pop(msg_id, None)  # measured again from its ack
            self._windows.pop(msg_id, None)
            self.requested_at[msg_id] = now_ns
        self.stats["rates_reasserted"] += len(requests)
        return Upstream(True, tuple(requests))

    def slowed_by(self, msg: Any) -> tuple[int, ...]:
        """Our streams a station's frame would slow, as ArduPilot applies it: a
        SET_MESSAGE_INTERVAL (COMMAND_LONG or COMMAND_INT) of one of them whose
        ``(int32_t)param2`` is 0 (the default rate), -1 (off) or whole milliseconds longer
        than ours (0.5 us is 0; 20999 us is our 20 ms); a REQUEST_DATA_STREAM of a stream
        that holds one (``STREAMS_HOLDING``) that stops it or asks for a longer interval
        than ours (``1000 / rate`` ms, the rate an int16)."""
        kind = msg.get_type()
        ours_ms = self.config.interval_us // 1000
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            if msg.command != MAV_CMD_SET_MESSAGE_INTERVAL or not math.isfinite(msg.param1):
                return ()
            msg_id = int(msg.param1)  # ArduPilot's (uint32_t): 30.7 is 30
            if msg_id not in self.streams():
                return ()
            interval_ms = _interval_ms(_int32(msg.param2))
            return (msg_id,) if interval_ms is None or not 0 < interval_ms <= ours_ms else ()
        if kind == "REQUEST_DATA_STREAM":
            held = [m for m in STREAMS_HOLDING.get(msg.req_stream_id, ()) if m in self.streams()]
            if not held or msg.start_stop not in (0, 1):
                return ()  # ArduPilot ignores any other start_stop
            rate = msg.req_message_rate
            rate -= 65536 if rate >= 32768 else 0  # ArduPilot's int16_t freq
            if msg.start_stop == 1 and rate > 0 and 0 < 1000 // rate <= ours_ms:
                return ()  # as fast as ours or faster (over 1000 Hz is 0 ms: off)
            return tuple(held)
        return ()

    def poll(self, now_ns: int) -> list[Request]:
        """What to send the flight controller now."""
        if self.target is None:
            return []
        if now_ns - self.last_heartbeat_ns > self.config.heartbeat_timeout_s * S:
            self.stats["link_lost"] += 1
            self._note("error", f"no HEARTBEAT for {self.config.heartbeat_timeout_s:.0f} s")
            self.target = self.fc_address = None
            self._forget_rates()
            return []
        if now_ns - self.last_stream_ns > self.config.stream_timeout_s * S and self.acked:
            self.stats["stream_lost"] += 1
            self._note("error", "heartbeats but no stream: requesting rates again")
            self._forget_rates()
            self.last_stream_ns = now_ns
        self._check_imu_fallback(now_ns)
        self._check_rates(now_ns)
        out: list[Request] = self._rate_requests(now_ns)
        if now_ns >= self._next_timesync_ns:
            # ts1 comes back as sent: a steady time, so a round trip spanning a
            # wall-clock step still measures its RTT (see ClockSync)
            self._timesync_sent.append(now_ns)
            out.append(TimesyncRequest(now_ns))
            self._next_timesync_ns = now_ns + round(self.config.timesync_period_s * S)
        return out

    # --- inside -----------------------------------------------------------------------
    def _note(self, level: str, text: str) -> None:
        self._notes.append((level, text))

    def _for_target(self, msg: Any) -> bool:
        """Addressed to the flight controller (0: to every system or component)."""
        assert self.target is not None
        system, component = getattr(msg, "target_system", 0), getattr(msg, "target_component", 0)
        return system in (0, self.target[0]) and component in (0, self.target[1])

    def _forget_rates(self) -> None:
        """What was asked and measured: the flight controller forgot it (a reboot, a
        lost link, a stream lost), or it is another one."""
        self.acked.clear()
        self.requested_at.clear()
        self._imu_asked_ns = None
        self._windows.clear()
        self.measured_hz.clear()
        self._slow_backoff.clear()
        self._slow_retry_ns.clear()

    def _station_bucket(self, station: Any, now_ns: int) -> TokenBucket:
        buckets = self._station_buckets
        if station not in buckets and len(buckets) >= STATION_BUCKETS_KEPT:
            for key in [k for k, b in buckets.items() if b.full(now_ns / S)]:
                del buckets[key]  # as good as new: forgetting it changes nothing
        bucket = buckets.get(station)
        if bucket is None:
            bucket = TokenBucket(STATION_RATE_COMMANDS_PER_S, STATION_RATE_COMMANDS_BURST)
            buckets[station] = bucket
        return bucket

    def is_flight_controller(self, msg: Any) -> bool:
        """Whether a HEARTBEAT may name the flight controller (docs/mavlink.md, Which
        node is the flight controller): from component ``fc_component`` (1,
        MAV_COMP_ID_AUTOPILOT1) of system ``fc_system`` (any if 0), of a vehicle's
        MAV_TYPE, with an autopilot. A gimbal, camera or companion computer says
        MAV_AUTOPILOT_GENERIC as often as INVALID; its component and type say what it is."""
        system, component = _source(msg)
        c = self.config
        return (
            component == c.fc_component
            and c.fc_system in (0, system)
            and msg.type not in NOT_VEHICLES
            and msg.autopilot != MAV_AUTOPILOT_INVALID
        )

    def _from_fc(self, msg: Any, address: Any) -> bool:
        return (
            self.target is not None and _source(msg) == self.target and address == self.fc_address
        )

    def _on_heartbeat(self, msg: Any, now_ns: int, address: Any) -> None:
        if not self.is_flight_controller(msg):
            return  # a ground station, a gimbal, a camera, another component
        source = _source(msg)
        if self.target is None:
            self.target, self.fc_address = source, address
            self.last_stream_ns = now_ns
            if self._parts_of is not None and source != self._parts_of:
                # another flight controller (after a lost link or a reopen): the last
                # one's parts and clock mapping must not pair with its own
                self.stats["flight_controller_changed"] += 1
                self.assembler.restart()
                self.imu_msg = MSG_SCALED_IMU if self.config.imu == "scaled" else MSG_HIGHRES_IMU
                self._timesync_sent.clear()
            self._parts_of = source
            where = "" if address is None else f" at {_address_text(address)}"
            self._note(
                "info", f"flight controller {source[0]}/{source[1]}{where} on {self.config.device}"
            )
        elif not self._from_fc(msg, address):
            # another autopilot on the link, or its ids from another address: ours
            # stays until its heartbeats stop (never "the last heartbeat wins")
            self.stats["other_heartbeats"] += 1
            return
        self.stats["heartbeats"] += 1
        self.last_heartbeat_ns = now_ns

    def _on_ack(self, msg: Any, now_ns: int, address: Any) -> None:
        if msg.command != MAV_CMD_SET_MESSAGE_INTERVAL:
            return
        # ArduPilot addresses an ack to the command's sender (MAVLink 2 extension
        # fields, 0 when absent): a ground station's own request is not ours
        to = (getattr(msg, "target_system", 0), getattr(msg, "target_component", 0))
        ours = (self.config.source_system, self.config.source_component)
        if not self._from_fc(msg, address) or to not in ((0, 0), ours):
            self.stats["acks_not_ours"] += 1
            return
        # The ack does not say which message: credit the oldest unanswered request.
        for msg_id in sorted(self.requested_at, key=self.requested_at.__getitem__):
            if msg_id not in self.acked:
                self.acked[msg_id] = msg.result
                if msg.result == MAV_RESULT_ACCEPTED:  # measured from now on
                    self._windows.setdefault(msg_id, [now_ns, 0])
                break

    def _on_timesync(self, msg: Any, t_steady_ns: int, t_wall_ns: int, address: Any) -> None:
        if msg.tc1 == 0:
            return  # a request (the flight controller's or a station's)
        # only the flight controller's answer to a request of ours, each once
        if not self._from_fc(msg, address) or msg.ts1 not in self._timesync_sent:
            self.stats["timesync_ignored"] += 1
            return
        self._timesync_sent.remove(msg.ts1)
        self.clock.on_reply(msg.tc1, msg.ts1, t_steady_ns, t_wall_ns)
        self.stats["timesync"] += 1

    def _on_stream(
        self, msg: Any, kind: str, t_steady_ns: int, t_wall_ns: int, address: Any
    ) -> UavState | None:
        if not self._from_fc(msg, address):
            # a gimbal's ATTITUDE, a companion computer's IMU, anything before a
            # heartbeat names the flight controller, its ids from another address: on
            # its clock or not, never a part
            self.stats["not_flight_controller"] += 1
            source = _source(msg)
            key = f"{source[0]}/{source[1]}"
            if source == self.target:
                key += f"@{_address_text(address)}"
            if key not in self.by_source and len(self.by_source) >= MAX_SOURCES_LISTED:
                key = "other"
            self.by_source[key] = self.by_source.get(key, 0) + 1
            return None
        self.last_stream_ns = t_steady_ns
        window = self._windows.get(STREAM_IDS[kind])
        if window is not None:
            window[1] += 1
        state, rebooted = self.assembler.feed(msg, t_wall_ns, t_steady_ns)
        if rebooted:
            self._on_reboot()
        return state

    def _on_reboot(self) -> None:
        self.stats["reboots"] += 1
        self._note("info", "flight controller rebooted; requesting rates again")
        self._forget_rates()
        self._timesync_sent.clear()  # a reply to a request from before the reboot

    def _check_imu_fallback(self, now_ns: int) -> None:
        if self.config.imu != "auto" or self.imu_msg != MSG_HIGHRES_IMU:
            return
        denied = self.acked.get(MSG_HIGHRES_IMU, MAV_RESULT_ACCEPTED) != MAV_RESULT_ACCEPTED
        asked = self._imu_asked_ns  # the first request: a retry does not put it off
        silent = (
            asked is not None
            and self.assembler.imu_source is None
            and now_ns - asked > self.config.imu_fallback_s * S
        )
        if denied or silent:
            self._note("info", "no HIGHRES_IMU from this flight controller; using SCALED_IMU")
            self.imu_msg = MSG_SCALED_IMU
            for table in (self._windows, self.measured_hz, self._slow_backoff):
                table.pop(MSG_HIGHRES_IMU, None)

    def _check_rates(self, now_ns: int) -> None:
        """Each accepted stream's rate over its last window; one under half of rate_hz
        is asked for again, whatever slowed it (a ground station's REQUEST_DATA_STREAM
        or SET_MESSAGE_INTERVAL, a parameter, a command on another link)."""
        rate_hz = self.config.rate_hz
        for msg_id, window in self._windows.items():
            start_ns, frames = window
            if now_ns - start_ns < self._window_ns:
                continue
            measured = frames * S / (now_ns - start_ns)
            self.measured_hz[msg_id] = measured
            window[0], window[1] = now_ns, 0
            if now_ns - self.last_stream_ns > self._window_ns // 2:
                # every stream silent, this one's window cut short: the whole stream
                # stopped (a reboot), which stream_timeout_s deals with
                continue
            if measured >= SLOW_FRACTION * rate_hz:
                self._slow_backoff.pop(msg_id, None)
                self._slow_retry_ns.pop(msg_id, None)
                continue
            if now_ns < self._slow_retry_ns.get(msg_id, 0):
                continue  # asked lately: this flight controller may not do the rate
            backoff = self._slow_backoff.setdefault(
                msg_id, Backoff(SLOW_RETRY_FIRST_S, SLOW_RETRY_MAX_S)
            )
            wait_s = backoff.next_s()
            self._slow_retry_ns[msg_id] = now_ns + round(wait_s * S)
            self.acked.pop(msg_id, None)
            self.requested_at.pop(msg_id, None)
            self.stats["rate_rerequests"] += 1
            self._note(
                "info",
                f"{STREAM_NAMES[msg_id]} at {measured:.1f} Hz of the {rate_hz:g} asked: "
                f"asking again (if still slow, again in {wait_s:g} s)",
            )

    def _rate_requests(self, now_ns: int) -> list[Request]:
        assert self.target is not None
        out: list[Request] = []
        for msg_id in self.streams():
            if self.acked.get(msg_id) == MAV_RESULT_ACCEPTED:
                continue
            if now_ns - self.requested_at.get(msg_id, -REQUEST_RETRY_NS) < REQUEST_RETRY_NS:
                continue
            # param3 must be 0 (docs/mavlink.md, Stream set-up)
            out.append(SetInterval(self.target, msg_id, self.config.interval_us))
            self.requested_at[msg_id] = now_ns
            if msg_id == MSG_HIGHRES_IMU and self._imu_asked_ns is None:
                self._imu_asked_ns = now_ns
        return out
