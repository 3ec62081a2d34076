"""``python -m liveris``: the ``liveris`` command (how the lab and ``liveris up`` start
each service as its own process)."""

import sys

try:  # the command's imports take a tenth of a second in which Ctrl-C may come
    from liveris.kernel.procs import die_with_owner

    die_with_owner()  # started by liveris up: not to outlive it (docs/deployment.md)
    from liveris.apps.cli import main
except KeyboardInterrupt:
    sys.exit(130)  # liveris.kernel.runner.EXIT_INTERRUPTED, not imported yet

sys.exit(main())
