"""``python -m liveris``: the ``liveris`` command (how the lab and ``liveris up`` start
each service as its own process)."""

import sys

from liveris.apps.cli import main

sys.exit(main())
