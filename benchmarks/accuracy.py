"""E_NES error of nesjax against the scipy DOP853 (rtol 1e-12) references.

    python benchmarks/make_reference.py   # once: the references (about 3 minutes)
    python benchmarks/accuracy.py [rtol ...]
"""

from __future__ import annotations

import json
import pathlib
import sys

import numpy as np

import nesjax
from nesjax.engine import DEFAULT_RTOL

REF = pathlib.Path(__file__).with_name("reference_points.json")


def load_references():
    return [(v["name"], nesjax.Params(**v["params"]), v["e_nes"]) for v in json.loads(REF.read_text()).values()]


def main(argv):
    rtols = [float(a) for a in argv] or [DEFAULT_RTOL]
    refs = load_references()
    print(f"{'point':36s} " + " ".join(f"{'rtol ' + format(r, 'g'):>20s}" for r in rtols))
    worst = {r: 0.0 for r in rtols}
    steps = {r: [] for r in rtols}
    for name, p, ref in refs:
        cells = []
        for r in rtols:
            s = nesjax.simulate(p, rtol=r)
            err = abs(float(s.e_nes) - ref)
            worst[r] = max(worst[r], err)
            steps[r].append(int(s.n_steps))
            cells.append(f"{err:9.2e} ({int(s.n_steps):6d})")
        print(f"{name:36s} " + " ".join(f"{c:>20s}" for c in cells), flush=True)
    for r in rtols:
        print(f"rtol {r:g}: max |error| {worst[r]:.2e}, mean steps {np.mean(steps[r]):.0f}")


if __name__ == "__main__":
    main(sys.argv[1:])
