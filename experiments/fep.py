"""The frequency-energy plot of the beam with its NES, and the Fig. 6 response's
WT ridge on it: `python experiments/fep.py [--out DIR] [--full]`."""

import sys

from _common import main

sys.exit(main("fep"))
