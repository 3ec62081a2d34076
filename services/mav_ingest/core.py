"""From decoded MAVLink messages to UavState (docs/mavlink.md). Pure: no I/O.

Messages arrive as objects with pymavlink's attribute names (``get_type()``, ``x``,
``time_boot_ms`` ...); this module does not import pymavlink, so tests can feed it
anything of that shape. Unit conversion happens here, at the boundary:
SCALED_IMU's mG and mrad/s become m/s^2 and rad/s.
"""

from __future__ import annotations

import difflib
import ipaddress
import math
from collections import deque
from dataclasses import dataclass
from typing import Any, Literal

from liveris.kernel.backoff import Backoff  # noqa: F401  (the service's, and tests')
from liveris.kernel.config import MAX_BAUD, MAX_SECONDS, host_port, require_positive
from liveris.kernel.declare import setting
from liveris.kernel.frames import GRAVITY_M_S2, V3
from schemas.messages import UavState

MSG_ATTITUDE = 30
MSG_LOCAL_POSITION_NED = 32
MSG_SCALED_IMU = 26
MSG_HIGHRES_IMU = 105
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_RESULT_ACCEPTED = 0
# A boot clock that jumps back by more than this is a reboot, not reordering.
REBOOT_JUMP_NS = 1_000_000_000


# pymavlink's network connection strings (anything else is a serial device or a pty)
NETWORK_DEVICES = ("udpin", "udpout", "udp", "udpbcast", "tcp", "tcpin")


@dataclass(frozen=True, slots=True)
class Device:
    """Where the flight controller is: a serial device (or pty) at a line rate, or a
    pymavlink network address ``kind:HOST:PORT``."""

    kind: str  # "serial", or one of NETWORK_DEVICES
    path: str = ""
    baud: int | None = None  # a serial device's own ",BAUD", over the baud setting
    host: str = ""
    port: int = 0

    @property
    def address(self) -> str:
        """pymavlink's connection string of a network device."""
        return f"{self.kind}:{self.host}:{self.port}"


def parse_device(text: str) -> Device:
    """``udpin:HOST:PORT`` (and udpout, udp, udpbcast, tcp, tcpin), or a serial path,
    optionally ``PATH,BAUD`` as MAVProxy writes it; ValueError naming the form. Checked
    at start: pymavlink took any other "a:b" for a UDP address and failed at every
    reopen, and split "PATH,BAUD" into a baud that was a string."""
    kind, sep, rest = text.partition(":")
    if sep and kind in NETWORK_DEVICES:
        try:
            host, port = host_port(rest)
        except ValueError as exc:
            raise ValueError(f"{kind}:HOST:PORT, {exc}") from None
        return Device(kind, host=host, port=port)
    if not text.strip() or text != text.strip():
        raise ValueError(f"a serial device path or {_NETWORK_FORMS}, got {text[:60]!r}")
    if sep and not text.startswith(("/", ".")):  # "udpn:...", "0.0.0.0:14550"
        close = difflib.get_close_matches(kind, NETWORK_DEVICES, n=1)
        guess = f"{close[0]}:{rest}" if close else f"udpin:{text}" if _is_host_port(text) else None
        hint = f": did you mean {guess}?" if guess else ""
        raise ValueError(f"not {_NETWORK_FORMS}, nor a serial path: {text[:60]!r}{hint}")
    path, comma, baud = text.rpartition(",")
    if not comma:
        return Device("serial", path=text)
    if not (baud.isascii() and baud.isdigit() and 0 < int(baud) <= MAX_BAUD and path):
        raise ValueError(f"PATH,BAUD with a baud in 1..{MAX_BAUD}, got {text[:60]!r}")
    return Device("serial", path=path, baud=int(baud))


_NETWORK_FORMS = "/".join(f"{k}:" for k in NETWORK_DEVICES) + "HOST:PORT"


def _is_host_port(text: str) -> bool:
    try:
        host_port(text)
    except ValueError:
        return False
    return True


# The longest MAVLink 2 frame: a 255-byte payload, 10 header, 2 CRC, 13 signature bytes.
MAX_FRAME_BYTES = 280
# A ground station sends a frame (or a few) per datagram: anything bigger is no station's.
MAX_UPSTREAM_DATAGRAM_BYTES = 2048


class TokenBucket:
    """``capacity`` tokens at most, refilled at ``rate_per_s``; times are steady seconds."""

    def __init__(self, rate_per_s: float, capacity: float) -> None:
        self.rate_per_s = rate_per_s
        self.capacity = capacity
        self.tokens = capacity
        self._t_s: float | None = None

    def _fill(self, now_s: float) -> None:
        if self._t_s is not None:
            filled = self.tokens + max(0.0, now_s - self._t_s) * self.rate_per_s
            self.tokens = min(self.capacity, filled)
        self._t_s = now_s

    def take(self, n: float, now_s: float) -> bool:
        """Whether ``n`` tokens may be spent at ``now_s``, spending them if so."""
        self._fill(now_s)
        if n > self.tokens:
            return False
        self.tokens -= n
        return True

    def spend(self, n: float, now_s: float) -> None:
        """Spend ``n`` tokens whatever the bucket holds: taken past empty, so what is
        taken next waits until the debt is refilled."""
        self._fill(now_s)
        self.tokens -= n

    def full(self, now_s: float) -> bool:
        self._fill(now_s)
        return self.tokens >= self.capacity


class UpstreamBudget(TokenBucket):
    """The bytes the serial line to the flight controller can take now: a token bucket
    filled at the line's rate (``baud / 10``, 8N1), holding at most ``window_s`` of it
    and at least one largest frame. A datagram that does not fit is dropped, so what
    goes up never outruns the line, and a write never waits in the kernel's full output
    buffer longer than ``window_s``: the loop that writes also reads the flight
    controller (docs/mavlink.md, Ground stations). mav-ingest's own frames (its rate
    requests, TIMESYNC) are ``spend``: they go whatever the bucket holds, and the
    stations' datagrams wait until the line has carried them."""

    def __init__(self, baud: int, window_s: float) -> None:
        bytes_per_s = baud / 10.0
        super().__init__(bytes_per_s, max(float(MAX_FRAME_BYTES), bytes_per_s * window_s))


# A udpin output sends to at most this many stations (QGroundControl, MAVProxy, a
# laptop's Mission Planner, one more); a station silent this long gives up its place
# to a new one (ground stations send a HEARTBEAT a second).
MAX_STATIONS = 4
STATION_QUIET_S = 5.0


class Stations:
    """Who a ``udpin`` output sends to (docs/mavlink.md, Ground stations): the stations
    that sent it a HEARTBEAT, up to ``max_stations``, in the order they came. A new
    sender takes a free place, or the place of the one silent longest if that one has
    been silent for ``quiet_s``, and only with a datagram that begins with a whole,
    CRC-valid HEARTBEAT frame: a datagram of anything else (a spoofed source's junk)
    neither takes a place nor has telemetry sent back to it. A station keeps its place
    with any valid frame; its silence does not count while the socket overflows (the
    kernel may have dropped what it sent). So a stranger sending at 50 Hz never takes
    the downlink from a station that is still talking, a flood that is no MAVLink takes
    no place, and one that is takes none that a talking station holds."""

    def __init__(self, max_stations: int = MAX_STATIONS, quiet_s: float = STATION_QUIET_S) -> None:
        self.max_stations = max_stations
        self.quiet_ns = round(quiet_s * 1e9)
        self.addresses: list[Any] = []
        self._heard_ns: dict[Any, int] = {}
        self._overflow_ns: int | None = None  # the last time the kernel dropped some

    def overflowed(self, now_ns: int) -> None:
        """The socket's receive buffer overflowed by ``now_ns``: any station may have
        sent what was dropped."""
        self._overflow_ns = now_ns

    def has(self, address: Any) -> bool:
        return address in self._heard_ns

    def heard(self, address: Any, now_ns: int, heartbeat: bool) -> bool:
        """Valid frames from ``address`` at ``now_ns`` (steady), the first of them a
        HEARTBEAT if ``heartbeat``; whether it has a place."""
        if address in self._heard_ns:
            self._heard_ns[address] = now_ns
            return True
        if not heartbeat:
            return False
        if len(self.addresses) >= self.max_stations:
            quietest = min(self.addresses, key=self._heard_ns.__getitem__)
            silent_since = max(self._heard_ns[quietest], self._overflow_ns or 0)
            if now_ns - silent_since < self.quiet_ns:
                return False
            self.addresses.remove(quietest)
            del self._heard_ns[quietest]
        self.addresses.append(address)
        self._heard_ns[address] = now_ns
        return True


# --out forms, as MAVProxy's --out reads them (its udp: is udpout for an output).
OUTPUT_KINDS: dict[str, Literal["udpout", "udpin"]] = {
    "udpout": "udpout",
    "udp": "udpout",
    "udpin": "udpin",
}


@dataclass(frozen=True, slots=True)
class Output:
    """A ground station's link (docs/mavlink.md, Ground stations): ``udpout`` sends to
    HOST:PORT and takes what comes back from there; ``udpin`` listens on HOST:PORT and
    sends to the stations that sent to it (``Stations``)."""

    kind: Literal["udpout", "udpin"]
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


def parse_output(text: str) -> Output:
    """``udpout:HOST:PORT`` (or ``udp:``) or ``udpin:HOST:PORT``; ValueError otherwise."""
    kind, sep, address = text.partition(":")
    if not sep or kind not in OUTPUT_KINDS:
        raise ValueError(
            f"{text[:60]!r}: expected udpout:HOST:PORT or udpin:HOST:PORT "
            "(tcp and serial outputs are not supported)"
        )
    host, port = host_port(address)
    return Output(OUTPUT_KINDS[kind], host.removeprefix("[").removesuffix("]"), port)


@dataclass(frozen=True, slots=True)
class IngestConfig:
    device: str = setting(
        "/dev/ttyACM0",
        help="serial device or pty (PATH,BAUD sets its baud), or udpin:/udpout:/tcp:HOST:PORT",
    )
    baud: int = setting(500000, help="serial line rate")
    rate_hz: float = setting(50.0, help="requested stream rate, Hz")
    imu: Literal["auto", "highres", "scaled"] = setting(
        "auto", help="HIGHRES_IMU, SCALED_IMU, or auto: HIGHRES_IMU when it comes"
    )
    out: tuple[str, ...] = setting(
        (),
        help="forward MAVLink both ways to a ground station, as MAVProxy's --out: "
        "udpout:HOST:PORT or udpin:HOST:PORT (repeatable)",
        metavar="udpout:HOST:PORT",
    )
    out_allow: tuple[str, ...] = setting(
        (),
        help="udpin outputs: the only addresses or networks (CIDR) whose stations are heard "
        "and sent to (repeatable); any by default",
        metavar="NETWORK",
    )
    fc_component: int = setting(
        1, help="the flight controller's MAVLink component id (MAV_COMP_ID_AUTOPILOT1)"
    )
    fc_system: int = setting(
        0, help="the flight controller's MAVLink system id; 0: the first that qualifies"
    )
    # Link counted as lost when no HEARTBEAT for this long (ArduPilot sends 1 Hz).
    heartbeat_timeout_s: float = 3.0
    # HIGHRES_IMU not seen this long after it was requested: fall back to SCALED_IMU.
    imu_fallback_s: float = 2.0
    timesync_period_s: float = 1.0
    # Heartbeats but no stream for this long: the rates were lost (a reboot, or a
    # ground station's REQUEST_DATA_STREAM reset them); ask again.
    stream_timeout_s: float = 1.0
    source_system: int = 255
    source_component: int = 190  # MAV_COMP_ID_MISSIONPLANNER, a ground station

    def __post_init__(self) -> None:
        try:
            parse_device(self.device)
        except ValueError as exc:
            raise ValueError(f"device: {exc}") from None
        seen = set()
        for text in self.out:
            try:
                output = parse_output(text)
            except ValueError as exc:
                raise ValueError(f"out: {exc}") from None
            if output in seen:  # twice the traffic to one station, or a port bound twice
                raise ValueError(f"out: {output} given twice")
            seen.add(output)
        for text in self.out_allow:
            try:
                ipaddress.ip_network(text, strict=False)
            except ValueError:
                raise ValueError(
                    "out_allow: an address or network (10.0.0.5, 192.168.1.0/24), "
                    f"got {text[:60]!r}"
                ) from None
        if not 1 <= self.fc_component <= 255:  # 0 is every component: not one node
            raise ValueError(f"fc_component: must be in 1..255, got {self.fc_component}")
        if not 0 <= self.fc_system <= 255:
            raise ValueError(f"fc_system: must be in 0..255, got {self.fc_system}")
        # 0.1 Hz at least: the interval asked for must be a number of microseconds
        if not (math.isfinite(self.rate_hz) and 0.1 <= self.rate_hz <= 1000):
            raise ValueError(f"rate_hz: must be in [0.1, 1000], got {self.rate_hz}")
        if not 0 < self.baud <= MAX_BAUD:
            raise ValueError(f"baud: must be in 1..{MAX_BAUD}, got {self.baud}")
        for name in ("source_system", "source_component"):  # one byte on the wire; 0 is all
            if not 1 <= getattr(self, name) <= 255:
                raise ValueError(f"{name}: must be in 1..255, got {getattr(self, name)}")
        require_positive(
            self,
            "heartbeat_timeout_s",
            "imu_fallback_s",
            "timesync_period_s",
            "stream_timeout_s",
            at_most=MAX_SECONDS,
        )
        # below 0.1 s a stream that pauses for a frame is "lost" many times a second
        if self.stream_timeout_s < 0.1:
            raise ValueError(f"stream_timeout_s: must be at least 0.1, got {self.stream_timeout_s}")

    @property
    def outputs(self) -> tuple[Output, ...]:
        return tuple(parse_output(text) for text in self.out)

    @property
    def allowed_networks(self) -> tuple[ipaddress.IPv4Network | ipaddress.IPv6Network, ...]:
        return tuple(ipaddress.ip_network(text, strict=False) for text in self.out_allow)

    @property
    def interval_us(self) -> int:
        return round(1e6 / self.rate_hz)


class ClockSync:
    """Flight-controller boot clock -> local (wall) clock.

    The offset is kept against a steady local clock (CLOCK_MONOTONIC), and wall time is
    that plus the wall clock's current lead over it, taken at each frame: a wall-clock
    step (NTP, a Pi without a real-time clock setting its time in flight) then moves
    every mapped time with it at once. Kept against the wall clock itself, a step of
    +1 s made every state look 1 s old, and every pattern stale, for 10 s.

    From TIMESYNC round trips (sent and received at steady times): offset = tc1 -
    (t_send + t_recv) / 2; of the last ``window`` round trips the one with the shortest
    RTT is trusted (least queueing, so least asymmetry). With no reply for
    ``timesync_stale_s`` the mapping goes back to the frames: a flight controller that
    answered once and then never drifted 90 ms from its old offset in 30 minutes.

    Without them (a flight controller that never answers, a one-way link), from the
    frames themselves: a frame arrives its link delay after its time stamp, so
    ``t_fc - t_rx`` is largest for the frames that waited least, and its maximum over
    the last ``envelope_s`` of flight-controller time bounds the offset (mapped times
    then lie late by the link's least delay, a millisecond at most on a serial link).
    Not the receive time itself: frames that queued while mav-ingest was frozen would
    then look new, and their patterns fresh.
    """

    # A round trip longer than this says nothing of the offset (a reply to the request
    # before, sent a second earlier; a queue): a serial link's is a few ms, a telemetry
    # radio's up to some 300 ms.
    MAX_RTT_NS = 500_000_000
    # TIMESYNC is trusted only while the frames agree: mapped by it, the frame that
    # waited least must not have arrived before it was stamped (2 ms for the boot
    # clock's 1 ms steps), nor later than a round trip plus what the flight controller
    # may hold a sample before sending it (its stream scheduler: MAX_HOLD_NS). A reply
    # in the wrong unit, or a clock behind or ahead, otherwise put every state 150 ms in
    # the future (stale patterns taken for fresh ones) or in the past (all refused).
    # Bounded by the round trip, not by a fixed delay: a radio link's 150 ms each way is
    # real (a fixed 100 ms bound dropped its TIMESYNC, and the frames alone then called
    # old states new).
    FUTURE_TOLERANCE_NS = 2_000_000
    MAX_HOLD_NS = 50_000_000

    def __init__(
        self, window: int = 16, envelope_s: float = 10.0, timesync_stale_s: float = 30.0
    ) -> None:
        self.rejected = 0  # replies not taken: RTT out of bounds
        self._samples: deque[tuple[int, int]] = deque(maxlen=window)  # (rtt, offset)
        self._offset_ns: int | None = None  # boot clock - steady clock, from TIMESYNC
        self.rtt_ns: int | None = None
        self.envelope_ns = round(envelope_s * 1e9)
        self.timesync_stale_ns = round(timesync_stale_s * 1e9)
        # (t_fc, t_fc - t_rx_steady), decreasing in the second: the window's maximum first
        self._arrivals: deque[tuple[int, int]] = deque()
        self._wall_minus_steady_ns = 0  # at the newest frame or reply
        self._last_reply_steady_ns: int | None = None
        self._now_steady_ns: int | None = None  # the newest steady time seen

    def _saw(self, t_wall_ns: int | None, t_steady_ns: int) -> None:
        if t_wall_ns is not None:
            self._wall_minus_steady_ns = t_wall_ns - t_steady_ns
        if self._now_steady_ns is None or t_steady_ns > self._now_steady_ns:
            self._now_steady_ns = t_steady_ns

    def on_reply(
        self, tc1_ns: int, ts1_ns: int, t_recv_ns: int, t_recv_wall_ns: int | None = None
    ) -> None:
        """A TIMESYNC reply: tc1 the flight controller's time, ts1 the steady time it was
        sent at (echoed), t_recv_ns the steady time it came back."""
        rtt = t_recv_ns - ts1_ns
        if rtt < 0 or rtt > self.MAX_RTT_NS or tc1_ns <= 0:
            self.rejected += 1
            return
        self._saw(t_recv_wall_ns, t_recv_ns)
        if self._timesync_stale():  # round trips from before the silence: drifted since
            self._samples.clear()
        self._samples.append((rtt, tc1_ns - (ts1_ns + t_recv_ns) // 2))
        self.rtt_ns, self._offset_ns = min(self._samples)
        self._last_reply_steady_ns = t_recv_ns

    def on_frame(self, t_fc_ns: int, t_rx_ns: int, t_rx_steady_ns: int | None = None) -> None:
        """A frame stamped t_fc_ns (flight-controller clock) read at t_rx_ns (wall) and
        t_rx_steady_ns (steady; the wall time when not given, as in a replay)."""
        steady = t_rx_ns if t_rx_steady_ns is None else t_rx_steady_ns
        self._saw(t_rx_ns, steady)
        d = t_fc_ns - steady
        a = self._arrivals
        while a and a[-1][1] <= d:  # never the maximum again: it is older and lower
            a.pop()
        a.append((t_fc_ns, d))
        while a[0][0] < t_fc_ns - self.envelope_ns:
            a.popleft()

    @property
    def offset_ns(self) -> int | None:
        """Boot clock minus wall clock, from TIMESYNC while its replies are recent."""
        if self._offset_ns is None or self._timesync_stale() or not self._frames_agree():
            return None
        return self._offset_ns - self._wall_minus_steady_ns

    def _frames_agree(self) -> bool:
        if not self._arrivals or self._offset_ns is None:
            return True  # nothing to check against yet
        least_delay = self._offset_ns - self._arrivals[0][1]
        rtt = self.rtt_ns or 0
        return -self.FUTURE_TOLERANCE_NS <= least_delay <= rtt + self.MAX_HOLD_NS

    def _timesync_stale(self) -> bool:
        last, now = self._last_reply_steady_ns, self._now_steady_ns
        return last is None or now is None or now - last > self.timesync_stale_ns

    @property
    def source(self) -> str | None:
        """What the mapping rests on: "timesync", "arrival" (the envelope), or None."""
        if self.offset_ns is not None:
            return "timesync"
        return "arrival" if self._arrivals else None

    def reset(self) -> None:
        self._samples.clear()
        self._arrivals.clear()
        self._offset_ns = self.rtt_ns = self._last_reply_steady_ns = None

    def to_local(self, t_fc_ns: int | None) -> int | None:
        if t_fc_ns is None:
            return None
        offset = self.offset_ns
        if offset is not None:
            return t_fc_ns - offset
        if self._arrivals:
            return t_fc_ns - self._arrivals[0][1] + self._wall_minus_steady_ns
        return None


def _v3(a: float, b: float, c: float) -> V3:
    return (float(a), float(b), float(c))


class StateAssembler:
    """Keeps the newest part of each kind and pairs an ATTITUDE with an IMU sample whose
    flight-controller times lie within ``pair_tolerance_ns`` (ArduPilot sends both in
    one stream slot, a millisecond or two apart). Pairing by time, not by arrival,
    keeps every whole cycle when frames around it were lost. When the other kind has
    stalled for ``stall_ns`` a sample goes out with its last partner, so a slower or
    missing stream never stops the output."""

    def __init__(
        self,
        clock: ClockSync | None = None,
        pair_tolerance_ns: int = 10_000_000,
        stall_ns: int = 100_000_000,
    ) -> None:
        self.clock = clock or ClockSync()
        self.pair_tolerance_ns = pair_tolerance_ns
        self.stall_ns = stall_ns
        self.seq = 0
        self.position: tuple[V3, V3, int] | None = None
        self.attitude: tuple[V3, int] | None = None
        self.imu: tuple[V3, V3, int] | None = None
        self.imu_source: str | None = None  # HIGHRES_IMU or SCALED_IMU once seen
        self._fresh_att = self._fresh_imu = False
        self.last_boot_ns: int | None = None
        self.reboots = 0
        self.waiting_for_position = 0
        self.unpaired = 0  # samples whose partner never came

    def _boot_time(self, t_ns: int) -> bool:
        """Track the boot clock; True when it jumped back (the flight controller rebooted)."""
        last = self.last_boot_ns
        self.last_boot_ns = t_ns if last is None else max(last, t_ns)
        if last is not None and t_ns < last - REBOOT_JUMP_NS:
            self.reboots += 1
            self.last_boot_ns = t_ns
            self.position = self.attitude = self.imu = None
            self._fresh_att = self._fresh_imu = False
            self.clock.reset()
            return True
        return False

    def restart(self) -> None:
        """Forget every part and the clock mapping (they were another flight
        controller's), keeping ``seq``."""
        self.position = self.attitude = self.imu = None
        self._fresh_att = self._fresh_imu = False
        self.last_boot_ns = None
        self.imu_source = None
        self.clock.reset()

    def feed(
        self, msg: Any, t_rx_ns: int, t_rx_steady_ns: int | None = None
    ) -> tuple[UavState | None, bool]:
        """One decoded message in, read at t_rx_ns (wall) and t_rx_steady_ns (steady,
        see ClockSync); returns (state to publish or None, rebooted)."""
        kind = msg.get_type()
        rebooted = False
        if kind == "LOCAL_POSITION_NED":
            t = int(msg.time_boot_ms) * 1_000_000
            rebooted = self._boot_time(t)
            self.clock.on_frame(t, t_rx_ns, t_rx_steady_ns)
            self.position = (_v3(msg.x, msg.y, msg.z), _v3(msg.vx, msg.vy, msg.vz), t)
            return None, rebooted
        if kind == "ATTITUDE":
            t = int(msg.time_boot_ms) * 1_000_000
            rebooted = self._boot_time(t)
            self.clock.on_frame(t, t_rx_ns, t_rx_steady_ns)
            if self._fresh_att:
                self.unpaired += 1
            self.attitude = (_v3(msg.roll, msg.pitch, msg.yaw), t)
            self._fresh_att = True
            other = self.imu[2] if self.imu is not None else None
            other_fresh = self._fresh_imu
        elif kind == "HIGHRES_IMU" or (kind == "SCALED_IMU" and self.imu_source != "HIGHRES_IMU"):
            if kind == "HIGHRES_IMU":
                t = int(msg.time_usec) * 1000
                accel = _v3(msg.xacc, msg.yacc, msg.zacc)
                gyro = _v3(msg.xgyro, msg.ygyro, msg.zgyro)
            else:  # mG and mrad/s (ArduPilot's SCALED_IMU scaling)
                t = int(msg.time_boot_ms) * 1_000_000
                g = GRAVITY_M_S2 / 1000.0
                accel = _v3(msg.xacc * g, msg.yacc * g, msg.zacc * g)
                gyro = _v3(msg.xgyro / 1000.0, msg.ygyro / 1000.0, msg.zgyro / 1000.0)
            rebooted = self._boot_time(t)
            self.clock.on_frame(t, t_rx_ns, t_rx_steady_ns)
            if self._fresh_imu:
                self.unpaired += 1
            self.imu_source = kind
            self.imu = (accel, gyro, t)
            self._fresh_imu = True
            other = self.attitude[1] if self.attitude is not None else None
            other_fresh = self._fresh_att
        else:
            return None, False
        if other is None:
            return None, rebooted  # the other kind has not come yet
        paired = other_fresh and abs(t - other) <= self.pair_tolerance_ns
        stalled = t - other >= self.stall_ns
        if not (paired or stalled):
            return None, rebooted  # wait for this sample's partner
        self._fresh_att = self._fresh_imu = False
        if self.position is None:
            self.waiting_for_position += 1  # the EKF has no position yet
            return None, rebooted
        (pos, vel, t_pos), (att, t_att), (acc, gyr, t_imu) = self.position, self.attitude, self.imu
        newest_fc = max(t_att, t_imu)
        self.seq += 1
        return (
            UavState(
                seq=self.seq,
                t_rx_ns=t_rx_ns,
                position_ned_m=pos,
                velocity_ned_m_s=vel,
                attitude_ned_rad=att,
                accel_body_m_s2=acc,
                gyro_body_rad_s=gyr,
                t_fc_position_ns=t_pos,
                t_fc_attitude_ns=t_att,
                t_fc_imu_ns=t_imu,
                t_sample_ns=self.clock.to_local(newest_fc),
            ),
            rebooted,
        )
