"""``python -m services.predictor``: this service alone (liveris.kernel.runner)."""

import sys

from liveris.kernel.runner import main
from services.predictor.service import SPEC

sys.exit(main(SPEC))
