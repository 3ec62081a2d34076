import sys

from liveris.apps.cli import main

sys.exit(main(["ris-driver", *sys.argv[1:]]))
