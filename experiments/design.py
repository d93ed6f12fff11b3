"""optimised NES designs (nominal, four-parameter, robust): `python experiments/design.py [--out DIR] [--full]`."""

import sys

from _common import main

sys.exit(main("design"))
