"""Map throughput, side by side: nesjax.efficiency_map against (a) a Python loop of
scipy DOP853 runs and (b) a plain fixed-step Newmark ``lax.scan`` vmapped over the same
points, each at the setting that reaches |E_NES error| <= 1e-3 on the check points;
then cost growth (1e3 and 1e4 points: time and peak memory).

    python benchmarks/bench_maps.py            # writes benchmarks/results_maps.md
    python benchmarks/bench_maps.py --quick    # smaller grids, no 1e4-point run
"""

from __future__ import annotations

import json
import os
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import nesjax
from nesjax import Params, efficiency_map
from nesjax.io import atomic_write_text
from nesjax.model import assemble

sys.path.insert(0, str(pathlib.Path(__file__).parent))
import bench_map_memory  # noqa: E402  (the large-map measurement, one fresh process per size)

HERE = pathlib.Path(__file__).parent
OUT = HERE / "results_maps.md"
QUICK = "--quick" in sys.argv
LINES: list[str] = []


def say(line: str = "") -> None:
    print(line, flush=True)
    LINES.append(line)


def reference_points():
    pts, ref = [], []
    for name in ("reference_points.json", "reference_map_points.json"):
        for entry in json.loads((HERE / name).read_text()).values():
            pts.append(entry["params"])
            ref.append(entry["e_nes"])
    return Params(**{k: np.array([p[k] for p in pts]) for k in pts[0]}), np.array(ref)


# ---- (b) the plain baseline: fixed-step Newmark (average acceleration), dense, scan ----
def plain_newmark_e_nes(p: Params, dt: float, n_steps: int):
    m = assemble(p, 7)
    M, K, s, b1, b2 = m.M, m.K, m.s, m.b1, m.b2
    C = m.C + p.cs * jnp.outer(s, s)
    Sinv = jnp.linalg.inv(M + 0.5 * dt * C + 0.25 * dt**2 * K)
    Ss = Sinv @ s
    f = lambda t: nesjax.model.half_sine(t, p.A1, p.T1) * b1 + nesjax.model.half_sine(t, p.A2, p.T2) * b2  # noqa: E731

    def step(carry, k):
        q, v, a, work, e_d = carry
        t1 = (k + 1) * dt
        qp, vp = q + dt * v + 0.25 * dt**2 * a, v + 0.5 * dt * a
        rhs = f(t1) - C @ vp - K @ qp
        a1 = Sinv @ rhs
        for _ in range(3):  # Newton on the cubic, rank-one (Sherman-Morrison) update
            d = s @ (qp + 0.25 * dt**2 * a1)
            g = p.alpha * d**3
            kk = 0.25 * dt**2 * 3 * p.alpha * d**2
            r = Sinv @ (rhs - g * s) - a1
            a1 = a1 + r - Ss * (kk * (s @ r)) / (1 + kk * (s @ Ss))
        q1, v1 = qp + 0.25 * dt**2 * a1, vp + 0.5 * dt * a1
        work = work + 0.5 * (f(k * dt) + f(t1)) @ (q1 - q)
        e_d = e_d + p.cs * (0.5 * (s @ v + s @ v1)) ** 2 * dt
        return (q1, v1, a1, work, e_d), None

    z = jnp.zeros(M.shape[0])
    (q, v, a, work, e_d), _ = jax.lax.scan(step, (z, z, z, 0.0, 0.0), jnp.arange(n_steps))
    return e_d / work


def plain_map(points: Params, dt: float) -> np.ndarray:
    n = int(round(20.0 / dt))
    fn = jax.jit(jax.vmap(lambda p: plain_newmark_e_nes(p, dt, n)))
    return np.asarray(fn(points))


def grid(n_alpha: int, n_xs: int) -> Params:
    from nesjax.maps import grid_points

    axes = {"alpha": np.geomspace(50, 2000, n_alpha), "xs": np.linspace(-0.5, 0.5, n_xs)}
    return grid_points(Params(), axes)[1]


def timed(fn, *args, repeat: int = 1):
    best = np.inf
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn(*args)
        best = min(best, time.perf_counter() - t0)
    return out, best


def main() -> None:
    import platform

    nesjax.configure()  # worker processes reuse the parent's compiled programs
    say("# Map throughput (t_end = 20, N = 7)")
    say()
    say(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
        f"jax {jax.__version__}, nesjax {nesjax.__version__}; command: `python benchmarks/bench_maps.py`")
    say()
    refp, ref = reference_points()
    say(f"## Accuracy at the {ref.size} reference points (DOP853 rtol 1e-12)")
    say()
    ds = efficiency_map(refp, progress=False, chunk_size=64)
    err = np.abs(ds.e_nes.values - ref)
    est = ds.error_estimate.values
    say(f"nesjax default (rtol {ds.attrs['rtol']}): max |error| {err.max():.2e}, median {np.median(err):.1e}; "
        f"error estimate honest (true <= 2 x estimate) at {100 * np.mean(err <= 2 * est):.0f} % "
        f"of points, flagged above 1e-3: {int(np.sum(est > 1e-3))}")
    for dt in (2e-4, 1e-4, 5e-5):
        sub = jax.tree_util.tree_map(lambda a: a[:16], refp)
        e_plain = plain_map(sub, dt)
        say(f"plain scan dt {dt:g}: max |error| {np.max(np.abs(e_plain - ref[:16])):.2e} on the 16 check points")
    say()

    say("## Throughput, side by side")
    say()
    n_alpha, n_xs = (8, 8) if QUICK else (32, 32)
    chunk = 32 if QUICK else 128
    pts = grid(n_alpha, n_xs)
    n = n_alpha * n_xs
    axes = {"alpha": np.geomspace(50, 2000, n_alpha), "xs": np.linspace(-0.5, 0.5, n_xs)}
    efficiency_map(axes=axes, progress=False, chunk_size=chunk)  # compile (and fill the persistent cache)
    rows = []
    for workers in (1, 2):
        d, sec = timed(lambda w=workers: efficiency_map(axes=axes, progress=False, chunk_size=chunk, workers=w))
        rows.append((f"nesjax efficiency_map, {workers} process(es), with error estimate", n / sec,
                     float(np.mean(d.n_steps)), d.attrs["lane_efficiency"], d.attrs["lane_efficiency_unsorted"]))
    d, sec = timed(lambda: efficiency_map(axes=axes, progress=False, chunk_size=chunk, estimate=False))
    rows.append(("nesjax efficiency_map, 1 process, no estimate (natural order)", n / sec, float(np.mean(d.n_steps)),
                 d.attrs["lane_efficiency"], d.attrs["lane_efficiency_unsorted"]))
    nesjax_steps = float(np.mean(d.n_steps))
    nesjax_single = n / sec
    # (b) plain scan at the dt that reaches 1e-3 (see above): time it on a subset
    m = 32 if QUICK else 64
    sub = jax.tree_util.tree_map(lambda a: a[:m], pts)
    for dt in (2e-4, 1e-4, 5e-5):
        plain_map(sub, dt)  # compile
        _, sec = timed(plain_map, sub, dt)
        rows.append((f"plain fixed-step Newmark lax.scan, vmapped, dt {dt:g} ({int(20 / dt)} steps)", m / sec,
                     20 / dt, 1.0, 1.0))
    # (a) scipy DOP853 loop at rtol 1e-2 (reaches <= 1e-3, see results_integrator.md)
    from nesjax.reference import reference_solution

    k = 4 if QUICK else 8
    t0 = time.perf_counter()
    for i in range(k):
        reference_solution(jax.tree_util.tree_map(lambda a, i=i: float(a[i * (n // k)]), pts), t_end=20.0,
                           rtol=1e-2, atol=1e-8)
    sec = time.perf_counter() - t0
    rows.append(("Python loop of scipy DOP853 (rtol 1e-2), one process", k / sec, float("nan"), 1.0, 1.0))
    say(f"grid {n_alpha} x {n_xs} over alpha 50-2000 (log) x xs -0.5..0.5 for nesjax; subsets for the baselines")
    say()
    say("| method | points/s | steps per point | lane efficiency (sorted / natural) |")
    say("|---|---|---|---|")
    for name, pps, steps, eff, eff_u in rows:
        say(f"| {name} | {pps:.1f} | {steps:.0f} | {eff:.2f} / {eff_u:.2f} |")
    plain_2e4, plain_1e4, plain_5e5 = rows[3][1], rows[4][1], rows[5][1]
    say()
    say(f"ratios, nesjax (2 processes, with estimate) over: plain scan dt 2e-4 {rows[1][1] / plain_2e4:.2f}, "
        f"dt 1e-4 {rows[1][1] / plain_1e4:.2f}, dt 5e-5 {rows[1][1] / plain_5e5:.2f}; "
        f"scipy loop {rows[1][1] / rows[-1][1]:.1f}")
    say(f"nesjax 1 process without estimate / plain dt 2e-4 = {nesjax_single / plain_2e4:.2f}")
    say(f"cost per point-step: nesjax {1e9 / (nesjax_single * nesjax_steps):.0f} ns "
        f"(a step is 4 trapezoidal substeps with Newton, lanes-last), plain scan "
        f"{1e9 / (plain_2e4 * 20 / 2e-4):.0f} ns")
    say()

    say("## Cost growth at fixed chunk size (256), one process, no estimate")
    say()
    say("| points | wall s | points/s | peak RSS MiB |")
    say("|---|---|---|---|")
    for npts in ((1000,) if QUICK else (1000, 10000)):
        size, wall, rss, _ = bench_map_memory.measure(npts)
        say(f"| {size} | {wall:.1f} | {size / wall:.1f} | {rss:.0f} |")
    atomic_write_text(OUT, "\n".join(LINES) + "\n")


if __name__ == "__main__":
    main()
