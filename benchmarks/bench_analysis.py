"""Time of the paper's Fig. 7-9 analysis (band-split WT, two masked EMDs, Hilbert
spectra) of the Fig. 6 response, 20 001 samples.

    python benchmarks/bench_analysis.py
"""

from __future__ import annotations

import platform
import time

import numpy as np

import nesjax
from nesjax import analysis


def main() -> None:
    p = nesjax.Params()
    sol = nesjax.simulate(p, n_samples=20001)
    omega = np.asarray(nesjax.natural_frequencies(p))
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        analysis.analyze_response(sol.samples, omega)
        times.append(time.perf_counter() - t0)
    print(f"machine: {platform.machine()}, {platform.processor() or 'cpu'}; nesjax {nesjax.__version__}")
    print(f"analyze_response, 20 001 samples: best {min(times):.2f} s, median {np.median(times):.2f} s of 3")


if __name__ == "__main__":
    main()
