import sys

from liveris.apps.cli import main

sys.exit(main(["mav-ingest", *sys.argv[1:]]))
