"""The root of the errors a user can cause, like mcap's ``McapError``.

Only a ``LiverisError`` becomes one line on stderr and its ``exit_code`` in
``liveris.apps.cli.main``; anything else is a bug and shows as a traceback. It sits
below every layer (docs/layout.md) so that schemas, the kernel, the services and the
apps all raise the same root."""

from __future__ import annotations


class LiverisError(Exception):
    """Bad input (a setting, a file, a command line): one line, exit code 2."""

    exit_code = 2


class UsageError(LiverisError):
    """A command line or a request that cannot be carried out as given."""


class RunError(LiverisError):
    """A run that cannot go on (a full disk under the recorder): one line, exit code 1."""

    exit_code = 1
