"""The command-line tools: JSON output against the cores, exit code 2 on bad input."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from liveris.apps.cli import main
from liveris.kernel.config import load_toml
from schemas import RisConfig
from tests.support import ROOT
from tests.support.recordings import STATE


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_solve_json(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(
        capsys,
        "solve",
        "--scenario",
        "ii",
        "--ris-pose",
        "1.2",
        "0",
        "2",
        "0",
        "0",
        "0",
        "--solver",
        "exact",
        "--json",
    )
    assert code == 0
    obj = json.loads(out)
    assert len(obj["bits"]) == 120 and set(obj["bits"]) <= {"0", "1"}
    assert len(obj["hex"]) == 30 and obj["solver"] == "exact"
    assert obj["h_eff_db"] > obj["h_eff_off_db"] + 10  # scenario (ii): wide margin
    assert 0 <= obj["c_rad"] < 2 * math.pi
    RisConfig(
        seq=0,
        bits=obj["bits"],
        hex=obj["hex"],
        mode="active",
        solver="exact",
        h_eff_db=obj["h_eff_db"],
        c_rad=obj["c_rad"],
    )  # consistent bits and hex


def test_solve_accepts_negative_numbers(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(
        capsys, "solve", "--ris-pose", "1.2", "-0.05", "2", "-0.01", "0.02", "-0.1", "--json"
    )
    assert code == 0 and json.loads(out)["solver"] == "paper"


@pytest.mark.parametrize(
    "argv",
    [
        ["solve", "--ris-pose", "1", "2", "3"],
        ["solve", "--scenario", "iv", "--ris-pose", "1", "0", "2", "0", "0", "0"],
        ["solve", "--ris-pose", "1", "nan", "2", "0", "0", "0"],
        ["solve", "--ris-pose", "1", "0", "inf", "0", "0", "0"],
        ["propagate", "--state", "/nonexistent.json"],
        ["predictor", "--rt-priority", "0", "--no-multicast-scouting"],
        ["chain", "--rt-priority", "100", "--no-multicast-scouting"],
    ],
)
def test_bad_input_exits_2_with_one_line(
    capsys: pytest.CaptureFixture[str], argv: list[str]
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        code = main(argv)
        raise SystemExit(code)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err and "Traceback" not in err
    assert "error:" in err.splitlines()[-1]


def test_propagate_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "state.json"
    f.write_text(json.dumps(STATE))
    code, out, _ = run(capsys, "propagate", "--state", str(f), "--t-pred", "0.02", "--json")
    assert code == 0
    pose = json.loads(out)
    # velocity extrapolation plus the lever arm straight down: RIS at z_nwu = 2.0
    assert pose["position_nwu_m"] == pytest.approx([1.2 + 0.2 * 0.02, 0.0, 2.0], abs=1e-12)
    assert pose["t_target_ns"] == 5_020_000_000
    code, out, _ = run(capsys, "propagate", "--state", str(f), "--method", "last_ekf", "--json")
    assert json.loads(out)["position_nwu_m"] == pytest.approx([1.2, 0.0, 2.0], abs=1e-12)


@pytest.mark.parametrize(
    ("patch", "needle"),
    [({"position_ned_m": [1, 2]}, "position_ned_m"), ({"gyro_body_rad_s": None}, "gyro")],
)
def test_propagate_rejects_bad_state(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], patch: dict, needle: str
) -> None:
    f = tmp_path / "state.json"
    f.write_text(json.dumps({**STATE, **patch}))
    code, _, err = run(capsys, "propagate", "--state", str(f))
    assert code == 2 and needle in err and len(err.strip().splitlines()) == 1
    f.write_text(json.dumps(STATE).replace("-9.80665", "NaN"))
    code, _, err = run(capsys, "propagate", "--state", str(f))
    assert code == 2 and "non-finite" in err


def test_schema_export(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, _ = run(capsys, "schema", "--out", str(tmp_path))
    assert code == 0
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == [
        "McsPose.schema.json",
        "RisApplied.schema.json",
        "RisConfig.schema.json",
        "RisLatched.schema.json",
        "RisPose.schema.json",
        "UavState.schema.json",
        "VnaS21.schema.json",
    ]
    assert (
        json.loads((tmp_path / "UavState.schema.json").read_text())["title"] == "liveris.UavState"
    )


def test_console_script_runs() -> None:
    exe = Path(sys.executable).with_name("liveris")
    out = subprocess.run(
        [str(exe), "solve", "--ris-pose", "1.2", "0", "2", "0", "0", "0", "--json"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert json.loads(out.stdout)["solver"] == "paper"


@pytest.mark.parametrize(
    "folder", ["mav_ingest", "predictor", "optimizer", "ris_driver", "recorder"]
)
def test_python_dash_m_services(folder: str) -> None:
    out = subprocess.run(
        [sys.executable, "-m", f"services.{folder}", "--help"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "--connect ENDPOINT" in out.stdout and "--namespace" in out.stdout


@pytest.mark.parametrize(
    ("toml", "verb", "needle"),
    [
        ('[predictor]\nt_pred_s = "soon"\n', "predictor", "predictor.t_pred_s: a number or auto"),
        ("[predictor]\nt_pred_s = -1.0\n", "predictor", "predictor.t_pred_s: must be within"),
        (
            "[predictor.stationarity]\nwindow_samples = 1\n",
            "predictor",
            "predictor.stationarity.window_samples",
        ),
        ('[ris]\nsolver = "magic"\n', "optimizer", "ris.solver: expected one of"),
        ("[ris]\ntx_nwu_m = [1, 2]\n", "optimizer", "ris.tx_nwu_m: expected 3"),
        ('[ris]\nscenario = "iv"\n', "optimizer", "ris.scenario: unknown scenario"),
        ('[ris]\nscenario = "iv"\n', "ris-driver", "ris.scenario: unknown scenario"),
        # the settings that moved to the shared table say where they are now
        ('[optimizer]\nsolver = "exact"\n', "optimizer", "optimizer.solver: a setting of [ris]"),
        ('[ris_driver]\nscenario = "i"\n', "ris-driver", "ris_driver.scenario: a setting of [ris]"),
        ("[ris_driver]\nmax_rate_hz = 0\n", "ris-driver", "ris_driver.max_rate_hz"),
        ("[ris_driver]\nbaudrate = 9600\n", "ris-driver", "ris_driver.baudrate: unknown setting"),
        ("[mav_ingest]\nrate_hz = 5000.0\n", "mav-ingest", "mav_ingest.rate_hz"),
        ("[recorder]\nflush_s = 0.0\n", "recorder", "recorder.flush_s"),
        ('[zenoh]\nmode = "client"\n', "predictor", "client needs at least one --connect"),
        ("[zenoh]\nmodes = 1\n", "predictor", "zenoh.modes: unknown setting"),
        ("[predictor\n", "predictor", "not valid TOML"),
        # a misspelt table was read by no one, and its settings silently left at defaults
        ("[predicter]\nt_pred_s = 0.02\n", "predictor", "unknown table [predicter]; did you"),
        (
            "[predictor.stationarty]\nwindow_samples = 5\n",
            "predictor",
            "unknown table [predictor.stationarty]; did you mean [predictor.stationarity]? "
            "(known: [predictor.stationarity])",
        ),
        ("[ris.geometri]\nrows = 2\n", "optimizer", "unknown table [ris.geometri]; did you"),
        ("[optimizer.ris]\nsolver = 1\n", "optimizer", "optimizer.ris: a setting of [ris]"),
        ("t_pred_s = 0.02\n", "predictor", "t_pred_s: a setting outside any table"),
    ],
)
def test_bad_config_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], toml: str, verb: str, needle: str
) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(toml)
    code, _, err = run(capsys, verb, "--config", str(f))
    assert code == 2
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert len(lines) == 1 and needle in lines[0], err


def test_recover_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from liveris.kernel.mcap_io import FlightWriter

    src = tmp_path / "a.mcap"
    with open(src, "wb") as f:
        w = FlightWriter(f)
        w.add("ris/mode", b"off", 1)
        w.flush()  # then "killed": no footer
    code, out, _ = run(capsys, "recover", str(src), "-o", str(tmp_path / "b.mcap"))
    assert code == 0 and "recovered 1 messages" in out
    code, _, err = run(capsys, "recover", str(tmp_path / "none.mcap"), "-o", "x.mcap")
    assert code == 2 and "no such file" in err


def test_eval_cli_on_a_recorded_flight(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """eval's JSON has the documented shape; figures and report are written."""
    from tests.support.recordings import tiny_flight

    mcap = tiny_flight(tmp_path / "f.mcap")
    code, out, _ = run(
        capsys,
        "eval",
        str(mcap),
        "--json",
        "--window",
        "trim",
        "--skip-start-s",
        "0.5",
        "--skip-end-s",
        "0.5",
        "--out",
        str(tmp_path / "r"),
    )
    assert code == 0
    doc = json.loads(out)
    for method in ("forward", "last_ekf"):
        for key in (
            "pos_err_avg_cm",
            "pos_err_max_cm",
            "roll_err_avg_rad",
            "pitch_err_avg_rad",
            "yaw_err_avg_rad",
            "roll_err_max_rad",
        ):
            assert math.isfinite(doc["prediction"][method][key])
    assert {"avg_db", "gain_avg_db", "gain_max_db"} <= set(doc["s21"])
    assert "sync_offset_ms" in doc
    files = {p.name for p in (tmp_path / "r").iterdir()}
    assert {"report.md", "results.json", "f-s21.png", "f-pose.png", "f-errors.png"} <= files
    assert "Forward Propagation" in (tmp_path / "r" / "report.md").read_text()
    code, _, err = run(capsys, "eval", str(mcap), "--window", "trim", "--skip-start-s", "50")
    assert code == 2 and "shorter than" in err


def test_demo_never_writes_into_an_earlier_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Its config.toml and summary.json were rewritten over those of the run already there."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.toml").write_text("# the earlier flight's\n")
    assert main(["demo", "--out", str(run)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "exists and is not an empty folder" in err[0], err
    assert (run / "config.toml").read_text() == "# the earlier flight's\n"


@pytest.mark.parametrize("where", ["dangling link", "under a file", "name too long", "empty"])
def test_demo_out_that_cannot_be_made_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], where: str
) -> None:
    """A dangling symlink or a path under a file as --out ended in a traceback."""
    if where == "dangling link":
        out = tmp_path / "link"
        out.symlink_to(tmp_path / "nowhere" / "at-all")
    elif where == "under a file":
        (tmp_path / "file").write_text("x")
        out = tmp_path / "file" / "run"
    elif where == "name too long":
        out = tmp_path / ("a" * 300)
    else:
        out = ""  # type: ignore[assignment]  # ran the whole demo as if not given
    assert main(["demo", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and ("cannot make the folder" in err[0] or "empty" in err[0]), err


def test_two_demos_in_one_second_get_folders_of_their_own(tmp_path: Path) -> None:
    from liveris.lab.flight_demo import _new_run_folder

    stamp = tmp_path / "runs" / "20261216-120000"
    made = [_new_run_folder(stamp) for _ in range(3)]
    assert [p.name for p in made] == [stamp.name, f"{stamp.name}-2", f"{stamp.name}-3"]
    assert all(p.is_dir() for p in made)


def test_a_dangling_runs_link_is_said_so(tmp_path: Path) -> None:
    from liveris.errors import UsageError
    from liveris.lab.flight_demo import _new_run_folder

    (tmp_path / "runs").symlink_to(tmp_path / "gone")
    with pytest.raises(UsageError, match="cannot make .*runs"):
        _new_run_folder(tmp_path / "runs" / "20261216-120000")


def test_a_misspelt_table_is_one_line_naming_the_known_ones(tmp_path: Path) -> None:
    """As users run it: the service as a process, its stderr whole."""
    f = tmp_path / "pi.toml"
    f.write_text("[predicter]\nt_pred_s = 0.02\n")
    out = subprocess.run(
        [sys.executable, "-m", "liveris", "predictor", "--config", str(f)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert out.stderr.splitlines() == [
        f"liveris predictor: error: {f}: unknown table [predicter]; did you mean [predictor]? "
        "(known: [mav_ingest], [optimizer], [predictor], [recorder], [replay], [ris], "
        "[ris_driver], [sim_ris], [sim_uav], [sim_vna], [view], [zenoh])"
    ]


def _help(capsys: pytest.CaptureFixture[str], verb: str) -> str:
    with pytest.raises(SystemExit) as ex:
        main([verb, "--help"])
    assert ex.value.code == 0
    return capsys.readouterr().out


def test_every_verbs_help_says_what_it_does_and_its_defaults(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Each verb's --help opens with what it does (the tools had only the usage and
    their flags), and a declared verb's flags say their defaults."""
    from liveris.apps.registry import SERVICES, TOOLS, spec_of, tool_of
    from liveris.kernel.declare import MISSING

    for verb in [*SERVICES, *TOOLS]:
        text = _help(capsys, verb)
        first = text.split("\n\n")[1]  # after the usage lines
        assert not first.startswith(("options:", "positional arguments:")), (verb, text)
        assert len(first.split()) >= 4, (verb, first)
        flags = spec_of(verb).flags() if verb in SERVICES else tool_of(verb).flags()
        flat = " ".join(text.split())
        for flag in flags:
            d = flag.default
            if d is MISSING or d is None or d == () or isinstance(d, bool):
                continue
            assert "(default " in flag.help and " ".join(flag.help.split()) in flat, (verb, flag)
    # by hand, as the user reads them
    assert "seconds to wait at most for the expected services and their answers (default 3)" in (
        " ".join(_help(capsys, "status").split())
    )
    assert "-f FILE, --file FILE the compose file (default compose.yaml)" in " ".join(
        _help(capsys, "up").split()
    )
    assert "periods the figures are over (default 10000)" in " ".join(_help(capsys, "hz").split())


@pytest.mark.parametrize("config", sorted((ROOT / "deploy" / "config").glob("*.toml")))
def test_the_deployed_config_files_load(config: Path) -> None:
    load_toml(config)  # every table one some service reads
