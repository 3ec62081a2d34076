"""Faults survived: line noise, a lost flight-controller link, a silent or
babbling board, a router restart, a killed recorder, poisoned messages."""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import re
import signal
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest
import zenoh

from liveris.kernel.mcap_io import read_messages, recover
from liveris.kernel.options import BusOptions
from liveris.kernel.procs import Proc, ProcessGroup
from liveris.kernel.ris import RisSettings
from liveris.kernel.scenarios import get_scenario
from liveris.kernel.service import status_replies
from liveris.lab.fakes.flight_controller import FakeFlightController
from liveris.lab.fakes.noise import noisy_stream
from liveris.lab.fakes.ris_board import FakeRisBoard
from liveris.lab.fakes.transport import PtyTransport
from liveris.lab.sim.services import SimVnaService
from liveris.lab.sim.vna import VnaConfig
from schemas import RisPose, UavState
from services.mav_ingest.core import IngestConfig
from services.mav_ingest.service import MavIngestService
from services.optimizer.service import OptimizerService, OptimizerSettings
from services.predictor.core import PredictorConfig
from services.predictor.service import PredictorService
from services.ris_driver.core import DriverConfig
from services.ris_driver.service import RisDriverService
from tests.support import Bus, fill, free_port, running, small_tmpfs, until
from tests.support.recordings import config

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="ptys")
MS = 1_000_000


def test_a_million_bytes_of_line_noise(bus: Bus) -> None:
    stream = noisy_stream(total_bytes=1_200_000)
    assert len(stream.data) >= 1_000_000 and stream.noise_bytes > 100_000
    states = bus.collect("uav/state")
    pty = PtyTransport()
    svc = MavIngestService(IngestConfig(device=pty.device), bus.options)
    with running(svc):

        def write() -> None:
            # 512 kB/s: ten times a 500 kBd link, so the test is about noise, not about
            # zenoh shedding a flood of states under its DROP congestion policy
            for i in range(0, len(stream.data), 4096):
                pty.write(stream.data[i : i + 4096])
                time.sleep(0.008)

        writer = threading.Thread(target=write)
        assert until(lambda: svc.conn is not None, 5)  # opening a port flushes its input
        writer.start()
        last_t = max(stream.intact)
        assert until(
            lambda: any(UavState.decode(p).t_fc_imu_ns == last_t * MS for _, p in states[-5:]), 60
        )
        writer.join()
        st = svc.status()
    pty.close()
    got = {UavState.decode(p).t_fc_imu_ns // MS for _, p in states}
    share = len(got & stream.intact) / len(stream.intact)
    assert st["bad_bytes"] >= stream.noise_bytes  # counted, not fatal
    # every cycle whose frames came through whole is published (measured: 100 %)
    assert share == 1.0, share


def test_link_lost_means_fallback_within_100_ms(tmp_path: Path) -> None:
    # Separate processes, as deployed: in one process the threads' GIL hand-offs alone
    # add ~10 ms to the fake board's wire-time sleep.
    port = free_port()
    ns = f"ll{uuid.uuid4().hex[:6]}"
    common = ["--connect", f"tcp/127.0.0.1:{port}", "--namespace", ns, "--no-multicast-scouting"]
    ris_tty = tmp_path / "ris.tty"
    with FakeFlightController() as fc, ProcessGroup(tmp_path) as group:
        group.start(
            "router", "router", "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"
        )
        me = zenoh.open(
            BusOptions(
                connect=(f"tcp/127.0.0.1:{port}",), namespace=ns, multicast_scouting=False
            ).zenoh_config()
        )
        states: list[int] = []
        latched: list[tuple[int, str]] = []
        me.declare_subscriber(f"{ns}/uav/state", lambda s: states.append(time.time_ns()))
        me.declare_subscriber(
            f"{ns}/ris/latched",
            lambda s: latched.append(
                (json.loads(s.payload.to_bytes())["t_ns"], json.loads(s.payload.to_bytes())["hex"])
            ),
        )
        group.start("sim-ris", "sim-ris", "--link", str(ris_tty), *common)
        assert until(ris_tty.exists, 10)
        group.start(
            "ris-driver", "ris-driver", "--device", str(ris_tty), "--fallback", "off", *common
        )
        group.start("optimizer", "optimizer", *common)
        group.start("predictor", "predictor", *common)
        group.start("mav-ingest", "mav-ingest", "--device", fc.device, *common)
        assert until(lambda: sum(set(h) != {"0"} for _, h in latched) >= 20, 30)
        fc.paused = True  # frames stop: the link is lost
        assert until(lambda: bool(latched) and set(latched[-1][1]) == {"0"}, 3)
        gap_ms = (latched[-1][0] - states[-1]) / MS
        fc.paused = False  # back: the stream resumes without a restart
        n = len(latched)
        assert until(lambda: any(set(h) != {"0"} for _, h in latched[n:]), 5)
        me.close()
        assert not group.dead()
    print(f"fallback latched {gap_ms:.1f} ms after the last state")
    assert gap_ms <= 100, gap_ms


@pytest.mark.parametrize("fault", ["silent", "garbage"])
def test_board_fault_timeouts_resync_and_never_pipeline(bus: Bus, fault: str) -> None:
    with FakeRisBoard(model_wire_time=False) as board:
        driver = RisDriverService(
            DriverConfig(device=board.device, fallback="off", fallback_after_s=5.0), bus.options
        )
        with running(driver):
            assert until(lambda: driver.core.board_hex is not None, 5)
            setattr(board, fault, True)
            n0 = len(board.log.lines)
            seq = 0
            while driver.status()["timeouts"] < 3:
                seq += 1
                bus.put("ris/config", config(seq, format(seq, "0120b")).encode())
                until(lambda: False, 0.01)
            # one command per reply timeout at most: never a second before an answer
            times = [t for t, _ in board.log.latched[-3:]]
            assert all(b - a >= 90 * MS for a, b in itertools.pairwise(times))
            assert board.log.dropped_busy == 0
            setattr(board, fault, False)
            acked = driver.status()["acked"]
            for k in range(50):
                bus.put("ris/config", config(seq + k + 1, format(seq + k + 1, "0120b")).encode())
                if until(lambda: driver.status()["acked"] > acked, 0.05):
                    break
            assert driver.status()["acked"] > acked
            assert driver.status()["last_error"] is not None
            assert len(board.log.lines) > n0


def _state(seq: int) -> bytes:
    return UavState(
        seq=seq,
        t_rx_ns=time.time_ns(),
        position_ned_m=(1.2, 0, -2.265),
        velocity_ned_m_s=(0, 0, 0),
        attitude_ned_rad=(0, 0, 0),
        accel_body_m_s2=(0, 0, -9.80665),
        gyro_body_rad_s=(0, 0, 0),
    ).encode()


def test_router_restart_is_survived_within_3_s(tmp_path: Path) -> None:
    port = free_port()
    ns = f"rr{uuid.uuid4().hex[:6]}"
    common = ["--connect", f"tcp/127.0.0.1:{port}", "--namespace", ns, "--no-multicast-scouting"]
    router_args = ["router", "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"]
    with ProcessGroup(tmp_path) as group:
        router = group.start("router", *router_args)
        group.start("predictor", "predictor", *common)
        group.start("recorder", "recorder", "--out", str(tmp_path / "f.mcap"), *common)
        bus = BusOptions(connect=(f"tcp/127.0.0.1:{port}",), namespace=ns, multicast_scouting=False)
        me = zenoh.open(bus.zenoh_config())
        poses: list[int] = []
        me.declare_subscriber(
            f"{ns}/ris/pose_pred", lambda s: poses.append(RisPose.decode(s.payload.to_bytes()).seq)
        )
        seq = 0

        def pump_until(pred, timeout_s: float) -> bool:
            nonlocal seq
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                seq += 1
                me.put(f"{ns}/uav/state", _state(seq))
                if until(pred, 0.02):
                    return True
            return False

        def recorded() -> int:
            """States in the recorder's file so far (its status), -1 without an answer."""
            st = status_replies(me, bus, 0.5, "recorder").one.get("recorder")
            return -1 if st is None else int(st["topics"].get("uav/state", 0))

        # Both services take part before the kill: the recorder starts after the predictor.
        assert pump_until(lambda: len(poses) > 10 and recorded() > 5, 20)
        os.kill(router.popen.pid, signal.SIGKILL)
        router.popen.wait()
        group.procs.remove(router)
        n, seq_kill, r0 = len(poses), seq, recorded()
        t_restart = time.monotonic()
        group.start("router", *router_args)
        assert pump_until(lambda: len(poses) > n + 5, 10)
        recovered_s = time.monotonic() - t_restart
        assert pump_until(lambda: recorded() > r0 + 5, 10), "the recorder did not resume"
        me.close()
        codes = group.stop()
    print(f"flow resumed {recovered_s:.2f} s after the router restarted")
    assert recovered_s < 3.0, recovered_s
    assert codes["predictor"] == 0 and codes["recorder"] == 0, (codes, group.log_tails())
    got = {json.loads(m.payload)["seq"] for m in read_messages(tmp_path / "f.mcap", ["uav/state"])}
    # the file kept what it received, on both sides of the restart
    assert min(got) <= seq_kill < max(got), (min(got), seq_kill, max(got))


class RecorderRig:
    """A router and recorder processes on a namespace of their own, and the test's
    session publishing a 50 Hz flight of states into it."""

    def __init__(self, group: ProcessGroup) -> None:
        self.group = group
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.ns = f"rk{uuid.uuid4().hex[:6]}"
        group.start("router", "router", "--listen", self.endpoint, "--no-multicast-scouting")
        self.bus = BusOptions(connect=(self.endpoint,), namespace=self.ns, multicast_scouting=False)
        self.session = zenoh.open(self.bus.zenoh_config())
        self.pub = self.session.declare_publisher(
            f"{self.ns}/uav/state", congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.published = 0

    def start_recorder(self, name: str, *args: str, file_size_limit: int | None = None) -> Proc:
        proc = self.group.start(
            name,
            "recorder",
            *args,
            "--connect",
            self.endpoint,
            "--namespace",
            self.ns,
            "--no-multicast-scouting",
            file_size_limit=file_size_limit,
        )
        # up and routed once its status answers
        assert until(lambda: self.status() is not None, 20), proc.log_tail()
        return proc

    def status(self) -> dict | None:
        return status_replies(self.session, self.bus, 0.5, "recorder").one.get("recorder")

    def fly(self, seconds: float) -> list[int]:
        """Publish states at 50 Hz; returns their sequence numbers."""
        seqs = []
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            self.published += 1
            seqs.append(self.published)
            self.pub.put(_state(self.published))
            time.sleep(0.02)  # the 50 Hz publishing rate, not a synchronisation
        return seqs

    def close(self) -> None:
        self.session.close()


def _kill(proc: Proc) -> None:
    os.kill(proc.popen.pid, signal.SIGKILL)
    proc.popen.wait()


def _recovered_seqs(src: Path, dst: Path) -> set[int]:
    recover(src, dst)
    return {json.loads(m.payload)["seq"] for m in read_messages(dst, ["uav/state"])}


@pytest.mark.parametrize("how", ["SIGKILL", "SIGTERM"])
def test_recorder_killed_or_stopped(tmp_path: Path, how: str) -> None:
    out = tmp_path / "f.mcap"
    with ProcessGroup(tmp_path) as group:
        rig = RecorderRig(group)
        rec = rig.start_recorder("recorder", "--out", str(out))
        published = len(rig.fly(3.0))
        if how == "SIGKILL":
            _kill(rec)
        else:
            group.stop(only=[rec])
        rig.close()
    if how == "SIGKILL":
        kept = len(_recovered_seqs(out, tmp_path / "fixed.mcap"))
        print(f"SIGKILL: recovered {kept} of {published} published")
        # all but at most the last second (one flush period) at 50 Hz
        assert kept >= published - 50, (kept, published)
    else:
        got = [m for m in read_messages(out, ["uav/state"])]
        print(f"SIGTERM: recorded {len(got)} of {published} published")
        assert len(got) == published  # nothing lost


def test_a_restarted_recorder_never_truncates_a_recording(tmp_path: Path) -> None:
    """compose restarts a crashed recorder with the same --out: the first recording stays,
    the second goes beside it."""
    out = tmp_path / "data" / "flight.mcap"
    files, runs = [], []
    with ProcessGroup(tmp_path) as group:
        rig = RecorderRig(group)
        for name in ("recorder-1", "recorder-2"):
            rec = rig.start_recorder(name, "--out", str(out))
            files.append(Path(rig.status()["out"]))  # type: ignore[index]
            runs.append(rig.fly(2.0))
            _kill(rec)
        rig.close()
    assert files == [out, out.with_name("flight-2.mcap")]
    got = set()
    for k, f in enumerate(files):
        got |= _recovered_seqs(f, tmp_path / f"fixed-{k}.mcap")
    for seqs in runs:
        missing = [s for s in seqs if s not in got]
        # at most the last flush period of each run (1 s at 50 Hz, 50 ms of polling late)
        assert set(missing) <= set(seqs[-53:]), (len(missing), len(seqs))


@pytest.mark.parametrize("disk", ["rlimit", "tmpfs"])
def test_a_full_disk_stops_the_recorder_in_one_line(tmp_path: Path, disk: str) -> None:
    """The recorder says so in one line and exits non-zero; the services beside it keep
    running, and recover reads the file up to where the disk was full."""
    limit = 256 * 1024
    with contextlib.ExitStack() as stack:
        if disk == "tmpfs":  # ENOSPC from a real file system, as root
            out = stack.enter_context(small_tmpfs(tmp_path / "disk", "256k")) / "flight.mcap"
            rec_kw: dict[str, int] = {}
            errno_text = "No space left on device"
        else:  # EFBIG from RLIMIT_FSIZE, anywhere
            out = tmp_path / "flight.mcap"
            rec_kw = {"file_size_limit": limit}
            errno_text = "File too large"
        group = stack.enter_context(ProcessGroup(tmp_path / "logs"))
        rig = RecorderRig(group)
        neighbour = group.start(
            "predictor",
            "predictor",
            "--connect",
            rig.endpoint,
            "--namespace",
            rig.ns,
            "--no-multicast-scouting",
        )
        rec = rig.start_recorder("recorder", "--out", str(out), "--flush-s", "0.1", **rec_kw)
        published = 0
        deadline = time.monotonic() + 30
        # incompressible payloads fill the 256 kB within a second
        while rec.popen.poll() is None and time.monotonic() < deadline:
            rig.session.put(f"{rig.ns}/lab/noise", os.urandom(2000))
            published += 1
            time.sleep(0.002)  # the publishing rate, not a synchronisation
        code = rec.popen.wait(10)
        assert neighbour.popen.poll() is None  # a separate process, untouched
        rig.close()
        log = rec.log_path.read_text()
        assert code not in (0, -9) and "Traceback" not in log, log
        errors = [ln for ln in log.splitlines() if "error:" in ln]
        assert len(errors) == 1, log
        m = re.fullmatch(
            rf"liveris recorder: error: cannot write {re.escape(str(out))}: \[Errno \d+\] "
            rf"{errno_text}; (\d+) messages recorded up to there",
            errors[0],
        )
        assert m, errors[0]
        on_disk = int(m.group(1))
        assert 0 < on_disk < published
        # everything said to be recorded is there (read while the tmpfs is mounted)
        fixed = tmp_path / "fixed.mcap"
        recover(out, fixed)
        assert len(list(read_messages(fixed, ["lab/noise"]))) >= on_disk


@pytest.mark.parametrize("disk", ["rlimit", "tmpfs"])
def test_a_recorder_started_on_a_full_disk_says_so_in_one_line_and_leaves_no_file(
    tmp_path: Path, disk: str
) -> None:
    """Before, an ENOSPC traceback from the first metadata record and an empty file,
    at every start (liveris up starts it again and again)."""
    with contextlib.ExitStack() as stack:
        if disk == "tmpfs":
            folder = stack.enter_context(small_tmpfs(tmp_path / "disk", "64k"))
            left = [fill(folder)]
            rec_kw: dict[str, int] = {}
            errno_text = "No space left on device"
        else:  # less than the header and the first metadata records, more than the log
            folder = tmp_path / "data"
            folder.mkdir()
            left = []
            rec_kw = {"file_size_limit": 400}
            errno_text = "File too large"
        group = stack.enter_context(ProcessGroup(tmp_path / "logs"))
        rec = group.start(
            "recorder", "recorder", "--out", f"{folder}/", "--no-multicast-scouting", **rec_kw
        )
        code = rec.popen.wait(30)
        log = rec.log_path.read_text()
        assert code == 1 and "Traceback" not in log, log
        assert re.fullmatch(
            rf"liveris recorder: error: cannot write {re.escape(str(folder))}/flight-[-\d]+"
            rf"\.mcap: \[Errno \d+\] {errno_text}; nothing recorded, the file is removed\n",
            log,
        ), log
        assert list(folder.iterdir()) == left


def _pose_json(**patch: object) -> bytes:
    pose = {
        "seq": 1,
        "t_target_ns": 1_000_000_000,
        "position_nwu_m": [1.2, 0.0, 2.0],
        "attitude_nwu_rad": [0.0, 0.0, 0.0],
        "position_ned_m": [1.2, 0.0, -2.0],
        "attitude_ned_rad": [0.0, 0.0, 0.0],
        "method": "forward",
    }
    return json.dumps({**pose, **patch}).encode()


def _poisoned_state(**patch: object) -> bytes:
    obj = json.loads(_state(1))
    obj.update(patch)
    return json.dumps(obj).encode()  # json.dumps writes NaN/Infinity as they are


@pytest.mark.parametrize(
    ("key", "payload"),
    [
        ("uav/state", _poisoned_state(position_ned_m=[1.2, float("nan"), -2.265])),
        ("uav/state", _poisoned_state(position_ned_m=[1.2e9, 0.0, -2.265])),  # out of range
        ("uav/state", _poisoned_state(gyro_body_rad_s=[0.0, 0.0])),  # wrong shape
        # valid, but its prediction's target is past the last time a message may carry
        ("uav/state", _poisoned_state(t_rx_ns=2**62)),
        ("ris/pose_pred", b'{"seq": 1, "t_target_ns": 0, "position_nwu_m": [Infinity, 0, 2]}'),
        # valid before, but no config could be made of them: uncounted, a log line each
        ("ris/pose_pred", _pose_json(position_nwu_m=[1e200, 0.0, 2.0])),
        ("ris/pose_pred", _pose_json(t_pred_ns=2_000_000_000)),
        ("ris/config", b'{"seq": 1, "bits": "01", "hex": "4"}'),
        ("ris/mode", b"\xff\xfe"),
    ],
)
def test_poisoned_messages_are_counted_never_propagated(bus: Bus, key: str, payload: bytes) -> None:
    outputs = {
        k: bus.collect(k) for k in ("ris/pose_pred", "ris/config", "ris/applied") if k != key
    }  # the poisoned key itself carries our own puts
    with FakeRisBoard(model_wire_time=False) as board:
        svcs = [
            PredictorService(PredictorConfig(), bus.options),
            OptimizerService(OptimizerSettings(), bus.options),
            RisDriverService(DriverConfig(device=board.device, fallback_after_s=5.0), bus.options),
        ]
        with running(svcs[0]), running(svcs[1]), running(svcs[2]):
            assert until(lambda: svcs[2].core.board_hex is not None, 5)
            deadline = time.monotonic() + 5
            while sum(s.status()["malformed"] for s in svcs) == 0 and time.monotonic() < deadline:
                bus.put(key, payload)
                until(lambda: False, 0.02)
            assert sum(s.status()["malformed"] for s in svcs) >= 1
            assert all(not v for v in outputs.values()), {k: len(v) for k, v in outputs.items()}
            assert len(board.log.latched) == 0


HOSTILE = {
    "deep": b"[" * 100_000 + b"]" * 100_000,
    "unbalanced": b"{" * 5000,
    "5MB": b"[" + b"0," * 2_500_000 + b"0]",
    "huge-int": b'{"seq": 1, "t_ns": 1' + b"0" * 40 + b"}",
    "not-utf8": b"\xff\xfe\x00",
}


def test_hostile_payloads_on_every_subscribed_key(
    bus: Bus, capfd: pytest.CaptureFixture[str]
) -> None:
    """Deep nesting escaped decoding as RecursionError: zenoh printed a callback
    traceback per sample and nothing was counted. Every key each service subscribes
    gets every payload; each is counted as malformed, and the service still works."""
    s = get_scenario("ii")
    poses = bus.collect("ris/pose_pred")
    with FakeRisBoard(model_wire_time=False) as board:
        svcs = [
            PredictorService(PredictorConfig(t_pred_s="auto"), bus.options),
            OptimizerService(OptimizerSettings(), bus.options),
            RisDriverService(DriverConfig(device=board.device, fallback_after_s=5.0), bus.options),
            SimVnaService(VnaConfig(ris=RisSettings(scenario=s.name)), bus.options),
        ]
        with running(svcs[0]), running(svcs[1]), running(svcs[2]), running(svcs[3]):
            assert until(lambda: svcs[2].core.board_hex is not None, 5)
            subscribed = {
                svc.name: sorted(
                    svc.bus.strip(str(e.key_expr))
                    for e in svc._entities
                    if isinstance(e, zenoh.Subscriber)
                )
                for svc in svcs
            }
            assert subscribed == {
                "predictor": ["ris/applied", "uav/state"],
                "optimizer": ["ris/mode", "ris/pose_pred"],
                "ris-driver": ["ris/config"],
                "sim-vna": ["mcs/pose", "ris/latched"],
            }
            for keys_ in subscribed.values():
                for key in keys_:
                    for payload in HOSTILE.values():
                        # BLOCK: under DROP a 5 MB put is shed by the sender's queue
                        # when the machine is loaded, and no service could count it
                        bus.session.put(
                            bus.key(key),
                            payload,
                            priority=zenoh.Priority.DATA,
                            congestion_control=zenoh.CongestionControl.BLOCK,
                        )
            # Asked behind the puts (same link, same lane): the answers come once every
            # hostile sample has been handled.
            for svc in svcs:
                answers = status_replies(
                    bus.session,
                    bus.options,
                    10.0,
                    svc.name,
                    priority=zenoh.Priority.DATA,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
                assert list(answers.answers) == [svc.name] and not answers.conflicts
                expected = len(subscribed[svc.name]) * len(HOSTILE)
                st = answers.one[svc.name]
                assert st["malformed"] == expected, (svc.name, st)
            n = len(poses)  # the hostile ones put on ris/pose_pred above included
            bus.put("uav/state", _state(1))  # and the chain still works
            assert until(lambda: len(poses) > n and RisPose.decode(poses[-1][1]).seq == 1, 5)
    err = capfd.readouterr().err
    assert "Traceback" not in err and "RecursionError" not in err, err[-2000:]
