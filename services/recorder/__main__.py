import sys

from liveris.cli import main

sys.exit(main(["recorder", *sys.argv[1:]]))
