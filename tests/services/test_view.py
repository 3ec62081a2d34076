"""liveris view over a real in-process bus, read by a Foxglove WebSocket client
(tests/support/foxglove_ws.py): what it advertises, and what it sends for scripted
uav/state, ris/pose_pred and ris/applied."""

from __future__ import annotations

import contextlib
import json
import logging
import math
import re
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from liveris.kernel.logs import log
from liveris.kernel.procs import ProcessGroup
from liveris.kernel.service import Service, status_replies
from schemas import keys
from schemas.messages import LogRecord, McsPose, RisApplied, RisPose, UavState, bits_to_hex
from services.recorder.replay import ReplayService, ReplaySettings
from services.view import core, gate
from services.view.core import TOPIC_LINK, TOPIC_RIS, TOPIC_TRANSFORMS, LineThrottle
from services.view.service import ViewService, sdk_log
from tests.support import Bus, free_port, running, until
from tests.support.foxglove_ws import FoxgloveClient, MessageData
from tests.support.recordings import LAST_BITS, N_STATES, drawn_flight

DEADLINE_S = 10.0
ATTITUDE_NWU_RAD = (0.1, -0.2, 0.7)


def state(t_ns: int) -> UavState:
    return UavState(
        seq=1,
        t_rx_ns=t_ns,
        position_ned_m=(0.5, 0.25, -1.5),
        velocity_ned_m_s=(0.0, 0.0, 0.0),
        attitude_ned_rad=(0.0, 0.0, 0.0),
        accel_body_m_s2=(0.0, 0.0, -9.8),
        gyro_body_rad_s=(0.0, 0.0, 0.0),
    )


def pose(t_ns: int) -> RisPose:
    return RisPose(
        seq=1,
        t_target_ns=t_ns,
        position_nwu_m=(1.2, -0.3, 2.1),
        attitude_nwu_rad=ATTITUDE_NWU_RAD,
        position_ned_m=(1.2, 0.3, -2.1),
        attitude_ned_rad=(0.1, 0.2, -0.7),
        method="forward",
    )


MS = 1_000_000


def predicted(t_ns: int, position: tuple[float, float, float]) -> RisPose:
    return RisPose(
        seq=1,
        t_target_ns=t_ns,
        position_nwu_m=position,
        attitude_nwu_rad=(0.0, 0.0, 0.0),
        position_ned_m=(position[0], -position[1], -position[2]),
        attitude_ned_rad=(0.0, 0.0, 0.0),
        method="forward",
    )


def captured(t_ns: int, position: tuple[float, float, float]) -> McsPose:
    return McsPose(t_ns=t_ns, position_nwu_m=position, attitude_nwu_rad=(0.0, 0.0, 0.0))


def applied(bits: str, t_ns: int) -> RisApplied:
    return RisApplied(
        seq=1, hex=bits_to_hex(bits), t_sent_ns=t_ns, t_applied_ns=t_ns, rtt_ns=0, source="config"
    )


def by_hand_quat(roll: float, pitch: float, yaw: float) -> dict[str, float]:
    """Rz(yaw) Ry(pitch) Rx(roll) (eq. 10) multiplied out by hand for half angles."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    # (cy + sy k)(cp + sp j)(cr + sr i), with ij = k, jk = i, ki = j
    return {
        "w": cy * cp * cr + sy * sp * sr,
        "x": cy * cp * sr - sy * sp * cr,
        "y": cy * sp * cr + sy * cp * sr,
        "z": sy * cp * cr - cy * sp * sr,
    }


def test_view_serves_the_bus_to_a_foxglove_client(bus: Bus) -> None:
    port = free_port()
    view = ViewService(core.ViewConfig(port=port), bus.options)
    with running(view), FoxgloveClient("127.0.0.1", port) as client:
        assert client.subprotocol == "foxglove.sdk.v1"  # what foxglove-sdk 0.30 speaks
        deadline = time.monotonic() + DEADLINE_S
        wanted = {*keys.MESSAGE_OF_KEY, TOPIC_TRANSFORMS, TOPIC_RIS, TOPIC_LINK}
        while not wanted <= {c["topic"] for c in client.channels.values()}:
            client.receive(deadline)
        for key, cls in keys.MESSAGE_OF_KEY.items():
            ch = client.channel_of(key)
            assert (ch["encoding"], ch["schemaName"], ch["schemaEncoding"]) == (
                "json",
                cls.SCHEMA_NAME,
                "jsonschema",
            )
            assert json.loads(ch["schema"]) == cls.json_schema()
        assert client.channel_of(TOPIC_TRANSFORMS)["schemaName"] == "foxglove.FrameTransforms"
        assert client.channel_of(TOPIC_RIS)["schemaName"] == "foxglove.SceneUpdate"
        assert client.channel_of(TOPIC_LINK)["schemaName"] == "foxglove.SceneUpdate"

        subs = client.subscribe([TOPIC_TRANSFORMS, TOPIC_RIS, keys.RIS_APPLIED])
        first = "10" * 60
        last = "1" * 7 + "0" * 100 + "1" * 13
        got: dict[str, list[tuple[int, Any]]] = {t: [] for t in subs.values()}
        frames: dict[str, dict[str, Any]] = {}

        def take(until_done: Any) -> None:
            # A subscription takes effect when the server has read it: until then what
            # is published is not sent, so the script publishes again until it shows.
            while not until_done():
                t_ns = time.time_ns()
                bus.put(keys.UAV_STATE, state(t_ns).encode())
                bus.put(keys.RIS_POSE_PRED, pose(t_ns + 13_000_000).encode())
                bus.put(keys.RIS_APPLIED, applied(first, t_ns).encode())
                bus.put(keys.RIS_APPLIED, applied(last, t_ns + 1).encode())
                round_end = time.monotonic() + 0.2
                while time.monotonic() < min(round_end, deadline):
                    try:
                        m = client.receive(min(round_end, deadline))
                    except TimeoutError:
                        break
                    if isinstance(m, MessageData):
                        topic = subs[m.subscription_id]
                        got[topic].append((m.log_time_ns, json.loads(m.payload)))
                        if topic == TOPIC_TRANSFORMS:
                            for tf in got[topic][-1][1]["transforms"]:
                                frames[tf["child_frame_id"]] = tf
                assert time.monotonic() < deadline, f"not all came: {list(frames)}"

        take(lambda: {"uav_ekf", "ris_pred"} <= frames.keys() and len(got[keys.RIS_APPLIED]) >= 2)

        # the pattern on the board is the last ris/applied: each scene follows its own
        scenes = got[TOPIC_RIS]
        assert scenes
        (entity,) = scenes[-1][1]["entities"]
        one = core.colour(core.COLOUR_BIT_1)
        assert "".join("1" if c["color"] == one else "0" for c in entity["cubes"]) == last
        assert entity["frame_id"] == "ris_pred"
        # the JSON channel carries the bus's payload as it came, stamp and all
        assert got[keys.RIS_APPLIED][-1][1]["hex"] == bits_to_hex(last)

        tf = frames["ris_pred"]
        assert tf["parent_frame_id"] == "world"
        assert tf["translation"] == {"x": 1.2, "y": -0.3, "z": 2.1}
        q = by_hand_quat(*ATTITUDE_NWU_RAD)
        assert all(math.isclose(tf["rotation"][k], q[k], abs_tol=1e-12) for k in "xyzw")
        t_ns = tf["timestamp"]["sec"] * 10**9 + tf["timestamp"]["nsec"]
        assert [m for m in got[TOPIC_TRANSFORMS] if m[0] == t_ns]  # logged at the pose's time
        # uav/state: NED (0.5, 0.25, -1.5) is NWU (0.5, -0.25, 1.5)
        assert frames["uav_ekf"]["translation"] == {"x": 0.5, "y": -0.25, "z": 1.5}


def receive_until(
    client: FoxgloveClient, subs: dict[int, str], done: Any, deadline: float, again: Any
) -> dict[str, list[Any]]:
    """Messages by topic until done(got); again() publishes (a subscription takes effect
    when the server has read it, so the script publishes until what it wants shows)."""
    got: dict[str, list[Any]] = {t: [] for t in subs.values()}
    while not done(got):
        assert time.monotonic() < deadline, {t: len(v) for t, v in got.items()}
        again()
        round_end = min(time.monotonic() + 0.2, deadline)
        while time.monotonic() < round_end:
            try:
                m = client.receive(round_end)
            except TimeoutError:
                break
            if isinstance(m, MessageData) and m.subscription_id in subs:
                got[subs[m.subscription_id]].append(json.loads(m.payload))
    return got


def test_view_shows_the_services_logs_status_and_prediction_error(bus: Bus) -> None:
    port = free_port()
    view = ViewService(core.ViewConfig(port=port, status_period_s=0.2), bus.options)
    # another service, in its own session: its warnings go to the bus as it logs them
    other = Service("predictor", bus.options)
    status_topic = f"{core.STATUS_TOPIC_PREFIX}/predictor"
    with running(view), other, FoxgloveClient("127.0.0.1", port) as client:
        deadline = time.monotonic() + DEADLINE_S
        wanted = {core.TOPIC_LOG, core.TOPIC_PRED_ERROR, status_topic, keys.log_key("predictor")}
        while not wanted <= {c["topic"] for c in client.channels.values()}:
            other_log_line = "predictor: board said [NOK] {1}"
            log.warning(other_log_line)  # advertises liveris/log/predictor on the first
            client.receive(deadline)
        assert client.channel_of(core.TOPIC_LOG)["schemaName"] == "foxglove.Log"
        subs = client.subscribe(
            [core.TOPIC_LOG, core.TOPIC_PRED_ERROR, status_topic, keys.log_key("predictor")]
        )
        t0 = time.time_ns()

        def again() -> None:
            log.warning(other_log_line)
            # the truth moves 2 cm north in 10 ms: at the prediction's target time, 5 ms,
            # it is at (0.01, 0, 2), and the prediction (0.01, 0.03, 2) is 3 cm west of it
            bus.put(keys.MCS_POSE, captured(t0, (0.0, 0.0, 2.0)).encode())
            bus.put(keys.RIS_POSE_PRED, predicted(t0 + 5 * MS, (0.01, 0.03, 2.0)).encode())
            bus.put(keys.MCS_POSE, captured(t0 + 10 * MS, (0.02, 0.0, 2.0)).encode())

        got = receive_until(client, subs, lambda g: all(g.values()), deadline, again)
        line = got[core.TOPIC_LOG][0]
        assert (line["name"], line["level"], line["message"]) == (
            "predictor",
            3,  # foxglove.LogLevel WARNING
            "board said [NOK] {1}",
        )
        assert got[keys.log_key("predictor")][0]["text"] == "board said [NOK] {1}"
        assert got[core.TOPIC_PRED_ERROR][0]["position_error_cm"] == pytest.approx(3.0)
        st = got[status_topic][-1]
        assert st["service"] == "predictor" and "messages_in" in st and "settings" not in st


def test_a_replayed_recording_shows_in_the_view(bus: Bus, tmp_path: Path) -> None:
    """liveris replay into liveris view: the recording's last pattern on the tiles, its
    errors on the plot, its warning in the log, as eval --foxglove draws them."""
    src = drawn_flight(tmp_path / "flight.mcap")
    port = free_port()
    view = ViewService(core.ViewConfig(port=port, status_period_s=0.2), bus.options)
    with running(view), FoxgloveClient("127.0.0.1", port) as client:
        deadline = time.monotonic() + DEADLINE_S
        own_status = f"{core.STATUS_TOPIC_PREFIX}/view"
        while own_status not in {c["topic"] for c in client.channels.values()}:
            client.receive(deadline)
        subs = client.subscribe([own_status, core.TOPIC_RIS, core.TOPIC_PRED_ERROR, core.TOPIC_LOG])
        # the view's own status comes every 0.2 s: once one arrives, the subscriptions
        # sent with it are in place, and nothing the replay puts is missed
        receive_until(client, subs, lambda g: g[own_status], deadline, lambda: None)
        replay = ReplayService(ReplaySettings(str(src), speed="max"), bus.options)
        with running(replay):
            one = core.colour(core.COLOUR_BIT_1)

            def done(g: dict[str, list[Any]]) -> bool:
                if not (g[core.TOPIC_LOG] and len(g[core.TOPIC_PRED_ERROR]) == N_STATES):
                    return False
                scenes = g[core.TOPIC_RIS]
                if not scenes:
                    return False
                (entity,) = scenes[-1]["entities"]
                return "".join("1" if c["color"] == one else "0" for c in entity["cubes"]) == (
                    LAST_BITS
                )

            got = receive_until(client, subs, done, deadline, lambda: None)
    assert all(e["position_error_cm"] == pytest.approx(5.0) for e in got[core.TOPIC_PRED_ERROR])
    assert got[core.TOPIC_LOG][0]["message"] == "late [#OK]"


def test_every_other_json_topic_is_offered_as_it_came(bus: Bus) -> None:
    port = free_port()
    view = ViewService(core.ViewConfig(port=port, status_period_s=0), bus.options)
    phase = b'{"t_ns": 5, "phase": "hover"}'
    with running(view), FoxgloveClient("127.0.0.1", port) as client:
        deadline = time.monotonic() + DEADLINE_S
        while "sim/phase" not in {c["topic"] for c in client.channels.values()}:
            bus.put("ris/mode", b"alternate")  # text: nothing Foxglove can parse
            bus.put("sim/phase", phase)
            try:
                client.receive(min(deadline, time.monotonic() + 0.2))
            except TimeoutError:
                assert time.monotonic() < deadline, "sim/phase never offered"
        ch = client.channel_of("sim/phase")
        assert (ch["encoding"], ch["schema"]) == ("json", "")
        subs = client.subscribe(["sim/phase"])
        deadline = time.monotonic() + DEADLINE_S  # its own: the advertisement took some
        got = receive_until(
            client, subs, lambda g: g["sim/phase"], deadline, lambda: bus.put("sim/phase", phase)
        )
        assert got["sim/phase"][0] == json.loads(phase)
        # a key carries what it likes: what is no JSON object is not sent on its channel
        for bad in (b"\xff\xfe", b"NaN", b'{"a": NaN}', b"[" * 100_000, b"[1, 2]"):
            bus.put("sim/phase", bad)
        got = receive_until(
            client,
            subs,
            lambda g: g["sim/phase"],
            time.monotonic() + DEADLINE_S,
            lambda: bus.put("sim/phase", b'{"last": 1}'),
        )
        assert got["sim/phase"][0] == {"last": 1}  # the bad ones before it never came
        topics = {c["topic"] for c in client.channels.values()}
        assert "ris/mode" not in topics
        assert not any(t.startswith((keys.ALIVE_PREFIX, keys.STATUS_PREFIX)) for t in topics)


def test_the_view_process_runs_nicer_than_the_flight_s_services(tmp_path: Path) -> None:
    """Every thread of it (zenoh's, the SDK's): they start after the niceness is set."""
    import os
    import subprocess
    import sys

    exe = str(Path(sys.executable).with_name("liveris"))
    argv = [
        exe,
        "view",
        "--port",
        "0",
        "--namespace",
        f"nice{os.getpid()}",
        "--no-multicast-scouting",
    ]
    base = os.getpriority(os.PRIO_PROCESS, 0)
    for extra, expected in (([], min(base + 10, 19)), (["--nice", "0"], base)):
        proc = subprocess.Popen([*argv, *extra], stderr=subprocess.PIPE, text=True)
        try:
            assert proc.stderr is not None
            for line in proc.stderr:  # the server is up: every thread has started
                if "Foxglove WebSocket on" in line:
                    break
            tasks = Path(f"/proc/{proc.pid}/task")
            nices = {
                int((t / "stat").read_text().rsplit(")", 1)[1].split()[16]) for t in tasks.iterdir()
            }
            assert nices == {expected}, (extra, nices)
        finally:
            proc.terminate()
            proc.wait(timeout=15)


def test_bogus_status_answers_are_counted_and_the_plots_go_on(bus: Bus) -> None:
    """A queryable under liveris/status that answers a list, nesting past the parser's
    limit, a number too big and a hundred names that are not their keys': the view's
    own status is still plotted, and no channel is made for the names."""
    port = free_port()
    view = ViewService(core.ViewConfig(port=port, status_period_s=0.2), bus.options)

    def answer(query: zenoh.Query) -> None:
        # each on a key of its own (zenoh keeps one reply per key)
        evil = bus.key(f"{keys.STATUS_PREFIX}/evil")
        query.reply(f"{evil}/list", b"[1, 2]")
        query.reply(f"{evil}/deep", b"[" * 100_000)
        query.reply(evil, b'{"service": "evil", "n": 1' + b"0" * 400 + b"}")
        for k in range(100):
            query.reply(f"{evil}/k{k}", json.dumps({"service": f"name{k}"}).encode())

    evil = bus.session.declare_queryable(bus.key(f"{keys.STATUS_PREFIX}/evil/**"), answer)
    try:
        with running(view), FoxgloveClient("127.0.0.1", port) as client:
            deadline = time.monotonic() + DEADLINE_S
            own = f"{core.STATUS_TOPIC_PREFIX}/view"
            while own not in {c["topic"] for c in client.channels.values()}:
                client.receive(deadline)
            subs = client.subscribe([own])
            got = receive_until(client, subs, lambda g: len(g[own]) >= 3, deadline, lambda: None)
            assert got[own][-1]["service"] == "view"
            topics = {c["topic"] for c in client.channels.values()}
            assert not any(t.startswith(f"{core.STATUS_TOPIC_PREFIX}/name") for t in topics)
            # each poll: the list, the nesting and the hundred names refused and counted
            assert until(lambda: view.status()["malformed"] >= 102, DEADLINE_S), view.status()
    finally:
        evil.undeclare()


def test_a_log_line_under_another_service_s_name_is_refused(bus: Bus) -> None:
    port = free_port()
    view = ViewService(core.ViewConfig(port=port, status_period_s=0), bus.options)
    forged = LogRecord(t_ns=1, service="ris-driver", level="critical", text="board on fire")
    honest = LogRecord(t_ns=2, service="predictor", level="warning", text="late")
    with running(view), FoxgloveClient("127.0.0.1", port) as client:
        deadline = time.monotonic() + DEADLINE_S
        while core.TOPIC_LOG not in {c["topic"] for c in client.channels.values()}:
            client.receive(deadline)
        subs = client.subscribe([core.TOPIC_LOG])

        def again() -> None:
            bus.put(keys.log_key("predictor"), forged.encode())  # not the predictor's
            bus.put(keys.log_key("predictor"), honest.encode())

        def honest_seen(g: dict[str, list[Any]]) -> bool:
            return any(e["name"] == "predictor" for e in g[core.TOPIC_LOG])

        got = receive_until(client, subs, honest_seen, deadline, again)
        # the view's own warning about the forgery is there too, as the view's
        names = {(e["name"], e["message"]) for e in got[core.TOPIC_LOG]}
        assert ("predictor", "late") in names
        assert not any(name == "ris-driver" for name, _ in names), names
        assert view.status()["malformed"] >= 1


# --- the clients' memory and the log (docs/foxglove.md, "Memory") ----------------------
MIB = 1 << 20


def rss_bytes(pid: int) -> int:
    """A process's resident memory (Linux /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmRSS")


class PeakRss:
    """The most resident memory of a process seen while it runs, sampled every
    millisecond or so."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.peak = rss_bytes(pid)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(0.001):
            self.peak = max(self.peak, rss_bytes(self.pid))

    def __enter__(self) -> PeakRss:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def advertised(client: FoxgloveClient, topic: str, deadline: float, again: Any) -> None:
    """Until the client has been told of the topic's channel (again() makes it)."""
    while topic not in {c["topic"] for c in client.channels.values()}:
        again()
        try:
            client.receive(min(deadline, time.monotonic() + 0.2))
        except TimeoutError:
            assert time.monotonic() < deadline, f"{topic} never advertised"


PROBE = "test/probe"


def subscribed(clients: list[FoxgloveClient], bus: Bus, topic: str, deadline: float) -> None:
    """Subscribe each client to the topic and to PROBE, and read until a probe comes: the
    server has then read its subscriptions (what it sends before is not sent). After
    that they read no more. PROBE must have been advertised to each (or to another whose
    channels it has: the ids are the server's)."""
    subs = [c.subscribe([topic, PROBE]) for c in clients]
    bus.put(PROBE, b"{}")
    for client, sub in zip(clients, subs, strict=True):
        while True:
            try:
                m = client.receive(min(deadline, time.monotonic() + 0.05))
            except TimeoutError:
                assert time.monotonic() < deadline, "no probe came"
                bus.put(PROBE, b"{}")  # the last came before the server read the subscription
                continue
            if isinstance(m, MessageData) and sub.get(m.subscription_id) == PROBE:
                break


def handed(view: ViewProcess, bus: Bus) -> None:
    """Until the view has handed on all that was put before: a liveris message after
    them, counted (one subscription, taken in order)."""
    marker = view.status()["messages_in"] + 1
    bus.put(keys.UAV_STATE, state(time.time_ns()).encode())
    assert until(lambda: view.status()["messages_in"] >= marker, DEADLINE_S)


class ViewProcess:
    """``liveris view`` as users run it, on the test's bus. Its memory is its own: run in
    this process, the view's RSS was this process's, with the bus, the clients and the
    heap of every test before it (after the other service tests, 85 MiB stayed where
    the view alone keeps 35-45)."""

    def __init__(self, bus: Bus, tmp_path: Path, *flags: str) -> None:
        self.bus = bus
        self.port = free_port()
        self.group = ProcessGroup(tmp_path / "view-logs")
        bus_flags = ["--connect", bus.endpoint, "--mode", "client", "--namespace", bus.namespace]
        port = ["--port", str(self.port), "--status-period-s", "0"]
        self.proc = self.group.start("view", "view", *port, *bus_flags, *flags)
        why = self.group.wait_up(bus.session, bus.options, ["view"])
        if why is not None:
            self.group.stop()
            raise AssertionError(f"{why}: {self.group.log_tails(20)}")
        self.pid = self.proc.popen.pid

    def status(self) -> dict[str, Any]:
        answers = status_replies(self.bus.session, self.bus.options, DEADLINE_S, "view").one
        assert "view" in answers, "the view did not answer its status"
        return answers["view"]

    def __enter__(self) -> ViewProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        codes = self.group.stop()
        assert codes == {"view": 0}, self.group.log_tails(20)


def blocking_publisher(bus: Bus, key: str) -> zenoh.Publisher:
    """Every sample reaches the view, however slowly it takes them."""
    return bus.session.declare_publisher(
        bus.key(key), congestion_control=zenoh.CongestionControl.BLOCK
    )


def status_of(view: ViewService) -> dict[str, Any]:
    return view.status()


def test_a_client_that_never_reads_is_dropped_and_the_view_s_memory_stays_bounded(
    bus: Bus, tmp_path: Path
) -> None:
    """A client subscribed to 1 MB messages that reads none: 200 MB are sent to it. The
    view holds at most its backlog limit (4 MiB) for it, then closes it; before, the
    SDK queued up to 1024 messages for it, 1 GB."""
    n, limit_mib = 200, 4
    big = json.dumps({"blob": "x" * (MIB - 12)}).encode()
    with ViewProcess(bus, tmp_path, "--max-client-backlog-mib", str(limit_mib)) as view:
        pub = blocking_publisher(bus, "test/big")
        client = FoxgloveClient("127.0.0.1", view.port, rcvbuf_bytes=4096)
        with client:
            deadline = time.monotonic() + DEADLINE_S
            advertised(client, "test/big", deadline, lambda: pub.put(big))
            advertised(client, PROBE, deadline, lambda: bus.put(PROBE, b"{}"))
            subscribed([client], bus, "test/big", deadline)
            before = rss_bytes(view.pid)
            with PeakRss(view.pid) as rss:
                for _ in range(n):
                    # each after the last is handed on: else the bus, in this process
                    # too, holds what the view has not taken yet
                    pub.put(big)
                    handed(view, bus)
                until(lambda: view.status().get("clients_dropped") == 1, DEADLINE_S)
            st = view.status()
        pub.undeclare()
    # Beside the limit: the copies of a message on its way (the bus's, the view's, the
    # SDK's, the gate's read) and what the allocator keeps of them, 28 MiB in the view's
    # own process; 60 MiB is under a third of what was sent.
    assert rss.peak - before < limit_mib * MIB + 60 * MIB, f"{(rss.peak - before) / MIB:.0f} MiB"
    assert st["clients_dropped"] == 1
    assert st["client_backlog_peak_bytes"] <= limit_mib * MIB
    assert st["clients"] == 0


def test_clients_past_max_clients_are_refused_and_a_place_freed_is_taken(
    bus: Bus, caplog: pytest.LogCaptureFixture
) -> None:
    port = free_port()
    view = ViewService(core.ViewConfig(port=port, status_period_s=0, max_clients=2), bus.options)
    with running(view), FoxgloveClient("127.0.0.1", port), FoxgloveClient("127.0.0.1", port):
        with pytest.raises(ConnectionError, match="503 Service Unavailable"):
            FoxgloveClient("127.0.0.1", port)
        refusals = [r.getMessage() for r in caplog.records if "refused" in r.getMessage()]
        assert len(refusals) == 1
        assert refusals[0].startswith("view: Foxglove client 127.0.0.1:")
        assert refusals[0].endswith("refused: 2 clients already (--max-clients) (HTTP 503)")
        st = view.status()
        assert (st["clients"], st["clients_refused"]) == (2, 1)
    port = free_port()
    view = ViewService(core.ViewConfig(port=port, status_period_s=0, max_clients=1), bus.options)
    with running(view):
        FoxgloveClient("127.0.0.1", port).close()  # gone: its place is free again
        assert until(lambda: view.status()["clients"] == 0)
        with FoxgloveClient("127.0.0.1", port) as client:
            assert client.subprotocol == "foxglove.sdk.v1"
        assert view.status()["clients_refused"] == 0


def answer_to(sock: socket.socket) -> bytes:
    """The status line the view answers a raw connection with (b"" if it only closed)."""
    sock.settimeout(DEADLINE_S)
    head = b""
    while b"\r\n" not in head and (chunk := sock.recv(256)):
        head += chunk
    return head.split(b"\r\n", 1)[0]


def test_connections_that_do_not_ask_hold_no_client_s_place(bus: Bus) -> None:
    """Before, a connection held one of the max_clients places from when it came until
    the SDK answered it, or for 10 s: 8 that sent part of a request, each re-opened when
    dropped, refused a real client 29 times in 29. Now they wait in places of their own;
    a newcomer from their address takes the place of the oldest, answered 408."""
    port = free_port()
    view = ViewService(core.ViewConfig(port=port, status_period_s=0, max_clients=1), bus.options)
    n = 64  # the pending places of one address (gate.MAX_PENDING_PER_ADDRESS)
    with running(view), contextlib.ExitStack() as stack:
        slow = [
            stack.enter_context(socket.create_connection(("127.0.0.1", port))) for _ in range(n)
        ]
        for s in slow:
            s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n")
        # after them in the listener's queue: the gate takes them in that order
        with FoxgloveClient("127.0.0.1", port) as client:
            assert client.subprotocol == "foxglove.sdk.v1"
        assert answer_to(slow[0]) == b"HTTP/1.1 408 Request Timeout"
        st = view.status()
        assert (st["clients_pending"], st["clients_refused"]) == (n - 1, 1)


def test_a_request_late_too_large_or_not_http_is_answered_and_closed(
    bus: Bus, monkeypatch: pytest.MonkeyPatch
) -> None:
    """What is not a whole WebSocket request within 3 s (0.3 s here) and 16 KiB never
    reaches the SDK: answered 408, 431, 400 (a browser's https:// to a ws:// port)."""
    monkeypatch.setattr(gate, "REQUEST_TIMEOUT_S", 0.3, raising=False)
    port = free_port()
    view = ViewService(core.ViewConfig(port=port, status_period_s=0), bus.options)
    with (
        running(view),
        socket.create_connection(("127.0.0.1", port)) as silent,
        socket.create_connection(("127.0.0.1", port)) as large,
        socket.create_connection(("127.0.0.1", port)) as tls,
    ):
        large.sendall(b"GET / HTTP/1.1\r\nX-A: " + b"a" * (16 << 10) + b"\r\n\r\n")
        tls.sendall(b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03")  # a TLS ClientHello
        assert answer_to(large) == b"HTTP/1.1 431 Request Header Fields Too Large"
        assert answer_to(tls) == b"HTTP/1.1 400 Bad Request"
        assert answer_to(silent) == b"HTTP/1.1 408 Request Timeout"
        st = view.status()
        assert (st["clients"], st["clients_pending"], st["clients_refused"]) == (0, 0, 3)
        with FoxgloveClient("127.0.0.1", port) as client:
            assert client.subprotocol == "foxglove.sdk.v1"


def other_address() -> str | None:
    """An IPv4 address of this host other than loopback (its route out's), or None."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("192.0.2.1", 9))  # no datagram is sent: a route is only chosen
        except OSError:
            return None
        ip = s.getsockname()[0]
    return None if ip.startswith("127.") or ip == "0.0.0.0" else ip


def test_one_host_holds_at_most_its_share_and_another_is_let_in_and_logged(bus: Bus) -> None:
    """Before, one host could take every place (8 upgrades never used gave 503 to all
    for as long as they stayed), and the clients' lines were thinned by kind alone: a
    host that came and went 5 times hid whoever connected next."""
    other = other_address()
    port = free_port()
    cfg = core.ViewConfig(
        host="127.0.0.1" if other is None else "0.0.0.0",
        port=port,
        status_period_s=0,
        max_clients=4,
        max_clients_per_address=2,
    )
    view = ViewService(cfg, bus.options)
    with logged() as records, running(view), contextlib.ExitStack() as stack:
        for _ in range(4):  # comes and goes: more lines than a burst with the two below
            FoxgloveClient("127.0.0.1", port).close()
            assert until(lambda: view.status()["clients"] == 0)
        for _ in range(2):
            stack.enter_context(FoxgloveClient("127.0.0.1", port))
        for source in ("127.0.0.1", "127.0.0.2") * 3:  # all of loopback is one address
            with pytest.raises(ConnectionError, match="503 Service Unavailable"):
                FoxgloveClient("127.0.0.1", port, source=source)
        st = view.status()
        assert (st["clients"], st["clients_refused"]) == (2, 6)
        lines = [r.getMessage() for r in records if "Foxglove client " in r.getMessage()]
        refused = [line for line in lines if " refused: " in line]
        assert len(refused) == core.LOG_BURST  # thinned: the 6th is counted
        assert refused[0].endswith(
            "refused: 2 clients from loopback already (--max-clients-per-address) (HTTP 503)"
        )
        if other is None:
            pytest.skip("no address of this host but loopback: another host cannot be played")
        with FoxgloveClient(other, port) as client:
            assert client.subprotocol == "foxglove.sdk.v1"
            assert view.status()["clients"] == 3
    mine = [r.getMessage() for r in records if f"Foxglove client {other}:" in r.getMessage()]
    assert " connected (at the server as 127.0.0.1:" in mine[0], mine
    assert mine[0].endswith(f"3 of at most 4, 1 of at most 2 from {other})")


def test_400_clients_that_leave_give_their_memory_back(bus: Bus, tmp_path: Path) -> None:
    """400 clients that stop reading, each sent 1 MB more: what the view held for them
    goes back to the system when they go; before, the process kept much of it."""
    n_clients, n_blobs, blob_bytes = 400, 64, 16_000
    held = n_clients * n_blobs * blob_bytes
    blob = json.dumps({"blob": "x" * (blob_bytes - 12)}).encode()
    places = ("--max-clients", str(n_clients), "--max-clients-per-address", str(n_clients))
    with ViewProcess(bus, tmp_path, *places) as view:
        pub = blocking_publisher(bus, "test/blob")
        clients: list[FoxgloveClient] = []
        try:
            deadline = time.monotonic() + DEADLINE_S
            first = FoxgloveClient("127.0.0.1", view.port)
            clients.append(first)
            advertised(first, "test/blob", deadline, lambda: pub.put(blob))
            advertised(first, PROBE, deadline, lambda: bus.put(PROBE, b"{}"))
            baseline = rss_bytes(view.pid)
            for _ in range(n_clients - 1):
                c = FoxgloveClient("127.0.0.1", view.port, rcvbuf_bytes=4096)
                c.channels.update(first.channels)  # the ids are the server's, one for all
                clients.append(c)
            subscribed(clients, bus, "test/blob", deadline)
            for _ in range(n_blobs):
                pub.put(blob)
            # the system holds 0.5 MB of each (its socket buffers), the view the rest
            assert until(lambda: rss_bytes(view.pid) - baseline > held // 4, DEADLINE_S), (
                f"{(rss_bytes(view.pid) - baseline) / MIB:.0f} MiB held"
            )
        finally:
            for c in clients:
                c.close()
            clients.clear()
            del first
        # Of the 390 MiB sent, 150 to 260 MiB stayed before (freed by the SDK, kept by
        # the allocator); now 23 to 26 once given back (each second for 10 s after the
        # clients went: the SDK frees their state when it gets to it)
        assert until(lambda: rss_bytes(view.pid) - baseline < held // 8, DEADLINE_S), (
            f"{(rss_bytes(view.pid) - baseline) / MIB:.0f} MiB kept after the clients left"
        )
        assert until(lambda: view.status()["clients"] == 0)
        assert view.status()["client_backlog_bytes"] == 0
        pub.undeclare()


@contextlib.contextmanager
def logged() -> Iterator[list[logging.LogRecord]]:
    """The records the root logger's handlers are given: what the log shows (pytest's
    caplog also listens on loggers that do not propagate, so it sees more)."""
    records: list[logging.LogRecord] = []

    class Collect(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record)

    root, handler = logging.getLogger(), Collect(logging.INFO)
    level = root.level
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    try:
        yield records
    finally:
        root.removeHandler(handler)
        root.setLevel(level)


TOLD = re.compile(r"foxglove-sdk: (\d+) more ERROR lines of foxglove\.websocket\.connected_client ")


def test_a_client_s_bad_frames_are_logged_a_few_then_counted(
    bus: Bus, monkeypatch: pytest.MonkeyPatch
) -> None:
    """foxglove-sdk logs an ERROR line for each frame it cannot parse (connected_client's
    "Invalid message from ..."): 500 frames were 500 lines. Now the first few, then
    how many more, once a period (0.2 s here, to be quick). Fewer than the SDK's 1024:
    it answers each with a status, and closes a client with 1024 unsent."""
    n, burst = 500, core.LOG_BURST
    monkeypatch.setattr(sdk_log(), "throttle", LineThrottle(burst, period_ns=200_000_000))

    port = free_port()
    view = ViewService(core.ViewConfig(port=port, status_period_s=0), bus.options)
    with logged() as records, running(view), FoxgloveClient("127.0.0.1", port) as client:

        def told() -> int:
            return sum(int(m[1]) for r in list(records) if (m := TOLD.search(r.getMessage())))

        for i in range(n):
            client.send_json({"op": "no such op", "i": i})
        until(lambda: told() >= n - burst, DEADLINE_S)
    lines = [
        r.getMessage()
        for r in records
        if r.name == "foxglove.websocket.connected_client" and r.levelno == logging.ERROR
    ]
    assert len(lines) == burst, len(lines)
    assert all(line.startswith("Invalid message from 127.0.0.1:") for line in lines)
    assert told() == n - burst


def test_a_message_over_max_message_kib_is_counted_not_sent(bus: Bus) -> None:
    def sized(n_bytes: int) -> bytes:
        return b'{"x": "' + b"a" * (n_bytes - 9) + b'"}'  # 9 bytes of JSON around the a's

    port = free_port()
    cfg = core.ViewConfig(port=port, status_period_s=0, max_message_kib=1)
    view = ViewService(cfg, bus.options)
    with running(view), FoxgloveClient("127.0.0.1", port) as client:
        # one byte over, then one at the limit after it on the same session: in order
        bus.put("test/large", sized(1025))
        deadline = time.monotonic() + DEADLINE_S
        advertised(client, "test/fits", deadline, lambda: bus.put("test/fits", sized(1024)))
        assert "test/large" not in {c["topic"] for c in client.channels.values()}
        st = view.status()
        assert (st["too_large"], st["refused"]) == (1, 1)
        assert (
            st["last_error"] == "test/large: 1025 bytes, more than --max-message-kib 1: not shown"
        )
