import sys

from liveris.apps.cli import main

sys.exit(main(["optimizer", *sys.argv[1:]]))
