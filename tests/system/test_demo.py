"""The demo itself, shortened: it completes, the recording holds every topic, and
forward propagation beats the last EKF estimate on position error."""

from __future__ import annotations

import json
import math
import os
import shlex
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import ClassVar

import pytest

from liveris.analysis.evaluate import load
from liveris.apps.cli import main
from liveris.kernel.procs import ProcessGroup
from liveris.kernel.ris import RisSettings
from liveris.lab import flight_demo
from liveris.lab.flight_demo import DemoSettings, run_demo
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
    # an earlier run's recording in the same folder: kept, and not the one evaluated
    runs = tmp_path / "runs"
    out = runs / "20261216-120000"
    out.mkdir(parents=True)
    old = tiny_flight(out / "flight.mcap").read_bytes()
    (runs / "20261215-090000").mkdir()
    (runs / "latest").symlink_to("20261215-090000")  # an earlier demo's
    fly = flight_demo._fly

    before_flight: list[str] = []

    def fly_with_a_stray_sample(settings, group, session, bus, watch):  # type: ignore[no-untyped-def]
        # What the demo printed is enough to attach, as an operator would, during the
        # flight: run as printed, in this shell's PATH and folder
        before_flight.append(capsys.readouterr().out)
        [line] = [ln for ln in before_flight[0].splitlines() if ln.startswith("demo: bus ")]
        attach = shlex.split(line.split("(attach: ")[1].rstrip(")"))
        assert attach[1] == "status" and "--watch" in attach
        attach.remove("--watch")
        expect = "recorder,sim-ris,sim-vna,ris-driver,optimizer,predictor,mav-ingest"
        run = subprocess.run(
            [*attach, "--expect", expect, "--timeout", "10"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert run.returncode == 0, (line, run.stdout, run.stderr)
        assert line.split()[2:5] == [attach[3], "namespace", "demo"]
        session.put(bus.key("uav/state"), b"not json")  # recorded, and skipped when evaluated
        return fly(settings, group, session, bus, watch)

    monkeypatch.setattr(flight_demo, "_fly", fly_with_a_stray_sample)
    settings = DemoSettings(duration=6.0, ground_s=2.0, climb_s=2.0, descend_s=2.0)
    assert run_demo(settings, out, latest=True) == 0
    printed = before_flight[0] + capsys.readouterr().out
    assert "hover phase 5/5: alternate" in printed and "last EKF / forward" in printed
    assert "skipped malformed samples: uav/state 1 (UavState: not valid JSON" in printed
    assert (out / "flight.mcap").read_bytes() == old
    rec = load(out / "flight-2.mcap")
    assert set(rec.counts) >= TOPICS, set(rec.counts)
    # runs/latest is this run now, and the closing lines name it in commands that run as
    # printed
    assert os.readlink(runs / "latest") == out.name
    last = printed.splitlines()[-3:]
    assert last[0] == f"summary: {runs / 'latest' / 'summary.json'}"
    report = shlex.split(last[1].removeprefix("the full report: "))
    assert report[1:] == [
        "eval",
        str(runs / "latest" / "flight-2.mcap"),
        "--out",
        str(runs / "latest" / "report"),
    ]
    assert os.path.samefile(shutil.which(report[0]) or "", Path(sys.executable).parent / "liveris")
    holds = subprocess.run(
        shlex.split(last[2].removeprefix("what it holds:")),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert holds.returncode == 0 and "uav/state" in holds.stdout, holds.stderr
    assert f"file:        {runs / 'latest' / 'flight-2.mcap'}" in holds.stdout
    summary = json.loads((out / "summary.json").read_text())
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
    settings = DemoSettings(duration=5.0, ground_s=1.0, climb_s=1.0, descend_s=1.0)
    assert run_demo(settings, tmp_path) == 1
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


def test_a_stop_while_a_process_starts_waits_until_the_group_holds_it() -> None:
    """A SIGTERM between a process's fork and its record in the group left it running
    under init: the group never knew of it to stop it."""
    stops = flight_demo._Stops()
    held: list[str] = []
    with pytest.raises(KeyboardInterrupt, match="SIGTERM"), stops.held_while_starting():
        stops(signal.SIGTERM, None)  # arrives while the process is being started
        held.append("recorded")  # not interrupted: the group holds it
    assert held == ["recorded"]
    with pytest.raises(KeyboardInterrupt, match="SIGINT"):
        stops(signal.SIGINT, None)  # at any other time at once


# --- the commands the demo prints, and runs/latest ------------------------------------
def test_the_printed_command_is_the_running_liveris_as_this_shell_finds_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`make demo` runs .venv/bin/liveris with the venv not activated: `liveris` alone
    would be another install's, or none."""
    mine = Path(sys.executable).parent / "liveris"
    other = tmp_path / "elsewhere" / "liveris"  # another install, first on PATH
    other.parent.mkdir()
    other.write_text("#!/bin/sh\nexit 99\n")
    other.chmod(0o755)
    monkeypatch.setenv("PATH", str(mine.parent))
    assert flight_demo.liveris_command() == "liveris"
    monkeypatch.setenv("PATH", f"{other.parent}:{mine.parent}")
    monkeypatch.chdir(mine.parent.parent.parent)  # the project, where `make demo` runs
    assert flight_demo.liveris_command() == os.path.join(mine.parent.parent.name, "bin/liveris")
    monkeypatch.setenv("PATH", "/nonexistent")
    assert flight_demo.liveris_command() == os.path.join(mine.parent.parent.name, "bin/liveris")
    monkeypatch.chdir(tmp_path)  # a folder outside the venv's: its absolute path
    assert flight_demo.liveris_command() == str(mine)
    assert subprocess.run([flight_demo.liveris_command(), "info", "--help"]).returncode == 0


def test_latest_points_to_the_newest_run_and_is_replaced_whole(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    first, second = runs / "20261216-120000", runs / "20261216-120000-2"
    first.mkdir(parents=True)
    second.mkdir()
    assert flight_demo.point_latest(first) == runs / "latest"
    assert os.readlink(runs / "latest") == first.name  # relative: the folder may move
    shutil.rmtree(first)  # a link left dangling is replaced as well
    assert flight_demo.point_latest(second) == runs / "latest"
    assert os.readlink(runs / "latest") == second.name
    assert sorted(p.name for p in runs.iterdir()) == ["20261216-120000-2", "latest"]
    # a reader of the link meanwhile always finds one of the runs, never no link
    third = runs / "20261216-120001"
    third.mkdir()
    misses, stop = [], threading.Event()

    def read() -> None:
        while not stop.is_set():
            try:
                os.readlink(runs / "latest")
            except FileNotFoundError:
                misses.append(1)

    reader = threading.Thread(target=read)
    reader.start()
    try:
        for k in range(300):
            flight_demo.point_latest(third if k % 2 else second)
    finally:
        stop.set()
        reader.join()
    assert not misses and os.readlink(runs / "latest") == third.name


@pytest.mark.parametrize("kind", ["folder", "file"])
def test_latest_never_replaces_what_is_not_a_link(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], kind: str
) -> None:
    run = tmp_path / "runs" / "20261216-120000"
    run.mkdir(parents=True)
    latest = tmp_path / "runs" / "latest"
    if kind == "folder":
        latest.mkdir()
        (latest / "mine.txt").write_text("kept")
    else:
        latest.write_text("kept")
    assert flight_demo.point_latest(run) is None
    assert not latest.is_symlink()
    assert (latest / "mine.txt" if kind == "folder" else latest).read_text() == "kept"
    assert (
        capsys.readouterr()
        .out.strip()
        .endswith("is not a link: left as it is, not pointed at 20261216-120000")
    )
    assert sorted(p.name for p in latest.parent.iterdir()) == ["20261216-120000", "latest"]


def test_a_demo_in_runs_points_latest_and_one_given_out_does_not(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    runs: list[tuple[Path, bool]] = []

    def run_demo(settings: DemoSettings, out: Path, latest: bool = False) -> int:
        runs.append((out, latest))
        return 0

    monkeypatch.setattr(flight_demo, "run_demo", run_demo)
    monkeypatch.chdir(tmp_path)
    assert main(["demo"]) == 0 and main(["demo", "--out", "elsewhere"]) == 0
    assert runs[0][1] and runs[0][0].parent == Path("runs")
    assert runs[1] == (Path("elsewhere"), False)


# --- what each process of the demo is given -------------------------------------------
class _Unstarted:
    """ProcessGroup's part the demo uses, starting nothing: what it was asked to start."""

    started: ClassVar[list[list[str]]] = []

    def __init__(self, _log_dir: Path) -> None:
        self.procs: list[object] = []

    def __enter__(self) -> _Unstarted:
        return self

    def __exit__(self, *_exc: object) -> None:
        return None

    def start(self, _name: str, *args: str) -> None:
        self.started.append(list(args))

    def wait_up(self, _session: object, _bus: object) -> None:
        return None

    def stop(self, timeout_s: float) -> dict[str, int]:
        return {}


def test_every_process_reads_the_settings_the_demo_was_given(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Each process's command line read as that process reads it (its parser, its
    --config): one [ris] for the optimizer, the driver's static fallback and the VNA
    (the driver was given the scenario alone, and solved its fallback with the paper's
    solver when the demo flew --solver exact), the predictor's horizon as typed."""
    from liveris.apps.registry import parse_args, spec_of
    from liveris.kernel.runner import prepare
    from liveris.kernel.scenarios import get_scenario

    monkeypatch.setattr(flight_demo, "ProcessGroup", _Unstarted)
    monkeypatch.setattr(_Unstarted, "started", [])
    monkeypatch.setattr(flight_demo, "status_replies", lambda *_a: type("R", (), {"one": {}}))
    monkeypatch.setattr(flight_demo, "_fly", lambda *_a: "the flight is not the test's")
    out = tmp_path / "run"
    argv = ["demo", "--scenario", "i", "--solver", "exact", "--t-pred", "auto", "--seed", "7"]
    argv += ["--duration", "12", "--hover-yaw-deg", "30", "--trajectory", "circle", "--laps", "2"]
    assert main([*argv, "--out", str(out)]) == 1
    printed = capsys.readouterr()
    assert "demo: FAILED: the flight is not the test's" in printed.err
    endpoint = printed.out.split("demo: bus ")[1].split()[0]
    read = {}
    for args in _Unstarted.started:
        spec = spec_of(args[0])
        settings, bus = prepare(spec, parse_args(args))
        read[args[0]] = settings
        assert bus.connect == (endpoint,) and bus.namespace == "demo", args
        assert bus.multicast_scouting is False and bus.mode == "peer", args
    assert list(read) == [
        *("recorder", "sim-ris", "sim-vna", "ris-driver", "optimizer", "predictor"),
        *("mav-ingest", "sim-uav"),
    ]
    ris = RisSettings(scenario="i", solver="exact")
    assert read["optimizer"].ris == read["ris-driver"].ris == read["sim-vna"].ris == ris
    assert read["optimizer"].mode == "active"
    assert read["predictor"].t_pred_s == "auto"
    assert read["sim-vna"].seed == 8
    vehicle = read["sim-uav"].vehicle_config()
    assert (vehicle.seed, vehicle.hover_s, vehicle.trajectory, vehicle.laps) == (7, 12, "circle", 2)
    assert vehicle.yaw_rad == pytest.approx(-math.pi / 6)  # NED: clockwise
    assert vehicle.target_nwu_m == get_scenario("i").ris_target_nwu_m
    assert read["sim-uav"].link == read["mav-ingest"].device == str(out / "fc.tty")
    assert read["sim-ris"].link == read["ris-driver"].device == str(out / "ris.tty")
    assert read["recorder"].out == str(out / "flight.mcap")
    # one file for every process, read with --config alone
    assert all(args[1:] == ["--config", str(out / "config.toml")] for args in _Unstarted.started)
