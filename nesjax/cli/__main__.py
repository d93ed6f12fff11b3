"""``python -m nesjax.cli``: the command line."""

import sys

from nesjax.cli import main

sys.exit(main())
