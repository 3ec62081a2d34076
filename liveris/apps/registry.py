"""Every verb that runs as a service, and the bus topology read from their
declarations (liveris.kernel.declare.ServiceSpec): one registry for the command line,
``liveris up``'s checks and start order, and the compose tests."""

from __future__ import annotations

import importlib
from typing import Any

from liveris.kernel.declare import ServiceSpec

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


def spec_of(verb: str) -> ServiceSpec[Any]:
    module, name = SERVICES[verb].split(":")
    spec: ServiceSpec[Any] = getattr(importlib.import_module(module), name)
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
