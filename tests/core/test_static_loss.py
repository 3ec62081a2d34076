"""bench/static_loss.py's sensitivity figures (docs/scenarios.md, Why the static flight
loses) against a brute-force recomputation: element positions, eq. (2) and eq. (16)
element by element, with a rotation built from its three turns."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest

from liveris.kernel.ris import RisSettings
from tests.support import ROOT

C_M_S = 299_792_458.0


def _bench() -> object:
    spec = importlib.util.spec_from_file_location(
        "static_loss", Path(ROOT) / "bench/static_loss.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _rot(roll: float, pitch: float, yaw: float) -> list[list[float]]:
    """R = Rz(yaw) Ry(pitch) Rx(roll), multiplied out by loops."""
    cr, sr, cp, sp, cy, sy = (f(a) for a in (roll, pitch, yaw) for f in (math.cos, math.sin))
    rz = [[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]
    ry = [[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]]
    rx = [[1, 0, 0], [0, cr, -sr], [0, sr, cr]]

    def mul(a: list[list[float]], b: list[list[float]]) -> list[list[float]]:
        return [[sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)] for i in range(3)]

    return mul(mul(rz, ry), rx)


def _channel(pos: tuple, att: tuple, tx: tuple, rx: tuple) -> list[complex]:
    """Eq. (2) per element; 12 rows of 10 at 13 mm (body y, FLU: left is -FRD right)
    by 20 mm (body x), row major, element 0 at the rear left (FRD)."""
    lam = C_M_S / 5.385e9
    r = _rot(*att)
    h = []
    for row in range(12):
        for col in range(10):
            o = ((col - 4.5) * 0.020, -(row - 5.5) * 0.013, 0.0)  # FLU
            p = [pos[i] + sum(r[i][j] * o[j] for j in range(3)) for i in range(3)]
            dh = math.dist(p, tx)
            dg = math.dist(p, rx)
            amp = (lam / (4 * math.pi)) ** 2 / (dh * dg)
            h.append(
                amp
                * complex(
                    math.cos(2 * math.pi * (dh + dg) / lam), math.sin(2 * math.pi * (dh + dg) / lam)
                )
            )
    return h


def _heff(h: list[complex], bits: list[bool]) -> complex:
    return sum(x * (-0.5012 if b else 1.0) for x, b in zip(h, bits, strict=True))


def _paper(h: list[complex]) -> list[bool]:
    """Eq. (16): for each C in eq. (15), rd(C - arg h_m), best |h_eff|."""
    best, best_bits = -1.0, []
    for n in range(8):
        c = n * math.pi / 4
        bits = []
        for x in h:
            tau = (c - math.atan2(x.imag, x.real)) % (2 * math.pi)
            bits.append(math.pi / 2 <= tau < 3 * math.pi / 2)
        v = abs(_heff(h, bits))
        if v > best:
            best, best_bits = v, bits
    return best_bits


@pytest.mark.parametrize(
    ("axis", "size"), [("y", 0.2), ("x", 0.3), ("yaw", 30.0), ("pitch", 10.0), ("roll", 5.0)]
)
def test_static_loss_against_brute_force(axis: str, size: float) -> None:
    bench = _bench()
    s = RisSettings(scenario="ii", solver="paper")
    sc = s.preset
    pos, att = bench.perturbed(sc.ris_target_nwu_m, axis, size)  # type: ignore[attr-defined]
    static_bits = _paper(_channel(sc.ris_target_nwu_m, (0.0, 0.0, 0.0), sc.tx_nwu_m, sc.rx_nwu_m))
    h = _channel(pos, att, sc.tx_nwu_m, sc.rx_nwu_m)
    expect = 20 * math.log10(abs(_heff(h, static_bits)) / abs(_heff(h, _paper(h))))
    got = bench.static_loss_db(s, pos, att)  # type: ignore[attr-defined]
    assert got == pytest.approx(expect, abs=1e-6)


def test_perturbed_moves_one_axis() -> None:
    bench = _bench()
    assert bench.perturbed((1.2, 0.0, 2.0), "z", 0.1) == ((1.2, 0.0, 2.1), (0.0, 0.0, 0.0))  # type: ignore[attr-defined]
    _, att = bench.perturbed((1.2, 0.0, 2.0), "yaw", 30.0)  # type: ignore[attr-defined]
    assert att == (0.0, 0.0, pytest.approx(math.pi / 6))


def test_demo_hover_yaw_is_the_vehicles_ned_yaw(tmp_path: Path) -> None:
    from liveris.lab.flight_demo import DemoSettings

    settings = DemoSettings(hover_yaw_deg=25.0)
    assert settings.vehicle().yaw_rad == pytest.approx(-math.radians(25.0))  # NED: clockwise


def test_demo_hover_yaw_out_of_range_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    from tests.system.test_hostile_input import one_line_exit_2

    assert "--hover-yaw-deg" in one_line_exit_2(capsys, "demo", "--hover-yaw-deg", "400")
