"""predictor shell: uav/state -> predictor core -> ris/pose_pred."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

from liveris.kernel.config import ConfigError, build, section
from liveris.kernel.inbox import wait_until_set
from liveris.kernel.options import BusOptions, add_lossless_argument
from liveris.kernel.service import Received, Service
from schemas import keys
from schemas.base import SchemaError
from schemas.messages import RisApplied, RisPose, UavState
from services.predictor.core import (
    DEFAULT_T_PRED_S,
    DelayEstimator,
    Predictor,
    PredictorConfig,
)

NAME = "predictor"


class PredictorService(Service):
    def __init__(self, config: PredictorConfig, bus: BusOptions) -> None:
        super().__init__(NAME, bus)
        self.config = config
        self.predictor = Predictor(config)
        self.delays = (
            DelayEstimator(config.t_pred_s, offset_s=config.ekf_lag_s)
            if config.t_pred_auto
            else None
        )
        # Called with each pose before it is published, by an optimizer in this process.
        self.on_pose: Callable[[RisPose, int], None] | None = None
        # False when a mav-ingest in this process hands states over (liveris chain).
        self.subscribe_states = True

    lossless = False  # BLOCK instead of DROP (replays, where every output is wanted)

    def declare(self) -> None:
        # --lossless is for replays: throughput over latency, so zenoh may batch.
        self.pub = self.publisher(
            keys.RIS_POSE_PRED, lossless=self.lossless, express=not self.lossless
        )
        # Lossless: the bias estimator must see every sample of a stationary phase.
        if self.subscribe_states:
            self.handle_inline(
                keys.UAV_STATE, UavState, self.handle, policy="fifo", throughput=self.lossless
            )
        if self.delays is not None:
            self.handle_inline(keys.RIS_APPLIED, RisApplied, self.handle_applied, policy="fifo")
        est = self.predictor.bias_estimator
        self.add_status(
            lambda: {
                "t_pred_s": self.t_pred_s(),
                "t_pred_auto": self.config.t_pred_auto,
                "delay_samples": self.delays.n if self.delays is not None else 0,
                "method": self.config.method,
                "stationary": est.stationary,
                "stationary_phases": est.phases,
                "gyro_bias_body_rad_s": est.bias.gyro_body_rad_s,
                "accel_bias_body_m_s2": est.bias.accel_body_m_s2,
            }
        )

    def handle_applied(self, item: Received) -> None:
        if item.msg.delay_ns is not None and self.delays is not None:
            self.delays.add(item.msg.delay_ns)

    def t_pred_s(self) -> float:
        return self.delays.t_pred_s() if self.delays is not None else self.config.t_pred_s

    def handle(self, item: Received) -> None:
        self.predict(item.msg, item.t_rx_ns)

    def take_state(self, state: UavState, t_rx_ns: int) -> None:
        """A state from a mav-ingest in this process (no bus hop, no decoding)."""
        self.count_in()
        self.predict(state, t_rx_ns)

    def predict(self, state: UavState, t_rx_ns: int) -> None:
        try:
            pose = self.predictor.step(state, self.t_pred_s())
        except SchemaError as exc:  # a state whose prediction is no message (a time too late)
            self.malformed(f"{keys.UAV_STATE} seq {state.seq}: no prediction: {exc}")
            return
        # Downstream in this process first: the bus copy is for everyone else.
        if self.on_pose is not None:
            self.on_pose(pose, t_rx_ns)
        self.publish(self.pub, pose)

    def run(self) -> None:
        wait_until_set(self.stop)  # samples are handled in zenoh's threads


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_lossless_argument(p)
    p.add_argument(
        "--t-pred",
        help="prediction horizon in s (default 0.013), or auto: the "
        "running median of the delay the driver measures",
    )
    p.add_argument("--method", choices=("forward", "last_ekf"), help="default forward")
    p.add_argument(
        "--ekf-lag",
        type=float,
        help="with --t-pred auto: the EKF's lag behind "
        "the truth, s, added to the measured delay (liveris eval reports it)",
    )


def make(args: argparse.Namespace, doc: dict[str, Any], bus: BusOptions) -> PredictorService:
    table = dict(section(doc, NAME))
    if args.t_pred is not None:
        table["t_pred_s"] = args.t_pred
    if table.get("t_pred_s") == "auto":
        table["t_pred_auto"] = True
        table["t_pred_s"] = DEFAULT_T_PRED_S
    elif isinstance(table.get("t_pred_s"), str):
        try:
            table["t_pred_s"] = float(table["t_pred_s"])
        except ValueError:
            raise ConfigError(
                f"predictor.t_pred_s: a number or auto, got {table['t_pred_s']!r}"
            ) from None
    if args.method is not None:
        table["method"] = args.method
    if args.ekf_lag is not None:
        table["ekf_lag_s"] = args.ekf_lag
    svc = PredictorService(build(PredictorConfig, table, NAME), bus)
    svc.lossless = args.lossless
    return svc
