"""optimizer shell: ris/pose_pred -> optimizer core -> ris/config; ris/mode switches modes.

A put on ris/mode with ``active``, ``off``, ``static`` or ``alternate`` (plain text or
``{"mode": "..."}``) changes the mode at once and ends any running schedule. The
built-in ``paper`` schedule is the paper's five phases (docs/scenarios.md, Schedule):
alternate, active, alternate, active, alternate, ``phase_s`` each (10 s in the paper),
timed from the first pose; after the last phase the optimizer holds the last mode.
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from liveris.kernel.config import require_positive
from liveris.kernel.declare import ServiceSpec, lossless, setting, table
from liveris.kernel.inbox import Backlog, wait_until_set
from liveris.kernel.options import BusOptions
from liveris.kernel.ris import RisSettings
from liveris.kernel.service import Received, Service
from schemas import keys
from schemas.messages import RisConfig, RisMode, RisPose
from services.optimizer.core import MODES, Optimizer, OptimizerConfig

NAME = "optimizer"
PAPER_SCHEDULE: tuple[RisMode, ...] = ("alternate", "active", "alternate", "active", "alternate")


@dataclass(frozen=True, slots=True)
class OptimizerSettings:
    ris: RisSettings = table("ris", RisSettings)
    mode: RisMode = setting("active", flag="--ris-mode", help="initial mode")
    schedule: Literal["none", "paper"] = setting(
        "none", help="built-in mode schedule (paper: the paper's five phases)"
    )
    phase_s: float = setting(10.0, help="schedule phase length, s")
    lossless: bool = lossless()
    # A pose that arrives this much later than the one before, relative to their own
    # times, belongs to a backlog (a frozen predictor or optimizer resumed) and is
    # skipped: with 13 ms of prediction it is long past when it is handled.
    max_pose_lag_jump_s: float = 0.05

    def __post_init__(self) -> None:
        if not (math.isfinite(self.phase_s) and 0.01 <= self.phase_s <= 86400):
            raise ValueError(f"phase_s: must be within [0.01, 86400] s, got {self.phase_s}")
        require_positive(self, "max_pose_lag_jump_s", at_most=10.0)

    def core_config(self) -> OptimizerConfig:
        return OptimizerConfig(
            link=self.ris.link(),
            geometry=self.ris.geometry,
            solver=self.ris.solver,
            mode=PAPER_SCHEDULE[0] if self.schedule == "paper" else self.mode,
            static_position_nwu_m=self.ris.preset.ris_target_nwu_m,
            static_yaw_nwu_rad=self.ris.static_yaw_nwu_rad,
        )


# The longest ris/mode payload looked at: '{"mode": "alternate"}' with room to spare.
MAX_MODE_BYTES = 256


def parse_mode(payload: bytes) -> str:
    if len(payload) > MAX_MODE_BYTES:
        raise ValueError(f"ris/mode: {len(payload)} bytes, more than {MAX_MODE_BYTES}")
    text = payload.decode("utf-8", errors="replace").strip()
    if text.startswith("{"):
        try:
            text = str(json.loads(text).get("mode", ""))
        except (ValueError, AttributeError, RecursionError):
            raise ValueError(f"ris/mode: not a mode: {text[:40]!r}") from None
    text = text.strip('"')
    if text not in MODES:
        raise ValueError(f"ris/mode: expected one of {', '.join(MODES)}, got {text[:40]!r}")
    return text


class OptimizerService(Service):
    def __init__(
        self,
        settings: OptimizerSettings,
        bus: BusOptions,
        on_config: Callable[[RisConfig, int], None] | None = None,
        subscribe_poses: bool = True,
    ) -> None:
        """``on_config``: a driver in this process, given each config before it is
        published; ``subscribe_poses`` False: a predictor in this process hands the
        poses over (``take_pose``: predict-optimize, chain)."""
        super().__init__(NAME, bus)
        self.settings = settings
        self.optimizer = Optimizer(settings.core_config())
        self.subscribe_poses = subscribe_poses
        self.on_config = on_config
        self.lossless = settings.lossless
        self._state_lock = threading.Lock()  # poses and mode switches touch one optimizer
        self.schedule = PAPER_SCHEDULE if settings.schedule == "paper" else ()
        self._schedule_t0_ns: int | None = None
        self.backlog = Backlog(settings.max_pose_lag_jump_s)

    def declare(self) -> None:
        # --lossless is for replays: throughput over latency, so zenoh may batch.
        self.pub = self.publisher(
            keys.RIS_CONFIG, lossless=self.lossless, express=not self.lossless
        )
        if self.subscribe_poses:
            # Latest-wins: a pose that waited behind a newer one is already in the past;
            # a replay wants a config for every pose.
            self.handle_inline(
                keys.RIS_POSE_PRED,
                RisPose,
                self.handle_pose,
                "fifo" if self.lossless else "latest",
                self._state_lock,
                throughput=self.lossless,
            )
        self.handle_inline(keys.RIS_MODE, None, self.handle_mode, "latest", self._state_lock)
        self.add_status(
            lambda: {
                "mode": self.optimizer.mode,
                "backlog_skipped": self.backlog.skipped,
                "solver": self.settings.ris.solver,
                "scenario": self.settings.ris.scenario,
                "schedule": "paper" if self.schedule else "none",
            }
        )

    def _apply_schedule(self, now_ns: int) -> None:
        if not self.schedule:
            return
        if self._schedule_t0_ns is None:
            self._schedule_t0_ns = now_ns
        phase = int((now_ns - self._schedule_t0_ns) / 1e9 // self.settings.phase_s)
        mode = self.schedule[min(phase, len(self.schedule) - 1)]
        if mode != self.optimizer.mode:
            self.optimizer.set_mode(mode)

    def handle_mode(self, item: Received) -> None:
        try:
            mode = parse_mode(item.payload)
        except ValueError as exc:
            self.malformed(str(exc))
            return
        self.schedule = ()  # a manual switch ends the built-in schedule
        self.optimizer.set_mode(mode)

    def handle_pose(self, item: Received) -> None:
        self.optimize(item.msg, item.t_rx_ns)

    def take_pose(self, pose: RisPose, t_rx_ns: int) -> None:
        """A pose from a predictor in this process (no bus hop)."""
        self.count_in()
        # Through the group: a mode switch that came meanwhile found the lock taken and
        # left its sample for the holder (it was lost in predict-optimize and chain).
        self.serialised(self._state_lock).run(lambda: self.optimize(pose, t_rx_ns))

    def optimize(self, pose: RisPose, t_rx_ns: int) -> None:
        if not self.lossless and not self.backlog.take(pose.t_target_ns, t_rx_ns):
            with self._lock:
                self.counters.dropped += 1  # shed, and counted where status shows it
            return
        self._apply_schedule(t_rx_ns)
        d = self.optimizer.update(pose.position_nwu_m, pose.attitude_nwu_rad)
        config = RisConfig(
            seq=pose.seq,
            bits=d.bits_str,
            hex=d.hex,
            mode=d.mode,
            solver=d.solver,
            h_eff_db=d.h_eff_db,
            c_rad=d.c_rad,
            kind=d.kind,
            t_target_ns=pose.t_target_ns,
            t_source_ns=pose.t_target_ns - pose.t_pred_ns,
        )
        if self.on_config is not None:
            self.on_config(config, t_rx_ns)
        self.publish(self.pub, config)

    def run(self) -> None:
        wait_until_set(self.stop)  # samples are handled in zenoh's threads


SPEC = ServiceSpec(
    verb=NAME,
    summary="ris/pose_pred -> RIS pattern on ris/config",
    settings=OptimizerSettings,
    table=NAME,
    publishes=(keys.RIS_CONFIG,),
    subscribes=(keys.RIS_POSE_PRED, keys.RIS_MODE),
    make=OptimizerService,
)
