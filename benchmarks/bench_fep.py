"""Frequency-energy plot timings: a 150-point branch of the paper's beam with its NES
(N = 7), compile included (a fresh process, no compilation cache), and the Newton
iterations per point; the Duffing branch's accuracy against the elliptic integral.

    python benchmarks/bench_fep.py      # writes benchmarks/results_fep.md
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import textwrap

from nesjax.io import atomic_write_text

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from points import machine  # noqa: E402

CODE = """
import json, sys, time
t0 = time.perf_counter()
import numpy as np, nesjax as nj
from nesjax import fep
mode = int(sys.argv[1])
t1 = time.perf_counter()
b = fep.backbone(nj.Params().to_system(), mode=mode, energy=(1e-6, 1e2), n_points=150, max_points=150)
t2 = time.perf_counter()
print("RESULT" + json.dumps(dict(mode=mode, import_s=t1 - t0, branch_s=t2 - t1, points=int(b.point.size),
      iterations=float(b.newton_iterations.values.mean()), steps=sorted(set(b.steps_per_period.values.tolist())),
      e_max=float(b.energy.values.max()), w_end=float(b.frequency.values[-1]), stop=b.attrs["stop_reason"],
      unstable=int((~b.stable.values).sum()))))
"""


def main() -> None:
    lines = ["# Frequency-energy plots: timings", "",
             f"machine: {machine()}; command: `python benchmarks/bench_fep.py`; "
             "each branch in a fresh process with no compilation cache (compile included)", "",
             "| branch (paper's beam, N = 7) | points | time (compile included) | Newton iterations per point | "
             "steps per period | energy reached | stop |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    env = {**os.environ, "JAX_ENABLE_COMPILATION_CACHE": "false"}
    for mode in (1, 2, 3, 4):
        r = subprocess.run([sys.executable, "-c", textwrap.dedent(CODE), str(mode)], capture_output=True, text=True,
                           env=env, check=True)  # fmt: skip
        import json

        d = json.loads([ln for ln in r.stdout.splitlines() if ln.startswith("RESULT")][0][6:])
        lines.append(f"| mode {mode} | {d['points']} | {d['branch_s']:.1f} s | {d['iterations']:.2f} | "
                     f"{', '.join(map(str, d['steps']))} | {d['e_max']:.3g} | {d['stop']} |")  # fmt: skip
        print(lines[-1], flush=True)
    # accuracy: Duffing against the closed form
    import numpy as np
    import scipy.special

    import nesjax as nj
    from nesjax import fep

    duff = nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.0),
                     springs=[nj.CubicSpring(alpha=1.0, at="x")])  # fmt: skip
    b = fep.backbone(duff, mode=1, energy=(1e-3, 10.0), n_points=60)
    e, w = b["energy"].values, b["frequency"].values
    a2 = -1.0 + np.sqrt(1.0 + 4.0 * e)
    exact = np.pi * np.sqrt(1.0 + a2) / (2.0 * scipy.special.ellipk(a2 / (2.0 * (1.0 + a2))))
    lines += ["", f"Duffing x'' + x + x^3 = 0, E 1e-3 to 10: {b.point.size} points, max relative frequency error "
              f"{np.max(np.abs(w / exact - 1)):.1e} against pi sqrt(1 + A^2) / (2 K(m))"]  # fmt: skip
    text = "\n".join(lines) + "\n"
    print(text)
    atomic_write_text(HERE / "results_fep.md", text)


if __name__ == "__main__":
    main()
