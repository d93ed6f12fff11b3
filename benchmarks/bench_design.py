"""Gradients and optimisation, measured: the numbers of the design issue.

    python benchmarks/bench_design.py            # about 6 minutes on 2 cores

Writes benchmarks/results_design.md and docs/figures/{optimize_paths,robust_design}.png:
1. dE_NES/d(ms, alpha, cs, xs) against central finite differences at 8 smooth points
   (fixed dt 1e-3, so the simulator is a smooth function of the design), and a rough
   point where FD does not converge;
2. the cost of the 4-parameter gradient against one forward run (same process);
3. the optimiser over (alpha, xs) against the 64 x 41 grid of the same bounds;
4. the 4-parameter optimum, checked by scipy DOP853 at rtol 1e-10;
5. a robust design over shock amplitudes against the nominal one.
"""

from __future__ import annotations

import pathlib
import sys
import time

import jax
import matplotlib
import numpy as np

matplotlib.use("Agg")

import nesjax  # noqa: E402
from nesjax import Params, simulate  # noqa: E402
from nesjax.design import (  # noqa: E402
    DESIGN,
    make_box,
    optimize,
    solve_and_grad,
    start_points,
)
from nesjax.maps import efficiency_map  # noqa: E402
from nesjax.plots import plot_off_design, plot_optimization  # noqa: E402
from nesjax.reference import reference_solution  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
SMOOTH = [dict(alpha=100.0), dict(A=20.0), dict(cs=0.5), dict(xs=0.2), dict(alpha=200.0, xs=-0.3),
          dict(alpha=1000.0, cs=0.3), dict(ms=0.02, alpha=100.0), dict(alpha=50.0, xs=0.4)]  # fmt: skip
FIXED = dict(dt=1e-3)
lines: list[str] = []


def say(text: str = "") -> None:
    print(text, flush=True)
    lines.append(text)


def batch_of(changes) -> Params:
    ps = [Params().replace(**c) for c in changes]
    return Params.tree_unflatten(None, [np.array([getattr(p, n) for p in ps]) for n in nesjax.PARAM_NAMES])


def fd(batch: Params, name: str, rel: float, **kw) -> np.ndarray:
    x = np.asarray(getattr(batch, name))
    h = rel * np.maximum(np.abs(x), 0.1)
    e = lambda v: np.asarray(simulate(batch.replace(**{name: v}), **kw).e_nes)  # noqa: E731
    if name == "xs":  # one-sided (second order) at the beam's ends
        inward = np.where(np.abs(x) + h > 0.5, -np.sign(x), 0.0)
        side = inward * (-3 * e(x) + 4 * e(x + inward * h) - e(x + 2 * inward * h)) / (2 * h)
        inner = np.clip(x, -0.5 + h, 0.5 - h)
        central = (e(inner + h) - e(inner - h)) / (2 * h)
        return np.where(inward != 0, side, central)
    return (e(x + h) - e(x - h)) / (2 * h)


def main() -> None:
    say("# Design benchmark: gradients and optimisation")
    say()
    say(f"`python benchmarks/bench_design.py` on {jax.devices()[0].device_kind}, jax {jax.__version__}.")
    say()

    # 1. finite differences
    say("## 1. Gradient against central finite differences (fixed dt 1e-3, FD step 1e-5 relative)")
    say()
    batch = batch_of(SMOOTH)
    sol, grad = solve_and_grad(batch, **FIXED)
    fds = {n: fd(batch, n, 1e-5, **FIXED) for n in DESIGN}
    say("| point | E_NES | " + " | ".join(f"dE/d{n} (forward) | rel. diff FD" for n in DESIGN) + " |")
    say("|---|---|" + "---|---|" * len(DESIGN))
    worst = 0.0
    for i, c in enumerate(SMOOTH):
        cells = []
        for n in DESIGN:
            g = float(grad[n][i])
            r = abs(g - fds[n][i]) / abs(fds[n][i])
            worst = max(worst, r)
            cells.append(f"{g:.6g} | {r:.1e}")
        label = ", ".join(f"{k}={v:g}" for k, v in c.items())
        say(f"| {label} | {float(sol.e_nes[i]):.4f} | " + " | ".join(cells) + " |")
    say()
    say(f"Worst relative difference: **{worst:.1e}** (the test bound is 1e-3). Other parameters at the paper's values.")
    say()
    paper = batch_of([{}])
    _, g_paper = solve_and_grad(paper, **FIXED)
    fd4, fd6 = fd(paper, "ms", 1e-4, **FIXED)[0], fd(paper, "ms", 1e-6, **FIXED)[0]
    say("Where E_NES is *not* smooth the gradient is local information only. At the paper's design "
        f"(alpha 570, xs -0.5) dE/dms by jvp is {float(g_paper['ms'][0]):.4g}, while FD gives "
        f"{fd4:.4g} with a 1e-4 step and {fd6:.4g} with 1e-6: E_NES jumps by a few 1e-3 within "
        "1e-4 of ms there (sensitive NES dynamics over the long free decay), the rough landscape the "
        "paper's Fig. 5 shows.")  # fmt: skip
    say()

    # 2. cost
    say("## 2. Cost of the 4-parameter gradient (after compilation; runs interleaved, best of 7, reverse mode best of 2)")
    say()
    say("| designs per call | forward run | forward mode (default) | ratio | reverse mode | ratio |")
    say("|---|---|---|---|---|---|")
    ratios = {}
    for n in (1, 4, 8, 16):
        p = Params() if n == 1 else Params().replace(alpha=np.geomspace(100, 2000, n))
        calls = {
            "run": lambda p=p: jax.block_until_ready(simulate(p).e_nes),
            "forward": lambda p=p: jax.block_until_ready(solve_and_grad(p, mode="forward")[1]["ms"]),
            "reverse": lambda p=p: jax.block_until_ready(solve_and_grad(p, mode="reverse")[1]["ms"]),
        }
        t = {k: [] for k in calls}
        for f in calls.values():
            f()
        for i in range(7):  # interleaved, so that slow phases of this shared machine hit all three
            for k, f in calls.items():
                if k == "reverse" and i >= 2:  # opt-in and slow: best of 2
                    continue
                t0 = time.perf_counter()
                f()
                t[k].append(time.perf_counter() - t0)
        t = {k: min(v) for k, v in t.items()}
        tf = t["run"]
        ratios[n] = t["forward"] / tf
        say(f"| {n} | {tf * 1e3:.0f} ms | {t['forward'] * 1e3:.0f} ms | {t['forward'] / tf:.2f}x | "
            f"{t['reverse'] * 1e3:.0f} ms | {t['reverse'] / tf:.2f}x |")  # fmt: skip
    say()

    # 3. grid vs optimiser
    say("## 3. Optimiser against the 64 x 41 grid, design (alpha, xs), alpha in [50, 2000]")
    say()
    axes = {"alpha": np.geomspace(50, 2000, 64), "xs": np.linspace(-0.5, 0.5, 41)}
    t = time.perf_counter()
    grid = efficiency_map(Params(), axes, workers=2, progress=False)
    t_grid = time.perf_counter() - t
    e = grid["e_nes"].values
    ia, ix = np.unravel_index(np.nanargmax(e), e.shape)
    t = time.perf_counter()
    res = optimize(Params(), design=("alpha", "xs"), bounds={"alpha": (50.0, 2000.0)}, progress=False)
    t_opt = time.perf_counter() - t
    best = res.params.to_floats()
    say("| | best E_NES | alpha | xs | simulations | wall time |")
    say("|---|---|---|---|---|---|")
    say(f"| grid 64 x 41 (2 processes) | {e[ia, ix]:.4f} | {axes['alpha'][ia]:.1f} | {axes['xs'][ix]:.3f} | "
        f"{e.size} | {t_grid:.0f} s |")  # fmt: skip
    say(f"| optimiser, {res.history.sizes['start']} starts x {res.history.sizes['iteration']} evaluations "
        f"(1 process) | {res.e_nes:.4f} | {best['alpha']:.1f} | {best['xs']:.3f} | {res.n_simulations} "
        f"(with gradients) | {t_opt:.0f} s |")  # fmt: skip
    say()
    say(f"Difference {res.e_nes - e[ia, ix]:+.4f} from the grid's best; simulations "
        f"{res.n_simulations / e.size:.3f} of the grid's. Counted in forward-run "
        f"equivalents (x{ratios[8]:.1f}, the gradient cost of 8 designs per call above) it is "
        f"{res.n_simulations * ratios[8] / e.size:.2f} of the grid.")  # fmt: skip
    plot_optimization(res, ROOT / "docs/figures/optimize_paths.png", map_ds=grid)
    say()

    # 4. all four
    say("## 4. All four design parameters (default bounds, starts and steps)")
    say()
    res4 = optimize(Params(), progress=False)
    b4 = res4.params.to_floats()
    ref4 = reference_solution(res4.params, rtol=1e-10, atol=1e-12)
    ref0 = reference_solution(Params(), rtol=1e-10, atol=1e-12)
    e0 = float(simulate(Params()).e_nes)
    say("| design | ms | alpha | cs | xs | E_NES (nesjax) | E_NES (scipy DOP853, rtol 1e-10) |")
    say("|---|---|---|---|---|---|---|")
    say(f"| paper | 0.04 | 570 | 0.1 | -0.5 | {e0:.4f} | {ref0['e_nes']:.4f} |")
    say(f"| optimum | {b4['ms']:.4f} | {b4['alpha']:.1f} | {b4['cs']:.3f} | {b4['xs']:.3f} | {res4.e_nes:.4f} | "
        f"{ref4['e_nes']:.4f} |")  # fmt: skip
    say()
    say(f"Gain over the paper's design: {ref4['e_nes'] - ref0['e_nes']:+.4f} (scipy values); nesjax vs scipy at "
        f"the optimum: {abs(res4.e_nes - ref4['e_nes']):.1e}. {res4.n_simulations} simulations, "
        f"{res4.wall_seconds:.0f} s. Bounds reached: "
        + (", ".join(n for n, lo, hi in zip(res4.box.names, res4.box.lower, res4.box.upper)
                     if np.isclose(b4[n], lo) or np.isclose(b4[n], hi)) or "none") + ".")  # fmt: skip
    say()

    # 5. robust
    amps = np.linspace(20.0, 120.0, 6)
    say(f"## 5. Robust design over shock amplitudes A in {amps.tolist()} (design alpha, xs)")
    say()
    box = make_box(("alpha", "xs"), {"alpha": (50.0, 2000.0)})
    starts = np.vstack([start_points(box, 8, seed=1), [[best["alpha"], best["xs"]]]])
    rr = optimize(Params(), design=("alpha", "xs"), bounds={"alpha": (50.0, 2000.0)}, objective="robust",
                  amplitudes=amps, starts=starts, progress=False)  # fmt: skip
    check = np.linspace(10.0, 140.0, 27)
    e_nom = np.asarray(simulate(res.params.replace(A=check)).e_nes)
    e_rob = np.asarray(simulate(rr.params.replace(A=check)).e_nes)
    rb = rr.params.to_floats()
    inside = (check >= amps[0]) & (check <= amps[-1])
    say("| design | alpha | xs | E_NES at A = 70 | mean over [20, 120] | worst over [20, 120] | at A = 20 | at A = 120 |")
    say("|---|---|---|---|---|---|---|---|")
    for name, p, ee in (("nominal optimum", best, e_nom), ("robust optimum", rb, e_rob)):
        at = lambda a, ee=ee: float(np.interp(a, check, ee))  # noqa: E731
        say(f"| {name} | {p['alpha']:.1f} | {p['xs']:.3f} | {at(70):.4f} | {ee[inside].mean():.4f} | "
            f"{ee[inside].min():.4f} | {at(20):.4f} | {at(120):.4f} |")  # fmt: skip
    say()
    say(f"The robust design gives up {float(np.interp(70, check, e_nom) - np.interp(70, check, e_rob)):.4f} "
        f"of E_NES at the nominal shock and gains {e_rob[inside].mean() - e_nom[inside].mean():+.4f} on the "
        f"mean and {e_rob[inside].min() - e_nom[inside].min():+.4f} on the worst case over the range "
        f"(27 amplitudes checked, 6 used by the objective). {rr.n_simulations} simulations, "
        f"{rr.wall_seconds:.0f} s.")  # fmt: skip
    plot_off_design(check, e_nom, e_rob, best, rb, amps, ROOT / "docs/figures/robust_design.png")
    (ROOT / "benchmarks/results_design.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())
