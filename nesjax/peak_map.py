"""Peak maps: the largest forced-response amplitude over a frequency band at every point
of a parameter grid, by harmonic balance, vmapped over the grid.

Each lane (one design) runs the continuation of ``nesjax.hb``'s branch in omega, the
same predictor (along the unit tangent in the same metric), corrector (Newton on the
HB equations and the arclength condition) and step rule (``StepRule``: grow after easy
points, shrink after hard ones, halve on a failed corrector) as ``continue_branch``,
written as one ``jax.lax.while_loop`` so that a chunk of designs runs as one compiled
program (every lane with its own steps; the loop ends when the last lane has passed
the band's top). Along the way each lane keeps the largest amplitude of each output,
refined between points by the parabola through the three points around it in
arclength (the maximum of a smooth function of arclength, folds included). The peak is
the periodic branch's, stable or not (``frc.response_curve`` gives the stability).

Status bits per point: 1 the first orbit (at the band's low end, from the linear
response) did not converge; 2 the corrector failed at the smallest step; 4 the most
points were taken before the top; 8 the truncation estimate (``nesjax.hb``) exceeded
``n_tol`` somewhere on the branch (more harmonics would change the amplitude); 16 the
branch turned back below the band.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from nesjax import checks
from nesjax.continuation import CONVERGED, StepRule
from nesjax.forced import harmonic_index, output_names, output_rows
from nesjax.hb import (
    amplitudes,
    beyond,
    check_harmonics,
    degree,
    forced_parts,
    newton,
    samples,
    truncation_bound,
)
from nesjax.physics import System, check_range

__all__ = ["peak_map", "PEAK_FIELDS", "FIRST_FAILED", "CORRECTOR_FAILED", "MAX_POINTS_REACHED", "TRUNCATED",
           "TURNED_BACK"]  # fmt: skip

FIRST_FAILED, CORRECTOR_FAILED, MAX_POINTS_REACHED, TRUNCATED, TURNED_BACK = 1, 2, 4, 8, 16
PEAK_FIELDS = ("peak_amplitude", "peak_omega", "status", "n_points", "truncation")
DEFAULT_CHUNK = 64


def _lane(system: System, index: int, out, lo, hi, *, H: int, N: int, H2: int, N2: int, ds0: float,
          max_points: int, rule: StepRule, n_tol: float):  # fmt: skip
    """One design's peak over [lo, hi] (the body ``peak_map`` vmaps)."""
    parts = forced_parts(system, index)
    K = parts[2]
    n = system.n_dof
    m = n * (2 * H + 1)
    span = hi - lo
    c0 = _linear_coefficients(parts, lo, H)
    scale = jnp.maximum(jnp.linalg.norm(c0), 1e-300)
    kscale = jnp.maximum(jnp.abs(K).max(), 1e-300)

    def metric(u):
        return jnp.concatenate([jnp.full(m, 1.0 / jnp.maximum(jnp.linalg.norm(u[:-1]), 1.0)), jnp.array([1.0 / span])])

    def solve(u0, w, u_pred, fixed, max_iter):
        return newton(system, parts, u0, w, u_pred, scale, kscale, H=H, N=N, fixed=fixed, max_iter=max_iter)

    def amps(u):
        return amplitudes(u[:-1].reshape(2 * H + 1, n) * scale, out, H=H)

    def trunc(u, a):
        c = u[:-1].reshape(2 * H + 1, n) * scale
        return truncation_bound(system, parts, c, u[-1], out, H=H, H2=H2, N2=N2).max() / jnp.maximum(a.max(), 1e-300)

    u0 = jnp.concatenate([c0.reshape(-1) / scale, jnp.array([lo])])
    u, _, res, J = solve(u0, jnp.zeros(m + 1), u0, True, 30)
    ok = res <= CONVERGED
    t = _unit_tangent(J, jnp.ones(m + 1), metric(u))
    t = jnp.where(t[-1] < 0, -t, t)
    a = amps(u)
    state = dict(u=u, t=t, ds=jnp.asarray(ds0), a=a, a_prev=a, h_prev=jnp.asarray(0.0), om_prev=lo,
                 best=a, best_om=jnp.full(a.shape, lo), count=jnp.asarray(1), tr=trunc(u, a),
                 status=jnp.where(ok, 0, FIRST_FAILED), done=~ok)  # fmt: skip

    def cond(s):
        return ~s["done"]

    def body(s):
        u, t, ds = s["u"], s["t"], s["ds"]
        mm = metric(u)
        w = t * mm * mm
        u_pred = u + ds * t
        un, it, res, Jn = solve(u_pred, w, u_pred, False, 8)
        good = (res <= CONVERGED) & (un[-1] > 0)
        un, Jn = _land_on_top(solve, u, un, Jn, good, hi)
        tn = _unit_tangent(Jn, w, metric(un))
        an = amps(un)
        h = jnp.linalg.norm((un - u) * mm)  # the step's arclength
        cand, cand_om = _parabola_peak(s["a_prev"], s["a"], an, s["h_prev"], h, s["om_prev"], u[-1], un[-1])
        better = good & (cand > s["best"])
        accept = good
        failed, ds_next = _next_ds(rule, good, ds, it)
        count = s["count"] + accept.astype(jnp.int32)
        reached = accept & (un[-1] >= hi)
        back = accept & (un[-1] < lo - 1e-12 * span)
        full = count >= max_points
        tr = jnp.where(accept, jnp.maximum(s["tr"], trunc(un, an)), s["tr"])
        status = s["status"] | jnp.where(failed, CORRECTOR_FAILED, 0) | jnp.where(back, TURNED_BACK, 0) \
            | jnp.where(full & ~reached, MAX_POINTS_REACHED, 0)  # fmt: skip
        keep = lambda new, old: jnp.where(accept, new, old)  # noqa: E731
        return dict(u=keep(un, u), t=keep(tn, t), ds=ds_next, a=keep(an, s["a"]), a_prev=keep(s["a"], s["a_prev"]),
                    h_prev=keep(h, s["h_prev"]), om_prev=keep(u[-1], s["om_prev"]),
                    best=jnp.where(better, cand, s["best"]), best_om=jnp.where(better, cand_om, s["best_om"]),
                    count=count, tr=tr, status=status, done=failed | reached | back | full)  # fmt: skip

    s = jax.lax.while_loop(cond, body, state)
    status = s["status"] | jnp.where(s["tr"] > n_tol, TRUNCATED, 0)
    return s["best"], s["best_om"], status, s["count"], s["tr"]


_RUNNERS: dict = {}


def _unit_tangent(J, w, metric):
    """The branch's tangent: J t = 0 with w . t = 1, scaled to unit length in ``metric``."""
    e_last = jnp.zeros(J.shape[1]).at[-1].set(1.0)
    t = jnp.linalg.solve(jnp.vstack([J, w[None]]), e_last)
    return t / jnp.linalg.norm(t * metric)


def _next_ds(rule: StepRule, good, ds, iterations):
    """(failed, next step length): grown after an easy corrector, shrunk after a hard
    one, halved after a failed one (failed: below the rule's smallest step)."""
    ds_fail = ds * 0.5
    failed = ~good & (ds_fail < rule.smallest * rule.ds0)
    factor = jnp.where(iterations <= rule.easy, rule.grow, jnp.where(iterations >= rule.hard, rule.shrink, 1.0))
    return failed, jnp.where(good, jnp.minimum(ds * factor, rule.ds_max), ds_fail)


def _linear_coefficients(parts, lo, H: int):
    """The linear response at ``lo`` as HB coefficients (2H + 1, n): q = Im Z cos + Re Z sin."""
    M, C, K, b, F, phase, start = parts
    Q = jnp.linalg.solve((K - lo**2 * M + 1j * lo * C).astype(jnp.complex128), (b * F).astype(jnp.complex128))
    z = Q * jnp.exp(1j * (phase - lo * start))
    return jnp.zeros((2 * H + 1, M.shape[0])).at[1].set(z.imag).at[2].set(z.real)


def _land_on_top(solve, u, un, Jn, good, hi):
    """A step past the top lands on it: omega fixed at hi, from the secant's point
    there (elsewhere ``un`` is already a solution). Returns (u, J)."""
    past = un[-1] > hi
    frac = (hi - u[-1]) / jnp.where(un[-1] != u[-1], un[-1] - u[-1], 1.0)
    guess = jnp.where(past, (u + frac * (un - u)).at[-1].set(hi), un)
    ul, _, res_l, Jl = solve(guess, jnp.zeros(u.shape[0]), guess, True, 12)
    land = good & past & (res_l <= CONVERGED)
    return jnp.where(land, ul, un), jnp.where(land, Jl, Jn)


def _parabola_peak(a0, a1, a2, h0, h, om0, om1, om2):
    """The largest amplitude near the middle of three points at arclengths -h0, 0, h
    (amplitudes a0, a1, a2 per output; frequencies om0, om1, om2): the vertex of the
    parabola through them where a1 is the largest of the three, else a2. Returns
    (amplitude, omega) per output."""
    d1, d2 = (a1 - a0) / jnp.maximum(h0, 1e-300), (a2 - a1) / jnp.maximum(h, 1e-300)
    curv = (d2 - d1) / jnp.maximum(h0 + h, 1e-300)
    # p(x) = a1 + (d1 + curv h0) x + curv x^2 around x = 0 (Newton form through the three points)
    slope0 = d1 + curv * h0
    xs = jnp.where(curv < 0, -slope0 / (2 * jnp.where(curv < 0, curv, -1.0)), 0.0)
    inside = (h0 > 0) & (a1 >= a0) & (a1 >= a2) & (xs > -h0) & (xs < h)
    xs = jnp.where(inside, xs, 0.0)
    a_vertex = jnp.where(inside, a1 + slope0 * xs + curv * xs**2, a1)
    om_vertex = jnp.where(xs < 0, om1 + xs / jnp.maximum(h0, 1e-300) * (om1 - om0),
                          om1 + xs / jnp.maximum(h, 1e-300) * (om2 - om1))  # fmt: skip
    return jnp.maximum(a_vertex, a2), jnp.where(a_vertex >= a2, om_vertex, om2)


def _runner(index: int, lo: float, hi: float, opts: tuple):
    """The compiled chunk function: a vmap of ``_lane`` over a chunk's designs."""
    key = (index, lo, hi, opts)
    if key not in _RUNNERS:
        H, N, H2, N2, ds0, max_points, rule, n_tol = opts

        def lanes(points, out):
            one = lambda p, o: _lane(p, index, o, lo, hi, H=H, N=N, H2=H2, N2=N2, ds0=ds0,  # noqa: E731
                                     max_points=max_points, rule=rule, n_tol=n_tol)
            return jax.vmap(one)(points, out)

        _RUNNERS[key] = jax.jit(lanes)
    return _RUNNERS[key]


def peak_map(
    system: System,
    axes: Mapping[str, Any],
    omega=(0.5, 2.0),
    *,
    harmonics: int = 5,
    n_points: int = 100,
    max_points: int | None = None,
    n_tol: float = 1e-4,
    chunk_size: int = DEFAULT_CHUNK,
    store: str | os.PathLike | None = None,
    progress: bool = True,
    rule=None,
):
    """The peak of the forced response over a frequency band at every point of a grid:
    for each design, the largest amplitude of each output along the periodic branch
    from omega = lo to hi (through folds), by harmonic balance, and where it is.

    Args:
        system: the base design: a ``System`` whose only load is one ``Harmonic``.
        axes: {leaf path or paper alias: 1-D values}, as ``efficiency_map``'s (e.g.
            ``{"nes[0].alpha": ..., "nes[0].damping": ...}``); C order.
        omega: (lo, hi), the band.
        harmonics: H, the harmonics of every lane (a count: a grid runs one compiled
            program; points whose truncation estimate exceeds ``n_tol`` are flagged
            ``TRUNCATED``, raise H for them).
        n_points: the resolution along each branch (arclength steps start at
            2 / n_points and adapt, as ``frc.response_curve``).
        max_points: most points per branch (default 6 x n_points, at least 200).
        n_tol: the truncation estimate above which a point is flagged.
        chunk_size: lanes per compiled call (one call per device at a time; the
            chunks, so the numbers, do not depend on the number of devices).
        store: a directory that keeps every finished chunk (rerun with the same
            arguments to resume).
        progress: a progress bar over the chunks.
        rule: a function System -> System deriving other leaves per point (as
            ``efficiency_map``'s).

    Returns:
        An ``xarray.Dataset`` over the axes: ``peak_amplitude`` and ``peak_omega``
        (axes..., output), ``status`` (bits, see the module docstring),
        ``n_points`` (the branch's points) and ``truncation`` (the largest
        truncation estimate along the branch).

    Raises:
        ValueError: a system without one Harmonic load, bad axes, band or counts.
    """
    from nesjax.maps.axes import system_grid
    from nesjax.maps.store import Store, fingerprint

    index, (lo, hi), H, n_points, max_points, n_tol, chunk_size = _checked(system, omega, harmonics, n_points,
                                                                           max_points, n_tol, chunk_size, progress,
                                                                           store)  # fmt: skip
    axes, flat, n = system_grid(system, axes, rule)
    p = degree(system)
    H2, N2 = beyond(H, p)
    ds0 = 2.0 / n_points
    opts = (H, samples(H, p), H2, N2, ds0, max_points, StepRule(ds0=ds0, ds_max=8 * ds0), n_tol)
    record = {"omega": [lo, hi], "harmonics": H, "n_points": n_points, "max_points": max_points, "n_tol": n_tol,
              "chunk_size": chunk_size, "axes": {k: [float(x) for x in v] for k, v in axes.items()}}  # fmt: skip
    kept = Store(store, fingerprint(flat, record), record, fields=PEAK_FIELDS) if store is not None else None
    results = _run_chunks(_runner(index, lo, hi, opts), flat, n, chunk_size, kept, progress)
    return _peak_dataset(system, axes, results, H, lo, hi, n_points, n_tol)


def _checked(system, omega, harmonics, n_points, max_points, n_tol, chunk_size, progress, store):
    """``peak_map``'s options, checked before any work: (load index, (lo, hi), H,
    n_points, max_points, n_tol, chunk_size)."""
    if not isinstance(system, System):
        raise TypeError(f"system: expected a nesjax.System, got {type(system).__name__}")
    index = harmonic_index(system)
    system.check_stable_rest("frc.peak_map")
    band = check_range("omega", omega)
    if check_harmonics(harmonics) == "auto":
        raise ValueError("harmonics: a peak map runs one compiled program for the whole grid, so it takes a count "
                         "(points that need more are flagged TRUNCATED)")  # fmt: skip
    n_points = checks.count("n_points", n_points, 2, 100_000)
    max_points = max(6 * n_points, 200) if max_points is None else checks.count("max_points", max_points, 2)
    n_tol = checks.threshold("n_tol", n_tol, 0.0, 1.0)
    chunk_size = checks.count("chunk_size", chunk_size, 1, 1 << 20)
    checks.switch("progress", progress)
    if store is not None:
        checks.output_path("store", store, directory=True)
    return index, band, int(harmonics), n_points, max_points, n_tol, chunk_size


def _run_chunks(fn, flat, n: int, chunk_size: int, kept, progress: bool) -> dict:
    """Every chunk of the grid not already in the store ``kept``, as many at once as
    there are devices (chunk i on device i mod their number); each finished chunk
    goes to the store. Returns {field: [chunk arrays]}."""
    from tqdm.auto import tqdm

    devices = jax.local_devices()
    n_chunks = math.ceil(n / chunk_size)
    out_rows = np.asarray(jax.jit(jax.vmap(output_rows))(jax.tree_util.tree_map(jnp.asarray, flat)))
    results = {f: [None] * n_chunks for f in PEAK_FIELDS}
    bar = tqdm(total=n, desc="peak map", unit="pt", disable=not progress)

    def launch(i):  # chunk i on device i mod the devices (dispatch is asynchronous: they run side by side)
        idx = np.arange(i * chunk_size, min(n, (i + 1) * chunk_size))
        pad = np.concatenate([idx, np.full(chunk_size - idx.size, idx[-1])])
        dev = devices[i % len(devices)]
        sub = jax.tree_util.tree_map(lambda v: jax.device_put(np.asarray(v)[pad], dev), flat)
        return idx, fn(sub, jax.device_put(out_rows[pad], dev))

    try:
        todo = [i for i in range(n_chunks)]
        if kept is not None:
            for i in range(n_chunks):
                idx = np.arange(i * chunk_size, min(n, (i + 1) * chunk_size))
                piece = kept.load("peak", i, idx)
                if piece is not None:
                    for f in PEAK_FIELDS:
                        results[f][i] = piece[f]
                    todo.remove(i)
                    bar.update(idx.size)
        for start in range(0, len(todo), len(devices)):
            flying = [(i, *launch(i)) for i in todo[start : start + len(devices)]]
            for i, idx, got in flying:
                piece = {f: np.asarray(v)[: idx.size] for f, v in zip(PEAK_FIELDS, got)}
                piece["index"] = idx
                if kept is not None:
                    kept.save("peak", i, piece)
                for f in PEAK_FIELDS:
                    results[f][i] = piece[f]
                bar.update(idx.size)
    finally:
        bar.close()
    return results


def _peak_dataset(system, axes, results: dict, H: int, lo, hi, n_points: int, n_tol: float):
    """The peak map as an ``xarray.Dataset`` over the axes (and the outputs)."""
    import xarray as xr

    shape = tuple(v.size for v in axes.values())
    dims = tuple(axes)
    names = list(output_names(system))
    data = {f: np.concatenate(results[f]) for f in PEAK_FIELDS}
    ds = xr.Dataset({
        "peak_amplitude": (dims + ("output",), data["peak_amplitude"].reshape(shape + (len(names),))),
        "peak_omega": (dims + ("output",), data["peak_omega"].reshape(shape + (len(names),))),
        "status": (dims, data["status"].reshape(shape).astype(np.int32)),
        "n_points": (dims, data["n_points"].reshape(shape).astype(np.int32)),
        "truncation": (dims, data["truncation"].reshape(shape)),
    }, coords={**{k: v for k, v in axes.items()}, "output": names})  # fmt: skip
    ds.attrs.update(method="hb", harmonics=H, omega_low=lo, omega_high=hi, n_points_rule=n_points, n_tol=n_tol,
                    n_flagged=int(np.count_nonzero(ds["status"].values)),
                    status_bits="1 first orbit failed, 2 corrector failed, 4 max points, 8 truncation > n_tol, "
                                "16 turned back below the band")  # fmt: skip
    ds["peak_amplitude"].attrs["long_name"] = "largest amplitude along the periodic branch over the band"
    ds["peak_omega"].attrs["long_name"] = "forcing frequency of the peak"
    return ds
