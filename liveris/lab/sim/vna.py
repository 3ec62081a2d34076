"""S21 of the time-gated RIS path as the VNA would see it. Pure: no I/O.

Deliberately not the optimizer's model (reality is not either):
  - every frequency point of the sweep (5.225-5.875 GHz, 201 points) with its own
    wavelength, so the pattern tuned for 5.385 GHz is only tuned there;
  - horn antennas (LB-187-15, >= 16.35 dBi) pointed at the RIS target, with a cos^q
    power pattern of ``horn_hpbw_deg`` half-power beamwidth, seen from each element;
  - the board's states are not ideal: state 1 reflects -3 dB and pi + ``phase_slope``
    (f - ``f180_hz``) (the open board's 180 deg point is 5.53 GHz), each element with
    a fixed random amplitude and phase spread;
  - a fixed system loss (cables, connectors, time-gate) and a complex noise floor;
  - what the time gate keeps besides the elements (docs/simulation.md, What the gate
    keeps): the drone body as a point scatterer, the direct Tx-Rx path through the
    horns' patterns, and a static room residual, each weighted by the gate at its
    delay relative to the RIS path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from liveris.kernel.declare import setting, table
from liveris.kernel.frames import V3, euler_zyx_to_matrix, frd_to_flu
from liveris.kernel.ris import SPEED_OF_LIGHT_M_S, RisGeometry, RisSettings

DEFAULT_FREQS_HZ = np.linspace(5.225e9, 5.875e9, 201)
# Static reflections the gate keeps besides the body and the direct path: a few, each
# its own delay inside the gate (docs/simulation.md, What the gate keeps).
ROOM_PATHS = 3


def gate_weight(excess_delay_s: float, width_ns: float, rejection_db: float) -> float:
    """Amplitude a path keeps through the time gate, by its delay relative to the gate's
    centre (the RIS path at the target): 1 within half the width, the rejection beyond
    (docs/simulation.md, What the gate keeps: a rectangle, its edges not modelled)."""
    if abs(excess_delay_s) <= width_ns * 1e-9 / 2:
        return 1.0
    return 10 ** (rejection_db / 20)


@dataclass(frozen=True, slots=True)
class VnaConfig:
    seed: int = setting(2, help="element spread and noise seed")
    f_start_hz: float = 5.225e9
    f_stop_hz: float = 5.875e9
    points: int = 201
    horn_gain_dbi: float = 16.35
    horn_hpbw_deg: float = 30.0
    state1_amplitude: float = 0.5012  # -3 dB at the carrier
    f180_hz: float = 5.53e9
    phase_slope_rad_per_ghz: float = -1.2
    element_amplitude_spread: float = 0.05  # relative std
    element_phase_spread_rad: float = math.radians(5.0)
    # Chosen so the levels land where the paper measured them (about -50 dB in
    # scenario (i), -60 dB in (ii)); the idealised channel alone is ~20 dB hotter.
    system_loss_db: float = 20.0
    noise_floor_db: float = -100.0
    rate_hz: float = 50.0
    # What the time gate keeps (docs/simulation.md, What the gate keeps). The gate is
    # the paper's 61-71 ns, centred on the RIS path's delay at the target.
    gate_width_ns: float = 10.0
    gate_rejection_db: float = -50.0  # what a path outside the gate keeps
    residual: bool = setting(
        True, flag="--no-residual", help="leave out the gate's residual (body, direct, room)"
    )
    # The drone's bistatic RCS (frame, arms, motors, battery, legs), isotropic.
    body_rcs_dbsm: float = -15.0
    # The horns' wide-angle level below the peak (cos^q alone falls to nothing).
    horn_sidelobe_db: float = -25.0
    # Static reflections in the gate (mount, floor, stands), at S21 after the loss.
    room_residual_db: float = -90.0
    # Where the antennas and the RIS target are: the optimizer's own [ris] table (the
    # model of the channel differs on purpose, the room does not).
    ris: RisSettings = table("ris", RisSettings)

    @property
    def carrier_hz(self) -> float:
        """The link's carrier ([ris] carrier_hz): the frequency S21 is reported at."""
        return self.ris.carrier_hz

    def __post_init__(self) -> None:
        if not 1 <= self.points <= 100_001 or not self.f_start_hz < self.f_stop_hz:
            raise ValueError(
                "points/f_start_hz/f_stop_hz: an increasing band of 1 to 100001 points"
            )
        if not 0 <= self.seed < 2**63:
            raise ValueError(f"seed: must be in 0..2**63-1, got {self.seed}")
        # a horn narrower than a degree is no horn (1e-300 divided by zero)
        if not (1 <= self.horn_hpbw_deg < 180):
            raise ValueError(f"horn_hpbw_deg: must be in [1, 180), got {self.horn_hpbw_deg}")
        if not (0 <= self.state1_amplitude <= 1):  # a passive element reflects at most all
            raise ValueError(f"state1_amplitude: must be in [0, 1], got {self.state1_amplitude}")
        if not (0 <= self.element_amplitude_spread <= 1):
            raise ValueError(
                "element_amplitude_spread: a relative std in [0, 1], got "
                f"{self.element_amplitude_spread}"
            )
        if not (math.isfinite(self.rate_hz) and 0.1 <= self.rate_hz <= 10_000):
            raise ValueError(f"rate_hz: must be in [0.1, 10000], got {self.rate_hz}")
        if not (math.isfinite(self.gate_width_ns) and 0 < self.gate_width_ns <= 1000):
            raise ValueError(f"gate_width_ns: must be in (0, 1000], got {self.gate_width_ns}")
        if not (-200 <= self.gate_rejection_db <= 0):
            raise ValueError(
                f"gate_rejection_db: must be in [-200, 0] dB, got {self.gate_rejection_db}"
            )
        if not (-200 <= self.horn_sidelobe_db <= 0):
            raise ValueError(
                f"horn_sidelobe_db: must be in [-200, 0] dB, got {self.horn_sidelobe_db}"
            )
        if not (-200 <= self.body_rcs_dbsm <= 20):
            raise ValueError(f"body_rcs_dbsm: must be in [-200, 20] dBsm, got {self.body_rcs_dbsm}")
        if not (-300 <= self.room_residual_db <= 0):
            raise ValueError(
                f"room_residual_db: must be in [-300, 0] dB, got {self.room_residual_db}"
            )
        for name in ("horn_gain_dbi", "system_loss_db", "noise_floor_db"):
            if not abs(getattr(self, name)) <= 1000:  # dB: 10^100 either way at most
                raise ValueError(f"{name}: must be within ±1000 dB, got {getattr(self, name)}")
        if not self.f_start_hz <= self.carrier_hz <= self.f_stop_hz:
            raise ValueError(
                f"ris.carrier_hz: {self.carrier_hz:g} Hz is outside the swept band "
                f"[{self.f_start_hz:g}, {self.f_stop_hz:g}] Hz"
            )


class VnaModel:
    def __init__(
        self,
        config: VnaConfig,
        tx_nwu_m: V3,
        rx_nwu_m: V3,
        aim_nwu_m: V3,
        geometry: RisGeometry | None = None,
    ) -> None:
        self.config = c = config
        geometry = geometry or RisGeometry()
        self.freqs_hz = np.linspace(c.f_start_hz, c.f_stop_hz, c.points)
        self.i_carrier = int(np.argmin(np.abs(self.freqs_hz - c.carrier_hz)))
        self.k = 2 * math.pi * self.freqs_hz / SPEED_OF_LIGHT_M_S  # (F,)
        self.offsets_flu = geometry.element_offsets_flu_m()
        self.tx = np.asarray(tx_nwu_m, dtype=float)
        self.rx = np.asarray(rx_nwu_m, dtype=float)
        aim = np.asarray(aim_nwu_m, dtype=float)
        self.tx_axis = (aim - self.tx) / np.linalg.norm(aim - self.tx)
        self.rx_axis = (aim - self.rx) / np.linalg.norm(aim - self.rx)
        self.q = math.log(0.5) / math.log(math.cos(math.radians(c.horn_hpbw_deg / 2)))
        self.g0 = 10 ** (c.horn_gain_dbi / 10)
        rng = np.random.default_rng(c.seed)
        M = geometry.n_elements
        amp = 1 + c.element_amplitude_spread * rng.standard_normal((2, M))
        phase = c.element_phase_spread_rad * rng.standard_normal((2, M))
        phase1 = math.pi + c.phase_slope_rad_per_ghz * (self.freqs_hz - c.f180_hz) / 1e9
        # (state, F, M) reflection coefficients
        self.gamma = np.empty((2, c.points, M), dtype=complex)
        self.gamma[0] = amp[0] * np.exp(1j * phase[0])[None, :]
        self.gamma[1] = (c.state1_amplitude * amp[1])[None, :] * np.exp(
            1j * (phase1[:, None] + phase[1][None, :])
        )
        self.loss = 10 ** (-c.system_loss_db / 20)
        self.noise_std = 10 ** (c.noise_floor_db / 20) / math.sqrt(2)
        self.rng = rng
        # The gate's centre: the RIS path's delay at the target.
        self.gate_center_s = (
            float(np.linalg.norm(aim - self.tx) + np.linalg.norm(aim - self.rx))
            / SPEED_OF_LIGHT_M_S
        )
        self.sidelobe = 10 ** (c.horn_sidelobe_db / 10)
        # RIS centre = body origin + R lever (FLU): the body is at the centre - R lever.
        self.lever_flu = np.asarray(frd_to_flu(geometry.lever_arm_frd_m), dtype=float)
        self.body_sqrt_rcs_m = 10 ** (c.body_rcs_dbsm / 20)
        # A draw of its own, so the elements' spread and the noise stay the seed's.
        res_rng = np.random.default_rng((c.seed, 1))
        self.body_phase_rad = float(res_rng.uniform(0, 2 * math.pi))
        self.static_residual = self._direct() + self._room(res_rng) if c.residual else 0.0

    def _horn(self, axis: np.ndarray, direction: np.ndarray) -> np.ndarray:
        cos_t = np.clip(direction @ axis, 0.0, 1.0)
        return self.g0 * np.maximum(cos_t**self.q, self.sidelobe)

    def _gate(self, path_m: float) -> float:
        c = self.config
        excess_s = path_m / SPEED_OF_LIGHT_M_S - self.gate_center_s
        return gate_weight(excess_s, c.gate_width_ns, c.gate_rejection_db)

    def _direct(self) -> np.ndarray:
        """The Tx-Rx line of sight (Friis), through both horns' patterns at its angle."""
        v = self.rx - self.tx
        d = float(np.linalg.norm(v))
        g = math.sqrt(float(self._horn(self.tx_axis, v / d) * self._horn(self.rx_axis, -v / d)))
        lam = 2 * math.pi / self.k
        return self.loss * self._gate(d) * g * lam / (4 * math.pi * d) * np.exp(1j * self.k * d)

    def _room(self, rng: np.random.Generator) -> np.ndarray:
        """ROOM_PATHS static reflections inside the gate, complex Gaussian amplitudes of
        total mean power ``room_residual_db``, each with its delay's phase over the band."""
        half_s = self.config.gate_width_ns * 1e-9 / 2
        tau_s = self.gate_center_s + rng.uniform(-half_s, half_s, ROOM_PATHS)
        std = 10 ** (self.config.room_residual_db / 20) / math.sqrt(2 * ROOM_PATHS)
        a = std * (rng.standard_normal(ROOM_PATHS) + 1j * rng.standard_normal(ROOM_PATHS))
        return (a[None, :] * np.exp(1j * self.k[:, None] * SPEED_OF_LIGHT_M_S * tau_s)).sum(1)

    def residual(self, position_nwu_m: V3, attitude_nwu_rad: V3) -> np.ndarray:
        """What the gate keeps besides the elements, over the band: independent of the
        pattern. The body: radar equation, sqrt(G_t G_r) lambda sqrt(sigma) /
        ((4 pi)^1.5 d_h d_g) at the body origin, with a fixed scattering phase."""
        if not self.config.residual:
            return np.zeros(self.freqs_hz.size, dtype=complex)
        R = euler_zyx_to_matrix(*attitude_nwu_rad)
        body = np.asarray(position_nwu_m, dtype=float) - R @ self.lever_flu
        vh, vg = body - self.tx, body - self.rx
        dh, dg = float(np.linalg.norm(vh)), float(np.linalg.norm(vg))
        g = math.sqrt(float(self._horn(self.tx_axis, vh / dh) * self._horn(self.rx_axis, vg / dg)))
        lam = 2 * math.pi / self.k
        amp = self.loss * self._gate(dh + dg) * g * lam * self.body_sqrt_rcs_m
        amp = amp / ((4 * math.pi) ** 1.5 * dh * dg)
        body_s21 = amp * np.exp(1j * (self.k * (dh + dg) + self.body_phase_rad))
        return body_s21 + self.static_residual

    def s21(
        self, position_nwu_m: V3, attitude_nwu_rad: V3, bits: np.ndarray, noise: bool = True
    ) -> np.ndarray:
        """Complex S21 over the band for the RIS centre pose and element states."""
        R = euler_zyx_to_matrix(*attitude_nwu_rad)
        P = self.offsets_flu @ R.T + np.asarray(position_nwu_m, dtype=float)
        vh, vg = P - self.tx, P - self.rx
        dh = np.linalg.norm(vh, axis=1)
        dg = np.linalg.norm(vg, axis=1)
        gains = np.sqrt(
            self._horn(self.tx_axis, vh / dh[:, None]) * self._horn(self.rx_axis, vg / dg[:, None])
        )
        lam = 2 * math.pi / self.k  # (F,)
        path = (lam[:, None] / (4 * math.pi)) ** 2 / (dh * dg)[None, :]
        phase = np.exp(1j * self.k[:, None] * (dh + dg)[None, :])
        gamma = np.where(np.asarray(bits, dtype=bool)[None, :], self.gamma[1], self.gamma[0])
        s = self.loss * (path * phase * gamma * gains[None, :]).sum(axis=1)
        s = s + self.residual(position_nwu_m, attitude_nwu_rad)
        if noise:
            n = self.rng.standard_normal((2, s.size)) * self.noise_std
            s = s + n[0] + 1j * n[1]
        return s

    def summary_db(self, s21: np.ndarray) -> tuple[float, float]:
        """(|S21| at the carrier, power average over the band), dB."""
        carrier = 20 * math.log10(abs(s21[self.i_carrier]))
        band = 10 * math.log10(float(np.mean(np.abs(s21) ** 2)))
        return carrier, band
