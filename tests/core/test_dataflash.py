"""The DataFlash reader against pymavlink's DFReader (an independent reader of the same
logs) and against logs whose bytes are written here: every field, scaled ones included;
damage read past with the bytes counted; hostile FMT records."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from liveris.analysis import dataflash
from liveris.analysis.dataflash import DataFlashError, read
from liveris.analysis.sources import SourceFormatError
from liveris.analysis.sources.dataflash_states import read_bin, read_bin_log
from liveris.apps.cli import main
from tests.support.dataflash_logs import IMU, NKF1, XKF1, LogBytes

# every format character, in two types: a format string holds at most 16
ALL = ("abBghHiIfdnNZ", "A,b,B,g,h,H,i,I,f,d,n,N,Z")
SCL = ("cCeELMqQ", "c,C,e,E,L,M,q,Q")
T_XKF1, T_NKF1, T_IMU, T_ALL, T_ATT, T_SCL = 200, 201, 202, 203, 204, 205
WANTED = ("XKF1", "NKF1", "IMU", "ALL", "SCL")


def flight(n: int = 40) -> LogBytes:
    """An EKF3 flight: XKF1 from three cores, IMU 0 and 1, an NKF1, a type with every
    format character, one nobody wants; FMTs written where a type is first used, as
    ArduPilot 4 does."""
    log = LogBytes()
    log.fmt(T_IMU, "IMU", *IMU)
    log.fmt(T_ATT, "ATT", "QccccCCCC", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw")
    for k in range(n):
        t_us = 1_000_000 + 10_000 * k
        for i in (0, 1):
            gyr = (0.01 * k, -0.02, 0.5 * i)
            acc = (0.1, -0.2 * i, -9.81 + 0.001 * k)
            log.rec(T_IMU, t_us + i, i, *gyr, *acc, 0, 0, 25.5, 1, 1, 400, 1000)
        log.rec(T_ATT, t_us + 3, 1, 2, 3, 4, 5, 6, 7, 8)
        if k == 2:
            log.fmt(T_XKF1, "XKF1", *XKF1)
            log.fmt(T_NKF1, "NKF1", *NKF1)
            log.fmt(T_ALL, "ALL", *ALL)
            log.fmt(T_SCL, "SCL", *SCL)
        if k >= 2:
            for core in (0, 1, 2):
                log.rec(
                    T_XKF1,
                    t_us + 2000 + core,
                    core,
                    -718 + 3 * k,  # Roll -7.18 deg and on
                    258 - 100 * core,
                    (33709 + 1000 * k) % 36000,  # Yaw 337.09 deg and on, through north
                    0.25 * k,
                    -0.5,
                    0.125 * core,
                    0.0,
                    0.9375 + k,
                    -5.75,
                    1.25 - 0.03125 * k,
                    -3,
                    4,
                    -5,
                    -123456 + k,
                )
            nkf1 = (-7, -6, 5, 3.5, 4.5, 5.5, 6.5, 7.5, 8.5, 9.5, -1, -2, -3, 700 + k)
            log.rec(T_NKF1, t_us + 2500, *nkf1)
            log.rec(
                T_ALL,
                list(range(-16 + k, 16 + k)),
                -5,
                250,
                1.5,
                -32000,
                65000,
                -2_000_000_000,
                4_000_000_000,
                0.1,
                1 / 3,
                b"ab",
                b"a name",
                b"a long message, not all of it",
            )
            log.rec(
                T_SCL,
                -12345,
                54321,
                -1_234_567,
                3_000_000_000,
                -353_123_456,  # a latitude, 1e-7 deg
                5,
                -(2**62),
                2**63 + k,
            )
    return log


def _pymavlink(path: Path, names: tuple[str, ...]) -> dict[str, list[Any]]:
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import DFReader

    log = DFReader.DFReader_binary(str(path), zero_time_base=False)
    out: dict[str, list[Any]] = {n: [] for n in names}
    while (m := log.recv_match(type=list(names))) is not None:
        out[m.get_type()].append(m)
    return out


def _plain(value: Any) -> Any:
    """A value as pymavlink gives it: strings decoded, int16[32] as a list."""
    if isinstance(value, bytes):
        return value.decode()
    if hasattr(value, "tolist"):
        return value.tolist()
    return list(value) if not isinstance(value, (int, float, str)) else value


def test_every_field_of_the_wanted_types_is_pymavlinks(tmp_path: Path) -> None:
    path = tmp_path / "flight.BIN"
    path.write_bytes(flight().data)
    ours = read(path, dict.fromkeys(WANTED))
    theirs = _pymavlink(path, WANTED)
    counts = {"XKF1": 114, "NKF1": 38, "IMU": 80, "ALL": 38, "SCL": 38}
    assert {n: len(v) for n, v in theirs.items()} == counts
    for name, msgs in theirs.items():
        cols = ours.columns[name]
        assert list(cols) == msgs[0].fmt.columns
        for c in cols:
            assert [_plain(v) for v in cols[c]] == [_plain(getattr(m, c)) for m in msgs], (name, c)
    assert not ours.damage
    # and against the numbers as written: hundredths, 1e-7, the multi-core lanes
    x = ours.columns["XKF1"]
    assert x["C"].tolist()[:3] == [0, 1, 2]
    assert x["Roll"][0] == -712 / 100 and x["Yaw"][0] == 35709 / 100
    assert x["OH"][0] == -123454 / 100
    a, sc = ours.columns["ALL"], ours.columns["SCL"]
    assert (
        a["A"][0].tolist() == list(range(-14, 18)) and a["Z"][0] == b"a long message, not all of it"
    )
    assert sc["L"][0] == -353_123_456 / 1e7 and sc["E"][0] == 3_000_000_000 / 100
    assert sc["c"][0] == -12345 / 100 and sc["Q"][0] == 2**63 + 2


def test_only_the_wanted_columns_and_records(tmp_path: Path) -> None:
    path = tmp_path / "flight.BIN"
    path.write_bytes(flight().data)
    got = read(path, {"XKF1": ("TimeUS", "C", "Roll"), "IMU": None}, keep={"XKF1": ("C", 1)})
    assert set(got.columns) == {"XKF1", "IMU"}
    assert list(got.columns["XKF1"]) == ["TimeUS", "C", "Roll"]
    assert got.columns["XKF1"]["C"].tolist() == [1] * 38
    assert got.columns["XKF1"]["TimeUS"][0] == 1_022_001


def test_windows_read_what_one_read_does(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "flight.BIN"
    path.write_bytes(flight(400).data)
    whole = read(path, dict.fromkeys(WANTED))
    monkeypatch.setattr(dataflash, "WINDOW_BYTES", 4096)  # decoded and released often
    monkeypatch.setattr(dataflash, "GATHER_RECORDS", 3)
    seen: list[tuple[int, int]] = []
    windows = read(path, dict.fromkeys(WANTED), progress=lambda d, t: seen.append((d, t)))
    size = path.stat().st_size
    assert len(seen) > 10 and seen[-1] == (size, size)
    assert [d for d, _ in seen] == sorted(d for d, _ in seen)
    for name in WANTED:
        for c, v in whole.columns[name].items():
            assert np.array_equal(windows.columns[name][c], v), (name, c)


def _records(log: LogBytes, type_id: int) -> list[int]:
    return [o for o in log.offsets if log.data[o + 2] == type_id]


def test_damage_is_read_past_and_counted(tmp_path: Path) -> None:
    log = flight()
    clean = tmp_path / "clean.BIN"
    clean.write_bytes(log.data)
    truth = read(clean, dict.fromkeys(WANTED)).columns
    data = bytearray(log.data)
    imu = _records(log, T_IMU)
    lost = imu[30]  # its head flipped: the reader resyncs at the next record
    data[lost] ^= 0xFF
    garbage = bytes(range(1, 38))  # no record head in it
    cut_at = imu[50]
    data[cut_at:cut_at] = garbage  # inserted before IMU record 50
    whole_len = len(data)
    data = data[: whole_len - 20]  # the last record cut short
    path = tmp_path / "damaged.BIN"
    path.write_bytes(bytes(data))
    got = read(path, dict.fromkeys(WANTED))
    last = log.offsets[-1]
    assert got.damage.skipped_bytes == (imu[31] - imu[30]) + len(garbage)
    assert got.damage.skipped_runs == 2
    assert got.damage.truncated_bytes == len(log.data) - last - 20
    kept = [i for i in range(80) if i != 30]
    assert np.array_equal(got.columns["IMU"]["TimeUS"], truth["IMU"]["TimeUS"][kept])
    assert np.array_equal(got.columns["IMU"]["AccZ"], truth["IMU"]["AccZ"][kept])
    assert log.data[last + 2] == T_SCL  # the cut one: every other SCL is there
    assert np.array_equal(got.columns["SCL"]["Q"], truth["SCL"]["Q"][:-1])
    assert np.array_equal(got.columns["ALL"]["d"], truth["ALL"]["d"])
    assert np.array_equal(got.columns["XKF1"]["Roll"], truth["XKF1"]["Roll"])
    text = got.damage.describe()
    assert f"skipped {got.damage.skipped_bytes} bytes that are no record (2 places)" in text
    assert f"cut short after {got.damage.truncated_bytes} bytes" in text


def test_a_damaged_log_imports_with_one_warning(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    log = flight()
    data = bytearray(log.data)
    xkf1 = _records(log, T_XKF1)
    data[xkf1[10]] = 0  # core 1 of the 4th EKF step: core 0's states are all there
    src = tmp_path / "d.BIN"
    src.write_bytes(bytes(data))
    out = tmp_path / "d.mcap"
    assert main(["import", "--bin", str(src), "-o", str(out)]) == 0
    stdout, err = capfd.readouterr()
    assert "uav/state 38" in stdout
    warnings = [line for line in err.splitlines() if "warning" in line]
    assert warnings == [
        f"liveris import: warning: {src}: read past damage: skipped "
        f"{xkf1[11] - xkf1[10]} bytes that are no record (one place)"
    ]
    assert [line.split(" [")[0] for line in err.splitlines() if "warning" not in line] == [
        "read d.BIN",
        "write d.mcap",
    ]  # the bars' final lines, not a terminal here


def test_states_from_the_core_0_lane_and_imu_0(tmp_path: Path) -> None:
    path = tmp_path / "flight.BIN"
    path.write_bytes(flight().data)
    states, damage, *_ = read_bin_log(path)
    assert not damage and len(states) == 38
    for k, s in zip(range(2, 40), states, strict=True):
        t_us = 1_000_000 + 10_000 * k
        assert s.t_rx_ns == s.t_sample_ns == s.t_fc_attitude_ns == (t_us + 2000) * 1000
        assert s.t_fc_imu_ns == t_us * 1000  # IMU 0 at t_us, not IMU 1 at t_us + 1
        assert s.position_ned_m == (0.9375 + k, -5.75, 1.25 - 0.03125 * k)
        assert s.velocity_ned_m_s == (0.25 * k, -0.5, 0.0)
        yaw = math.radians((33709 + 1000 * k) % 36000 / 100)
        assert s.attitude_ned_rad == pytest.approx(
            (
                math.radians((-718 + 3 * k) / 100),
                math.radians(2.58),
                math.atan2(math.sin(yaw), math.cos(yaw)),
            ),
            abs=1e-12,
        )
        assert -math.pi < s.attitude_ned_rad[2] <= math.pi
        assert s.accel_body_m_s2 == pytest.approx((0.1, 0.0, -9.81 + 0.001 * k))
        assert s.gyro_body_rad_s == pytest.approx((0.01 * k, -0.02, 0.0))


def test_ekf2_when_there_is_no_xkf1(tmp_path: Path) -> None:
    log = LogBytes()
    log.fmt(T_IMU, "IMU", *IMU)
    log.fmt(T_NKF1, "NKF1", *NKF1)
    log.rec(T_IMU, 1000, 0, 0.0, 0.0, 0.0, 0.0, 0.0, -9.8, 0, 0, 25.0, 1, 1, 400, 1000)
    log.rec(T_NKF1, 1500, 100, 0, 18000, 1.0, 2.0, 3.0, 0.0, 4.0, 5.0, 6.0, 0, 0, 0, 0)
    path = tmp_path / "ekf2.BIN"
    path.write_bytes(log.data)
    (s,) = read_bin(path)
    assert s.position_ned_m == (4.0, 5.0, 6.0) and s.t_fc_imu_ns == 1_000_000
    assert s.attitude_ned_rad == pytest.approx((math.radians(1.0), 0.0, math.pi))


def test_hostile_fmt_records(tmp_path: Path) -> None:
    log = LogBytes()
    log.fmt(T_IMU, "IMU", *IMU)
    log.fmt(77, "ZERO", "", "", length=0)  # would never move on
    log.fmt(78, "SHRT", "Q", "TimeUS", length=3)  # no room for its field
    log.fmt(T_IMU, "IMU", "Q", "TimeUS", length=0)  # a redefinition that defines nothing
    log.fmt(T_XKF1, "XKF1", "QBc", "TimeUS,C,Roll")
    imu = (0.0, 0.0, 0.0, 0.0, 0.0, -9.8, 0, 0, 25.0, 1, 1, 400, 1000)
    log.rec(T_IMU, 1000, 0, *imu)
    log.rec(T_XKF1, 1100, 0, 150)
    log.raw(b"\xa3\x95\x4d" + bytes(8))  # a record of type 77 as if it had 8 bytes
    log.raw(b"\xa3\x95\x4e" + bytes(8))
    log.fmt(T_XKF1, "XKF1", "QcB", "TimeUS,Roll,C")  # the type redefined: a new layout
    log.rec(T_XKF1, 1200, -250, 0)
    log.rec(T_IMU, 1300, 0, *imu)
    path = tmp_path / "hostile.BIN"
    path.write_bytes(log.data)
    got = read(path, {"XKF1": None, "IMU": ("TimeUS",), "ZERO": None, "SHRT": None})
    assert got.columns["XKF1"]["TimeUS"].tolist() == [1100, 1200]
    assert got.columns["XKF1"]["Roll"].tolist() == [1.5, -2.5]
    assert got.columns["IMU"]["TimeUS"].tolist() == [1000, 1300]
    assert "ZERO" not in got.columns and "SHRT" not in got.columns
    assert got.damage.skipped_bytes == 2 * 11 and got.damage.skipped_runs == 1
    assert got.damage.bad_formats == 3
    assert got.damage.bad_format_reasons == (
        "ZERO: format '' is 3 bytes, its length says 0",
        "SHRT: format 'Q' is 11 bytes, its length says 3",
        "IMU: format 'Q' is 11 bytes, its length says 0",
    )
    with pytest.raises(SourceFormatError, match=r"hostile\.BIN: XKF1 records without a column PN"):
        read_bin(path)


def test_a_log_without_formats_has_nothing_to_read_by(tmp_path: Path) -> None:
    path = tmp_path / "nofmt.BIN"
    path.write_bytes(b"\xa3\x95\xc8" + bytes(40) + b"\xa3\x95\xc8" + bytes(40))
    got = read(path, dict.fromkeys(WANTED))
    assert got.columns == {} and got.records == 0
    assert got.damage.skipped_bytes == path.stat().st_size
    with pytest.raises(SourceFormatError, match=r"nofmt\.BIN: no XKF1 or NKF1 records$"):
        read_bin(path)


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        (b"", "not a DataFlash log (no record header at its start)"),
        (b"\xa3", "not a DataFlash log (no record header at its start)"),
        (b"t_s,x_m\n0,1\n", "not a DataFlash log (no record header at its start)"),
        (b"\xa3\x95", "no XKF1 or NKF1 records"),
    ],
)
def test_not_a_log_is_one_line_and_exit_2(
    tmp_path: Path, capfd: pytest.CaptureFixture[str], content: bytes, needle: str
) -> None:
    src = tmp_path / "x.BIN"
    src.write_bytes(content)
    assert main(["import", "--bin", str(src), "-o", str(tmp_path / "o.mcap")]) == 2
    out, err = capfd.readouterr()
    assert not out and err.strip().splitlines() == [f"liveris import: error: {src}: {needle}"]
    assert not (tmp_path / "o.mcap").exists()
    if content[:2] != b"\xa3\x95":
        with pytest.raises(DataFlashError):
            read(src, {})


def test_a_record_with_damaged_values_is_left_out_and_counted(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A record that frames but holds a NaN, a time past what ns hold or a time a
    bit-flip threw far from its neighbours' (pymavlink returns all three) is left out
    and counted: the other records are read, the import warns once and succeeds."""
    log = flight(6)
    clean = tmp_path / "clean.BIN"
    clean.write_bytes(log.data)
    n = len(read_bin(clean))
    xkf1 = _records(log, T_XKF1)
    pn = 3 + 8 + 1 + 2 + 2 + 2 + 4 * 4  # TimeUS C Roll Pitch Yaw VN VE VD dPD, then PN
    cases = [
        (xkf1[3] + pn, np.float32("nan").tobytes(), "with values out of range"),  # core 0
        (xkf1[0] + 3, (2**63).to_bytes(8, "little"), "with a time far from their neighbours'"),
        (xkf1[3] + 3, (10**12).to_bytes(8, "little"), "with a time far from their neighbours'"),
    ]
    for k, (at, value, why) in enumerate(cases):
        data = bytearray(log.data)
        data[at : at + len(value)] = value
        path = tmp_path / f"bad{k}.BIN"
        path.write_bytes(bytes(data))
        read = read_bin_log(path)
        assert read.left_out == {f"XKF1 records {why}": 1}
        assert len(read.states) == n - 1
        times = read.states.t_ref_ns
        assert (np.diff(times) > 0).all()  # what is left is in order, the spike gone
        out = tmp_path / f"bad{k}.mcap"
        assert main(["import", "--bin", str(path), "-o", str(out)]) == 0
        err = capsys.readouterr().err.strip().splitlines()
        warnings = [line for line in err if line.startswith("liveris import: warning")]
        assert len(warnings) == 1 and f"left out 1 XKF1 records {why}" in warnings[0]


def _ekf_log(fmt: str, pn: object = 3.0, time_us: object = None, core: object = 0) -> LogBytes:
    """Three XKF1 records (and IMU) under an XKF1 definition of format ``fmt``."""
    log = LogBytes()
    log.fmt(T_IMU, "IMU", *IMU)
    log.fmt(T_XKF1, "XKF1", fmt, XKF1[1])
    for k in range(3):
        t_us = 1000 * (k + 1)
        log.rec(T_IMU, t_us, 0, 0.0, 0.0, 0.0, 0.0, 0.0, -9.8, 0, 0, 25.0, 1, 1, 400, 1000)
        t = t_us + 500 if time_us is None else time_us
        log.rec(T_XKF1, t, core, 0, 0, 0, 0.0, 0.0, 0.0, 0.0, pn, 2.0, 3.0, 0, 0, 0, 0)
    return log


def _declared(char: str, at: int) -> str:
    return XKF1[0][:at] + char + XKF1[0][at + 1 :]


@pytest.mark.parametrize(
    ("log", "needle"),
    [
        (
            _ekf_log(_declared("a", 0), time_us=[7] * 32),
            "column TimeUS is declared 'a' (an array), an integer expected",
        ),
        (
            _ekf_log(_declared("a", 1), core=[0] * 32),
            "column C is declared 'a' (an array), an integer expected",
        ),
        (
            _ekf_log(_declared("Z", 9), pn=b"hello"),
            "column PN is declared 'Z' (text), a number expected",
        ),
        # numpy would read the text "1.5" as the number 1.5 without a word
        (_ekf_log(_declared("Z", 9), pn=b"1.5"), "column PN is declared 'Z' (text)"),
        (
            _ekf_log(_declared("f", 0), time_us=1500.0),
            "column TimeUS is declared 'f' (a scaled or floating-point number), an integer",
        ),
    ],
)
def test_a_wanted_column_of_the_wrong_kind_is_one_line_and_exit_2(
    tmp_path: Path, capfd: pytest.CaptureFixture[str], log: LogBytes, needle: str
) -> None:
    src = tmp_path / "kind.BIN"
    src.write_bytes(log.data)
    assert main(["import", "--bin", str(src), "-o", str(tmp_path / "o.mcap")]) == 2
    out, err = capfd.readouterr()
    (line,) = err.strip().splitlines()
    assert not out and line.startswith(
        f"liveris import: error: {src}: no XKF1 or NKF1 records with a usable layout (XKF1: "
    )
    assert needle in line
    assert not (tmp_path / "o.mcap").exists()


def test_a_second_definition_of_another_kind_is_left_out_with_a_warning(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    """Two type ids both named XKF1, PN a float in one and an array in the other: the
    second's records are walked over and left out, the first's imported."""
    log = _ekf_log(XKF1[0])
    log.fmt(210, "XKF1", _declared("a", 9), XKF1[1])
    log.rec(210, 9000, 0, 0, 0, 0, 0.0, 0.0, 0.0, 0.0, [5] * 32, 2.0, 3.0, 0, 0, 0, 0)
    src = tmp_path / "two.BIN"
    src.write_bytes(log.data)
    read = read_bin_log(src)
    assert [s.position_ned_m for s in read.states] == [(3.0, 2.0, 3.0)] * 3
    assert read.damage.bad_format_reasons == (
        "XKF1: column PN is declared 'a' (an array), a number expected",
    )
    assert read.damage.skipped_bytes == 0  # its record framed, not taken for damage
    assert main(["import", "--bin", str(src), "-o", str(tmp_path / "o.mcap")]) == 0
    warnings = [ln for ln in capfd.readouterr().err.splitlines() if "warning" in ln]
    assert len(warnings) == 1 and "column PN is declared 'a'" in warnings[0]


def _alternating_imu(n: int, layouts: int = 2) -> tuple[LogBytes, list[tuple[float, float]]]:
    """n IMU records, each after an FMT that redefines IMU: ``layouts`` layouts in turn,
    layout k with GyrX and GyrY in their places for even k, swapped for odd k, and its
    last column named AHz<k>. Returns the (GyrX, GyrY) written."""
    cols = IMU[1].split(",")
    log, written = LogBytes(), []
    for i in range(n):
        k = i % layouts
        gyro = ["GyrX", "GyrY"] if k % 2 == 0 else ["GyrY", "GyrX"]
        order = [*cols[:2], *gyro, *cols[4:-1], f"AHz{k}"]
        log.fmt(T_IMU, "IMU", IMU[0], ",".join(order))
        values = {"GyrX": 0.25 * i, "GyrY": -0.5 * i}
        rest = (1.0, 0.0, 0.0, -9.75, 0, 0, 25.0, 1, 1, 400, 1000)
        log.rec(T_IMU, 1000 + 10 * i, 0, values[gyro[0]], values[gyro[1]], *rest)
        written.append((values["GyrX"], values["GyrY"]))
    return log, written


def test_a_layout_put_back_before_every_record_costs_no_memory_per_record(tmp_path: Path) -> None:
    """Two layouts of IMU in turn, an FMT before each record: each redefinition made a
    chunk of its own (a 50 MB log took 65 s and 1.8 GB; a normal one 12 s and 0.2 GB).
    Records of a layout now gather whatever comes between them, each read by its own."""
    import tracemalloc

    n = 20_000
    log, written = _alternating_imu(n)
    path = tmp_path / "redef.BIN"
    path.write_bytes(log.data)
    tracemalloc.start()
    try:
        got = read(path, {"IMU": ("TimeUS", "GyrX", "GyrY")})
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    imu = got.columns["IMU"]
    assert imu["TimeUS"].tolist() == [1000 + 10 * i for i in range(n)]
    assert list(zip(imu["GyrX"].tolist(), imu["GyrY"].tolist(), strict=True)) == written
    # What is read: 3 columns of n values (8 + 4 + 4 bytes) and their offsets (8), and a
    # gather of one layout's records (n / 2 of 54 bytes, and their index of 8 bytes a
    # byte): 5.4 MB. Per-record chunks took some 1.5 kB each, 30 MB.
    gather = 9 * 54 * n // 2
    assert peak < 24 * n + gather + 2**20, f"{peak / 2**20:.1f} MiB"


def test_a_name_past_its_layouts_reads_the_first_ones_and_says_so(tmp_path: Path) -> None:
    log, written = _alternating_imu(40, layouts=dataflash.MAX_LAYOUTS_PER_NAME + 4)
    path = tmp_path / "many.BIN"
    path.write_bytes(log.data)
    got = read(path, {"IMU": ("GyrX", "GyrY")})
    first = [i for i in range(40) if i % (dataflash.MAX_LAYOUTS_PER_NAME + 4) < 16]
    imu = got.columns["IMU"]
    pairs = list(zip(imu["GyrX"].tolist(), imu["GyrY"].tolist(), strict=True))
    assert pairs == [written[i] for i in first]
    assert got.damage.bad_formats == 8  # 4 layouts too many, each defined twice
    assert got.damage.bad_format_reasons[0] == "IMU: more than 16 layouts, this one not read"


def test_times_of_two_integer_kinds_are_joined_as_integers(tmp_path: Path) -> None:
    """TimeUS as Q in one definition of IMU and q in another: numpy joined them as floats,
    and the import said "IMU records without an integer TimeUS"."""
    log = _ekf_log(XKF1[0])
    log.fmt(211, "IMU", "q" + IMU[0][1:], IMU[1])
    log.rec(211, 3600, 0, 0.0, 0.0, 0.0, 0.0, 0.0, -9.8, 0, 0, 25.0, 1, 1, 400, 1000)
    path = tmp_path / "qq.BIN"
    path.write_bytes(log.data)
    got = read(path, {"IMU": ("TimeUS",)})
    assert got.columns["IMU"]["TimeUS"].dtype == np.int64
    assert got.columns["IMU"]["TimeUS"].tolist() == [1000, 2000, 3000, 3600]
    assert len(read_bin_log(path).states) == 3
