import sys

from liveris.apps.cli import main

sys.exit(main(["recorder", *sys.argv[1:]]))
