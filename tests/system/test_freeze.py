"""No stale pattern reaches the board when a process of the critical path freezes
(``kill -STOP``) and resumes: what piled up meanwhile is skipped or refused, and the
fallback holds the board while nothing fresh comes."""

from __future__ import annotations

import os
import signal
import sys
import threading
import uuid
from pathlib import Path

import pytest
import zenoh

from liveris.kernel.options import BusOptions
from liveris.kernel.procs import ProcessGroup, open_session
from liveris.kernel.service import status_replies
from liveris.lab.fakes.flight_controller import FakeFlightController
from liveris.lab.fakes.ris_board import FakeRisBoard
from schemas import RisApplied, UavState
from tests.support import free_port, until

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="ptys")
MS = 1_000_000
FALLBACK_AFTER_MS = 80  # the driver's default deadline
FREEZE_S = 2.0


@pytest.mark.parametrize(
    ("frozen", "timesync"),
    [
        ("mav-ingest", True),
        ("mav-ingest", False),
        ("predictor", True),
        ("optimizer", True),
        ("ris-driver", True),
    ],
)
def test_a_frozen_process_never_puts_a_stale_pattern_on_the_board(
    tmp_path: Path, frozen: str, timesync: bool
) -> None:
    """Before: patterns up to ~1 s past their target were latched after an optimizer
    froze for 5 s (the backlog was handed over one sample at a time, so latest-wins
    never discarded), and a frozen driver latched a command 5 s late (the age was
    checked when a config came, never when it was sent). Without TIMESYNC, sample times
    were receive times: frames that queued while mav-ingest was frozen looked new, and
    their patterns latched 0.33-2.0 s late; ages are taken from the flight controller's
    own clock here, not from what mav-ingest made of it."""
    port = free_port()
    ns = f"fz{uuid.uuid4().hex[:6]}"
    common = ["--connect", f"tcp/127.0.0.1:{port}", "--namespace", ns, "--no-multicast-scouting"]
    bus = BusOptions(connect=(f"tcp/127.0.0.1:{port}",), namespace=ns, multicast_scouting=False)
    applied: list[RisApplied] = []
    fc_time: dict[int, int] = {}  # state seq -> its newest part's flight-controller time
    with (
        FakeFlightController(answers_timesync=timesync) as fc,
        FakeRisBoard() as board,
        ProcessGroup(tmp_path) as group,
    ):
        group.start(
            "router", "router", "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"
        )
        me = open_session(bus)
        try:
            me.declare_subscriber(
                f"{ns}/ris/applied",
                lambda s: applied.append(RisApplied.decode(s.payload.to_bytes())),
            )

            def on_state(s: zenoh.Sample) -> None:
                st = UavState.decode(s.payload.to_bytes())
                fc_time[st.seq] = max(st.t_fc_attitude_ns or 0, st.t_fc_imu_ns or 0)

            me.declare_subscriber(f"{ns}/uav/state", on_state)
            group.start(
                "ris-driver", "ris-driver", "--device", board.device, "--fallback", "off", *common
            )
            group.start("optimizer", "optimizer", *common)
            group.start("predictor", "predictor", *common)
            assert group.wait_up(me, bus, ["ris-driver", "optimizer", "predictor"]) is None, (
                group.log_tails()
            )
            group.start("mav-ingest", "mav-ingest", "--device", fc.device, *common)

            def configs_after(i: int) -> int:
                return sum(a.source == "config" for a in applied[i:])

            assert until(lambda: configs_after(0) >= 20, 30), group.log_tails()
            proc = next(p for p in group.procs if p.name == frozen)
            os.kill(proc.popen.pid, signal.SIGSTOP)
            n_stop = len(applied)
            threading.Event().wait(FREEZE_S)  # the fault: how long the process is frozen
            n_cont = len(applied)
            os.kill(proc.popen.pid, signal.SIGCONT)
            assert until(lambda: configs_after(n_cont) >= 20, 10), group.log_tails()
            status = status_replies(me, bus, 2.0).one
        finally:
            me.close()
        codes = group.stop()
        latched = [h for _, h in board.log.latched]
    # a string, which pytest shows whole: which process, and its log's end
    assert all(c == 0 for c in codes.values()), f"{codes}\n{group.log_tails(20)}"
    # What ris/applied reports is what the board latched, in order: nothing unreported
    # (the last reports may come after this test's session closed).
    assert latched[: len(applied)] == [a.hex for a in applied]
    ages_ms = [(a.t_sent_ns - a.t_source_ns) / MS for a in applied if a.t_source_ns is not None]
    late = [round(x, 1) for x in ages_ms if x > FALLBACK_AFTER_MS]
    assert not late, f"{len(late)} patterns sent more than 80 ms after their sample: {late[:10]}"
    # The same from the flight controller's own clock (the fake's boot, on this host's
    # clock): what mav-ingest made of the times cannot hide a stale pattern. The
    # allowance is the mapping's own error, the link's least delay or half a round trip.
    true_ms = [
        (a.t_sent_ns - fc.boot_wall_ns - fc_time[a.seq]) / MS
        for a in applied
        if a.source == "config" and a.seq in fc_time
    ]
    assert len(true_ms) >= 40
    late = [round(x, 1) for x in true_ms if x > FALLBACK_AFTER_MS + 5]
    assert not late, f"{len(late)} patterns sent more than 80 ms after their sample: {late[:10]}"
    if frozen != "ris-driver":
        # Nothing fresh came for 2 s: the board held the fallback meanwhile.
        during = applied[n_stop : n_cont + 1]
        assert any(a.source == "fallback" for a in during), [a.source for a in during]
    if frozen == "optimizer":
        # The poses that piled up were skipped, not optimised: counted, seen in status.
        assert status["optimizer"]["backlog_skipped"] >= 50, status["optimizer"]
        assert status["optimizer"]["dropped"] >= status["optimizer"]["backlog_skipped"]
    stale = status["ris-driver"]["stale"]
    print(
        f"{frozen} frozen {FREEZE_S:.0f} s: {len(ages_ms)} patterns, the oldest sent "
        f"{max(ages_ms):.1f} ms after its sample; the driver refused {stale} as stale"
    )
