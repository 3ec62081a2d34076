"""``liveris chain``: mav-ingest, predictor, optimizer and ris-driver in one process.

The same four service objects as the separate processes, wired by direct calls: each
state goes from the serial parser through the predictor and the optimizer to the
driver's inbox in one thread, and every message is still published on its key
(uav/state, ris/pose_pred, ris/config, ris/applied), so the recorder, the evaluation
and any other subscriber see exactly the bus they see from five processes. What it
saves is the three bus hops of the critical path (0.5-0.9 ms each on the benchmark
machine, see BENCHMARKS.md); what it costs is isolation: one crash stops all four.
"""

from __future__ import annotations

import argparse
import threading
from contextlib import ExitStack
from typing import Any

from liveris.kernel.logs import log
from liveris.kernel.options import BusOptions
from liveris.kernel.service import Service
from services.mav_ingest import service as mav_ingest
from services.optimizer import service as optimizer
from services.predictor import service as predictor
from services.ris_driver import service as ris_driver

NAME = "chain"


def add_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("flight controller (mav-ingest)")
    g.add_argument("--fc-device", help="serial device, pty, or udpin:/udpout:/tcp: address")
    g.add_argument("--fc-baud", type=int, help="default 500000")
    g.add_argument("--rate-hz", type=float, help="requested stream rate (default 50)")
    g.add_argument("--imu", choices=("auto", "highres", "scaled"))
    g = p.add_argument_group("RIS board (ris-driver)")
    g.add_argument("--ris-device", help="RIS board serial device (default /dev/ttyUSB0)")
    g.add_argument("--ris-baud", type=int, help="default 115200")
    g.add_argument("--n-elements", type=int, help="element count of the board (default 120)")
    g.add_argument("--max-rate-hz", type=float, help="default 50")
    g.add_argument("--fallback", help="static, off or hex digits (default static)")
    # predictor and optimizer options are theirs, unchanged (--scenario also names the
    # driver's static fallback, as it would in a deployment's shared config file;
    # --lossless, which both take, is added once and means the same to both)
    predictor.add_arguments(p)
    optimizer.add_arguments(p, lossless=False)


def _view(args: argparse.Namespace, **names: Any) -> argparse.Namespace:
    """args as one service's make() expects them, with its own option names."""
    return argparse.Namespace(**{**vars(args), **names})


def make(args: argparse.Namespace, doc: dict[str, Any], bus: BusOptions) -> Chain:
    ingest = mav_ingest.make(_view(args, device=args.fc_device, baud=args.fc_baud), doc, bus)
    driver = ris_driver.make(
        _view(args, device=args.ris_device, baud=args.ris_baud, scenario=args.scenario), doc, bus
    )
    return Chain(
        ingest, predictor.make(args, doc, bus), optimizer.make(args, doc, bus), driver, bus
    )


class Chain(Service):
    """Owns the four services; ``run`` drives mav-ingest here and the driver's serial
    loop in a thread. Each service keeps its own session, liveliness token and status,
    so ``liveris status`` lists them as if they were separate."""

    def __init__(
        self,
        ingest: mav_ingest.MavIngestService,
        pred: predictor.PredictorService,
        opt: optimizer.OptimizerService,
        driver: ris_driver.RisDriverService,
        bus: BusOptions,
    ) -> None:
        super().__init__(NAME, bus)
        self.ingest, self.pred, self.opt, self.driver = ingest, pred, opt, driver
        ingest.on_state = pred.take_state
        pred.subscribe_states = False
        pred.on_pose = opt.take_pose
        opt.subscribe_poses = False
        opt.on_config = driver.take_config
        driver.subscribe_configs = False
        self._stack = ExitStack()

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
