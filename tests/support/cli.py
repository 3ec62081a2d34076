"""The ``liveris`` command run in the test's own process, as ``main`` runs it: no
interpreter to start, so that a table of command-line mistakes costs milliseconds a
row. What a process would keep to itself is undone after it: the signal handlers a
service installs, the working folder, the logging handlers; and what would change the
test process for good is not done: no niceness, no real-time priority (tests of those
run the command as a process)."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
from pathlib import Path

import pytest

from liveris.apps.cli import main
from liveris.kernel import runner

HANDLED = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)


def liveris_here(
    capfd: pytest.CaptureFixture[str], *argv: str, cwd: Path | None = None
) -> subprocess.CompletedProcess[str]:
    """``liveris ARGV`` in this process: its exit code, and its stdout and stderr at the
    file descriptors (what zenoh's Rust side prints counts too), as a process's."""
    capfd.readouterr()
    handlers = {s: signal.getsignal(s) for s in HANDLED}
    root = logging.getLogger()
    kept, level = root.handlers[:], root.level
    root.handlers = []  # the command's own logging.basicConfig, to stderr, as in a process
    cwd_before = os.getcwd()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(runner, "set_nicer", lambda steps: None)
        mp.setattr(runner, "set_rt_priority", lambda priority: None)
        try:
            if cwd is not None:
                os.chdir(cwd)
            try:
                code = main(list(argv))
            except SystemExit as exc:  # argparse refuses it while parsing
                code = exc.code if isinstance(exc.code, int) else 2
        finally:
            os.chdir(cwd_before)
            for handler in root.handlers:
                with contextlib.suppress(Exception):
                    handler.close()
            root.handlers, root.level = kept, level
            for s, h in handlers.items():
                signal.signal(s, h)
    out, err = capfd.readouterr()
    return subprocess.CompletedProcess(["liveris", *argv], code, out, err)
