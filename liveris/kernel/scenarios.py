"""The paper's three measurement scenarios (docs/scenarios.md), NWU metres."""

from __future__ import annotations

from dataclasses import dataclass

from liveris.kernel.config import ConfigError
from liveris.kernel.frames import V3


@dataclass(frozen=True, slots=True)
class Scenario:
    name: str
    title: str
    ris_target_nwu_m: V3
    tx_nwu_m: V3
    rx_nwu_m: V3


SCENARIOS: dict[str, Scenario] = {
    "i": Scenario("i", "midpoint", (0.0, 0.0, 2.0), (-1.36, 0.0, 0.7), (1.34, 0.0, 0.7)),
    "ii": Scenario("ii", "above Rx", (1.2, 0.0, 2.0), (-1.36, 0.0, 0.66), (1.55, 0.0, 0.75)),
    "iii": Scenario("iii", "off the path", (0.0, 0.0, 2.0), (-1.55, 0.75, 0.7), (1.65, 0.77, 0.69)),
}
ALIASES = {"midpoint": "i", "above-rx": "ii", "off-path": "iii", "1": "i", "2": "ii", "3": "iii"}


def get_scenario(name: str) -> Scenario:
    key = ALIASES.get(name.lower(), name.lower())
    if key not in SCENARIOS:
        known = ", ".join([*SCENARIOS, *ALIASES])
        raise ConfigError(f"unknown scenario {name!r} (known: {known})")
    return SCENARIOS[key]
