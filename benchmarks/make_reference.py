"""Compute scipy DOP853 (rtol 1e-12) references for the check points, cached as JSON.

    python benchmarks/make_reference.py          # benchmarks/reference_points.json
    python benchmarks/make_reference.py map 2    # benchmarks/reference_map_points.json, 2 workers
    python benchmarks/make_reference.py supports # benchmarks/reference_supports.json (t_end 5)
    python benchmarks/make_reference.py rough 2  # benchmarks/reference_rough_region.json
"""

from __future__ import annotations

import json
import multiprocessing
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from points import check_points, map_points, support_points  # noqa: E402

from nesjax.io import atomic_write_text  # noqa: E402
from nesjax.reference import reference_solution  # noqa: E402

SETS = {  # file, points, t_end
    "check": ("reference_points.json", check_points, 20.0),
    "map": ("reference_map_points.json", map_points, 20.0),
    "supports": ("reference_supports.json", support_points, 5.0),
}


def _one(item):
    name, p, t_end = item
    r = reference_solution(p, t_end=t_end, atol=1e-16)
    return name, p, r


# The LO + NES impulse sweep through its rough region (the response changes branch
# between impulses 1.9 and 2.1), at two tolerances: where they differ by more than
# 1e-4 the reference cannot vouch for the point (tests/test_simulate.py).
ROUGH = dict(file="reference_rough_region.json", impulses=[round(1.9 + 0.025 * i, 6) for i in range(9)], t_end=300.0,
             rtols=(1e-12, 1e-11))  # fmt: skip


def rough_system(impulse: float):
    """LO (m 1, k 1, c 0.002) + NES (mass 0.05, alpha 1, damping 0.01) under an impulse."""
    import nesjax

    return nesjax.System(structure=nesjax.Oscillator(mass=1.0, stiffness=1.0, damping=0.002),
                         nes=[nesjax.NES(mass=0.05, alpha=1.0, damping=0.01, at="x")],
                         loads=[nesjax.Impulse(impulse=impulse, at="x")])  # fmt: skip


def _rough_one(impulse):
    runs = [reference_solution(rough_system(impulse), t_end=ROUGH["t_end"], rtol=rt) for rt in ROUGH["rtols"]]
    return impulse, runs


def rough(workers: int = 1) -> None:
    out = pathlib.Path(__file__).with_name(ROUGH["file"])
    cache = json.loads(out.read_text()) if out.exists() else {}
    todo = [i for i in ROUGH["impulses"] if f"{i:.6f}" not in cache]
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        for impulse, runs in pool.imap(_rough_one, todo):
            cache[f"{impulse:.6f}"] = {"impulse": impulse, "t_end": ROUGH["t_end"],
                                      "e_nes": {f"{rt:g}": r["e_nes"] for rt, r in zip(ROUGH["rtols"], runs)},
                                      "seconds": sum(r["seconds"] for r in runs)}  # fmt: skip
            atomic_write_text(out, json.dumps(cache, indent=1, sort_keys=True))
            print(f"impulse {impulse:.4f}  E_NES " + "  ".join(f"{r['e_nes']:.10f}" for r in runs), flush=True)


def main(which: str = "check", workers: int = 1) -> None:
    if which == "rough":
        return rough(workers)
    filename, points, t_end = SETS[which]
    out = pathlib.Path(__file__).with_name(filename)
    cache = json.loads(out.read_text()) if out.exists() else {}
    todo = [(n, p, t_end) for n, p in points() if json.dumps(p.to_floats(), sort_keys=True) not in cache]
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        for name, p, r in pool.imap(_one, todo):
            key = json.dumps(p.to_floats(), sort_keys=True)
            cache[key] = {"name": name, "params": p.to_floats(), "t_end": t_end, "e_nes": r["e_nes"],
                          "input_work": r["input_work"], "seconds": r["seconds"], "nfev": r["nfev"]}
            atomic_write_text(out, json.dumps(cache, indent=1))  # an interrupted run keeps every finished point
            print(f"{name:35s} E_NES {r['e_nes']:.10f}  ({r['seconds']:.1f} s)", flush=True)


if __name__ == "__main__":
    main(*(sys.argv[1:2] or ["check"]), *(int(a) for a in sys.argv[2:3]))
