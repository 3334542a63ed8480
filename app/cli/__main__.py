"""``python -m app.cli``: the ``vitatouch`` command."""

import sys

from app.cli import main

sys.exit(main())
