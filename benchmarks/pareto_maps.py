"""Cost against honesty of ``efficiency_map`` on the 16 x 16 reference grid, over the
controller tolerance: for each rtol, the map at the defaults otherwise (the companion at
twice the step, refinement, flags) and its one pass (``estimate=False``), against the
DOP853 reference of all 256 points (``benchmarks/reference_grid.json``), timed side by
side with the fixed-schedule anchor in one process (interleaved rounds, medians).

    python benchmarks/pareto_maps.py      # writes benchmarks/results_pareto.md (~10 min)

Columns: seconds (and x the anchor's time), points off by more than 1e-3 without a
flag, flagged, refined, worst unflagged error, the estimate's honesty (true <= 2 x
estimate) and tightness (median and 90th percentile of true / estimate). A second
table varies the rule's honesty factor (``nesjax.Refinement(honesty=...)``, the
error bound as a multiple of the estimate) at a few tolerances.
"""

from __future__ import annotations

import pathlib
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import nesjax  # noqa: E402
from nesjax.io import atomic_write_text  # noqa: E402

HERE = pathlib.Path(__file__).parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE / "anchors"))
import fixed_schedule  # noqa: E402
import make_grid_reference  # noqa: E402
from points import machine  # noqa: E402

RTOLS = (1.5e-3, 2e-3, 3e-3, 4.5e-3, 6e-3)
HONESTY_ROWS = ((6e-3, 1.0), (6e-3, 1.5), (1e-2, 1.0), (1e-2, 2.0))  # (rtol, honesty) beside the default 2
ROUNDS = 3
AXES = {"alpha": np.geomspace(100, 2000, 16), "xs": np.linspace(-0.5, 0.5, 16)}


def main() -> None:
    nesjax.configure(cpu_devices=1)
    ref, agree = make_grid_reference.load()
    fa, fx = fixed_schedule.grid(16, 16)
    f_fixed, _ = fixed_schedule.make_runner(fixed_schedule.BEST, fa, fx, unroll=4)
    runs = {("fixed", 0): lambda: jax.block_until_ready(f_fixed(fa))}
    for rtol in RTOLS:
        runs[("map", rtol)] = lambda r=rtol: nesjax.efficiency_map(axes=AXES, rtol=r, progress=False)
        runs[("pass", rtol)] = lambda r=rtol: nesjax.efficiency_map(axes=AXES, rtol=r, estimate=False, progress=False)
    for rtol, h in HONESTY_ROWS:
        runs[("rule", rtol, h)] = lambda r=rtol, h=h: nesjax.efficiency_map(
            axes=AXES, rtol=r, refine=nesjax.Refinement(honesty=h), progress=False)
    out = {k: fn() for k, fn in runs.items()}  # compile
    times = {k: [] for k in runs}
    for _ in range(ROUNDS):
        for k, fn in runs.items():
            t0 = time.perf_counter()
            out[k] = fn()
            times[k].append(time.perf_counter() - t0)
    med = {k: float(np.median(v)) for k, v in times.items()}
    anchor = med[("fixed", 0)]
    lines = ["# Cost against honesty over the tolerance (16 x 16 reference grid)", "",
             f"Machine: {machine()}, 1 CPU device; jax {jax.__version__}. Command: "
             "`python benchmarks/pareto_maps.py`. Medians of 3 interleaved rounds after compile; the "
             f"fixed-schedule anchor (anchors/fixed_schedule.py) took {anchor:.3f} s in the same process. "
             f"Reference: DOP853 at rtol 1e-9 and 1e-10 ({int(agree.sum())} of 256 agree to 1e-5).", "",
             "| rtol | map s (x anchor) | one pass s (x anchor) | unflagged > 1e-3 | flagged | refined | "
             "worst unflagged | honest | true / estimate: median, p90 | one pass: points > 1e-3, max error |",
             "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for rtol in RTOLS:
        ds, one = out[("map", rtol)], out[("pass", rtol)]
        e, st, est = ds.e_nes.values.ravel(), ds.status.values.ravel(), ds.error_estimate.values.ravel()
        err = np.abs(e - ref)
        e1 = np.abs(one.e_nes.values.ravel() - ref)
        ratio = err / est
        lines.append(
            f"| {rtol:g} | {med[('map', rtol)]:.2f} ({med[('map', rtol)] / anchor:.1f}) | "
            f"{med[('pass', rtol)]:.2f} ({med[('pass', rtol)] / anchor:.1f}) | "
            f"{int(np.sum((err > 1e-3) & (st == 0)))} | {int(np.sum(st != 0))} | {ds.attrs['n_refined']} | "
            f"{err[st == 0].max():.1e} | {100 * np.mean(err <= 2 * est):.0f} % | "
            f"{np.median(ratio):.2f}, {np.percentile(ratio, 90):.2f} | {int(np.sum(e1 > 1e-3))}, {e1.max():.1e} |")
    lines += ["", "The rule's honesty factor (`refine=nesjax.Refinement(honesty=h)`: a point is vouched for when h "
              "x its estimate is within the accuracy; the default is 2):", "",
              "| rtol | honesty | map s (x anchor) | unflagged > 1e-3 | flagged | refined | worst unflagged |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
    for rtol, h in HONESTY_ROWS:
        ds = out[("rule", rtol, h)]
        e, st = ds.e_nes.values.ravel(), ds.status.values.ravel()
        err, t = np.abs(e - ref), med[("rule", rtol, h)]
        lines.append(f"| {rtol:g} | {h:g} | {t:.2f} ({t / anchor:.1f}) | {int(np.sum((err > 1e-3) & (st == 0)))} | "
                     f"{int(np.sum(st != 0))} | {ds.attrs['n_refined']} | {err[st == 0].max():.1e} |")
    text = "\n".join(lines) + "\n"
    print(text)
    atomic_write_text(HERE / "results_pareto.md", text)


if __name__ == "__main__":
    main()
