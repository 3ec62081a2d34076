import sys

from liveris.apps.cli import main

sys.exit(main(["predictor", *sys.argv[1:]]))
