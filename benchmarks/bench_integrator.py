"""Integrator benchmark: accuracy against scipy references, energy balance, speed
against scipy DOP853 of equal accuracy, compile time (fresh and cached process).

    python benchmarks/make_reference.py     # once (~3 min): DOP853 rtol 1e-12 references
    python benchmarks/bench_integrator.py
"""

from __future__ import annotations

import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from accuracy import load_references  # noqa: E402

import nesjax  # noqa: E402
from nesjax.engine import DEFAULT_RTOL  # noqa: E402
from nesjax.reference import reference_solution  # noqa: E402

TIGHT = 1e-5


def timed(fn, repeat=5):
    """(best, median) wall time of ``fn`` after one warm-up call. The best is the
    least noisy estimate of the cost on a shared machine (as ``timeit`` advises)."""
    fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times), statistics.median(times)


def accuracy_table():
    print("## E_NES error against DOP853 rtol 1e-12 (t_end 20, N 7)\n")
    print(f"| point | reference | one run (rtol {DEFAULT_RTOL:g}) | steps | textbook cubic | tight (rtol {TIGHT:g}) | steps | balance residual / W_in | default (estimate, refinement) | its estimate | rounds |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    worst = np.zeros(4)
    for name, p, ref in load_references():
        d = nesjax.simulate(p, estimate=False)
        tb = nesjax.simulate(p, cubic="textbook", estimate=False)
        t = nesjax.simulate(p, rtol=TIGHT, estimate=False)
        full = nesjax.simulate(p)
        errs = np.array([abs(float(x.e_nes) - ref) for x in (d, tb, t, full)])
        worst = np.maximum(worst, errs)
        bal = abs(float(d.energy_residual)) / float(d.input_work)
        print(f"| {name} | {ref:.8f} | {errs[0]:.1e} | {int(d.n_steps)} | {errs[1]:.1e} | {errs[2]:.1e} | {int(t.n_steps)} | {bal:.1e} | {errs[3]:.1e} | {float(full.error_estimate):.1e} | {int(full.refinements)} |", flush=True)
    print(f"\nworst: one run {worst[0]:.2e}, textbook {worst[1]:.2e}, tight {worst[2]:.2e}, default {worst[3]:.2e}\n")


def balance_textbook():
    p = nesjax.Params()
    print("## Energy balance residual |W_in - stored - E_d - E_sup| / W_in, fixed-step Newmark\n")
    print("| dt | discrete gradient | textbook |")
    print("|---|---|---|")
    for dt in (1e-3, 5e-4, 2.5e-4):
        r = [abs(float(s.energy_residual)) / float(s.input_work)
             for s in (nesjax.simulate(p, dt=dt, scheme="newmark"), nesjax.simulate(p, dt=dt, scheme="newmark", cubic="textbook"))]
        print(f"| {dt:g} | {r[0]:.1e} | {r[1]:.1e} |")
    print()


def speed():
    p = nesjax.Params()
    ref = reference_solution(p)["e_nes"]
    s = nesjax.simulate(p, estimate=False)
    err_nj = abs(float(s.e_nes) - ref)
    run_nj = lambda: float(nesjax.simulate(p, estimate=False).e_nes)  # noqa: E731
    t_nj, med_nj = timed(run_nj, repeat=15)
    full = nesjax.simulate(p)
    t_full, med_full = timed(lambda: float(nesjax.simulate(p).e_nes), repeat=15)
    print("## Speed, paper point (after compile)\n")
    print(f"nesjax one run (estimate=False): best {t_nj * 1e3:.1f} ms (median {med_nj * 1e3:.1f}) of 15, {int(s.n_steps)} steps, |error| {err_nj:.1e}")
    print(f"nesjax default (estimate and refinement where needed): best {t_full * 1e3:.1f} ms (median {med_full * 1e3:.1f}) of 15 = {t_full / t_nj:.2f} x one run, |error| {abs(float(full.e_nes) - ref):.1e}, estimate {float(full.error_estimate):.1e}, {int(full.refinements)} refinement rounds")
    chosen = matched = None
    for rtol in (1e-2, 1e-3, 1e-4, 1e-5, 1e-6):
        r = reference_solution(p, rtol=rtol, atol=rtol * 1e-3)
        err = abs(r["e_nes"] - ref)
        print(f"scipy DOP853 rtol {rtol:g}: {r['seconds'] * 1e3:.0f} ms (one run), {r['nfev']} evaluations, |error| {err:.1e}")
        if chosen is None and err <= 1e-3:
            chosen = (rtol, err)
        if matched is None and err <= err_nj:
            matched = (rtol, err)
    # Side by side: rounds of (nesjax best of 3, scipy once), so that the slow phases
    # of this shared machine hit both; the ratio is taken per round.
    print()
    for label, (rtol, err) in (("equal accuracy class (<= 1e-3)", chosen), (f"matched error (<= nesjax's {err_nj:.1e})", matched)):
        ratios, t_sp = [], []
        for _ in range(5):
            t_n = timed(run_nj, repeat=3)[0]
            t_s = reference_solution(p, rtol=rtol, atol=rtol * 1e-3)["seconds"]
            ratios.append(t_s / t_n)
            t_sp.append(t_s)
        print(f"{label}: DOP853 rtol {rtol:g} (error {err:.1e}) takes {np.median(t_sp) * 1e3:.0f} ms -> "
              f"nesjax is {np.median(ratios):.1f}x faster (median of 5 interleaved rounds; range {min(ratios):.1f}-{max(ratios):.1f}x)")
    print()


def compile_times():
    with tempfile.TemporaryDirectory() as cache:
        code = ("import time; t=time.perf_counter(); import nesjax; "
                f"nesjax.configure(compilation_cache={cache!r}); t1=time.perf_counter(); "
                "s=nesjax.simulate(estimate=False); float(s.e_nes); print(f'{t1-t:.2f} {time.perf_counter()-t1:.2f}')")
        out = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
               for _ in range(2)]
    print("## Compile\n")
    print(f"first process: import {out[0][0]} s, first simulate(estimate=False) (compile + run) {out[0][1]} s")
    print(f"second process, persistent cache: import {out[1][0]} s, first simulate(estimate=False) {out[1][1]} s\n")


class _Tee:
    """stdout that is also kept, for the results file."""

    def __init__(self, out):
        self.out, self.parts = out, []

    def write(self, text):
        self.parts.append(text)
        return self.out.write(text)

    def flush(self):
        self.out.flush()


if __name__ == "__main__":
    from points import machine

    from nesjax.io import atomic_write_text

    tee = _Tee(sys.stdout)
    sys.stdout = tee
    print(f"# Integrator\n\nmachine: {machine()}; command: `python benchmarks/bench_integrator.py`\n")
    compile_times()
    speed()
    balance_textbook()
    accuracy_table()
    sys.stdout = tee.out
    atomic_write_text(pathlib.Path(__file__).parent / "results_integrator.md", "".join(tee.parts))
