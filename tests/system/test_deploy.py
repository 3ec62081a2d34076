"""compose.yaml checked as compose reads it (a real compose implementation where one is
installed, no Docker engine needed) and as ``liveris up`` reads it, and access control
against a real zenoh router with the deployment's template."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
import zenoh

from liveris.apps.cli import build_parser, main
from liveris.apps.compose import expand, load_compose, local_argv, mounts, selected
from liveris.apps.registry import spec_of, tool_of, topology
from liveris.apps.up import start_order
from liveris.kernel.config import ConfigError, load_toml
from liveris.kernel.options import BusOptions, bus_options
from liveris.kernel.procs import ProcessGroup, open_session
from liveris.kernel.runner import prepare
from schemas import keys
from tests.support import ROOT, free_port, until

COMPOSE = ROOT / "compose.yaml"
# The services of a deployment, from their declarations: the simulators and the
# replay have no account on the secure router.
TOPOLOGY = {v: t for v, t in topology().items() if not v.startswith("sim-") and v != "replay"}
ENV = {"LIVERIS_ROUTER": "127.0.0.1"}


def liveris_services() -> dict[str, dict]:
    doc = load_compose(COMPOSE)
    return {
        n: s
        for n, s in doc["services"].items()
        if not str(s.get("image", "")).startswith("eclipse/zenoh")
    }


def test_every_command_is_a_valid_liveris_invocation(capsys: pytest.CaptureFixture[str]) -> None:
    parser = build_parser()
    for name, svc in liveris_services().items():
        argv = local_argv(name, svc, ROOT, ENV)
        parser.parse_args(argv)  # raises SystemExit(2) on anything it does not know
        with pytest.raises(SystemExit) as ex:
            main([argv[0], "--help"])
        assert ex.value.code == 0
    capsys.readouterr()


def health_argv(name: str, svc: dict, env: dict[str, str]) -> list[str]:
    """A service's health check as liveris arguments, container paths mapped to the host
    as ``liveris up`` maps its command."""
    test = svc["healthcheck"]["test"]
    assert test[:2] == ["CMD", "liveris"], (name, test)
    return local_argv(name, {**svc, "command": test[1:]}, ROOT, env)


def test_every_service_checks_its_own_health_with_liveris_status() -> None:
    parser = build_parser()
    for name, svc in liveris_services().items():
        argv = health_argv(name, svc, ENV)
        check, own = parser.parse_args(argv), parser.parse_args(local_argv(name, svc, ROOT, ENV))
        assert check.command == "status" and check.expect == [own.command], name
        # on the service's own bus, from its own config file
        assert (check.config, check.connect) == (own.config, own.connect), name
        timeout = tool_of("status").load(check).timeout
        assert timeout < _seconds(svc["healthcheck"]["timeout"]), name


def _seconds(text: str) -> float:
    assert text.endswith("s") and text[:-1].isdigit(), text
    return float(text[:-1])


def test_the_health_check_passes_with_the_service_up_and_fails_without(tmp_path: Path) -> None:
    port = free_port()
    env = {"LIVERIS_ROUTER": "127.0.0.1"}
    svc = liveris_services()["recorder"]
    # the file's port, moved to a free one: the check as compose runs it, on this bus
    argv = [a.replace(":7447", f":{port}") for a in health_argv("recorder", svc, env)]
    own = [a.replace(":7447", f":{port}") for a in local_argv("recorder", svc, ROOT, env)]
    own[own.index("--out") + 1] = str(tmp_path) + "/"
    check = lambda: subprocess.run(  # noqa: E731
        [sys.executable, "-P", "-m", "liveris", *argv], capture_output=True, text=True
    )
    with ProcessGroup(tmp_path / "logs") as group:
        group.start("router", "router", "--listen", f"tcp/127.0.0.1:{port}")
        recorder = group.start("recorder", *own)
        options = BusOptions(connect=(f"tcp/127.0.0.1:{port}",), mode="client")
        with open_session(options) as session:
            assert group.wait_up(session, options, ["recorder"]) is None
        run = check()
        assert run.returncode == 0, (run.stdout, run.stderr)
        group.stop(only=[recorder])
        run = check()
        assert run.returncode == 1 and "missing: recorder" in run.stderr, run.stderr


def test_devices_and_config_paths_are_consistent() -> None:
    parser = build_parser()
    for name, svc in liveris_services().items():
        command = svc["command"]
        devices = {expand(d, ENV).split(":")[1] for d in svc.get("devices", [])}
        if "--device" in command:
            assert command[command.index("--device") + 1] in devices, name
        argv = local_argv(name, svc, ROOT, ENV)
        args = parser.parse_args(argv)
        config = Path(args.config)
        assert config.is_file(), f"{name}: {config} is not in the repository"
        load_toml(config)  # valid TOML
        prepare(spec_of(args.command), args)  # valid configuration
    assert "pi" in load_compose(COMPOSE)["services"]["mav-ingest"]["profiles"]
    assert "ground" in load_compose(COMPOSE)["services"]["recorder"]["profiles"]


# The extras (pyproject.toml) a service's process needs; the others need none, and run
# without any (tests/system/test_extras.py).
EXTRAS_OF_VERB = {"view": {"view"}}


def _build_extras(svc: dict) -> set[str]:
    build = svc.get("build", ".")
    args = build.get("args", {}) if isinstance(build, dict) else {}
    return {e for e in str(args.get("EXTRAS", "")).split(",") if e}


def test_each_image_holds_what_its_services_run_and_no_more() -> None:
    """The Pi's services' image has no extra (no plotting, no viewer); the view's has
    foxglove-sdk; one image name is one set of extras, or the last build would win."""
    images: dict[str, set[str]] = {}
    for name, svc in liveris_services().items():
        verb = local_argv(name, svc, ROOT, ENV)[0]
        extras = _build_extras(svc)
        assert extras == EXTRAS_OF_VERB.get(verb, set()), name
        assert images.setdefault(svc["image"], extras) == extras, (name, svc["image"])
    pi = {n for n, s in liveris_services().items() if "pi" in s["profiles"]}
    assert pi == {"mav-ingest", "predictor", "optimizer", "ris-driver"}
    assert {tuple(_build_extras(liveris_services()[n])) for n in pi} == {()}


def test_the_dockerfile_installs_the_extras_of_its_build_argument_and_none_by_default() -> None:
    """What pip is given, as the image's shell expands it (pip refuses `.[]`)."""
    lines = (ROOT / "Dockerfile").read_text().splitlines()
    assert 'ARG EXTRAS=""' in lines
    [run] = [ln for ln in lines if ln.startswith("RUN pip install")]
    target = run.split()[4]  # RUN pip install --no-cache-dir TARGET && ...
    for extras, want in (("", "."), ("view", ".[view]"), ("analysis,view", ".[analysis,view]")):
        got = subprocess.run(
            ["sh", "-c", f"printf %s {target}"],
            env={"EXTRAS": extras},
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        assert got == want, (extras, got)


def test_key_expressions_wire_up() -> None:
    services = liveris_services()
    verbs = [s["command"][1] for s in services.values()]
    published = {k for v in verbs for k in TOPOLOGY[v][0]}
    for v in verbs:
        for key in TOPOLOGY[v][1]:
            assert key in published or key in keys.OPERATOR_INPUTS, f"{v} waits for {key}"


def test_router_configurations_load() -> None:
    router = load_compose(COMPOSE)["services"]["router"]
    assert router["image"].startswith("eclipse/zenoh")
    for name in ("router.json5", "router-secure.json5"):
        path = ROOT / "deploy" / "zenoh" / name
        json.loads(path.read_text())  # kept to strict JSON, so tools and tests can edit it
        zenoh.Config.from_file(str(path))


def _parts(verb: str) -> list[str]:
    """A composite's parts (chain, predict-optimize): services whose outputs are all its."""
    outputs = TOPOLOGY[verb][0]
    return [
        p
        for p, (outs, _) in TOPOLOGY.items()
        if p != verb and outs and set(outs) <= set(outputs) and spec_of(p).table is not None
    ]


def _allowed(ac: dict, verb: str, messages: list[str], flows: list[str]) -> set[str]:
    """The keys the subject ``verb`` may send those messages on, by the policies' rules
    that allow exactly those messages and flows."""
    rules = {
        r["id"]: set(r["key_exprs"])
        for r in ac["rules"]
        if r["messages"] == messages and r["flows"] == flows and r["permission"] == "allow"
    }
    return {
        k
        for policy in ac["policies"]
        if verb in policy["subjects"]
        for rule in policy["rules"]
        for k in rules.get(rule, ())
    }


def test_access_control_lets_each_service_declare_exactly_its_own_token_and_status() -> None:
    """Every subject might declare every liveliness token and status queryable: with the
    recorder's password a forged ris-driver passed `liveris status --expect ris-driver`
    (the compose health check) after the driver was killed."""
    ac = json.loads((ROOT / "deploy" / "zenoh" / "router-secure.json5").read_text())[
        "access_control"
    ]
    own = ["liveliness_token", "declare_queryable", "reply"]
    for rule in ac["rules"]:  # no other rule lets a subject declare or answer anything
        if set(rule["messages"]) & set(own) and "ingress" in rule["flows"]:
            assert rule["messages"] == own and rule["flows"] == ["ingress"], rule["id"]
    subjects = [s["id"] for s in ac["subjects"]]
    for verb in TOPOLOGY:
        keys_ = [
            k
            for name in (verb, *_parts(verb))
            for k in (f"{keys.ALIVE_PREFIX}/{name}", f"{keys.STATUS_PREFIX}/{name}")
        ]
        assert _allowed(ac, verb, own, ["ingress"]) == {k for o in keys_ for k in (o, f"*/{o}")}
    assert _allowed(ac, "operator", own, ["ingress"]) == set()  # it asks, declares nothing
    watched = {f"{p}{k}/**" for k in (keys.ALIVE_PREFIX, keys.STATUS_PREFIX) for p in ("", "*/")}
    for subject in subjects:  # everyone may watch and ask, and be told
        asks = ["declare_liveliness_subscriber", "liveliness_query", "query"]
        assert _allowed(ac, subject, asks, ["ingress"]) == watched, subject
        told = ["liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
        told += ["declare_queryable", "query", "reply"]
        assert _allowed(ac, subject, told, ["egress"]) == watched, subject


def test_access_control_lets_each_service_put_exactly_its_outputs() -> None:
    conf = json.loads((ROOT / "deploy" / "zenoh" / "router-secure.json5").read_text())
    ac = conf["access_control"]
    put_rules = {
        r["id"]: set(r["key_exprs"])
        for r in ac["rules"]
        if r["messages"] == ["put"] and r["flows"] == ["ingress"]
    }
    users = {s["id"]: s["usernames"] for s in ac["subjects"]}
    credentials = (ROOT / "deploy" / "zenoh" / "credentials.txt").read_text().split()
    for verb, (outputs, _) in TOPOLOGY.items():
        assert users.get(verb) == [verb], f"no ACL subject for {verb}"
        assert any(line.startswith(f"{verb}:") for line in credentials), verb
        allowed = set()
        for policy in ac["policies"]:
            if verb in policy["subjects"]:
                allowed |= {k for rule in policy["rules"] for k in put_rules.get(rule, ())}
        # its outputs, and its own warnings and errors (liveris/log/<service>); a
        # composite's, its parts' too: no one may write under another's name
        mine = (*outputs, *(keys.log_key(v) for v in (verb, *_parts(verb))))
        assert allowed == {k for o in mine for k in (o, f"*/{o}")}, verb


def test_up_starts_consumers_before_their_sources() -> None:
    plan = [(v, [v]) for v in ("mav-ingest", "predictor", "recorder", "ris-driver", "router")]
    plan += [("opt", ["optimizer", "--solver", "exact"])]
    assert [argv[0] for _, argv in start_order(plan)] == [
        "router",
        "recorder",
        "ris-driver",
        "optimizer",
        "predictor",
        "mav-ingest",
    ]
    fused = [(v, [v]) for v in ("chain", "predict-optimize", "ris-driver", "recorder")]
    assert [n for n, _ in start_order(fused)] == [
        "recorder",
        "ris-driver",
        "predict-optimize",
        "chain",
    ]


def test_up_dry_run_maps_container_paths(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["up", "-f", str(COMPOSE), "--profile", "ground", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "router: liveris router --zenoh-config " + str(ROOT / "deploy/zenoh/router.json5") in out
    assert "recorder: liveris recorder --config " + str(ROOT / "deploy/config/ground.toml") in out
    assert f"--out {ROOT / 'runs'}/ " in out  # a folder: a new file per start
    assert set(selected(load_compose(COMPOSE), "pi")) == {
        "mav-ingest",
        "predictor",
        "optimizer",
        "ris-driver",
    }


@pytest.fixture
def no_liveris_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in [n for n in os.environ if n.startswith("LIVERIS_")]:
        monkeypatch.delenv(name)


PI_WIRED_BY_UART = {
    "LIVERIS_ROUTER": "192.168.1.10",
    "LIVERIS_ROUTER_CONFIG": "router-secure.json5",
    "LIVERIS_FC_DEVICE": "/dev/serial0",
    "LIVERIS_FC_BAUD": "921600",
    "LIVERIS_RIS_DEVICE": "/dev/serial/by-id/usb-FTDI_Open_Source_RIS-if00-port0",
    "LIVERIS_SERIAL_GID": "20",
    "LIVERIS_DATA": "/mnt/usb/flights",
    "LIVERIS_UID": "1001",
    "LIVERIS_GID": "1001",
}


def dry_run(capsys: pytest.CaptureFixture[str]) -> dict[str, str]:
    assert main(["up", "-f", str(COMPOSE), "--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    return {line.split(":")[0]: line.split(": ", 1)[1] for line in lines}


def test_up_dry_run_maps_the_variables_to_host_paths(
    no_liveris_env: None, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    plan = dry_run(capsys)  # the defaults
    assert "--device /dev/ttyACM0 --baud 500000 " in plan["mav-ingest"]
    assert "--device /dev/ttyUSB0 " in plan["ris-driver"]
    assert f"--out {ROOT}/runs/ " in plan["recorder"]
    assert plan["router"].endswith(f"--zenoh-config {ROOT}/deploy/zenoh/router.json5")
    assert all("tcp/127.0.0.1:7447" in plan[n] for n in plan if n != "router")

    for name, value in PI_WIRED_BY_UART.items():
        monkeypatch.setenv(name, value)
    plan = dry_run(capsys)
    assert "--device /dev/serial0 --baud 921600 " in plan["mav-ingest"]
    assert f"--device {PI_WIRED_BY_UART['LIVERIS_RIS_DEVICE']} " in plan["ris-driver"]
    assert "--out /mnt/usb/flights/ " in plan["recorder"]
    assert plan["router"].endswith(f"--zenoh-config {ROOT}/deploy/zenoh/router-secure.json5")
    assert all("tcp/192.168.1.10:7447" in plan[n] for n in plan if n != "router")

    # relative to the compose file's folder, as compose has it; empty is unset (":-")
    monkeypatch.setenv("LIVERIS_DATA", "./flights")
    monkeypatch.setenv("LIVERIS_ROUTER", "")
    plan = dry_run(capsys)
    assert f"--out {ROOT}/flights/ " in plan["recorder"]
    assert "tcp/127.0.0.1:7447" in plan["recorder"]


def test_up_takes_several_profiles_as_compose_does(capsys: pytest.CaptureFixture[str]) -> None:
    """The router on the Pi (the secure setup): the router profile beside pi; the
    laptop then runs the recorder profile alone (and the view's)."""
    pi = ["mav-ingest", "predictor", "optimizer", "ris-driver"]
    for profiles, expected in (
        (["pi", "router"], {"router", *pi}),
        (["recorder"], {"recorder"}),
        (["ground"], {"router", "recorder", "view"}),
        (["view"], {"view"}),
        (["all"], {"router", "recorder", "view", *pi}),
    ):
        argv = ["up", "-f", str(COMPOSE), "--dry-run"]
        assert main([*argv, *(a for p in profiles for a in ("--profile", p))]) == 0
        out = capsys.readouterr().out
        assert {line.split(":")[0] for line in out.splitlines()} == expected, profiles


def test_up_refuses_what_compose_would_take_for_a_named_volume(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("LIVERIS_DATA", "flights")
    assert main(["up", "-f", str(COMPOSE), "--profile", "ground", "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "named volume" in err, err


# --- a real compose implementation --------------------------------------------------------
def compose_commands() -> list[list[str]]:
    found = []
    if shutil.which("docker-compose"):  # v1 (1.29 on Debian 12, Raspberry Pi OS) or v2
        found.append(["docker-compose"])
    if shutil.which("docker"):
        probe = subprocess.run(["docker", "compose", "version"], capture_output=True, timeout=60)
        if probe.returncode == 0:  # the v2 plugin
            found.append(["docker", "compose"])
    return found


COMPOSE_ENVS = {
    "defaults": {},
    "pi-wired-by-uart": PI_WIRED_BY_UART,
    "relative-data-empty-router": {"LIVERIS_DATA": "./flights", "LIVERIS_ROUTER": ""},
}


def _compose_mounts(svc: dict) -> list[tuple[str, str]]:
    """(container, host) from `compose config`: short syntax in v1, long in v2."""
    out = []
    for entry in [*svc.get("volumes", []), *svc.get("devices", [])]:
        if isinstance(entry, dict):
            out.append((entry["target"], entry["source"]))
        else:
            host, container = entry.split(":")[:2]
            out.append((container, host))
    return sorted(out)


@pytest.mark.parametrize("env_name", list(COMPOSE_ENVS))
@pytest.mark.parametrize(
    "tool", compose_commands() or [None], ids=lambda t: " ".join(t or ["none"])
)
def test_a_real_compose_takes_the_file_and_reads_it_as_up_does(
    tool: list[str] | None, env_name: str
) -> None:
    if tool is None:
        pytest.skip("no compose implementation installed (apt-get install docker-compose)")
    env = {k: v for k, v in os.environ.items() if not k.startswith("LIVERIS_")}
    env.update(COMPOSE_ENVS[env_name])
    doc = load_compose(COMPOSE)
    profiles = sorted({p for svc in doc["services"].values() for p in svc.get("profiles", [])})
    # v2 resolves only the services of the profiles given
    cmd = [*tool, "-f", str(COMPOSE), "--project-directory", str(ROOT)]
    cmd += [arg for p in profiles for arg in ("--profile", p)]

    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [*cmd, *args], env=env, cwd=ROOT, capture_output=True, text=True, timeout=120
        )

    checked = run("config", "-q")
    assert checked.returncode == 0, checked.stderr
    assert not checked.stderr.strip(), checked.stderr  # no warnings either (unset variables)
    resolved = yaml.safe_load(run("config").stdout)["services"]
    assert set(resolved) == set(doc["services"])
    for name, svc in doc["services"].items():
        ours = [expand(str(a), env) for a in svc["command"]]
        assert [str(a) for a in resolved[name]["command"]] == ours, name
        assert _compose_mounts(resolved[name]) == sorted(mounts(name, svc, ROOT, env)), name
        if "healthcheck" in svc:  # compose runs the same check liveris up's tests run
            ours = [expand(str(a), env) for a in svc["healthcheck"]["test"]]
            assert [str(a) for a in resolved[name]["healthcheck"]["test"]] == ours, name
        if name in liveris_services():  # built with the extras up's reading says
            assert _build_extras(resolved[name]) == _build_extras(svc), name
            assert resolved[name]["image"] == svc["image"], name
    user = resolved["recorder"]["user"]
    assert user == f"{env.get('LIVERIS_UID', '1000')}:{env.get('LIVERIS_GID', '1000')}"


# --- access control -----------------------------------------------------------------------
USERS = ("optimizer", "ris-driver", "recorder")


@pytest.fixture
def secure_router(tmp_path: Path):
    conf = json.loads((ROOT / "deploy" / "zenoh" / "router-secure.json5").read_text())
    creds = tmp_path / "credentials.txt"
    creds.write_text("".join(f"{u}:pw-{u}\n" for u in USERS))
    port = free_port()
    conf["listen"]["endpoints"] = [f"tcp/127.0.0.1:{port}"]
    conf["scouting"]["multicast"]["enabled"] = False
    conf["transport"]["auth"]["usrpwd"]["dictionary_file"] = str(creds)
    router = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    yield f"tcp/127.0.0.1:{port}"
    router.close()


def client(endpoint: str, user: str | None, password: str | None = None) -> zenoh.Session:
    opts = BusOptions(
        connect=(endpoint,),
        mode="client",
        multicast_scouting=False,
        user=user,
        password=password if password is not None else f"pw-{user}",
    )
    return zenoh.open(opts.zenoh_config())


def service_session(endpoint: str, service: str, tmp_path: Path) -> zenoh.Session:
    """A session as a service opens it: from its [zenoh] table and command line."""
    (tmp_path / f"{service}.password").write_text(f"pw-{service}\n")
    doc = {"zenoh": {"password_file": str(tmp_path / "{service}.password")}}
    args = build_parser().parse_args([service, "--connect", endpoint, "--no-multicast-scouting"])
    opts = bus_options(args, doc, service)
    assert opts.mode == "client" and opts.user == service
    return zenoh.open(opts.zenoh_config())


def test_services_with_a_password_reach_each_other_and_only_as_allowed(
    secure_router: str, tmp_path: Path
) -> None:
    """As peers (the default without a password) nothing reached the driver at all, and
    without authentication peers linked directly, past the router's access control."""
    driver, optimizer, recorder = (
        service_session(secure_router, name, tmp_path)
        for name in ("ris-driver", "optimizer", "recorder")
    )
    got: list[bytes] = []
    driver.declare_subscriber("ris/config", lambda s: got.append(s.payload.to_bytes()))
    try:
        assert until(lambda: (optimizer.put("ris/config", b"ok"), b"ok" in got)[1], 5)
        for _ in range(20):
            recorder.put("ris/config", b"spoof")
            optimizer.put("ris/config", b"last")
        assert until(lambda: got.count(b"last") == 20)
        assert b"spoof" not in got
    finally:
        for session in (driver, optimizer, recorder):
            session.close()


def test_a_peer_with_a_password_is_refused_in_one_line(tmp_path: Path) -> None:
    (tmp_path / "p").write_text("pw\n")
    doc = {"zenoh": {"password_file": str(tmp_path / "p"), "mode": "peer"}}
    args = build_parser().parse_args(["optimizer", "--connect", "tcp/127.0.0.1:7447"])
    with pytest.raises(ConfigError, match="must be a client of the router"):
        bus_options(args, doc, "optimizer")


def test_unauthenticated_clients_cannot_open_a_session(secure_router: str) -> None:
    for user, password in ((None, None), ("optimizer", "wrong")):
        with pytest.raises(zenoh.ZError):
            client(secure_router, user, password)


def test_only_the_optimizer_moves_the_ris(secure_router: str) -> None:
    got: list[bytes] = []
    driver = client(secure_router, "ris-driver")
    driver.declare_subscriber("ris/config", lambda s: got.append(s.payload.to_bytes()))
    intruder = client(secure_router, "recorder")  # authenticated, but not the optimizer
    optimizer = client(secure_router, "optimizer")
    try:
        deadline = time.monotonic() + 5
        while not got and time.monotonic() < deadline:
            intruder.put("ris/config", b"from-recorder")
            optimizer.put("ris/config", b"from-optimizer")
            until(lambda: bool(got), 0.05)
        assert got and set(got) == {b"from-optimizer"}
        # the recorder may still listen to everything
        seen: list[bytes] = []
        intruder.declare_subscriber("ris/**", lambda s: seen.append(s.payload.to_bytes()))
        assert until(lambda: (optimizer.put("ris/config", b"again"), bool(seen))[1], 5)
    finally:
        for s in (driver, intruder, optimizer):
            s.close()


def test_the_low_latency_transport_is_for_clients_only() -> None:
    endpoint = ("tcp/127.0.0.1:7447",)
    with pytest.raises(ValueError, match="needs mode client"):
        BusOptions(connect=endpoint, low_latency=True)
    assert BusOptions(connect=endpoint, mode="client", low_latency=True).low_latency
