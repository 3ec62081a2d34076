"""``python -m services.router``: a zenoh router alone (liveris.kernel.runner)."""

import sys

from liveris.kernel.runner import main
from services.router.service import SPEC

sys.exit(main(SPEC))
