"""The ``liveris`` command: the services of the registry (each started by
liveris.kernel.runner from its declaration) and the one-shot tools. Failures become
exit codes in one place, liveris.kernel.runner.guarded: a LiverisError is one line
(exit 2, or 1 for a run that failed), anything else a traceback."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from liveris.apps.registry import SERVICES, spec_of
from liveris.errors import RunError, UsageError
from liveris.kernel.config import exists, file_in_the_way, is_file
from liveris.kernel.declare import flag_of, flags_of, from_args
from liveris.kernel.runner import EXIT_INTERRUPTED, add_service_arguments, guarded, run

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


def _folder(path: str, flag: str = "--out") -> Path:
    """An output folder, made if missing: a file there, or a path that cannot be one, is
    one line before anything is computed."""
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"{flag} {out}: cannot make the folder ({exc.strerror or exc})") from None
    return out


def _print_json(obj: object) -> None:
    print(json.dumps(obj, allow_nan=False))


# --- solve ----------------------------------------------------------------------------
def cmd_solve(args: argparse.Namespace) -> int:
    import numpy as np

    from liveris.kernel.ris import SOLVERS, ChannelModel, RisSettings, bits_to_str
    from schemas.messages import bits_to_hex

    ris = from_args(RisSettings, "ris", args)
    scenario, geometry = ris.preset, ris.geometry
    x, y, z, roll, pitch, yaw = args.ris_pose
    with np.errstate(all="ignore"):  # a pose 1e308 m away: said below, not warned
        h = ChannelModel(geometry, ris.link()).cascaded((x, y, z), (roll, pitch, yaw))
    if not np.isfinite(h).all() or not h.any():
        raise UsageError("--ris-pose: no channel at that pose (too far, or on an antenna)")
    sol = SOLVERS[ris.solver](h, geometry.amplitude_180)
    bits = bits_to_str(sol.bits)
    out = {
        "scenario": scenario.name,
        "solver": ris.solver,
        "bits": bits,
        "hex": bits_to_hex(bits),
        "h_eff_db": sol.h_eff_db,
        "c_rad": sol.c_rad,
        "h_eff_off_db": 20 * math.log10(abs(h.sum())),
        "n_elements": geometry.n_elements,
    }
    if args.json:
        _print_json(out)
    else:
        print(f"scenario ({scenario.name}) {scenario.title}, solver {ris.solver}")
        print(f"  pattern  !0x{out['hex']}")
        print(f"  |h_eff|  {sol.h_eff_db:.2f} dB   (off-state {out['h_eff_off_db']:.2f} dB)")
        print(f"  C        {sol.c_rad:.4f} rad")
    return 0


# --- propagate ------------------------------------------------------------------------
# Far past any UavState (the schema refuses one over 4096 bytes), and a bounded read.
MAX_STATE_FILE_BYTES = 1 << 16


def cmd_propagate(args: argparse.Namespace) -> int:
    from schemas import SchemaError, UavState
    from services.predictor.core import propagate

    config = _predictor_config(args)

    try:
        with open(args.state, "rb") as f:  # no more than a state can be: not /dev/zero
            payload = f.read(MAX_STATE_FILE_BYTES + 1)
    except OSError as exc:
        raise UsageError(f"cannot read --state {args.state}: {exc.strerror}") from None
    try:
        state = UavState.decode(payload)
    except SchemaError as exc:
        raise UsageError(f"{args.state}: {exc}") from None
    except RecursionError:  # until Message.decode turns deep nesting into SchemaError
        raise UsageError(f"{args.state}: UavState: nested too deep") from None
    t_pred_s = config.fixed_t_pred_s
    pose = propagate(state, t_pred_s, config.method)
    if args.json:
        print(pose.encode().decode())
    else:
        print(f"RIS pose at t + {t_pred_s * 1e3:.1f} ms ({config.method}), seq {pose.seq}")
        print("  position NWU  [{:.4f}, {:.4f}, {:.4f}] m".format(*pose.position_nwu_m))
        print("  attitude NWU  [{:.5f}, {:.5f}, {:.5f}] rad".format(*pose.attitude_nwu_rad))
        print("  position NED  [{:.4f}, {:.4f}, {:.4f}] m".format(*pose.position_ned_m))
        print("  attitude NED  [{:.5f}, {:.5f}, {:.5f}] rad".format(*pose.attitude_ned_rad))
    return 0


def _predictor_config(args: argparse.Namespace, auto: bool = False) -> PredictorConfig:
    """The predictor's settings of a command (--t-pred, --method), checked as the
    predictor checks them; ``auto`` only where a driver measures delays."""
    from services.predictor.core import PredictorConfig

    config = from_args(PredictorConfig, "predictor", args)
    if config.auto and not auto:
        raise UsageError("--t-pred auto needs a driver's measured delays: give seconds")
    return config


# --- schema ---------------------------------------------------------------------------
def cmd_schema(args: argparse.Namespace) -> int:
    from schemas import ALL_MESSAGES

    by_name = {m.__name__: m for m in ALL_MESSAGES}
    names = list(by_name) if args.name is None else [args.name]
    for name in names:
        if name not in by_name:
            raise UsageError(f"unknown message {name!r} (known: {', '.join(by_name)})")
    if args.out:
        out = _folder(args.out)
        for name in names:
            try:
                (out / f"{name}.schema.json").write_text(
                    json.dumps(by_name[name].json_schema(), indent=2) + "\n"
                )
            except OSError as exc:  # a folder of that name, a full disk
                raise RunError(f"cannot write {out / name}.schema.json: {exc.strerror}") from None
            print(out / f"{name}.schema.json")
    else:
        for name in names:
            print(json.dumps(by_name[name].json_schema(), indent=2))
    return 0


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
    from liveris.analysis.figures import parse_figure_formats

    try:
        formats = parse_figure_formats(args.figure_formats)
    except ValueError as exc:
        raise UsageError(f"--figure-formats: {exc}") from None
    for p in paths:
        if not is_file(p):
            raise UsageError(f"no such file: {p}")
    out = _folder(args.out) if args.out else None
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
    from liveris.analysis.report import run_eval

    return run_eval(
        paths,
        out,
        args.json,
        args.window,
        args.skip_start_s,
        args.skip_end_s,
        _predictor_config(args).fixed_t_pred_s,
        not args.no_figures,
        formats,
    )


def cmd_import(args: argparse.Namespace) -> int:
    from liveris.analysis.importer import ImportProgress, SourceFormatError, build, write
    from liveris.kernel.config import MAX_SECONDS

    if not any((args.bin, args.mcs, args.vna, args.ris_log)):
        raise UsageError("give at least one of --bin, --mcs, --vna, --ris-log")
    for flag, value in (
        ("--mcs-offset-s", args.mcs_offset_s),
        ("--vna-offset-s", args.vna_offset_s),
        ("--fc-offset-s", args.fc_offset_s),
    ):
        if value is not None and abs(value) > MAX_SECONDS:
            raise UsageError(f"{flag}: at most {MAX_SECONDS:g} s either way, got {value:g}")
    from liveris.kernel.ris import MAX_ELEMENTS

    if not 1 <= args.ris_elements <= MAX_ELEMENTS:
        raise UsageError(
            f"--ris-elements must be within 1..{MAX_ELEMENTS}, got {args.ris_elements}"
        )
    if exists(args.output):  # before the sources are read: they may take a while
        raise UsageError(f"-o {args.output} exists: refusing to overwrite it")
    with ImportProgress() as progress:  # wiped if an error ends the import
        try:
            imp = build(
                args.bin,
                args.mcs,
                args.vna,
                args.ris_log,
                mcs_tracks=args.mcs_tracks,
                mcs_offset_s=args.mcs_offset_s,
                vna_offset_s=args.vna_offset_s,
                fc_offset_s=args.fc_offset_s,
                vna_period_s=args.vna_period_s,
                ris_elements=args.ris_elements,
                fc_align=args.fc_align,
                gyro_filter_hz=args.gyro_filter_hz,
                progress=progress,
            )
        except SourceFormatError as exc:
            raise UsageError(str(exc)) from None
        sources = {
            "bin": args.bin or "",
            "mcs": args.mcs or "",
            "vna": " ".join(args.vna or []),
            "ris_log": args.ris_log or "",
        }
        try:
            counts = write(imp, args.output, sources, progress)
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


def cmd_recover(args: argparse.Namespace) -> int:
    from liveris.kernel.mcap_io import recover
    from liveris.kernel.progress import ReadProgress

    src, dst = Path(args.file), Path(args.output)
    if not is_file(src):
        raise UsageError(f"no such file: {src}")
    bar = ReadProgress(src.name, "recover")
    try:
        salvage = recover(src, dst, progress=bar)
    except FileExistsError:
        raise UsageError(f"-o {dst} exists: refusing to overwrite it") from None
    except OSError as exc:  # reading fails as RecordingError; this is the output
        raise RunError(f"cannot write {dst}: {exc}") from None
    finally:
        bar.clear()
    per_topic = ", ".join(f"{t} {n}" for t, n in sorted(salvage.topics.items()))
    print(f"recovered {salvage.messages} messages into {dst} ({per_topic})")
    for line in salvage.damage_lines():
        print(f"  skipped {line}")
    for cid, n in sorted(salvage.lost_channels.items()):
        print(f"  {n} messages of channel {cid}, whose Channel record was lost: lost-channel/{cid}")
    if not salvage.finished and salvage.cut_at is None:
        print("  the input was not finished (no footer, as a killed recorder leaves it)")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from liveris.analysis.info import describe, recording_info
    from liveris.kernel.progress import ReadProgress

    path = Path(args.file)
    if not is_file(path):
        raise UsageError(f"no such file: {path}")
    bar = ReadProgress(path.name)
    try:
        info = recording_info(path, progress=bar)
    finally:
        bar.clear()
    if args.json:
        _print_json(info.to_dict())
    else:
        print("\n".join(describe(info)))
    return 0


def cmd_up(args: argparse.Namespace) -> int:
    from liveris.apps.up import RestartPolicy, run_up

    path = Path(args.file)
    if not is_file(path):
        raise UsageError(f"no such file: {path}")
    policy = RestartPolicy(
        max_restarts=args.max_restarts,
        window_s=args.restart_window,
        failed_retry_s=args.failed_retry,
    )
    logs = Path(args.logs)
    # made only once every service is checked; a file in the way is said before
    if (in_the_way := file_in_the_way(logs)) is not None:
        raise UsageError(f"--logs {logs}: {in_the_way} is a file, not a folder")
    return run_up(path, args.profile or ["all"], args.dry_run, logs, policy)


def _reraise(exc: BaseException) -> Callable[[argparse.Namespace], int]:
    def fail(_args: argparse.Namespace) -> int:
        raise exc

    return fail


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The whole command line, or only service ``only``'s (what ``main`` runs)."""
    parser = argparse.ArgumentParser(
        prog="liveris", description="LIVE-RIS: keep a drone-mounted RIS pointed at its receiver"
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for verb in [only] if only else SERVICES:
        try:
            spec = spec_of(verb)
        except ImportError as exc:
            if only:
                raise
            # A broken module (a simulator's) takes its own verb down, not the others.
            p = sub.add_parser(verb, help=f"(cannot be loaded: {exc})")
            p.set_defaults(func=_reraise(exc))
            continue
        p = sub.add_parser(verb, help=spec.summary, description=spec.summary)
        add_service_arguments(p, spec)
        p.set_defaults(func=lambda args, spec=spec: run(spec, args))
    if only:
        return parser
    _add_commands(sub)
    return parser


def _add_commands(sub: Any) -> None:
    """The verbs that are not services: one-shot tools, the lab, the deployment."""
    from liveris.kernel.config import seconds
    from liveris.kernel.ris import RisSettings
    from services.predictor.core import PredictorConfig

    ris_flags = {f.option: f for f in flags_of(RisSettings, "ris")}
    t_pred = flag_of(PredictorConfig, "t_pred_s", "predictor")

    p = sub.add_parser("solve", help="RIS pattern for one RIS pose in a scenario")
    for flag in ris_flags.values():
        flag.add_to(p)
    p.add_argument(
        "--ris-pose",
        nargs=6,
        type=finite_float,
        required=True,
        metavar=("X", "Y", "Z", "ROLL", "PITCH", "YAW"),
        help="RIS centre position NWU (m) and ZYX Euler attitude of FLU in NWU (rad)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_solve)

    p = sub.add_parser("propagate", help="predicted RIS pose for one UavState JSON file")
    p.add_argument("--state", required=True, help="UavState JSON file")
    t_pred.add_to(p)
    flag_of(PredictorConfig, "method", "predictor").add_to(p)
    p.add_argument("--json", action="store_true", help="print the RisPose JSON")
    p.set_defaults(func=cmd_propagate)

    p = sub.add_parser("schema", help="print or write the JSON Schema of the messages")
    p.add_argument("name", nargs="?", help="message type, e.g. UavState (default: all)")
    p.add_argument("--out", help="write NAME.schema.json files into this folder")
    p.set_defaults(func=cmd_schema)

    p = sub.add_parser("eval", help="the paper's tables and figures from a recording")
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

    p = sub.add_parser("import", help="a recording from lab data (.bin, mocap, VNA, RIS log)")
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

    p = sub.add_parser("recover", help="salvage an MCAP file whose recorder was killed")
    p.add_argument("file", help="the broken MCAP file")
    p.add_argument("-o", "--output", required=True, help="the repaired file to write")
    p.set_defaults(func=cmd_recover)

    p = sub.add_parser("info", help="what a recording holds: topics, rates, gaps, metadata")
    p.add_argument("file", metavar="FLIGHT.mcap", help="a recording (a damaged one too)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("up", help="the services of compose.yaml as local processes (no Docker)")
    p.add_argument("-f", "--file", default="compose.yaml")
    p.add_argument(
        "--profile",
        action="append",
        help="a profile of the file, or all (the default); may be repeated",
    )
    p.add_argument("--dry-run", action="store_true", help="print the commands only")
    p.add_argument("--logs", default="runs/up-logs", help="folder for each service's log")
    p.add_argument(
        "--max-restarts",
        type=int,
        default=5,
        help="mark a service failed when it needs more restarts than this within "
        "--restart-window (the others run on)",
    )
    p.add_argument(
        "--restart-window",
        type=seconds,
        default=60.0,
        help="seconds; a failed service that runs this long is no longer failed",
    )
    p.add_argument(
        "--failed-retry",
        type=seconds,
        default=30.0,
        help="seconds between the tries of a failed service",
    )
    p.set_defaults(func=cmd_up)

    from liveris.apps.bus_tools import add_commands

    add_commands(sub)  # status, echo, hz

    p = sub.add_parser("demo", help="fly the paper's experiment in the simulated lab")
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


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    """``liveris <service> ...`` builds that service's parser alone: a predictor process
    imports no other service, no simulator and no analysis."""
    argv = list(argv)
    return build_parser(argv[0] if argv and argv[0] in SERVICES else None).parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    try:  # building the parser imports every service: a second in which Ctrl-C comes
        args = parse_args(sys.argv[1:] if argv is None else argv)
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    func: Callable[[argparse.Namespace], int] = args.func
    return guarded(args.command, lambda: func(args), zenoh_log=getattr(args, "zenoh_log", False))


if __name__ == "__main__":
    sys.exit(main())
