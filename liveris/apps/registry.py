"""Every verb of the ``liveris`` command, declared (liveris.kernel.declare): the
services (``ServiceSpec``) and the tools (``ToolSpec``), and the command line and the
bus topology built from their declarations: one registry for the command line,
``liveris up``'s checks and start order, and the compose tests."""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Callable, Sequence
from typing import Any

from liveris.kernel.declare import ServiceSpec, ToolSpec
from liveris.kernel.runner import add_service_arguments, add_tool_arguments, run, run_tool

# verb -> "module:NAME" of its ServiceSpec. Only the verb being run is imported.
SERVICES: dict[str, str] = {
    "mav-ingest": "services.mav_ingest.service:SPEC",
    "predictor": "services.predictor.service:SPEC",
    "optimizer": "services.optimizer.service:SPEC",
    "ris-driver": "services.ris_driver.service:SPEC",
    "recorder": "services.recorder.service:SPEC",
    "view": "services.view.service:SPEC",
    "replay": "services.recorder.replay:SPEC",
    "chain": "liveris.apps.chain:CHAIN",
    "predict-optimize": "liveris.apps.chain:PREDICT_OPTIMIZE",
    "sim-uav": "liveris.lab.sim.services:SIM_UAV",
    "sim-ris": "liveris.lab.sim.services:SIM_RIS",
    "sim-vna": "liveris.lab.sim.services:SIM_VNA",
    "router": "services.router.service:SPEC",
}

# verb -> "module:NAME" of its ToolSpec, in the verb's own layer (docs/layout.md).
TOOLS: dict[str, str] = {
    "solve": "liveris.kernel.tools:SOLVE",
    "propagate": "liveris.analysis.tools:PROPAGATE",
    "schema": "liveris.kernel.tools:SCHEMA",
    "eval": "liveris.analysis.report:EVAL",
    "import": "liveris.analysis.importer:IMPORT",
    "recover": "liveris.kernel.tools:RECOVER",
    "info": "liveris.analysis.tools:INFO",
    "up": "liveris.apps.up:UP",
    "status": "liveris.apps.bus_tools:STATUS",
    "echo": "liveris.apps.bus_tools:ECHO",
    "hz": "liveris.apps.bus_tools:HZ",
    "demo": "liveris.lab.flight_demo:DEMO",
}


def _resolve(target: str) -> Any:
    module, name = target.split(":")
    return getattr(importlib.import_module(module), name)


def spec_of(verb: str) -> ServiceSpec[Any]:
    spec: ServiceSpec[Any] = _resolve(SERVICES[verb])
    return spec


def tool_of(verb: str) -> ToolSpec[Any]:
    spec: ToolSpec[Any] = _resolve(TOOLS[verb])
    return spec


def known_tables() -> set[str]:
    """Every top-level table a service reads, and [zenoh]: any other in a config file
    is a misspelling ([optimiser], [ris-driver]) that no service would ever read."""
    return {"zenoh"}.union(*(spec_of(verb).tables() for verb in SERVICES))


def topology() -> dict[str, tuple[tuple[str, ...], tuple[str, ...]]]:
    """verb -> (keys it publishes, keys it needs from others), of the services on the
    bus (the router is the bus)."""
    return {
        verb: (s.publishes, s.subscribes)
        for verb in SERVICES
        for s in [spec_of(verb)]
        if s.own_bus is None
    }


def _reraise(exc: BaseException) -> Callable[[argparse.Namespace], int]:
    def fail(_args: argparse.Namespace) -> int:
        raise exc

    return fail


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The whole command line, or only verb ``only``'s (what ``parse_args`` runs): a
    service's parser imports that service alone, no other, no simulator, no analysis."""
    parser = argparse.ArgumentParser(
        prog="liveris", description="LIVE-RIS: keep a drone-mounted RIS pointed at its receiver"
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for verb in [only] if only else [*SERVICES, *TOOLS]:
        if verb in TOOLS:
            _add_tool(sub, verb)
            continue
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
    return parser


def _add_tool(sub: Any, verb: str) -> None:
    spec = tool_of(verb)
    p = sub.add_parser(verb, help=spec.summary, description=spec.description)
    add_tool_arguments(p, spec)
    p.set_defaults(func=lambda args: run_tool(spec, args))


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    """``liveris <verb> ...`` builds that verb's parser alone: a predictor process
    imports no other service, no simulator and no analysis."""
    argv = list(argv)
    known = argv and (argv[0] in SERVICES or argv[0] in TOOLS)
    return build_parser(argv[0] if known else None).parse_args(argv)
