"""``liveris eval``'s figures and report: the formats written and valid, the flights
named, one time axis, the comparison of two flights against their own evaluations."""

from __future__ import annotations

import json
import re
import struct
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from liveris.analysis.evaluate import load
from liveris.analysis.figures import (
    DEFAULT_FIGURE_FORMATS,
    error_time_series,
    mode_changes,
    parse_figure_formats,
    phase_spans,
)
from liveris.analysis.provenance import carrier_of, flight_detail
from liveris.analysis.report import ROWS, S21_ROWS, flight_names
from liveris.analysis.results import evaluate_flight
from liveris.apps.cli import build_parser, main
from liveris.kernel.ris import DEFAULT_CARRIER_HZ
from tests.support import ROOT
from tests.support.recordings import tiny_flight

MS = 1_000_000
S = 1_000_000_000
TRIM = ["--window", "trim", "--skip-start-s", "0.5", "--skip-end-s", "0.5"]
FIGURES = ("s21", "pose", "errors-time", "errors")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def eval_json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict:
    assert main(["eval", *argv, *TRIM, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def png_dpi(data: bytes) -> float:
    """Dots per inch from a PNG's pHYs chunk (pixels per metre)."""
    pos = len(PNG_SIGNATURE)
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind = data[pos + 4 : pos + 8]
        if kind == b"pHYs":
            x_per_m, _, unit = struct.unpack(">IIB", data[pos + 8 : pos + 17])
            assert unit == 1  # metres
            return x_per_m * 0.0254
        pos += 12 + length
    raise AssertionError("no pHYs chunk")


def svg_text(path: Path) -> str:
    """Every text of an SVG (its root checked to be <svg>)."""
    root = ET.parse(path).getroot()
    assert root.tag == "{http://www.w3.org/2000/svg}svg"
    return " ".join(t for el in root.iter() for t in (el.text, el.get("title")) if t)


def test_figure_formats_are_parsed_and_checked() -> None:
    assert parse_figure_formats("png,pdf") == ("png", "pdf")
    assert parse_figure_formats(" SVG ,png,svg") == ("svg", "png")
    for bad in ("png,gif", "", "png,"):
        with pytest.raises(ValueError, match="unknown format"):
            parse_figure_formats(bad)


def test_an_unknown_format_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tiny_flight(tmp_path / "f.mcap", seconds=2)
    out = tmp_path / "r"
    assert main(["eval", str(f), "--out", str(out), "--figure-formats", "png,jpeg"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--figure-formats" in err[0] and "'jpeg'" in err[0], err
    assert not out.exists() or not any(out.iterdir())  # refused before anything was written


def test_every_figure_in_every_format_titled_by_its_flight(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    phases = [(0, "ground"), (1 * S, "hover"), (int(1.8 * S), "descend")]
    f = tiny_flight(
        tmp_path / "hover-7.mcap",
        seconds=2,
        extra=[("sim/phase", json.dumps({"phase": p, "t_ns": t}).encode()) for t, p in phases],
        metadata={"scenario": "ii", "carrier_hz": "5.8e9", "started_ns": "0"},
    )
    out = tmp_path / "r"
    doc = eval_json(capsys, str(f), "--out", str(out), "--figure-formats", "svg,png,pdf")
    assert doc["name"] == "hover-7"
    for name in FIGURES:
        png = (out / f"hover-7-{name}.png").read_bytes()
        assert png.startswith(PNG_SIGNATURE) and png_dpi(png) == pytest.approx(300, abs=0.1)
        pdf = (out / f"hover-7-{name}.pdf").read_bytes()
        assert pdf.startswith(b"%PDF-") and pdf.rstrip().endswith(b"%%EOF")
        text = svg_text(out / f"hover-7-{name}.svg")
        assert "hover-7 (scenario ii, recorded 1970-01-01 00:00 UTC)" in text, name
        if name != "errors":  # the histograms have no time axis
            assert "time since first uav/state (s)" in text, name
    s21 = svg_text(out / "hover-7-s21.svg")
    assert "carrier 5.800 GHz" in s21 and "not in the recording" not in s21
    assert {"ground", "hover", "descend"} <= set(s21.split())  # the phases named
    assert "RIS position, NWU (m)" in s21
    pose = svg_text(out / "hover-7-pose.svg")
    assert "RIS x, NWU (m)" in pose and "RIS roll Φ, NWU (rad)" in pose
    hist = svg_text(out / "hover-7-errors.svg")
    for axis in ("position error (cm)", "roll Φ error (rad)", "yaw Ψ error (rad)"):
        assert f"RIS {axis}" in hist  # attitude histograms beside the position one
    report = (out / "report.md").read_text()
    for name in FIGURES:
        assert f"(hover-7-{name}.png)" in report  # embedded
        assert f"[PDF](hover-7-{name}.pdf)" in report and f"[SVG](hover-7-{name}.svg)" in report


def test_by_default_png_and_pdf() -> None:
    from liveris.apps.registry import tool_of

    settings = tool_of("eval").load(build_parser().parse_args(["eval", "f.mcap"]))
    assert settings.formats == DEFAULT_FIGURE_FORMATS == ("png", "pdf")


def test_two_flight_mcap_files_are_named_by_their_folders(tmp_path: Path) -> None:
    a, b = tmp_path / "a" / "flight.mcap", tmp_path / "b" / "flight.mcap"
    assert flight_names([a, b]) == ["a/flight", "b/flight"]
    assert flight_names([a, tmp_path / "static.mcap"]) == ["flight", "static"]
    assert flight_names([a, a]) == ["a/flight #1", "a/flight #2"]


def test_the_flight_is_described_from_the_recording_metadata(tmp_path: Path) -> None:
    recorder = {"namespace": "demo", "started_ns": str(1_700_000_000 * S)}
    assert flight_detail(recorder) == "recorded 2023-11-14 22:13 UTC"
    imported = {"bin": "/lab/00000042.BIN", "mcs": "vicon.csv", "vna": "", "ris_log": ""}
    assert flight_detail(imported) == "imported from 00000042.BIN, vicon.csv"
    assert flight_detail({"started_ns": str(10**30)}) == ""  # no calendar holds it
    assert carrier_of({"carrier_hz": "5.8e9"}) == (5.8e9, "")
    for meta in ({}, {"carrier_hz": "nan"}, {"carrier_hz": "fast"}):
        hz, note = carrier_of(meta)
        assert hz == DEFAULT_CARRIER_HZ and "not in the recording" in note
    # from the summary of a finished file, and from the head of one a killed recorder left
    for finish in (True, False):
        f = tiny_flight(tmp_path / f"{finish}.mcap", seconds=1, finish=finish, metadata=recorder)
        assert load(f).metadata["liveris"] == recorder


def test_phase_spans_run_to_the_next_phase() -> None:
    spans = phase_spans([(5, "hover"), (1, "climb"), (9, "descend"), (20, "landed")], 12)
    assert spans == [(1, 5, "climb"), (5, 9, "hover"), (9, 12, "descend")]
    assert phase_spans([], 12) == []


def test_only_changes_of_the_ris_mode_are_marked() -> None:
    modes = [(3, "active"), (1, "alternate"), (5, "active"), (7, "alternate"), (8, "alternate")]
    assert mode_changes(modes) == [(1, "alternate"), (3, "active"), (7, "alternate")]


def test_error_over_time_against_the_hand_values(tmp_path: Path) -> None:
    # Still, 2 cm north of the truth and yawed 0.01 rad (NED; NWU yaw is its negative),
    # first state 7 s into the recording's clock: the errors are 2 cm and 0.01 rad of yaw
    # at every prediction, each at its target time, its state's time + t_pred (13 ms),
    # counted from the first state.
    f = tiny_flight(tmp_path / "f.mcap", seconds=3, start_ns=7 * S, north_m=0.02, yaw_ned_rad=0.01)
    result, series = evaluate_flight(f, "trim", 0.5, 0.5, 0.013)
    assert result["window_s"] == pytest.approx([0.5, 2.48])
    errors = error_time_series(series)
    assert set(errors) == {"forward", "last_ekf"}
    for e in errors.values():
        k = np.arange(150)
        targets_s = (k * 20 + 13) / 1000
        expected = targets_s[(targets_s >= 0.5) & (targets_s <= 2.48)]
        assert e["t_s"] == pytest.approx(expected, abs=1e-9)
        assert e["pos_err_cm"] == pytest.approx(np.full(len(expected), 2.0), abs=1e-6)
        assert e["att_err_rad"] == pytest.approx(
            np.tile([0.0, 0.0, 0.01], (len(expected), 1)), abs=1e-9
        )
    avg = result["prediction"]["forward"]
    assert avg["pos_err_avg_cm"] == pytest.approx(2.0)
    assert avg["yaw_err_max_rad"] == pytest.approx(0.01)


def test_two_flights_side_by_side_with_their_own_numbers(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
    a = tiny_flight(tmp_path / "a" / "flight.mcap", seconds=2, north_m=0.01)
    b = tiny_flight(tmp_path / "b" / "flight.mcap", seconds=3, north_m=0.03, yaw_ned_rad=0.02)
    single = [eval_json(capsys, str(f), "--no-figures") for f in (a, b)]
    out = tmp_path / "r"
    doc = eval_json(capsys, str(a), str(b), "--out", str(out), "--figure-formats", "svg")
    c = doc["comparison"]
    assert c["flights"] == ["a/flight", "b/flight"]
    assert [f["name"] for f in doc["flights"]] == ["a/flight", "b/flight"]
    for method in ("forward", "last_ekf"):
        for key, _, _ in ROWS:
            assert c["prediction"][method][key] == [s["prediction"][method][key] for s in single]
    for key, _, _ in S21_ROWS:
        assert c["s21"][key] == [s["s21"][key] for s in single]
    assert c["prediction"]["forward"]["pos_err_avg_cm"] == pytest.approx([1.0, 3.0])

    report = (out / "report.md").read_text()
    table = report[report.index("## Comparison") :]
    assert "| | a/flight | b/flight |" in table
    for method, title in (("forward", "Forward Propagation"), ("last_ekf", "Last EKF Est.")):
        for key, label, unit in ROWS:
            v = c["prediction"][method][key]
            cells = [f"{x:.2f} {unit}" if unit == "cm" else f"{x:.4f} {unit}" for x in v]
            assert f"| {label}, {title} | {cells[0]} | {cells[1]} |" in table
    for key, label, _ in S21_ROWS:
        v = c["s21"][key]
        cells = [f"{x:.2f} dB" if x is not None else "-" for x in v]
        assert f"| {label} | {cells[0]} | {cells[1]} |" in table
    assert "a/flight" in svg_text(out / "1-flight-pose.svg")
    assert "b/flight" in svg_text(out / "2-flight-pose.svg")


def test_no_figures_loads_no_matplotlib(tmp_path: Path) -> None:
    f = tiny_flight(tmp_path / "f.mcap", seconds=1)
    probe = (
        "import sys; from liveris.apps.cli import build_parser, main; "
        f"main(['eval', {str(f)!r}, '--no-figures', '--out', {str(tmp_path / 'r')!r}, "
        "'--window', 'trim', '--skip-start-s', '0.1', '--skip-end-s', '0.1']); "
        "print('matplotlib' in sys.modules)"
    )
    done = subprocess.run(
        [sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "False"


def test_the_run_facts_come_from_the_services_settings_records() -> None:
    from liveris.analysis.provenance import carrier_of, run_facts

    metadata = {
        "liveris": {"namespace": "lab", "started_ns": str(1_700_000_000 * S)},
        "liveris.settings.sim-vna": {"settings.ris.scenario": "iii"},
        "liveris.settings.optimizer": {
            "settings.ris.scenario": "ii",
            "settings.ris.carrier_hz": "5800000000.0",
            "settings.ris.solver": "exact",
        },
        "liveris.settings.predictor": {"settings.t_pred_s": '"auto"'},
    }
    facts = run_facts(metadata)
    # the optimizer's word first: it chose the patterns
    assert facts["scenario"] == "ii" and facts["solver"] == "exact"
    assert carrier_of(facts) == (5.8e9, "")
    assert flight_detail(facts).startswith("scenario ii, recorded 2023-11-14")
    assert run_facts({}) == {}


@pytest.mark.parametrize(
    ("given", "says"),
    [
        ({"files": ("a.mcap", "b.mcap", "c.mcap")}, "files: one flight, or two to compare; got 3"),
        ({"window": "hover"}, "window: auto or trim, got 'hover'"),
        ({"skip_end_s": float("nan")}, "skip_end_s: seconds from 0 to"),
        ({"predictor": "auto"}, "predictor.t_pred_s: auto needs a driver's measured delays"),
        ({"figure_formats": "png,gif"}, "figure_formats: unknown format 'gif'"),
        ({"foxglove": "x.mcap", "files": ("a.mcap", "b.mcap")}, "foxglove: one flight at a"),
    ],
)
def test_eval_settings_refuse_a_bad_value_in_one_line_naming_it(
    given: dict[str, object], says: str
) -> None:
    from liveris.analysis.report import EvalSettings
    from services.predictor.core import PredictorConfig

    if "predictor" in given:
        given = {"predictor": PredictorConfig(t_pred_s=given["predictor"])}  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="^" + re.escape(says)) as caught:
        EvalSettings(**{"files": ("a.mcap",), **given})  # type: ignore[arg-type]
    assert len(str(caught.value).splitlines()) == 1
