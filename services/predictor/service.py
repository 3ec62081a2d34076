"""predictor shell: uav/state -> predictor core -> ris/pose_pred."""

from __future__ import annotations

from collections.abc import Callable

from liveris.kernel.declare import ServiceSpec
from liveris.kernel.inbox import wait_until_set
from liveris.kernel.options import BusOptions
from liveris.kernel.service import Received, Service
from schemas import keys
from schemas.base import SchemaError
from schemas.messages import RisApplied, RisPose, UavState
from services.predictor.core import DelayEstimator, Predictor, PredictorConfig

NAME = "predictor"


class PredictorService(Service):
    def __init__(
        self,
        config: PredictorConfig,
        bus: BusOptions,
        on_pose: Callable[[RisPose, int], None] | None = None,
        subscribe_states: bool = True,
    ) -> None:
        """``on_pose``: an optimizer in this process, given each pose before it is
        published; ``subscribe_states`` False: a mav-ingest in this process hands the
        states over (``take_state``, liveris chain)."""
        super().__init__(NAME, bus)
        self.config = config
        self.predictor = Predictor(config)
        self.delays = (
            DelayEstimator(config.fixed_t_pred_s, offset_s=config.ekf_lag_s)
            if config.auto
            else None
        )
        self.on_pose = on_pose
        self.subscribe_states = subscribe_states
        self.lossless = config.lossless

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
                "t_pred_auto": self.config.auto,
                "delay_samples": self.delays.n if self.delays is not None else 0,
                "method": self.config.method,
                "stationary": est.stationary,
                "stationary_phases": est.phases,
                # refused states (also in "refused"): a part behind the state's newest,
                # or sampled too long before the state was read
                "refused_part_age": self.predictor.refused["part_age"],
                "refused_stale": self.predictor.refused["stale"],
                "gyro_bias_body_rad_s": est.bias.gyro_body_rad_s,
                "accel_bias_body_m_s2": est.bias.accel_body_m_s2,
            }
        )

    def handle_applied(self, item: Received) -> None:
        if item.msg.delay_ns is not None and self.delays is not None:
            self.delays.add(item.msg.delay_ns)

    def t_pred_s(self) -> float:
        return self.delays.t_pred_s() if self.delays is not None else self.config.fixed_t_pred_s

    def handle(self, item: Received) -> None:
        self.predict(item.msg, item.t_rx_ns)

    def take_state(self, state: UavState, t_rx_ns: int) -> None:
        """A state from a mav-ingest in this process (no bus hop, no decoding)."""
        self.count_in()
        self.predict(state, t_rx_ns)

    def predict(self, state: UavState, t_rx_ns: int) -> None:
        why = self.predictor.check(state)
        if why is not None:  # not used at all: no pose, no bias sample
            self.refused(f"{keys.UAV_STATE} seq {state.seq}: {why.text}")
            return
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


SPEC = ServiceSpec(
    verb=NAME,
    summary="uav/state -> predicted RIS pose on ris/pose_pred",
    settings=PredictorConfig,
    table=NAME,
    publishes=(keys.RIS_POSE_PRED,),
    subscribes=(keys.UAV_STATE,),
    make=PredictorService,
    feedback=(keys.RIS_APPLIED,),  # with --t-pred auto: the driver's measured delays
)
