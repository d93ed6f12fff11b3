"""Table 1, natural frequencies without the NES: `python experiments/table1.py [--out DIR] [--full]`."""

import sys

from _common import main

sys.exit(main("table1"))
