"""``liveris demo``: the paper's experiment flown in the simulated lab.

An embedded Zenoh router, the three simulators and the five services as separate
processes; the optimizer's mode is switched over ``ris/mode`` by the flight plan
(the paper's five phases during the hover), everything is recorded to MCAP, the
processes are stopped with SIGTERM, and the recording is evaluated.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shlex
import shutil
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from liveris.analysis.evaluate import hover_window, load, prediction_errors, s21_summary
from liveris.analysis.provenance import ris_settings_of
from liveris.analysis.tracking import METHOD_TITLE as TRACKING_TITLE
from liveris.analysis.tracking import recording_tracking
from liveris.kernel.options import BusOptions
from liveris.kernel.procs import ProcessGroup, free_port
from liveris.kernel.scenarios import Scenario
from liveris.kernel.service import status_replies
from liveris.lab.sim.paths import flight_trajectory
from liveris.lab.sim.vehicle import VehicleConfig
from schemas import keys
from schemas.messages import Solver
from services.predictor.core import DEFAULT_T_PRED_S

EXIT_FAILED = 1
# runs/latest: the newest run of `liveris demo` in runs/, a link relative to its folder
LATEST = "latest"
SCHEDULES = {
    # mode per hover phase; the static flight alternates only at start and end, for sync
    "active": ("alternate", "active", "alternate", "active", "alternate"),
    "static": ("alternate", "static", "static", "static", "alternate"),
}


@dataclass(frozen=True, slots=True)
class DemoPlan:
    scenario: Scenario
    out: Path
    hover_s: float = 25.0
    flight: str = "active"  # active | static
    schedule: str = "paper"  # paper | none (active or static throughout)
    solver: Solver = "paper"
    seed: int = 1
    ground_s: float = 3.0
    climb_s: float = 3.0
    descend_s: float = 3.0
    t_pred: str = str(DEFAULT_T_PRED_S)  # or "auto"
    # What the vehicle flies after a settling hover (VehicleConfig's fields of the same
    # names; docs/simulation.md, Trajectories): (("trajectory", "figure8"), ...)
    trajectory: tuple[tuple[str, Any], ...] = ()
    # The heading the vehicle holds, NWU (counter-clockwise): the static pattern stays
    # solved for [ris] static_yaw_nwu_rad (0). docs/scenarios.md, Why the static
    # flight loses: a heading the static pattern was not solved for.
    hover_yaw_nwu_deg: float = 0.0
    # Point <out's folder>/latest at out: a run in runs/, not one given with --out
    latest: bool = False

    @property
    def phases(self) -> tuple[str, ...]:
        if self.schedule == "none":
            return (self.flight,)
        return SCHEDULES[self.flight]

    def vehicle(self) -> VehicleConfig:
        """The vehicle sim-uav flies (sim.toml's table)."""
        return VehicleConfig(
            seed=self.seed,
            ground_s=self.ground_s,
            climb_s=self.climb_s,
            hover_s=self.hover_s,
            descend_s=self.descend_s,
            ground_after_s=1.0,
            target_nwu_m=self.scenario.ris_target_nwu_m,
            yaw_rad=self.yaw_ned_rad,
            **dict(self.trajectory),
        )

    @property
    def yaw_ned_rad(self) -> float:
        return -math.radians(self.hover_yaw_nwu_deg)  # NED yaw turns clockwise

    def airborne_s(self) -> float:
        """From the first hover to the descent: the span the schedule's phases share
        (the hover, or the settling hover, the trajectory and the hover after it)."""
        vehicle = self.vehicle()
        traj = flight_trajectory(vehicle)
        return self.hover_s if traj is None else vehicle.settle_s + traj.duration_s + self.hover_s


def _toml_value(v: Any) -> str:
    return json.dumps(v) if isinstance(v, str) else repr(v)


def _write_sim_config(plan: DemoPlan) -> Path:
    path = plan.out / "sim.toml"
    t = plan.scenario.ris_target_nwu_m
    path.write_text(
        "# Simulated flight of this demo run (liveris sim-uav --config)\n"
        "[sim_uav.vehicle]\n"
        f"seed = {plan.seed}\nground_s = {plan.ground_s}\nclimb_s = {plan.climb_s}\n"
        f"hover_s = {plan.hover_s}\ndescend_s = {plan.descend_s}\nground_after_s = 1.0\n"
        f"target_nwu_m = [{t[0]}, {t[1]}, {t[2]}]\nyaw_rad = {plan.yaw_ned_rad!r}\n"
        + "".join(f"{k} = {_toml_value(v)}\n" for k, v in plan.trajectory)
    )
    return path


class _Watch:
    """Follows the flight from the bus: sim phases, patterns latched, S21."""

    def __init__(self, session: zenoh.Session, bus: BusOptions) -> None:
        self.phase = ""
        self.phase_changed = threading.Event()
        self.latched = 0
        self.s21_db: float | None = None
        self._subs = [
            session.declare_subscriber(bus.key(keys.SIM_PHASE), self._on_phase),
            session.declare_subscriber(bus.key("ris/latched"), self._on_latched),
            session.declare_subscriber(bus.key("vna/s21"), self._on_s21),
        ]

    def _on_phase(self, s: zenoh.Sample) -> None:
        self.phase = json.loads(s.payload.to_bytes())["phase"]
        self.phase_changed.set()

    def _on_latched(self, _s: zenoh.Sample) -> None:
        self.latched += 1

    def _on_s21(self, s: zenoh.Sample) -> None:
        self.s21_db = json.loads(s.payload.to_bytes())["s21_db"]

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


def _interrupted(signum: int, _frame: object) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)


def liveris_command() -> str:
    """``liveris`` as this shell runs the one running now: its name where PATH finds this
    very one, else its path (``.venv/bin/liveris`` after ``make demo``, whose venv is not
    activated). Every command the demo prints starts with it, and runs as printed."""
    mine = Path(sys.executable).parent / "liveris"  # pip puts it beside the interpreter
    if not mine.is_file():  # a checkout run as `python -m liveris`, nothing installed
        return f"{shlex.quote(sys.executable)} -m liveris"
    found = shutil.which("liveris")
    with contextlib.suppress(OSError):
        if found and os.path.samefile(found, mine):
            return "liveris"
    shown = os.path.relpath(mine)
    return shlex.quote(str(mine) if shown.startswith("..") else shown)


def point_latest(run: Path) -> Path | None:
    """``latest`` beside ``run``, a link to its name (relative: the folder may move),
    replaced atomically: a new link is renamed over the old one, so a reader finds the
    run before or this one, never nothing. A file or a folder that has the name is never
    replaced: one line says so, and None."""
    link = run.parent / LATEST
    if link.exists() and not link.is_symlink():
        print(f"demo: {link} is not a link: left as it is, not pointed at {run.name}")
        return None
    new = run.parent / f".{LATEST}.{os.getpid()}"
    try:
        with contextlib.suppress(FileNotFoundError):
            new.unlink()  # left by a demo of this pid killed here
        new.symlink_to(run.name)
        os.replace(new, link)  # rename(2): atomic, and fails on a folder
    except OSError as exc:
        with contextlib.suppress(OSError):
            new.unlink()
        print(f"demo: cannot point {link} at {run.name}: {exc.strerror or exc}")
        return None
    return link


def _shown_folder(plan: DemoPlan, link: Path | None) -> Path:
    """The run's folder as the closing lines name it: runs/latest while that is still
    this run (a demo started since has taken it over), else its own name."""
    with contextlib.suppress(OSError):
        if link is not None and os.path.samefile(link, plan.out):
            return link
    return plan.out


def run_demo(plan: DemoPlan) -> int:
    plan.out.mkdir(parents=True, exist_ok=True)
    link = point_latest(plan.out) if plan.latest else None
    cli = liveris_command()
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    bus = BusOptions(connect=(endpoint,), namespace="demo", multicast_scouting=False)
    common = ["--connect", endpoint, "--namespace", "demo", "--no-multicast-scouting"]
    fc_tty, ris_tty = plan.out / "fc.tty", plan.out / "ris.tty"
    sim_cfg = _write_sim_config(plan)
    name = plan.scenario.name
    kind = dict(plan.trajectory).get("trajectory", "hover")
    flown = (
        f"{plan.hover_s:.0f} s hover"
        if kind == "hover"
        else f"{kind}, then {plan.hover_s:.0f} s hover"
    )
    print(
        f"demo: scenario ({name}) {plan.scenario.title}, {plan.flight} flight, "
        f"{flown}, phases {'/'.join(plan.phases)}; output in {plan.out}"
        + (f" ({link})" if link is not None else "")
    )
    router = zenoh.open(
        BusOptions(listen=(endpoint,), mode="router", multicast_scouting=False).zenoh_config()
    )
    # Where to attach during the flight (liveris status, echo, view; zenoh-cli): the
    # port is a free one, and every key is under the namespace.
    print(
        f"demo: bus {endpoint} namespace {bus.namespace} (attach: {cli} status "
        f"--connect {endpoint} --namespace {bus.namespace} --watch)",
        flush=True,
    )
    print(
        f"demo: to watch in Foxglove: {cli} view --connect {endpoint} --namespace "
        f"{bus.namespace}, then ws://127.0.0.1:8765 with the layout deploy/foxglove/liveris.json",
        flush=True,
    )
    failed: str | None = None
    recording = plan.out / "flight.mcap"
    # SIGTERM (a `kill`, a CI timeout) as Ctrl-C: the group below stops its processes
    # (the recorder finishing the file) instead of leaving them running under init.
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _interrupted) if main else None
    try:
        with ProcessGroup(plan.out / "logs") as group:
            session = zenoh.open(bus.zenoh_config())
            watch = _Watch(session, bus)
            group.start("recorder", "recorder", "--out", str(plan.out / "flight.mcap"), *common)
            group.start("sim-ris", "sim-ris", "--link", str(ris_tty), *common)
            group.start(
                "sim-vna", "sim-vna", "--scenario", name, "--seed", str(plan.seed + 1), *common
            )
            group.start(
                "ris-driver", "ris-driver", "--device", str(ris_tty), "--scenario", name, *common
            )
            group.start(
                "optimizer",
                "optimizer",
                "--scenario",
                name,
                "--solver",
                plan.solver,
                "--ris-mode",
                "active",
                *common,
            )
            group.start("predictor", "predictor", "--t-pred", plan.t_pred, *common)
            # Each producer starts once its consumers have subscribed, so the recording
            # has the flight from its first state.
            failed = group.wait_up(session, bus)
            # An --out folder used before holds flight.mcap already: the recorder then
            # writes flight-2.mcap, and says so in its status.
            st = status_replies(session, bus, 5.0, "recorder").one.get("recorder", {})
            if isinstance(st.get("out"), str):
                recording = Path(st["out"])
            if failed is None:
                group.start("mav-ingest", "mav-ingest", "--device", str(fc_tty), *common)
                failed = group.wait_up(session, bus)
            if failed is None:
                group.start(
                    "sim-uav", "sim-uav", "--config", str(sim_cfg), "--link", str(fc_tty), *common
                )
                failed = _fly(plan, group, session, bus, watch)
            watch.close()
            session.close()
            codes = group.stop(timeout_s=10)
            bad = {n: c for n, c in codes.items() if c != 0}
            if bad and failed is None:
                failed = f"processes did not stop cleanly: {bad}"
            if failed:
                for p in group.procs:
                    print(f"--- {p.name} (log {p.log_path})\n{p.log_tail(8)}", file=sys.stderr)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        router.close()
    if failed:
        print(f"demo: FAILED: {failed}", file=sys.stderr)
        return EXIT_FAILED
    flown_as = "hover" if kind == "hover" else f"hover, {kind}, hover"
    return summarize(recording, plan.out, flown_as, _shown_folder(plan, link), cli)


def _fly(
    plan: DemoPlan, group: ProcessGroup, session: zenoh.Session, bus: BusOptions, watch: _Watch
) -> str | None:
    """Drive the modes along the flight; returns why it failed, or None."""
    deadline = time.monotonic() + 30 + plan.ground_s + plan.climb_s
    put_mode = lambda mode: session.put(bus.key("ris/mode"), mode)  # noqa: E731
    # The schedule's phases share the hover, or the settling hover, the trajectory and
    # the hover after it: the flight plan's names between climb and descent.
    airborne_s = plan.airborne_s()
    hover_t0: float | None = None
    phase_i = -1
    last_print = 0.0
    while True:
        dead = group.dead()
        if dead:
            return f"{', '.join(p.name for p in dead)} died"
        now = time.monotonic()
        if watch.phase == "hover" and hover_t0 is None:
            hover_t0 = now
        if hover_t0 is not None:
            i = min(int((now - hover_t0) / (airborne_s / len(plan.phases))), len(plan.phases) - 1)
            if i != phase_i and watch.phase not in ("ground", "climb", "descend", "landed"):
                phase_i = i
                put_mode(plan.phases[i])
                during = "" if watch.phase == "hover" else f" during {watch.phase}"
                print(f"demo: hover phase {i + 1}/{len(plan.phases)}: {plan.phases[i]}{during}")
        elif now > deadline:
            return "the simulated vehicle never reached the hover"
        if watch.phase in ("descend", "landed") and phase_i >= 0:
            put_mode("active")
        if watch.phase == "landed":
            time.sleep(1.0)
            break
        if now - last_print >= 2.0:
            last_print = now
            s21 = f"{watch.s21_db:.1f} dB" if watch.s21_db is not None else "-"
            print(
                f"demo: {watch.phase or 'starting':8s} patterns on the board {watch.latched:5d}"
                f"   S21 {s21}",
                flush=True,
            )
        watch.phase_changed.wait(0.1)
        watch.phase_changed.clear()
    if watch.latched == 0:
        return "the RIS board received no patterns"
    return None


def summarize(
    mcap_path: Path,
    out_dir: Path,
    flown: str = "hover",
    shown: Path | None = None,
    cli: str = "liveris",
) -> int:
    """The demo's figures over the window from the first hover to the descent
    (``flown`` names what it holds); the closing lines name the run's folder as
    ``shown`` (runs/latest) and the command as ``cli`` (liveris_command)."""
    rec = load(mcap_path)
    window = hover_window(rec)
    if window is None:
        print("demo: FAILED: the recording holds no hover", file=sys.stderr)
        return EXIT_FAILED
    pred = prediction_errors(rec, window)
    s21 = s21_summary(rec, window)
    ris, _ = ris_settings_of(rec.provenance)
    span = (rec.states[0].t_ref_ns, rec.states[-1].t_ref_ns)
    track = recording_tracking(rec, ris, DEFAULT_T_PRED_S, span)
    summary = {
        "recording": str(mcap_path),
        "prediction": pred,
        "s21": s21,
        "tracking": track["summary"] if track else None,
        "topics": rec.counts,
        "skipped": rec.skipped,
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(
        f"\nrecorded {sum(rec.counts.values())} messages on {len(rec.counts)} topics "
        f"into {mcap_path}"
    )
    if rec.skipped:
        print(
            "skipped malformed samples: "
            + ", ".join(f"{t} {n} ({rec.skip_reasons[t]})" for t, n in sorted(rec.skipped.items()))
        )
    print(f"\nRIS position prediction error vs motion capture ({flown})")
    for method in ("forward", "last_ekf"):
        p = pred.get(method)
        if p:
            print(
                f"  {method:9s} avg {p['pos_err_avg_cm']:.2f} cm  max {p['pos_err_max_cm']:.2f}"
                f" cm   roll/pitch/yaw avg {p['roll_err_avg_rad']:.4f} "
                f"{p['pitch_err_avg_rad']:.4f} {p['yaw_err_avg_rad']:.4f} rad"
            )
    if "forward" in pred and "last_ekf" in pred:
        ratio = pred["last_ekf"]["pos_err_avg_cm"] / pred["forward"]["pos_err_avg_cm"]
        print(f"  last EKF / forward: {ratio:.2f}")

    def db(x: object) -> str:
        return f"{x:.2f} dB" if isinstance(x, float) else "-"

    print(f"\nS21 at the carrier ({flown})")
    levels = [
        ("active", s21["active_avg_db"]),
        ("static", s21["static_avg_db"]),
        ("off", s21["off_avg_db"]),
    ]
    print("  " + "   ".join(f"{name} {db(v)}" for name, v in levels if v is not None))
    print(
        f"  gain of optimal over off in alternation: avg {db(s21['gain_avg_db'])}  "
        f"max {db(s21['gain_max_db'])}"
    )
    if track:
        _print_tracking(track["summary"])
    where = shown or out_dir
    q = lambda path: shlex.quote(str(path))  # noqa: E731 - a path with a space, as typed
    print(f"\nsummary: {where / 'summary.json'}")
    print(f"the full report: {cli} eval {q(where / mcap_path.name)} --out {q(where / 'report')}")
    print(f"what it holds:   {cli} info {q(where / mcap_path.name)}")
    return 0


def _print_tracking(summary: dict) -> None:
    """Mean tracking loss per flight phase (docs/tracking.md) of the methods compared."""
    methods = [m for m in ("forward", "last_ekf", "static") if m in summary]
    print("\ntracking loss at the true pose, mean dB per phase (docs/tracking.md)")
    print("  " + f"{'phase':12s}" + "".join(f"{TRACKING_TITLE[m]:>22s}" for m in methods))
    for phase in summary[methods[0]]:
        cells = []
        for m in methods:
            v = summary[m].get(phase, {}).get("mean_db")
            cells.append(f"{v:22.3f}" if v is not None else f"{'-':>22s}")
        print("  " + f"{phase:12s}" + "".join(cells))
