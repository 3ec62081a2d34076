"""The optimizer's core: modes (active, off, static, alternate) over the solvers of
liveris.kernel.ris (paper sections "RIS Optimization" and "Experimental Validation").
Pure: no I/O."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from liveris.kernel.frames import V3
from liveris.kernel.ris import (
    SOLVERS,
    TWO_PI,
    ChannelModel,
    Link,
    RisGeometry,
    bits_to_str,
    h_effective,
    static_bits,
)
from schemas.messages import ConfigKind, RisMode, Solver, bits_to_hex


@dataclass(frozen=True, slots=True)
class Decision:
    """What the optimizer publishes for one pose."""

    bits: np.ndarray
    h_eff: complex
    c_rad: float
    kind: ConfigKind
    mode: RisMode
    solver: Solver

    @property
    def bits_str(self) -> str:
        return bits_to_str(self.bits)

    @property
    def hex(self) -> str:
        return bits_to_hex(self.bits_str)

    @property
    def h_eff_db(self) -> float:
        return 20 * math.log10(abs(self.h_eff)) if self.h_eff != 0 else -math.inf


@dataclass(frozen=True, slots=True)
class OptimizerConfig:
    link: Link
    geometry: RisGeometry = field(default_factory=RisGeometry)
    solver: Solver = "paper"
    mode: RisMode = "active"
    # Static mode's pose: the scenario's RIS target, level, at static_yaw_nwu_rad.
    static_position_nwu_m: V3 = (0.0, 0.0, 2.0)
    static_yaw_nwu_rad: float = 0.0

    def __post_init__(self) -> None:
        if self.solver not in SOLVERS:
            raise ValueError(f"solver: must be {' or '.join(SOLVERS)}, got {self.solver!r}")
        if self.mode not in MODES:
            raise ValueError(f"mode: must be one of {', '.join(MODES)}, got {self.mode!r}")


MODES: tuple[RisMode, ...] = ("active", "off", "static", "alternate")


class Optimizer:
    """Turns predicted poses into patterns under the current mode.

    ``alternate`` toggles between the active optimum and the off-state on every update,
    starting with the optimum, as in the paper's evaluation phases.
    """

    def __init__(self, config: OptimizerConfig) -> None:
        self.config = config
        self.channel = ChannelModel(config.geometry, config.link)
        self._solve = SOLVERS[config.solver]
        self._amp = config.geometry.amplitude_180
        self.mode: RisMode = config.mode
        self._toggle = 0
        self.static_bits = static_bits(
            config.geometry,
            config.link,
            config.solver,
            config.static_position_nwu_m,
            config.static_yaw_nwu_rad,
        )
        self.off_bits = np.zeros(config.geometry.n_elements, dtype=bool)

    def set_mode(self, mode: str) -> None:
        if mode not in MODES:
            raise ValueError(f"mode: must be one of {', '.join(MODES)}, got {mode!r}")
        if mode != self.mode:
            self._toggle = 0
        self.mode = mode  # type: ignore[assignment]

    def update(self, position_nwu_m: V3, attitude_nwu_rad: V3) -> Decision:
        h = self.channel.cascaded(position_nwu_m, attitude_nwu_rad)
        mode = self.mode
        kind: ConfigKind
        if mode == "alternate":
            kind = "optimal" if self._toggle % 2 == 0 else "off"
            self._toggle += 1
        else:
            kind = {"active": "optimal", "off": "off", "static": "static"}[mode]
        if kind == "optimal":
            sol = self._solve(h, self._amp)
            return Decision(sol.bits, sol.h_eff, sol.c_rad, kind, mode, self.config.solver)
        bits = self.off_bits if kind == "off" else self.static_bits
        h_eff = h_effective(h, bits, self._amp)
        c = math.atan2(h_eff.imag, h_eff.real) % TWO_PI
        return Decision(bits, h_eff, c, kind, mode, self.config.solver)
