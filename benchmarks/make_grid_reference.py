"""DOP853 references for every point of the 16 x 16 Fig. 4 grid of ``bench_maps.py``.

alpha = geomspace(100, 2000, 16) x xs = linspace(-0.5, 0.5, 16), t_end 20, N 7, the
paper's other parameters. Each point is integrated twice with scipy's DOP853 (rtol
1e-9 / atol 1e-12 and rtol 1e-10 / atol 1e-13), in physical coordinates with the
matrices of ``benchmarks/anchors/beam.py`` (the model page's form, built without
nesjax: an independent check of nesjax's beam as well as of its integrator), piecewise
over the pulse and the free phase. A point is a reference where the two agree to
1e-5; the file records both values, so a reader can see the bracket.

    python benchmarks/make_grid_reference.py [workers]   # ~50 CPU-minutes, resumable

Writes ``benchmarks/reference_grid.json`` atomically after every point: an interrupted
run keeps what it finished and resumes from it.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import pathlib
import sys
import tempfile
import time

import numpy as np
from scipy.integrate import solve_ivp

HERE = pathlib.Path(__file__).parent
sys.path.insert(0, str(HERE / "anchors"))
import beam  # noqa: E402

OUT = HERE / "reference_grid.json"
TOLERANCES = ((1e-9, 1e-12), (1e-10, 1e-13))
AGREE = 1e-5


def grid(n_alpha: int = 16, n_xs: int = 16) -> list[tuple[float, float]]:
    """The grid's (alpha, xs) pairs, alpha major (the order of ``efficiency_map``)."""
    return [(float(a), float(x)) for a in np.geomspace(100, 2000, n_alpha) for x in np.linspace(-0.5, 0.5, n_xs)]


def e_nes(alpha: float, xs: float, rtol: float, atol: float, t_end: float = 20.0) -> dict:
    """E_NES = NES damper dissipation / input work at t_end, by DOP853."""
    p = beam.params(alpha=alpha, xs=xs)
    m = beam.build(**p)
    M, K, C, s = m["M"], m["K"], m["C"], m["s"]
    fb = m["b1"] + m["b2"]  # both edges: the same half-sine (A1 = A2, T1 = T2)
    amp, period, cs = p["A"], p["T"], p["cs"]
    n = M.size

    def rhs(t, y, on):
        q, v = y[:n], y[n : 2 * n]
        d, dv = s @ q, s @ v
        f = amp * np.sin(2 * np.pi * t / period) * on
        acc = (f * fb - C @ v - K @ q - s * (alpha * d**3 + cs * dv)) / M
        return np.concatenate([v, acc, [cs * dv * dv, f * (fb @ v)]])

    y = np.zeros(2 * n + 2)
    nfev = 0
    t0 = time.perf_counter()
    for (a, b), on in (((0.0, period / 2), 1.0), ((period / 2, t_end), 0.0)):
        sol = solve_ivp(rhs, (a, b), y, method="DOP853", rtol=rtol, atol=atol, args=(on,))
        if not sol.success:
            raise RuntimeError(f"alpha {alpha}, xs {xs}: {sol.message}")
        y, nfev = sol.y[:, -1], nfev + sol.nfev
    return {"e_nes": float(y[-2] / y[-1]), "input_work": float(y[-1]), "nfev": int(nfev),
            "seconds": time.perf_counter() - t0}


def _one(point):
    alpha, xs = point
    runs = [e_nes(alpha, xs, rtol, atol) for rtol, atol in TOLERANCES]
    return point, runs


def _write(data: dict) -> None:
    fd, tmp = tempfile.mkstemp(dir=OUT.parent, prefix=".reference_grid.")
    with os.fdopen(fd, "w") as fh:
        json.dump(data, fh, indent=1)
    os.replace(tmp, OUT)


def main(workers: int = 1) -> None:
    data = json.loads(OUT.read_text()) if OUT.exists() else {"tolerances": TOLERANCES, "agree": AGREE, "points": {}}
    done = data["points"]
    todo = [pt for pt in grid() if json.dumps(pt) not in done]
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        for (alpha, xs), runs in pool.imap_unordered(_one, todo):
            values = [r["e_nes"] for r in runs]
            done[json.dumps([alpha, xs])] = {
                "alpha": alpha, "xs": xs, "e_nes": values[-1], "e_nes_loose": values[0],
                "agree": bool(abs(values[0] - values[1]) <= AGREE), "input_work": runs[-1]["input_work"],
                "nfev": [r["nfev"] for r in runs], "seconds": sum(r["seconds"] for r in runs),
            }
            _write(data)
            print(f"{len(done):3d}/256 alpha {alpha:8.2f} xs {xs:+.4f}: E_NES {values[-1]:.9f} "
                  f"(|diff| {abs(values[0] - values[1]):.1e}, {done[json.dumps([alpha, xs])]['seconds']:.0f} s)",
                  flush=True)


def load() -> tuple[np.ndarray, np.ndarray]:
    """(E_NES reference in grid order, where the two tolerances agree); NaN where missing."""
    points = json.loads(OUT.read_text())["points"]
    ref, ok = [], []
    for pt in grid():
        entry = points.get(json.dumps(list(pt)))
        ref.append(entry["e_nes"] if entry else np.nan)
        ok.append(bool(entry and entry["agree"]))
    return np.array(ref), np.array(ok)


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:2]))
