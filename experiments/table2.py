"""Table 2, damped frequencies with the NES: `python experiments/table2.py [--out DIR] [--full]`."""

import sys

from _common import main

sys.exit(main("table2"))
