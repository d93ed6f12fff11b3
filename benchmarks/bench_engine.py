"""The engine of this tree against an earlier commit, side by side.

    python benchmarks/bench_engine.py OLD_TREE [--rounds 3]

OLD_TREE: a checkout of the commit before the engine (``git worktree add ../old
<commit>``). Each round runs the same measurements in a fresh process of each tree,
alternately (old, new, old, new, ...), after compile and with each tree's own warm
compilation cache; the figures are the best of the rounds and the ratio is
new / old time (< 1.1 is the goal: no regression beyond 10 %). Measured: the
integrator's single run at the paper's point (bench_integrator's headline), a 32 x 32
map with error estimates on 1 and 2 in-process CPU devices (bench_maps'), and the
E_NES + 4-derivative gradient for 1 and 16 designs (bench_design's).
Writes benchmarks/results_engine.md.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import textwrap

from nesjax.io import atomic_write_text

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from points import machine  # noqa: E402

NEW = HERE.parent

CODE = r"""
import json, os, sys, time
import jax
devices = int(sys.argv[1])
jax.config.update("jax_num_cpu_devices", devices)
import numpy as np
import nesjax
if hasattr(nesjax, "configure"):
    nesjax.configure(compilation_cache=os.environ["BENCH_CACHE"])
from nesjax import Params

def best(f, n):
    ts = []
    for _ in range(n):
        t = time.perf_counter(); jax.block_until_ready(f()); ts.append(time.perf_counter() - t)
    return min(ts)

out = {}
if devices == 1:
    p = Params()
    run = lambda: nesjax.simulate(p).e_nes
    run()
    out["single run (ms)"] = 1e3 * best(run, 15)
    from nesjax.design import e_nes_and_grad
    for n in (1, 16):
        b = Params(alpha=np.geomspace(100, 2000, n) if n > 1 else 570.0, xs=np.linspace(-0.5, 0.5, n) if n > 1 else -0.5)
        g = lambda: e_nes_and_grad(b, check=False)[0]
        g()
        out[f"gradient, {n} design(s) (ms)"] = 1e3 * best(g, 5)
axes = {"alpha": np.geomspace(50, 2000, 32), "xs": np.linspace(-0.5, 0.5, 32)}
m = lambda: nesjax.efficiency_map(axes=axes, progress=False, chunk_size=128).e_nes.values
m()
out[f"32 x 32 map, estimates, {devices} device(s) (s)"] = best(m, 2)
print("RESULT" + json.dumps(out))
"""


def run(tree: pathlib.Path, devices: int) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree), "BENCH_CACHE": str(tree / ".bench-cache"),
           "NESJAX_CACHE_DIR": str(tree / ".bench-cache"), "JAX_COMPILATION_CACHE_DIR": str(tree / ".bench-cache")}  # fmt: skip
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(CODE), str(devices)], capture_output=True, text=True,
                       env=env, cwd=tree)  # fmt: skip
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT")]
    if r.returncode or not line:
        raise RuntimeError(f"{tree}: {r.stderr[-2000:]}")
    return json.loads(line[0][6:])


def main(argv) -> None:
    old = pathlib.Path(argv[0]).resolve()
    rounds = int(argv[argv.index("--rounds") + 1]) if "--rounds" in argv else 3
    best: dict[str, dict[str, float]] = {"old": {}, "new": {}}
    for r in range(rounds):
        for devices in (1, 2):
            for name, tree in (("old", old), ("new", NEW)):
                res = run(tree, devices)
                for k, v in res.items():
                    best[name][k] = min(best[name].get(k, float("inf")), v)
                print(f"round {r + 1}, {devices} device(s), {name}: {res}", flush=True)
    git = lambda t: subprocess.run(["git", "-C", str(t), "log", "-1", "--format=%h %s"], capture_output=True,  # noqa: E731
                                   text=True).stdout.strip()[:90]  # fmt: skip
    lines = ["# The engine against an earlier commit (side by side)", "",
             f"machine: {machine()}; command: `python benchmarks/bench_engine.py "
             f"OLD_TREE --rounds {rounds}`; best of {rounds} interleaved rounds, each in a fresh process after "
             "compile", "", f"old: `{git(old)}`", f"new: `{git(NEW)}`", "",
             "| measurement | old | new | new / old |", "|---|---|---|---|"]  # fmt: skip
    for k in best["old"]:
        o, n = best["old"][k], best["new"][k]
        lines.append(f"| {k} | {o:.3g} | {n:.3g} | {n / o:.2f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    atomic_write_text(HERE / "results_engine.md", text)


if __name__ == "__main__":
    main(sys.argv[1:])
