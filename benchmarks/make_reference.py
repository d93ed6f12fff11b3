"""Compute scipy DOP853 (rtol 1e-12) references for the check points, cached as JSON.

    python benchmarks/make_reference.py      # writes benchmarks/reference_points.json
"""

from __future__ import annotations

import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from points import check_points  # noqa: E402

from nesjax.reference import reference_solution  # noqa: E402

OUT = pathlib.Path(__file__).with_name("reference_points.json")


def main() -> None:
    cache = json.loads(OUT.read_text()) if OUT.exists() else {}
    for name, p in check_points():
        key = json.dumps(p.to_floats(), sort_keys=True)
        if key in cache:
            continue
        r = reference_solution(p, t_end=20.0)
        cache[key] = {"name": name, "params": p.to_floats(), "e_nes": r["e_nes"],
                      "input_work": r["input_work"], "seconds": r["seconds"], "nfev": r["nfev"]}
        tmp = OUT.with_suffix(".tmp")
        tmp.write_text(json.dumps(cache, indent=1))
        tmp.replace(OUT)  # atomic: an interrupted run keeps every finished point
        print(f"{name:35s} E_NES {r['e_nes']:.10f}  ({r['seconds']:.1f} s)", flush=True)


if __name__ == "__main__":
    main()
