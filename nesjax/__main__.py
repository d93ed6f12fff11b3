"""``python -m nesjax ...``: the ``nesjax`` command."""

import sys

from nesjax.cli import main

sys.exit(main())
