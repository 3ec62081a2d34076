"""The demo itself, shortened: it completes, the recording holds every topic, and
forward propagation beats the last EKF estimate on position error."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from liveris.analysis.evaluate import load
from liveris.kernel.procs import ProcessGroup
from liveris.kernel.scenarios import get_scenario
from liveris.lab import flight_demo
from liveris.lab.flight_demo import DemoPlan, run_demo
from tests.support import until
from tests.support.recordings import tiny_flight

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="ptys")

TOPICS = {
    "uav/state",
    "ris/pose_pred",
    "ris/config",
    "ris/applied",
    "ris/latched",
    "ris/mode",
    "mcs/pose",
    "vna/s21",
    "sim/phase",
}


def test_short_demo_flight(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    # an earlier run's recording in the same --out folder: kept, and not the one evaluated
    old = tiny_flight(tmp_path / "flight.mcap").read_bytes()
    fly = flight_demo._fly

    before_flight: list[str] = []

    def fly_with_a_stray_sample(plan, group, session, bus, watch):  # type: ignore[no-untyped-def]
        # What the demo printed is enough to attach, as an operator would, during the flight
        before_flight.append(capsys.readouterr().out)
        [line] = [ln for ln in before_flight[0].splitlines() if ln.startswith("demo: bus ")]
        attach = line.split("(attach: ")[1].rstrip(")").split()
        assert attach[:2] == ["liveris", "status"] and "--watch" in attach
        attach.remove("--watch")
        expect = "recorder,sim-ris,sim-vna,ris-driver,optimizer,predictor,mav-ingest"
        run = subprocess.run(
            [sys.executable, "-m", *attach, "--expect", expect, "--timeout", "10"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert run.returncode == 0, (line, run.stdout, run.stderr)
        assert line.split()[2:5] == [attach[3], "namespace", "demo"]
        session.put(bus.key("uav/state"), b"not json")  # recorded, and skipped when evaluated
        return fly(plan, group, session, bus, watch)

    monkeypatch.setattr(flight_demo, "_fly", fly_with_a_stray_sample)
    plan = DemoPlan(
        scenario=get_scenario("ii"),
        out=tmp_path,
        hover_s=6.0,
        ground_s=2.0,
        climb_s=2.0,
        descend_s=2.0,
    )
    assert run_demo(plan) == 0
    printed = before_flight[0] + capsys.readouterr().out
    assert "hover phase 5/5: alternate" in printed and "last EKF / forward" in printed
    assert "skipped malformed samples: uav/state 1 (UavState: not valid JSON" in printed
    assert (tmp_path / "flight.mcap").read_bytes() == old
    rec = load(tmp_path / "flight-2.mcap")
    assert set(rec.counts) >= TOPICS, set(rec.counts)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["skipped"] == {"uav/state": 1}
    fwd, last = summary["prediction"]["forward"], summary["prediction"]["last_ekf"]
    assert fwd["n"] >= 150  # 5 s of hover at 50 Hz, less the settling margin
    assert fwd["pos_err_avg_cm"] < last["pos_err_avg_cm"]
    s21 = summary["s21"]
    assert s21["n_gain_pairs"] >= 20 and s21["gain_avg_db"] > 5  # scenario (ii) steers
    # the five-phase schedule reached the optimizer in order
    modes = [m for _, m in rec.modes]
    assert modes[:5] == ["alternate", "active", "alternate", "active", "alternate"]


def test_demo_fails_loudly_when_a_service_dies(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    original = ProcessGroup.start

    def start(self: ProcessGroup, name: str, *args: str) -> object:
        if name == "sim-vna":  # a bad argument: it exits at once with code 2
            args = (*args, "--seed", "not-a-number")
        return original(self, name, *args)

    monkeypatch.setattr(ProcessGroup, "start", start)
    plan = DemoPlan(
        scenario=get_scenario("ii"),
        out=tmp_path,
        hover_s=5.0,
        ground_s=1.0,
        climb_s=1.0,
        descend_s=1.0,
    )
    assert run_demo(plan) == 1
    assert "demo: FAILED: sim-vna died" in capsys.readouterr().err


def test_a_terminated_demo_stops_its_processes(tmp_path: Path) -> None:
    """kill (SIGTERM) as Ctrl-C: the demo's eight processes were left running."""
    out = tmp_path / "run"
    exe = str(Path(sys.executable).with_name("liveris"))
    proc = subprocess.Popen(
        [exe, "demo", "--duration", "60", "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )

    def ours() -> list[int]:
        """Processes whose command line names the demo's folder (its services')."""
        pids = []
        for d in Path("/proc").iterdir():
            if d.name.isdigit() and int(d.name) != proc.pid:
                try:
                    if str(out).encode() in (d / "cmdline").read_bytes():
                        pids.append(int(d.name))
                except OSError:
                    continue
        return pids

    try:
        assert proc.stdout is not None
        for line in proc.stdout:  # the services are starting once the bus is printed
            if line.startswith("demo: bus "):
                break
        assert until(lambda: len(ours()) >= 3, 30), ours()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 130
        assert until(lambda: not ours(), 15), ours()
    finally:
        if proc.poll() is None:
            proc.kill()
        for pid in ours():
            os.kill(pid, signal.SIGKILL)
