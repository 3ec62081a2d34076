"""What the tests share: isolated in-process Zenoh buses on loopback, services run in
threads, waits with deadlines, the repository's paths. Fixtures are in conftest.py."""

from __future__ import annotations

import contextlib
import subprocess
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import zenoh

from liveris.kernel.options import BusOptions
from liveris.kernel.procs import free_port
from liveris.kernel.service import Service, wait_alive

ROOT = Path(__file__).resolve().parents[2]
# The read-only lab data beside the repository (skipped where it is not)
SHARED = ROOT.parent / "shared"

__all__ = [
    "ROOT",
    "SHARED",
    "Bus",
    "connected",
    "fill",
    "free_port",
    "running",
    "small_tmpfs",
    "until",
]


# zenoh-python runs each default (indirect) callback in a non-daemon thread of this name.
ZENOH_CALLBACK_THREAD = "pyo3-closure"


def zenoh_callback_threads() -> set[threading.Thread]:
    return {t for t in threading.enumerate() if ZENOH_CALLBACK_THREAD in t.name}


class Bus:
    """An in-process Zenoh router on a free loopback port (the test's own session), and
    options for services that join it as clients.

    Clients, not peers: peers that meet here link to each other directly as well, and
    every test would run on a mesh that forms while it publishes (a pose the optimizer
    got and the test's subscriber did not, once in two full runs under load). Clients
    have one route, through this router; peers meeting at a router are what the
    end-to-end test runs. Multicast scouting is off and every test has its own
    namespace, so tests never see each other or anything else.
    """

    def __init__(self) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.namespace = f"test{uuid.uuid4().hex[:8]}"
        self.options = BusOptions(
            connect=(self.endpoint,),
            mode="client",
            namespace=self.namespace,
            multicast_scouting=False,
        )
        hub = BusOptions(
            listen=(self.endpoint,),
            mode="router",
            namespace=self.namespace,
            multicast_scouting=False,
        )
        self.session = zenoh.open(hub.zenoh_config())
        self._subs: list[Any] = []
        _BUSES[self.namespace] = self

    def key(self, key: str) -> str:
        return f"{self.namespace}/{key}"

    def put(self, key: str, payload: bytes | str) -> None:
        """Every sample a test puts arrives: with zenoh's default (DROP), a large one and
        the samples queued behind it were shed when the machine was busy (a recorder test
        saw 13 of 16, an echo test 2 of 5)."""
        self.session.put(self.key(key), payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def collect(self, key: str) -> list[tuple[int, bytes]]:
        """Start collecting (t_rx_ns, payload) of a key; the list fills in the background."""
        got: list[tuple[int, bytes]] = []
        sub = self.session.declare_subscriber(
            self.key(key), lambda s: got.append((time.time_ns(), s.payload.to_bytes()))
        )
        self._subs.append(sub)
        return got

    def close(self) -> None:
        _BUSES.pop(self.namespace, None)
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        self.session.close()


# Every open Bus by namespace, for running() to find the one a service is on.
_BUSES: dict[str, Bus] = {}


@contextlib.contextmanager
def running(service: Service) -> Iterator[Service]:
    """Open the service and run its loop in a thread; close and join on exit.

    On a test's bus, returns once the bus sees the service's liveliness token, so its
    subscriptions are in place: a sample put before then could have been dropped."""
    service.open()
    bus = _BUSES.get(service.bus.namespace)
    own_session = service._session is not None  # a Chain has none of its own
    if bus is not None and own_session and wait_alive(bus.session, bus.options, [service.name], 5):
        service.close()  # a failed test must not leave its session's threads behind
        raise AssertionError(f"{service.name}: its liveliness token never reached the bus")
    errors: list[BaseException] = []

    def target() -> None:
        try:
            service.run()  # type: ignore[attr-defined]
        except BaseException as exc:  # surfaced in the test, not lost in the thread
            errors.append(exc)

    thread = threading.Thread(target=target, name=service.name, daemon=True)
    thread.start()
    try:
        yield service
    finally:
        service.close()
        thread.join(timeout=5)
    assert not thread.is_alive(), f"{service.name} did not stop"
    if errors:
        raise errors[0]


def until(predicate: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    """Wait for a condition with a deadline (polling an event source, not a sleep)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


@contextlib.contextmanager
def small_tmpfs(
    path: Path, size: str, inodes: int | None = None, read_only: bool = False
) -> Iterator[Path]:
    """A file system of ``size`` ("256k") mounted at ``path``: a disk that really fills
    up (ENOSPC), as root; the test is skipped elsewhere. ``inodes``: at most that many
    files and folders, its root included; ``read_only``: mounted so (EROFS)."""
    import pytest

    path.mkdir()
    options = f"size={size}" + (f",nr_inodes={inodes}" if inodes else "")
    options += ",ro" if read_only else ""
    try:
        subprocess.run(
            ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)],
            check=True,
            capture_output=True,
        )
    except (OSError, subprocess.CalledProcessError) as exc:
        pytest.skip(f"cannot mount a tmpfs here: {exc}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def fill(disk: Path) -> Path:
    """Fill a file system to its last byte; returns the file that does it (remove it to
    free the space)."""
    filler = disk / "filler"
    with open(filler, "wb", buffering=0) as f:
        with contextlib.suppress(OSError):  # ENOSPC: full
            while True:
                f.write(b"\0" * 4096)
        with contextlib.suppress(OSError):  # the last page's remainder
            while True:
                f.write(b"\0")
    return filler


def connected(
    bus: Bus, key: str, payload_fn: Callable[[], bytes], got: list, timeout_s: float = 5.0
) -> bool:
    """Publish until the first sample comes through: the route is then established."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        bus.put(key, payload_fn())
        if until(lambda: len(got) > 0, 0.05):
            return True
    return False
