"""The ``liveris`` command: its parser is the registry's (liveris.apps.registry), built
from the declarations of the services and the tools; each verb's run is its own
layer's. Failures become exit codes in one place, liveris.kernel.runner.guarded: a
LiverisError is one line (exit 2, or 1 for a run that failed), anything else a
traceback."""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence

from liveris.apps.registry import build_parser, parse_args
from liveris.kernel.runner import EXIT_INTERRUPTED, guarded

__all__ = ["build_parser", "main", "parse_args"]


def main(argv: Sequence[str] | None = None) -> int:
    try:  # building the parser imports every service: a second in which Ctrl-C comes
        args = parse_args(sys.argv[1:] if argv is None else argv)
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    func: Callable[..., int] = args.func
    return guarded(args.command, lambda: func(args), zenoh_log=getattr(args, "zenoh_log", False))


if __name__ == "__main__":
    sys.exit(main())
