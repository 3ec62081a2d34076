"""predictor and optimizer as services over real in-process Zenoh sessions, scripted
uav/state in, ris/pose_pred and ris/config out, numbers checked against the cores."""

from __future__ import annotations

import dataclasses
import json
import threading
import time

import pytest
import zenoh

from liveris.kernel.options import BusOptions
from liveris.kernel.ris import Link, RisSettings
from liveris.kernel.scenarios import SCENARIOS
from liveris.kernel.service import status_replies
from schemas import RisConfig, RisPose, UavState
from services.optimizer.core import Optimizer, OptimizerConfig
from services.optimizer.service import OptimizerService, OptimizerSettings, parse_mode
from services.predictor.core import PredictorConfig, propagate
from services.predictor.service import PredictorService
from tests.support import Bus, free_port, running, until

G = 9.80665


def state(seq: int) -> UavState:
    # Hovering over the scenario (ii) target, drifting north at 0.1 m/s.
    return UavState(
        seq=seq,
        t_rx_ns=10**9 + seq * 20_000_000,
        position_ned_m=(1.2 + 0.002 * seq, 0.01, -2.265),
        velocity_ned_m_s=(0.1, 0.0, 0.0),
        attitude_ned_rad=(0.01, -0.02, 0.03),
        accel_body_m_s2=(0.0, 0.0, -G),
        gyro_body_rad_s=(0.0, 0.0, 0.05),
    )


def test_predictor_and_optimizer_services(bus: Bus) -> None:
    poses, configs = bus.collect("ris/pose_pred"), bus.collect("ris/config")
    pred = PredictorService(PredictorConfig(), bus.options)
    opt = OptimizerService(
        OptimizerSettings(ris=RisSettings(scenario="ii", solver="exact")), bus.options
    )
    with running(pred), running(opt):
        seq = 0
        while not until(lambda: len(configs) > 0, 0.05) and seq < 200:
            bus.put("uav/state", state(seq).encode())  # until the routes are up
            seq += 1
        for k in range(seq, seq + 10):
            bus.put("uav/state", state(k).encode())
            assert until(lambda k=k: any(RisConfig.decode(p).seq == k for _, p in configs), 2.0)
        # Numbers against the cores, computed here independently of the services.
        s = SCENARIOS["ii"]
        core = Optimizer(
            OptimizerConfig(
                link=Link(s.tx_nwu_m, s.rx_nwu_m),
                solver="exact",
                static_position_nwu_m=s.ris_target_nwu_m,
            )
        )
        got_poses = {p.seq: p for p in (RisPose.decode(x) for _, x in poses)}
        for c in (RisConfig.decode(x) for _, x in configs[-5:]):
            want = propagate(state(c.seq), 0.013)
            got = got_poses[c.seq]
            assert got.position_nwu_m == pytest.approx(want.position_nwu_m, abs=1e-12)
            assert got.t_target_ns == state(c.seq).t_rx_ns + 13_000_000
            d = core.update(want.position_nwu_m, want.attitude_nwu_rad)
            assert c.bits == d.bits_str and c.h_eff_db == pytest.approx(d.h_eff_db)
            assert c.mode == "active" and c.solver == "exact"
        # Status and liveliness are visible with zenoh tooling.
        statuses = status_replies(bus.session, bus.options, 2.0).one
        assert statuses["predictor"]["messages_in"] >= 10
        assert statuses["optimizer"]["messages_out"] >= 10
        alive = {
            str(r.ok.key_expr)
            for r in bus.session.liveliness().get(bus.key("liveris/alive/**"), timeout=2)
            if r.ok
        }
        assert alive == {bus.key("liveris/alive/predictor"), bus.key("liveris/alive/optimizer")}


def test_malformed_states_are_counted_not_fatal(bus: Bus) -> None:
    poses = bus.collect("ris/pose_pred")
    pred = PredictorService(PredictorConfig(), bus.options)
    with running(pred):
        good = json.loads(state(1).encode())
        bad = [
            b"not json",
            json.dumps({**good, "position_ned_m": [1, 2]}).encode(),
            state(1).encode().replace(b"-9.80665", b"NaN"),
        ]
        deadline_ok = False
        for _ in range(200):
            for b in bad:
                bus.put("uav/state", b)
            bus.put("uav/state", state(1).encode())
            if until(lambda: len(poses) > 0, 0.05):
                deadline_ok = True
                break
        assert deadline_ok
        assert until(lambda: pred.status()["malformed"] >= 3)
        assert pred.status()["last_error"].startswith("uav/state: UavState")


def test_a_state_with_a_stale_part_is_refused_and_counted(bus: Bus) -> None:
    """Positions 1.8 s old once came out with fresh attitudes (CPU starvation): such a
    state gives no pose, and the status says why (docs/frames.md, Parts of one state)."""
    poses = bus.collect("ris/pose_pred")
    pred = PredictorService(PredictorConfig(), bus.options)

    def timed(seq: int, position_behind_ms: int) -> UavState:
        t_fc = 5 * 10**9 + seq * 20_000_000  # boot clock, past the 1.8 s
        return dataclasses.replace(
            state(seq),
            t_fc_position_ns=t_fc - position_behind_ms * 1_000_000,
            t_fc_attitude_ns=t_fc,
            t_fc_imu_ns=t_fc,
            t_sample_ns=state(seq).t_rx_ns,
        )

    with running(pred):
        seq = 0
        while not until(lambda: len(poses) > 0, 0.05) and seq < 200:
            bus.put("uav/state", timed(seq, 5).encode())  # until the routes are up
            seq += 1
        bus.put("uav/state", timed(seq, 1800).encode())
        bus.put("uav/state", timed(seq + 1, 5).encode())  # handled after it, in order
        assert until(lambda: any(RisPose.decode(p).seq == seq + 1 for _, p in poses), 2.0)
        assert all(RisPose.decode(p).seq != seq for _, p in poses)
        st = pred.status()
        assert st["refused"] == 1 and st["refused_part_age"] == 1 and st["refused_stale"] == 0
        assert st["last_error"] == (
            f"uav/state seq {seq}: position part 1800 ms older than the newest part"
        )


def test_mode_switch_at_run_time(bus: Bus) -> None:
    configs = bus.collect("ris/config")
    opt = OptimizerService(OptimizerSettings(ris=RisSettings(scenario="ii")), bus.options)
    pose = propagate(state(0), 0.013)
    with running(opt):
        assert until(lambda: (bus.put("ris/pose_pred", pose.encode()), len(configs) > 0)[1], 5)
        for mode, kind in (
            ("off", "off"),
            ('{"mode": "static"}', "static"),
            ("alternate", None),
            ("active", "optimal"),
        ):
            bus.put("ris/mode", mode)
            want = parse_mode(mode.encode())
            assert until(lambda want=want: opt.optimizer.mode == want, 2)
            n = len(configs)
            bus.put("ris/pose_pred", pose.encode())
            assert until(lambda n=n: len(configs) > n, 2)
            got = RisConfig.decode(configs[-1][1])
            if kind:
                assert got.kind == kind
            if kind == "off":
                assert set(got.bits) == {"0"}
        bus.put("ris/mode", "party")
        assert until(lambda: opt.status()["malformed"] == 1, 2)


def test_paper_schedule_phases() -> None:
    settings = OptimizerSettings(schedule="paper", phase_s=1.0)
    svc = OptimizerService(settings, BusOptions())  # never opened: no session needed
    seen = []
    for t_s in (0.0, 0.5, 1.2, 2.5, 3.1, 4.9, 7.0):
        svc._apply_schedule(round(t_s * 1e9))
        seen.append(svc.optimizer.mode)
    assert seen == [
        "alternate",
        "alternate",
        "active",
        "alternate",
        "active",
        "alternate",
        "alternate",
    ]


def _pose(seq: int) -> RisPose:
    return RisPose(
        seq=seq,
        t_target_ns=time.time_ns(),
        position_nwu_m=(1.2, 0.0, 2.0),
        attitude_nwu_rad=(0.0, 0.0, 0.0),
        position_ned_m=(1.2, 0.0, -2.0),
        attitude_ned_rad=(0.0, 0.0, 0.0),
        method="forward",
    )


@pytest.mark.parametrize("poses_from", ["another link", "this process"])
def test_a_mode_put_during_a_pose_burst_always_takes_effect(bus: Bus, poses_from: str) -> None:
    """Poses and modes come over different links, so zenoh hands them to different
    threads. The two handlers shared a lock but each drained only its own queue: a mode
    that came while a pose was being handled stayed in its slot until the next switch
    overwrote it (3 of ~14 schedule switches lost in three demo flights). "this
    process": poses handed over by a predictor in the same process (predict-optimize,
    chain), which took the lock outside the handlers' group (137 of 300 lost)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    ns = bus.namespace
    peer = BusOptions(
        listen=(endpoint,), connect=(bus.endpoint,), namespace=ns, multicast_scouting=False
    )
    direct = BusOptions(connect=(endpoint,), mode="client", namespace=ns, multicast_scouting=False)
    opt = OptimizerService(
        OptimizerSettings(ris=RisSettings(scenario="ii")),
        peer,
        subscribe_poses=poses_from == "another link",
    )
    modes: list[str] = []
    stop = threading.Event()
    with (
        running(opt),
        zenoh.open(direct.zenoh_config()) as poser,
        zenoh.open(direct.zenoh_config()) as operator,
    ):
        operator.declare_subscriber(
            bus.key("ris/config"),
            lambda s: modes.append(RisConfig.decode(s.payload.to_bytes()).mode),
        )

        def burst() -> None:
            pub = poser.declare_publisher(bus.key("ris/pose_pred"))
            seq = 0
            while not stop.is_set():
                seq += 1
                if opt.subscribe_poses:
                    pub.put(_pose(seq).encode())
                else:
                    opt.take_pose(_pose(seq), time.time_ns())
                time.sleep(0.0005)  # pacing the burst at ~1 kHz, not a synchronisation

        thread = threading.Thread(target=burst)
        thread.start()
        try:
            assert until(lambda: len(modes) > 10, 5), "no configs from the pose burst"
            lost = []
            for i in range(300):
                mode = ("off", "static", "active")[i % 3]
                n = len(modes)
                operator.put(bus.key("ris/mode"), mode)
                if not until(lambda n=n, mode=mode: modes[n:][-1:] == [mode], 2.0):
                    lost.append(i)
        finally:
            stop.set()
            thread.join()
    assert not lost, f"{len(lost)} of 300 mode switches never took effect"
