"""Map throughput, side by side in one process: nesjax.efficiency_map at its defaults
against the two measuring anchors of ``benchmarks/anchors`` (a careful plain
fixed-step Newmark scan, and a fixed-schedule modal kernel with no control and no
estimate), on the 16 x 16 grid alpha = geomspace(100, 2000, 16) x xs = linspace(-0.5,
0.5, 16), t_end 20, N 7; then accuracy and estimate honesty at the 64 DOP853 reference
points, a 32 x 32 map, the kernels of the loop bodies, and cost growth.

    python benchmarks/bench_maps.py            # writes benchmarks/results_maps.md (~10 min)
    python benchmarks/bench_maps.py --quick    # 8 x 8 grid, no growth runs
    python benchmarks/bench_maps.py --no-growth   # the full tables without the cost-growth runs

Every timed row is the median of 3 calls after a compile, the rows interleaved round by
round (this machine's speed drifts; ratios measured in one round hold better).
"""

from __future__ import annotations

import json
import pathlib
import re
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import nesjax  # noqa: E402
from nesjax import Params, efficiency_map  # noqa: E402
from nesjax.io import atomic_write_text  # noqa: E402
from nesjax.maps import LOCKSTEP_BLOCK  # noqa: E402

HERE = pathlib.Path(__file__).parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE / "anchors"))
import bench_map_memory  # noqa: E402  (the large-map measurement, one fresh process per size)
import fixed_schedule  # noqa: E402
import plain_scan  # noqa: E402
from points import machine  # noqa: E402

OUT = HERE / "results_maps.md"
QUICK = "--quick" in sys.argv
GROWTH = not QUICK and "--no-growth" not in sys.argv
LINES: list[str] = []
ROUNDS = 3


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


def grid_axes(n_alpha: int, n_xs: int) -> dict:
    return {"alpha": np.geomspace(100, 2000, n_alpha), "xs": np.linspace(-0.5, 0.5, n_xs)}


def interleaved(methods: dict, rounds: int = ROUNDS) -> dict:
    """{name: median seconds}: every method called once to compile, then ``rounds``
    rounds of one call each."""
    for fn in methods.values():
        jax.block_until_ready(fn())
    times = {name: [] for name in methods}
    for _ in range(rounds):
        for name, fn in methods.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            times[name].append(time.perf_counter() - t0)
    return {name: float(np.median(t)) for name, t in times.items()}


def loop_kernels(static_kwargs: dict, n_alpha: int = 4, n_xs: int = 4) -> tuple[int, int]:
    """(kernels of the free-phase loop body, kernels of a lockstep block's plain steps)
    of the compiled map program (XLA:CPU fusions and other non-trivial instructions)."""
    from nesjax.engine import make_controller
    from nesjax.engine.schemes import Yoshida4
    from nesjax.engine.solve import make_options, make_static, solve_lanes
    from nesjax.maps import grid_points
    from nesjax.physics.system import flatten_batch

    _, pts = grid_points(Params(), grid_axes(n_alpha, n_xs))
    flat, _ = flatten_batch(pts.to_system(n_modes=7))
    ctl = make_controller(rtol=3e-3)
    opts = make_options(20.0, ctl, None)
    n = n_alpha * n_xs
    static = make_static(flat, n, jax.tree_util.tree_map(lambda a: np.asarray(a)[0], flat), Yoshida4(), ctl)
    static = static._replace(**static_kwargs)
    txt = jax.jit(lambda f, c, o: solve_lanes(f, c, o, static)).lower(flat, ctl, opts).compile().as_text()
    comps = {c.split("\n", 1)[0].split(" ")[0].lstrip("%"): c for c in re.split(r"\n(?=\S.*\{\n)", txt)}
    trivial = ("get-tuple-element", "constant", "parameter", "tuple", "bitcast", "copy")

    def op(line: str) -> str | None:
        m = re.search(r" (while|conditional)\(", line) or re.search(r"= \S+ ([\w-]+)\(", line)
        return m.group(1) if m and m.group(1) not in trivial else None

    def kernels(name: str) -> int:
        """Kernels of a computation, a loop or branch counted as the kernels inside it."""
        count = 0
        for line in comps[name].split("\n")[1:]:
            kind = op(line)
            if kind == "while":
                count += kernels(re.search(r"body=%?([\w.\-]+)", line).group(1))
            elif kind == "conditional":
                names = re.search(r"branch_computations=\{([^}]*)\}", line).group(1).split(",")
                count += max(kernels(b.strip().lstrip("%")) for b in names)
            elif kind:
                count += 1
        return count

    def plain(name: str) -> int:  # the trip's own kernels, its loops and branches left out
        return sum(1 for line in comps[name].split("\n")[1:] if op(line) not in (None, "while", "conditional"))

    body = re.findall(r"while\(.*?body=%?([\w.\-]+)", txt)
    body = max(body, key=lambda b: kernels(b))  # the free phase: the largest loop body
    return plain(body), kernels(body) - plain(body)


PLAIN = "plain dense vmapped Newmark scan, dt 2e-4 (anchors/plain_scan.py)"
FIXED = "fixed-schedule modal Yoshida kernel, no control, no estimate (anchors/fixed_schedule.py)"


def honesty_over_the_grid(last: dict) -> None:
    """Every point of the 16 x 16 grid against its DOP853 reference
    (``reference_grid.json``, ``make_grid_reference.py``)."""
    import make_grid_reference

    ref, agree = make_grid_reference.load()
    say(f"## Honesty over all 256 points (DOP853 at rtol 1e-9 and 1e-10, {int(agree.sum())} of 256 agreeing to 1e-5)")
    say()
    say("| run | points off by > 1e-3 without a flag | flagged | refined | worst unflagged | median error | "
        "honest (true <= 2 x estimate) | true / estimate: median, 90th percentile |")
    say("|---|---|---|---|---|---|---|---|")
    rows = (("efficiency_map at its defaults", last["map"]), ("simulate of the 256 as one batch, defaults",
                                                             last["batch_defaults"]),
            ("efficiency_map(estimate=False)", last["map_fine"]), ("simulate batch, estimate=False", last["batch"]))
    for label, run in rows:
        e = np.asarray(run.e_nes).ravel()
        st = np.asarray(run.status).ravel()
        est = np.asarray(run.error_estimate).ravel()
        refined = np.asarray(run.refinements).ravel() if run.refinements is not None else np.zeros(e.size)
        err = np.abs(e - ref)
        has_est = np.all(np.isfinite(est))
        ratio = err / est if has_est else None
        say(f"| {label} | {int(np.sum((err > 1e-3) & (st == 0)))} | {100 * np.mean(st != 0):.1f} % | "
            f"{100 * np.mean(refined > 0):.1f} % | {err[st == 0].max():.1e} | {np.median(err):.1e} | "
            + (f"{100 * np.mean(err <= 2 * est):.0f} % | {np.median(ratio):.2f}, {np.percentile(ratio, 90):.2f} |"
               if has_est else "no estimate | - |"))
    say()


def main() -> None:
    nesjax.configure(cpu_devices=1)
    say("# Map throughput (t_end = 20, N = 7)")
    say()
    say(f"Machine: {machine()}, 1 CPU device; "
        f"jax {jax.__version__}, nesjax {nesjax.__version__}. Command: `python benchmarks/bench_maps.py`.")
    say()

    n_alpha, n_xs = (8, 8) if QUICK else (16, 16)
    n = n_alpha * n_xs
    axes = grid_axes(n_alpha, n_xs)
    f_plain, plain_steps = plain_scan.make(2e-4)
    ga, gs = plain_scan.grid(n_alpha, n_xs)
    fa, fx = fixed_schedule.grid(n_alpha, n_xs)
    f_fixed, _ = fixed_schedule.make_runner(fixed_schedule.BEST, fa, fx, unroll=4)
    batch = Params(alpha=np.repeat(axes["alpha"], n_xs), xs=np.tile(axes["xs"], n_alpha))
    last = {}

    def keep(name, fn):
        def run():
            out = fn()
            last[name] = out
            return jax.tree_util.tree_leaves(out)[0] if not hasattr(out, "e_nes") else np.asarray(out.e_nes)
        return run

    methods = {
        PLAIN: lambda: f_plain(ga, gs),
        FIXED: lambda: f_fixed(fa),
        "efficiency_map at its defaults (lockstep, companion estimate, refinement, flags)":
            keep("map", lambda: efficiency_map(axes=axes, progress=False)),
        "efficiency_map(estimate=False): one pass": keep("map_fine", lambda: efficiency_map(axes=axes, progress=False,
                                                                                           estimate=False)),
        "simulate of the designs as one batch, at its defaults (lockstep chunks, companion, refinement)":
            keep("batch_defaults", lambda: nesjax.simulate(batch)),
        "simulate of the designs as one batch, estimate=False (every design its own clock)":
            keep("batch", lambda: nesjax.simulate(batch, estimate=False)),
        "efficiency_map, per-lane clocks (lockstep=False), estimate and refinement":
            keep("map_lanes", lambda: efficiency_map(axes=axes, progress=False, lockstep=False)),
    }  # fmt: skip
    med = interleaved(methods)
    plain = n / med[PLAIN]
    say(f"## {n_alpha} x {n_xs} grid, side by side (median of {ROUNDS} interleaved calls after compile)")
    say()
    say("| method | points/s | vs the plain scan |")
    say("|---|---|---|")
    for name, sec in med.items():
        say(f"| {name} | {n / sec:.1f} | {n / sec / plain:.2f} |")
    say()
    ds = last["map"]
    rounds = np.bincount(ds.refinements.values.ravel(), minlength=3)
    say(f"The default map: {ds.attrs['n_refined']} of {n} points refined ({100 * ds.attrs['n_refined'] / n:.1f} %: "
        + ", ".join(f"{c} in {k} round{'s' if k > 1 else ''}" for k, c in enumerate(rounds) if k and c)
        + f"), {ds.attrs['n_unsettled']} unsettled, {ds.attrs['n_flagged']} flagged; seconds: first pass (with the "
        f"companion) {ds.attrs.get('fine_seconds', 0):.2f}, refinement {ds.attrs.get('refine_seconds', 0):.2f}; "
        f"lane efficiency {ds.attrs['lane_efficiency']:.2f} (wanted / paid lane-steps); mean steps per point "
        f"{float(ds.n_steps.mean()):.0f} (wanted {float(ds.n_wanted.mean()):.0f}). Plain scan: {plain_steps} steps; "
        f"fixed schedule: {fixed_schedule.nsteps(fixed_schedule.BEST)} substeps. The batch simulate and the map "
        f"differ by at most {float(np.max(np.abs(ds.e_nes.values.ravel() - np.asarray(last['batch_defaults'].e_nes)))):.1e}; "
        f"the default map and the per-lane map by {float(np.max(np.abs(ds.e_nes - last['map_lanes'].e_nes))):.1e}.")
    say()
    if not QUICK:
        honesty_over_the_grid(last)

    say("## Accuracy at the 64 reference points (DOP853 rtol 1e-12)")
    say()
    refp, ref = reference_points()
    for label, kwargs in (("defaults", {}), ("per-lane clocks", {"lockstep": False})):
        d = efficiency_map(refp, progress=False, **kwargs)
        err = np.abs(d.e_nes.values - ref)
        est = d.error_estimate.values
        say(f"- {label} (rtol {d.attrs['rtol']:g}): max |error| {err.max():.2e}, median {np.median(err):.1e}; "
            f"estimate honest (true <= 2 x estimate) at {100 * np.mean(err <= 2 * est):.0f} %; "
            f"refined {d.attrs['n_refined']}, flagged {d.attrs['n_flagged']}; points above 1e-3 without a flag: "
            f"{int(np.sum((err > 1e-3) & (d.status.values == 0)))}")
    say()

    if not QUICK:
        say("## 32 x 32 grid (same axes), per point")
        say()
        big = grid_axes(32, 32)
        efficiency_map(axes=big, progress=False)
        t0 = time.perf_counter()
        d = efficiency_map(axes=big, progress=False)
        sec = time.perf_counter() - t0
        say(f"efficiency_map at its defaults: {1024 / sec:.1f} points/s ({1024 / sec / plain:.2f} x the plain scan's "
            f"rate above), {d.attrs['n_refined']} refined, {d.attrs['n_flagged']} flagged")
        say()

    say("## Kernels of the loop bodies (compiled map program, 16 lanes)")
    say()
    lane_body, _ = loop_kernels({})
    lock_body, lock_inner = loop_kernels({"lockstep": True, "shared_structure": True, "block": LOCKSTEP_BLOCK})
    say(f"- per-lane clocks: {lane_body} kernels per loop trip = per step (4 trapezoidal substeps, control, "
        "masks)")
    say(f"- lockstep, block of {LOCKSTEP_BLOCK}: {lock_body} kernels per trip (probe step, embedded step, control, "
        f"propagators) plus {lock_inner} in the loop of the {LOCKSTEP_BLOCK - 1} plain steps (one step's body)")
    say()

    if GROWTH:
        say("## Cost growth at fixed chunk size (256), one process, no estimate")
        say()
        say("| points | wall s | points/s | peak RSS MiB |")
        say("|---|---|---|---|")
        for npts in (1000, 10000):
            size, wall, rss, _ = bench_map_memory.measure(npts)
            say(f"| {size} | {wall:.1f} | {size / wall:.1f} | {rss:.0f} |")
    atomic_write_text(OUT, "\n".join(LINES) + "\n")


if __name__ == "__main__":
    main()
