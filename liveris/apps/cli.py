"""The ``liveris`` command. Exactly one place (``main``) turns failures into exit codes:
bad input is a one-line error on stderr and exit code 2."""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import json
import math
import re
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from liveris.errors import LiverisError, RunError, UsageError
from liveris.kernel.scenarios import SCENARIOS, get_scenario

if TYPE_CHECKING:
    from liveris.kernel.options import BusOptions
    from services.optimizer.service import OptimizerService
    from services.predictor.service import PredictorService

EXIT_FAILED = 1
EXIT_USAGE = 2


def finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite: {text!r}")
    return value


def _print_json(obj: object) -> None:
    print(json.dumps(obj, allow_nan=False))


# --- solve ----------------------------------------------------------------------------
def cmd_solve(args: argparse.Namespace) -> int:
    from liveris.kernel.ris import SOLVERS, ChannelModel, Link, RisGeometry, bits_to_str
    from schemas.messages import bits_to_hex

    scenario = get_scenario(args.scenario)
    x, y, z, roll, pitch, yaw = args.ris_pose
    link = Link(scenario.tx_nwu_m, scenario.rx_nwu_m, args.carrier_hz)
    geometry = RisGeometry()
    h = ChannelModel(geometry, link).cascaded((x, y, z), (roll, pitch, yaw))
    sol = SOLVERS[args.solver](h, geometry.amplitude_180)
    bits = bits_to_str(sol.bits)
    out = {
        "scenario": scenario.name,
        "solver": args.solver,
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
        print(f"scenario ({scenario.name}) {scenario.title}, solver {args.solver}")
        print(f"  pattern  !0x{out['hex']}")
        print(f"  |h_eff|  {sol.h_eff_db:.2f} dB   (off-state {out['h_eff_off_db']:.2f} dB)")
        print(f"  C        {sol.c_rad:.4f} rad")
    return 0


# --- propagate ------------------------------------------------------------------------
def cmd_propagate(args: argparse.Namespace) -> int:
    from schemas import SchemaError, UavState
    from services.predictor.core import propagate

    try:
        payload = Path(args.state).read_bytes()
    except OSError as exc:
        raise UsageError(f"cannot read --state {args.state}: {exc.strerror}") from None
    try:
        state = UavState.decode(payload)
    except SchemaError as exc:
        raise UsageError(f"{args.state}: {exc}") from None
    except RecursionError:  # until Message.decode turns deep nesting into SchemaError
        raise UsageError(f"{args.state}: UavState: nested too deep") from None
    if not 0 <= args.t_pred <= 1:
        raise UsageError(f"--t-pred must be within [0, 1] s, got {args.t_pred}")
    pose = propagate(state, args.t_pred, args.method)
    if args.json:
        print(pose.encode().decode())
    else:
        print(f"RIS pose at t + {args.t_pred * 1e3:.1f} ms ({args.method}), seq {pose.seq}")
        print("  position NWU  [{:.4f}, {:.4f}, {:.4f}] m".format(*pose.position_nwu_m))
        print("  attitude NWU  [{:.5f}, {:.5f}, {:.5f}] rad".format(*pose.attitude_nwu_rad))
        print("  position NED  [{:.4f}, {:.4f}, {:.4f}] m".format(*pose.position_ned_m))
        print("  attitude NED  [{:.5f}, {:.5f}, {:.5f}] rad".format(*pose.attitude_ned_rad))
    return 0


# --- schema ---------------------------------------------------------------------------
def cmd_schema(args: argparse.Namespace) -> int:
    from schemas import ALL_MESSAGES

    by_name = {m.__name__: m for m in ALL_MESSAGES}
    names = list(by_name) if args.name is None else [args.name]
    for name in names:
        if name not in by_name:
            raise UsageError(f"unknown message {name!r} (known: {', '.join(by_name)})")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        for name in names:
            (out / f"{name}.schema.json").write_text(
                json.dumps(by_name[name].json_schema(), indent=2) + "\n"
            )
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
    if args.offline:
        from liveris.lab.demo import run_offline_demo

        return run_offline_demo(get_scenario(args.scenario), args.duration, args.seed)
    import datetime

    from liveris.lab.flight_demo import DemoPlan, run_demo

    if not 5 <= args.duration <= 3600:
        raise UsageError(f"--duration must be 5 to 3600 s of hover, got {args.duration}")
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
        scenario=get_scenario(args.scenario),
        out=out,
        hover_s=args.duration,
        flight=args.flight,
        schedule=args.schedule,
        solver=args.solver,
        seed=args.seed,
        t_pred=args.t_pred,
    )
    return run_demo(plan)


# --- services -------------------------------------------------------------------------
# verb -> module with add_arguments(parser) and make(args, config_doc, bus) -> Service
SERVICES = {
    "mav-ingest": "services.mav_ingest.service",
    "predictor": "services.predictor.service",
    "optimizer": "services.optimizer.service",
    "ris-driver": "services.ris_driver.service",
    "recorder": "services.recorder.service",
    "replay": "services.recorder.replay",
    "chain": "liveris.apps.chain",
}
SERVICE_HELP = {
    "mav-ingest": "MAVLink from the flight controller -> uav/state",
    "predictor": "uav/state -> predicted RIS pose on ris/pose_pred",
    "optimizer": "ris/pose_pred -> RIS pattern on ris/config",
    "ris-driver": "ris/config -> RIS board over serial -> ris/applied",
    "recorder": "everything on the bus -> MCAP file",
    "replay": "an MCAP recording back onto the bus",
    "chain": "mav-ingest, predictor, optimizer and ris-driver in one process (no bus hops)",
}


def cmd_service(args: argparse.Namespace) -> int:
    from liveris.kernel.config import load_toml
    from liveris.kernel.logs import setup_logging
    from liveris.kernel.options import bus_options

    setup_logging(args.verbose)
    doc = load_toml(args.config)
    set_rt_priority(args.rt_priority)
    service = args.make(args, doc, bus_options(args, doc, args.command))
    with service:
        service.install_signal_handlers()
        service.run()
    return 0


def set_rt_priority(priority: int | None) -> None:
    """SCHED_FIFO for this process, before any thread exists, so that zenoh's threads
    (started with the session) inherit it: a busy core then delays the service by a
    wake-up, not by other processes' time slices."""
    import os

    if priority is None:
        return
    if not 1 <= priority <= 99:
        raise UsageError(f"--rt-priority must be within 1..99, got {priority}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        raise UsageError(
            "--rt-priority: not permitted (needs CAP_SYS_NICE or an rtprio ulimit)"
        ) from None


def add_process_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("-v", "--verbose", action="store_true")
    p.add_argument(
        "--rt-priority",
        type=int,
        metavar="N",
        help="run under SCHED_FIFO at priority N (1-99): real-time scheduling",
    )


def predict_optimize(
    args: argparse.Namespace, doc: dict[str, Any], bus: BusOptions
) -> tuple[PredictorService, OptimizerService]:
    """The predictor handing its poses to the optimizer, both built, none opened."""
    from services.optimizer import service as optimizer
    from services.predictor import service as predictor

    pred = predictor.make(args, doc, bus)
    opt = optimizer.make(args, doc, bus)
    opt.subscribe_poses = False
    pred.on_pose = opt.take_pose
    return pred, opt


def cmd_predict_optimize(args: argparse.Namespace) -> int:
    """predictor and optimizer in one process: the pose goes from one to the other
    without a bus hop, and is still published on ris/pose_pred (same contract)."""
    from contextlib import ExitStack

    from liveris.kernel.config import load_toml
    from liveris.kernel.logs import setup_logging
    from liveris.kernel.options import bus_options

    setup_logging(args.verbose)
    doc = load_toml(args.config)
    set_rt_priority(args.rt_priority)
    pred, opt = predict_optimize(args, doc, bus_options(args, doc, "predict-optimize"))
    with ExitStack() as stack:
        stack.enter_context(opt)
        stack.enter_context(pred)
        pred.install_signal_handlers()
        pred.run()
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from liveris.analysis.report import run_eval

    paths = [Path(f) for f in args.files]
    for p in paths:
        if not p.is_file():
            raise UsageError(f"no such file: {p}")
    out = Path(args.out) if args.out else None
    return run_eval(
        paths,
        out,
        args.json,
        args.window,
        args.skip_start_s,
        args.skip_end_s,
        args.t_pred,
        not args.no_figures,
    )


def cmd_import(args: argparse.Namespace) -> int:
    from liveris.analysis.importer import SourceFormatError, build, write

    if not any((args.bin, args.mcs, args.vna, args.ris_log)):
        raise UsageError("give at least one of --bin, --mcs, --vna, --ris-log")
    if not 1 <= args.ris_elements <= 4096:
        raise UsageError(f"--ris-elements must be within 1..4096, got {args.ris_elements}")
    if Path(args.output).exists():  # before the sources are read: they may take a while
        raise UsageError(f"-o {args.output} exists: refusing to overwrite it")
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
        counts = write(imp, args.output, sources)
    except FileExistsError:
        raise UsageError(f"-o {args.output} exists: refusing to overwrite it") from None
    except OSError as exc:
        raise RunError(f"cannot write {args.output}: {exc}") from None
    print(f"wrote {args.output}: " + ", ".join(f"{t} {n}" for t, n in counts.items()))
    for name, value in imp.offsets_ms.items():
        if name.endswith("correlation"):
            print(f"  {name}: {value:.2f}")
        else:
            print(f"  clock offset {name}: {value:+.1f} ms")
    return 0


def cmd_recover(args: argparse.Namespace) -> int:
    from liveris.kernel.mcap_io import recover

    src, dst = Path(args.file), Path(args.output)
    if not src.is_file():
        raise UsageError(f"no such file: {src}")
    try:
        salvage = recover(src, dst)
    except FileExistsError:
        raise UsageError(f"-o {dst} exists: refusing to overwrite it") from None
    except OSError as exc:  # reading fails as RecordingError; this is the output
        raise RunError(f"cannot write {dst}: {exc}") from None
    per_topic = ", ".join(f"{t} {n}" for t, n in sorted(salvage.topics.items()))
    print(f"recovered {salvage.messages} messages into {dst} ({per_topic})")
    for line in salvage.damage_lines():
        print(f"  skipped {line}")
    for cid, n in sorted(salvage.lost_channels.items()):
        print(f"  {n} messages of channel {cid}, whose Channel record was lost: lost-channel/{cid}")
    if not salvage.finished and salvage.cut_at is None:
        print("  the input was not finished (no footer, as a killed recorder leaves it)")
    return 0


def cmd_router(args: argparse.Namespace) -> int:
    import threading

    import zenoh

    from liveris.kernel.inbox import wait_until_set
    from liveris.kernel.logs import log, setup_logging
    from liveris.kernel.options import BusOptions

    setup_logging(args.verbose)
    options = BusOptions(
        connect=tuple(args.connect),
        listen=tuple(args.listen or ["tcp/0.0.0.0:7447"]),
        mode="router",
        multicast_scouting=not args.no_multicast_scouting,
        low_latency=args.low_latency,
    )
    stop = threading.Event()
    import signal

    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    conf = options.zenoh_config()
    if args.zenoh_config:
        # a full zenoh configuration (auth, access control): the file decides
        try:
            conf = zenoh.Config.from_file(args.zenoh_config)
        except Exception as exc:  # zenoh reports parse errors as its own exception type
            raise UsageError(f"--zenoh-config {args.zenoh_config}: {exc}") from None
        if args.listen:
            conf.insert_json5("listen/endpoints", json.dumps(args.listen))
    with zenoh.open(conf) as session:
        log.info("router %s up (%s)", session.zid(), args.zenoh_config or ", ".join(options.listen))
        wait_until_set(stop)
    return 0


def cmd_up(args: argparse.Namespace) -> int:
    from liveris.apps.up import RestartPolicy, run_up

    path = Path(args.file)
    if not path.is_file():
        raise UsageError(f"no such file: {path}")
    policy = RestartPolicy(max_restarts=args.max_restarts, window_s=args.restart_window)
    return run_up(path, args.profile or ["all"], args.dry_run, Path(args.logs), policy)


# Who `liveris status` is to a secure router: the operator, whose account may query
# every service's status and liveliness (deploy/zenoh/router-secure.json5).
STATUS_USER = "operator"


def cmd_status(args: argparse.Namespace) -> int:

    import zenoh

    from liveris.kernel.config import load_toml
    from liveris.kernel.options import bus_options
    from liveris.kernel.service import query_status
    from schemas import keys

    doc = load_toml(args.config)
    # Given a router, ask it: a peer would also scout the LAN by multicast and list
    # another rig's services as if they were this one's.
    bus = bus_options(args, doc, STATUS_USER, client_with_router=True)
    with zenoh.open(bus.zenoh_config()) as session:
        tokens = session.liveliness().get(bus.key(f"{keys.ALIVE_PREFIX}/**"), timeout=args.timeout)
        alive = sorted(str(r.ok.key_expr) for r in tokens if r.ok is not None)
        statuses = list(query_status(session, bus.key(f"{keys.STATUS_PREFIX}/**"), args.timeout))
    if args.json:
        _print_json({"alive": alive, "status": statuses})
        return 0
    print("alive: " + (", ".join(a.rsplit("/", 1)[-1] for a in alive) or "none"))
    for st in sorted(statuses, key=lambda s: s.get("service", "")):
        print(
            f"  {st.get('service', '?'):11s} in {st.get('messages_in', 0):7d}  "
            f"out {st.get('messages_out', 0):7d}  dropped {st.get('dropped', 0):5d}  "
            f"lost {st.get('lost', 0):5d}  malformed {st.get('malformed', 0):4d}  "
            f"refused {st.get('refused', 0):4d}  last error: {st.get('last_error')}"
        )
    return 0


def build_parser() -> argparse.ArgumentParser:
    from liveris.kernel.config import seconds

    parser = argparse.ArgumentParser(
        prog="liveris", description="LIVE-RIS: keep a drone-mounted RIS pointed at its receiver"
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    scen_help = f"scenario preset ({', '.join(SCENARIOS)})"

    p = sub.add_parser("solve", help="RIS pattern for one RIS pose in a scenario")
    p.add_argument("--scenario", default="ii", help=scen_help)
    p.add_argument(
        "--ris-pose",
        nargs=6,
        type=finite_float,
        required=True,
        metavar=("X", "Y", "Z", "ROLL", "PITCH", "YAW"),
        help="RIS centre position NWU (m) and ZYX Euler attitude of FLU in NWU (rad)",
    )
    p.add_argument("--solver", choices=("paper", "exact"), default="paper")
    p.add_argument("--carrier-hz", type=finite_float, default=5.385e9)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_solve)

    p = sub.add_parser("propagate", help="predicted RIS pose for one UavState JSON file")
    p.add_argument("--state", required=True, help="UavState JSON file")
    p.add_argument("--t-pred", type=finite_float, default=0.013, help="horizon in s")
    p.add_argument("--method", choices=("forward", "last_ekf"), default="forward")
    p.add_argument("--json", action="store_true", help="print the RisPose JSON")
    p.set_defaults(func=cmd_propagate)

    p = sub.add_parser("schema", help="print or write the JSON Schema of the messages")
    p.add_argument("name", nargs="?", help="message type, e.g. UavState (default: all)")
    p.add_argument("--out", help="write NAME.schema.json files into this folder")
    p.set_defaults(func=cmd_schema)

    import importlib

    from liveris.kernel.options import add_bus_arguments
    from liveris.lab.sim.services import SIMULATORS

    verbs = {
        verb: (
            importlib.import_module(m).add_arguments,
            importlib.import_module(m).make,
            SERVICE_HELP[verb],
        )
        for verb, m in SERVICES.items()
    }
    for verb, (add_arguments, make, help_text) in {**verbs, **SIMULATORS}.items():
        p = sub.add_parser(verb, help=help_text)
        add_arguments(p)
        add_bus_arguments(p)
        add_process_arguments(p)
        p.set_defaults(func=cmd_service, make=make, zenoh_log=True)

    from services.optimizer.service import add_arguments as add_optimizer_arguments
    from services.predictor.service import add_arguments as add_predictor_arguments

    p = sub.add_parser(
        "predict-optimize",
        help="predictor and optimizer in one process (one bus hop less)",
        conflict_handler="resolve",  # both take --lossless, and mean the same by it
    )
    add_predictor_arguments(p)
    add_optimizer_arguments(p)
    add_bus_arguments(p)
    add_process_arguments(p)
    p.set_defaults(func=cmd_predict_optimize, zenoh_log=True)

    p = sub.add_parser("eval", help="the paper's tables and figures from a recording")
    p.add_argument("files", nargs="+", metavar="FLIGHT.mcap", help="one flight, or two to compare")
    p.add_argument("--out", help="folder for report.md, results.json and PNG figures")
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
    p.add_argument(
        "--t-pred", type=finite_float, default=0.013, help="horizon of the recomputed method, s"
    )
    p.add_argument("--no-figures", action="store_true")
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
        help="flight-controller clock offset (default: found from mocap)",
    )
    p.add_argument("-o", "--output", required=True, help="the MCAP file to write")
    p.set_defaults(func=cmd_import)

    p = sub.add_parser("recover", help="salvage an MCAP file whose recorder was killed")
    p.add_argument("file", help="the broken MCAP file")
    p.add_argument("-o", "--output", required=True, help="the repaired file to write")
    p.set_defaults(func=cmd_recover)

    p = sub.add_parser("router", help="a Zenoh router (zenoh-python in router mode)")
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="default tcp/0.0.0.0:7447 (repeatable)",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="another router to join (repeatable)",
    )
    p.add_argument("--no-multicast-scouting", action="store_true")
    p.add_argument("--low-latency", action="store_true", help="zenoh's low-latency transport")
    p.add_argument(
        "--zenoh-config",
        help="a zenoh json5 configuration (e.g. "
        "deploy/zenoh/router-secure.json5 with authentication and access control)",
    )
    p.add_argument("-v", "--verbose", action="store_true")
    p.set_defaults(func=cmd_router, zenoh_log=True)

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
        help="give up (stop all, exit 1) when a service needs more restarts than this "
        "within --restart-window",
    )
    p.add_argument("--restart-window", type=seconds, default=60.0, help="seconds")
    p.set_defaults(func=cmd_up)

    p = sub.add_parser("status", help="which services are alive and their counters")
    add_bus_arguments(p)
    p.add_argument("--timeout", type=seconds, default=2.0, help="seconds to wait")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("demo", help="fly the paper's experiment in the simulated lab")
    p.add_argument("--scenario", default="ii", help=scen_help)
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
    p.add_argument("--solver", choices=("paper", "exact"), default="paper")
    p.add_argument("--out", help="output folder (default runs/<date-time>)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--t-pred", default="0.013", help="prediction horizon, s, or auto")
    p.add_argument(
        "--offline",
        action="store_true",
        help="no processes: both cores on a synthetic hover, in this process",
    )
    p.set_defaults(func=cmd_demo)
    return parser


# zenoh's session logs its whole configuration at debug level, user passwords
# included; no other target prints them (checked at trace level, router and client).
SECRET_LOG_TARGET = "zenoh::api::session"
# tracing's levels by name and number; a directive of a target alone means trace
_QUIET_LEVELS = frozenset({"off", "error", "warn", "info", "0", "1", "2", "3"})
_QUIET_SECRET_DIRECTIVE = re.compile(
    re.escape(SECRET_LOG_TARGET) + "=(?i:" + "|".join(sorted(_QUIET_LEVELS)) + ")"
)


def log_filter_without_secrets(rust_log: str) -> str:
    """RUST_LOG with the target that prints passwords held at info whenever some
    directive could let its debug line through, the user's own directives for that
    target included."""
    directives = [d.strip() for d in rust_log.split(",") if d.strip()]
    verbose = False
    for d in directives:
        level = d.rsplit("=", 1)[1] if "=" in d else d
        # "zenoh" alone (a target, no level) enables everything of it, like trace
        verbose |= level.strip().lower() not in _QUIET_LEVELS
    if not verbose:
        return rust_log

    def secret(d: str) -> bool:
        return d.split("=", 1)[0].strip().startswith(SECRET_LOG_TARGET)

    # The user's own quieter level for it stays (zenoh::api::session=off became info),
    # spelled exactly: tracing drops a directive it cannot parse ("...session =off"),
    # and the louder one for "zenoh" then applied, passwords and all.
    quiet = [d for d in directives if _QUIET_SECRET_DIRECTIVE.fullmatch(d)]
    kept = [d for d in directives if not secret(d)]
    return ",".join([*kept, *quiet] if quiet else [*kept, f"{SECRET_LOG_TARGET}=info"])


def _init_zenoh_log() -> None:
    """zenoh's own errors (a transport closed, a link refused) into the service's log,
    where they are otherwise never seen (zenoh writes them to stdout); ``RUST_LOG``
    (e.g. ``zenoh=debug``) overrides, without the configuration dump that would put
    passwords into the log. Only for the services: a command's stdout is its output."""
    import os

    import zenoh

    if os.environ.get("RUST_LOG"):
        os.environ["RUST_LOG"] = log_filter_without_secrets(os.environ["RUST_LOG"])
    zenoh.init_log_from_env_or("error")


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # `kill -USR1 <pid>` prints every thread's Python stack to stderr: how a service
    # that does not stop is diagnosed (ProcessGroup does it before SIGKILL).
    with contextlib.suppress(OSError, ValueError):  # stderr without a file (in tests)
        faulthandler.register(signal.SIGUSR1, all_threads=True)
    if getattr(args, "zenoh_log", False):
        _init_zenoh_log()
    func: Callable[[argparse.Namespace], int] = args.func
    import zenoh

    from liveris.kernel.logs import zenoh_error_text

    try:
        return func(args)
    except LiverisError as exc:
        # Only the user's errors are one line; anything else is a bug, and shows as one.
        print(f"liveris {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except zenoh.ZError as exc:
        # A router that is not there, credentials it refuses, an endpoint it cannot
        # parse: the user's setting is wrong, and zenoh's text says which.
        print(f"liveris {args.command}: error: zenoh: {zenoh_error_text(exc)}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
