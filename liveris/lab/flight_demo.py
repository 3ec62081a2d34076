"""``liveris demo``: the paper's experiment flown in the simulated lab.

An embedded Zenoh router, the three simulators and the five services as separate
processes, each started with ``--config`` of the run's one ``config.toml`` (every
process's settings, written from the demo's); the optimizer's mode is switched over
``ris/mode`` by the flight plan (the paper's five phases during the hover), everything
is recorded to MCAP, the processes are stopped with SIGTERM, and the recording is
evaluated.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import json
import math
import os
import shlex
import shutil
import signal
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import zenoh

from liveris.analysis.evaluate import hover_window, load, prediction_errors, s21_summary
from liveris.analysis.provenance import ris_settings_of
from liveris.analysis.tracking import METHOD_TITLE as TRACKING_TITLE
from liveris.analysis.tracking import recording_tracking
from liveris.errors import UsageError
from liveris.kernel.config import toml_text
from liveris.kernel.declare import ServiceSpec, ToolSpec, dump, setting, table
from liveris.kernel.options import BusOptions, ZenohTable
from liveris.kernel.procs import ProcessGroup, free_port
from liveris.kernel.ris import RisSettings
from liveris.kernel.service import status_replies
from liveris.lab.sim.paths import flight_trajectory
from liveris.lab.sim.services import SimUavSettings
from liveris.lab.sim.vehicle import VehicleConfig
from schemas import keys
from services.predictor.core import DEFAULT_T_PRED_S, PredictorConfig

EXIT_FAILED = 1
# runs/latest: the newest run of `liveris demo` in runs/, a link relative to its folder
LATEST = "latest"
# The run's settings, every process's: each is started with --config of it.
CONFIG = "config.toml"
NAMESPACE = "demo"
SCHEDULES = {
    # mode per hover phase; the static flight alternates only at start and end, for sync
    "active": ("alternate", "active", "alternate", "active", "alternate"),
    "static": ("alternate", "static", "static", "static", "alternate"),
}
# sim-uav's flags of what to fly after a settling hover (docs/simulation.md, Trajectories)
TRAJECTORY_FLAGS = ("trajectory", "speed_m_s", "yaw", "laps", "waypoints", "path")
FILES = ("waypoints", "path")  # of them


@dataclass(frozen=True, slots=True, kw_only=True)
class DemoSettings:
    """What ``liveris demo`` is asked: the RIS and its solver ([ris]), the flight (its
    hover, schedule, heading and a trajectory before the hover: sim-uav's flags), the
    predictor's horizon ([predictor]), where the run goes. Checked when made: a bad
    value is one line naming its field (its flag, from the command line)."""

    ris: RisSettings = table("ris", RisSettings, flags=("scenario", "solver"))
    duration: float = setting(
        25.0, help="hover seconds, split over the schedule's phases (paper: 50)"
    )
    schedule: Literal["paper", "none"] = setting(
        "paper", help="paper: five phases alternate/active/.../alternate; none: --flight throughout"
    )
    flight: Literal["active", "static"] = setting(
        "active", help="the mode between the alternations: the predicted pose's pattern, or static"
    )
    # The heading the vehicle holds, NWU (counter-clockwise): the static pattern stays
    # solved for [ris] static_yaw_nwu_rad (0). docs/scenarios.md, Why the static
    # flight loses: a heading the static pattern was not solved for.
    hover_yaw_deg: float = setting(
        0.0,
        help="heading the vehicle holds, NWU deg; the static pattern stays solved for yaw 0",
    )
    # What the vehicle flies after a settling hover: sim-uav's own flags and checks.
    sim_uav: SimUavSettings = table("sim_uav", SimUavSettings, flags=TRAJECTORY_FLAGS)
    out: str | None = setting(None, help="output folder (default runs/<date-time>)")
    seed: int = setting(1, help="random seed of the flight (its VNA's: seed + 1)")
    predictor: PredictorConfig = table("predictor", PredictorConfig, flags=("t_pred_s",))
    offline: bool = setting(
        False, help="no processes: both cores on a synthetic hover, in this process"
    )
    # The flight plan around the hover, s (no flags: tests and benchmarks shorten it).
    ground_s: float = 3.0
    climb_s: float = 3.0
    descend_s: float = 3.0

    def __post_init__(self) -> None:
        if not 5 <= self.duration <= 3600:  # NaN too
            raise ValueError(f"duration: must be 5 to 3600 s of hover, got {self.duration}")
        if not -180 <= self.hover_yaw_deg <= 180:
            yaw = self.hover_yaw_deg
            raise ValueError(f"hover_yaw_deg: must be in [-180, 180] deg, got {yaw:g}")
        if not 0 <= self.seed < 2**62:  # the simulators take seed + 1, seed + 1000
            raise ValueError(f"seed: must be in 0..2**62-1, got {self.seed}")
        if self.out is not None and not self.out.strip():
            raise ValueError("out: an empty path (leave it out for runs/<date-time>)")
        if self.offline and self.flown():
            raise ValueError(f"sim_uav.{self.flown()[0]}: the offline demo is a hover")
        uav = self.sim_uav
        for name, path in (("out", self.out), *((f"sim_uav.{f}", getattr(uav, f)) for f in FILES)):
            try:
                (path or "").encode()
            except UnicodeEncodeError:  # a name's bytes that are no UTF-8: config.toml is text
                raise ValueError(f"{name}: not UTF-8, as the run's config.toml must be") from None
        self.vehicle()  # the flight plan's own checks

    def flown(self) -> list[str]:
        """The trajectory flags given (none: a hover)."""
        return [f for f in TRAJECTORY_FLAGS if getattr(self.sim_uav, f) is not None]

    @property
    def phases(self) -> tuple[str, ...]:
        if self.schedule == "none":
            return (self.flight,)
        return SCHEDULES[self.flight]

    @property
    def yaw_ned_rad(self) -> float:
        return -math.radians(self.hover_yaw_deg)  # NED yaw turns clockwise

    def vehicle(self) -> VehicleConfig:
        """The vehicle sim-uav flies ([sim_uav.vehicle]): the hover below the scenario's
        RIS target, the trajectory flags over it, its files by absolute path."""
        hover = VehicleConfig(
            seed=self.seed,
            ground_s=self.ground_s,
            climb_s=self.climb_s,
            hover_s=self.duration,
            descend_s=self.descend_s,
            ground_after_s=1.0,
            target_nwu_m=self.ris.preset.ris_target_nwu_m,
            yaw_rad=self.yaw_ned_rad,
        )
        v = dataclasses.replace(self.sim_uav, vehicle=hover).vehicle_config()
        files = {f: str(Path(p).resolve()) for f in FILES if (p := getattr(v, f))}
        return dataclasses.replace(v, **files)

    def airborne_s(self) -> float:
        """From the first hover to the descent: the span the schedule's phases share
        (the hover, or the settling hover, the trajectory and the hover after it)."""
        vehicle = self.vehicle()
        traj = flight_trajectory(vehicle)
        return self.duration if traj is None else vehicle.settle_s + traj.duration_s + self.duration


def flight_processes(
    settings: DemoSettings, out: Path, endpoint: str
) -> tuple[ZenohTable, list[tuple[ServiceSpec[Any], object]]]:
    """The bus of a run's processes ([zenoh]) and each process with its settings, in
    the order they start (the producers last): what its config.toml holds."""
    from liveris.lab.sim.services import SIM_RIS, SIM_UAV, SIM_VNA, SimRisSettings
    from liveris.lab.sim.vna import VnaConfig
    from services.mav_ingest.core import IngestConfig
    from services.mav_ingest.service import SPEC as MAV_INGEST
    from services.optimizer.service import SPEC as OPTIMIZER
    from services.optimizer.service import OptimizerSettings
    from services.predictor.service import SPEC as PREDICTOR
    from services.recorder.service import SPEC as RECORDER
    from services.recorder.service import RecorderConfig
    from services.ris_driver.core import DriverConfig
    from services.ris_driver.service import SPEC as RIS_DRIVER

    fc_tty, ris_tty, ris = out / "fc.tty", out / "ris.tty", settings.ris
    bus = ZenohTable(connect=(endpoint,), namespace=NAMESPACE, multicast_scouting=False)
    return bus, [
        (RECORDER, RecorderConfig(out=str(out / "flight.mcap"))),
        (SIM_RIS, SimRisSettings(link=str(ris_tty))),
        # one [ris] for the optimizer, the driver's static fallback and the VNA's room
        (SIM_VNA, VnaConfig(seed=settings.seed + 1, ris=ris)),
        (RIS_DRIVER, DriverConfig(device=str(ris_tty), ris=ris)),
        (OPTIMIZER, OptimizerSettings(ris=ris, mode="active")),
        (PREDICTOR, settings.predictor),
        (MAV_INGEST, IngestConfig(device=str(fc_tty))),
        (SIM_UAV, SimUavSettings(vehicle=settings.vehicle(), link=str(fc_tty))),
    ]


def _write_config(settings: DemoSettings, out: Path, endpoint: str) -> tuple[Path, list[str]]:
    """config.toml of the run, and the verbs of its processes in their start order."""
    bus, processes = flight_processes(settings, out, endpoint)
    doc = dump(("zenoh", bus), *((_table_of(spec), s) for spec, s in processes))
    verbs = [spec.verb for spec, _ in processes]
    path = out / CONFIG
    path.write_text(
        toml_text(
            doc,
            "The settings of every process of this demo run, each started with\n"
            f"liveris VERB --config {CONFIG} (VERB: {', '.join(verbs)})",
        )
    )
    return path, verbs


def _table_of(spec: ServiceSpec[Any]) -> str:
    if spec.table is None:  # a composite: its parts have the tables
        raise TypeError(f"{spec.verb}: no table of its own")
    return spec.table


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


class _Stops:
    """SIGTERM (a `kill`, a CI timeout) and Ctrl-C as KeyboardInterrupt, so that the
    group stops its processes (the recorder finishing the file) instead of leaving
    them running under init; held while a process starts: raised between its fork and
    its record in the group, it left that one running, never stopped."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self) -> None:
        self.starting = False
        self.held: int | None = None

    def __call__(self, signum: int, _frame: object) -> None:
        if self.starting:
            self.held = signum
            return
        raise KeyboardInterrupt(signal.Signals(signum).name)

    @contextlib.contextmanager
    def held_while_starting(self) -> Iterator[None]:
        self.starting = True
        try:
            yield
        finally:
            self.starting = False
        if self.held is not None:
            signum, self.held = self.held, None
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


def _shown_folder(out: Path, link: Path | None) -> Path:
    """The run's folder as the closing lines name it: runs/latest while that is still
    this run (a demo started since has taken it over), else its own name."""
    with contextlib.suppress(OSError):
        if link is not None and os.path.samefile(link, out):
            return link
    return out


def _new_run_folder(stamp: Path) -> Path:
    """stamp, or stamp-2, -3, ...: made here, so two demos started in the same second
    never share one."""
    try:
        stamp.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # "runs" a dangling link or a file
        raise UsageError(f"cannot make {stamp.parent} ({exc.strerror})") from None
    for path in (stamp, *(stamp.with_name(f"{stamp.name}-{k}") for k in range(2, 1000))):
        try:
            path.mkdir()
        except FileExistsError:
            continue
        except OSError as exc:
            raise UsageError(f"cannot make the run folder {path} ({exc.strerror})") from None
        return path
    raise UsageError(f"{stamp}: a thousand runs in one second already")


def _given_folder(out: Path) -> Path:
    """--out: a new folder, or an empty one. A run's folder is its own: its config.toml
    and summary.json describe its flight."""
    try:
        if out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise UsageError(f"--out {out} exists and is not an empty folder")
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # a dangling link, a file on the way, a name too long
        raise UsageError(f"--out {out}: cannot make the folder ({exc.strerror})") from None
    return out


def demo(settings: DemoSettings) -> int:
    """``liveris demo``: the flight in a run folder of its own (``--out``, or a new
    runs/<date-time> that runs/latest then points at); ``--offline`` both cores on a
    synthetic hover in this process."""
    if settings.offline:
        from liveris.lab.demo import run_offline_demo

        t_pred_s = settings.predictor.fixed_t_pred_s
        return run_offline_demo(settings.ris, settings.duration, settings.seed, t_pred_s)
    try:  # a recording to fly again is read here, before any folder or process is made
        settings.airborne_s()
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if settings.out is not None:
        return run_demo(settings, _given_folder(Path(settings.out)))
    stamp = Path("runs") / datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    return run_demo(settings, _new_run_folder(stamp), latest=True)


def run_demo(settings: DemoSettings, out: Path, latest: bool = False) -> int:
    """The flight of ``settings`` into folder ``out`` (``latest``: point <out's
    folder>/latest at it), evaluated; its exit code."""
    out.mkdir(parents=True, exist_ok=True)
    link = point_latest(out) if latest else None
    cli = liveris_command()
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    bus = BusOptions(connect=(endpoint,), namespace=NAMESPACE, multicast_scouting=False)
    config, verbs = _write_config(settings, out, endpoint)
    scenario, kind = settings.ris.preset, settings.vehicle().trajectory
    hover = f"{settings.duration:.0f} s hover"
    flown = hover if kind == "hover" else f"{kind}, then {hover}"
    print(
        f"demo: scenario ({scenario.name}) {scenario.title}, {settings.flight} flight, "
        f"{flown}, phases {'/'.join(settings.phases)}; output in {out}"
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
    recording = out / "flight.mcap"
    stops = _Stops()
    main = threading.current_thread() is threading.main_thread()
    previous = {n: signal.signal(n, stops) for n in stops.SIGNALS} if main else {}
    # The producers start last, each once its consumers have subscribed, so that the
    # recording has the flight from its first state: the flight controller, then the
    # vehicle that drives it.
    *consumers, mav_ingest, sim_uav = verbs
    try:
        with ProcessGroup(out / "logs") as group:

            def start(verb: str) -> None:
                with stops.held_while_starting():
                    group.start(verb, verb, "--config", str(config))

            session = zenoh.open(bus.zenoh_config())
            watch = _Watch(session, bus)
            for verb in consumers:
                start(verb)
            failed = group.wait_up(session, bus)
            # An --out folder used before holds flight.mcap already: the recorder then
            # writes flight-2.mcap, and says so in its status.
            st = status_replies(session, bus, 5.0, "recorder").one.get("recorder", {})
            if isinstance(st.get("out"), str):
                recording = Path(st["out"])
            if failed is None:
                start(mav_ingest)
                failed = group.wait_up(session, bus)
            if failed is None:
                start(sim_uav)
                failed = _fly(settings, group, session, bus, watch)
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
        for n, handler in previous.items():
            signal.signal(n, handler)
        router.close()
    if failed:
        print(f"demo: FAILED: {failed}", file=sys.stderr)
        return EXIT_FAILED
    flown_as = "hover" if kind == "hover" else f"hover, {kind}, hover"
    return summarize(recording, out, flown_as, _shown_folder(out, link), cli)


def _fly(
    settings: DemoSettings,
    group: ProcessGroup,
    session: zenoh.Session,
    bus: BusOptions,
    watch: _Watch,
) -> str | None:
    """Drive the modes along the flight; returns why it failed, or None."""
    deadline = time.monotonic() + 30 + settings.ground_s + settings.climb_s
    put_mode = lambda mode: session.put(bus.key("ris/mode"), mode)  # noqa: E731
    # The schedule's phases share the hover, or the settling hover, the trajectory and
    # the hover after it: the flight plan's names between climb and descent.
    airborne_s = settings.airborne_s()
    phases = settings.phases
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
            i = min(int((now - hover_t0) / (airborne_s / len(phases))), len(phases) - 1)
            if i != phase_i and watch.phase not in ("ground", "climb", "descend", "landed"):
                phase_i = i
                put_mode(phases[i])
                during = "" if watch.phase == "hover" else f" during {watch.phase}"
                print(f"demo: hover phase {i + 1}/{len(phases)}: {phases[i]}{during}")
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


DEMO = ToolSpec(
    verb="demo",
    summary="fly the paper's experiment in the simulated lab",
    description="The paper's experiment flown in the simulated lab: a router, the three "
    "simulators and the five services as processes, every one's settings in the run's "
    "config.toml, the flight recorded and evaluated (docs/simulation.md).",
    settings=DemoSettings,
    run=demo,
)
