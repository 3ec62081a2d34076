"""``python -m services.view``: this service alone (liveris.kernel.runner)."""

import sys

from liveris.kernel.runner import main
from services.view.service import SPEC

sys.exit(main(SPEC))
