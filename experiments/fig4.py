"""Fig. 4, E_NES over alpha and x_s: `python experiments/fig4.py [--out DIR] [--full]`."""

import sys

from _common import main

sys.exit(main("fig4"))
