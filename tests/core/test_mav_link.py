"""mav-ingest's link supervision (services/mav_ingest/link.py), fed hand-made messages
and times: what it asks of the flight controller, when, and what feeds a state. Each
expectation is docs/mavlink.md's rule worked by hand; no time passes."""

from __future__ import annotations

from services.mav_ingest.core import IngestConfig
from services.mav_ingest.link import (
    FORWARD,
    LinkSupervisor,
    SetInterval,
    TimesyncRequest,
    Upstream,
)
from tests.support.mav import (
    FC,
    GIMBAL_IDS,
    QUADROTOR,
    Mav,
    ack,
    attitude,
    command,
    heartbeat,
    highres_imu,
    position,
)

MS = 1_000_000
S = 1_000_000_000
POS, ATT, HR, SC = 32, 30, 105, 26


def intervals(requests: list) -> list[int]:
    return [r.msg_id for r in requests if isinstance(r, SetInterval)]


def identified(config: IngestConfig | None = None, now: int = 0) -> LinkSupervisor:
    link = LinkSupervisor(config or IngestConfig())
    link.on_message(heartbeat(), now, now)
    return link


def streaming(
    link: LinkSupervisor, t0_ms: int, t1_ms: int, period_ms: int = 20, skip: tuple = ()
) -> list:
    """The flight controller's 50 Hz cycle (position, attitude, IMU in one slot) from
    t0 to t1 (boot clock = steady clock here); the states it completed."""
    out = []
    for t in range(t0_ms, t1_ms, period_ms):
        for kind, make in ((POS, position), (ATT, attitude), (HR, highres_imu)):
            if kind in skip:
                continue
            state = link.on_message(make(t), t * MS, t * MS)
            if state is not None:
                out.append(state)
        if t % 100 == 0:
            link.on_message(heartbeat(), t * MS, t * MS)
    return out


def test_the_heartbeat_starts_the_requests_and_an_unacknowledged_one_is_sent_again() -> None:
    link = LinkSupervisor(IngestConfig(rate_hz=50.0))
    assert link.poll(0) == []  # nobody known yet
    link.on_message(heartbeat(), 0, 0)
    first = link.poll(0)
    # one request per stream, 20000 us for 50 Hz, to the heartbeat's ids; a TIMESYNC
    assert first == [
        SetInterval(FC, POS, 20000),
        SetInterval(FC, ATT, 20000),
        SetInterval(FC, HR, 20000),
        TimesyncRequest(0),
    ]
    link.on_message(ack(), 1 * MS, 1 * MS)  # credited to the oldest: position
    assert link.acked == {POS: 0}
    streaming(link, 20, 1000, skip=(ATT, HR))  # position comes, at its rate
    assert link.poll(999 * MS) == []  # within REQUEST_RETRY_S = 1 s of the requests
    # 1 s on: the two unanswered again, and the next TIMESYNC (timesync_period_s)
    assert link.poll(1000 * MS) == [
        SetInterval(FC, ATT, 20000),
        SetInterval(FC, HR, 20000),
        TimesyncRequest(1000 * MS),
    ]


def test_a_stream_that_stops_while_heartbeats_go_on_is_asked_for_again() -> None:
    """The last frames at 600 ms; polled every 10 ms, the first poll more than
    stream_timeout_s = 1 s after them is at 1610 ms. The window from 500 to 1000 ms
    held 5 frames of each (10 Hz), but every stream was silent for its last 400 ms:
    stopped, not slow."""
    link = LinkSupervisor(IngestConfig())
    assert fly(link, 0, 600, {POS: 50, ATT: 50, HR: 50}) == [(0, POS), (0, ATT), (0, HR)]
    assert fly(link, 601, 1700, {}) == [(1610, POS), (1610, ATT), (1610, HR)]
    assert link.stats["stream_lost"] == 1
    assert link.stats["rate_rerequests"] == 0


def test_no_heartbeat_for_three_seconds_is_a_lost_link_and_the_next_names_the_fc() -> None:
    link = identified(IngestConfig(imu="highres"))
    link.poll(0)
    link.poll(3000 * MS)  # 3 s: not more than heartbeat_timeout_s
    assert link.target == FC
    assert link.poll(3001 * MS) == [] and link.target is None
    assert link.stats["link_lost"] == 1
    link.on_message(heartbeat(), 4 * S, 4 * S)
    assert intervals(link.poll(4 * S)) == [POS, ATT, HR]  # asked again


def test_highres_imu_denied_or_silent_falls_back_to_scaled_imu() -> None:
    denied = identified()
    denied.poll(0)
    for result in (0, 0, 2):  # MAV_RESULT_DENIED for the third, HIGHRES_IMU
        denied.on_message(ack(result), MS, MS)
    assert intervals(denied.poll(2 * MS)) == [SC]
    silent = identified()
    silent.poll(0)
    for _ in range(3):
        silent.on_message(ack(), MS, MS)
    streaming(silent, 0, 2000, skip=(HR,))  # position and attitude, no HIGHRES_IMU
    assert SC not in intervals(silent.poll(2000 * MS))  # imu_fallback_s = 2 s: not more
    assert intervals(silent.poll(2001 * MS)) == [SC]
    assert silent.streams() == (POS, ATT, SC)


def test_a_reboot_clears_what_was_asked() -> None:
    link = identified()
    link.poll(0)
    for _ in range(3):
        link.on_message(ack(), 0, 0)
    streaming(link, 50_000, 50_100)  # boot clock at 50 s
    assert link.on_message(position(200), 50_100 * MS, 50_100 * MS) is None  # back to 0.2 s
    assert link.stats["reboots"] == 1
    assert intervals(link.poll(50_100 * MS)) == [POS, ATT, HR]


def test_a_gimbals_attitude_between_the_fcs_attitude_and_imu_is_counted_not_fed() -> None:
    """ATTITUDE from 1/154 on the flight controller's clock, in the slot between its
    ATTITUDE and its IMU sample: the IMU paired with it (roll 1.0 in the state)."""
    link = identified()
    link.on_message(position(0), 0, 0)
    states = []
    for t in range(0, 200, 20):
        link.on_message(attitude(t), t * MS, t * MS)
        link.on_message(attitude(t + 1, source=GIMBAL_IDS, roll=1.0), t * MS, t * MS)
        states.append(link.on_message(highres_imu(t + 1), t * MS, t * MS))
    assert [s.attitude_ned_rad[0] for s in states] == [0.1] * 10
    assert link.stats["not_flight_controller"] == 10
    assert link.status()["not_flight_controller_by_source"] == {"1/154": 10}


def test_before_a_heartbeat_no_frame_feeds_a_state_nor_the_clock() -> None:
    link = LinkSupervisor(IngestConfig())
    for t in (0, 20):
        for make in (position, attitude, highres_imu):
            assert link.on_message(make(t), t * MS, t * MS) is None
    assert link.clock.source is None and link.assembler.position is None
    assert link.status()["not_flight_controller_by_source"] == {"1/1": 6}
    link.on_message(heartbeat(), 40 * MS, 40 * MS)
    link.on_message(position(40), 40 * MS, 40 * MS)
    link.on_message(attitude(40), 40 * MS, 40 * MS)
    assert link.on_message(highres_imu(41), 41 * MS, 41 * MS) is not None


def test_only_the_flight_controllers_ack_is_credited() -> None:
    link = identified()
    link.poll(0)
    link.on_message(ack(source=GIMBAL_IDS), MS, MS)  # to us, but from a gimbal
    assert link.acked == {} and link.stats["acks_not_ours"] == 1
    link.on_message(ack(), MS, MS)
    assert link.acked == {POS: 0}


def test_another_autopilots_heartbeat_neither_keeps_the_link_nor_takes_it() -> None:
    """Heartbeats of system 2 while 1/1 is the flight controller: counted, ignored;
    1/1 silent for 3 s is a lost link all the same, and then 2/1's next heartbeat
    names it. 1/1's position never pairs with 2/1's attitude and IMU sample."""
    other = (2, 1)
    link = identified(IngestConfig(imu="highres"))
    link.on_message(position(0), 0, 0)
    for t in range(0, 3001, 500):
        link.on_message(heartbeat(other), t * MS, t * MS)
    assert link.target == FC and link.stats["other_heartbeats"] == 7
    link.poll(3001 * MS)
    assert link.target is None and link.stats["link_lost"] == 1
    link.on_message(heartbeat(other), 3500 * MS, 3500 * MS)
    assert link.target == other and link.stats["flight_controller_changed"] == 1
    link.on_message(attitude(100, source=other), 3501 * MS, 3501 * MS)
    assert link.on_message(highres_imu(101, source=other), 3502 * MS, 3502 * MS) is None
    assert link.assembler.waiting_for_position == 1  # 1/1's position is gone
    # the same flight controller back after a lost link keeps what it had sent
    again = identified()
    again.on_message(position(0), 0, 0)
    again.poll(3001 * MS)
    again.on_message(heartbeat(), 3500 * MS, 3500 * MS)
    assert again.stats["flight_controller_changed"] == 0 and again.assembler.position


def fly(link: LinkSupervisor, t0_ms: int, t1_ms: int, hz: dict[int, float]) -> list:
    """The flight controller from t0 to t1: heartbeats at 1 Hz, each stream at its own
    rate, every request acknowledged ACCEPTED at once; mav-ingest polled every 10 ms.
    The (time ms, msg id) of each rate request."""
    makers = {POS: position, ATT: attitude, HR: highres_imu}
    next_ms = dict.fromkeys(hz, float(t0_ms))
    asked = []
    for t in range(t0_ms, t1_ms + 1):
        now = t * MS
        if t % 1000 == 0:
            link.on_message(heartbeat(), now, now)
        for msg_id, rate in hz.items():
            if rate > 0 and t >= next_ms[msg_id]:
                link.on_message(makers[msg_id](t), now, now)
                next_ms[msg_id] += 1000 / rate
        if t % 10 == 0:
            for request in link.poll(now):
                if isinstance(request, SetInterval):
                    asked.append((t, request.msg_id))
                    link.on_message(ack(), now, now)
    return asked


def test_a_stream_at_10_hz_of_50_is_asked_for_again_at_the_end_of_its_window() -> None:
    """Accepted at 0; ATTITUDE comes at 10 Hz: 5 frames in the 0.5 s window, 10 Hz,
    under 25. The other two at 50 Hz are left alone."""
    link = LinkSupervisor(IngestConfig(rate_hz=50.0))
    asked = fly(link, 0, 990, {POS: 50, ATT: 10, HR: 50})
    assert asked == [(0, POS), (0, ATT), (0, HR), (500, ATT)]
    assert link.stats["rate_rerequests"] == 1
    assert link.status()["rates_hz"] == {
        "LOCAL_POSITION_NED": 50.0,
        "ATTITUDE": 10.0,
        "HIGHRES_IMU": 50.0,
    }


def test_half_the_rate_is_the_line() -> None:
    """12 frames in a 0.5 s window are 24 Hz, under 25: slow; 13 are 26 Hz: not."""
    assert fly(LinkSupervisor(IngestConfig()), 0, 600, {POS: 50, ATT: 24, HR: 50})[3:] == [
        (500, ATT)
    ]
    assert fly(LinkSupervisor(IngestConfig()), 0, 600, {POS: 50, ATT: 26, HR: 50})[3:] == []


def test_a_stream_that_stays_slow_is_asked_for_with_back_off_and_at_once_when_it_recovered() -> (
    None
):
    """Windows end every 0.5 s. Slow at 0.5 s: asked; then no sooner than 1, 2, 4, 8,
    16, 30 s after each: at 1.5, 3.5, 7.5, 15.5, 31.5 s, and 61.5 beyond 40 s."""
    link = LinkSupervisor(IngestConfig())
    asked = fly(link, 0, 40_000, {POS: 50, ATT: 5, HR: 50})
    assert [t for t, msg_id in asked[3:]] == [500, 1500, 3500, 7500, 15500, 31500]
    assert {msg_id for _, msg_id in asked[3:]} == {ATT}
    # at the rate for a window: slow again later is asked for at once
    assert fly(link, 40_001, 41_000, {POS: 50, ATT: 50, HR: 50}) == []
    assert fly(link, 41_001, 41_600, {POS: 50, ATT: 5, HR: 50}) == [(41_500, ATT)]


def test_a_slow_rate_is_measured_over_ten_of_its_intervals() -> None:
    """At 1 Hz a window is 10 s (10 intervals), not 0.5 s, where one frame or none
    would be 0 or 2 Hz: a stream at 0.4 Hz is asked for again at 10 s, one at 1 Hz never."""
    slow = fly(LinkSupervisor(IngestConfig(rate_hz=1.0)), 0, 10_500, {POS: 1, ATT: 0.4, HR: 1})
    assert slow[3:] == [(10_000, ATT)]
    assert (
        fly(LinkSupervisor(IngestConfig(rate_hz=1.0)), 0, 10_500, {POS: 1, ATT: 1, HR: 1})[3:] == []
    )


def accepted(config: IngestConfig | None = None) -> LinkSupervisor:
    """Identified at 0, the three streams asked for and accepted."""
    link = identified(config)
    link.poll(0)
    for _ in range(3):
        link.on_message(ack(), 0, 0)
    return link


def test_a_stations_interval_command_that_slows_a_stream_is_followed_by_ours() -> None:
    """ATTITUDE every 1 s (the hostile 44-byte datagram), by COMMAND_LONG or
    COMMAND_INT, to the flight controller or to all: forwarded, and our 50 Hz request
    right after it. Faster or as fast as ours, another message, another system, an arm:
    forwarded, nothing after."""
    for hostile in (
        command(511, ATT, 1e6),
        command(511, ATT, 1e6, kind="COMMAND_INT"),
        command(511, ATT, 0.0, to=(0, 0)),  # the default rate
        command(511, ATT, -1.0),  # off
        command(511, HR, 1e6, to=(1, 0)),
        command(511, 30.7, -1.0),  # ArduPilot's (uint32_t)30.7 is 30
    ):
        link = accepted()
        got = link.on_upstream(hostile, "A", 10 * MS)
        assert got == Upstream(True, (SetInterval(FC, int(hostile.param1), 20000),)), hostile
        assert link.stats["station_rate_changes"] == link.stats["rates_reasserted"] == 1
        assert intervals(link.poll(10 * MS)) == []  # sent already: not twice
    for harmless in (
        command(511, ATT, 20000.0),  # as fast as ours
        command(511, ATT, 5000.0),  # faster
        command(511, 33, 1e6),  # GLOBAL_POSITION_INT: not ours
        command(511, ATT, 1e6, to=(2, 1)),  # another vehicle
        command(511, float("nan"), 1e6),
        command(400, 1.0),  # an arm
    ):
        link = accepted()
        assert link.on_upstream(harmless, "A", 10 * MS) == FORWARD, harmless
        assert intervals(link.poll(10 * MS)) == []
        assert link.stats["station_rate_changes"] == 0


def test_what_an_interval_is_to_the_flight_controller() -> None:
    """param2 as ArduPilot takes it: (int32_t), truncated toward zero and saturated;
    then 0 is the default rate, -1 off, under 1000 us 1 ms, else whole ms (ours: 20).
    Each row worked by hand."""
    slows = {
        0.5: True,  # (int32_t)0.5 = 0: the default rate
        0.999: True,
        1e-30: True,
        -0.5: True,  # 0
        -1.0: True,  # off
        -1.5: True,  # -1: off
        float("nan"): True,  # 0
        float("inf"): True,  # 2147483647 us: 60 s
        3e9: True,  # saturated: 60 s
        21000.0: True,  # 21 ms
        36000.0: True,
        -2.0: False,  # under 1000: 1 ms
        float("-inf"): False,  # -2147483648: 1 ms
        999.9: False,  # 999: 1 ms
        1000.0: False,  # 1 ms
        20999.0: False,  # 20 ms, ours
        20000.0: False,
    }
    for param2, expected in slows.items():
        for kind in ("COMMAND_LONG", "COMMAND_INT"):
            link = accepted()
            got = link.slowed_by(command(511, ATT, param2, kind=kind))
            assert got == ((ATT,) if expected else ()), (param2, kind)


def rds(stream: int, rate: int, start_stop: int = 1) -> Mav:
    return Mav(
        "REQUEST_DATA_STREAM",
        (255, 230),
        target_system=1,
        target_component=1,
        req_stream_id=stream,
        req_message_rate=rate,
        start_stop=start_stop,
    )


def test_a_request_data_stream_slows_what_its_stream_holds() -> None:
    """ArduPilot's streams: LOCAL_POSITION_NED in POSITION (6), ATTITUDE in EXTRA1 (10),
    both in ALL (0); the rate a uint16 read as int16, 1000 / rate ms."""
    cases = {
        (0, 4, 1): (POS, ATT),  # 250 ms
        (6, 10, 0): (POS,),  # stopped
        (10, 47, 1): (ATT,),  # 1000 // 47 = 21 ms
        (10, 2000, 1): (ATT,),  # 1000 // 2000 = 0 ms: off
        (10, 65535, 1): (ATT,),  # -1 Hz
        (10, 50, 1): (),  # 20 ms
        (10, 48, 1): (),  # 1000 // 48 = 20 ms
        (10, 4, 2): (),  # start_stop 2: ignored by ArduPilot
        (2, 0, 0): (),  # EXTENDED_STATUS: none of ours
        (1, 0, 0): (),  # RAW_SENSORS: RAW_IMU, SCALED_IMU2/3, not SCALED_IMU
    }
    for (stream, rate, start_stop), expected in cases.items():
        link = accepted()
        assert link.slowed_by(rds(stream, rate, start_stop)) == expected, (stream, rate)
    link = accepted()
    got = link.on_upstream(rds(0, 4), "A", 10 * MS)
    assert got == Upstream(True, (SetInterval(FC, POS, 20000), SetInterval(FC, ATT, 20000)))


def test_before_the_flight_controller_is_known_a_station_changes_nothing() -> None:
    link = LinkSupervisor(IngestConfig())
    assert link.on_upstream(command(511, ATT, 1e6), "A", 0) == FORWARD
    link.on_message(heartbeat(), MS, MS)
    assert intervals(link.poll(MS)) == [POS, ATT, HR]  # the first requests, once each
    assert link.stats["station_rate_changes"] == 0


def test_a_flood_of_interval_commands_is_held_to_four_and_one_a_second() -> None:
    """A station's -1 every 7 ms for 3.5 s. Its bucket: 4, refilled at 1 a second. By
    hand: 0, 7, 14, 21 ms leave 3, 2.007, 1.014, 0.021 tokens; then a token at 1000 ms,
    taken by the command at 1001 ms (1.001), the next at 2002 and 3003. Each one sent is
    followed by our request: at most 5 in any second. Another station's command is not
    held back by the flood."""
    link = accepted()
    sent = []
    for t in range(0, 3500, 7):
        got = link.on_upstream(command(511, ATT, -1.0), "A", t * MS)
        if got.forward:
            assert got.requests == (SetInterval(FC, ATT, 20000),)
            sent.append(t)
        else:
            assert got.requests == ()
        link.on_message(ack(), t * MS, t * MS)
    assert sent == [0, 7, 14, 21, 1001, 2002, 3003]
    assert link.stats["station_rate_changes"] == 500
    assert link.stats["rate_commands_dropped"] == 493
    assert link.stats["rates_reasserted"] == 7
    assert link.on_upstream(command(511, ATT, -1.0), "B", 3500 * MS).forward


def test_a_udpin_outputs_places_are_the_talking_stations() -> None:
    """Four places, five seconds of silence to give one up; times by hand."""
    from services.mav_ingest.core import Stations

    st = Stations(max_stations=4, quiet_s=5.0)
    assert not st.heard("A", 0, heartbeat=False)  # no heartbeat: no place
    assert st.heard("A", 0, True) and all(st.heard(x, 1 * S, True) for x in "BCD")
    assert not st.heard("E", 2 * S, True)  # A silent 2 s: it keeps its place
    assert not st.heard("E", 4999 * MS, True)
    assert not st.heard("E", 5 * S, heartbeat=False)  # a place only for a heartbeat
    assert st.heard("E", 5 * S, True)  # A silent 5 s: E takes its place
    assert st.addresses == ["B", "C", "D", "E"]
    assert not st.heard("A", 5 * S, True)  # A is now a newcomer, and B-E talked within 5 s
    assert st.heard("B", 5 * S, heartbeat=False)  # any valid frame keeps a place


def test_a_stranger_at_50_hz_never_takes_a_talking_stations_place() -> None:
    """The real station sends a heartbeat a second; a stranger floods at 50 Hz from
    one port, then from four: the station keeps its place throughout, the stranger
    gets the three free ones and no more."""
    from services.mav_ingest.core import Stations

    st = Stations()
    station, stranger = ("10.0.0.2", 14550), [("10.0.0.66", 40000 + k) for k in range(4)]
    refused = 0
    for t_ms in range(0, 60_000, 20):
        if t_ms % 1000 == 0:
            assert st.heard(station, t_ms * MS, True)
        ports = stranger[:1] if t_ms < 30_000 else stranger
        refused += sum(not st.heard(p, t_ms * MS, True) for p in ports)
        assert station in st.addresses, t_ms
    assert st.addresses == [station, *stranger[:3]]
    assert refused == (60_000 - 30_000) // 20  # the fourth port, every time


def test_a_station_silent_while_the_socket_overflows_keeps_its_place() -> None:
    """Four places full; the station (A) last heard at 1 s. Strangers' heartbeats flood
    the socket and the kernel drops datagrams (seen at 2, 3 ... 9 s): A's silence counts
    only from the last drop, so a newcomer is refused until 5 s after it (14 s by hand)."""
    from services.mav_ingest.core import Stations

    st = Stations(max_stations=4, quiet_s=5.0)
    assert all(st.heard(x, 1 * S, True) for x in "ABCD")
    for t in range(2, 10):
        st.overflowed(t * S)
        for x in "BCD":
            st.heard(x, t * S, True)
        assert not st.heard("E", t * S, True)
    assert not st.heard("E", 13_999 * MS, True)
    for x in "BCD":
        st.heard(x, 14 * S, True)
    assert st.heard("E", 14 * S, True) and "A" not in st.addresses


def test_a_gimbal_camera_or_companion_saying_generic_is_not_the_flight_controller() -> None:
    """1/154 heard first, its HEARTBEAT saying MAV_AUTOPILOT_GENERIC (0), as a gimbal
    (26), a camera (30) or a companion computer (18): it named the flight controller,
    our requests went to it, and every state carried its roll (1.0). Then 1/1's
    heartbeat: it is the flight controller (component 1, a quadrotor), and every state
    carries its roll (0.1); the other node's frames are counted."""
    for mav_type in (26, 30, 18):
        link = LinkSupervisor(IngestConfig())
        link.on_message(Mav("HEARTBEAT", GIMBAL_IDS, type=mav_type, autopilot=0), 0, 0)
        assert link.target is None and link.poll(0) == []
        link.on_message(Mav("HEARTBEAT", FC, type=QUADROTOR, autopilot=3), MS, MS)
        assert link.target == FC
        assert {r.target for r in link.poll(MS) if isinstance(r, SetInterval)} == {FC}
        states = []
        for t in range(20, 400, 20):
            for make in (position, attitude, highres_imu):
                states.append(link.on_message(make(t), t * MS, t * MS))
                states.append(link.on_message(make(t, GIMBAL_IDS), t * MS, t * MS))
            link.on_message(attitude(t, GIMBAL_IDS, roll=1.0), t * MS, t * MS)
        rolls = {s.attitude_ned_rad[0] for s in states if s is not None}
        assert rolls == {0.1}, (mav_type, rolls)
        assert link.status()["not_flight_controller_by_source"] == {"1/154": 19 * 4}


def test_the_flight_controllers_component_and_system_are_settings() -> None:
    """A quadrotor's heartbeat at component 154 is no flight controller by default
    (MAV_COMP_ID_AUTOPILOT1 = 1); with fc_component = 154 it is, and 1/1 then is not.
    With fc_system = 2, system 1's autopilot is another vehicle's."""
    quad = {"type": QUADROTOR, "autopilot": 3}
    link = LinkSupervisor(IngestConfig())
    link.on_message(Mav("HEARTBEAT", (1, 154), **quad), 0, 0)
    assert link.target is None
    at_154 = LinkSupervisor(IngestConfig(fc_component=154))
    at_154.on_message(heartbeat(), 0, 0)
    at_154.on_message(Mav("HEARTBEAT", (1, 154), **quad), 0, 0)
    assert at_154.target == (1, 154)
    second = LinkSupervisor(IngestConfig(fc_system=2))
    second.on_message(heartbeat(), 0, 0)
    assert second.target is None
    second.on_message(heartbeat((2, 1)), 0, 0)
    assert second.target == (2, 1)


def test_on_a_udp_device_the_flight_controller_is_its_ids_at_its_address() -> None:
    """Named by a heartbeat from A; the same ids from B (a spoofer, a second link):
    their frames are counted (under "1/1@B"), their heartbeats neither keep the link nor
    take it, their ack is not credited. Once A is silent 3 s, B's heartbeat names it."""
    a, b = ("10.0.0.1", 14550), ("10.0.0.66", 40000)
    link = LinkSupervisor(IngestConfig(imu="highres"))
    link.on_message(heartbeat(), 0, 0, a)
    assert link.fc_address == a and link.status()["flight_controller_address"] == "10.0.0.1:14550"
    link.poll(0)
    link.on_message(ack(), MS, MS, b)
    assert link.acked == {} and link.stats["acks_not_ours"] == 1
    link.on_message(position(10), 10 * MS, 10 * MS, a)
    link.on_message(attitude(10, roll=1.0), 10 * MS, 10 * MS, b)
    assert link.on_message(highres_imu(11), 11 * MS, 11 * MS, a) is None  # no attitude yet
    assert link.status()["not_flight_controller_by_source"] == {"1/1@10.0.0.66:40000": 1}
    for t in range(500, 3001, 500):
        link.on_message(heartbeat(), t * MS, t * MS, b)
    assert link.stats["other_heartbeats"] == 6 and link.stats["heartbeats"] == 1
    assert link.poll(3001 * MS) == [] and link.fc_address is None
    link.on_message(heartbeat(), 3500 * MS, 3500 * MS, b)
    assert link.target == FC and link.fc_address == b
