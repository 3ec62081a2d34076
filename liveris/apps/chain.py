"""``liveris chain`` and ``liveris predict-optimize``: services in one process.

The same service objects as the separate processes, wired through their constructors
by direct calls: each state goes from the serial parser through the predictor and the
optimizer to the driver's inbox in one thread, and every message is still published
on its key (uav/state, ris/pose_pred, ris/config, ris/applied), so the recorder, the
evaluation and any other subscriber see exactly the bus they see from five processes.
What it saves is the three bus hops of the critical path (0.5-0.9 ms each on the
benchmark machine, see BENCHMARKS.md); what it costs is isolation: one crash stops
all. Settings, flags and keys are the parts' own declarations (each from its own TOML
table); only the two serial devices get names of their own.
"""

from __future__ import annotations

import threading
from contextlib import ExitStack
from dataclasses import dataclass

from liveris.kernel.declare import ServiceSpec, composite_keys, table
from liveris.kernel.inbox import wait_until_set
from liveris.kernel.logs import log
from liveris.kernel.options import BusOptions
from liveris.kernel.service import Service
from services.mav_ingest import service as mav_ingest
from services.mav_ingest.core import IngestConfig
from services.optimizer import service as optimizer
from services.optimizer.service import OptimizerSettings
from services.predictor import service as predictor
from services.predictor.core import PredictorConfig
from services.ris_driver import service as ris_driver
from services.ris_driver.core import DriverConfig


@dataclass(frozen=True, slots=True)
class PredictOptimizeSettings:
    predictor: PredictorConfig = table("predictor", PredictorConfig)
    optimizer: OptimizerSettings = table("optimizer", OptimizerSettings)


@dataclass(frozen=True, slots=True)
class ChainSettings:
    mav_ingest: IngestConfig = table("mav_ingest", IngestConfig)
    predictor: PredictorConfig = table("predictor", PredictorConfig)
    optimizer: OptimizerSettings = table("optimizer", OptimizerSettings)
    ris_driver: DriverConfig = table("ris_driver", DriverConfig)


class PredictOptimize(Service):
    """The predictor handing its poses to the optimizer; the pose is still published
    on ris/pose_pred (same contract), one bus hop less."""

    def __init__(self, settings: PredictOptimizeSettings, bus: BusOptions) -> None:
        super().__init__("predict-optimize", bus)
        self.opt = optimizer.OptimizerService(settings.optimizer, bus, subscribe_poses=False)
        self.pred = predictor.PredictorService(settings.predictor, bus, on_pose=self.opt.take_pose)
        self._stack = ExitStack()

    def show_settings(self, settings: object) -> None:
        assert isinstance(settings, PredictOptimizeSettings)
        self.opt.show_settings(settings.optimizer)  # each part answers its own status
        self.pred.show_settings(settings.predictor)

    def open(self) -> None:
        # The consumer first, so that the first pose already has somewhere to go.
        for svc in (self.opt, self.pred):
            self._stack.enter_context(svc)

    def close(self) -> None:
        self.stop.set()
        self._stack.close()

    def run(self) -> None:
        wait_until_set(self.stop)  # samples are handled in zenoh's threads


class Chain(Service):
    """Owns the four services; ``run`` drives mav-ingest here and the driver's serial
    loop in a thread. Each service keeps its own session, liveliness token and status,
    so ``liveris status`` lists them as if they were separate."""

    def __init__(self, settings: ChainSettings, bus: BusOptions) -> None:
        super().__init__("chain", bus)
        self.driver = ris_driver.RisDriverService(settings.ris_driver, bus, subscribe_configs=False)
        self.opt = optimizer.OptimizerService(
            settings.optimizer, bus, on_config=self.driver.take_config, subscribe_poses=False
        )
        self.pred = predictor.PredictorService(
            settings.predictor, bus, on_pose=self.opt.take_pose, subscribe_states=False
        )
        self.ingest = mav_ingest.MavIngestService(
            settings.mav_ingest, bus, on_state=self.pred.take_state
        )
        self._stack = ExitStack()

    def show_settings(self, settings: object) -> None:
        assert isinstance(settings, ChainSettings)
        self.driver.show_settings(settings.ris_driver)  # each part answers its own status
        self.opt.show_settings(settings.optimizer)
        self.pred.show_settings(settings.predictor)
        self.ingest.show_settings(settings.mav_ingest)

    def open(self) -> None:
        # Consumers first, so that the first state already has somewhere to go.
        for svc in (self.driver, self.opt, self.pred, self.ingest):
            self._stack.enter_context(svc)

    def close(self) -> None:
        self.stop.set()
        self._stack.close()

    def run(self) -> None:
        def driver_loop() -> None:
            try:
                self.driver.run()
            finally:
                self.stop.set()

        thread = threading.Thread(target=driver_loop, name="ris-driver", daemon=True)
        thread.start()
        # The ingest loop watches its own stop event; the chain's stop (signal or a
        # failed driver) is forwarded to it and to the driver.
        watcher = threading.Thread(target=self._forward_stop, name="chain-stop", daemon=True)
        watcher.start()
        try:
            self.ingest.run()
        finally:
            self.stop.set()
            self.driver.stop.set()
            thread.join(5)
            if thread.is_alive():
                log.warning("%s: the driver did not stop within 5 s", self.name)

    def _forward_stop(self) -> None:
        self.stop.wait()
        self.ingest.stop.set()
        self.driver.stop.set()


_PREDICT_OPTIMIZE_KEYS = composite_keys((predictor.SPEC, optimizer.SPEC))
PREDICT_OPTIMIZE = ServiceSpec(
    verb="predict-optimize",
    summary="predictor and optimizer in one process (one bus hop less)",
    settings=PredictOptimizeSettings,
    table=None,
    publishes=_PREDICT_OPTIMIZE_KEYS[0],
    subscribes=_PREDICT_OPTIMIZE_KEYS[1],
    make=PredictOptimize,
    feedback=predictor.SPEC.feedback,
)

_CHAIN_PARTS = (mav_ingest.SPEC, predictor.SPEC, optimizer.SPEC, ris_driver.SPEC)
CHAIN = ServiceSpec(
    verb="chain",
    summary="mav-ingest, predictor, optimizer and ris-driver in one process (no bus hops)",
    settings=ChainSettings,
    table=None,
    publishes=composite_keys(_CHAIN_PARTS)[0],
    subscribes=composite_keys(_CHAIN_PARTS)[1],
    make=Chain,
    feedback=predictor.SPEC.feedback,
    renames={
        ("mav_ingest", "device"): "--fc-device",
        ("mav_ingest", "baud"): "--fc-baud",
        ("ris_driver", "device"): "--ris-device",
        ("ris_driver", "baud"): "--ris-baud",
    },
)
