"""Fig. 9, instantaneous frequencies: `python experiments/fig9.py [--out DIR] [--full]`."""

import sys

from _common import main

sys.exit(main("fig9"))
