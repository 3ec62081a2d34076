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
from liveris.kernel.declare import dump
from liveris.kernel.ris import RisSettings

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
