"""Fig. 7, wavelet transform: `python experiments/fig7.py [--out DIR] [--full]`."""

import sys

from _common import main

sys.exit(main("fig7"))
