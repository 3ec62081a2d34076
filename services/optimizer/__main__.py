"""``python -m services.optimizer``: this service alone (liveris.kernel.runner)."""

import sys

from liveris.kernel.runner import main
from services.optimizer.service import SPEC

sys.exit(main(SPEC))
