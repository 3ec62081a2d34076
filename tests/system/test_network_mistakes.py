"""Every network mistake is one line and exit code 2, its stderr read whole at the file
descriptor. Each of these was a zenoh traceback, a line that named no flag, or a
service that went on retrying what could never work. The tables run in this process
(tests/support/cli.py); one of each kind runs as users run it, the command a process,
and says the same line (test_one_of_each_kind_says_the_same_as_a_process)."""

from __future__ import annotations

import errno
import os
import socket
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from liveris.kernel.options import endpoint_problem
from tests.support import ROOT
from tests.support.cli import liveris_here


def the_one_line(out: subprocess.CompletedProcess[str]) -> str:
    """The single line a command printed on stderr before exiting with code 2."""
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr and ".rs:" not in out.stderr, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    return lines[0]


def in_a_process(*argv: str) -> str:
    out = subprocess.run(
        [sys.executable, "-m", "liveris", *argv],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    return the_one_line(out)


@pytest.fixture
def one_line_exit_2(capfd: pytest.CaptureFixture[str]) -> Callable[..., str]:
    """The single line of ``liveris ARGV``, run in this process."""
    return lambda *argv: the_one_line(liveris_here(capfd, *argv, cwd=ROOT))


@pytest.fixture
def held_port() -> Iterator[tuple[socket.socket, int]]:
    """A loopback port this test holds (bound, not listening): nothing else can take
    it, a listener on it is refused, and a connection to it finds no one."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        yield s, s.getsockname()[1]


@pytest.fixture
def flight(tmp_path: Path) -> Path:
    from tests.support.recordings import tiny_flight

    return tiny_flight(tmp_path / "f.mcap")


# Each service the way compose.yaml starts it, so the bad endpoint is all that is wrong.
SERVICE_ARGV = {
    "mav-ingest": ["mav-ingest", "--device", "udpin:127.0.0.1:14550"],
    "predictor": ["predictor"],
    "optimizer": ["optimizer"],
    "ris-driver": ["ris-driver", "--device", "/dev/null"],
    "recorder": ["recorder", "--out", "OUT"],
    "view": ["view"],
    "replay": ["replay", "FLIGHT"],
}


@pytest.mark.parametrize("service", sorted(SERVICE_ARGV))
def test_an_endpoint_without_its_protocol_is_one_line_in_every_service(
    one_line_exit_2: Callable[..., str], service: str, tmp_path: Path, flight: Path
) -> None:
    argv = [
        {"OUT": str(tmp_path / "x.mcap"), "FLIGHT": str(flight)}.get(a, a)
        for a in SERVICE_ARGV[service]
    ]
    line = one_line_exit_2(*argv, "--connect", "127.0.0.1:7447")
    assert line == (
        f"liveris {service}: error: --connect 127.0.0.1:7447: not a zenoh endpoint "
        "(PROTO/ADDRESS): did you mean tcp/127.0.0.1:7447?"
    )
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["router", "--listen", "0.0.0.0:7447"], "--listen 0.0.0.0:7447: not a zenoh endpoint"),
        (["router", "--listen", "tcp/0.0.0.0:99999"], "--listen tcp/0.0.0.0:99999: the port"),
        (["router", "--connect", "tcp/10.0.0.1:0"], "--connect tcp/10.0.0.1:0: the port must be 1"),
        (["predictor", "--connect", "tpc/127.0.0.1:7447"], "did you mean tcp/127.0.0.1:7447?"),
        (["predictor", "--connect", "tcp://10.0.0.1:7447"], "did you mean tcp/10.0.0.1:7447?"),
        (["predictor", "--connect", "tcp/::1:7447"], "did you mean tcp/[::1]:7447?"),
        (["predictor", "--listen", "serial/dev/ttyUSB0"], "--listen serial/dev/ttyUSB0: this"),
        (["status", "--connect", "127.0.0.1:7447"], "--connect 127.0.0.1:7447: not a zenoh"),
    ],
)
def test_endpoints_zenoh_cannot_use_are_refused_before_opening(
    one_line_exit_2: Callable[..., str], argv: list[str], needle: str
) -> None:
    assert needle in one_line_exit_2(*argv)


def test_an_endpoint_from_the_config_file_names_its_key(
    one_line_exit_2: Callable[..., str], tmp_path: Path
) -> None:
    config = tmp_path / "c.toml"
    config.write_text('[zenoh]\nconnect = ["127.0.0.1:7447"]\n')
    line = one_line_exit_2("predictor", "--config", str(config))
    assert "error: zenoh.connect 127.0.0.1:7447: not a zenoh endpoint" in line


@pytest.mark.parametrize("verb", ["router", "predictor"])
def test_a_port_in_use_is_one_line_naming_listen(
    one_line_exit_2: Callable[..., str], verb: str, held_port: tuple[socket.socket, int]
) -> None:
    held, port = held_port
    held.listen()  # as another router would
    line = one_line_exit_2(verb, "--listen", f"tcp/127.0.0.1:{port}")
    assert line.startswith(
        f"liveris {verb}: error: --listen tcp/127.0.0.1:{port}: cannot listen: address in use"
    ), line


def test_a_router_files_busy_port_names_the_file(
    one_line_exit_2: Callable[..., str], tmp_path: Path, held_port: tuple[socket.socket, int]
) -> None:
    held, port = held_port
    held.listen()
    conf = tmp_path / "router.json5"
    conf.write_text(f'{{ mode: "router", listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }} }}\n')
    line = one_line_exit_2("router", "--zenoh-config", str(conf))
    assert f"--zenoh-config {conf}: listen tcp/127.0.0.1:{port}: cannot listen" in line


def test_replay_with_no_router_is_one_line(
    one_line_exit_2: Callable[..., str], flight: Path, held_port: tuple[socket.socket, int]
) -> None:
    """Exit 2 as for any setting that cannot be carried out as given (the router named
    is not there), not 1, which is for a run that started and could not go on."""
    _, port = held_port
    line = one_line_exit_2("replay", str(flight), "--connect", f"tcp/127.0.0.1:{port}")
    assert line == (
        f"liveris replay: error: --connect tcp/127.0.0.1:{port}: cannot connect: "
        "nothing answers there (is the router running? does it want a password?)"
    )


@pytest.mark.parametrize(
    ("endpoint", "listen", "ok"),
    [
        ("tcp/127.0.0.1:7447", False, True),
        ("tcp/router.local:7447", False, True),
        ("tcp/ris_router:7447", False, True),  # a compose service name
        ("tcp/[::1]:7447", False, True),
        ("tcp/[fe80::1%eth0]:7447", False, True),
        ("udp/127.0.0.1:7447#iface=lo", False, True),
        ("tcp/127.0.0.1:7447?prio=1-7", False, True),
        ("tcp/0.0.0.0:0", True, True),
        ("unixsock-stream//tmp/zenoh.sock", True, True),
        ("tcp/0.0.0.0:0", False, False),  # no port to connect to
        ("tcp/127.0.0.1:65536", True, False),
        ("tcp/127.0.0.1:\u0663", False, False),  # an Arabic-Indic three: int() takes it
        ("tcp/127.0.0.1", False, False),
        ("tcp/[127.0.0.1]:7447", False, False),
        ("tcp/bad host:7447", False, False),
        ("tcp/", False, False),
        ("/127.0.0.1:7447", False, False),
        ("quic/127.0.0.1:7447", False, True),
    ],
)
def test_endpoint_forms(endpoint: str, listen: bool, ok: bool) -> None:
    assert (endpoint_problem(endpoint, listen) is None) == ok, endpoint_problem(endpoint, listen)


@pytest.mark.parametrize(
    ("argv", "line"),
    [
        (
            ["sim-uav", "--udp", "nohost"],
            "liveris sim-uav: error: --udp: expected HOST:PORT with a port 1-65535, got 'nohost'",
        ),
        (
            ["mav-ingest", "--device", "udpin:0.0.0.0:notaport"],
            "liveris mav-ingest: error: --device: udpin:HOST:PORT, expected HOST:PORT with a "
            "port 1-65535, got '0.0.0.0:notaport'",
        ),
        (
            ["mav-ingest", "--device", "0.0.0.0:14550"],
            "liveris mav-ingest: error: --device: not udpin:/udpout:/udp:/udpbcast:/tcp:/tcpin:"
            "HOST:PORT, nor a serial path: '0.0.0.0:14550': did you mean udpin:0.0.0.0:14550?",
        ),
        (
            ["mav-ingest", "--device", "/dev/ttyACM0,fast"],
            "liveris mav-ingest: error: --device: PATH,BAUD with a baud in 1..12000000, got "
            "'/dev/ttyACM0,fast'",
        ),
    ],
)
def test_a_bad_device_address_is_one_line_at_start(
    one_line_exit_2: Callable[..., str], argv: list[str], line: str
) -> None:
    """Each was retried for ever (pymavlink's int() of the port, at every reopen) or
    said "not enough values to unpack"."""
    assert one_line_exit_2(*argv, "--no-multicast-scouting") == line


def test_a_udpin_host_that_does_not_resolve_is_one_line(
    one_line_exit_2: Callable[..., str],
) -> None:
    line = one_line_exit_2("mav-ingest", "--device", "udpin:nohost.invalid:14550")
    assert line.startswith("liveris mav-ingest: error: --device udpin:nohost.invalid:14550: ")


@pytest.mark.parametrize(
    ("argv", "prefix"),
    [
        (["mav-ingest", "--device", "udpout:nohost.invalid:14550"], "--device udpout:"),
        (["mav-ingest", "--device", "udp:nohost.invalid:14550"], "--device udp:"),
        (["mav-ingest", "--device", "tcp:nohost.invalid:5760"], "--device tcp:"),
        (["sim-uav", "--udp", "nohost.invalid:14550"], "--udp "),
        (["sim-uav", "--tcp", "nohost.invalid:5760"], "--tcp "),
    ],
)
def test_a_host_that_does_not_resolve_is_one_line(
    one_line_exit_2: Callable[..., str], argv: list[str], prefix: str
) -> None:
    """Each ran with no error, its every send failing in silence, as --out refuses."""
    line = one_line_exit_2(*argv)
    assert line.startswith(f"liveris {argv[0]}: error: {prefix}"), line
    assert "nohost.invalid" in line


@pytest.mark.parametrize(
    "argv",
    [
        ["mav-ingest", "--device", "udpin:192.0.2.1:14550"],
        ["mav-ingest", "--device", "tcpin:192.0.2.1:5760"],
        ["sim-uav", "--tcp", "192.0.2.1:5760"],
    ],
)
def test_a_listening_address_not_of_this_machine_is_one_line(
    one_line_exit_2: Callable[..., str], argv: list[str]
) -> None:
    """192.0.2.1 (TEST-NET-1) is no interface's: the bind can never work (EADDRNOTAVAIL),
    so it is said at start, not retried forever."""
    line = one_line_exit_2(*argv)
    assert line.startswith(f"liveris {argv[0]}: error: {argv[1]} {argv[2]}: "), line
    assert line.endswith(os.strerror(errno.EADDRNOTAVAIL)), line


def test_a_refused_password_is_not_said_to_be_a_missing_router() -> None:
    """zenoh says "Unable to connect" of both (checked against a router with a
    dictionary): with credentials, the line says it may be either."""
    from liveris.kernel.options import BusOptions

    bus = BusOptions(connect=("tcp/10.0.0.1:7447",), mode="client", user="recorder", password="x")
    text = "Unable to connect to any of [Single(tcp/10.0.0.1:7447)]!"
    assert bus.open_failure(text) == (
        "--connect tcp/10.0.0.1:7447: cannot connect: no router answers there, or it "
        "refused the password of 'recorder'"
    )


def test_a_view_that_cannot_serve_names_the_flag(
    one_line_exit_2: Callable[..., str], held_port: tuple[socket.socket, int]
) -> None:
    _, port = held_port
    bus = ["--namespace", "nowhere", "--no-multicast-scouting"]
    line = one_line_exit_2("view", "--port", str(port), *bus)
    assert line.startswith(f"liveris view: error: --port {port}: cannot serve Foxglove on ")
    assert line.endswith(": address in use (another router or service on that port?)")
    line = one_line_exit_2("view", "--host", "nohost.invalid", *bus)
    assert line == (
        "liveris view: error: --host nohost.invalid: cannot serve Foxglove on "
        "nohost.invalid:8765: no such host"
    )


@pytest.mark.parametrize(
    "argv",
    [
        ["predictor", "--connect", "127.0.0.1:7447"],  # an endpoint, before opening
        ["router", "--listen", "tcp/0.0.0.0:99999"],  # the router's own
        ["mav-ingest", "--device", "0.0.0.0:14550"],  # a device address
        ["mav-ingest", "--device", "tcp:nohost.invalid:5760"],  # a host that is not there
        ["sim-uav", "--tcp", "192.0.2.1:5760"],  # an address not of this machine
        ["view", "--host", "nohost.invalid", "--namespace", "nowhere", "--no-multicast-scouting"],
    ],
    ids=["endpoint", "router", "device", "host", "address", "view"],
)
def test_one_of_each_kind_says_the_same_as_a_process(
    one_line_exit_2: Callable[..., str], argv: list[str]
) -> None:
    """The promise is about processes: what a shell sees on stderr, whatever the
    interpreter and zenoh print on their way out."""
    assert in_a_process(*argv) == one_line_exit_2(*argv)


def test_a_port_in_use_is_one_line_in_a_process(held_port: tuple[socket.socket, int]) -> None:
    """A session that opened its listener's socket and failed: nothing zenoh's threads
    print on the way out reaches stderr."""
    held, port = held_port
    held.listen()
    line = in_a_process("predictor", "--listen", f"tcp/127.0.0.1:{port}")
    assert line.startswith(
        f"liveris predictor: error: --listen tcp/127.0.0.1:{port}: cannot listen"
    )
