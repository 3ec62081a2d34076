import sys

from liveris.cli import main

sys.exit(main(["ris-driver", *sys.argv[1:]]))
