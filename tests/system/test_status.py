"""The operator's commands as they are run, in processes: ``liveris status`` over
services that are peers (complete, every time), its exit codes and ``--watch``, a
pipe closed early, ``liveris echo`` and ``liveris hz``."""

from __future__ import annotations

import json
import os
import pty
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from liveris.apps.bus_tools import status_table
from liveris.apps.cli import main
from liveris.kernel.options import BusOptions
from liveris.kernel.procs import PeerRig, ProcessGroup, open_session
from liveris.lab.fakes.ris_board import FakeRisBoard
from schemas import UavState
from tests.support import ROOT, free_port, until

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="ptys")

LIVERIS = [sys.executable, "-P", "-m", "liveris"]
SERVICES = {"predictor", "optimizer", "recorder", "ris-driver"}
RUNS = 20


@dataclass
class Rig:
    """Services as peer processes; ``flags`` are how a command joins them."""

    flags: list[str]
    options: BusOptions
    namespace: str


def state(seq: int) -> UavState:
    return UavState(
        seq=seq,
        t_rx_ns=time.time_ns(),
        position_ned_m=(1.0, 2.0, -3.0),
        velocity_ned_m_s=(0.1, 0.0, 0.0),
        attitude_ned_rad=(0.01, 0.02, 0.03),
        accel_body_m_s2=(0.0, 0.0, -9.81),
        gyro_body_rad_s=(0.0, 0.0, 0.0),
    )


@pytest.fixture(scope="module", params=["router", "multicast"])
def rig(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    """router: the services are peers that meet at a router, as in deployment;
    multicast: no router, every process a peer in the default mode (scouting). One rig
    of each for the module: its tests only ask it."""
    tmp_path = tmp_path_factory.mktemp(f"rig-{request.param}")
    rig = PeerRig.make(request.param, f"st{uuid.uuid4().hex[:8]}")
    flags, options = list(rig.flags), rig.bus
    with FakeRisBoard() as board, ProcessGroup(tmp_path / "logs") as group:
        if rig.router is not None:
            group.start("router", "router", "--listen", rig.router, "--no-multicast-scouting")
        common = ["--mode", "peer", *flags]
        group.start("recorder", "recorder", "--out", str(tmp_path / "f.mcap"), *common)
        group.start("ris-driver", "ris-driver", "--device", board.device, *common)
        group.start("optimizer", "optimizer", *common)
        group.start("predictor", "predictor", *common)
        with zenoh.open(options.zenoh_config()) as session:
            why = group.wait_up(session, options, sorted(SERVICES))
        assert why is None, why
        yield Rig(["--mode", "peer", *flags], options, options.namespace)
        assert not group.dead(), group.log_tails(10)


def status(*args: str, timeout_s: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*LIVERIS, "status", *args], capture_output=True, text=True, timeout=timeout_s, cwd=ROOT
    )


def status_here(capfd: pytest.CaptureFixture[str], *args: str) -> subprocess.CompletedProcess[str]:
    """``liveris status`` in this process (``main``), as ``status`` gives it."""
    capfd.readouterr()
    code = main(["status", *args])
    out, err = capfd.readouterr()
    return subprocess.CompletedProcess(["status", *args], code, out, err)


def test_status_of_peers_is_complete_every_time(
    rig: Rig, capfd: pytest.CaptureFixture[str]
) -> None:
    """It listed a random subset: asked at once, a new peer session reached only the
    peers it had linked to by then. Here with a flight's load on the bus."""
    stop = threading.Event()

    def fly() -> None:  # states into the predictor, 100 Hz, from a session of its own
        with zenoh.open(rig.options.zenoh_config()) as session:
            pub = session.declare_publisher(rig.options.key("uav/state"))
            seq = 0
            while not stop.wait(0.01):
                pub.put(state(seq).encode())
                seq += 1

    flight = threading.Thread(target=fly)
    flight.start()
    try:
        for run in range(RUNS):
            # The first as a user runs it; the rest in this process, each a new session
            # that must link to every peer before it asks, as a new process's does.
            r = (
                status(*rig.flags, "--json")
                if run == 0
                else status_here(capfd, *rig.flags, "--json")
            )
            assert r.returncode == 0, (run, r.stdout, r.stderr)
            out = json.loads(r.stdout)
            alive = {a.rsplit("/", 1)[-1] for a in out["alive"]}
            assert alive == SERVICES, (run, alive)
            assert {s["service"] for s in out["status"]} == SERVICES, (run, out["status"])
            assert out["missing"] == []
    finally:
        stop.set()
        flight.join()


def test_status_shows_what_an_operator_needs_per_service(rig: Rig) -> None:
    r = status(*rig.flags, "--json", "--expect", ",".join(sorted(SERVICES)))
    assert r.returncode == 0, r.stderr
    by_name = {s["service"]: s for s in json.loads(r.stdout)["status"]}
    for st in by_name.values():
        for field in ("rate_in_hz", "rate_out_hz", "last_in_age_s", "last_out_age_s"):
            assert field in st, (st["service"], field)
    driver = by_name["ris-driver"]
    # No configs come: the driver has put its fallback on the board, and timed it.
    assert driver["fallback_active"] is True and driver["acked"] >= 1
    assert driver["board_rtt_last_ms"] > 0

    r = status(*rig.flags, "--expect", ",".join(sorted(SERVICES)))
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0] == "alive: " + ", ".join(sorted(SERVICES))
    header = lines[1].split()
    assert header[:5] == ["service", "in_hz", "out_hz", "last_in", "last_out"]
    assert {"dropped", "lost", "malformed"} <= set(header)
    rows = {ln.split()[0]: ln for ln in lines[2:] if not ln.startswith(" ")}
    assert set(rows) == SERVICES
    assert "board rtt" in rows["ris-driver"] and "fallback ON" in rows["ris-driver"]


def test_status_exits_1_naming_what_is_missing(rig: Rig, capfd: pytest.CaptureFixture[str]) -> None:
    r = status(*rig.flags, "--expect", "predictor,mav-ingest", "--timeout", "1")
    assert r.returncode == 1, (r.stdout, r.stderr)
    assert r.stderr.strip().splitlines() == ["liveris status: error: missing: mav-ingest"]
    assert "mav-ingest       MISSING" in r.stdout
    # The same one line from the profiles, here in this process (each waits out the
    # default --timeout for what is missing).
    compose = ("-f", str(ROOT / "compose.yaml"))
    # the compose file's pi profile: the four services of the drone, two of them absent
    r = status_here(capfd, *rig.flags, "--expect-profile", "pi", *compose)
    assert r.returncode == 1
    assert r.stderr.strip() == "liveris status: error: missing: mav-ingest"
    # ground: the recorder (up) and the view (not; the router is no liveris service)
    r = status_here(capfd, *rig.flags, "--expect-profile", "ground", *compose)
    assert r.returncode == 1
    assert r.stderr.strip() == "liveris status: error: missing: view"
    r = status_here(capfd, *rig.flags, "--expect-profile", "recorder", *compose)
    assert r.returncode == 0, r.stderr


def test_status_with_nothing_alive_exits_1() -> None:
    ns = f"none{uuid.uuid4().hex[:6]}"
    r = status("--namespace", ns, "--no-multicast-scouting", "--timeout", "0.5")
    assert r.returncode == 1
    assert r.stdout.splitlines()[0] == "alive: none"
    assert r.stderr.strip() == "liveris status: error: no service is alive"


def _stop_with_ctrl_c(proc: subprocess.Popen[bytes]) -> int:
    proc.send_signal(signal.SIGINT)
    return proc.wait(timeout=20)


def test_watch_prints_successive_tables_into_a_pipe_and_ctrl_c_exits_0(rig: Rig) -> None:
    proc = subprocess.Popen(
        [*LIVERIS, "status", *rig.flags, "--watch", "--interval", "0.2"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        assert proc.stdout is not None
        tables = 0
        deadline = time.monotonic() + 30
        while tables < 3 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            assert b"\x1b" not in line  # no escape codes in a file or a pipe
            tables += line.startswith(b"alive: ")
        assert tables == 3
    finally:
        code = _stop_with_ctrl_c(proc)
    assert code == 0, proc.stderr.read() if proc.stderr else ""


def test_watch_refreshes_in_place_on_a_terminal(rig: Rig) -> None:
    leader, follower = pty.openpty()
    proc = subprocess.Popen(
        [*LIVERIS, "status", *rig.flags, "--watch", "--interval", "0.2"],
        stdout=follower,
        stderr=subprocess.PIPE,
    )
    os.close(follower)
    seen = b""
    try:
        deadline = time.monotonic() + 30
        while seen.count(b"\x1b[H\x1b[2J") < 3 and time.monotonic() < deadline:
            if select.select([leader], [], [], 1.0)[0]:
                seen += os.read(leader, 65536)
        assert seen.count(b"\x1b[H\x1b[2J") >= 3, seen[-500:]
        assert b"predictor" in seen
    finally:
        code = _stop_with_ctrl_c(proc)
        os.close(leader)
    assert code == 0


@pytest.mark.parametrize("watch", [[], ["--watch", "--interval", "0.1"]])
def test_a_reader_that_goes_away_is_no_error(rig: Rig, watch: list[str]) -> None:
    """`liveris status | head -1` raised BrokenPipeError."""
    proc = subprocess.Popen(
        [*LIVERIS, "status", *rig.flags, *watch], stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    head = subprocess.run(["head", "-1"], stdin=proc.stdout, capture_output=True, timeout=60)
    assert proc.stdout is not None
    proc.stdout.close()  # head's end is the only reader left, and it has gone
    code = proc.wait(timeout=30)
    err = proc.stderr.read().decode() if proc.stderr else ""
    assert head.stdout.startswith(b"alive: ")
    assert "Error" not in err and "Traceback" not in err, err
    assert code in (0, 141), (code, err)  # 141: 128 + SIGPIPE, as a shell reports it
    if watch:
        assert code == 141  # a watch writes on, and learns of it


# --- echo and hz ----------------------------------------------------------------------
@pytest.fixture
def router(tmp_path: Path) -> Iterator[tuple[list[str], BusOptions]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    ns = f"eh{uuid.uuid4().hex[:8]}"
    with ProcessGroup(tmp_path / "logs") as group:
        group.start("router", "router", "--listen", endpoint, "--no-multicast-scouting")
        flags = ["--connect", endpoint, "--namespace", ns]
        options = BusOptions(connect=(endpoint,), mode="client", namespace=ns)
        open_session(options).close()  # the router listens: a command may connect
        yield flags, options


def _matched(pub: zenoh.Publisher, proc: subprocess.Popen[str]) -> None:
    """The command's subscriber has reached the publisher (or the command died)."""
    assert until(lambda: pub.matching_status.matching or proc.poll() is not None, 30)
    assert proc.poll() is None, proc.communicate()


def test_echo_prints_each_sample_decoded_and_counts_to_n(
    router: tuple[list[str], BusOptions],
) -> None:
    flags, options = router
    proc = subprocess.Popen(
        [*LIVERIS, "echo", "uav/state", *flags, "--count", "3", "--timeout", "30"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    other = BusOptions(connect=options.connect, mode="client", namespace="another-rig")
    with open_session(options) as session, open_session(other) as elsewhere:
        pub = session.declare_publisher(options.key("uav/state"))
        _matched(pub, proc)
        sent = [state(1), state(2), state(3)]
        elsewhere.put(other.key("uav/state"), state(99).encode())  # not this namespace
        pub.put(b'{"seq": "x"}')  # malformed: said on stderr, not printed, not counted
        for s in sent:
            pub.put(s.encode())
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert [UavState.from_dict(json.loads(line)) for line in out.splitlines()] == sent
    assert err.count("malformed") == 1 and "uav/state" in err


def test_hz_reports_the_rate_of_a_key(router: tuple[list[str], BusOptions]) -> None:
    flags, options = router
    proc = subprocess.Popen(
        [*LIVERIS, "hz", "ris/config", *flags, "--interval", "0.3", "--reports", "5"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    with open_session(options) as session:
        pub = session.declare_publisher(options.key("ris/config"))
        _matched(pub, proc)
        for _ in range(21):  # 21 samples, 20 periods, whatever their timing
            pub.put(b"{}")
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    last = out.splitlines()[-1].split()
    assert last[0] == "ris/config:" and last[1:3] == ["average", "rate"], out
    assert last[-2:] == ["window", "20"], out
    rate_hz, min_s, max_s = float(last[3]), float(last[6]), float(last[9])
    assert 0 <= min_s <= max_s and min_s <= 1 / rate_hz <= max_s, out


# --- hostile and foreign input --------------------------------------------------------
def _reply_with(session: zenoh.Session, options: BusOptions, name: str, payload: bytes) -> list:
    """A node's token and a status queryable under liveris/status/<name> answering
    ``payload``, whatever it is."""
    key = options.key(f"liveris/status/{name}")
    return [
        session.declare_queryable(key, lambda q: q.reply(key, payload)),
        session.liveliness().declare_token(options.key(f"liveris/alive/{name}")),
    ]


def test_status_shows_foreign_replies_escaped_and_skips_those_not_their_own(
    router: tuple[list[str], BusOptions],
) -> None:
    """A driver-like reply with a null median and a string max raised TypeError, a
    deeply nested one RecursionError, escape codes reached the terminal raw, and a
    node answering under its own key as "predictor" took the predictor's row. An
    integer past 64 bits (10**400) passed the judge, and took the table down; one of
    64 bits is a status."""
    flags, options = router
    huge = b'{"service": "huge", "rate_in_hz": 1' + b"0" * 400 + b"}"
    edge = json.dumps({"service": "edge", "dropped": 2**63 - 1, "lost": -(2**63)}).encode()
    driver = {
        "service": "ris-driver",
        "board_rtt_last_ms": 3.0,
        "board_rtt_p50_ms": None,
        "board_rtt_max_ms": "x",
        "fallbacks": [1],
        "dropped": "\x1b[2J",
        "rate_in_hz": True,
        "last_error": "oops\x1b[2J\nris-driver forged row",
    }
    with open_session(options) as session:
        entities = [
            *_reply_with(session, options, "ris-driver", json.dumps(driver).encode()),
            *_reply_with(session, options, "shadow", b'{"service": "predictor"}'),
            *_reply_with(session, options, "deep", b"[" * 100000 + b"]" * 100000),
            *_reply_with(session, options, "huge", huge),
            *_reply_with(session, options, "edge", edge),
        ]
        try:
            table = status(*flags, "--expect", "ris-driver", "--timeout", "1")
            as_json = status(*flags, "--json", "--expect", "ris-driver", "--timeout", "1")
        finally:
            for entity in entities:
                entity.undeclare()
    for r in (table, as_json):
        assert r.returncode == 0, (r.stdout, r.stderr)
        assert "Traceback" not in r.stderr
        assert r.stderr.splitlines() == [
            "liveris status: skipped 3 status replies: liveris/status/deep: not JSON; "
            "liveris/status/huge: an integer past 64 bits; "
            "liveris/status/shadow: not the status of the service it names"
        ], r.stderr
    assert [s["service"] for s in json.loads(as_json.stdout)["status"]] == ["edge", "ris-driver"]
    assert "\x1b" not in table.stdout
    lines = table.stdout.splitlines()
    assert lines[0] == "alive: deep, edge, huge, ris-driver, shadow"
    rows = lines[2:]
    names = ["deep", "edge", "huge", "ris-driver", "last", "shadow"]
    assert [ln.split()[0] for ln in rows] == names, rows
    assert rows[0].split(None, 1)[1] == "alive, no status answer"
    assert rows[1].split()[5:7] == [str(2**63 - 1), str(-(2**63))], rows[1]
    assert rows[2].split(None, 1)[1] == "alive, no status answer"
    # in_hz "-" (true is no rate), the counters "?" (not integers) or 0 (absent)
    cells = rows[3].split()
    assert cells[1:10] == ["-", "-", "-", "-", "?", "0", "0", "0", "0"], cells
    assert "board rtt 3.0 ms (median -, max -), fallback off, fallbacks ?" in rows[3]
    assert rows[4].strip() == "last error: oops\\x1b[2J\\nris-driver forged row"
    assert "predictor" not in table.stdout


def test_the_table_takes_any_json_value_for_any_figure() -> None:
    """10**400 in rate_in_hz, last_in_age_s or board_rtt_last_ms (valid JSON: the judge
    took it) was an OverflowError traceback in the table. Every figure is shown when it
    is a finite number, "-" otherwise; every counter when it is an integer of 64 bits,
    "?" otherwise."""
    figures = ("rate_in_hz", "rate_out_hz", "last_in_age_s", "last_out_age_s")
    rtts = ("board_rtt_last_ms", "board_rtt_p50_ms", "board_rtt_max_ms")
    counters = ("dropped", "lost", "malformed", "refused", "errors", "fallbacks")
    nan, inf = float("nan"), float("inf")
    no_figure = [10**400, -(10**400), nan, inf, -inf, True, "9", [1], {"a": 1}, None]

    def row(value: object) -> str:
        st = {"service": "ris-driver", **dict.fromkeys(figures + rtts + counters, value)}
        lines = status_table(["ris-driver"], {"ris-driver": st})
        assert len(lines) == 3, lines
        return lines[2]

    for value in no_figure:
        line = row(value)
        assert line.split()[1:10] == ["-"] * 4 + ["?"] * 5, (value, line)
        assert line.endswith("board rtt -, fallback off, fallbacks ?"), (value, line)
    # a finite figure of ten digits or more in three: the row keeps its width
    line = row(1e300)
    assert line.split()[1:5] == ["1e+300", "1e+300", "1e+300s", "1e+300s"], line
    assert "board rtt 1e+300 ms (median 1e+300, max 1e+300)" in line, line
    # the largest int64 is a counter; as a figure, 9.223372036854775807e18 s
    line = row(2**63 - 1)
    assert line.split()[1:10] == ["9.22e+18"] * 2 + ["9.22e+18s"] * 2 + [str(2**63 - 1)] * 5
    assert row(2**63).split()[5:10] == ["?"] * 5


def test_two_answers_for_one_service_are_a_conflict_and_fail_its_expectation(
    router: tuple[list[str], BusOptions], capsys: pytest.CaptureFixture[str]
) -> None:
    """Two nodes under one name (a forged ris-driver beside the real one, or alone with
    a dead one's name): the last answer was taken for the service, and `--expect
    ris-driver`, the compose health check, passed. Both are real services' tokens and
    queryables; each answer is shown with its node, and neither is the status."""
    from liveris.apps.cli import main
    from liveris.kernel.service import Service
    from services.ris_driver.core import DriverConfig

    flags, options = router
    one, other = Service("ris-driver", options), Service("ris-driver", options)
    for svc in (one, other):
        svc.show_settings(DriverConfig())  # as the runner does: its host is said
    with one, other, Service("predictor", options):
        zids = sorted(str(s.session.info.zid()) for s in (one, other))
        argv = ["status", *flags, "--timeout", "1"]
        assert main([*argv, "--expect", "ris-driver,predictor"]) == 1
        table, err = capsys.readouterr()
        assert main([*argv, "--json"]) == 0  # not expected: said, and no failure
        as_json, err_json = capsys.readouterr()
    said = err.strip().splitlines()
    assert len(said) == 1 and said[0].startswith(
        "liveris status: error: conflict: ris-driver answered 2 times, by zenoh id "
    ), said
    assert all(z in said[0] for z in zids) and "predictor" not in said[0], said
    assert said[0].count(f", host {socket.gethostname()}") == 2, said
    rows = [ln for ln in table.splitlines()[2:] if ln.startswith("ris-driver")]
    assert [r.split("CONFLICT ")[1][:3] for r in rows] == ["1/2", "2/2"], rows
    assert sorted(z for r in rows for z in zids if z in r) == zids
    doc = json.loads(as_json)
    assert [s["service"] for s in doc["status"]] == ["predictor"]
    assert sorted(a["zid"] for a in doc["conflicts"]["ris-driver"]) == zids
    [line] = err_json.splitlines()
    assert line.startswith("liveris status: conflict: ris-driver answered 2 times, by "), line
    assert all(z in line for z in zids), line


def _strict(text: str) -> object:
    def refuse(constant: str) -> None:
        raise AssertionError(f"not strict JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


def test_echo_goes_on_past_samples_json_cannot_print(
    router: tuple[list[str], BusOptions],
) -> None:
    """On keys without a message type NaN, 1e999 and deep nesting raised ValueError or
    RecursionError: now text is printed as a JSON string, bytes that are no text are one
    line on stderr, and echo goes on."""
    flags, options = router
    proc = subprocess.Popen(
        [*LIVERIS, "echo", "**", *flags, "--count", "5", "--timeout", "20"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deep = "[" * 100000 + "]" * 100000
    with open_session(options) as session:
        # BLOCK: zenoh's default (DROP) shed the 200 kB sample under load, and the ones
        # behind it in the full queue: echo saw 2 of 5 (2 runs in 12 beside busy processes)
        block = zenoh.CongestionControl.BLOCK
        misc = session.declare_publisher(options.key("misc/x"), congestion_control=block)
        mode = session.declare_publisher(options.key("ris/mode"), congestion_control=block)
        _matched(misc, proc)
        _matched(mode, proc)
        misc.put(b"NaN")
        misc.put(b"[1e999]")
        misc.put(deep.encode())
        misc.put(b"\xff\x00\x1b[2J")  # no UTF-8: not printed, not counted
        mode.put(b'{"mode": NaN}')
        misc.put(b'{"a": [1, "\\u001b"]}')
        out, err = proc.communicate(timeout=40)  # past echo's own --timeout: it says
    assert proc.returncode == 0, (err, [line[:80] for line in out.splitlines()])
    assert "Traceback" not in err
    assert [_strict(line) for line in out.splitlines()] == [
        {"key": "misc/x", "message": "NaN"},
        {"key": "misc/x", "message": "[1e999]"},
        {"key": "misc/x", "message": deep},
        {"key": "ris/mode", "message": '{"mode": NaN}'},
        {"key": "misc/x", "message": {"a": [1, "\x1b"]}},
    ]
    assert "\x1b" not in out
    assert err.splitlines() == [
        "liveris echo: misc/x: malformed: neither JSON nor UTF-8 text (6 bytes)"
    ]


def test_echo_with_a_timeout_and_no_count_stops_after_it(
    router: tuple[list[str], BusOptions],
) -> None:
    """It exited 1 with "0 of None samples": a time box alone is no failure."""
    flags, _ = router
    r = subprocess.run(
        [*LIVERIS, "echo", "misc/x", *flags, "--timeout", "0.5"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout == ""
    assert r.stderr.splitlines() == ["liveris echo: 0 samples of misc/x in 0.5 s"]


def test_hz_of_a_silent_key_reports_so_and_stops_after_its_reports(
    router: tuple[list[str], BusOptions],
) -> None:
    """It never exited: a report of no samples did not count."""
    flags, _ = router
    r = subprocess.run(
        [*LIVERIS, "hz", "misc/x", *flags, "--interval", "0.1", "--reports", "2"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == ["misc/x: no samples yet"] * 2


def _maps(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/maps").read_text()
    except OSError:  # gone
        return "gone"


def test_ctrl_c_while_the_parser_is_built_is_no_traceback() -> None:
    """Building the whole parser (liveris --help, a misspelt verb) imports every service
    (a second on a Pi) before the command's guard: a Ctrl-C then was a KeyboardInterrupt
    traceback (liveris status did it too, before a verb's parser was its own alone:
    tests/system/test_layers.py). numpy is first loaded there (the CLI module does not
    import it), so its library in the process's maps says the parser is being built."""
    proc = subprocess.Popen(
        [*LIVERIS, "--help"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        assert until(lambda: "_multiarray_umath" in _maps(proc.pid), 30)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert "Traceback" not in err, err
    assert proc.returncode in (0, 130), (proc.returncode, err)
