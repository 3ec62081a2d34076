import sys

from liveris.cli import main

sys.exit(main(["predictor", *sys.argv[1:]]))
