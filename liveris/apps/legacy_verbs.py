"""The verb not yet declared as the others are (liveris.kernel.declare.ToolSpec):
``liveris demo``, its argparse parser and its run as they were in the command line's
module; the registry adds its parser (``add_demo``) to the command line's."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from liveris.errors import UsageError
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


# --- the parsers ----------------------------------------------------------------------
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
