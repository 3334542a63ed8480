"""``python -m app``: the same as ``vitatouch serve``."""

import sys

from app.cli import main

sys.exit(main(["serve", *sys.argv[1:]]))
