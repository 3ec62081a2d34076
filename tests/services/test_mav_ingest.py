"""mav_ingest: assembly and units against hand values, then the service against a
byte-level fake flight controller on a pty."""

from __future__ import annotations

import contextlib
import math
import re
import select
import socket
import threading
import time
from types import SimpleNamespace

import pytest

from liveris.lab.fakes.flight_controller import FakeFlightController, Kinematics
from liveris.lab.fakes.transport import PtyTransport, Transport
from schemas import UavState
from services.mav_ingest.core import ClockSync, IngestConfig, StateAssembler, parse_device
from services.mav_ingest.link import LinkSupervisor
from services.mav_ingest.service import MavIngestService
from tests.support import Bus, running, until
from tests.support.mav import Mav as _Mav

G = 9.80665
MS = 1_000_000


def msg(kind: str, **fields: float) -> SimpleNamespace:
    return SimpleNamespace(get_type=lambda: kind, **fields)


def pos(t_ms: int) -> SimpleNamespace:
    return msg("LOCAL_POSITION_NED", time_boot_ms=t_ms, x=1, y=2, z=-3, vx=0.1, vy=0.2, vz=0.3)


def att(t_ms: int) -> SimpleNamespace:
    return msg("ATTITUDE", time_boot_ms=t_ms, roll=0.1, pitch=-0.2, yaw=3.0)


def scaled(t_ms: int) -> SimpleNamespace:
    return msg(
        "SCALED_IMU", time_boot_ms=t_ms, xacc=10, yacc=-20, zacc=-1000, xgyro=5, ygyro=-6, zgyro=7
    )


def test_units_and_pairing() -> None:
    a = StateAssembler()
    assert a.feed(att(90), 0)[0] is None
    assert a.feed(scaled(91), 0)[0] is None  # a full pair, but the EKF has no position yet
    assert a.waiting_for_position == 1
    assert a.feed(pos(100), 2)[0] is None
    assert a.feed(att(120), 4)[0] is None  # half a pair
    state, rebooted = a.feed(scaled(121), 5)
    assert state is not None and not rebooted
    assert state.accel_body_m_s2 == pytest.approx((0.01 * G, -0.02 * G, -G))  # mG
    assert state.gyro_body_rad_s == pytest.approx((0.005, -0.006, 0.007))  # mrad/s
    assert state.position_ned_m == (1, 2, -3) and state.velocity_ned_m_s == (0.1, 0.2, 0.3)
    assert state.attitude_ned_rad == (0.1, -0.2, 3.0)
    assert (state.t_fc_position_ns, state.t_fc_attitude_ns, state.t_fc_imu_ns) == (
        100_000_000,
        120_000_000,
        121_000_000,
    )
    # No TIMESYNC yet: mapped by the frames' arrivals. The largest t_fc - t_rx so far is
    # the last frame's, 121 ms - 5 ns, so its 121 ms maps to 5 ns.
    assert state.t_rx_ns == 5 and state.t_sample_ns == 5


def test_highres_imu_is_si_and_preferred_over_scaled() -> None:
    a = StateAssembler()
    a.feed(pos(0), 0)
    a.feed(att(1), 0)
    hr = msg(
        "HIGHRES_IMU",
        time_usec=1500,
        xacc=0.5,
        yacc=0.0,
        zacc=-9.7,
        xgyro=0.01,
        ygyro=0.02,
        zgyro=0.03,
    )
    state, _ = a.feed(hr, 0)
    assert state.accel_body_m_s2 == (0.5, 0.0, -9.7) and state.t_fc_imu_ns == 1_500_000
    a.feed(att(30), 0)
    state, _ = a.feed(scaled(31), 0)  # SCALED_IMU ignored once HIGHRES_IMU flows
    assert state is None


def test_a_missing_stream_does_not_stall_output() -> None:
    a = StateAssembler()
    a.feed(pos(0), 0)
    a.feed(att(0), 0)
    outs = [a.feed(att(20 * k), 0)[0] for k in range(1, 4)]  # attitude only, no IMU
    assert outs == [None, None, None]  # nothing without any IMU sample
    assert a.feed(scaled(70), 0)[0] is not None  # pairs with the attitude of 60 ms
    assert a.feed(scaled(90), 0)[0] is None  # no attitude within 10 ms: waits
    assert a.feed(scaled(150), 0)[0] is None  # 90 ms since the last attitude: still waits
    state = a.feed(scaled(170), 0)[0]  # 110 ms: the attitude stream stalled, emit anyway
    assert state is not None and state.t_fc_imu_ns == 170_000_000
    assert state.t_fc_attitude_ns == 60_000_000
    assert a.feed(att(180), 0)[0] is None  # IMU 170 went out already: wait for the next
    assert a.feed(scaled(181), 0)[0] is not None  # and pair with it


def test_pairs_by_time_so_a_lost_frame_costs_only_its_own_cycle() -> None:
    a = StateAssembler()
    a.feed(pos(0), 0)
    out = []
    # cycles every 20 ms; cycle 40's ATTITUDE and cycle 60's IMU are lost
    for t_ms in (20, 40, 60, 80):
        if t_ms != 40:
            out.append(a.feed(att(t_ms), 0)[0])
        if t_ms != 60:
            out.append(a.feed(scaled(t_ms + 1), 0)[0])
    published = [(s.t_fc_attitude_ns // MS, s.t_fc_imu_ns // MS) for s in out if s]
    assert published == [(20, 21), (80, 81)]
    assert a.unpaired == 2


def test_reboot_is_detected_and_clears_the_state() -> None:
    a = StateAssembler()
    a.feed(pos(50_000), 0)
    a.feed(att(50_000), 0)
    a.feed(scaled(50_000), 0)
    _, rebooted = a.feed(pos(200), 0)
    assert rebooted and a.reboots == 1 and a.attitude is None


def test_clock_sync_takes_the_shortest_round_trip() -> None:
    c = ClockSync()
    # FC clock = local - 1000 s; a symmetric 2 ms trip and a lopsided slow one.
    # The FC clock reads local - 1000 s. A symmetric 2 ms trip: sent at local 1000 s,
    # answered at FC 1 ms (= local 1000.001 s), back at local 1000.002 s.
    s = 1_000_000_000_000
    c.on_reply(tc1_ns=1_000_000, ts1_ns=s, t_recv_ns=s + 2_000_000)
    assert c.offset_ns == -s and c.rtt_ns == 2_000_000
    # A lopsided 50 ms trip (answered 40 ms in) would say -990 ms: not trusted.
    c.on_reply(
        tc1_ns=1_000_000_000 + 40_000_000, ts1_ns=s + 1_000_000_000, t_recv_ns=s + 1_050_000_000
    )
    assert c.offset_ns == -s
    assert c.to_local(5_000_000) == s + 5_000_000


def test_a_wall_clock_step_moves_mapped_times_with_it_at_once() -> None:
    """Mapped against the wall clock, a +1 s step (NTP, a Pi without a real-time clock)
    made every state 1 s old for the envelope's 10 s, and every pattern stale. Kept
    against the steady clock, the next frame's time is its own plus the new lead."""
    ms = 1_000_000
    boot_steady = 50_000 * ms  # steady time of the flight controller's boot
    lead = 1_700_000_000_000 * ms  # wall minus steady before the step
    clock = ClockSync()
    for k in range(200):
        t_fc = k * 20 * ms
        steady = boot_steady + t_fc + (2 + k % 3) * ms
        stepped = lead + (1000 * ms if k >= 100 else 0)
        clock.on_frame(t_fc, steady + stepped, steady)
        # by hand: sampled at steady boot_steady + t_fc, mapped late by the least delay
        assert clock.to_local(t_fc) == boot_steady + t_fc + 2 * ms + stepped, k


def test_a_timesync_offset_goes_stale_when_replies_stop() -> None:
    """A flight controller that answered TIMESYNC once kept its old offset for good:
    50 ppm of drift made it 90 ms wrong in 30 minutes. After timesync_stale_s without a
    reply the frames' envelope maps again."""
    ms = 1_000_000
    clock = ClockSync(timesync_stale_s=30.0)
    # a reply that says boot was at steady -10 ms (the frames say 0: a lopsided trip)
    clock.on_reply(tc1_ns=1000 * ms, ts1_ns=989 * ms, t_recv_ns=991 * ms)
    for k in range(50 * 40):
        t_fc = k * 20 * ms
        clock.on_frame(t_fc, t_fc + 2 * ms, t_fc + 2 * ms)
        expected = t_fc - 10 * ms if t_fc + 2 * ms - 991 * ms <= 30_000 * ms else t_fc + 2 * ms
        assert clock.to_local(t_fc) == expected, k
    assert clock.source == "arrival"
    clock.on_reply(tc1_ns=40_000 * ms, ts1_ns=40_000 * ms - ms, t_recv_ns=40_000 * ms + ms)
    assert clock.source == "timesync" and clock.to_local(41_000 * ms) == 41_000 * ms


@pytest.mark.parametrize(
    ("offset_ms", "rtt_ms", "trusted"),
    [
        (10, 1, True),
        (-1, 1, True),
        (150, 300, True),  # a radio link, 150 ms each way
        (150, 1, False),  # a clock 150 ms ahead on a serial link
        (-150, 1, False),  # a clock 150 ms behind
        (-1_800_000, 1, False),  # tc1 in the wrong unit
    ],
)
def test_timesync_is_trusted_only_while_the_frames_agree(
    offset_ms: int, rtt_ms: int, trusted: bool
) -> None:
    """A clock behind or ahead, or tc1 in the wrong unit: its offset made every state
    150 ms (or 30 minutes) later or earlier than it was. Frames arrive 2 ms after their
    stamps; a reply by which the least-delayed frame arrived before its stamp (more
    than 2 ms), or later than the round trip plus 50 ms, is not used. A long delay with
    a long round trip is real (a radio link: the frames alone would call states new)."""
    ms = 1_000_000
    clock = ClockSync()
    for k in range(100):
        clock.on_frame(k * 20 * ms, k * 20 * ms + 2 * ms, k * 20 * ms + 2 * ms)
    # boot = steady + offset_ms by this reply (a symmetric round trip of rtt_ms)
    t, half = 2000 * ms, rtt_ms * ms // 2
    clock.on_reply(tc1_ns=t + offset_ms * ms, ts1_ns=t - half, t_recv_ns=t + half)
    # by hand: the least-delayed frame waited 2 ms + offset_ms by this reply
    assert (clock.source == "timesync") is trusted, clock.source
    expected = 1000 * ms - offset_ms * ms if trusted else 1000 * ms + 2 * ms
    assert clock.to_local(1000 * ms) == expected


def test_a_round_trip_over_500_ms_is_not_taken() -> None:
    """A reply to an earlier request (its ts1 echoed late) says nothing of the offset."""
    ms = 1_000_000
    clock = ClockSync()
    clock.on_reply(tc1_ns=1000 * ms, ts1_ns=0, t_recv_ns=1000 * ms)
    assert clock.source is None and clock.rejected == 1


def test_ingest_config_is_validated() -> None:
    with pytest.raises(ValueError, match="rate_hz"):
        IngestConfig(rate_hz=0)
    for out, needle in [
        ("tcp:127.0.0.1:5760", "out: 'tcp:127.0.0.1:5760': expected udpout:HOST:PORT"),
        ("/dev/ttyUSB0", "expected udpout:HOST:PORT or udpin:HOST:PORT"),
        ("udpout:127.0.0.1", "out: expected HOST:PORT"),
        ("udpout:127.0.0.1:0", "a port 1-65535"),
    ]:
        with pytest.raises(ValueError, match=needle):
            IngestConfig(out=(out,))
    with pytest.raises(ValueError, match="out: udpout:a:1 given twice"):
        IngestConfig(out=("udpout:a:1", "udp:a:1"))  # MAVProxy's udp: is udpout
    with pytest.raises(ValueError, match=re.escape("out_allow: an address or network")):
        IngestConfig(out_allow=("10.0.0.0/33",))
    assert [str(n) for n in IngestConfig(out_allow=("10.0.0.5", "fd00::/8")).allowed_networks] == [
        "10.0.0.5/32",
        "fd00::/8",
    ]
    with pytest.raises(ValueError, match="fc_component: must be in 1..255, got 0"):
        IngestConfig(fc_component=0)  # 0 is every component
    with pytest.raises(ValueError, match="fc_system: must be in 0..255"):
        IngestConfig(fc_system=256)


def script(t_s: float) -> Kinematics:
    return Kinematics(
        (1.0 + 0.1 * t_s, -2.0, -3.0),
        (0.1, 0.0, 0.0),
        (0.01, -0.02, 1.5),
        (0.2, -0.1, -G),
        (0.001, 0.002, -0.003),
    )


def test_service_requests_rates_and_publishes_states(bus: Bus) -> None:
    states = bus.collect("uav/state")
    with FakeFlightController(script) as fc:
        svc = MavIngestService(IngestConfig(device=fc.device, rate_hz=50.0), bus.options)
        with running(svc):
            assert fc.wait_intervals({32, 30, 105}, 5.0)
            # SET_MESSAGE_INTERVAL: 20000 us for 50 Hz, param3 = 0
            for cmd, _p1, p2, p3 in fc.commands:
                assert cmd == 511 and p2 == 20000 and p3 == 0
            assert until(lambda: len(states) >= 60, 5.0)
            s = [UavState.decode(p) for _, p in states]
            assert [x.seq for x in s] == list(range(s[0].seq, s[0].seq + len(s)))
            last = s[-1]
            assert last.accel_body_m_s2 == pytest.approx((0.2, -0.1, -G), rel=1e-6)
            assert last.gyro_body_rad_s == pytest.approx((0.001, 0.002, -0.003), rel=1e-5)
            assert last.attitude_ned_rad == pytest.approx((0.01, -0.02, 1.5), rel=1e-6)
            # 50 Hz: the IMU timestamps step by 20 ms
            steps = [
                (b.t_fc_imu_ns - a.t_fc_imu_ns) / 1e6
                for a, b in zip(s[-20:], s[-19:], strict=False)
            ]
            assert sorted(steps)[len(steps) // 2] == pytest.approx(20, abs=2)
            assert until(lambda: svc.clock.offset_ns is not None, 3.0)
            assert until(lambda: UavState.decode(states[-1][1]).t_sample_ns is not None, 3.0)
            mapped = UavState.decode(states[-1][1])
            rtt_ns = svc.clock.rtt_ns
            # The mapped FC time lies just before the local receive time, give or take
            # the TIMESYNC bound: the FC stamped its reply somewhere within the round
            # trip, so the offset is known to half of it (0.7 ms off once under load).
            assert rtt_ns is not None
            assert -rtt_ns / 2 <= mapped.t_rx_ns - mapped.t_sample_ns < 50_000_000
            assert svc.status()["imu_message"] == "HIGHRES_IMU"


def test_scaled_imu_fallback_and_reboot(bus: Bus) -> None:
    states = bus.collect("uav/state")
    with FakeFlightController(script, highres_imu=False) as fc:
        svc = MavIngestService(IngestConfig(device=fc.device), bus.options)
        with running(svc):
            assert fc.wait_intervals({32, 30, 26}, 5.0)  # denied HIGHRES, asked SCALED
            assert until(lambda: len(states) >= 5, 5.0)
            assert UavState.decode(states[-1][1]).accel_body_m_s2 == pytest.approx(
                (0.2, -0.1, -G), abs=0.01
            )  # mG quantisation
            n_before = len(fc.commands)
            fc.reboot()  # forgets the rates: the stream stops, heartbeats go on
            assert until(lambda: svc.stats["stream_lost"] + svc.stats["reboots"] >= 1, 5.0)
            assert fc.wait_intervals({32, 30, 26}, 5.0)
            assert len(fc.commands) > n_before
            n = len(states)
            assert until(lambda: len(states) > n + 10, 5.0)


def test_line_noise_is_survived(bus: Bus) -> None:
    states = bus.collect("uav/state")
    with FakeFlightController(script, noise_bytes=40, seed=7) as fc:
        svc = MavIngestService(IngestConfig(device=fc.device, rate_hz=100.0), bus.options)
        with running(svc):
            assert until(lambda: len(states) >= 100, 15.0)
            st = svc.status()
            assert st["bad_bytes"] > 0
            assert fc._out.noise_written > 1000  # type: ignore[attr-defined]
            for _, p in states[-20:]:
                s = UavState.decode(p)
                assert s.attitude_ned_rad == pytest.approx((0.01, -0.02, 1.5), rel=1e-6)
            assert math.isfinite(st["uptime_s"])


def test_vanished_device_is_reopened(bus: Bus, tmp_path) -> None:
    # A stable path (like a udev symlink) that points at whichever pty is current.
    link = tmp_path / "ttyFC"
    states = bus.collect("uav/state")
    fc = FakeFlightController(script).__enter__()
    link.symlink_to(fc.device)
    svc = MavIngestService(IngestConfig(device=str(link)), bus.options)
    with running(svc):
        assert until(lambda: len(states) >= 5, 5.0)
        fc.close()  # the cable is pulled
        link.unlink()
        assert until(lambda: svc.conn is None or svc.status()["last_error"] is not None, 5.0)
        with FakeFlightController(script) as fc2:  # plugged back in
            link.symlink_to(fc2.device)
            n = len(states)
            assert until(lambda: len(states) > n + 10, 10.0)
            assert svc.stats["reopened"] >= 2
            assert fc2.wait_intervals({32, 30, 105}, 1.0)  # rates asked again


def test_without_timesync_a_backlog_keeps_its_own_sample_times() -> None:
    """A flight controller that never answers TIMESYNC: sample times were receive
    times, so frames that queued while mav-ingest was frozen looked new, and 5-7 of
    their patterns latched 0.33-2.0 s late. The arrivals' envelope maps them back."""
    ms = 1_000_000
    boot = 1_000_000 * ms  # local time of the flight controller's boot
    clock = ClockSync()
    # 50 Hz, each frame read 2 to 4 ms after its time stamp
    for k in range(100):
        t_fc = k * 20 * ms
        clock.on_frame(t_fc, boot + t_fc + (2 + k % 3) * ms)
    assert clock.source == "arrival"
    assert clock.to_local(2000 * ms) == boot + 2000 * ms + 2 * ms  # late by the least delay
    # frozen for 2 s: frames 100..199, stamped 2000..3980 ms, are all read at 4000 ms
    for k in range(100, 200):
        clock.on_frame(k * 20 * ms, boot + 4000 * ms)
    # each keeps its own time, not 4000 ms: the first of them is 2 s old when read
    assert clock.to_local(100 * 20 * ms) == boot + 2002 * ms
    assert clock.to_local(199 * 20 * ms) == boot + 3982 * ms
    # TIMESYNC, once answered, takes over (round trip 1 ms, offset -boot)
    clock.on_reply(
        tc1_ns=4000 * ms, ts1_ns=boot + 4000 * ms - ms // 2, t_recv_ns=boot + 4000 * ms + ms // 2
    )
    assert clock.source == "timesync" and clock.to_local(4000 * ms) == boot + 4000 * ms


def _timesync(tc1: int, ts1: int, source: tuple[int, int]) -> _Mav:
    return _Mav("TIMESYNC", source, tc1=tc1, ts1=ts1)


def test_only_the_flight_controllers_answer_to_our_own_request_is_taken() -> None:
    """Any TIMESYNC with tc1 != 0 was taken: another component's, a reply echoing ts1
    in another unit or 0, a reply to a request from before a reboot."""
    svc = LinkSupervisor(IngestConfig(device="/dev/null"))
    svc.target = (1, 1)
    sent = time.monotonic_ns()  # as the service sends it
    svc._timesync_sent.append(sent)

    def handle(msg: _Mav) -> None:
        svc.on_message(msg, time.monotonic_ns(), time.time_ns())

    for msg in (
        _timesync(10**9, sent, (1, 191)),  # a companion computer's answer
        _timesync(10**9, sent // 1000, (1, 1)),  # ts1 in microseconds
        _timesync(10**9, 0, (1, 1)),
    ):
        handle(msg)
    assert svc.stats["timesync_ignored"] == 3 and svc.stats["timesync"] == 0
    svc._on_reboot()  # the request was before the reboot: its answer is not taken
    handle(_timesync(10**9, sent, (1, 1)))
    assert svc.stats["timesync_ignored"] == 4 and svc.stats["timesync"] == 0
    svc._timesync_sent.append(sent)
    handle(_timesync(10**9, sent, (1, 1)))
    assert svc.stats["timesync"] == 1 and svc.clock.rtt_ns is not None


def test_a_ground_stations_interval_ack_is_not_credited_to_ours() -> None:
    """With --out, the flight controller's ack to a station's SET_MESSAGE_INTERVAL
    comes to mav-ingest too; addressed to the station, it is not one of ours."""
    svc = LinkSupervisor(IngestConfig(device="/dev/null"))
    svc.target = (1, 1)  # acks count only from the flight controller
    svc.requested_at = {32: 1, 30: 2}
    ack = {"command": 511, "result": 0}
    svc.on_message(
        _Mav("COMMAND_ACK", (1, 1), **ack, target_system=255, target_component=230), 0, 0
    )
    assert svc.acked == {} and svc.stats["acks_not_ours"] == 1
    svc.on_message(
        _Mav("COMMAND_ACK", (1, 1), **ack, target_system=255, target_component=190), 0, 0
    )
    svc.on_message(_Mav("COMMAND_ACK", (1, 1), **ack, target_system=0, target_component=0), 0, 0)
    assert svc.acked == {32: 0, 30: 0}  # ours, and one of an old firmware without targets


def _heartbeat(mav_type: int, autopilot: int, source: tuple[int, int]) -> _Mav:
    return _Mav("HEARTBEAT", source, type=mav_type, autopilot=autopilot)


def test_a_companion_computers_heartbeat_is_not_the_flight_controller() -> None:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    svc = LinkSupervisor(IngestConfig(device="/dev/null"))
    invalid, apm = mavlink.MAV_AUTOPILOT_INVALID, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    svc.on_message(_heartbeat(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, invalid, (1, 191)), 0, 0)
    svc.on_message(_heartbeat(mavlink.MAV_TYPE_GIMBAL, invalid, (1, 154)), 0, 0)
    assert svc.target is None
    svc.on_message(_heartbeat(mavlink.MAV_TYPE_QUADROTOR, apm, (1, 1)), 0, 0)
    assert svc.target == (1, 1)


class _Tap(Transport):
    """The fake flight controller's pty, keeping every byte it wrote and read."""

    def __init__(self) -> None:
        self.inner = PtyTransport()
        self.device = self.inner.device
        self.description = self.inner.description
        self.written = bytearray()
        self.read_bytes = bytearray()
        self._lock = threading.Lock()  # its two threads write: keep their order

    def write(self, data: bytes) -> None:
        with self._lock:
            self.inner.write(data)
            self.written += data

    def read(self, timeout_s: float) -> bytes:
        data = self.inner.read(timeout_s)
        self.read_bytes += data
        return data

    def close(self) -> None:
        self.inner.close()


class _GroundStation:
    """A fake ground station: a UDP socket that keeps every datagram and its source."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.got: list[bytes] = []
        self.source: tuple[str, int] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._rx, daemon=True)
        self._thread.start()

    def _rx(self) -> None:
        while not self._stop.is_set():
            if select.select([self.sock], [], [], 0.05)[0]:
                data, self.source = self.sock.recvfrom(65535)
                self.got.append(data)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


def _frames(stream: bytes) -> list[bytes]:
    """Each frame of a clean stream as pymavlink's own parser cuts it."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    return [m.get_msgbuf() for m in parser.parse_buffer(stream) or []]


def test_ground_station_gets_every_byte_and_its_commands_reach_the_fc(bus: Bus) -> None:
    """--out udpout: every frame the flight controller wrote arrives at the ground
    station whole and byte for byte (a signed frame, a message id the dialect does
    not know and line noise included), and a COMMAND_LONG (arm) and a PARAM_SET it
    sends back to the address they came from reach the flight controller as sent,
    between mav-ingest's own requests, never inside one."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    states = bus.collect("uav/state")
    gcs = _GroundStation()
    tap = _Tap()
    with FakeFlightController(script, transport=tap) as fc:
        config = IngestConfig(device=fc.device, out=(f"udpout:127.0.0.1:{gcs.port}",))
        svc = MavIngestService(config, bus.options)
        with running(svc):
            assert until(lambda: len(states) >= 20 and gcs.source is not None, 5.0)
            # a signed SYSTEM_TIME, a frame of message id 0xABCDEF, and noise
            signer = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
            signer.signing.secret_key = bytes(range(32))
            signer.signing.sign_outgoing = True
            signed = signer.system_time_encode(1, 2).pack(signer)
            unknown = bytes([0xFD, 3, 0, 0, 7, 1, 1, 0xEF, 0xCD, 0xAB, 1, 2, 3, 0x12, 0x34])
            noise = bytes([0x00, 0xFE, 0x55])
            tap.write(signed + unknown + noise)
            n = len(tap.written)
            # the ground station answers where the frames came from
            station = mavlink.MAVLink(None, srcSystem=250, srcComponent=191)
            arm = station.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(station)
            param = station.param_set_encode(1, 1, b"SYSID_MYGCS", 250.0, 9).pack(station)
            gcs.sock.sendto(arm, gcs.source)
            gcs.sock.sendto(param, gcs.source)
            # someone else, sending to the same port: not for the flight controller
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
                disarm = station.command_long_encode(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0)
                stranger.sendto(disarm.pack(station), gcs.source)
            assert until(lambda: arm in tap.read_bytes and param in tap.read_bytes, 5.0)
            assert until(lambda: (400, 1.0, 0.0, 0.0) in fc.commands, 2.0)
            assert until(lambda: sum(map(len, gcs.got)) >= n + 500, 5.0)
            assert until(lambda: svc.status()["outputs"][0]["foreign"] == 1, 2.0)
            status = svc.status()["outputs"][0]
        written = bytes(tap.written)
    gcs.close()
    got = b"".join(gcs.got)
    start = written.find(gcs.got[0])
    assert start >= 0 and got == written[start : start + len(got)]  # every byte, in order
    head, blob, tail = written[start : start + len(got)].partition(signed + unknown + noise)
    assert blob
    frames = [*_frames(head), signed, *_frames(tail)]
    # whole frames, one a datagram, and between them the bytes that are none
    assert [d for d in gcs.got if d in frames] == frames
    assert unknown + noise in b"".join(d for d in gcs.got if d not in frames)
    kinds = {mavlink.MAVLink(None).decode(bytearray(f)).get_type() for f in frames}
    assert {"HEARTBEAT", "ATTITUDE", "HIGHRES_IMU", "LOCAL_POSITION_NED", "COMMAND_ACK"} <= kinds
    assert status["received"] == 2 and status["errors"] == 0 and status["dropped"] == 0
    # what reached the FC is whole frames only: its writes never interleave
    upstream = bytes(tap.read_bytes)
    assert b"".join(_frames(upstream)) == upstream
    assert disarm.pack(station) not in upstream


def test_dead_ground_stations_do_not_stop_the_states(bus: Bus) -> None:
    """Nobody on the port (ICMP unreachable), a station that never reads (its buffer
    full), and an address with no route: uav/state goes on, every state in order."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        closed_port = s.getsockname()[1]
    deaf = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    deaf.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1)  # the kernel's minimum
    deaf.bind(("127.0.0.1", 0))
    outs = (
        f"udpout:127.0.0.1:{closed_port}",
        f"udpout:127.0.0.1:{deaf.getsockname()[1]}",
        "udpout:192.0.2.1:14550",  # TEST-NET-1: routed nowhere, or no route at all
    )
    states = bus.collect("uav/state")
    with FakeFlightController(script) as fc:
        svc = MavIngestService(IngestConfig(device=fc.device, rate_hz=100.0, out=outs), bus.options)
        with running(svc):

            def tried() -> list[int]:
                return [o["sent"] + o["errors"] for o in svc.status()["outputs"]]

            # past the deaf station's buffer many times over
            assert until(lambda: min(tried()) >= 300, 15.0), svc.status()["outputs"]
            n = len(states)
            assert until(lambda: len(states) >= n + 50, 5.0)
    deaf.close()
    seqs = [UavState.decode(p).seq for _, p in states]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))


def test_a_full_socket_buffer_drops_the_datagram_and_counts_it() -> None:
    from services.mav_ingest.core import parse_output
    from services.mav_ingest.outputs import GroundLink

    link = GroundLink(parse_output("udpout:127.0.0.1:9"))

    class Full:
        def sendto(self, data: bytes, peer: object) -> int:
            raise BlockingIOError

    real, link.sock = link.sock, Full()  # type: ignore[assignment]
    link.send([b"a", b"b"])
    link.sock = real
    link.close()
    assert (link.sent, link.dropped, link.errors) == (0, 2, 0)


def test_the_upstream_budget_is_what_the_line_carries() -> None:
    """57600 baud, 8N1: 5760 bytes a second; 50 ms of it is 288 bytes, at least a
    280-byte frame. Each number below is that arithmetic by hand."""
    from services.mav_ingest.core import UpstreamBudget

    b = UpstreamBudget(57600, 0.05)
    assert b.take(280, 10.0)  # a full bucket: 288, 8 left
    assert not b.take(10, 10.0)
    assert b.take(10, 10.001)  # 8 + 5.76 = 13.76, 3.76 left
    assert not b.take(100, 10.01)  # 3.76 + 51.84 = 55.6
    assert b.take(55, 10.01)
    assert not b.take(289, 20.0)  # ten seconds idle still holds only 288
    assert b.take(288, 20.0)
    slow = UpstreamBudget(9600, 0.05)  # 48 bytes of line: the floor, one largest frame
    assert slow.take(280, 0.0) and not slow.take(1, 0.0)
    assert not slow.take(48, 0.049) and slow.take(47, 0.049)  # 960 B/s x 49 ms = 47.04


def test_mav_ingests_own_requests_go_first_and_the_stations_wait_for_them() -> None:
    """57600 baud: 5760 B/s, a bucket of 288 bytes. Two of our 44-byte requests on a
    full bucket leave 200; ten more (after a station's commands) put it 440 in debt:
    a station's next 44 bytes wait for 484 bytes of line, 84.03 ms."""
    from services.mav_ingest.core import UpstreamBudget

    b = UpstreamBudget(57600, 0.05)
    b.spend(44, 10.0)
    b.spend(44, 10.0)
    assert b.take(200, 10.0) and not b.take(1, 10.0)
    for _ in range(10):
        b.spend(44, 10.0)
    assert not b.take(44, 10.084)  # -440 + 483.84 = 43.84
    assert b.take(44, 10.0841)  # -440 + 484.42 = 44.42


def test_a_flooding_station_gets_only_what_the_line_carries(bus: Bus) -> None:
    """A station floods its udpout with 192-byte datagrams of six whole frames (and a
    few of 3000 bytes, no station's) into a 57600-baud line: uav/state goes on, every
    state in order; what reaches the flight controller is at most 5760 bytes a second
    plus the 288 of a full bucket; the rest is counted; a command sent after the flood
    still gets through."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    flooder = mavlink.MAVLink(None, srcSystem=250, srcComponent=191)
    read = flooder.param_request_read_encode(1, 1, b"ABCDEFGHIJKLMNOP", -1)
    junk, big = read.pack(flooder) * 6, bytes([0x66]) * 3000
    assert len(junk) == 192
    gcs = _GroundStation()
    tap = _Tap()
    states = bus.collect("uav/state")
    t0 = time.monotonic()
    with FakeFlightController(script, transport=tap) as fc:
        out = (f"udpout:127.0.0.1:{gcs.port}",)
        svc = MavIngestService(IngestConfig(device=fc.device, baud=57600, out=out), bus.options)
        with running(svc):
            assert until(lambda: len(states) >= 10 and gcs.source is not None, 5.0)
            assert gcs.source is not None
            for _ in range(3):  # into an empty socket: none lost before it is read
                gcs.sock.sendto(big, gcs.source)
            assert until(lambda: svc.status()["outputs"][0]["oversize"] == 3, 5.0)
            n = len(states)
            while len(states) < n + 100:  # two seconds of states at 50 Hz
                gcs.sock.sendto(junk, gcs.source)
            station = mavlink.MAVLink(None, srcSystem=250, srcComponent=191)
            arm = station.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(station)

            def through() -> bool:
                gcs.sock.sendto(arm, gcs.source)  # as a station repeats an unanswered command
                return until(lambda: (400, 1.0, 0.0, 0.0) in fc.commands, 0.2)

            assert until(through, 5.0)
    elapsed_s = time.monotonic() - t0
    gcs.close()
    link = svc.links[0]
    n_up = tap.read_bytes.count(junk)
    assert big not in tap.read_bytes and link.oversize == 3
    assert n_up * len(junk) <= 5760 * elapsed_s + 288
    assert link.upstream_dropped > 100 * n_up  # thousands sent, a few dozen a second through
    # written = taken - dropped; the fake may not have read the last of them
    assert n_up + tap.read_bytes.count(arm) <= link.received - link.upstream_dropped
    seqs = [UavState.decode(p).seq for _, p in states]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))


def test_udpin_answers_the_stations_that_sent(bus: Bus) -> None:
    """--out udpin:HOST:PORT: nothing goes out until a station sends (as MAVProxy's
    udpin); then the frames go to it, and what it sends reaches the flight controller."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    tap = _Tap()
    with FakeFlightController(script, transport=tap) as fc:
        config = IngestConfig(device=fc.device, out=(f"udpin:127.0.0.1:{port}",))
        svc = MavIngestService(config, bus.options)
        with running(svc), socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs:
            assert until(lambda: svc.status()["outputs"][0]["dropped"] > 0, 5.0)
            assert svc.status()["outputs"][0]["sent"] == 0  # no station yet
            station = mavlink.MAVLink(None, srcSystem=250, srcComponent=191)
            hb = station.heartbeat_encode(6, 8, 0, 0, 4).pack(station)  # a GCS's heartbeat
            gcs.sendto(hb, ("127.0.0.1", port))
            assert select.select([gcs], [], [], 5.0)[0]
            first = gcs.recv(65535)
            assert until(lambda: hb in tap.read_bytes, 5.0)
            assert first in bytes(tap.written)
            assert svc.status()["outputs"][0]["peer"] == f"127.0.0.1:{gcs.getsockname()[1]}"


def test_nothing_a_station_sent_during_an_outage_reaches_the_new_link(bus: Bus, tmp_path) -> None:
    """The flight controller's link goes down; the station goes on sending (100
    heartbeats, more than one wake takes, then an ARM). When the link is back, none of
    it reaches the flight controller: the ARM is seconds old. What the station sends
    after the reopen does reach it."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    link = tmp_path / "ttyFC"
    gcs = _GroundStation()
    first = FakeFlightController(script).__enter__()
    link.symlink_to(first.device)
    config = IngestConfig(device=str(link), out=(f"udpout:127.0.0.1:{gcs.port}",))
    svc = MavIngestService(config, bus.options)
    station = mavlink.MAVLink(None, srcSystem=250, srcComponent=191)
    heartbeat = station.heartbeat_encode(6, 8, 0, 0, 4).pack(station)
    arm = station.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(station)
    later = station.param_set_encode(1, 1, b"SYSID_MYGCS", 250.0, 9).pack(station)
    tap = _Tap()
    with running(svc):
        assert until(lambda: gcs.source is not None and svc.target is not None, 5.0)
        first.close()  # the cable is pulled
        link.unlink()
        assert until(lambda: svc.conn is None, 5.0)
        assert gcs.source is not None
        for _ in range(100):
            gcs.sock.sendto(heartbeat, gcs.source)
        gcs.sock.sendto(arm, gcs.source)  # on loopback: queued once sendto returns
        with FakeFlightController(script, transport=tap):
            link.symlink_to(tap.device)
            # reopened, then the new flight controller's heartbeat
            assert until(lambda: svc.stats["reopened"] == 2 and svc.target is not None, 10.0)
            gcs.sock.sendto(later, gcs.source)
            # one socket, in order: once this is through, anything older would be too
            assert until(lambda: later in tap.read_bytes, 5.0)
            discarded = svc.stats["upstream_discarded"]
    gcs.close()
    assert arm not in tap.read_bytes and heartbeat not in tap.read_bytes
    assert discarded == 101


def test_a_device_not_there_yet_is_looked_for_with_back_off(
    bus: Bus, tmp_path, caplog: pytest.LogCaptureFixture
) -> None:
    """A flight controller plugged in after mav-ingest started: looked for after 0.5,
    1, 2, 4, then every 8 s, one log line each (it was every 0.5 s, two lines a second,
    for as long as it stayed unplugged). The waits are the test's own: no time passes."""
    link = tmp_path / "ttyFC"  # a udev name, there once the cable is in
    svc = MavIngestService(IngestConfig(device=str(link)), bus.options)
    waits: list[float] = []
    plugged: list[FakeFlightController] = []

    def pause(seconds: float) -> None:
        waits.append(seconds)
        if len(waits) == 7:  # plugged in during the seventh wait
            plugged.append(FakeFlightController(script).__enter__())
            link.symlink_to(plugged[0].device)

    svc.pause = pause  # type: ignore[method-assign]
    states = bus.collect("uav/state")
    caplog.set_level("WARNING", logger="liveris")
    try:
        with running(svc):
            assert until(lambda: len(states) >= 5, 10.0)
            assert svc.backoff.attempt == 0  # the link works: from 0.5 s again next time
    finally:
        for fc in plugged:
            fc.close()
    assert waits == [0.5, 1.0, 2.0, 4.0, 8.0, 8.0, 8.0]
    lines = [r.getMessage() for r in caplog.records if "cannot open" in r.getMessage()]
    assert len(lines) == 7, lines
    assert lines[0] == (
        f"mav-ingest: cannot open {link}: no such device (yet: it is looked for until it is "
        "there) (attempt 1; again in 0.5 s)"
    )
    assert svc.stats["open_failed"] == 7 and svc.stats["reopened"] == 1


@pytest.mark.parametrize(
    ("device", "expected"),
    [
        ("/dev/ttyACM0", ("serial", "/dev/ttyACM0", None, "", 0)),
        ("/dev/ttyACM0,57600", ("serial", "/dev/ttyACM0", 57600, "", 0)),
        # by-path names hold ":" (pymavlink took them for UDP addresses)
        (
            "/dev/serial/by-path/pci-0:1:1.0",
            ("serial", "/dev/serial/by-path/pci-0:1:1.0", None, "", 0),
        ),
        ("udpin:0.0.0.0:14550", ("udpin", "", None, "0.0.0.0", 14550)),
        ("udpout:192.168.1.10:14550", ("udpout", "", None, "192.168.1.10", 14550)),
        ("tcp:fc.local:5760", ("tcp", "", None, "fc.local", 5760)),
    ],
)
def test_device_forms(device: str, expected: tuple) -> None:
    d = parse_device(device)
    assert (d.kind, d.path, d.baud, d.host, d.port) == expected


@pytest.mark.parametrize(
    ("device", "needle"),
    [
        ("udpin:0.0.0.0:notaport", "udpin:HOST:PORT, expected HOST:PORT with a port 1-65535"),
        ("udpin:0.0.0.0:0", "with a port 1-65535"),
        ("tcp:::1:5760", "a host name or IPv4 address"),
        ("udpn:0.0.0.0:14550", "did you mean udpin:0.0.0.0:14550?"),
        ("0.0.0.0:14550", "did you mean udpin:0.0.0.0:14550?"),
        ("/dev/ttyACM0,fast", "PATH,BAUD with a baud in 1..12000000"),
        ("/dev/ttyACM0,0", "PATH,BAUD"),
        ("", "a serial device path or"),
    ],
)
def test_device_mistakes(device: str, needle: str) -> None:
    with pytest.raises(ValueError, match=re.escape(needle)):
        parse_device(device)


def _udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _GimbalBeside(Transport):
    """The fake flight controller's UDP link, and beside it a gimbal (system 1,
    component 154) on its own socket that sends an ATTITUDE with roll 1.0 rad,
    stamped with the flight controller's clock, right after each of the flight
    controller's: between its ATTITUDE and its IMU sample, where the assembler pairs."""

    def __init__(self, address: str, port: int) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink

        from liveris.lab.fakes.transport import UdpTransport

        self.inner = UdpTransport(address)
        self.description = self.inner.description
        self.device = address
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=154)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = port
        self.sent = 0

    def attitude(self, t_ms: int) -> None:
        self.sock.sendto(
            self.mav.attitude_encode(t_ms, 1.0, 0, 0, 0, 0, 0).pack(self.mav),
            ("127.0.0.1", self.port),
        )
        self.sent += 1

    def write(self, data: bytes) -> None:
        self.inner.write(data)
        if data[0] == 0xFD and data[7:10] == bytes([30, 0, 0]):  # the FC's ATTITUDE
            self.attitude(int.from_bytes(data[10:14], "little"))  # its time_boot_ms

    def read(self, timeout_s: float) -> bytes:
        return self.inner.read(timeout_s)

    def close(self) -> None:
        self.inner.close()
        self.sock.close()


def test_a_gimbals_attitude_never_reaches_a_state(bus: Bus) -> None:
    """A second MAVLink node on a udpin device (component 154, a gimbal's id) sends
    ATTITUDE with roll 1.0 rad on the flight controller's own clock, from before the
    flight controller's first heartbeat on, and each time between the flight
    controller's ATTITUDE and IMU sample: its roll went into uav/state (and the
    patterns). Now every state carries the flight controller's attitude, and each of
    the gimbal's frames is counted, none fed."""
    port = _udp_port()
    states = bus.collect("uav/state")
    svc = MavIngestService(IngestConfig(device=f"udpin:127.0.0.1:{port}"), bus.options)
    with running(svc):
        assert until(lambda: svc.conn is not None, 5.0)
        gimbal = _GimbalBeside(f"127.0.0.1:{port}", port)
        fc = FakeFlightController(script, transport=gimbal)
        for _ in range(10):  # before any heartbeat
            gimbal.attitude(fc.boot_ms())
        with fc:
            assert until(lambda: len(states) >= 50, 5.0)
            rolls = {UavState.decode(p).attitude_ned_rad[0] for _, p in states}
            assert sorted(rolls) == [pytest.approx(0.01, rel=1e-6)], rolls
            fc.paused = True
            sent = gimbal.sent
            # by hand: each datagram the gimbal sent is one ATTITUDE from 1/154
            assert until(lambda: svc.status()["not_flight_controller"] == sent, 2.0), (
                svc.status()["not_flight_controller"],
                sent,
            )
            assert svc.status()["not_flight_controller_by_source"] == {"1/154": sent}
    rolls = {UavState.decode(p).attitude_ned_rad[0] for _, p in states}
    assert sorted(rolls) == [pytest.approx(0.01, rel=1e-6)], rolls  # to the last


def test_a_stream_slowed_where_mav_ingest_cannot_see_is_asked_for_again(bus: Bus) -> None:
    """ATTITUDE slowed to 10 Hz by what mav-ingest does not see (a command on another
    link, a parameter): the stream went on, so it was never asked for again. Measured
    against rate_hz over 0.5 s windows, it is asked for again within two windows."""
    states = bus.collect("uav/state")
    with FakeFlightController(script) as fc:
        svc = MavIngestService(IngestConfig(device=fc.device), bus.options)
        with running(svc):
            assert until(lambda: len(states) >= 20, 5.0)
            n_commands = len(fc.commands)
            fc.set_interval(30, 100_000)
            # by hand: the window the change fell in may still hold half its frames;
            # the next is at 10 Hz: at most two windows of 0.5 s, plus a poll (50 ms)
            # and the request's way there
            assert until(lambda: fc.intervals_us.get(30) == 20000, 1.2), fc.intervals_us
            assert [c[:3] for c in fc.commands[n_commands:]] == [(511, 30.0, 20000.0)]
            assert svc.status()["rate_rerequests"] == 1


class _Sender:
    """A MAVLink node on UDP that sends ``frame()`` every ``period_s`` to ``address``
    from its own socket (on ``host``), and keeps every datagram sent back to it."""

    def __init__(
        self, address: tuple[str, int], period_s: float, frame, host: str = "127.0.0.1"
    ) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, 0))
        self.address, self.period_s, self.frame = address, period_s, frame
        self.sent = 0
        self.got: list[bytes] = []
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=f, daemon=True) for f in (self._tx, self._rx)]
        for t in self._threads:
            t.start()

    def _tx(self) -> None:
        next_s = time.monotonic()
        while not self._stop.is_set():
            self.sock.sendto(self.frame(), self.address)
            self.sent += 1
            next_s += self.period_s
            self._stop.wait(max(0.0, next_s - time.monotonic()))

    def _rx(self) -> None:
        while not self._stop.is_set():
            if select.select([self.sock], [], [], 0.05)[0]:
                self.got.append(self.sock.recv(65535))

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.address)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2)
        self.sock.close()


def _fresh_attitude(payload: bytes) -> bool:
    """The state's attitude is its IMU sample's partner, not a stalled one (ArduPilot
    and the fake send both in one 20 ms slot)."""
    s = UavState.decode(payload)
    return abs(s.t_fc_imu_ns - s.t_fc_attitude_ns) <= 10 * MS


def test_a_stations_interval_command_is_followed_by_ours_and_a_stranger_takes_no_downlink(
    bus: Bus,
) -> None:
    """--out udpin: the real station connects (a heartbeat a second, and MAVProxy's
    REQUEST_DATA_STREAM of EXTRA1 at 4 Hz); a stranger then sends heartbeats at 50 Hz
    to the same port and one 44-byte SET_MESSAGE_INTERVAL (ATTITUDE every 1 s). Each
    left ATTITUDE slower than asked, for good: the stream went on, so nothing asked
    again, and the RIS stayed on its fallback. And the last sender took the downlink:
    the station got 3 % of it. Now ATTITUDE is at 50 Hz again within 0.2 s of each,
    and the station gets every frame while the stranger sends (the stranger, holding
    one of the free places, too)."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    port = _udp_port()
    tap = _Tap()
    states = bus.collect("uav/state")
    mav = mavlink.MAVLink(None, srcSystem=250, srcComponent=191)
    heartbeat = mav.heartbeat_encode(6, 8, 0, 0, 4).pack(mav)  # a GCS's
    with FakeFlightController(script, transport=tap) as fc:
        config = IngestConfig(device=fc.device, out=(f"udpin:127.0.0.1:{port}",))
        svc = MavIngestService(config, bus.options)
        with running(svc):
            station = _Sender(("127.0.0.1", port), 1.0, lambda: heartbeat)
            stranger = None
            try:
                assert until(lambda: len(states) >= 20 and len(station.got) >= 20, 5.0)
                n_rds = len(fc.data_stream_requests)
                station.send(mav.request_data_stream_encode(1, 1, 10, 4, 1).pack(mav))
                assert until(lambda: len(fc.data_stream_requests) > n_rds, 2.0)
                assert until(lambda: fc.intervals_us.get(30) == 20000, 0.2), fc.intervals_us

                stranger = _Sender(("127.0.0.1", port), 0.02, lambda: heartbeat)
                assert until(lambda: stranger.sent >= 5, 1.0)
                imu_0, got_0 = fc.sent["HIGHRES_IMU"], len(station.got)
                hostile = mav.command_long_encode(1, 1, 511, 0, 30, 1e6, 0, 0, 0, 0, 0)
                stranger.send(hostile.pack(mav))
                assert until(lambda: (511, 30.0, 1e6, 0.0) in fc.commands, 2.0)
                assert until(lambda: fc.intervals_us.get(30) == 20000, 0.2), fc.intervals_us
                n = len(states)
                assert until(lambda: len(states) >= n + 50, 3.0)
                imu_1 = fc.sent["HIGHRES_IMU"]

                def imu_got() -> int:
                    return sum(d[7:10] == bytes([105, 0, 0]) for d in station.got[got_0:])

                # every IMU frame written meanwhile reached the station, one datagram each
                assert until(lambda: imu_got() >= imu_1 - imu_0, 1.0), (imu_got(), imu_1 - imu_0)
                assert imu_1 - imu_0 >= 50
            finally:
                station.close()
                if stranger is not None:
                    stranger.close()
    # every state after the stranger's command pairs its IMU with a fresh attitude
    assert all(_fresh_attitude(p) for _, p in states[n:]), [
        UavState.decode(p).t_fc_attitude_ns for _, p in states[n:]
    ]


def test_a_close_while_the_loop_waits_ends_its_step_cleanly(monkeypatch) -> None:
    """close() (SIGTERM, the end of a test) clears the connection while the loop waits
    in select: the step's end then sent what the core asked for on None, an
    AttributeError that run() does not catch (a traceback at shutdown)."""
    from liveris.kernel.options import BusOptions
    from services.mav_ingest import service

    with FakeFlightController(script) as fc:
        svc = MavIngestService(IngestConfig(device=fc.device), BusOptions())
        assert svc._open_conn()

        def closing_select(*args: object) -> tuple[list, list, list]:
            svc._close_conn()
            return [], [], []

        # the service's own select only: the fake's threads wait in select too
        monkeypatch.setattr(service, "select", SimpleNamespace(select=closing_select))
        with contextlib.suppress(OSError, ValueError, TypeError):  # run() takes these
            svc._step()
        svc.close()


def test_a_udpin_device_writes_to_the_flight_controller_alone(bus: Bus) -> None:
    """--device udpin: a stranger on the port (a byte every 20 ms, and one empty
    datagram) and 3000 other senders (a source port each) beside the flight controller.
    pymavlink's udpin sent each write to every sender it had heard, a set that only
    grew (one write took 671 ms with 34,000), so the stranger got our rate requests and
    TIMESYNC; the empty datagram was a device that "returned no data", reopened. Now
    every write goes to the flight controller's address alone, and the states keep
    their rate."""
    from liveris.lab.fakes.transport import UdpTransport

    port = _udp_port()
    states = bus.collect("uav/state")
    svc = MavIngestService(IngestConfig(device=f"udpin:127.0.0.1:{port}"), bus.options)
    with running(svc):
        assert until(lambda: svc.conn is not None, 5.0)
        stranger = _Sender(("127.0.0.1", port), 0.02, lambda: b"\x00")
        try:
            with FakeFlightController(script, transport=UdpTransport(f"127.0.0.1:{port}")) as fc:
                assert until(lambda: len(states) >= 20, 5.0)
                for _ in range(3000):
                    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as other:
                        other.sendto(b"\x00", ("127.0.0.1", port))
                stranger.send(b"")
                n, timesync = len(states), svc.status()["timesync"]
                assert until(lambda: len(states) >= n + 100, 3.0)  # 2 s of 50 Hz, within 3
                # writes went on after them: TIMESYNC a second, each answered
                assert until(lambda: svc.status()["timesync"] >= timesync + 2, 3.0)
                assert fc.intervals_us == {32: 20000, 30: 20000, 105: 20000}
                status = svc.status()
        finally:
            stranger.close()
    assert stranger.got == []
    assert svc.stats["reopened"] == 1 and len(svc.conn.clients if svc.conn else ()) == 0
    assert status["flight_controller_address"].startswith("127.0.0.1:")


def _upstream_frames(read: bytes) -> list:
    """What the flight controller read, decoded frame by frame (it must be frames only)."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    msgs = parser.parse_buffer(read) or []
    assert b"".join(m.get_msgbuf() for m in msgs) == read
    return msgs


def _is_interval(m, interval_us: float, source: tuple[int, int]) -> bool:
    return (
        m.get_type() == "COMMAND_LONG"
        and m.command == 511
        and m.param1 == 30
        and m.param2 == interval_us
        and (m.get_srcSystem(), m.get_srcComponent()) == source
    )


def test_only_whole_valid_frames_go_up_so_none_can_eat_our_request(bus: Bus) -> None:
    """Serial line, --out udpout. A station's ATTITUDE-off datagram ending in FD FF (the
    header of a 255-byte frame), then 50 datagrams of FD FF: the flight controller's
    parser was left inside a frame and took mav-ingest's request after it for payload
    (ATTITUDE off for good). A SET_MESSAGE_INTERVAL (36000 us) split over two datagrams
    reached the flight controller whole on the line, while the watcher, reading each
    datagram alone, saw none (ATTITUDE at 27.8 Hz for good). Now only whole, CRC-valid
    frames go up: our request is the next frame after the station's, the split command
    never arrives, and the bytes of no frame are counted (2 + 50 x 2 + 44, by hand)."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    gcs = _GroundStation()
    tap = _Tap()
    station = mavlink.MAVLink(None, srcSystem=250, srcComponent=191)
    off = station.command_long_encode(1, 1, 511, 0, 30, -1, 0, 0, 0, 0, 0).pack(station)
    slow = station.command_long_encode(1, 1, 511, 0, 30, 36000, 0, 0, 0, 0, 0).pack(station)
    arm = station.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(station)
    with FakeFlightController(script, transport=tap) as fc:
        config = IngestConfig(device=fc.device, out=(f"udpout:127.0.0.1:{gcs.port}",))
        svc = MavIngestService(config, bus.options)
        with running(svc):
            assert until(lambda: fc.intervals_us.get(30) == 20000 and gcs.source, 5.0)
            assert gcs.source is not None
            gcs.sock.sendto(off + b"\xfd\xff", gcs.source)
            for _ in range(50):
                gcs.sock.sendto(b"\xfd\xff", gcs.source)
            gcs.sock.sendto(slow[:12], gcs.source)
            gcs.sock.sendto(slow[12:], gcs.source)
            gcs.sock.sendto(arm, gcs.source)  # one socket, in order: after all of them
            assert until(lambda: (400, 1.0, 0.0, 0.0) in fc.commands, 5.0)
            assert fc.intervals_us.get(30) == 20000
            bad = svc.status()["outputs"][0]["upstream_bad_bytes"]
    gcs.close()
    msgs = _upstream_frames(bytes(tap.read_bytes))
    k = next(i for i, m in enumerate(msgs) if _is_interval(m, -1, (250, 191)))
    assert _is_interval(msgs[k + 1], 20000, (255, 190))  # ours, at once
    assert not any(_is_interval(m, 36000, (250, 191)) for m in msgs)
    assert bad == 2 + 50 * 2 + 44


def test_a_stations_flood_of_interval_commands_leaves_attitude_45_hz(bus: Bus) -> None:
    """--out udpin: a station sends ATTITUDE off (-1) and every 0.5 us (ArduPilot's
    (int32_t) makes it 0, the default rate; the watcher took it for "faster than
    ours") in turn, a thousand a second for two seconds. Our request at most once per
    20 ms let the -1 between win: 22 ATTITUDE frames in 5 s. Now at most 4, then one
    a second, of such commands go (4 + 3 over the flood's 2-3 s), each followed by our
    request as the next frame on the line, and ATTITUDE keeps 45 frames or more in
    every second (the fake's own log of what it wrote)."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    port = _udp_port()
    tap = _Tap()
    mav = mavlink.MAVLink(None, srcSystem=250, srcComponent=191)
    hostile = [
        mav.command_long_encode(1, 1, 511, 0, 30, interval, 0, 0, 0, 0, 0).pack(mav)
        for interval in (-1, 0.5)
    ]
    heartbeat = mav.heartbeat_encode(6, 8, 0, 0, 4).pack(mav)
    with FakeFlightController(script, transport=tap) as fc:
        config = IngestConfig(device=fc.device, out=(f"udpin:127.0.0.1:{port}",))
        svc = MavIngestService(config, bus.options)
        with running(svc):
            station = _Sender(("127.0.0.1", port), 1.0, lambda: heartbeat)
            stop, count = threading.Event(), [0]

            def flood() -> None:  # from the station's own socket: it has a place
                next_s = time.monotonic()
                while not stop.is_set() and count[0] < 2000:
                    station.send(hostile[count[0] % 2])
                    count[0] += 1
                    next_s += 0.001
                    stop.wait(max(0.0, next_s - time.monotonic()))

            thread = threading.Thread(target=flood, daemon=True)
            try:
                assert until(lambda: fc.intervals_us.get(30) == 20000 and station.got, 5.0)
                fc.write_log = []
                t0 = time.monotonic()
                thread.start()
                assert until(lambda: count[0] >= 2000, 10.0)
                elapsed_s = time.monotonic() - t0
                log = list(fc.write_log)
            finally:
                stop.set()
                if thread.is_alive():
                    thread.join(2)
                station.close()
        stats = svc.link.stats
    att = [t for msg_id, _, t in log if msg_id == 30]
    end = att[-1]
    windows = [sum(1 for u in att if t <= u < t + 1e9) for t in att if t + 1e9 <= end]
    assert min(windows) >= 45, min(windows)
    msgs = _upstream_frames(bytes(tap.read_bytes))
    theirs = [
        i for i, m in enumerate(msgs) if m.get_type() == "COMMAND_LONG" and m.get_srcSystem() == 250
    ]
    assert 4 <= len(theirs) <= 4 + math.ceil(elapsed_s)
    assert all(_is_interval(msgs[i + 1], 20000, (255, 190)) for i in theirs)
    assert stats["station_rate_changes"] >= 1000  # most seen; of those, the rest dropped


def test_a_udpin_place_needs_a_heartbeat_from_an_allowed_network(bus: Bus) -> None:
    """--out udpin with out_allow 127.0.0.1/32. Four senders of 9 bytes that are no
    MAVLink (a spoofer's, from any address) took the four places before the station
    came, and mav-ingest sent them the telemetry; a sender on 127.0.0.2 (outside the
    allowed network) sending heartbeats takes none either. The station's heartbeat
    gets it a place: only it gets the downlink."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    port = _udp_port()
    mav = mavlink.MAVLink(None, srcSystem=250, srcComponent=191)

    def heartbeat() -> bytes:
        return mav.heartbeat_encode(6, 8, 0, 0, 4).pack(mav)

    with FakeFlightController(script) as fc:
        config = IngestConfig(
            device=fc.device, out=(f"udpin:127.0.0.1:{port}",), out_allow=("127.0.0.1/32",)
        )
        svc = MavIngestService(config, bus.options)
        with running(svc):
            junk = [_Sender(("127.0.0.1", port), 0.02, lambda: bytes(9)) for _ in range(4)]
            outside = _Sender(("127.0.0.1", port), 0.05, heartbeat, host="127.0.0.2")
            station = None
            try:
                assert until(lambda: min(j.sent for j in junk) >= 5 and outside.sent >= 5, 5.0)
                station = _Sender(("127.0.0.1", port), 0.1, heartbeat)
                assert until(lambda: len(station.got) >= 50, 5.0)
                peers = svc.status()["outputs"][0]["peers"]
                expected = [f"127.0.0.1:{station.sock.getsockname()[1]}"]
            finally:
                for sender in [*junk, outside, station]:
                    if sender is not None:
                        sender.close()
    assert [j.got for j in junk] == [[]] * 4 and outside.got == []
    assert peers == expected


def test_a_udpin_sees_when_the_kernel_dropped_datagrams() -> None:
    """The receive buffer asked for is large (4 MiB, as the kernel allows); made small
    here and overfilled, the kernel drops datagrams. The first one queued after the
    drops says so (SO_RXQ_OVFL): counted, and the stations' silence from then on is no
    sign they left. Heartbeats of a station: each datagram one whole frame, taken."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from services.mav_ingest.core import parse_output
    from services.mav_ingest.framing import FrameSync
    from services.mav_ingest.outputs import GroundLink
    from services.mav_ingest.service import _crc_extra

    port = _udp_port()
    link = GroundLink(parse_output(f"udpin:127.0.0.1:{port}"))
    assert link.status()["receive_buffer_bytes"] >= 200_000  # what this kernel allowed
    link.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    mav = mavlink.MAVLink(None, srcSystem=250, srcComponent=191)
    heartbeat = mav.heartbeat_encode(6, 8, 0, 0, 4).pack(mav)
    sync = FrameSync(_crc_extra)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as station:
        for _ in range(1000):
            station.sendto(heartbeat, ("127.0.0.1", port))
        taken = []
        while batch := link.receive(sync):
            taken += batch
        assert link.overflowed == 0  # these were queued before the drops
        station.sendto(heartbeat, ("127.0.0.1", port))
        taken += link.receive(sync)
    link.close()
    assert 0 < len(taken) < 1000 and all(frames == [heartbeat] for _, frames in taken)
    assert link.overflowed == 1001 - len(taken)
    assert link.stations is not None and link.stations._overflow_ns is not None


def test_the_fake_reads_an_interval_as_ardupilots_c_casts_do() -> None:
    """param1 and param2 cast to integers as ArduPilot's (int32_t) casts do: toward
    zero (0.5 us is 0: the stream stops, the fake having no default rate), saturated
    (inf: 2**31 - 1 us), NaN as 0; int() of NaN raised in its receive thread, which
    died. An interval for a message it does not stream (GLOBAL_POSITION_INT) is kept
    and nothing sent: its send thread died on it."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=230)
    with FakeFlightController(script) as fc:
        for param1, param2 in (
            (30, 20000),
            (33, 1e5),
            (float("nan"), float("nan")),
            (32, math.inf),
        ):
            fc._handle(mav.command_long_encode(1, 1, 511, 0, param1, param2, 0, 0, 0, 0, 0))
        assert fc.intervals_us == {30: 20000, 33: 100000, 32: 2**31 - 1}
        n = fc.sent.get("ATTITUDE", 0)
        assert until(lambda: fc.sent.get("ATTITUDE", 0) >= n + 5, 2.0)  # it sends on
        fc._handle(mav.command_long_encode(1, 1, 511, 0, 30, 0.5, 0, 0, 0, 0, 0))
        assert 30 not in fc.intervals_us
