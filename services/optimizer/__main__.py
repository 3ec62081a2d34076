import sys

from liveris.cli import main

sys.exit(main(["optimizer", *sys.argv[1:]]))
