"""pyHarm-os timings of the forced Duffing and the nonlinear tuned absorber, the curves of
``bench_frc.py`` (run by it in pyHarm's own environment: pyHarm-os pins jax < 0.6, so it
cannot share nesjax's; ``python -m venv ENV && ENV/bin/pip install pyHarm-os``).

    ENV/bin/python benchmarks/pyharm_curves.py CASE H DS REPEATS

prints one ``RESULT{json}`` line: points, the first run's seconds (numba compiles) and
each later run's, and the turning points of omega (its folds, located to the step).
"""
import json
import logging
import sys
import time

import numpy as np
from pyHarm.Maestro import Maestro

logging.disable(logging.CRITICAL)

def inputs(case, nh, ds):
    if case == "duffing":
        M, K, C = np.array([[1.0]]), np.array([[1.0]]), np.array([[0.05]])
        conn = {"cubic": {"type": "CubicSpring", "connect": {"sub": [0]}, "dirs": [0], "k": 1.0},
                "force": {"type": "CosinusForcing", "connect": {"sub": [0]}, "dirs": [0], "amp": 0.05}}
        lo, hi = 0.5, 2.0
    else:
        kn, cn = 0.0453, 0.013
        M = np.diag([1.0, 0.05])
        K = np.array([[1.0 + kn, -kn], [-kn, kn]])
        C = np.array([[0.002 + cn, -cn], [-cn, cn]])
        conn = {"cubic": {"type": "CubicSpring", "connect": {"sub": [0]}, "dirs": [0], "k": 1.0},
                "nes": {"type": "CubicSpring", "connect": [("sub", [0]), ("sub", [1])], "dirs": [0], "k": 0.0042},
                "force": {"type": "CosinusForcing", "connect": {"sub": [0]}, "dirs": [0], "amp": 0.11}}
        lo, hi = 0.8, 1.4
    return {"export": {"status": False},
            "analysis": {"FRF": {"study": "frf", "puls_inf": lo, "puls_sup": hi, "ds0": ds, "ds_max": ds,
                                 "ds_min": 1e-6, "verbose": False}},
            "system": {"type": "Base", "nh": nh, "nti": 64},
            "substructures": {"sub": {"type": "substructure", "ndofs": 1, "matrix": {"M": M, "K": K, "C": C}}},
            "connectors": conn}

case, nh, ds, reps = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
times = []
for _ in range(reps + 1):  # the first run compiles (numba)
    m = Maestro(inputs(case, nh, ds))
    t = time.perf_counter()
    m.operate()
    times.append(time.perf_counter() - t)
sols = m.nls["FRF"].SolList
om = np.array([s.x[-1] for s in sols])
turn = np.flatnonzero(np.diff(np.sign(np.diff(om))) != 0) + 1
print("RESULT" + json.dumps(dict(case=case, nh=nh, points=len(sols), first_s=times[0], times=times[1:],
                                 folds=[float(om[i]) for i in turn])))
