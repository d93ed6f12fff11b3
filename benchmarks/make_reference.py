"""Compute scipy DOP853 (rtol 1e-12) references for the check points, cached as JSON.

    python benchmarks/make_reference.py          # benchmarks/reference_points.json
    python benchmarks/make_reference.py map 2    # benchmarks/reference_map_points.json, 2 workers
    python benchmarks/make_reference.py supports # benchmarks/reference_supports.json (t_end 5)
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


def main(which: str = "check", workers: int = 1) -> None:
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
