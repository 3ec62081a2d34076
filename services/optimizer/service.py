"""optimizer shell: ris/pose_pred -> optimizer core -> ris/config; ris/mode switches modes.

A put on ris/mode with ``active``, ``off``, ``static`` or ``alternate`` (plain text or
``{"mode": "..."}``) changes the mode at once and ends any running schedule. The
built-in ``paper`` schedule is the paper's five phases (docs/scenarios.md, Schedule):
alternate, active, alternate, active, alternate, ``phase_s`` each (10 s in the paper),
timed from the first pose; after the last phase the optimizer holds the last mode.
"""

from __future__ import annotations

import argparse
import json
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

from liveris.kernel.config import build, require_positive, section
from liveris.kernel.frames import V3
from liveris.kernel.inbox import Backlog, wait_until_set
from liveris.kernel.options import BusOptions, add_lossless_argument
from liveris.kernel.ris import DEFAULT_CARRIER_HZ, Link, RisGeometry
from liveris.kernel.scenarios import get_scenario
from liveris.kernel.service import Received, Service
from schemas import keys
from schemas.messages import RisConfig, RisMode, RisPose, Solver
from services.optimizer.core import MODES, Optimizer, OptimizerConfig

NAME = "optimizer"
PAPER_SCHEDULE: tuple[RisMode, ...] = ("alternate", "active", "alternate", "active", "alternate")


@dataclass(frozen=True, slots=True)
class OptimizerSettings:
    scenario: str = "ii"
    # Explicit antenna positions (NWU, m) override the scenario's.
    tx_nwu_m: V3 | None = None
    rx_nwu_m: V3 | None = None
    carrier_hz: float = DEFAULT_CARRIER_HZ
    solver: Solver = "paper"
    mode: RisMode = "active"
    schedule: Literal["none", "paper"] = "none"
    phase_s: float = 10.0
    static_yaw_nwu_rad: float = 0.0
    geometry: RisGeometry = field(default_factory=RisGeometry)
    # A pose that arrives this much later than the one before, relative to their own
    # times, belongs to a backlog (a frozen predictor or optimizer resumed) and is
    # skipped: with 13 ms of prediction it is long past when it is handled.
    max_pose_lag_jump_s: float = 0.05

    def __post_init__(self) -> None:
        try:
            get_scenario(self.scenario)
        except ValueError as exc:
            raise ValueError(f"scenario: {exc}") from None
        if not (math.isfinite(self.phase_s) and self.phase_s > 0):
            raise ValueError(f"phase_s: must be positive, got {self.phase_s}")
        require_positive(self, "max_pose_lag_jump_s", at_most=10.0)

    def core_config(self) -> OptimizerConfig:
        s = get_scenario(self.scenario)
        return OptimizerConfig(
            link=Link(self.tx_nwu_m or s.tx_nwu_m, self.rx_nwu_m or s.rx_nwu_m, self.carrier_hz),
            geometry=self.geometry,
            solver=self.solver,
            mode=PAPER_SCHEDULE[0] if self.schedule == "paper" else self.mode,
            static_position_nwu_m=s.ris_target_nwu_m,
            static_yaw_nwu_rad=self.static_yaw_nwu_rad,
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
    def __init__(self, settings: OptimizerSettings, bus: BusOptions) -> None:
        super().__init__(NAME, bus)
        self.settings = settings
        self.optimizer = Optimizer(settings.core_config())
        # False when a predictor in this process hands poses over directly.
        self.subscribe_poses = True
        # Called with each config before it is published, by a driver in this process.
        self.on_config: Callable[[RisConfig, int], None] | None = None
        self._state_lock = threading.Lock()  # poses and mode switches touch one optimizer
        self.schedule = PAPER_SCHEDULE if settings.schedule == "paper" else ()
        self._schedule_t0_ns: int | None = None
        self.backlog = Backlog(settings.max_pose_lag_jump_s)

    lossless = False  # BLOCK instead of DROP (replays, where every output is wanted)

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
                "solver": self.settings.solver,
                "scenario": self.settings.scenario,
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


def add_arguments(p: argparse.ArgumentParser, lossless: bool = True) -> None:
    if lossless:  # False when a predictor's arguments already added it
        add_lossless_argument(p)
    p.add_argument("--scenario", help="scenario preset i, ii, iii (default ii)")
    p.add_argument("--solver", choices=("paper", "exact"))
    p.add_argument("--ris-mode", choices=MODES, help="initial mode (default active)")
    p.add_argument("--schedule", choices=("none", "paper"), help="built-in mode schedule")
    p.add_argument("--phase-s", type=float, help="schedule phase length, s (default 10)")


def make(args: argparse.Namespace, doc: dict[str, Any], bus: BusOptions) -> OptimizerService:
    table = dict(section(doc, NAME))
    for arg, key in (
        ("scenario", "scenario"),
        ("solver", "solver"),
        ("ris_mode", "mode"),
        ("schedule", "schedule"),
        ("phase_s", "phase_s"),
    ):
        if getattr(args, arg) is not None:
            table[key] = getattr(args, arg)
    svc = OptimizerService(build(OptimizerSettings, table, NAME), bus)
    svc.lossless = args.lossless
    return svc
