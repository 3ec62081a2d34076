"""The verbs not yet declared as the others are (liveris.kernel.declare.ToolSpec):
``liveris eval``, ``liveris import`` and ``liveris demo``, their argparse parsers and
their runs as they were in the command line's module; the registry adds their parsers
(``add_eval``, ``add_import``, ``add_demo``) to the command line's."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from liveris.errors import RunError, UsageError
from liveris.kernel.config import exists, is_file, make_folder
from liveris.kernel.declare import flag_of, flags_of, from_args

if TYPE_CHECKING:
    from services.predictor.core import PredictorConfig


def finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite: {text!r}")
    return value


def _predictor_config(args: argparse.Namespace, auto: bool = False) -> PredictorConfig:
    """The predictor's settings of a command (--t-pred, --method), checked as the
    predictor checks them; ``auto`` only where a driver measures delays."""
    from services.predictor.core import PredictorConfig

    config = from_args(PredictorConfig, "predictor", args)
    if config.auto and not auto:
        raise UsageError("--t-pred auto needs a driver's measured delays: give seconds")
    return config


# --- demo -----------------------------------------------------------------------------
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


def cmd_demo(args: argparse.Namespace) -> int:
    from liveris.kernel.ris import RisSettings

    # Checked here, before any process starts (a bad one was "predictor died").
    ris = from_args(RisSettings, "ris", args)
    predictor = _predictor_config(args, auto=True)
    if not 5 <= args.duration <= 3600:
        raise UsageError(f"--duration must be 5 to 3600 s of hover, got {args.duration}")
    if not 0 <= args.seed < 2**62:  # the simulators take seed + 1, seed + 1000
        raise UsageError(f"--seed must be in 0..2**62-1, got {args.seed}")
    flown = _demo_trajectory(args)
    if args.offline:
        from liveris.lab.demo import run_offline_demo

        if flown:
            raise UsageError(f"--{flown[0][0].replace('_', '-')}: the offline demo is a hover")

        return run_offline_demo(ris, args.duration, args.seed, predictor.fixed_t_pred_s)
    import datetime

    from liveris.lab.flight_demo import DemoPlan, run_demo

    if args.out is not None and not args.out.strip():
        raise UsageError("--out: an empty path (leave it out for runs/<date-time>)")
    if args.out:
        out = Path(args.out)
        try:
            if out.exists() and (not out.is_dir() or any(out.iterdir())):
                # A run's folder is its own: its sim.toml and summary.json describe its
                # flight
                raise UsageError(f"--out {out} exists and is not an empty folder")
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:  # a dangling link, a file on the way, a name too long
            raise UsageError(f"--out {out}: cannot make the folder ({exc.strerror})") from None
    else:
        out = _new_run_folder(Path("runs") / datetime.datetime.now().strftime("%Y%m%d-%H%M%S"))
    plan = DemoPlan(
        scenario=ris.preset,
        out=out,
        hover_s=args.duration,
        flight=args.flight,
        schedule=args.schedule,
        solver=ris.solver,
        seed=args.seed,
        t_pred=str(predictor.t_pred_s),
        trajectory=flown,
        hover_yaw_nwu_deg=args.hover_yaw_deg,
        latest=not args.out,  # runs/latest: the newest of runs/<date-time>
    )
    try:  # a recording to fly again is read here, before any process starts
        plan.airborne_s()
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return run_demo(plan)


def _hover_yaw_deg(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of degrees, got {text!r}") from None
    if not -180 <= v <= 180:
        raise argparse.ArgumentTypeError(f"must be in [-180, 180] deg, got {v:g}")
    return v


DEMO_TRAJECTORY_FLAGS = ("trajectory", "speed_m_s", "yaw", "laps", "waypoints", "path")


def _demo_trajectory(args: argparse.Namespace) -> tuple[tuple[str, Any], ...]:
    """The demo's trajectory flags as sim-uav's vehicle fields, checked as sim-uav
    checks them (one line naming the flag)."""
    given = {k: getattr(args, k) for k in DEMO_TRAJECTORY_FLAGS if hasattr(args, k)}
    if not given:
        return ()
    from liveris.kernel.config import ConfigError
    from liveris.lab.sim.services import SimUavSettings

    try:
        vehicle = from_args(SimUavSettings, "sim_uav", args).vehicle_config()
    except ConfigError as exc:
        raise UsageError(str(exc).removeprefix("sim_uav.")) from None
    fields = ("trajectory", "speed_m_s", "yaw_mode", "laps", "waypoints", "path")
    out = [(f, getattr(vehicle, f)) for f in fields]
    return tuple(
        (f, str(Path(v).resolve()) if f in ("waypoints", "path") else v)
        for f, v in out
        if v is not None
    )


def cmd_eval(args: argparse.Namespace) -> int:
    paths = [Path(f) for f in args.files]
    if len(paths) > 2:  # the report compares two; a third was dropped from --json
        raise UsageError(f"one flight, or two to compare; got {len(paths)} files")
    from liveris.analysis.figures import need_matplotlib, parse_figure_formats

    try:
        formats = parse_figure_formats(args.figure_formats)
    except ValueError as exc:
        raise UsageError(f"--figure-formats: {exc}") from None
    if args.out and not args.no_figures:  # drawn only into --out: the `analysis` extra
        need_matplotlib()
    for p in paths:
        if not is_file(p):
            raise UsageError(f"no such file: {p}")
    out = make_folder(args.out) if args.out else None
    if args.foxglove is not None:
        _foxglove_target(args.foxglove, paths)
    if args.foxglove is not None:  # first: it needs no more of a flight than a reader
        _write_foxglove(paths[0], Path(args.foxglove))
    try:
        return _run_eval(args, paths, out, formats)
    except BrokenPipeError:  # stdout's reader went away: not --out's fault
        raise
    except OSError as exc:  # writing the report or a figure: a folder in the way, a full disk
        raise RunError(f"cannot write in --out {out}: {exc.strerror}: {exc.filename}") from None


def _foxglove_target(target: str, paths: list[Path]) -> None:
    """Checked before the evaluation runs: a mistake here is said at once."""
    if len(paths) != 1:
        raise UsageError(f"--foxglove: one flight at a time, got {len(paths)}")
    dst = Path(target)
    if dst.exists() or dst.is_symlink():
        raise UsageError(f"--foxglove {dst}: exists (nothing is ever overwritten)")
    if dst.resolve() == paths[0].resolve():
        raise UsageError(f"--foxglove {dst}: is the recording itself")


def _write_foxglove(src: Path, dst: Path) -> None:
    from liveris.analysis.foxglove_file import write_foxglove
    from liveris.kernel.mcap_io import RecordingError

    try:
        d = write_foxglove(src, dst)
    except FileExistsError:
        raise UsageError(f"--foxglove {dst}: exists (nothing is ever overwritten)") from None
    except RecordingError as exc:
        raise RunError(str(exc)) from None
    except OSError as exc:  # a full disk, a folder in the way: the half-written copy is gone
        raise RunError(f"--foxglove {dst}: cannot write: {exc.strerror}") from None
    print(
        f"foxglove: {d.path} ({d.copied} messages of the recording, {d.drawn} drawn; open "
        f"with the layout deploy/foxglove/liveris.json)",
        file=sys.stderr,
    )
    if d.undrawn:
        print(f"foxglove: {d.undrawn} messages did not decode: copied, not drawn", file=sys.stderr)
    if d.note:
        print(f"foxglove: {d.note}", file=sys.stderr)


def _run_eval(
    args: argparse.Namespace, paths: list[Path], out: Path | None, formats: tuple[str, ...]
) -> int:
    from liveris.analysis.report import EvalSettings, run_eval

    settings = EvalSettings(
        files=tuple(paths),
        out=out,
        as_json=args.json,
        window=args.window,
        skip_start_s=args.skip_start_s,
        skip_end_s=args.skip_end_s,
        t_pred_s=_predictor_config(args).fixed_t_pred_s,
        figures=not args.no_figures,
        figure_formats=formats,
    )
    return run_eval(settings)


def cmd_import(args: argparse.Namespace) -> int:
    import dataclasses

    from liveris.analysis.importer import ImportSettings, build, in_flags, write
    from liveris.analysis.sources import SourceFormatError
    from liveris.kernel.progress import PhaseProgress

    try:
        settings = ImportSettings(
            **{f.name: getattr(args, f.name) for f in dataclasses.fields(ImportSettings)}
        )
    except ValueError as exc:
        raise UsageError(in_flags(str(exc))) from None
    if exists(args.output):  # before the sources are read: they may take a while
        raise UsageError(f"-o {args.output} exists: refusing to overwrite it")
    with PhaseProgress() as progress:  # wiped if an error ends the import
        try:
            imp = build(settings, progress)
        except SourceFormatError as exc:
            raise UsageError(str(exc)) from None
        try:
            counts = write(imp, args.output, settings.sources(), progress)
        except FileExistsError:
            raise UsageError(f"-o {args.output} exists: refusing to overwrite it") from None
        except OSError as exc:
            raise RunError(f"cannot write {args.output}: {exc}") from None
        progress.finish()
    for warning in imp.warnings:
        print(f"liveris import: warning: {warning}", file=sys.stderr)
    print(f"wrote {args.output}: " + ", ".join(f"{t} {n}" for t, n in counts.items()))
    for name, value in imp.offsets_ms.items():
        how = ""
        if name == "fc" and (a := imp.fc_alignment):
            how = f" (from {a['fc_alignment']}"
            if "fc_alignment_uncertainty_ms" in a:
                how += f", +/- {a['fc_alignment_uncertainty_ms']} ms"
            how += ")"
        print(f"  clock offset {name}: {value:+.3f} ms{how}")
    return 0


# --- the parsers ----------------------------------------------------------------------
def add_eval(sub: Any) -> None:
    from liveris.kernel.config import seconds
    from services.predictor.core import PredictorConfig

    t_pred = flag_of(PredictorConfig, "t_pred_s", "predictor")

    about = "the paper's tables and figures from a recording"
    p = sub.add_parser("eval", help=about, description=about)
    p.add_argument("files", nargs="+", metavar="FLIGHT.mcap", help="one flight, or two to compare")
    p.add_argument("--out", help="folder for report.md, results.json and the figures")
    p.add_argument("--json", action="store_true", help="print the tables as one JSON object")
    p.add_argument(
        "--window",
        choices=("auto", "trim"),
        default="auto",
        help="auto: a simulated flight's hover, else trim; trim: skip start/end",
    )
    p.add_argument(
        "--skip-start-s", type=seconds, default=10.0, help="take-off excluded (paper: 10 s)"
    )
    p.add_argument("--skip-end-s", type=seconds, default=10.0, help="landing excluded")
    t_pred.add_to(p)  # the horizon of the recomputed method
    p.add_argument("--no-figures", action="store_true")
    p.add_argument(
        "--figure-formats",
        default="png,pdf",
        metavar="FMT[,FMT]",
        help="each figure in these formats: png (300 dpi), pdf, svg (default png,pdf)",
    )
    p.add_argument(
        "--foxglove",
        metavar="OUT.mcap",
        help="also write the flight with what liveris view draws, for Foxglove (a new file)",
    )
    p.set_defaults(func=cmd_eval)


def add_import(sub: Any) -> None:
    about = "a recording from lab data (.bin, mocap, VNA, RIS log)"
    p = sub.add_parser("import", help=about, description=about)
    p.add_argument("--bin", help="ArduPilot DataFlash log (XKF1/NKF1 and IMU)")
    p.add_argument("--mcs", help="motion-capture CSV (Vicon Tracker or generic)")
    p.add_argument(
        "--mcs-tracks",
        choices=("body", "ris"),
        default="body",
        help="what the mocap tracked: the body origin (lever arm applied) or the RIS",
    )
    p.add_argument("--vna", nargs="+", help="VNA CSV, or Touchstone .s2p sweeps")
    p.add_argument(
        "--vna-period-s",
        type=finite_float,
        default=0.02,
        help="sweep period for .s2p files without a time comment",
    )
    p.add_argument("--ris-log", help="the RIS controller's applied patterns (CSV t_s,hex)")
    p.add_argument(
        "--ris-elements",
        type=int,
        default=120,
        help="elements of the RIS in --ris-log: its patterns have one hex digit per 4",
    )
    p.add_argument(
        "--mcs-offset-s",
        type=finite_float,
        default=0.0,
        help="mocap clock minus RIS-log clock, when both are given",
    )
    p.add_argument(
        "--vna-offset-s",
        type=finite_float,
        default=0.0,
        help="VNA clock offset when there is no RIS log to align on",
    )
    p.add_argument(
        "--fc-offset-s",
        type=finite_float,
        default=None,
        help="flight-controller clock offset (default: found from mocap, see --fc-align)",
    )
    p.add_argument(
        "--fc-align",
        choices=("rates", "position"),
        default="rates",
        help="how the flight controller's clock is found from mocap: the gyro against the "
        "mocap's attitude rates (unbiased), or positions (absorbs the EKF's lag)",
    )
    p.add_argument(
        "--gyro-filter-hz",
        type=finite_float,
        default=None,
        help="the flight controller's gyro low-pass (default: the log's INS_GYRO_FILTER, "
        "else 20 Hz); applied to the mocap rates too, so the two have the same phase",
    )
    p.add_argument("-o", "--output", required=True, help="the MCAP file to write")
    p.set_defaults(func=cmd_import)


def add_demo(sub: Any) -> None:
    from liveris.kernel.ris import RisSettings
    from services.predictor.core import PredictorConfig

    t_pred = flag_of(PredictorConfig, "t_pred_s", "predictor")
    ris_flags = {f.option: f for f in flags_of(RisSettings, "ris")}

    about = "fly the paper's experiment in the simulated lab"
    p = sub.add_parser("demo", help=about, description=about)
    ris_flags["--scenario"].add_to(p)
    p.add_argument(
        "--duration",
        type=finite_float,
        default=25.0,
        help="hover seconds, split over the schedule's phases (paper: 50)",
    )
    p.add_argument(
        "--schedule",
        choices=("paper", "none"),
        default="paper",
        help="paper: five phases alternate/active/.../alternate",
    )
    p.add_argument("--flight", choices=("active", "static"), default="active")
    p.add_argument(
        "--hover-yaw-deg",
        type=_hover_yaw_deg,
        default=0.0,
        help="heading the vehicle holds, NWU deg; the static pattern stays solved for "
        "yaw 0 (default 0)",
    )
    _add_demo_trajectory_flags(p)
    ris_flags["--solver"].add_to(p)
    p.add_argument("--out", help="output folder (default runs/<date-time>)")
    p.add_argument("--seed", type=int, default=1)
    t_pred.add_to(p)
    p.add_argument(
        "--offline",
        action="store_true",
        help="no processes: both cores on a synthetic hover, in this process",
    )
    p.set_defaults(func=cmd_demo)


def _add_demo_trajectory_flags(p: argparse.ArgumentParser) -> None:
    """sim-uav's trajectory flags (docs/simulation.md, Trajectories), without loading
    the simulator to build the parser."""
    from liveris.lab.sim.trajectory import TRAJECTORIES

    s = argparse.SUPPRESS
    p.add_argument(
        "--trajectory",
        choices=TRAJECTORIES,
        default=s,
        help="after a settling hover, before the hover (default hover)",
    )
    p.add_argument("--speed-m-s", type=finite_float, default=s, help="0.2 to 2 (default 0.5)")
    p.add_argument("--yaw", choices=("fixed", "travel"), default=s, help="(default fixed)")
    p.add_argument("--laps", type=int, default=s, help="of the trajectory (default 1)")
    p.add_argument("--waypoints", metavar="FILE", default=s, help="CSV or TOML of waypoints")
    p.add_argument("--path", metavar="FILE", default=s, help="a .mcap or .bin to fly again")
