"""One declaration per service (liveris.kernel.declare): the flags, the TOML tables and
the keys all come from it, and what a service does on the bus is what it declares."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from liveris.apps.chain import CHAIN, PREDICT_OPTIMIZE
from liveris.apps.registry import SERVICES, known_tables, spec_of
from liveris.kernel.config import TABLES, ConfigError
from liveris.kernel.declare import ToolSpec, load, setting, table
from schemas import keys
from services.mav_ingest.core import IngestConfig
from services.optimizer.service import OptimizerSettings
from services.predictor.core import PredictorConfig
from services.ris_driver.core import DriverConfig
from tests.support import Bus


def parse(verb: str, *argv: str) -> argparse.Namespace:
    spec = spec_of(verb)
    p = argparse.ArgumentParser()
    spec.add_arguments(p)
    return p.parse_args(list(argv))


def test_registry_verbs_are_their_declarations_verbs() -> None:
    for verb in SERVICES:
        assert spec_of(verb).verb == verb
    # the names the recorder keeps room for (the recorder may not import the registry);
    # the router answers no status: it has no settings to keep
    assert set(SERVICES) - {"router"} == keys.SERVICE_NAMES


def test_the_kernels_tables_are_those_the_services_read() -> None:
    """A service refuses a table outside TABLES, so the list must be every table some
    service reads: one missing would refuse a good file, one extra hide a misspelling."""
    assert set(TABLES) == known_tables()


def test_choices_come_from_the_literal(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        parse("optimizer", "--solver", "magic")
    assert "choose from 'paper', 'exact'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse("mav-ingest", "--imu", "fast")
    assert "choose from 'auto', 'highres', 'scaled'" in capsys.readouterr().err


def test_a_flag_left_out_leaves_the_toml_value() -> None:
    doc = {"predictor": {"t_pred_s": 0.02, "method": "last_ekf"}}
    cfg = spec_of("predictor").load(doc, parse("predictor", "--t-pred", "0.01"))
    assert cfg.t_pred_s == 0.01 and cfg.method == "last_ekf"


def test_t_pred_has_one_spelling_auto_or_seconds(capsys: pytest.CaptureFixture[str]) -> None:
    assert spec_of("predictor").load({}, parse("predictor", "--t-pred", "auto")).auto
    assert load(PredictorConfig, "predictor", {"predictor": {"t_pred_s": "auto"}}).auto
    with pytest.raises(SystemExit):
        parse("predictor", "--t-pred", "foo")
    assert "expected a number or auto, got 'foo'" in capsys.readouterr().err
    # the error names what the user wrote: the flag, or the file's key
    with pytest.raises(ConfigError, match=r"^--t-pred: must be within \[0, 1\]"):
        spec_of("predictor").load({}, parse("predictor", "--t-pred", "2"))
    with pytest.raises(ConfigError, match=r"^predictor\.t_pred_s: must be within \[0, 1\]"):
        spec_of("predictor").load({"predictor": {"t_pred_s": 2.0}}, parse("predictor"))
    with pytest.raises(ConfigError, match="t_pred_auto: unknown setting"):
        load(PredictorConfig, "predictor", {"predictor": {"t_pred_auto": True}})


def test_a_list_flag_given_twice_keeps_both() -> None:
    """--out A --out B forwards to both, as MAVProxy's --out (the last alone was kept);
    the TOML list stands when the flag is left out."""
    args = parse("mav-ingest", "--out", "udpout:10.0.0.2:14550", "--out", "udpin:0.0.0.0:14551")
    cfg = spec_of("mav-ingest").load({"mav_ingest": {"out": ["udp:10.0.0.9:1"]}}, args)
    assert cfg.out == ("udpout:10.0.0.2:14550", "udpin:0.0.0.0:14551")
    cfg = spec_of("mav-ingest").load(
        {"mav_ingest": {"out": ["udp:10.0.0.9:1"]}}, parse("mav-ingest")
    )
    assert cfg.out == ("udp:10.0.0.9:1",)
    args = parse("recorder", "--exclude", "sim/**", "vna/*", "--exclude", "mcs/pose")
    assert spec_of("recorder").load({}, args).exclude == ("sim/**", "vna/*", "mcs/pose")


def test_a_negative_bool_flag_turns_the_default_over() -> None:
    cfg = spec_of("sim-uav").load({}, parse("sim-uav", "--scaled-imu"))
    assert cfg.highres_imu is False
    assert spec_of("sim-uav").load({}, parse("sim-uav")).highres_imu is True


def test_one_flag_for_two_parts_sets_both() -> None:
    cfg = PREDICT_OPTIMIZE.load({}, parse("predict-optimize", "--lossless"))
    assert cfg.predictor.lossless and cfg.optimizer.lossless
    options = [f.option for f in CHAIN.flags()]
    assert len(options) == len(set(options))
    chain = CHAIN.load(
        {},
        parse("chain", "--fc-device", "/dev/fc", "--ris-device", "/dev/ris", "--solver", "exact"),
    )
    assert chain.mav_ingest.device == "/dev/fc" and chain.ris_driver.device == "/dev/ris"
    # one [ris] for the optimizer and the driver in the chain too
    assert chain.optimizer.ris.solver == "exact" == chain.ris_driver.ris.solver


def test_a_setting_in_the_wrong_table_says_where_it_lives() -> None:
    with pytest.raises(ConfigError, match=r"optimizer\.scenario: a setting of \[ris\]"):
        load(OptimizerSettings, "optimizer", {"optimizer": {"scenario": "i"}})
    with pytest.raises(ConfigError, match=r"ris_driver\.ris: a setting of \[ris\]"):
        load(DriverConfig, "ris_driver", {"ris_driver": {"ris": {}}})


def test_the_driver_fallback_is_the_optimizer_static_pattern(tmp_path: Path) -> None:
    """The two read one [ris] table: with a carrier, a solver and antennas not the
    defaults, the driver's static fallback still is the optimizer's static pattern (it
    used the default carrier and solver before, and disagreed)."""
    doc = {
        "ris": {
            "scenario": "iii",
            "carrier_hz": 5.8e9,
            "solver": "exact",
            "tx_nwu_m": [-1.5, 0.5, 0.9],
            "static_yaw_nwu_rad": 0.4,
        },
        "ris_driver": {"device": str(tmp_path / "none")},
    }
    opt = load(OptimizerSettings, "optimizer", doc)
    drv = load(DriverConfig, "ris_driver", doc)
    from schemas.messages import bits_to_hex
    from services.optimizer.core import Optimizer
    from services.ris_driver.core import n_hex_digits

    static = Optimizer(opt.core_config()).static_bits
    expected = bits_to_hex("".join("1" if b else "0" for b in static))
    assert drv.fallback_hex() == expected
    assert len(expected) == n_hex_digits(drv.n_elements)
    # and the defaults' pattern differs: the test would catch the old default geometry
    assert load(DriverConfig, "ris_driver", {}).fallback_hex() != expected


def test_a_static_fallback_for_another_board_is_refused() -> None:
    with pytest.raises(ConfigError, match="ris_driver.fallback: static is a pattern of"):
        load(DriverConfig, "ris_driver", {"ris_driver": {"n_elements": 64}})
    load(DriverConfig, "ris_driver", {"ris_driver": {"n_elements": 64, "fallback": "off"}})


def _keys_of(services: list[Any]) -> tuple[set[str], set[str]]:
    pubs = {k for s in services for k in s.published_keys}
    subs = {k for s in services for k in s.subscribed_keys}
    return pubs, subs


@pytest.mark.parametrize("verb", ["mav-ingest", "predictor", "optimizer", "ris-driver"])
def test_a_service_declares_on_the_bus_what_its_spec_says(
    bus: Bus, tmp_path: Path, verb: str
) -> None:
    settings: dict[str, Any] = {
        "mav-ingest": IngestConfig(device=str(tmp_path / "none")),
        "predictor": PredictorConfig(t_pred_s="auto"),  # the feedback input too
        "optimizer": OptimizerSettings(),
        "ris-driver": DriverConfig(device=str(tmp_path / "none")),
    }
    spec = spec_of(verb)
    with spec.make(settings[verb], bus.options) as svc:
        pubs, subs = _keys_of([svc])
    assert pubs == set(spec.publishes)
    assert set(spec.subscribes) <= subs <= set(spec.subscribes) | set(spec.feedback)


def test_the_chain_declares_what_its_parts_do_minus_the_direct_calls(
    bus: Bus, tmp_path: Path
) -> None:
    doc = {
        "mav_ingest": {"device": str(tmp_path / "fc")},
        "ris_driver": {"device": str(tmp_path / "ris")},
    }
    chain = CHAIN.make(CHAIN.load(doc, parse("chain")), bus.options)
    parts = [chain.ingest, chain.pred, chain.opt, chain.driver]
    with chain:
        pubs, subs = _keys_of(parts)
    assert pubs == set(CHAIN.publishes)
    assert subs == set(CHAIN.subscribes) == {keys.RIS_MODE}


@dataclass(frozen=True, slots=True, kw_only=True)
class ToolSettings:
    """What the tools' declarations use, on a tool of the test's."""

    name: str | None = setting(None, positional=True, metavar="NAME", help="a name")
    output: str = setting(short="-o", help="the file to write")
    pose: tuple[float, float, float] = setting(
        (0.0, 0.0, 0.0), metavar=("X", "Y", "Z"), help="a position"
    )
    predictor: PredictorConfig = table("predictor", PredictorConfig, flags=("t_pred_s",))
    ends: tuple[str, ...] = setting((), append=True, help="one a flag, as --listen")

    def __post_init__(self) -> None:
        if self.name == "taken":
            raise ValueError("name: taken already")


TOOL = ToolSpec("tool", "a tool", "A tool of the test's.", ToolSettings, run=lambda s: 0)


def parse_tool(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    TOOL.add_arguments(p)
    return p.parse_args(list(argv))


def test_a_tools_flags_come_from_its_declaration(capsys: pytest.CaptureFixture[str]) -> None:
    s = TOOL.load(parse_tool("-o", "x.mcap"))  # the short alias; the argument left out
    assert (s.name, s.output, s.pose) == (None, "x.mcap", (0.0, 0.0, 0.0))
    s = TOOL.load(parse_tool("n", "--output", "y", "--pose", "1", "-2", "3.5", "--t-pred", "0.01"))
    assert (s.name, s.output, s.pose, s.predictor.t_pred_s) == ("n", "y", (1.0, -2.0, 3.5), 0.01)
    assert TOOL.load(parse_tool("-o", "x", "--ends", "a", "--ends", "b")).ends == ("a", "b")
    with pytest.raises(SystemExit):
        parse_tool("n", "-o", "x", "--ends", "a", "b")  # b: no argument of this tool
    capsys.readouterr()
    with pytest.raises(SystemExit):  # no default: the command line must give it
        parse_tool()
    assert "the following arguments are required: -o/--output" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a fixed count
        parse_tool("-o", "x", "--pose", "1", "2")
    assert "--pose: expected 3 arguments" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # the table's other flags are not the tool's
        parse_tool("-o", "x", "--method", "last_ekf")
    assert "unrecognized arguments: --method" in capsys.readouterr().err


def test_a_tools_bad_value_is_one_line_naming_what_the_user_typed() -> None:
    with pytest.raises(ConfigError, match=r"^--pose\[1\]: must be finite, got nan$"):
        TOOL.load(parse_tool("-o", "x", "--pose", "1", "nan", "3"))
    with pytest.raises(ConfigError, match=r"^--t-pred: must be within \[0, 1\]"):
        TOOL.load(parse_tool("-o", "x", "--t-pred", "2"))
    with pytest.raises(ConfigError, match=r"^NAME: taken already$"):  # as its usage shows it
        TOOL.load(parse_tool("taken", "-o", "x"))


def test_a_tools_help_says_the_defaults() -> None:
    p = argparse.ArgumentParser()
    TOOL.add_arguments(p)
    text = " ".join(p.format_help().split())
    assert "a position (default 0 0 0)" in text  # as it is typed
    assert f"(default {PredictorConfig().t_pred_s:g})" in text
