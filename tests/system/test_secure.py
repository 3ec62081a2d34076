"""The secure rig as users run it: a ``liveris router`` with the template's
authentication and access control (deploy/zenoh/router-secure.json5), and the real
services as processes, each with its own credentials, from a fake flight controller to
a fake RIS board. Also: what an unsecured peer exposes, and what the logs may show."""

from __future__ import annotations

import json
import os
import secrets
import socket
import subprocess
import sys
import uuid
from contextlib import ExitStack
from pathlib import Path

import pytest
import zenoh

from liveris.apps.cli import build_parser, main
from liveris.kernel.config import load_toml
from liveris.kernel.mcap_io import read_recording
from liveris.kernel.options import BusOptions, bus_options
from liveris.kernel.procs import ProcessGroup, open_session
from liveris.kernel.service import Service, status_replies
from liveris.lab.fakes.flight_controller import FakeFlightController
from liveris.lab.fakes.ris_board import FakeRisBoard
from schemas import RisApplied, keys
from tests.support import ROOT, free_port, until
from tests.support.recordings import config

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="ptys, /proc")
SERVICES = ("recorder", "ris-driver", "optimizer", "predictor", "mav-ingest")
# guest: valid credentials, but no subject in the access control: denied everything
USERS = (*SERVICES, "operator", "guest")


class Rig:
    """Credentials, the router's configuration and the services' shared config file."""

    def __init__(self, tmp_path: Path) -> None:
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.namespace = f"rig{uuid.uuid4().hex[:6]}"
        self.passwords = {u: secrets.token_hex(8) for u in (*USERS, "router")}
        secrets_dir = tmp_path / "secrets"
        secrets_dir.mkdir()
        for user, password in self.passwords.items():
            (secrets_dir / f"{user}.password").write_text(password + "\n")
        creds = tmp_path / "credentials.txt"
        creds.write_text("".join(f"{u}:{self.passwords[u]}\n" for u in USERS))
        conf = json.loads((ROOT / "deploy" / "zenoh" / "router-secure.json5").read_text())
        conf["listen"]["endpoints"] = [self.endpoint]
        conf["scouting"]["multicast"]["enabled"] = False
        conf["transport"]["auth"]["usrpwd"]["password"] = self.passwords["router"]
        conf["transport"]["auth"]["usrpwd"]["dictionary_file"] = str(creds)
        self.router_conf = tmp_path / "router.json5"
        self.router_conf.write_text(json.dumps(conf))
        self.config = tmp_path / "rig.toml"
        self.config.write_text(
            "[zenoh]\n"
            f'connect = ["{self.endpoint}"]\n'
            f'namespace = "{self.namespace}"\n'
            "multicast_scouting = false\n"
            f'password_file = "{secrets_dir}/{{service}}.password"\n'
        )

    def options(self, user: str) -> BusOptions:
        """Bus options as a service of that name builds them from the config file."""
        args = build_parser().parse_args(["status", "--config", str(self.config)])
        return bus_options(args, load_toml(self.config), user)

    def session(self, user: str) -> zenoh.Session:
        """A session as that user (the router may still be starting)."""
        return open_session(self.options(user))

    def key(self, key: str) -> str:
        return f"{self.namespace}/{key}"


def round_trip_in(session: zenoh.Session, rig: Rig, service: str) -> int | None:
    """The service's messages_in, asked behind everything this session has put (same
    link, same priority): when the answer comes, those samples have been handled."""
    st = status_replies(
        session,
        BusOptions(namespace=rig.namespace),
        5.0,
        service,
        priority=zenoh.Priority.DATA,
        congestion_control=zenoh.CongestionControl.BLOCK,
    ).one.get(service)
    return None if st is None else int(st["messages_in"])


def test_the_secure_rig_flies_and_only_the_optimizer_moves_the_ris(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Before the fix the router never told publishers about subscribers (its rule let
    everyone declare subscriptions inbound only): declared publishers, which every
    service uses, carried nothing, and the driver held its fallback."""
    rig = Rig(tmp_path)
    common = ["--config", str(rig.config)]
    out = tmp_path / "flight.mcap"
    with (
        FakeFlightController() as fc,
        FakeRisBoard(model_wire_time=False) as board,
        ProcessGroup(tmp_path / "logs") as group,
        ExitStack() as stack,
    ):
        group.start("router", "router", "--zenoh-config", str(rig.router_conf))
        me = rig.session("operator")
        stack.callback(me.close)
        applied: list[RisApplied] = []
        me.declare_subscriber(
            rig.key(keys.RIS_APPLIED),
            lambda s: applied.append(RisApplied.decode(s.payload.to_bytes())),
        )

        def fail(why: str) -> str:
            return f"{why}\n{group.log_tails(15)}"

        def up(names: list[str]) -> None:
            why = group.wait_up(me, rig.options("operator"), names)
            assert why is None, fail(why)

        group.start("recorder", "recorder", "--out", str(out), *common)
        up(["recorder"])
        driver = group.start(
            "ris-driver", "ris-driver", "--device", board.device, "--fallback", "off", *common
        )
        group.start("optimizer", "optimizer", "--scenario", "ii", *common)
        group.start("predictor", "predictor", *common)
        up(["ris-driver", "optimizer", "predictor"])
        mav = group.start("mav-ingest", "mav-ingest", "--device", fc.device, *common)

        # The flight: patterns from the flight controller's states reach the board.
        assert until(lambda: sum(a.source == "config" for a in applied) >= 20, 30), fail(
            "no configs reached the board through the secure router"
        )
        # The operator switches the mode (a declared publisher, as tools use).
        mode_pub = me.declare_publisher(rig.key(keys.RIS_MODE))
        assert until(
            lambda: (mode_pub.put("static"), any(a.mode == "static" for a in applied[-5:]))[1],
            10,
        ), fail("the operator's ris/mode did not reach the optimizer")

        # `liveris status` from the same config file reaches every service; without
        # credentials it is refused in one line.
        capsys.readouterr()
        assert main(["status", "--config", str(rig.config), "--json"]) == 0
        alive = {a.rsplit("/", 1)[-1] for a in json.loads(capsys.readouterr().out)["alive"]}
        assert alive >= set(SERVICES), alive
        assert main(["status", "--config", str(rig.config)]) == 0
        header, *rows = [ln.split() for ln in capsys.readouterr().out.splitlines()[1:]]
        # what each service shed and lost is on its line
        assert {"dropped", "lost"} <= set(header) and {r[0] for r in rows} >= set(SERVICES), rows
        # As a user runs it: what zenoh itself writes to the descriptors counts too (it
        # logged an ERROR line with its source path on stdout, spoiling --json).
        for extra in ([], ["--json"]):
            cmd = ["status", "--connect", rig.endpoint, "--no-multicast-scouting", *extra]
            run = subprocess.run(
                [sys.executable, "-m", "liveris", *cmd], capture_output=True, text=True
            )
            err = run.stderr.strip().splitlines()
            assert run.returncode == 2 and run.stdout == "", (run.stdout, run.stderr)
            # one line, naming the flag and the likely cause (zenoh says the same of a
            # refused login as of no router)
            assert len(err) == 1 and " at /" not in err[0], err
            assert f"--connect {rig.endpoint}" in err[0] and "password" in err[0], err

        # No more states: the driver falls back to "off" and waits for configs.
        group.stop(only=[mav])
        assert until(lambda: bool(board.log.latched) and board.log.latched[-1][1] == "0" * 30, 5)
        n_in = round_trip_in(me, rig, "ris-driver")
        assert n_in is not None

        def attempt(user: str, hex_digit: str) -> int | None:
            """A valid config with the user's own pattern, put both ways (a declared
            publisher, as services put, and a plain put); returns the driver's
            messages_in as that session sees it afterwards."""
            session = rig.session(user)
            stack.callback(session.close)
            payload = config(7, format(int(hex_digit, 16), "04b") * 30).encode()
            pub = session.declare_publisher(rig.key(keys.RIS_CONFIG))
            for _ in range(5):
                pub.put(payload)
                session.put(rig.key(keys.RIS_CONFIG), payload)
            return round_trip_in(session, rig, "ris-driver")

        for user, digit in (("recorder", "F"), ("operator", "A"), ("guest", "5")):
            seen = attempt(user, digit)
            # guest may not even query the status: None; the others see no change
            assert seen in (n_in, None), (user, seen, n_in)
        with pytest.raises(zenoh.ZError):  # not in the dictionary: no session at all
            zenoh.open(
                BusOptions(
                    connect=(rig.endpoint,),
                    mode="client",
                    multicast_scouting=False,
                    user="stranger",
                    password="x",
                ).zenoh_config()
            )
        # The optimizer's account, the same way: it reaches the board.
        assert attempt("optimizer", "C") == n_in + 10
        assert until(lambda: board.log.latched[-1][1] == "C" * 30, 5)
        latched = {h for _, h in board.log.latched}
        assert not latched & {"F" * 30, "A" * 30, "5" * 30}, latched

        # A ris-driver with the recorder's account, its token and status declared as a
        # service declares its own: the router lets neither through. Each service's
        # own (the real driver's, above) it lets through.
        forger = Service("ris-driver", rig.options("recorder"))
        forger.open()
        stack.callback(forger.close)
        status = ["status", "--config", str(rig.config), "--expect", "ris-driver"]
        capsys.readouterr()
        assert main([*status, "--json"]) == 0, capsys.readouterr().err  # no conflict
        doc = json.loads(capsys.readouterr().out)
        assert doc["conflicts"] == {}
        assert [s["service"] for s in doc["status"]].count("ris-driver") == 1
        assert group.stop(only=[driver]) == {"ris-driver": 0}
        # It passed the compose health check with the real driver dead.
        assert main([*status, "--timeout", "1"]) == 1
        said = capsys.readouterr().err.strip().splitlines()
        assert said == ["liveris status: error: missing: ris-driver"], said
        stack.close()  # the sessions, before the router goes
        codes = group.stop()
    assert all(c == 0 for c in codes.values()), fail(str(codes))

    topics: dict[str, list[bytes]] = {}
    metadata: list[tuple[str, dict[str, str]]] = []
    for m in read_recording(out, metadata=metadata)[0]:
        topics.setdefault(m.topic, []).append(m.payload)
    # every service's settings through the router's rules (the recorder's status queries
    # of liveris/status/**), and no conflict: the forged driver was not let answer
    names = {n for n, _ in metadata}
    assert {f"liveris.settings.{s}" for s in SERVICES} <= names, sorted(names)
    assert not [n for n in names if n.startswith("liveris.conflict.")], sorted(names)
    expected = {
        keys.UAV_STATE,
        keys.RIS_POSE_PRED,
        keys.RIS_CONFIG,
        keys.RIS_APPLIED,
        keys.RIS_MODE,
    }
    assert expected <= set(topics), sorted(topics)
    hexes = {json.loads(p)["hex"] for p in topics[keys.RIS_CONFIG]}
    assert "C" * 30 in hexes and not hexes & {"F" * 30, "A" * 30, "5" * 30}


def _listening(pid: int) -> list[tuple[str, int]]:
    """(address, port) of every TCP socket the process listens on, from /proc."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[len("socket:[") : -1])
    out = []
    for table, family in (("tcp", socket.AF_INET), ("tcp6", socket.AF_INET6)):
        path = Path(f"/proc/{pid}/net/{table}")
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            f = line.split()
            if f[3] != "0A" or f[9] not in inodes:  # 0A: LISTEN
                continue
            addr_hex, port_hex = f[1].split(":")
            raw = bytes.fromhex(addr_hex)
            # /proc prints each 32-bit word in host (little-endian) order
            raw = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
            out.append((socket.inet_ntop(family, raw), int(port_hex, 16)))
    return out


def _external_address() -> str | None:
    """This host's address on its default route (no packet is sent), if not loopback."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("192.0.2.123", 9))
        except OSError:
            return None
        addr = s.getsockname()[0]
    return None if addr.startswith("127.") else addr


def test_a_peer_listens_only_on_loopback_unless_told(tmp_path: Path) -> None:
    """zenoh's default listener is every interface: anyone on the network who connected
    to a peer's port could put ris/config past any router (it was latched)."""
    port = free_port()
    ns = f"lo{uuid.uuid4().hex[:6]}"
    common = ["--connect", f"tcp/127.0.0.1:{port}", "--namespace", ns, "--no-multicast-scouting"]
    with FakeRisBoard(model_wire_time=False) as board, ProcessGroup(tmp_path) as group:
        group.start(
            "router", "router", "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"
        )
        driver = group.start(
            "ris-driver", "ris-driver", "--device", board.device, "--fallback", "off", *common
        )
        bus = BusOptions(connect=(f"tcp/127.0.0.1:{port}",), namespace=ns, multicast_scouting=False)
        me = open_session(bus)
        try:
            assert group.wait_up(me, bus, ["ris-driver"]) is None, group.log_tails()
        finally:
            me.close()
        ports = _listening(driver.popen.pid)
        assert ports, "the driver, a peer, listens for its peers"
        assert {a for a, _ in ports} <= {"127.0.0.1"}, ports
        external = _external_address()
        if external is None:
            pytest.skip("no non-loopback address to attack from")
        for _, p in ports:
            attacker = BusOptions(
                connect=(f"tcp/{external}:{p}",), mode="client", multicast_scouting=False
            )
            with pytest.raises(zenoh.ZError):
                zenoh.open(attacker.zenoh_config()).close()
        assert all(h == "0" * 30 for _, h in board.log.latched)  # only its own fallback


@pytest.mark.parametrize(
    ("rust_log", "capped"),
    [
        ("zenoh=debug", True),
        ("zenoh=4", True),  # levels by number: 4 debug, 5 trace
        ("5", True),
        ("warn,zenoh=4", True),
        ("zenoh", True),  # a target alone: everything of it, trace included
        ("TRACE", True),
        ("zenoh::api::session=debug,zenoh=info", True),  # asked for by name: capped too
        ("info", False),
        ("zenoh=warn,zenoh_transport=3", False),
    ],
)
def test_the_password_printing_target_is_held_at_info(rust_log: str, capped: bool) -> None:
    from liveris.kernel.logs import SECRET_LOG_TARGET, log_filter_without_secrets

    out = log_filter_without_secrets(rust_log)
    if not capped:
        assert out == rust_log
        return
    session = [d for d in out.split(",") if d.split("=")[0].startswith(SECRET_LOG_TARGET)]
    assert session == [f"{SECRET_LOG_TARGET}=info"], out


@pytest.mark.parametrize("quiet", ["off", "error", "warn"])
def test_a_quieter_level_of_the_users_own_for_that_target_stays(quiet: str) -> None:
    """zenoh::api::session=off beside zenoh=debug was made info: louder than asked."""
    from liveris.kernel.logs import SECRET_LOG_TARGET, log_filter_without_secrets

    out = log_filter_without_secrets(f"zenoh=debug,{SECRET_LOG_TARGET}={quiet}")
    assert out.split(",") == ["zenoh=debug", f"{SECRET_LOG_TARGET}={quiet}"], out
    # spelled so that tracing would drop it: capped instead
    for odd in (f"{SECRET_LOG_TARGET} ={quiet}", f"{SECRET_LOG_TARGET}\t={quiet}"):
        out = log_filter_without_secrets(f"zenoh=debug,{odd}")
        assert out.split(",") == ["zenoh=debug", f"{SECRET_LOG_TARGET}=info"], out


@pytest.mark.parametrize(
    "rust_log",
    # a space before "=": tracing drops that directive, and the password was logged
    ["zenoh=debug", "zenoh=4", "zenoh", "zenoh=debug,zenoh::api::session =off"],
)
def test_debug_logs_show_no_password(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, rust_log: str
) -> None:
    """zenoh's session prints its whole configuration at debug level, passwords too;
    levels by number and a bare target let it through the first filter."""
    rig = Rig(tmp_path)
    monkeypatch.setenv("RUST_LOG", rust_log)
    with ProcessGroup(tmp_path / "logs") as group:
        group.start("router", "router", "--zenoh-config", str(rig.router_conf))
        me = rig.session("operator")  # once the router is up: a client would not wait
        group.start("predictor", "predictor", "--config", str(rig.config))
        monkeypatch.delenv("RUST_LOG")
        try:
            assert group.wait_up(me, rig.options("operator"), ["predictor"]) is None
        finally:
            me.close()
        group.stop()
    logs = {p.name: p.log_path.read_text(errors="replace") for p in group.procs}
    for name, text in logs.items():
        assert "DEBUG" in text, f"{name}: no debug log at all, the test shows nothing"
        for user in ("router", "predictor"):
            assert rig.passwords[user] not in text, f"{user}'s password in {name}'s log"


def _driver_under_attack(tmp_path: Path, external: str, scouting: bool | None) -> bool:
    """A driver joined to a loopback router, and a stranger peer on the host's network
    address announcing itself by multicast and putting ris/config: latched within 5 s?"""
    port = free_port()
    ns = f"mc{uuid.uuid4().hex[:6]}"
    cfg = tmp_path / f"scouting-{scouting}.toml"
    cfg.write_text(
        "" if scouting is None else f"[zenoh]\nmulticast_scouting = {str(scouting).lower()}\n"
    )
    router = ["--listen", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"]
    with (
        FakeRisBoard(model_wire_time=False) as board,
        ProcessGroup(tmp_path / f"logs-{scouting}") as group,
    ):
        group.start("router", "router", *router)
        bus = BusOptions(connect=(f"tcp/127.0.0.1:{port}",), namespace=ns)
        me = open_session(bus)
        group.start(
            "ris-driver",
            "ris-driver",
            "--device",
            board.device,
            "--fallback",
            "off",
            "--config",
            str(cfg),
            "--connect",
            f"tcp/127.0.0.1:{port}",
            "--namespace",
            ns,
        )
        try:
            assert group.wait_up(me, bus, ["ris-driver"]) is None, group.log_tails()
        finally:
            me.close()
        stranger = BusOptions(listen=(f"tcp/{external}:0",), mode="peer", multicast_scouting=True)
        with zenoh.open(stranger.zenoh_config()) as s:
            pub = s.declare_publisher(f"{ns}/ris/config")
            payload = config(7, "1010" * 30).encode()
            return until(
                lambda: (pub.put(payload), any(h == "A" * 30 for _, h in board.log.latched))[1],
                5,
            )


def test_a_peer_given_a_router_does_not_follow_strangers_announced_by_multicast(
    tmp_path: Path,
) -> None:
    """It scouted the LAN as well and connected out to any peer that announced itself
    there: a stranger's pattern was latched, past the router and its listener alike."""
    external = _external_address()
    if external is None:
        pytest.skip("no non-loopback address to attack from")
    if not _driver_under_attack(tmp_path, external, scouting=True):
        pytest.skip("multicast scouting does not reach this host's address here")
    assert not _driver_under_attack(tmp_path, external, scouting=None)
