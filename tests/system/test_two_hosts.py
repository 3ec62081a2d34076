"""The two-host rig as compose deploys it, with a network namespace as the Pi: the
router and the recorder on this host (the ground laptop), mav-ingest, predictor,
optimizer and ris-driver in the namespace, connecting to the router over a veth link.
Needs root and iproute2 (skipped without them)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from liveris.kernel.mcap_io import read_recording
from liveris.kernel.options import BusOptions
from liveris.kernel.procs import ProcessGroup, open_session
from liveris.kernel.service import status_replies
from liveris.lab.fakes.flight_controller import FakeFlightController
from liveris.lab.fakes.ris_board import FakeRisBoard
from schemas import RisApplied, UavState, keys
from tests.support import free_port, until

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="network namespaces")


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


@pytest.fixture
def pi_namespace() -> Iterator[tuple[str, str]]:
    """(namespace, this host's address on the link to it); the namespace's loopback is
    its own, as another host's is."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("needs root and iproute2 for a network namespace")
    tag = uuid.uuid4().hex[:6]
    ns, here, there = f"lr{tag}", f"lrh{tag}", f"lrp{tag}"
    net = f"10.{200 + int(tag[:2], 16) % 50}.{int(tag[2:4], 16)}"
    try:
        _ip("netns", "add", ns)
    except (subprocess.CalledProcessError, OSError) as exc:
        pytest.skip(f"cannot make a network namespace here: {exc}")
    try:
        try:
            _ip("link", "add", here, "type", "veth", "peer", "name", there)
            _ip("link", "set", there, "netns", ns)
            _ip("addr", "add", f"{net}.1/30", "dev", here)
            _ip("link", "set", here, "up")
            _ip("netns", "exec", ns, "ip", "addr", "add", f"{net}.2/30", "dev", there)
            _ip("netns", "exec", ns, "ip", "link", "set", there, "up")
            _ip("netns", "exec", ns, "ip", "link", "set", "lo", "up")
        except (subprocess.CalledProcessError, OSError) as exc:  # a container without veth
            pytest.skip(f"cannot link a network namespace here: {exc}")
        yield ns, f"{net}.1"
    finally:
        subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)
        subprocess.run(["ip", "link", "del", here], capture_output=True, timeout=10)


def test_a_recorder_on_the_ground_records_the_pi_services(
    tmp_path: Path, pi_namespace: tuple[str, str]
) -> None:
    """A zenoh router never forwards between two peers: with every peer listening on
    loopback alone, the recorder on the laptop recorded nothing from the Pi's services.
    A peer given a router on another host listens on its address towards it too, and
    is linked to the recorder before its first sample."""
    ns, host_ip = pi_namespace
    port = free_port()
    namespace = f"two{uuid.uuid4().hex[:6]}"
    pi = ["--connect", f"tcp/{host_ip}:{port}", "--namespace", namespace]
    ground = ["--connect", f"tcp/127.0.0.1:{port}", "--namespace", namespace]
    out = tmp_path / "flight.mcap"
    with (
        FakeFlightController() as fc,
        FakeRisBoard(model_wire_time=False) as board,
        ProcessGroup(tmp_path / "logs") as group,
    ):
        group.start(
            "router", "router", "--listen", f"tcp/0.0.0.0:{port}", "--no-multicast-scouting"
        )
        on_pi = ["ip", "netns", "exec", ns]
        recorder = group.start("recorder", "recorder", "--out", str(out), *ground)
        bus = BusOptions(
            connect=(f"tcp/127.0.0.1:{port}",),
            mode="client",
            namespace=namespace,
            multicast_scouting=False,
        )
        me = open_session(bus)
        try:
            # The recorder on the router first, as before a flight: each Pi service
            # then links to it before its first sample.
            assert group.wait_up(me, bus, ["recorder"]) is None, group.log_tails(15)
            group.start(
                "ris-driver",
                "ris-driver",
                "--device",
                board.device,
                "--fallback",
                "off",
                *pi,
                wrapper=on_pi,
            )
            group.start("optimizer", "optimizer", "--scenario", "ii", *pi, wrapper=on_pi)
            group.start("predictor", "predictor", *pi, wrapper=on_pi)
            group.start("mav-ingest", "mav-ingest", "--device", fc.device, *pi, wrapper=on_pi)

            def configs() -> int:
                return sum(1 for _, h in board.log.latched if h != "0" * 30)

            def recorded_states() -> int:  # the recorder's own count, from its status
                st = status_replies(me, bus, 2.0, "recorder").one.get("recorder", {})
                return st.get("topics", {}).get(keys.UAV_STATE, 0)

            assert until(lambda: configs() >= 50, 40), group.log_tails(15)
            assert until(lambda: recorded_states() >= 50, 20), group.log_tails(15)
        finally:
            me.close()
        group.stop(only=[recorder])  # SIGTERM: the file is finished
    messages, salvage = read_recording(out)
    topics = {m.topic for m in messages}
    wanted = {keys.UAV_STATE, keys.RIS_POSE_PRED, keys.RIS_CONFIG, keys.RIS_APPLIED}
    assert wanted <= topics, (topics, salvage.describe())
    seqs = [UavState.decode(m.payload).seq for m in messages if m.topic == keys.UAV_STATE]
    assert len(seqs) >= 50
    # Every state from mav-ingest's first (seq 1): a peer waits, before it publishes,
    # until it is linked to the router's peers. Before, the first recorded was seq 1, 6
    # or 19: a router never forwards between peers, and the link came up to 0.4 s late.
    assert seqs == list(range(1, 1 + len(seqs))), seqs[:5]
    # and the board's first pattern (the fallback, latched before any config)
    applied = [RisApplied.decode(m.payload) for m in messages if m.topic == keys.RIS_APPLIED]
    assert [a.hex for a in applied] == [h for _, h in board.log.latched][: len(applied)]


def test_a_peer_listens_towards_a_router_on_another_host_and_on_loopback() -> None:
    from liveris.kernel.options import PEER_LISTEN_DEFAULT, peer_listen_default

    assert peer_listen_default([]) == PEER_LISTEN_DEFAULT
    assert peer_listen_default(["tcp/127.0.0.1:7447", "tcp/[::1]:7447"]) == PEER_LISTEN_DEFAULT
    # an unresolvable host: loopback alone, said in the log, no exception
    assert peer_listen_default(["tcp/no-such-host.invalid:7447"]) == PEER_LISTEN_DEFAULT
    assert peer_listen_default(["serial//dev/ttyUSB0"]) == PEER_LISTEN_DEFAULT
    # a router on another host by any IP protocol: this host's address towards it too
    # (192.0.2.1 is a documentation address: routed by default, never answered)
    for proto in ("tcp", "tls", "quic", "ws"):
        listen = peer_listen_default([f"{proto}/192.0.2.1:7447"])
        if len(listen) == 1:
            pytest.skip("no route to a non-loopback address on this machine")
        assert listen[0] == PEER_LISTEN_DEFAULT[0] and listen[1].startswith("tcp/"), listen


def test_no_listener_where_the_router_is_this_host_or_needs_a_scope() -> None:
    """A router named by this host's own address, or an IPv4-mapped loopback, made a
    peer listen on that address too; a link-local router's address lost its scope and
    zenoh refused to start ("Invalid argument")."""
    import socket

    from liveris.kernel.options import PEER_LISTEN_DEFAULT, peer_listen_default

    assert peer_listen_default(["tcp/[::ffff:127.0.0.1]:7447"]) == PEER_LISTEN_DEFAULT
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.connect(("192.0.2.1", 7447))
            own = probe.getsockname()[0]
    except OSError:
        pytest.skip("no route to a non-loopback address on this machine")
    assert peer_listen_default([f"tcp/{own}:7447"]) == PEER_LISTEN_DEFAULT
    assert peer_listen_default(["tcp/[fe80::1%lo]:7447"]) == PEER_LISTEN_DEFAULT
