"""Failures that end a command other than bad input: one line on stderr, exit code 1.

Apart from ``liveris.cli`` on purpose: run as ``python -m liveris.cli`` the CLI is the
module ``__main__``, and a service importing ``liveris.cli`` would raise a class of a
second copy that ``main`` does not catch."""

from __future__ import annotations


class RunError(Exception):
    """A run that cannot go on (a full disk under the recorder); the text is one line."""
