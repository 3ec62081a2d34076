"""The simulated VNA's in-gate residual (docs/simulation.md, What the gate keeps):
levels by hand from the radar equation and Friis, independence of the pattern, the
gate by delay, and the settings' one-line errors."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from liveris.kernel.ris import RisSettings
from liveris.kernel.scenarios import SCENARIOS
from liveris.lab.sim.vna import VnaConfig, VnaModel, gate_weight
from tests.system.test_hostile_input import one_line_exit_2

C_M_S = 299_792_458.0
S = SCENARIOS["ii"]
LEVEL = (0.0, 0.0, 0.0)


def _model(**kw: object) -> VnaModel:
    cfg = VnaConfig(ris=RisSettings(scenario="ii"), **kw)  # type: ignore[arg-type]
    return VnaModel(cfg, S.tx_nwu_m, S.rx_nwu_m, S.ris_target_nwu_m)


def _horn_by_hand(antenna: np.ndarray, towards: np.ndarray) -> float:
    """16.35 dBi, cos^q with q = ln 0.5 / ln cos 15 deg, floor 25 dB below the peak;
    the horn aims at the RIS target."""
    aim = np.array(S.ris_target_nwu_m)
    axis = (aim - antenna) / np.linalg.norm(aim - antenna)
    u = (towards - antenna) / np.linalg.norm(towards - antenna)
    q = math.log(0.5) / math.log(math.cos(math.radians(15)))
    return 10**1.635 * max(max(float(u @ axis), 0.0) ** q, 10**-2.5)


def _carrier_hz(m: VnaModel) -> float:
    return float(m.freqs_hz[m.i_carrier])


def test_off_state_is_the_elements_plus_body_and_direct_path_by_hand() -> None:
    with_res = _model(room_residual_db=-300.0)
    without = _model(residual=False)
    off = np.zeros(120, dtype=bool)
    i = with_res.i_carrier
    lam = C_M_S / _carrier_hz(with_res)
    k = 2 * math.pi / lam
    loss = 0.1  # 20 dB
    tx, rx = np.array(S.tx_nwu_m), np.array(S.rx_nwu_m)
    # The body origin, 0.265 m above the level RIS centre (NWU z up).
    body = np.array(S.ris_target_nwu_m) + np.array([0.0, 0.0, 0.265])
    dh, dg = np.linalg.norm(body - tx), np.linalg.norm(body - rx)
    sigma_m2 = 10**-1.5  # -15 dBsm
    g = math.sqrt(_horn_by_hand(tx, body) * _horn_by_hand(rx, body))
    body_s21 = loss * g * lam * math.sqrt(sigma_m2) / ((4 * math.pi) ** 1.5 * dh * dg)
    body_s21 *= np.exp(1j * (k * (dh + dg) + with_res.body_phase_rad))
    d = np.linalg.norm(rx - tx)
    g_direct = math.sqrt(_horn_by_hand(tx, rx) * _horn_by_hand(rx, tx))
    direct_s21 = loss * g_direct * lam / (4 * math.pi * d) * np.exp(1j * k * d)
    h_off = without.s21(S.ris_target_nwu_m, LEVEL, off, noise=False)[i]
    s = with_res.s21(S.ris_target_nwu_m, LEVEL, off, noise=False)
    assert with_res.summary_db(s)[0] == pytest.approx(
        20 * math.log10(abs(h_off + body_s21 + direct_s21)), abs=1e-6
    )
    # The sizes docs/simulation.md quotes for (ii): body -74.2 dB, direct -77.8 dB.
    assert 20 * math.log10(abs(body_s21)) == pytest.approx(-74.2, abs=0.1)
    assert 20 * math.log10(abs(direct_s21)) == pytest.approx(-77.8, abs=0.1)


def test_the_residual_does_not_depend_on_the_pattern() -> None:
    with_res, without = _model(), _model(residual=False)
    rng = np.random.default_rng(5)
    pose = ((1.23, -0.04, 2.01), (0.02, -0.01, 0.1))
    diffs = []
    for _ in range(4):
        bits = rng.random(120) < 0.5
        diffs.append(with_res.s21(*pose, bits, noise=False) - without.s21(*pose, bits, noise=False))
    for d in diffs[1:]:
        np.testing.assert_allclose(d, diffs[0], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(diffs[0], with_res.residual(*pose), rtol=1e-9, atol=1e-15)


def test_room_residual_has_its_stated_mean_power() -> None:
    """Mean over 400 seeds of |room|^2 at the carrier: a complex Gaussian of the stated
    power; 400 draws put the mean within 0.3 dB (1/sqrt(400) = 5 %, 3 sigma < 15 %).
    The body is off and the direct path (-4.26 ns) is outside a 2 ns gate."""
    powers = []
    for seed in range(400):
        m = _model(seed=seed, body_rcs_dbsm=-200.0, gate_width_ns=2.0, room_residual_db=-90.0)
        powers.append(abs(m.residual(S.ris_target_nwu_m, LEVEL)[m.i_carrier]) ** 2)
    assert 10 * math.log10(float(np.mean(powers))) == pytest.approx(-90.0, abs=0.6)


def test_gate_weight_by_delay() -> None:
    assert gate_weight(4.9e-9, 10.0, -50.0) == 1.0
    assert gate_weight(-4.9e-9, 10.0, -50.0) == 1.0
    assert gate_weight(5.1e-9, 10.0, -50.0) == pytest.approx(10**-2.5)
    assert gate_weight(-5.1e-9, 10.0, -50.0) == pytest.approx(10**-2.5)


def test_the_gate_keeps_the_direct_path_at_minus_4_26_ns_and_rejects_it_in_8_ns() -> None:
    """(ii): the direct path is 2.913 m, the RIS path at the target 4.188 m: 4.26 ns
    earlier, inside the paper's 10 ns gate, outside an 8 ns one."""
    tx, rx, aim = (np.array(v) for v in (S.tx_nwu_m, S.rx_nwu_m, S.ris_target_nwu_m))
    excess_ns = np.linalg.norm(rx - tx) - np.linalg.norm(aim - tx) - np.linalg.norm(aim - rx)
    assert excess_ns / C_M_S * 1e9 == pytest.approx(-4.26, abs=0.01)
    kw = {"body_rcs_dbsm": -200.0, "room_residual_db": -300.0}
    kept = _model(**kw).static_residual
    rejected = _model(gate_width_ns=8.0, **kw).static_residual
    np.testing.assert_allclose(np.abs(rejected), np.abs(kept) * 10**-2.5, rtol=1e-6)


def test_residual_off_leaves_the_elements_alone() -> None:
    m = _model(residual=False)
    assert not np.any(m.residual(S.ris_target_nwu_m, LEVEL))


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("gate_width_ns", 0.0),
        ("gate_width_ns", math.nan),
        ("gate_rejection_db", 3.0),
        ("horn_sidelobe_db", 1.0),
        ("body_rcs_dbsm", 40.0),
        ("room_residual_db", 1e308),
        ("horn_hpbw_deg", 1e-300),  # divided by zero
        ("state1_amplitude", -5.0),
        ("element_amplitude_spread", 1e308),  # overflowed
    ],
)
def test_bad_residual_settings_name_the_field(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, field: str, value: float
) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(f"[sim_vna]\n{field} = {value!r}\n")
    assert f"sim_vna.{field}" in one_line_exit_2(capsys, "sim-vna", "--config", str(f))
