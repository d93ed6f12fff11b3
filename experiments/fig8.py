"""Fig. 8, IMFs (masked EMD): `python experiments/fig8.py [--out DIR] [--full]`."""

import sys

from _common import main

sys.exit(main("fig8"))
