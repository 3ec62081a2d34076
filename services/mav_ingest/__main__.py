import sys

from liveris.cli import main

sys.exit(main(["mav-ingest", *sys.argv[1:]]))
