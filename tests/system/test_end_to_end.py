"""The five services as separate processes plus a router: fake flight controller in,
fake RIS board out, recorder on."""

from __future__ import annotations

import sys
import uuid
from pathlib import Path

import pytest
import zenoh

from liveris.kernel.mcap_io import read_messages
from liveris.kernel.options import BusOptions
from liveris.kernel.procs import ProcessGroup
from liveris.kernel.ris import Link
from liveris.kernel.scenarios import SCENARIOS
from liveris.lab.fakes.flight_controller import FakeFlightController
from liveris.lab.fakes.ris_board import FakeRisBoard
from schemas import RisApplied, RisConfig, UavState
from services.optimizer.core import Optimizer, OptimizerConfig
from services.predictor.core import propagate
from tests.support import free_port, until

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="ptys")


@pytest.mark.parametrize("layout", ["five", "chain"])
def test_flight_through_the_services(tmp_path: Path, layout: str) -> None:
    """five: one process per service; chain: ``liveris chain`` runs mav-ingest to
    ris-driver in one process and must put the same messages on the bus."""
    port = free_port()
    ns = f"e2e{uuid.uuid4().hex[:6]}"
    bus = ["--connect", f"tcp/127.0.0.1:{port}", "--namespace", ns, "--no-multicast-scouting"]
    options = BusOptions(connect=(f"tcp/127.0.0.1:{port}",), namespace=ns, multicast_scouting=False)
    out = tmp_path / "flight.mcap"
    with (
        FakeFlightController() as fc,
        FakeRisBoard() as board,
        ProcessGroup(tmp_path / "logs") as group,
    ):

        def fail(why: str) -> str:
            return f"{why}\n{group.log_tails(15)}"

        def up(names: list[str]) -> None:
            with zenoh.open(options.zenoh_config()) as session:
                why = group.wait_up(session, options, names)
            assert why is None, fail(why)

        group.start(
            "router", "router", "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"
        )
        group.start("recorder", "recorder", "--out", str(out), *bus)
        up(["recorder"])  # before the driver, which reports its startup pattern at once
        if layout == "five":
            group.start(
                "ris-driver", "ris-driver", "--device", board.device, "--fallback", "off", *bus
            )
            group.start("optimizer", "optimizer", "--scenario", "ii", "--solver", "exact", *bus)
            group.start("predictor", "predictor", *bus)
            last = ["mav-ingest", "mav-ingest", "--device", fc.device]
        else:
            last = ["chain", "chain", "--fc-device", fc.device, "--ris-device", board.device]
            last += ["--fallback", "off", "--scenario", "ii", "--solver", "exact"]
        # The consumers first, as a deployment would start them; the recording must
        # then hold every state.
        up([p.name for p in group.procs if p.name != "router"])
        group.start(*last, *bus)

        # Configs (not just the startup fallback) reach the board, then 2 s of flight.
        assert until(lambda: len(board.log.latched) >= 10 or bool(group.dead()), 30), fail(
            "no patterns reached the board"
        )
        assert not group.dead(), fail("a service died")
        n0, t0 = len(board.log.latched), board.log.latched[-1][0]
        assert board.wait_latched(n0 + 100, 10), fail("too few patterns")
        n1, t1 = len(board.log.latched), board.log.latched[-1][0]
        rate_hz = (n1 - n0) / ((t1 - t0) / 1e9)
        # The source first: the others still record and report its last samples.
        codes = group.stop(only=group.procs[-1:])
        codes |= group.stop()
    assert all(code == 0 for code in codes.values()), (codes, group.log_tails())
    assert 45 <= rate_hz <= 52, rate_hz  # 50 Hz stream, driver capped at 50 Hz

    topics: dict[str, list[bytes]] = {}
    for m in read_messages(out):
        topics.setdefault(m.topic, []).append(m.payload)
    assert {"uav/state", "ris/pose_pred", "ris/config", "ris/applied"} <= set(topics)
    # Every applied pattern is what the cores give for the recorded state it came from.
    s = SCENARIOS["ii"]
    core = Optimizer(
        OptimizerConfig(
            link=Link(s.tx_nwu_m, s.rx_nwu_m),
            solver="exact",
            static_position_nwu_m=s.ris_target_nwu_m,
        )
    )
    states = {st.seq: st for st in map(UavState.decode, topics["uav/state"])}
    applied = [a for a in map(RisApplied.decode, topics["ris/applied"]) if a.source == "config"]
    assert len(applied) >= 100
    # Nothing was lost: every state from the first, and the state of every pattern.
    assert sorted(states) == list(range(1, max(states) + 1))
    for a in applied:
        # The fake sways at up to 6 cm/s: never stationary, so no bias is estimated.
        pose = propagate(states[a.seq], 0.013)
        assert a.hex == core.update(pose.position_nwu_m, pose.attitude_nwu_rad).hex
    configs = list(map(RisConfig.decode, topics["ris/config"]))
    assert {c.seq for c in configs} >= {a.seq for a in applied}
    # The board latched exactly what ris/applied reports, in order, from the first.
    reported = [a.hex for a in map(RisApplied.decode, topics["ris/applied"])]
    assert [h for _, h in board.log.latched] == reported
    assert board.log.dropped_busy == 0  # never pipelined
