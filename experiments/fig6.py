"""Fig. 6, response and D(t): `python experiments/fig6.py [--out DIR] [--full]`."""

import sys

from _common import main

sys.exit(main("fig6"))
