"""Optimizer core: geometry by hand, eq. (2) by hand, solvers against brute force."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from liveris.kernel.ris import (
    ChannelModel,
    Link,
    RisGeometry,
    h_effective,
    solve_exact,
    solve_paper,
)
from liveris.kernel.scenarios import SCENARIOS
from services.optimizer.core import Optimizer, OptimizerConfig

A = 0.5012
C_LIGHT = 299_792_458.0
NU = 5.385e9
MAX_PAPER_LOSS_DB = 20 * math.log10(1 / math.cos(math.pi / 8))  # 0.688 dB


def brute_force_best(h: np.ndarray) -> float:
    patterns = np.array(list(itertools.product([False, True], repeat=h.size)))
    theta = np.where(patterns, -A, 1.0)
    return float(np.abs(theta @ h).max())


def test_element_layout_matches_the_reference_order() -> None:
    g = RisGeometry()
    off = g.element_offsets_frd_m()
    assert off.shape == (120, 3)
    # Element 0: rear-left corner = most negative x and y in FRD.
    assert off[0] == pytest.approx((-0.09, -0.0715, 0.0))
    assert off[1] == pytest.approx((-0.07, -0.0715, 0.0))  # next column, along +x
    assert off[10] == pytest.approx((-0.09, -0.0585, 0.0))  # next row, along +y (right)
    assert off[119] == pytest.approx((0.09, 0.0715, 0.0))
    col_major = RisGeometry(order="column_major").element_offsets_frd_m()
    assert col_major[1] == pytest.approx((-0.09, -0.0585, 0.0))


def test_element_positions_in_the_world() -> None:
    ch = ChannelModel(RisGeometry(), Link((0, 0, 0), (1, 0, 0)))
    # Level, yaw 0 in NWU: FRD y (right) is NWU -y, so element 0 sits at +y.
    P = ch.element_positions_nwu_m((1.0, 2.0, 3.0), (0.0, 0.0, 0.0))
    assert P[0] == pytest.approx((1 - 0.09, 2 + 0.0715, 3.0))
    # Yawed 90 deg left (NWU yaw +pi/2): body forward points to +y (west).
    P = ch.element_positions_nwu_m((0.0, 0.0, 0.0), (0.0, 0.0, math.pi / 2))
    assert P[1] - P[0] == pytest.approx((0.0, 0.02, 0.0), abs=1e-12)


def test_cascaded_channel_is_eq_2_by_hand() -> None:
    ch = ChannelModel(RisGeometry(rows=1, cols=1), Link((-1.0, 0.0, 0.0), (1.0, 0.0, 0.0)))
    h = ch.cascaded((0.0, 0.0, 2.0), (0.0, 0.0, 0.0))
    d = math.sqrt(5.0)
    lam = C_LIGHT / NU
    expected = (C_LIGHT / (4 * math.pi * NU * d)) ** 2 * np.exp(1j * 2 * math.pi / lam * 2 * d)
    assert h[0] == pytest.approx(expected, rel=1e-12)


def test_exact_equals_brute_force_on_hundreds_of_random_channels() -> None:
    rng = np.random.default_rng(11)
    for trial in range(400):
        M = int(rng.integers(1, 17)) if trial < 40 else int(rng.integers(1, 11))
        h = (rng.normal(size=M) + 1j * rng.normal(size=M)) * rng.uniform(0.05, 2, size=M)
        if trial % 7 == 0:  # exact ties of phase: repeated elements
            h[: M // 2] = h[0]
        if trial % 5 == 0:  # a crossing exactly at C = 0: arg h = -pi/2 or +pi/2
            h[-1] = -1j * abs(h[-1]) if trial % 10 else 1j * abs(h[-1])
        sol = solve_exact(h, A)
        best = brute_force_best(h)
        assert abs(sol.h_eff) == pytest.approx(best, rel=1e-12), (trial, M)
        # the returned pattern really produces the returned value
        assert h_effective(h, sol.bits, A) == pytest.approx(sol.h_eff, rel=1e-12)


def test_exact_equals_brute_force_on_geometric_channels() -> None:
    rng = np.random.default_rng(12)
    geo = RisGeometry(rows=3, cols=4)
    for _ in range(60):
        s = SCENARIOS[str(rng.choice(list(SCENARIOS)))]
        ch = ChannelModel(geo, Link(s.tx_nwu_m, s.rx_nwu_m))
        pos = np.add(s.ris_target_nwu_m, rng.normal(0, 0.05, 3))
        h = ch.cascaded(tuple(pos), tuple(rng.normal(0, 0.05, 3)))
        assert abs(solve_exact(h, A).h_eff) == pytest.approx(brute_force_best(h), rel=1e-12)


def paper_by_definition(dh: np.ndarray, dg: np.ndarray) -> float:
    """Eqs. (14)-(16) written out: phi*_m(C) = C - 2 pi (dh + dg) / lambda, rounded by rd."""
    lam = C_LIGHT / NU
    amp = (C_LIGHT / (4 * math.pi * NU)) ** 2 / (dh * dg)
    phase = 2 * math.pi / lam * (dh + dg)
    best = 0.0
    for c in [k * math.pi / 4 for k in range(8)]:
        total = 0j
        for m in range(dh.size):
            tau = (c - phase[m]) % (2 * math.pi)
            rd = math.pi if math.pi / 2 <= tau < 3 * math.pi / 2 else 0.0
            theta = (A if rd else 1.0) * complex(math.cos(rd), math.sin(rd))
            total += amp[m] * complex(math.cos(phase[m]), math.sin(phase[m])) * theta
        best = max(best, abs(total))
    return best


def test_paper_solver_is_eq_15() -> None:
    rng = np.random.default_rng(13)
    for _ in range(30):
        dh = rng.uniform(1.0, 3.0, size=20)
        dg = rng.uniform(1.0, 3.0, size=20)
        lam = C_LIGHT / NU
        h = (
            (C_LIGHT / (4 * math.pi * NU)) ** 2
            / (dh * dg)
            * np.exp(1j * 2 * math.pi * (dh + dg) / lam)
        )
        assert abs(solve_paper(h, A).h_eff) == pytest.approx(paper_by_definition(dh, dg), rel=1e-9)


def test_paper_is_never_better_than_exact_and_within_0_69_db() -> None:
    rng = np.random.default_rng(14)
    worst = 0.0
    for _ in range(500):
        M = int(rng.integers(2, 200))
        h = (rng.normal(size=M) + 1j * rng.normal(size=M)) * rng.uniform(0.05, 2, size=M)
        exact, paper = abs(solve_exact(h, A).h_eff), abs(solve_paper(h, A).h_eff)
        assert paper <= exact * (1 + 1e-12)
        worst = max(worst, 20 * math.log10(exact / paper))
    assert worst <= MAX_PAPER_LOSS_DB


def _optimizer(name: str, **kw: object) -> Optimizer:
    s = SCENARIOS[name]
    return Optimizer(
        OptimizerConfig(
            link=Link(s.tx_nwu_m, s.rx_nwu_m), static_position_nwu_m=s.ris_target_nwu_m, **kw
        )
    )


def test_scenario_i_is_specular_so_off_is_nearly_optimal() -> None:
    opt = _optimizer("i", solver="exact")
    target = SCENARIOS["i"].ris_target_nwu_m
    h = opt.channel.cascaded(target, (0.0, 0.0, 0.0))
    best = abs(solve_exact(h, A).h_eff)
    off = abs(h.sum())
    assert 20 * math.log10(best / off) < 0.3


def test_scenario_ii_optimum_beats_off_by_a_wide_margin() -> None:
    opt = _optimizer("ii", solver="exact")
    h = opt.channel.cascaded(SCENARIOS["ii"].ris_target_nwu_m, (0.0, 0.0, 0.0))
    assert 20 * math.log10(abs(solve_exact(h, A).h_eff) / abs(h.sum())) > 10


def test_modes() -> None:
    opt = _optimizer("ii")
    target = SCENARIOS["ii"].ris_target_nwu_m
    pose = ((target[0] + 0.03, 0.02, 2.01), (0.01, -0.02, 0.01))
    opt.set_mode("off")
    d = opt.update(*pose)
    assert d.kind == "off" and not d.bits.any() and d.hex == "0" * 30
    opt.set_mode("static")
    d_static = opt.update(*pose)
    h_target = opt.channel.cascaded(target, (0.0, 0.0, 0.0))
    np.testing.assert_array_equal(d_static.bits, solve_paper(h_target, A).bits)
    np.testing.assert_array_equal(opt.update(target, (0.1, 0.1, 0.1)).bits, d_static.bits)
    opt.set_mode("alternate")
    kinds = [opt.update(*pose).kind for _ in range(4)]
    assert kinds == ["optimal", "off", "optimal", "off"]
    opt.set_mode("active")
    d = opt.update(*pose)
    h = opt.channel.cascaded(*pose)
    assert d.kind == "optimal"
    assert d.h_eff_db == pytest.approx(20 * math.log10(abs(solve_paper(h, A).h_eff)))
    with pytest.raises(ValueError, match="mode"):
        opt.set_mode("disco")


def test_decision_hex_has_element_0_as_msb() -> None:
    opt = _optimizer("ii")
    d = opt.update(SCENARIOS["ii"].ris_target_nwu_m, (0.0, 0.0, 0.0))
    assert len(d.hex) == 30
    assert int(d.hex, 16) >> 119 == int(d.bits[0])
    assert int(d.hex, 16) & 1 == int(d.bits[119])


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        ({"rows": 0}, "rows"),
        ({"pitch_x_m": -0.01}, "pitch_x_m"),
        ({"order": "spiral"}, "order"),
        ({"amplitude_180": 2.0}, "amplitude_180"),
    ],
)
def test_geometry_is_validated(kw: dict, needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        RisGeometry(**kw)


def test_the_solvers_are_the_schema_vocabulary() -> None:
    """One vocabulary: the flags' choices come from schemas.messages.Solver, the
    solvers are looked up by it."""
    from typing import get_args

    from liveris.kernel.ris import SOLVERS
    from schemas.messages import Solver

    assert list(SOLVERS) == list(get_args(Solver))
