"""``python -m services.mav_ingest``: this service alone (liveris.kernel.runner)."""

import sys

from liveris.kernel.runner import main
from services.mav_ingest.service import SPEC

sys.exit(main(SPEC))
