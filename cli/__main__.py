"""``python -m cli``: the ``vitatouch`` command."""

import sys

from cli import main

sys.exit(main())
