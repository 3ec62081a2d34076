"""``python -m services.ris_driver``: this service alone (liveris.kernel.runner)."""

import sys

from liveris.kernel.runner import main
from services.ris_driver.service import SPEC

sys.exit(main(SPEC))
