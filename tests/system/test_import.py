"""liveris import: each source format round-trips; clock offsets are found; a real
DataFlash log imports, evaluates and replays through the predictor."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from liveris.analysis.evaluate import load
from liveris.analysis.importer import ImportSettings, build, write
from liveris.analysis.sources import SourceFormatError
from liveris.analysis.sources.dataflash_states import read_bin
from liveris.analysis.sources.mocap import read_mcs
from liveris.analysis.sources.vna import read_vna
from liveris.apps.cli import main
from services.predictor.core import PredictorConfig
from services.predictor.service import PredictorService
from services.recorder.replay import ReplayService, ReplaySettings
from tests.support import SHARED, Bus, running, until

REAL_BIN = SHARED / "data" / "ardupilot-test.BIN"
needs_bin = pytest.mark.skipif(not REAL_BIN.is_file(), reason="shared/data not present")


def test_vicon_tracker_csv(tmp_path: Path) -> None:
    f = tmp_path / "vicon.csv"
    f.write_text(
        "Objects\n100\n,,UAV\nFrame,Sub Frame,RX,RY,RZ,TX,TY,TZ\n,,deg,deg,deg,mm,mm,mm\n"
        "1,0,0,0,90,1200,0,2265\n2,0,,,,,,\n3,0,0,0,90,1201,0,2265\n"
    )
    poses = read_mcs(f)
    assert [p.t_ns for p in poses] == [0, 20_000_000]  # frame 2 lost: skipped, not guessed
    # body at (1.2, 0, 2.265) NWU, level: the RIS 0.265 m below it
    assert poses[0].position_nwu_m == pytest.approx((1.2, 0.0, 2.0))
    assert poses[0].attitude_nwu_rad == pytest.approx((0.0, 0.0, math.pi / 2))
    assert poses[0].body_position_nwu_m == pytest.approx((1.2, 0.0, 2.265))


def test_generic_mcs_csv_rolled(tmp_path: Path) -> None:
    f = tmp_path / "mcs.csv"
    f.write_text(
        "t_s,x_m,y_m,z_m,roll_rad,pitch_rad,yaw_rad\n0.5,0,0,2.265,1.5707963267948966,0,0\n"
    )
    (p,) = read_mcs(f)
    # FLU body rolled +90 deg about x: its -z (the RIS side) points along +y
    assert p.t_ns == 500_000_000
    assert p.position_nwu_m == pytest.approx((0.0, 0.265, 2.265))
    (q,) = read_mcs(f, tracks="ris")
    assert q.position_nwu_m == pytest.approx((0.0, 0.0, 2.265))


def test_vna_formats(tmp_path: Path) -> None:
    simple = tmp_path / "vna.csv"
    simple.write_text("t_s,s21_db\n0.00,-60.5\n0.02,-75.25\n")
    assert [(v.t_ns, v.s21_db) for v in read_vna([simple])] == [(0, -60.5), (20_000_000, -75.25)]
    long = tmp_path / "vna_complex.csv"
    rows = ["t_s,freq_hz,re,im"]
    for t in (0.0, 0.02):
        for f, mag in ((5.2e9, 0.1), (5.385e9, 0.001), (5.6e9, 0.1)):
            rows.append(f"{t},{f},{mag * math.cos(1)},{mag * math.sin(1)}")
    long.write_text("\n".join(rows) + "\n")
    got = read_vna([long])
    assert [v.s21_db for v in got] == pytest.approx([-60.0, -60.0])  # 0.001 at the carrier
    sweeps = []
    for k, db in enumerate((-61.0, -74.0)):
        p = tmp_path / f"sweep{k}.s2p"
        p.write_text(
            f"! t_s = {0.5 + 0.02 * k}\n# GHz S DB R 50\n"
            f"5.2 -20 0 -90 0 -90 0 -20 0\n5.385 -20 0 {db} 10 -90 0 -20 0\n"
        )
        sweeps.append(p)
    got = read_vna(sweeps)
    assert [(v.t_ns, v.s21_db) for v in got] == [(500_000_000, -61.0), (520_000_000, -74.0)]


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        ("t_s,s21\n0,1\n", "needs s21_db"),
        ("t_s,s21_db\n0,abc\n", "expected numbers"),
        ("t_s,s21_db\n0,nan\n", "non-finite"),
    ],
)
def test_vna_errors_name_the_file(tmp_path: Path, content: str, needle: str) -> None:
    f = tmp_path / "bad.csv"
    f.write_text(content)
    with pytest.raises(SourceFormatError, match=needle):
        read_vna([f])


def _lab_files(tmp_path: Path, vna_offset_s: float) -> tuple[Path, Path]:
    """A RIS log alternating like the paper, and a VNA on a clock vna_offset_s behind."""
    rng = np.random.default_rng(5)
    log = ["t_s,hex"]
    vna = ["t_s,s21_db"]
    for k in range(1500):  # 30 s at 50 Hz
        t = k * 0.02
        alternate = int(t // 6) % 2 == 0
        optimal = (k % 2 == 0) if alternate else True
        log.append(f"{t:.3f},{'7' * 30 if optimal else '0' * 30}")
        s21 = (-58.0 if optimal else -72.0) + rng.normal(0, 1)
        vna.append(f"{t - vna_offset_s + 0.004:.4f},{s21:.3f}")
    (tmp_path / "ris.csv").write_text("\n".join(log) + "\n")
    (tmp_path / "vna.csv").write_text("\n".join(vna) + "\n")
    return tmp_path / "ris.csv", tmp_path / "vna.csv"


def test_vna_is_aligned_to_the_ris_log(tmp_path: Path) -> None:
    ris, vna = _lab_files(tmp_path, vna_offset_s=0.74)
    out = tmp_path / "lab.mcap"
    imp = build(ImportSettings(vna=(str(vna),), ris_log=str(ris), output=str(out)))
    assert imp.offsets_ms["vna"] == pytest.approx(740, abs=20)  # within one 20 ms sample
    counts = write(imp, out, {"test": "1"})
    assert counts == {"vna/s21": 1500, "ris/latched": 1500, "ris/applied": 1500}
    rec = load(out)
    assert len(rec.vna) == 1500 and rec.applied[1].kind == "off"


@needs_bin
def test_real_dataflash_log() -> None:
    states = read_bin(REAL_BIN)
    assert len(states) == 24  # NKF1 at 10 Hz
    s = states[0]
    assert s.position_ned_m == pytest.approx((0.9315, -5.7226, 1.2152), abs=1e-4)
    assert s.attitude_ned_rad == pytest.approx(
        (math.radians(-7.18), math.radians(2.58), math.radians(337.09 - 360)), abs=1e-6
    )
    assert s.accel_body_m_s2[2] == pytest.approx(-9.781, abs=1e-3)
    assert s.t_fc_imu_ns <= s.t_fc_attitude_ns


@needs_bin
def test_fc_clock_is_aligned_to_motion_capture(tmp_path: Path) -> None:
    from liveris.analysis.sync import position_offset
    from services.predictor.core import predict_last_ekf

    states = read_bin(REAL_BIN)
    # Mocap of the same flight on a clock 0.3 s ahead, sampled at 100 Hz.
    t_fc = np.array([s.t_ref_ns for s in states])
    P = np.array(
        [predict_last_ekf(s.position_ned_m, s.attitude_ned_rad).position_nwu_m for s in states]
    )
    t = np.arange(t_fc[0], t_fc[-1], 10_000_000)
    rows = ["t_s,x_m,y_m,z_m,roll_rad,pitch_rad,yaw_rad"]
    for ti in t:
        x, y, z = (np.interp(ti, t_fc, P[:, i]) for i in range(3))
        rows.append(f"{(ti + 300_000_000) / 1e9:.4f},{x},{y},{z},0,0,0")
    (tmp_path / "m.csv").write_text("\n".join(rows) + "\n")
    mcs = read_mcs(tmp_path / "m.csv", tracks="ris")
    found = position_offset(states, mcs, max_lag_s=1.0)
    off, peak = found.offset_ns, found.peak
    one_sample_ns = np.median(np.diff(t_fc))  # NKF1 here comes every 40-80 ms
    assert abs(off - 300_000_000) <= one_sample_ns
    # 24 irregular records over 1 s: a clear but not perfect match (0.85 measured)
    assert peak > 0.8


@needs_bin
def test_import_cli_and_replay_through_the_predictor(
    bus: Bus, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "bin.mcap"
    assert main(["import", "--bin", str(REAL_BIN), "-o", str(out)]) == 0
    assert "uav/state 24" in capsys.readouterr().out
    poses = bus.collect("ris/pose_pred")
    with (
        running(PredictorService(PredictorConfig(), bus.options)),
        running(
            ReplayService(
                ReplaySettings(
                    str(out), speed="max", topics=("uav/state",), wait_subscribers_s=5.0
                ),
                bus.options,
            )
        ),
    ):
        assert until(lambda: len(poses) == 24, 10)
    assert main(["import", "-o", str(tmp_path / "x.mcap")]) == 2
    assert main(["import", "--mcs", str(tmp_path / "none.csv"), "-o", str(out)]) == 2


HEX = "F" * 30


@pytest.mark.parametrize(
    ("flag", "content", "needle"),
    [
        ("--ris-log", f"t_s,hex\n0.0,{HEX.lower()}\n", "x.csv:2: not a pattern of 30 upper-case"),
        ("--ris-log", f"t_s,hex\n0.0,{'A' * 3000}\n", "x.csv:2: not a pattern of 30"),
        ("--ris-log", f"t_s,hex\n1.0,{HEX}\n\n0.5,{HEX}\n", "x.csv:4: time goes backwards"),
        (
            "--mcs",
            "t_s,x_m,y_m,z_m,roll_rad,pitch_rad,yaw_rad\n1e30,0,0,2,0,0,0\n",
            "x.csv:2: time",
        ),
        ("--mcs", "Objects\n100\n,,UAV\n", "x.csv: a Vicon export cut short"),
        ("--mcs", "", "x.csv: empty, no header line"),
        ("--vna", "", "x.csv: empty, no header line"),
    ],
)
def test_bad_sources_are_one_line_naming_file_and_line(
    tmp_path: Path, capfd: pytest.CaptureFixture[str], flag: str, content: str, needle: str
) -> None:
    src = tmp_path / "x.csv"
    src.write_text(content)
    assert main(["import", flag, str(src), "-o", str(tmp_path / "o.mcap")]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "o.mcap").exists()


def test_a_file_that_is_not_dataflash_is_one_line_whatever_pymavlink_prints(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    # a record header, then noise: pymavlink reports every byte it skips, in C
    src = tmp_path / "x.BIN"
    src.write_bytes(b"\xa3\x95" + np.random.default_rng(1).bytes(200_000))
    assert main(["import", "--bin", str(src), "-o", str(tmp_path / "o.mcap")]) == 2
    out, err = capfd.readouterr()
    assert not out and err.strip().splitlines() == [
        f"liveris import: error: {src}: no XKF1 or NKF1 records"
    ]


def test_import_output_is_new_and_its_folder_made(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    vna = tmp_path / "vna.csv"
    vna.write_text("t_s,s21_db\n0,-60\n0.02,-61\n")
    out = tmp_path / "new" / "folder" / "lab.mcap"
    assert main(["import", "--vna", str(vna), "-o", str(out)]) == 0
    before = out.read_bytes()
    capsys.readouterr()
    assert main(["import", "--vna", str(vna), "-o", str(out)]) == 2
    assert "exists: refusing to overwrite it" in capsys.readouterr().err
    assert out.read_bytes() == before
    assert [v.s21_db for v in load(out).vna] == [-60.0, -61.0]


def test_a_csv_with_a_byte_order_mark_reads(tmp_path: Path) -> None:
    """A spreadsheet's UTF-8 export starts with a BOM: it was "no t_s or t_ns column"."""
    f = tmp_path / "vna.csv"
    f.write_bytes("\ufefft_s,s21_db\n0.00,-60.5\n".encode())
    assert [(v.t_ns, v.s21_db) for v in read_vna([f])] == [(0, -60.5)]


def test_a_touchstone_sweep_with_a_byte_order_mark_reads(tmp_path: Path) -> None:
    """Windows VNA software writes a BOM before the first "!": the sweep's time comment
    was then not seen."""
    p = tmp_path / "sweep.s2p"
    text = "! t_s = 0.5\n# GHz S DB R 50\n5.385 -20 0 -61 10 -90 0 -20 0\n"
    p.write_bytes(("\ufeff" + text).encode())
    assert [(v.t_ns, v.s21_db) for v in read_vna([p])] == [(500_000_000, -61.0)]


def test_a_motion_capture_pose_out_of_bounds_names_its_line(tmp_path: Path) -> None:
    from liveris.analysis.sources.mocap import read_mcs

    f = tmp_path / "mcs.csv"
    f.write_text("t_s,x_m,y_m,z_m,roll_rad,pitch_rad,yaw_rad\n0,0,0,2,0,0,0\n0.01,1e6,0,2,0,0,0\n")
    with pytest.raises(SourceFormatError, match=r"mcs\.csv:3: McsPose\.position_nwu_m"):
        read_mcs(f, "ris")


def test_a_ris_log_of_t_s_and_hex_alone_gives_the_s21_table(tmp_path: Path) -> None:
    """The format the README documents: the modes come from the patterns. _lab_files
    alternates for 6 s, then holds the optimum for 6 s, ...: optimal -58 dB, off -72 dB
    (+ 1 dB noise), so the table must read about -58, -72 and a 14 dB gain."""
    from liveris.analysis.evaluate import s21_summary

    ris, vna = _lab_files(tmp_path, vna_offset_s=0.0)
    out = tmp_path / "lab.mcap"
    write(build(ImportSettings(vna=(str(vna),), ris_log=str(ris), output=str(out))), out, {})
    rec = load(out)
    s = s21_summary(rec, (0, 10**12))
    assert s["avg_db"] == pytest.approx(-58.0, abs=0.2)
    assert s["off_avg_db"] == pytest.approx(-72.0, abs=0.2)
    assert s["gain_avg_db"] == pytest.approx(14.0, abs=0.3)
    assert s["n_active"] == pytest.approx(600, abs=10)  # two 6 s holds at 50 Hz


def test_the_kinds_a_ris_log_does_not_state_are_inferred() -> None:
    from liveris.analysis.sources.ris_log import infer_kinds

    on, off = "7" * 30, "0" * 30
    t = [k * 20_000_000 for k in range(12)]
    # an alternation, then the optimum held, with one optimum that is all zeros
    hexes = [on, off, on, off, on, off, on, "1" * 30, "1" * 30, off, "1" * 30, "1" * 30]
    kinds = infer_kinds(t, hexes)
    assert kinds[:7] == [("optimal", "alternate"), ("off", "alternate")] * 3 + [
        ("optimal", "alternate")
    ]
    assert kinds[7] == ("optimal", "active")
    assert kinds[9] == ("optimal", "active")  # all zeros between two others: the optimum
    # a run of zeros is the off mode; two toggles are no alternation
    assert (
        infer_kinds(t[:4], [off, off, on, on]) == [("off", "off")] * 2 + [("optimal", "active")] * 2
    )
    assert infer_kinds(t[:3], [on, off, on])[1] == ("optimal", "active")
    # toggles 0.5 s apart (a log of changes only, the mode put by hand) are no alternation
    slow = [k * 500_000_000 for k in range(6)]
    assert {m for _, m in infer_kinds(slow, [on, off] * 3)} == {"active", "off"}


@pytest.mark.parametrize(
    ("given", "field_says", "flag_says"),
    [
        ({}, "give at least one of bin, mcs, vna, ris_log", "of --bin, --mcs, --vna, --ris-log"),
        ({"mcs_offset_s": -3e6}, "mcs_offset_s: at most", "--mcs-offset-s: at most"),
        ({"fc_offset_s": float("nan")}, "fc_offset_s: at most", "--fc-offset-s: at most"),
        ({"ris_elements": 0}, "ris_elements must be within 1..", "--ris-elements must be"),
        ({"fc_align": "gyro"}, "fc_align: one of rates, position", "--fc-align: one of"),
        ({"mcs_tracks": "mcs"}, "mcs_tracks: one of body, ris, got 'mcs'", "got 'mcs'"),
        ({"vna_period_s": float("inf")}, "vna_period_s: must be finite", "--vna-period-s:"),
        ({"vna": "one.csv"}, "vna: a sequence of files", "--vna: a sequence"),
    ],
)
def test_import_settings_refuse_a_bad_value_in_one_line_naming_it(
    given: dict[str, object], field_says: str, flag_says: str
) -> None:
    """What the command line checked by hand: the settings check it, naming the field;
    the command line's error names the flag (a quoted value stays as it was)."""
    from liveris.analysis.importer import in_flags

    sources = {} if given == {} else {"mcs": "m.csv"}
    with pytest.raises(ValueError, match="^" + re.escape(field_says)) as caught:
        ImportSettings(output="out.mcap", **{**sources, **given})  # type: ignore[arg-type]
    (line,) = str(caught.value).splitlines()
    assert flag_says in in_flags(line)
