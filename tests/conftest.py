"""pytest fixtures; the helpers themselves are in tests/support."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator

import pytest

from tests.support import Bus, until, zenoh_callback_threads


@pytest.fixture(autouse=True)
def no_zenoh_callback_thread_left() -> Iterator[None]:
    """A zenoh callback thread still running after a test means a session was never
    closed; pytest would then hang at exit, after every test had passed."""
    before = zenoh_callback_threads()
    yield
    left = lambda: zenoh_callback_threads() - before  # noqa: E731
    assert until(lambda: not left(), 2.0), (
        f"{len(left())} zenoh callback thread(s) still running: a session was not closed"
    )


def pytest_unconfigure(config: pytest.Config) -> None:
    """After the report: exit rather than wait forever on a leaked callback thread (the
    test that leaked it has already failed above)."""
    if zenoh_callback_threads():
        print("zenoh callback threads still running: exiting without joining them")
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(1)


@pytest.fixture
def bus() -> Iterator[Bus]:
    b = Bus()
    yield b
    b.close()
