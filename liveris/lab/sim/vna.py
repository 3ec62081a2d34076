"""S21 of the time-gated RIS path as the VNA would see it. Pure: no I/O.

Deliberately not the optimizer's model (reality is not either):
  - every frequency point of the sweep (5.225-5.875 GHz, 201 points) with its own
    wavelength, so the pattern tuned for 5.385 GHz is only tuned there;
  - horn antennas (LB-187-15, >= 16.35 dBi) pointed at the RIS target, with a cos^q
    power pattern of ``horn_hpbw_deg`` half-power beamwidth, seen from each element;
  - the board's states are not ideal: state 1 reflects -3 dB and pi + ``phase_slope``
    (f - ``f180_hz``) (the open board's 180 deg point is 5.53 GHz), each element with
    a fixed random amplitude and phase spread;
  - a fixed system loss (cables, connectors, time-gate) and a complex noise floor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from liveris.kernel.declare import setting, table
from liveris.kernel.frames import V3, euler_zyx_to_matrix
from liveris.kernel.ris import SPEED_OF_LIGHT_M_S, RisGeometry, RisSettings

DEFAULT_FREQS_HZ = np.linspace(5.225e9, 5.875e9, 201)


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
        if not (0 < self.horn_hpbw_deg < 180):
            raise ValueError(f"horn_hpbw_deg: must be in (0, 180), got {self.horn_hpbw_deg}")
        if not (math.isfinite(self.rate_hz) and 0.1 <= self.rate_hz <= 10_000):
            raise ValueError(f"rate_hz: must be in [0.1, 10000], got {self.rate_hz}")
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

    def _horn(self, axis: np.ndarray, direction: np.ndarray) -> np.ndarray:
        cos_t = np.clip(direction @ axis, 0.0, 1.0)
        return self.g0 * cos_t**self.q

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
        if noise:
            n = self.rng.standard_normal((2, s.size)) * self.noise_std
            s = s + n[0] + 1j * n[1]
        return s

    def summary_db(self, s21: np.ndarray) -> tuple[float, float]:
        """(|S21| at the carrier, power average over the band), dB."""
        carrier = 20 * math.log10(abs(s21[self.i_carrier]))
        band = 10 * math.log10(float(np.mean(np.abs(s21) ** 2)))
        return carrier, band
