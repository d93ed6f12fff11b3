"""Start-up: the first simulate, map chunk and gradient of a fresh Python process
after ``import nesjax; nesjax.configure()``, with an empty compilation cache (cold) and
with the cache a cold run filled (warm); best of 3 fresh processes each. The import is
split into JAX's own (``import jax``) and nesjax's on top of it. Optionally the test
suite's time, run twice with one fresh $HOME (the second run finds what the first left
in the user's compilation cache, as every later run on a machine, from any clone,
does); without ``--suite`` the file keeps the suite figures of the last run with it.

    python benchmarks/bench_startup.py [--suite]   # writes results_startup.md
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import tempfile
import textwrap
import time

from nesjax.io import atomic_write_text

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from points import machine  # noqa: E402

ROOT = HERE.parent
REPEATS = 3  # fresh processes per figure; the best is reported

CODE = """
import json, sys, time
t = time.perf_counter()
import jax, numpy as np
t0 = time.perf_counter()
import nesjax as nj
t1 = time.perf_counter()
nj.configure(compilation_cache=sys.argv[2])
what = sys.argv[1]
if what == "simulate":
    jax.block_until_ready(nj.simulate().e_nes)
elif what == "map":
    nj.efficiency_map(axes={"alpha": np.geomspace(100, 2000, 4), "xs": np.linspace(-0.5, 0.5, 4)}, progress=False)
elif what == "gradient":
    nj.e_nes_and_grad(nj.Params())
else:
    nj.e_nes_and_grad(nj.Params(), wrt=("k1",))
t2 = time.perf_counter()
print("RESULT" + json.dumps({"jax": t0 - t, "import": t1 - t0, "first": t2 - t1}))
"""


def first_call(what: str, cache: str) -> dict:
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(CODE), what, cache], capture_output=True, text=True,
                       check=True, cwd=ROOT)  # fmt: skip
    return json.loads([ln for ln in r.stdout.splitlines() if ln.startswith("RESULT")][0][6:])


def suite(tree: pathlib.Path, home: str) -> tuple[float, str]:
    """One run of a tree's whole test suite with ``home`` as $HOME (the user cache)."""
    env = {**os.environ, "HOME": home, "PYTHONPATH": str(tree)}  # subprocesses (CLI, kernels) import this tree
    env.pop("NESJAX_CACHE_DIR", None)
    env.pop("XDG_CACHE_HOME", None)
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider"], cwd=tree, env=env,
                       capture_output=True, text=True)  # fmt: skip
    seconds = time.perf_counter() - t
    tail = r.stdout.strip().splitlines()[-1] if r.stdout.strip() else r.stderr[-200:]
    return seconds, tail


def main(argv) -> None:
    lines = ["# Start-up and compile", "",
             f"machine: {machine()}; command: `python benchmarks/bench_startup.py"
             f"{' --suite' if '--suite' in argv else ''}` (the test-suite table: with `--suite`); each figure the "
             f"best of {REPEATS} fresh processes, the cold ones each with an empty cache", "",
             "| first call | `import jax` | `import nesjax` after it | cold (empty cache) | warm (cache filled) |",
             "|---|---|---|---|---|"]  # fmt: skip
    for what in ("simulate", "map", "gradient", "gradient_jvp"):
        cold, warm = [], []
        for _ in range(REPEATS):
            with tempfile.TemporaryDirectory() as cache:
                cold.append(first_call(what, cache))
                warm.append(first_call(what, cache))
        best = lambda runs, key: min(r[key] for r in runs)  # noqa: E731
        label = {"simulate": "`simulate()` (the paper's point; estimate and refinement)",
                 "map": "`efficiency_map` of 16 points (estimate and refinement)",
                 "gradient": "`e_nes_and_grad(Params())` (4 derivatives)",
                 "gradient_jvp": "`e_nes_and_grad(Params(), wrt=(\"k1\",))` (jvp through the loop)"}[what]  # fmt: skip
        lines.append(f"| {label} | {best(cold + warm, 'jax'):.2f} s | {best(cold + warm, 'import'):.2f} s | "
                     f"{best(cold, 'first'):.2f} s | {best(warm, 'first'):.2f} s |")
        print(lines[-1], flush=True)
    if "--suite" in argv:
        lines += ["", "| test suite | first run (empty user cache, a fresh machine) | second run | result |",
                  "|---|---|---|---|"]  # fmt: skip
        with tempfile.TemporaryDirectory() as home:  # a fresh user cache, kept for the rerun
            first, tail = suite(ROOT, home)
            second, tail2 = suite(ROOT, home)
        lines.append(f"| `python -m pytest` | {first:.0f} s | {second:.0f} s | {tail} / {tail2} |")
        print(lines[-1], flush=True)
    elif (HERE / "results_startup.md").exists():  # the last suite figures stay until rerun
        old = (HERE / "results_startup.md").read_text().splitlines()
        kept = [ln for ln in old if ln.startswith("| test suite") or ln.startswith("| `python -m pytest`")]
        if len(kept) == 2:
            lines += ["", kept[0], "|---|---|---|---|", kept[1]]
    text = "\n".join(lines) + "\n"
    print(text)
    atomic_write_text(HERE / "results_startup.md", text)


if __name__ == "__main__":
    main(sys.argv[1:])
