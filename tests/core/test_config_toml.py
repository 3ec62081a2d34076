"""The TOML writer (liveris.kernel.config.toml_text) and the tables of settings it is
given (liveris.kernel.declare.dump): what is written reads back equal through tomllib
and the settings' own reader, and what TOML cannot hold is refused, never mangled."""

from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest

from liveris.kernel.config import ConfigError, toml_text
from liveris.kernel.declare import dump, load
from liveris.kernel.ris import RisSettings
from liveris.lab.flight_demo import DemoSettings, flight_processes
from liveris.lab.sim.services import SimUavSettings
from services.predictor.core import PredictorConfig

ENDPOINT = "tcp/127.0.0.1:7447"
# Each a character TOML must escape, or one a JSON writer escapes as TOML cannot read
# (an astral character as a surrogate pair): a file may be named so.
NAME = 'wp "q" \\ tab\t nl\n del\x7f é 😀 \u2028'  # a file's name may be any of them
HOSTILE = NAME + " nul\x00"


def lists(value: Any) -> Any:
    """What tomllib gives for a value written: tuples as lists."""
    if isinstance(value, dict):
        return {k: lists(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [lists(v) for v in value]
    return value


def test_values_read_back_exactly() -> None:
    doc = {
        "a": {
            "text": HOSTILE,
            "floats": [0.1 + 0.2, 5e-324, 1.7976931348623157e308, -0.0, 1e22, math.radians(5)],
            "ints": [0, -(2**63), 2**63 - 1],
            "flags": (True, False),
            "empty": (),
            "nested": ((1, 2.5), ("x",)),
            "sub": {"deeper": {}, "k": 1},
        },
        "key with space": {"dotted.key": "v"},
        "empty": {},
    }
    back = tomllib.loads(toml_text(doc, "a comment\nof two lines"))
    assert back == lists(doc)
    assert [math.copysign(1, x) for x in back["a"]["floats"]][3] == -1  # -0.0 kept


@pytest.mark.parametrize(
    ("value", "says"),
    [
        (float("nan"), "a.x: must be finite, got nan"),
        (float("-inf"), "a.x: must be finite, got -inf"),
        (2**63, "a.x: 9223372036854775808 is past a TOML integer"),
        ("name\udcff", "a.x: not UTF-8 text"),
        ([1, float("inf")], "a.x[1]: must be finite"),
    ],
)
def test_what_toml_cannot_hold_is_one_line_naming_its_key(value: Any, says: str) -> None:
    with pytest.raises(ConfigError, match="^" + re.escape(says)):
        toml_text({"a": {"x": value}})


@pytest.mark.parametrize(
    "doc",
    [
        {"a": {"x": None}},
        {"a": {"x": [{"y": 1}]}},
        {"a": {"x": Path("p")}},
        {"a": {"x": b"bytes"}},
        {"x": 1},  # a setting outside any table
    ],
)
def test_a_type_that_is_no_setting_is_refused(doc: dict[str, Any]) -> None:
    with pytest.raises(TypeError):
        toml_text(doc)


def demo_settings(tmp_path: Path) -> DemoSettings:
    """Every kind of value the demo writes away from its default: a waypoints file
    named with each character TOML must escape, t_pred auto, another scenario."""
    waypoints = tmp_path / f"{NAME}.csv"
    waypoints.write_text("north_m,west_m,up_m\n1.0,0.0,2.0\n1.5,0.5,2.0\n")
    return DemoSettings(
        ris=RisSettings(scenario="i", solver="exact"),
        duration=12.5,
        hover_yaw_deg=33.3,
        seed=2**62 - 1,
        predictor=PredictorConfig(t_pred_s="auto"),
        sim_uav=SimUavSettings(waypoints=str(waypoints), speed_m_s=0.7, yaw="travel", laps=2),
        ground_s=0.1 + 0.2,
    )


@pytest.mark.parametrize("given", ["defaults", "all kinds"])
def test_every_table_the_demo_writes_reads_back_equal(tmp_path: Path, given: str) -> None:
    settings = DemoSettings() if given == "defaults" else demo_settings(tmp_path)
    out = tmp_path / NAME  # the run's folder: its devices and the recording in it
    bus, processes = flight_processes(settings, out, ENDPOINT)
    parts = [("zenoh", bus), *((spec.table, s) for spec, s in processes)]
    doc = tomllib.loads(toml_text(dump(*parts)))  # type: ignore[arg-type]
    for table, written in parts:
        assert load(type(written), table, doc) == written, table
    vehicle = doc["sim_uav"]["vehicle"]
    if given == "all kinds":  # as written, independently of the reader
        assert doc["predictor"]["t_pred_s"] == "auto"
        assert vehicle["waypoints"] == str(tmp_path / f"{NAME}.csv")
        assert vehicle["ground_s"] == 0.1 + 0.2 and vehicle["seed"] == 2**62 - 1
        assert vehicle["yaw_rad"] == -math.radians(33.3)
    assert doc["recorder"]["out"] == str(out / "flight.mcap")


def test_a_shared_table_held_twice_differently_is_refused() -> None:
    from services.optimizer.service import OptimizerSettings
    from services.ris_driver.core import DriverConfig

    one, other = RisSettings(solver="exact"), RisSettings(solver="paper")
    dump(("optimizer", OptimizerSettings(ris=one)), ("ris_driver", DriverConfig(ris=one)))
    with pytest.raises(ValueError, match=r"^\[ris\]: two different tables"):
        dump(("optimizer", OptimizerSettings(ris=one)), ("ris_driver", DriverConfig(ris=other)))


def test_a_none_that_is_not_the_default_is_refused() -> None:
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class Odd:
        x: float | None = 1.0

    assert dump(("t", Odd(x=2.0))) == {"t": {"x": 2.0}}
    with pytest.raises(ValueError, match="^t.x: None, which TOML cannot hold"):
        dump(("t", Odd(x=None)))
