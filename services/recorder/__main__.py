"""``python -m services.recorder``: this service alone (liveris.kernel.runner)."""

import sys

from liveris.kernel.runner import main
from services.recorder.service import SPEC

sys.exit(main(SPEC))
