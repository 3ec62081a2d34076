"""The RIS and its channel (paper sections "System Model" and "RIS Optimization"): the
element layout, the LoS cascaded channel and the two solvers. Pure: no I/O. Shared by
the optimizer, the driver's static fallback, the simulated VNA and the analysis.

Channel (eq. 2): h_m = (c / 4 pi nu)^2 / (d_h d_g) * exp(j 2 pi (d_h + d_g) / lambda).
An element in state 0 reflects with theta = 1, in state 1 (180 deg) with
theta = -A, A = 0.5012 (-3 dB). h_eff = sum_m h_m theta_m (eq. 1).

Solvers:
  paper  the 8 common phases C of eq. (15), rounding rd(.), best |h_eff| (eq. 16)
  exact  the global optimum over all 2^M patterns by the arc sweep of
         docs/channel-and-solver.md (The exact solver), O(M log M)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from liveris.kernel.declare import setting
from liveris.kernel.frames import V3, euler_zyx_to_matrix, frd_to_flu
from liveris.kernel.scenarios import SCENARIOS, Scenario, get_scenario
from schemas.messages import Solver

SPEED_OF_LIGHT_M_S = 299_792_458.0
DEFAULT_CARRIER_HZ = 5.385e9
# Reflection amplitude of the 180 deg state: the paper's 3 dB loss.
DEFAULT_AMPLITUDE_180 = 0.5012
TWO_PI = 2 * math.pi
# Eq. (15): the paper's candidate common phases.
PAPER_C_RAD = np.arange(8) * (math.pi / 4)

ElementOrder = Literal["row_major", "column_major"]
# The most elements a board may have: 1024 hex digits a command, far past any 1-bit
# RIS built (the paper's has 120), and a channel of a few MB at most.
MAX_ELEMENTS = 4096
# Carriers from 1 MHz to 1 THz: past that the wavelength or the 1/nu^2 factor of eq. (2)
# is no number a channel is made of.
CARRIER_RANGE_HZ = (1e6, 1e12)
# The paper's RIS centre: 265 mm below the body origin, no x-y offset (body FRD).
DEFAULT_LEVER_ARM_FRD_M: V3 = (0.0, 0.0, 0.265)


@dataclass(frozen=True, slots=True)
class RisGeometry:
    """Element layout on the RIS plane (docs/ris-board.md, Element layout: 10 x 12).

    The plane is the body x-y plane. Columns run along body +x (forward) at
    ``pitch_x_m``, rows along body +y (FRD: right) at ``pitch_y_m``, centred on the
    RIS centre. Element 0 is the rear-left corner and the pattern's MSB;
    ``row_major``: n = row * cols + col, ``column_major``: n = col * rows + row.
    """

    rows: int = 12
    cols: int = 10
    pitch_x_m: float = 0.020
    pitch_y_m: float = 0.013
    lever_arm_frd_m: V3 = DEFAULT_LEVER_ARM_FRD_M
    order: ElementOrder = "row_major"
    amplitude_180: float = DEFAULT_AMPLITUDE_180

    def __post_init__(self) -> None:
        for name in ("rows", "cols"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool):
                raise ValueError(f"geometry.{name}: a whole number, got {value!r:.40}")
        if self.rows < 1 or self.cols < 1 or self.rows * self.cols > MAX_ELEMENTS:
            raise ValueError(
                f"geometry.rows/cols: 1 to {MAX_ELEMENTS} elements, got {self.rows} x {self.cols}"
            )
        for name in ("pitch_x_m", "pitch_y_m"):
            value = getattr(self, name)
            # below a metre: an element is a fraction of a wavelength, never a building
            if not (isinstance(value, int | float) and math.isfinite(value) and 0 < value <= 1):
                raise ValueError(f"geometry.{name}: a length in (0, 1] m, got {value!r:.40}")
        if self.order not in ("row_major", "column_major"):
            raise ValueError(f"geometry.order: row_major or column_major, got {self.order!r}")
        lever = self.lever_arm_frd_m
        if not (
            isinstance(lever, tuple | list)
            and len(lever) == 3
            and all(isinstance(c, int | float) and math.isfinite(c) and abs(c) <= 10 for c in lever)
        ):
            raise ValueError(
                f"geometry.lever_arm_frd_m: three numbers within ±10 m, got {lever!r:.60}"
            )
        a = self.amplitude_180
        if not (isinstance(a, int | float) and not isinstance(a, bool) and 0 <= a <= 1):
            raise ValueError(f"geometry.amplitude_180: must be in [0, 1], got {self.amplitude_180}")

    @property
    def n_elements(self) -> int:
        return self.rows * self.cols

    def element_offsets_frd_m(self) -> np.ndarray:
        """(M, 3) element positions relative to the RIS centre, body FRD, in index order."""
        col = (np.arange(self.cols) - (self.cols - 1) / 2) * self.pitch_x_m
        row = (np.arange(self.rows) - (self.rows - 1) / 2) * self.pitch_y_m
        if self.order == "row_major":
            x, y = np.meshgrid(col, row)  # index [row, col]
        else:
            y, x = np.meshgrid(row, col)  # index [col, row]
        return np.column_stack([x.ravel(), y.ravel(), np.zeros(self.n_elements)])

    def element_offsets_flu_m(self) -> np.ndarray:
        return self.element_offsets_frd_m() * np.array(frd_to_flu((1.0, 1.0, 1.0)))


def grid_geometry(n_elements: int) -> RisGeometry:
    """A near-square grid of the default pitches, for M other than 120 (benchmarks)."""
    if n_elements == 120:
        return RisGeometry()
    cols = round(math.sqrt(n_elements))
    while n_elements % cols:
        cols -= 1
    return RisGeometry(rows=n_elements // cols, cols=cols)


@dataclass(frozen=True, slots=True)
class Link:
    """Tx and Rx antenna positions (NWU, m) and the carrier."""

    tx_nwu_m: V3
    rx_nwu_m: V3
    carrier_hz: float = DEFAULT_CARRIER_HZ

    def __post_init__(self) -> None:
        for name in ("tx_nwu_m", "rx_nwu_m"):
            v = getattr(self, name)
            if len(v) != 3 or not all(math.isfinite(c) for c in v):
                raise ValueError(f"{name}: must be three finite numbers")
        lo, hi = CARRIER_RANGE_HZ
        if not (math.isfinite(self.carrier_hz) and lo <= self.carrier_hz <= hi):
            raise ValueError(f"carrier_hz: must be in [{lo:g}, {hi:g}] Hz, got {self.carrier_hz}")


class ChannelModel:
    """Eq. (2) for one geometry and link; precomputes what does not depend on the pose."""

    def __init__(self, geometry: RisGeometry, link: Link) -> None:
        self.geometry = geometry
        self.link = link
        self._offsets_flu = geometry.element_offsets_flu_m()
        self._offsets_flu_t = np.ascontiguousarray(self._offsets_flu.T)
        self._o2 = (self._offsets_flu**2).sum(axis=1)
        self._ends = np.array([link.tx_nwu_m, link.rx_nwu_m], dtype=float)
        self._k = TWO_PI * link.carrier_hz / SPEED_OF_LIGHT_M_S
        self._gain = (SPEED_OF_LIGHT_M_S / (4 * math.pi * link.carrier_hz)) ** 2

    def element_positions_nwu_m(self, position_nwu_m: V3, attitude_nwu_rad: V3) -> np.ndarray:
        R = euler_zyx_to_matrix(*attitude_nwu_rad)
        return self._offsets_flu @ R.T + np.asarray(position_nwu_m, dtype=float)

    def cascaded(self, position_nwu_m: V3, attitude_nwu_rad: V3) -> np.ndarray:
        """h_m g_m for every element at the RIS pose (centre position, ZYX attitude, NWU)."""
        # |p + R o - a|^2 = |p - a|^2 + |o|^2 + 2 o . R^T (p - a): one (2, 3) x (3, M)
        # product for both links instead of forming the (M, 3) element positions.
        R = euler_zyx_to_matrix(*attitude_nwu_rad)
        rel = np.asarray(position_nwu_m, dtype=float) - self._ends  # rows: p - tx, p - rx
        d = np.sqrt(
            (rel * rel).sum(axis=1)[:, None] + self._o2 + 2 * ((rel @ R) @ self._offsets_flu_t)
        )
        return (self._gain / (d[0] * d[1])) * np.exp(1j * self._k * (d[0] + d[1]))


@dataclass(frozen=True, slots=True)
class Solution:
    bits: np.ndarray  # bool (M,), True = 180 deg state
    h_eff: complex
    c_rad: float

    @property
    def h_eff_db(self) -> float:
        return 20 * math.log10(abs(self.h_eff)) if self.h_eff != 0 else -math.inf


def h_effective(h: np.ndarray, bits: np.ndarray, amplitude_180: float) -> complex:
    """Eq. (1): sum of h_m theta_m, theta = 1 for state 0 and -A for state 1."""
    return complex(h.sum() - (1 + amplitude_180) * h[bits].sum())


# Rows (cos C, sin C): Re(h e^{-jC}) = cos C Re h + sin C Im h for every C at once.
_PAPER_DIRECTIONS = np.column_stack([np.cos(PAPER_C_RAD), np.sin(PAPER_C_RAD)])
# A crossing closer than this (rad) to the sweep's start could have its side misjudged
# by rounding; sin(1e-9) is still seven orders above the float epsilon.
_SAFE_START_RAD = 1e-9


def solve_paper(h: np.ndarray, amplitude_180: float = DEFAULT_AMPLITUDE_180) -> Solution:
    """Eq. (16): for each C of eq. (15), phi_m = C - arg h_m rounded by rd(.); best |h_eff|.

    rd(C - arg h_m) = pi exactly when cos(C - arg h_m) < 0, i.e. Re(h_m e^{-jC}) < 0,
    so all 8 candidates are one (8, 2) x (2, M) product. (On rd's boundary
    tau = pi/2 the real part is 0 and both states score the same.)
    """
    re_im = np.vstack([h.real, h.imag])
    bits = (_PAPER_DIRECTIONS @ re_im) < 0
    sums = h.sum() - (1 + amplitude_180) * (bits @ h)
    best = int(np.argmax(sums.real**2 + sums.imag**2))
    return Solution(bits[best], complex(sums[best]), float(PAPER_C_RAD[best]))


def solve_exact(h: np.ndarray, amplitude_180: float = DEFAULT_AMPLITUDE_180) -> Solution:
    """The global optimum of |sum h_m theta_m| over theta_m in {1, -A}.

    For a direction C the best pattern is bit_m = [Re(h_m e^{-jC}) < 0], and the
    optimum is such a pattern for some C (take C = arg of the optimal sum). bit_m flips
    where C crosses arg h_m +- pi/2: two antipodal points, so each element flips once in
    any half turn (c0, c0 + pi) and flips back in the next. Sort the M crossings of one
    half turn, sweep both halves with a running sum, keep the best arc and rebuild its
    pattern from the flips: O(M log M), each of the 2M arcs scored once.
    """
    M = h.size
    if M == 0:
        return Solution(np.zeros(0, dtype=bool), 0j, 0.0)
    phi = np.angle(h)
    c0 = 0.0
    w = np.mod(phi + math.pi / 2, math.pi)  # crossing positions after c0 = 0
    order = np.argsort(w)
    first, last = w[order[0]], w[order[-1]]
    if first < _SAFE_START_RAD or math.pi - last < _SAFE_START_RAD:
        # Start in the middle of the widest gap instead (rare: a crossing at ~0).
        ws = w[order]
        gaps = np.diff(ws, append=ws[0] + math.pi)
        g = int(np.argmax(gaps))
        c0 = float(ws[g] + gaps[g] / 2)
        w = np.mod(phi + math.pi / 2 - c0, math.pi)
        order = np.argsort(w)
    bits0 = (h * complex(math.cos(c0), -math.sin(c0))).real < 0 if c0 else h.real < 0
    step = (1 + amplitude_180) * h
    s0 = h.sum() - step[bits0].sum()
    # A bit at 1 (theta = -A) turning 0 adds step, a bit at 0 turning 1 subtracts it.
    d = np.where(bits0, step, -step)[order]
    run = np.cumsum(d)
    sums = s0 + np.concatenate([run, run[-1] - run])
    i = int(np.argmax(sums.real**2 + sums.imag**2))
    flip = np.zeros(M, dtype=bool)
    if i < M:
        flip[order[: i + 1]] = True
    else:
        flip[:] = True
        flip[order[: i - M + 1]] = False
    bits = bits0 ^ flip
    h_eff = h_effective(h, bits, amplitude_180)
    return Solution(bits, h_eff, math.atan2(h_eff.imag, h_eff.real) % TWO_PI)


SOLVERS = {"paper": solve_paper, "exact": solve_exact}


def bits_to_str(bits: np.ndarray) -> str:
    # ASCII '0' + bit, as bytes: a character-by-character join cost 4 % of a replay.
    return (np.asarray(bits, dtype=np.uint8) + 48).tobytes().decode("ascii")


def static_bits(
    geometry: RisGeometry, link: Link, solver: Solver, position_nwu_m: V3, yaw_nwu_rad: float
) -> np.ndarray:
    """Static mode's pattern: the optimum for the RIS level at a fixed pose."""
    h = ChannelModel(geometry, link).cascaded(position_nwu_m, (0.0, 0.0, yaw_nwu_rad))
    return SOLVERS[solver](h, geometry.amplitude_180).bits


@dataclass(frozen=True, slots=True)
class RisSettings:
    """The RIS, its link and how its pattern is solved: the ``[ris]`` table, one for
    the optimizer, the driver's static fallback and the simulated lab, so that they
    cannot disagree on where the antennas are or which pattern is the static one."""

    scenario: str = setting(
        "ii", help=f"scenario preset ({', '.join(SCENARIOS)}): antennas and the RIS target"
    )
    # Explicit antenna positions (NWU, m) override the scenario's.
    tx_nwu_m: V3 | None = None
    rx_nwu_m: V3 | None = None
    carrier_hz: float = setting(DEFAULT_CARRIER_HZ, help="carrier frequency, Hz")
    solver: Solver = setting("paper", help="paper: the 8 common phases of eq. (15); exact")
    # Static mode's pose: the scenario's RIS target, level, at this yaw.
    static_yaw_nwu_rad: float = 0.0
    geometry: RisGeometry = field(default_factory=RisGeometry)

    def __post_init__(self) -> None:
        # Every field checked here, whatever its source: a recording's metadata is read
        # back into this table by `liveris eval`, and a value no flag could give (a
        # solver "garbage", a scenario 5) failed only at the first solve.
        if not isinstance(self.scenario, str):
            raise ValueError(f"scenario: a name, got {self.scenario!r:.40}")
        try:
            get_scenario(self.scenario)
        except ValueError as exc:
            raise ValueError(f"scenario: {exc}") from None
        if self.solver not in SOLVERS:
            raise ValueError(f"solver: one of {', '.join(SOLVERS)}, got {self.solver!r:.40}")
        yaw = self.static_yaw_nwu_rad
        if not (isinstance(yaw, int | float) and not isinstance(yaw, bool) and math.isfinite(yaw)):
            raise ValueError(f"static_yaw_nwu_rad: a finite angle, got {yaw!r:.40}")
        if not isinstance(self.geometry, RisGeometry):
            raise ValueError("geometry: a [ris.geometry] table")
        self.link()  # positions and carrier checked here, not at the first pose

    @property
    def preset(self) -> Scenario:
        return get_scenario(self.scenario)

    def link(self) -> Link:
        s = self.preset
        return Link(self.tx_nwu_m or s.tx_nwu_m, self.rx_nwu_m or s.rx_nwu_m, self.carrier_hz)

    def static_bits(self) -> np.ndarray:
        return static_bits(
            self.geometry,
            self.link(),
            self.solver,
            self.preset.ris_target_nwu_m,
            self.static_yaw_nwu_rad,
        )
