"""A peer service's first sample reaches the peers already on the bus: its open waits
until it is linked to them (liveris.kernel.links). Peers here, as services run: a
router never forwards between two peers."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from liveris.kernel.links import SETTLE_S, Settled, router_peers, settle_links
from liveris.kernel.mcap_io import read_recording
from liveris.kernel.options import BusOptions
from liveris.kernel.procs import open_session
from liveris.kernel.service import Service
from tests.support import ROOT, free_port, until

KEY = "links/first"


class _FirstSample(Service):
    """Publishes one sample the moment it is open, as the ris-driver's first pattern."""

    declared = threading.Event()  # the session is open (its links may not be)

    def declare(self) -> None:
        self.pub = self.publisher(KEY, lossless=True)
        self.declared.set()


def _router_without_admin_space() -> tuple[zenoh.Config, BusOptions]:
    """zenoh's default router on a free port (no admin space), and a peer's options."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf, BusOptions(connect=(endpoint,), multicast_scouting=False)


@pytest.fixture
def router() -> Iterator[BusOptions]:
    """A router with liveris's configuration, and the options of a peer on it."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    hub = BusOptions(listen=(endpoint,), mode="router", multicast_scouting=False)
    with zenoh.open(hub.zenoh_config()):
        yield BusOptions(
            connect=(endpoint,), namespace=f"ln{uuid.uuid4().hex[:6]}", multicast_scouting=False
        )


def test_a_new_peer_services_first_sample_reaches_a_peer_already_there(
    router: BusOptions,
) -> None:
    """Before: a put right after open was lost 8 times in 30 (a router never forwards
    between two peers, and the link between them came after the put). 20 services in
    turn, each one sample: all 20 arrive."""
    got: list[str] = []
    arrived = threading.Condition()

    def on_sample(sample: zenoh.Sample) -> None:
        with arrived:
            got.append(sample.payload.to_string())
            arrived.notify_all()

    with open_session(router) as me:
        me.declare_subscriber(router.key(KEY), on_sample)
        for i in range(20):
            with _FirstSample(f"first-{i}", router) as svc:
                svc.put(svc.pub, f"sample {i}")
                with arrived:
                    arrived.wait_for(lambda i=i: f"sample {i}" in got, timeout=2.0)
    assert got == [f"sample {i}" for i in range(20)]


def test_a_peer_that_opens_before_its_router_waits_for_it() -> None:
    """Started beside the router, a peer opened unlinked (zenoh retries in the
    background) and published into nothing; now open returns once it is linked."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = BusOptions(connect=(endpoint,), multicast_scouting=False)
    svc = _FirstSample("early", bus)
    svc.declared = threading.Event()
    opened = threading.Event()
    routers_at_open: list[str] = []

    def open_it() -> None:
        svc.open()
        routers_at_open.extend(str(z) for z in svc.session.info.routers_zid())
        opened.set()

    thread = threading.Thread(target=open_it, daemon=True)
    thread.start()
    router_cmd = [sys.executable, "-m", "liveris", "router", "--listen", endpoint]
    try:
        assert svc.declared.wait(10.0)  # zenoh's open returned, with no router there
        # In its own process: zenoh's open holds this one's GIL, and the service's
        # thread would wait for the router's open without any settling of its own.
        with subprocess.Popen([*router_cmd, "--no-multicast-scouting"]) as router:
            try:
                assert opened.wait(10.0)
                assert len(routers_at_open) == 1
            finally:
                router.terminate()
    finally:
        thread.join(10.0)
        svc.close()


def test_a_peer_it_cannot_link_to_is_named_and_the_service_goes_on(
    router: BusOptions, caplog: pytest.LogCaptureFixture
) -> None:
    """A peer the router lists that never links here (it does not listen and does not
    link to others) is waited for up to the bound, then named in one warning."""
    conf = router.zenoh_config()
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/gossip/enabled", "false")
    caplog.set_level("WARNING", logger="liveris")
    with zenoh.open(conf) as hidden, zenoh.open(router.zenoh_config()) as me:
        settled = settle_links(me, router, max_s=0.5)
    assert isinstance(settled, Settled) and settled.connected
    assert settled.unlinked == {str(hidden.zid())}
    assert 0.5 <= settled.waited_s < 2.0
    lines = [r.getMessage() for r in caplog.records if "not linked to" in r.getMessage()]
    assert len(lines) == 1 and str(hidden.zid()) in lines[0], lines


def test_without_the_routers_list_links_are_waited_for_until_quiet() -> None:
    """A router that does not answer its admin space (zenohd's default): nothing to
    expect, so the links are waited for until none has come for SETTLE_S."""
    conf, bus = _router_without_admin_space()
    with zenoh.open(conf), zenoh.open(bus.zenoh_config()) as me:
        settled = settle_links(me, bus)
    assert settled.expected is None and settled.connected
    assert SETTLE_S <= settled.waited_s < 2.0


@pytest.mark.parametrize("config", ["liveris router", "deploy/zenoh/router.json5"])
def test_the_routers_we_ship_list_their_peers(config: str) -> None:
    """What a joining peer waits for: the router's own list of its peers, from
    ``liveris router`` and from the configuration compose's zenohd reads."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    if config == "liveris router":
        conf = BusOptions(listen=(endpoint,), mode="router", multicast_scouting=False)
        router_conf = conf.zenoh_config()
    else:
        router_conf = zenoh.Config.from_file(str(ROOT / config))
        router_conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
        router_conf.insert_json5("scouting/multicast/enabled", "false")
    bus = BusOptions(connect=(endpoint,), multicast_scouting=False)
    with (
        zenoh.open(router_conf),
        open_session(bus) as first,
        zenoh.open(bus.zenoh_config()) as second,
    ):
        assert router_peers(second, 2.0) == {str(first.zid())}


@pytest.mark.parametrize(
    "payload",
    [b'{"sessions": ["x"]}', b'{"sessions": {"a": 1}}', b'{"sessions": [1]}', b"[" * 100_000],
)
def test_a_garbage_admin_answer_is_no_list_of_peers(payload: bytes) -> None:
    """Before: an answer whose sessions were not objects raised AttributeError out of
    open, and the service exited 1. Now it is as if the router had not answered."""
    conf, bus = _router_without_admin_space()
    with zenoh.open(conf) as fake_router:
        key = f"@/{fake_router.zid()}/router"
        fake_router.declare_queryable(key, lambda q: q.reply(key, payload))
        with open_session(bus) as me:
            assert router_peers(me, 2.0) is None
            with _FirstSample("victim", bus) as svc:
                assert svc.session.info.routers_zid()


def test_only_the_routers_own_answer_lists_its_peers(router: BusOptions) -> None:
    """Any session may answer on the router's admin key: a client claiming a peer that
    does not exist (or garbage) is not the router, and is not believed."""
    client = BusOptions(connect=router.connect, mode="client", multicast_scouting=False)
    with open_session(client) as liar, open_session(router) as first:
        key = f"@/{liar.info.routers_zid()[0]}/router"
        fake = {"sessions": [{"peer": "ab" * 16, "whatami": "peer"}]}
        liar.declare_queryable(key, lambda q: q.reply(key, json.dumps(fake)))
        with zenoh.open(router.zenoh_config()) as second:
            assert router_peers(second, 2.0) == {str(first.zid())}


def test_sigterm_while_a_service_waits_for_its_router_stops_it_cleanly(tmp_path: Path) -> None:
    """Before: signal handlers came after open, which now waits up to 10 s for the
    router; a SIGTERM then killed the recorder (exit 143) with its file unfinished."""
    out = tmp_path / "flight.mcap"
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nothing listens there
    cmd = [sys.executable, "-m", "liveris", "recorder", "--out", str(out), "--connect", endpoint]
    proc = subprocess.Popen(
        [*cmd, "--no-multicast-scouting"], stderr=subprocess.PIPE, text=True, cwd=ROOT
    )
    lines: list[str] = []
    assert proc.stderr is not None
    threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True).start()
    try:
        # the handlers are in place once it says it waits
        assert until(lambda: any("waiting for" in line for line in lines), 20), lines
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    _, salvage = read_recording(out)
    assert salvage.intact, salvage.describe()
