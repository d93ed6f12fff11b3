"""Fig. 5, E_NES over alpha and k: `python experiments/fig5.py [--out DIR] [--full]`."""

import sys

from _common import main

sys.exit(main("fig5"))
