"""``liveris up`` as a user runs it: a real process on a compose file, its services
killed from outside. Its restart policy against hand-counted back-offs."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
import zenoh

from liveris.apps.cli import main
from liveris.apps.up import RestartPolicy
from liveris.kernel.options import BusOptions
from liveris.kernel.procs import children
from tests.support import ROOT, free_port, until

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="/proc")

S = 1_000_000_000  # ns


# --- the policy ----------------------------------------------------------------------------
def test_back_off_doubles_and_the_board_driver_comes_back_at_once() -> None:
    policy = RestartPolicy(max_restarts=4, window_s=60, first_backoff_s=0.5, max_backoff_s=1.5)
    now = 1000 * S
    restarts: list[int] = []
    delays, immediate = [], []
    for _ in range(4):
        delays.append(policy.delay_s(restarts, now, immediate=False))
        immediate.append(policy.delay_s(restarts, now, immediate=True))
        restarts.append(now)
    assert delays == [0.5, 1.0, 1.5, 1.5]  # 0.5, 1, 2 capped at 1.5, 4 capped
    assert immediate == [0.0, 0.5, 1.0, 1.5]
    # the fifth restart within the window is one too many
    assert policy.delay_s(restarts, now, immediate=True) is None
    # restarts older than the window no longer count: a service that ran a while is new
    assert policy.delay_s(restarts, now + 60 * S, immediate=True) == 0.0
    assert policy.delay_s(restarts[:1], now + 59 * S, immediate=False) == 1.0


def test_a_bad_policy_is_one_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    root = ROOT
    for bad in (["--max-restarts", "-1"], ["--restart-window", "0"]):
        assert main(["up", "-f", str(root / "compose.yaml"), "--dry-run", *bad]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "error:" in err, err


# --- a real `liveris up` -------------------------------------------------------------------
@dataclass
class Rig:
    """A compose file for `liveris up` on its own router port and namespace."""

    dir: Path
    port: int
    ns: str

    @property
    def options(self) -> BusOptions:
        return BusOptions(
            connect=(f"tcp/127.0.0.1:{self.port}",), namespace=self.ns, multicast_scouting=False
        )

    @property
    def bus(self) -> list[str]:
        return [
            "--connect",
            f"tcp/127.0.0.1:{self.port}",
            "--namespace",
            self.ns,
            "--no-multicast-scouting",
        ]

    def write(self, services: dict[str, list[str]], router: bool = True) -> Path:
        """services: name -> liveris arguments."""
        doc: dict = {"services": {}}
        if router:
            (self.dir / "zenoh").mkdir(exist_ok=True)
            conf = {
                "mode": "router",
                "listen": {"endpoints": [f"tcp/127.0.0.1:{self.port}"]},
                "scouting": {"multicast": {"enabled": False}},
            }
            (self.dir / "zenoh" / "router.json5").write_text(json.dumps(conf))
            doc["services"]["router"] = {
                "image": "eclipse/zenoh:1.10.2",
                "command": ["--config", "/etc/zenoh/router.json5"],
                "volumes": ["./zenoh:/etc/zenoh:ro"],
            }
        for name, args in services.items():
            doc["services"][name] = {"command": ["liveris", *args]}
        path = self.dir / "compose.yaml"
        path.write_text(yaml.safe_dump(doc))
        return path


@pytest.fixture
def rig(tmp_path: Path) -> Rig:
    return Rig(tmp_path, free_port(), f"up{uuid.uuid4().hex[:6]}")


@contextmanager
def liveris_up(rig: Rig, *extra: str) -> Iterator[subprocess.Popen[bytes]]:
    compose = rig.dir / "compose.yaml"
    argv = [sys.executable, "-m", "liveris", "up", "-f", str(compose)]
    argv += ["--logs", str(rig.dir / "logs"), *extra]
    with open(rig.dir / "up.err", "wb") as err, open(rig.dir / "up.out", "wb") as out:
        proc = subprocess.Popen(argv, stdout=out, stderr=err)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for pid in children(proc.pid).values():  # nothing outlives a failed test
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def alive(pid: int) -> bool:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return False
    return fields[0] != "Z"


class Tokens:
    """Every liveliness change of the rig's services, as (kind, name)."""

    def __init__(self, session: zenoh.Session, options: BusOptions) -> None:
        self.prefix = options.key("liveris/alive/")
        self.seen: list[tuple[str, str]] = []
        self.lock = threading.Lock()
        self.sub = session.liveliness().declare_subscriber(
            f"{self.prefix}**", self._on, history=True
        )

    def _on(self, sample: zenoh.Sample) -> None:
        kind = "put" if sample.kind == zenoh.SampleKind.PUT else "delete"
        with self.lock:
            self.seen.append((kind, str(sample.key_expr).removeprefix(self.prefix)))

    def events(self, name: str) -> list[str]:
        with self.lock:
            return [k for k, n in self.seen if n == name]


def err_text(rig: Rig) -> str:
    return (rig.dir / "up.err").read_text(errors="replace")


def diagnosis(rig: Rig) -> str:
    logs = sorted((rig.dir / "logs").glob("*.log"))
    tails = "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-1500:]}" for p in logs)
    return f"up stderr:\n{err_text(rig)}\n{tails}"


MCAP_MAGIC = b"\x89MCAP0\r\n"  # opens a file and, once finished, closes it


def test_a_killed_service_is_restarted_and_the_others_keep_running(rig: Rig) -> None:
    out = rig.dir / "flight.mcap"
    rig.write(
        {
            "predictor": ["predictor", *rig.bus],
            "optimizer": ["optimizer", "--scenario", "ii", *rig.bus],
            "recorder": ["recorder", "--out", str(out), *rig.bus],
            # no board: the driver runs and keeps looking for its device
            "ris-driver": ["ris-driver", "--device", str(rig.dir / "no-board"), *rig.bus],
        }
    )
    names = ["predictor", "optimizer", "recorder", "ris-driver"]
    with liveris_up(rig) as up, zenoh.open(rig.options.zenoh_config()) as me:
        tokens = Tokens(me, rig.options)
        assert until(lambda: all("put" in tokens.events(n) for n in names), 30), diagnosis(rig)
        pids = children(up.pid)
        assert set(pids) == {"router", *names}, pids

        for victim in ("predictor", "ris-driver"):
            os.kill(pids[victim], signal.SIGKILL)
            # its token goes, and comes back from a new process
            assert until(lambda: tokens.events(victim)[-2:] == ["delete", "put"], 30), (  # noqa: B023
                tokens.seen,
                diagnosis(rig),
            )
        now = children(up.pid)
        for victim in ("predictor", "ris-driver"):
            assert now[victim] != pids[victim] and alive(now[victim]), victim
        others = ("router", "optimizer", "recorder")
        assert {n: now[n] for n in others} == {n: pids[n] for n in others}
        assert tokens.events("optimizer") == ["put"] and tokens.events("recorder") == ["put"]
        lines = err_text(rig).splitlines()
        predictor = [ln for ln in lines if ln.startswith("up: predictor ")]
        driver = [ln for ln in lines if ln.startswith("up: ris-driver ")]
        assert len(predictor) == 1 and len(driver) == 1, lines
        assert "killed by SIGKILL" in predictor[0] and "killed by SIGKILL" in driver[0]
        assert "restarting it in 0.5 s" in predictor[0]  # back-off
        assert "restarting it now" in driver[0]  # the board holds a stale pattern meanwhile
        assert "no-board" in driver[0]  # the end of its log: it was looking for the board
        assert up.poll() is None

        up.send_signal(signal.SIGTERM)
        assert up.wait(30) == 0, diagnosis(rig)
        tokens.sub.undeclare()
    assert not any(alive(p) for p in [*pids.values(), *now.values()])
    data = out.read_bytes()
    assert data.startswith(MCAP_MAGIC) and data.endswith(MCAP_MAGIC)  # finished, not cut


def test_a_service_that_keeps_dying_makes_up_give_up(rig: Rig) -> None:
    # `liveris schema` exits 0 at once: what compose's unless-stopped would restart forever
    rig.write(
        {
            "dies": ["schema", "--out", str(rig.dir / "schema")],
            "predictor": ["predictor", *rig.bus],
        },
        router=False,
    )
    with liveris_up(rig, "--max-restarts", "2", "--restart-window", "60") as up:
        assert until(lambda: "predictor" in children(up.pid), 30), diagnosis(rig)
        predictor = children(up.pid)["predictor"]
        assert up.wait(60) == 1, diagnosis(rig)
    lines = err_text(rig).splitlines()
    dies = [ln for ln in lines if ln.startswith("up: dies ")]
    assert len(dies) == 3, lines  # two restarts (after 0.5 s, 1 s), then no third
    assert "restarting it in 0.5 s" in dies[0] and "restarting it in 1 s" in dies[1]
    assert "exit code 0" in dies[2] and "giving up" in dies[2]
    assert not alive(predictor)


def test_a_killed_recorder_is_restarted_and_writes_beside_every_earlier_file(
    rig: Rig,
) -> None:
    """Before, a recorder restarted with the same --out truncated the flight it had
    written (compose does restart it); now it writes beside it, never over it."""
    out = rig.dir / "flight.mcap"
    out.write_bytes(b"an earlier flight")
    second, third = rig.dir / "flight-2.mcap", rig.dir / "flight-3.mcap"
    rig.write(
        {
            "recorder": ["recorder", "--out", str(out), "--flush-s", "0.1", *rig.bus],
            "predictor": ["predictor", *rig.bus],
        }
    )
    with liveris_up(rig) as up, zenoh.open(rig.options.zenoh_config()) as me:
        tokens = Tokens(me, rig.options)
        names = ("predictor", "recorder")
        assert until(lambda: all("put" in tokens.events(n) for n in names), 30), diagnosis(rig)
        pids = children(up.pid)
        assert until(lambda: second.exists() and second.stat().st_size > 0, 10)
        os.kill(pids["recorder"], signal.SIGKILL)
        assert until(lambda: tokens.events("recorder")[-2:] == ["delete", "put"], 20), diagnosis(
            rig
        )
        killed = second.read_bytes()
        assert until(lambda: third.exists(), 10), diagnosis(rig)
        assert children(up.pid).get("predictor") == pids["predictor"]
        up.send_signal(signal.SIGINT)  # a Ctrl-C
        assert up.wait(30) == 0, diagnosis(rig)
        tokens.sub.undeclare()
    assert out.read_bytes() == b"an earlier flight"
    assert second.read_bytes() == killed  # what the killed one wrote is all still there
    assert "recorder (pid" in err_text(rig) and "restarting it" in err_text(rig)


def test_a_bad_service_command_is_refused_before_anything_starts(
    rig: Rig, capsys: pytest.CaptureFixture[str]
) -> None:
    compose = rig.write({"predictor": ["predictor", "--no-such-option", *rig.bus]}, router=False)
    assert main(["up", "-f", str(compose), "--logs", str(rig.dir / "logs")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--no-such-option" in err, err
    assert not (rig.dir / "logs").exists()
