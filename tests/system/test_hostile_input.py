"""Hostile input on every edge the command line has: one line on stderr and exit code 2
(only a LiverisError is turned into a line, so each of these was a traceback, or worse,
until its check was added), and nothing of the user's harmed."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from liveris.apps.cli import main
from liveris.apps.registry import spec_of
from liveris.kernel.declare import load
from liveris.lab.sim.vna import VnaConfig
from tests.support import ROOT

POSE = ["--ris-pose", "1.2", "0", "2", "0", "0", "0"]
NINES = "9" * 400
LONG = "a" * 300  # a name over 255 bytes: Path.exists raises instead of saying no


def one_line_exit_2(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    try:
        code = main(list(argv))
    except SystemExit as exc:  # argparse refuses it while parsing
        code = exc.code  # type: ignore[assignment]
    err = capsys.readouterr().err
    lines = [ln for ln in err.strip().splitlines() if ln and not ln.startswith("usage:")]
    lines = [ln for ln in lines if not ln.startswith(" ")]  # argparse's usage wraps
    assert code == 2, err
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["solve", "--ris-pose", "1e308", "0", "2", "0", "0", "0", "--json"], "no channel"),
        (["solve", *POSE, "--carrier-hz", "1e308", "--json"], "error: --carrier-hz: must be in"),
        (["demo", "--offline", "--duration", "0"], "--duration"),
        (["demo", "--offline", "--duration", "5", "--seed", "-1"], "--seed"),
        (["demo", "--t-pred", "foo"], "expected a number or auto"),
        (["demo", "--t-pred", "5"], "--t-pred: must be within"),
        (["sim-uav", "--seed", "-1"], "--seed: must be in"),
        (["sim-uav", "--udp", "garbage"], "--udp: expected HOST:PORT"),
        (["sim-uav", "--tcp", "127.0.0.1:abc"], "--tcp: expected HOST:PORT"),
        (["sim-vna", "--seed", "-1"], "--seed: must be in"),
        (["predictor", "--namespace", "a*b"], "zenoh.namespace"),
        (["predictor", "--connect", "garbage"], "--connect garbage: not a zenoh endpoint"),
        (["predictor", "--rt-priority", "500"], "--rt-priority"),
        (["import", "--ris-log", "x.csv", "--mcs-offset-s", "1e308", "-o", "o.mcap"], "--mcs"),
        (["router", "--listen", "127.0.0.1:7447"], "did you mean tcp/127.0.0.1:7447?"),
        (["mav-ingest", "--device", "udpin:0.0.0.0:99999"], "--device: udpin:HOST"),
        (["mav-ingest", "--out", "tcp:127.0.0.1:5760"], "--out: 'tcp:127.0.0.1:5760'"),
        (["mav-ingest", "--out", "udpout:10.0.0.1"], "--out: expected HOST:PORT"),
        (["mav-ingest", "--out", "udpout:no-such-host.invalid:14550"], "--out udpout:no-such"),
        (["mav-ingest", "--out", "udpin:192.0.2.1:14550"], "--out udpin:192.0.2.1:14550: "),
        (["sim-vna", "--carrier-hz", "2.4e9"], "outside the swept band"),
        (["demo", "--duration", "5", "--seed", str(2**63 - 1)], "--seed"),
        (["eval", f"/tmp/{LONG}"], "no such file"),
        (["recover", f"/tmp/{LONG}", "-o", "x.mcap"], "no such file"),
        (["replay", f"/tmp/{LONG}"], "replay.file: no such file"),
        (["propagate", "--state", "/dev/zero"], "bytes, more than"),
    ],
)
def test_bad_command_lines(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, argv: list[str], needle: str
) -> None:
    argv = [str(tmp_path / a) if a in ("x.csv", "o.mcap") else a for a in argv]
    assert needle in one_line_exit_2(capsys, *argv)


@pytest.mark.parametrize(
    ("toml", "verb", "needle"),
    [
        (f"[predictor]\nt_pred_s = {NINES}\n", "predictor", "predictor.t_pred_s: a number"),
        (f"[ris]\ncarrier_hz = {NINES}\n", "optimizer", "ris.carrier_hz: too large"),
        ("[zenoh]\nconnect = 5\n", "predictor", "zenoh.connect: expected a list"),
        ("[zenoh]\nnamespace = 5\n", "optimizer", "zenoh.namespace: expected a string"),
        ("[zenoh]\npassword_file = 5\n", "ris-driver", "zenoh.password_file: expected a str"),
        ('[zenoh]\nlow_latency = "no"\n', "predictor", "zenoh.low_latency: expected true"),
        ("[ris.geometry]\nrows = 100000\ncols = 100000\n", "optimizer", "geometry.rows/cols"),
        ('[ris_driver]\nn_elements = 1000000000000\nfallback = "off"\n', "ris-driver", "n_elem"),
        (f"[sim_vna]\npoints = {NINES[:50]}\n", "sim-vna", "sim_vna.points"),
        ('[recorder]\nkey = ""\n', "recorder", "recorder.key: not a key expression"),
        ('[predictor]\n"evil\\nliveris predictor: started OK" = 1\n', "predictor", "'evil\\n"),
        ("[sim_vna]\nrate_hz = 1e-10\n", "sim-vna", "sim_vna.rate_hz"),
        ("[sim_uav]\nmcs_rate_hz = 1e-300\n", "sim-uav", "sim_uav.mcs_rate_hz"),
        ("[sim_vna]\nnoise_floor_db = 1e308\n", "sim-vna", "sim_vna.noise_floor_db"),
        ("[predictor]\nlever_arm_frd_m = [0, 0, 1e300]\n", "predictor", "lever_arm_frd_m"),
        ('[optimizer]\nschedule = "paper"\nphase_s = 1e-320\n', "optimizer", "optimizer.phase_s"),
        ('[zenoh]\nmode = "router"\n', "predictor", "zenoh.mode: expected one of peer, client"),
        ('[zenoh]\npassword_file = "/nope\\nliveris predictor: started OK"\n', "predictor", "\\n"),
    ],
)
def test_bad_config_files(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, toml: str, verb: str, needle: str
) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(toml)
    assert needle in one_line_exit_2(capsys, verb, "--config", str(f))


def test_the_vna_carrier_is_the_links(tmp_path: Path) -> None:
    """sim-vna reads [ris] for its antennas and carrier; --carrier-hz reaches its model,
    and --solver, which it has no use for, is not one of its flags."""
    spec = spec_of("sim-vna")
    assert "--solver" not in [f.option for f in spec.flags()]
    cfg = load(VnaConfig, "sim_vna", {"ris": {"carrier_hz": 5.6e9}})
    assert cfg.carrier_hz == 5.6e9


def test_outputs_under_a_file_are_refused_not_hung(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """A recorder whose --out lay under a regular file tried flight-2, -3, ... forever;
    eval and schema --out a file were tracebacks."""
    a_file = tmp_path / "a-file"
    a_file.write_text("mine\n")
    code = subprocess.run(
        [sys.executable, "-m", "liveris", "recorder", "--out", str(a_file / "x.mcap")],
        capture_output=True,
        text=True,
        timeout=30,
        cwd=ROOT,
    )
    assert code.returncode == 2 and "Traceback" not in code.stderr, code.stderr
    assert len(code.stderr.strip().splitlines()) == 1, code.stderr
    assert "--out" in one_line_exit_2(capsys, "schema", "--out", str(a_file))
    assert a_file.read_text() == "mine\n"


def test_a_pty_link_never_replaces_a_file(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """sim-ris --link over a regular file made it a symlink to a pty, and removed it at
    the end: a user's recording was lost that way."""
    precious = tmp_path / "flight.mcap"
    precious.write_bytes(b"\x89MCAP0\r\n recorded data")
    line = one_line_exit_2(capsys, "sim-ris", "--link", str(precious))
    assert "not replacing it" in line
    assert precious.read_bytes() == b"\x89MCAP0\r\n recorded data" and not precious.is_symlink()


def test_a_router_configuration_that_does_not_parse_is_one_line(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    bad = tmp_path / "zc.json5"
    bad.write_text("{{{{")
    line = one_line_exit_2(capsys, "router", "--zenoh-config", str(bad))
    assert ".rs:" not in line


def test_up_refuses_bad_commands_before_starting_anything(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    cases = {
        "rt": '["liveris", "predictor", "--rt-priority", "500"]',
        "connect": '["liveris", "predictor", "--connect", "garbage"]',
        "replay": f'["liveris", "replay", "{tmp_path / "none.mcap"}"]',
        "seed": '["liveris", "sim-uav", "--seed", "-1"]',
        "router": f'["liveris", "router", "--zenoh-config", "{tmp_path / "none.json5"}"]',
        "bare": '["liveris"]',
    }
    for name, command in cases.items():
        compose = tmp_path / f"{name}.yaml"
        compose.write_text(f"services:\n  svc:\n    image: live-ris\n    command: {command}\n")
        line = one_line_exit_2(capsys, "up", "-f", str(compose), "--logs", str(tmp_path / "l"))
        assert line.startswith("liveris up: error: svc"), (name, line)


def test_up_refuses_a_table_no_service_reads(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """[optimiser] is a misspelling, read by no one: refused before anything starts."""
    config = tmp_path / "pi.toml"
    config.write_text('[optimiser]\nschedule = "paper"\n')
    compose = tmp_path / "compose.yaml"
    compose.write_text(
        "services:\n  opt:\n    image: live-ris\n"
        f'    command: ["liveris", "optimizer", "--config", "{config}"]\n'
    )
    line = one_line_exit_2(capsys, "up", "-f", str(compose), "--logs", str(tmp_path / "l"))
    assert "unknown table [optimiser]; did you mean [optimizer]?" in line


def test_paths_in_the_way_are_one_line(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    a_file = tmp_path / "a-file"
    a_file.write_text("mine\n")
    pw = tmp_path / "pw.bin"
    pw.write_bytes(b"\xff\xfe\x00")
    config = tmp_path / "pw.toml"
    config.write_text(f'[zenoh]\npassword_file = "{pw}"\n')
    assert "password_file" in one_line_exit_2(capsys, "predictor", "--config", str(config))
    assert "regular file" in one_line_exit_2(capsys, "mav-ingest", "--device", str(a_file))
    compose = tmp_path / "c.yaml"
    compose.write_text('services:\n  p:\n    image: x\n    command: ["liveris", "predictor"]\n')
    assert "--logs" in one_line_exit_2(capsys, "up", "-f", str(compose), "--logs", str(a_file))
    # a folder where an output file goes: a run that cannot go on, one line, exit 1
    (tmp_path / "s" / "UavState.schema.json").mkdir(parents=True)
    assert main(["schema", "--out", str(tmp_path / "s")]) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert a_file.read_text() == "mine\n"


def test_links_that_are_someones_stay(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """Only a link to a pty (an earlier run's) is replaced: a /dev/serial/by-id name is
    a link too. A recorder's --out that is a link to nothing (a disk not mounted) is
    refused, not recorded beside it as 'name-2'."""
    by_id = tmp_path / "usb-FTDI-link"
    by_id.symlink_to("/dev/null")
    assert "not replacing it" in one_line_exit_2(capsys, "sim-ris", "--link", str(by_id))
    assert by_id.is_symlink() and str(by_id.readlink()) == "/dev/null"
    dangling = tmp_path / "flight.mcap"
    dangling.symlink_to(tmp_path / "unmounted" / "flight.mcap")
    out = subprocess.run(
        [sys.executable, "-m", "liveris", "recorder", "--out", str(dangling)],
        capture_output=True,
        text=True,
        timeout=30,
        cwd=ROOT,
    )
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["flight.mcap", "usb-FTDI-link"]


def test_settings_that_would_be_ignored_or_fail_at_open_are_refused(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    a_file = tmp_path / "a-file"
    a_file.write_text("mine\n")
    # --ekf-lag is added to the measured delay: with a fixed horizon it did nothing
    assert "--ekf-lag: only with" in one_line_exit_2(capsys, "predictor", "--ekf-lag", "0.02")
    # a recorder --out under a file is a setting liveris up can refuse before starting
    line = one_line_exit_2(capsys, "recorder", "--out", str(a_file / "x.mcap"))
    assert "--out:" in line and "is a file" in line
    # eval compares two flights; a third was dropped from --json without a word
    f = str(a_file)
    assert "two to compare" in one_line_exit_2(capsys, "eval", f, f, f)


def test_a_schemas_folder_where_the_lab_runs_does_not_stand_in_for_ours(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """liveris schema --out schemas/json makes ./schemas; the demo's processes started
    as python -m liveris then imported it instead of the package, and died."""
    from liveris.kernel.procs import ProcessGroup
    from tests.support import until

    (tmp_path / "schemas" / "json").mkdir(parents=True)
    monkeypatch.chdir(tmp_path)
    with ProcessGroup(tmp_path / "logs") as group:
        proc = group.start("schema", "schema", "UavState")
        assert until(lambda: proc.popen.poll() is not None, 30)
        assert proc.popen.returncode == 0, proc.log_tail()


def test_output_into_a_closed_pipe_is_no_traceback() -> None:
    """liveris schema | head: the reader goes away; the writer stops without a word."""
    out = subprocess.run(
        f"{sys.executable} -m liveris schema | head -c 10",
        shell=True,
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert out.stdout == '{\n  "$sche' and out.stderr == "", out.stderr
