"""Frequency-response curve timings, each in a fresh process with no compilation
cache (compile included): the nonlinear tuned absorber of NLvib's example 2 (4
states, about 300 points) and the paper's beam with its NES under a harmonic force
at its left edge, over its first two modes.

    python benchmarks/bench_frc.py      # writes benchmarks/results_frc.md
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import tempfile
import textwrap

from nesjax.io import atomic_write_text

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from points import machine  # noqa: E402

CODE = """
import json, sys, time
t0 = time.perf_counter()
import numpy as np, nesjax as nj
case = sys.argv[1]
if case == "nltva":
    system = nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.002),
                       nes=[nj.NES(mass=0.05, alpha=0.0042, damping=0.013, linear_stiffness=0.0453, at="x")],
                       springs=[nj.CubicSpring(alpha=1.0, at="x")],
                       loads=[nj.Harmonic(amplitude=0.11, omega=1.0, at="x")])
    kw = dict(omega=(0.8, 1.4), n_points=800)
else:
    base = nj.Params().to_system()
    system = nj.System(structure=base.structure, nes=base.nes,
                       loads=[nj.Harmonic(amplitude=0.1, omega=5.0, at="x1")])
    kw = dict(omega=(5.0, 30.0), n_points=100, max_points=600, n_tol=1e-6)
t1 = time.perf_counter()
c = nj.frc.response_curve(system, **kw)
t2 = time.perf_counter()
ev = nj.frc.events(c)
print("RESULT" + json.dumps(dict(case=case, import_s=t1 - t0, curve_s=t2 - t1, points=int(c.point.size),
      stop=c.attrs["stop_reason"], steps=sorted(set(c.steps_per_period.values.tolist())),
      iterations=float(c.newton_iterations.values.mean()),
      events=[f"{k} {o:.4f}" for k, o in zip(ev["kind"].values, ev["omega"].values)],
      omega_end=float(c["omega"].values[-1]))))
"""

LABELS = {"nltva": "nonlinear tuned absorber (4 states), omega 0.8-1.4",
          "beam": "paper's beam + NES (N = 7, 18 states), force 0.1 at x1, omega 5-30"}


def run(case: str) -> dict:
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NESJAX_CACHE_DIR=cache, JAX_COMPILATION_CACHE_DIR=cache)
        r = subprocess.run([sys.executable, "-c", textwrap.dedent(CODE), case], capture_output=True, text=True,
                           env=env, timeout=1800)  # fmt: skip
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT")]
    if not line:
        raise SystemExit(f"{case} failed:\n{r.stderr[-3000:]}")
    return json.loads(line[0][6:])


def main() -> None:
    lines = ["# Frequency-response curves: timings", "",
             f"machine: {machine()}; command: `python benchmarks/bench_frc.py`; each curve in a fresh process "
             "with no compilation cache (compile included)", "",
             "| curve | points | time (compile included) | Newton iterations per point | steps per period | "
             "stop | events |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for case in ("nltva", "beam"):
        r = run(case)
        lines.append(f"| {LABELS[case]} | {r['points']} | {r['curve_s']:.1f} s | {r['iterations']:.2f} | "
                     f"{', '.join(map(str, r['steps']))} | {r['stop']} (omega {r['omega_end']:.3g}) | "
                     f"{'; '.join(r['events']) or 'none'} |")  # fmt: skip
        print(lines[-1], flush=True)
    text = "\n".join(lines) + "\n"
    print(text)
    atomic_write_text(HERE / "results_frc.md", text)


if __name__ == "__main__":
    main()
