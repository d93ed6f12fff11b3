"""Fig. 3, linear mode shapes: `python experiments/fig3.py [--out DIR] [--full]`."""

import sys

from _common import main

sys.exit(main("fig3"))
