"""Gradients of E_NES with respect to the NES design, and a bounded optax optimiser.

Gradients come in two modes with the same result. Forward: the sensitivities
d state / d theta ride along in the integrator's ``while_loop``. For the NES design
(ms, alpha, cs, xs) they are the step's derivative written out
(``stepper.substep`` with tangents: the Newton solve by the implicit-function rule),
computed in the step's own kernels; for any other parameter (supports, loads) it is
``jax.jvp`` through the loop, one vmapped tangent per parameter. Both agree to 1e-8
(tested). Reverse: the run records every accepted step (a tape), and a second loop walks it
backwards with the vjp of the step. The step-size controller is outside the
derivative (dt is a ``stop_gradient``), so the result is the exact derivative of the
discrete scheme along its own step sequence. With tight settings
that is the derivative of E_NES; at default settings it is that of the integrator's
E_NES, which differs from the exact one by about the integration error.

Where E_NES is not smooth in the design (near the NES activation threshold, and in
the rough regions of the paper's Fig. 5) a gradient is local information only: the
multi-start optimiser is the answer to that, not a better derivative.

Design variables are mapped to the unit box (``alpha`` through its logarithm), and
bounds are kept by a projection appended to the optax chain, so any optax optimiser
can be used unchanged.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import pathlib
import time
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from nesjax.io import atomic_write_bytes
from nesjax.params import PARAM_NAMES, Params
from nesjax.simulate import (
    DEFAULT_RTOL,
    INACCURATE,
    Options,
    Solution,
    Static,
    _drive,
    _lane_models,
    _run,
    _solve_lanes,
    flatten_lanes,
    prepare,
    unflatten_lanes,
    unpack_state,
)
from nesjax.stepper import Tangent, nes_weights, split, step, substep

DESIGN = ("ms", "alpha", "cs", "xs")
DEFAULT_BOUNDS: dict[str, tuple[float, float]] = {
    "ms": (0.01, 0.1),  # a realistic mass budget: 1 to 10 % of the beam's mass
    "alpha": (10.0, 1e4),
    "cs": (0.01, 1.0),
    "xs": (-0.5, 0.5),
}
LOG_SCALED = frozenset({"alpha"})  # optimised in log space (spans decades)
OBJECTIVES = ("e_nes", "robust")
GRAD_MODES = ("forward", "reverse")
GRADIENT_NAMES = PARAM_NAMES


def _check_wrt(wrt: Sequence[str], allowed: Sequence[str] = GRADIENT_NAMES) -> tuple[str, ...]:
    if isinstance(wrt, str):
        wrt = (wrt,)
    wrt = tuple(wrt)
    if not wrt:
        raise ValueError("wrt must name at least one parameter")
    for name in wrt:
        if name not in allowed:
            raise ValueError(f"wrt: cannot differentiate with respect to {name!r}; choose from {', '.join(allowed)}")
    if len(set(wrt)) != len(wrt):
        raise ValueError(f"wrt names a parameter twice: {wrt}")
    return wrt


def _with_fields(params: Params, values: Mapping[str, Any]) -> Params:
    """``params`` with some leaves replaced, without validation (they may be tracers)."""
    d = {**params.as_dict(), **values}
    return Params.tree_unflatten(None, [d[n] for n in PARAM_NAMES])


@functools.partial(jax.jit, static_argnames=("wrt", "static"))
def _solve_with_tangents(flat: Params, wrt: tuple[str, ...], opts: Options, static: Static):
    """Solution of every lane and dE_NES/dp for p in ``wrt`` (lanes are independent,
    so one all-ones tangent per parameter gives every lane's derivative)."""
    x = {n: getattr(flat, n) for n in wrt}
    n_lanes = flat.alpha.shape[0]

    def run(x):
        sol = _solve_lanes(_with_fields(flat, x), opts, static)
        return sol.e_nes, sol

    def push(tangent):
        _, de, sol = jax.jvp(run, (x,), (tangent,), has_aux=True)
        return de, sol

    eye = jnp.eye(len(wrt))
    tangents = {n: jnp.broadcast_to(eye[i][:, None], (len(wrt), n_lanes)) for i, n in enumerate(wrt)}
    de, sol = jax.vmap(push, out_axes=(0, None))(tangents)
    return sol, {n: de[i] for i, n in enumerate(wrt)}


# Tangents stacked per group (``stepper.Tangent``). XLA:CPU runs the kernels of a
# loop body inline only while every buffer is <= 512 bytes; beyond that it schedules
# them on its thread pool, which costs several times more for kernels this small. A
# pair of 27-row tangents of one run is 432 bytes. Measured, 4 parameters: pairs 2.5x
# a forward run, singles 2.9x, all four 6.1x (1 design); at 4-16 designs pairs were
# the fastest too (benchmarks/results_design.md).
TANGENT_GROUP = 2


@functools.partial(jax.jit, static_argnames=("wrt", "static", "group_size"))
def _solve_sensitivities(flat: Params, wrt: tuple[str, ...], opts: Options, static: Static, group_size: int = 0):
    """Forward mode for the NES design parameters, written out: the loop carries the
    sensitivities d state / d theta next to the state, updated by the step's own
    derivative (``stepper.substep`` with tangents), stacked in groups of
    ``group_size`` (default ``TANGENT_GROUP``). The inputs' tangents (NES rows of the
    split system, ``NesWeights``) come from jvp once per run. Same derivative as
    ``_solve_with_tangents`` (tested, for every group size), at a fraction of its
    cost."""

    def inputs(p):
        lanes = _lane_models(p, static)
        return split(lanes[1]), nes_weights(lanes[1]), lanes

    # ms, alpha and cs enter the drive only (constant unit seeds); xs moves the NES
    # rows of the modal system, whose derivative comes from jvp once per run. The
    # modal system is computed once and handed to the run.
    d_rows = d_nes = None
    if "xs" in wrt:
        zeros = jax.tree_util.tree_map(jnp.zeros_like, flat)
        (_, nes, lanes), (d_sys, d_nes, _) = jax.jvp(
            inputs, (flat,), (_with_fields(zeros, {"xs": jnp.ones_like(flat.xs)}),)
        )
        d_rows = (d_sys.Pb[2], d_sys.Pbs[2], d_sys.Ub[2])
    else:
        _, nes, lanes = inputs(flat)
    size = group_size or TANGENT_GROUP
    sens = []
    for i in range(0, len(wrt), size):
        names = wrt[i : i + size]
        seeds = tuple(tuple(float(f == n) for n in names) for f in ("alpha", "cs", "ms"))
        stack = lambda a, names=names: jnp.stack([a if n == "xs" else jnp.zeros_like(a) for n in names], -1)  # noqa: E731
        with_xs = "xs" in names
        sens.append(Tangent(
            y=None, drive=seeds, nes=nes,
            system=jax.tree_util.tree_map(stack, d_rows) if with_xs else None,
            d_nes=jax.tree_util.tree_map(stack, d_nes) if with_xs else None,
        ))  # fmt: skip
    sol, (_, _, de) = _run(flat, opts, static, 0, tuple(sens), lanes)
    return sol, {n: de[i] for i, n in enumerate(wrt)}


def _inputs(params: Params, static: Static, one):
    """What the step needs of the parameters: the modal system and the drive."""
    _, system = _lane_models(params, static)
    return system, _drive(params)._replace(one=one)


@functools.partial(jax.jit, static_argnames=("wrt", "static", "n_tape"))
def _solve_reverse(flat: Params, wrt: tuple[str, ...], opts: Options, static: Static, n_tape: int):
    """Reverse mode: the run records the start state and dt of every accepted step (the
    tape); a second loop walks it backwards with the step's vjp, accumulating the
    cotangents of the modal system and the drive, which the vjp of their assembly
    maps to the parameters. Same derivative as forward mode (dt held constant)."""
    sol, (tape, final) = _run(flat, opts, static, n_tape)
    one = jnp.asarray(opts.dt_min, jnp.float64) / opts.dt_min
    (system, drive), vjp_inputs = jax.vjp(lambda p: _inputs(p, static, one), flat)
    n_lanes = flat.alpha.shape[0]
    lanes = jnp.arange(n_lanes)
    nz = system.mu.shape[0]
    n = sol.n_steps
    work = jnp.where(final.work != 0, final.work, jnp.nan)
    zero = jax.tree_util.tree_map(jnp.zeros_like, final)
    lam0 = zero.with_rows(e_d=1.0 / work, work=-final.e_d / work**2)  # dE_NES / d(final state)

    def advance(st, sy, dr, on, h):
        if static.adaptive and static.scheme == "newmark":  # step doubling, as in the run
            half, _ = substep(sy, dr, on, st, 0.5 * h, static.cubic)
            return substep(sy, dr, on, half, 0.5 * h, static.cubic)[0]
        return step(sy, dr, on, st, h, static.cubic, static.scheme)[0]

    # Only the system's fields that depend on the parameters asked for get cotangents:
    # the eigenvalues depend on the supports alone (their cotangent is the costly part).
    supports = {"k1", "k2", "c1", "c2"} & set(wrt)
    keys = [f.name for f in dataclasses.fields(system)] if supports else ["P", "U", "Uv"]
    sub0 = {key: getattr(system, key) for key in keys}
    t_pulse = jnp.minimum(0.5 * jnp.maximum(flat.T1, flat.T2), opts.t_end)

    def walk(c, forced: bool):
        """Step every lane whose next tape entry belongs to this phase one step back."""
        j, lam, g_sub, g_drv = c
        st, h = unpack_state(tape[jnp.maximum(j, 0), :, lanes].T, nz)
        active = (j >= 0) if forced else (j >= 0) & (st.t >= t_pulse)
        on = (st.t + 0.5 * h < 0.5 * drive.T).astype(jnp.float64) if forced else None

        def f(st_, sub, dr):
            return advance(st_, split(dataclasses.replace(system, **sub)), dr, on, h)

        _, vjp = jax.vjp(f, st, sub0, drive)
        l_st, l_sub, l_drv = vjp(lam)
        keep = lambda a, b: jnp.where(active, a, b)  # noqa: E731
        lam = jax.tree_util.tree_map(keep, l_st, lam)
        g_sub = jax.tree_util.tree_map(lambda g, d: g + jnp.where(active, d, 0), g_sub, l_sub)
        l_drv, g_one = l_drv._replace(one=0 * lanes), g_drv.one  # a run-time constant, not a parameter
        g_drv = jax.tree_util.tree_map(lambda g, d: g + jnp.where(active, d, 0), g_drv._replace(one=0 * lanes), l_drv)
        return j - active, lam, g_sub, g_drv._replace(one=g_one)

    def pending(c, forced: bool):
        j = c[0]
        if forced:
            return jnp.any(j >= 0)
        t = tape[jnp.maximum(j, 0), 2 * nz + 8, lanes]
        return jnp.any((j >= 0) & (t >= t_pulse))

    init = (n - 1, lam0, jax.tree_util.tree_map(jnp.zeros_like, sub0), jax.tree_util.tree_map(jnp.zeros_like, drive))
    # Free vibration first (the last steps), without load terms, then the pulse phase.
    c = jax.lax.while_loop(lambda c: pending(c, False), lambda c: walk(c, False), init)
    _, _, g_sub, g_drv = jax.lax.while_loop(lambda c: pending(c, True), lambda c: walk(c, True), c)
    g_sys = jax.tree_util.tree_map(jnp.zeros_like, system)
    g_sys = dataclasses.replace(g_sys, **g_sub)
    (g_params,) = vjp_inputs((g_sys, g_drv))
    return sol, {name: getattr(g_params, name) for name in wrt}, jnp.max(n)


_TAPE_BYTES_MAX = 1.5 * 2**30
_tape_sizes: dict = {}  # last tape length that sufficed, per (static, t_end, rtol, dt)


def _reverse(flat: Params, wrt, opts: Options, static: Static):
    """Reverse-mode gradients with a tape long enough for every lane (grown and rerun
    if a lane needed more steps); None when the tape would not fit in memory."""
    n_lanes = int(flat.alpha.shape[0])
    key = (static, float(opts.t_end), float(opts.rtol), float(opts.dt))
    guess = opts.max_steps if not static.adaptive else 800 * float(opts.t_end) * (DEFAULT_RTOL / float(opts.rtol)) ** 0.4
    n_tape = _tape_sizes.get(key, 1 << max(10, math.ceil(math.log2(max(guess, 1)))))
    n_fields = 2 * (static.n_modes + 2 if static.pairs else 2 * (static.n_modes + 2)) + 10
    while True:
        if n_tape * n_fields * n_lanes * 8 > _TAPE_BYTES_MAX:
            return None
        sol, grads, n_max = _solve_reverse(flat, wrt, opts, static, n_tape)
        n_max = int(n_max)
        if n_max <= n_tape:
            _tape_sizes[key] = n_tape
            return sol, grads
        n_tape = 1 << math.ceil(math.log2(n_max))


def solve_and_grad(
    params: Params | None = None,
    wrt: Sequence[str] = DESIGN,
    *,
    t_end: float = 20.0,
    mode: str = "forward",
    **simulate_options,
) -> tuple[Solution, dict[str, Any]]:
    """The full ``Solution`` (status included) and {name: dE_NES/dname}.

    ``mode``: "forward" (default: sensitivities carried through the loop, written
    out for the design parameters, jvp for the others) or "reverse" (a tape of the
    accepted steps walked backwards with the step's vjp; forward mode is used instead
    under jit/vmap or when the tape would exceed 1.5 GiB). Both give the same
    derivative of the discrete scheme (tested to 1e-9). Reverse mode is opt-in: on
    CPU it costs 13-25x a forward run against forward mode's 2.4-2.6x (a 54-design,
    t_end 20 batch: 12.0 s against 1.7 s).

    Like ``simulate``, fields of ``params`` may be arrays (a batch of designs): every
    output then has the batch shape. Works under ``jax.vmap`` and ``jax.jit`` too.
    """
    params = Params() if params is None else params
    wrt = _check_wrt(wrt)
    if simulate_options.get("n_samples") or simulate_options.get("save_every"):
        raise ValueError("solve_and_grad computes no time series: drop n_samples/save_every")
    if mode not in GRAD_MODES:
        raise ValueError(f"mode must be one of {GRAD_MODES}, got {mode!r}")
    opts, static = prepare(params, t_end=t_end, **simulate_options)
    flat, shape = flatten_lanes(params)
    traced = any(isinstance(v, jax.core.Tracer) for v in flat.as_dict().values())
    out = None if (mode == "forward" or traced) else _reverse(flat, wrt, opts, static)
    if out is None:  # forward mode: under jit/vmap, or when the tape would not fit
        fast = set(wrt) <= set(DESIGN)  # the written-out sensitivities cover the design
        out = (_solve_sensitivities if fast else _solve_with_tangents)(flat, wrt, opts, static)
    sol, grads = out
    return unflatten_lanes(sol, shape), unflatten_lanes(grads, shape)


def e_nes_and_grad(
    params: Params | None = None,
    wrt: Sequence[str] = DESIGN,
    *,
    t_end: float = 20.0,
    check: bool = True,
    **simulate_options,
) -> tuple[Any, dict[str, Any]]:
    """E_NES(t_end) and its gradient {name: dE_NES/dname} with respect to ``wrt``.

    ``wrt`` (default ``("ms", "alpha", "cs", "xs")``): NES mass, cubic stiffness,
    damping and attachment point; any other parameter may be added. ``mode`` (an
    option, default "forward"): see ``solve_and_grad``. The other options are
    ``simulate``'s.

    A run that failed (status other than ok) raises ``RuntimeError`` when the inputs
    are concrete and ``check`` is true; otherwise its values are NaN-free but
    meaningless, so use ``solve_and_grad`` to read the status of every lane.
    """
    sol, grads = solve_and_grad(params, wrt, t_end=t_end, **simulate_options)
    if check and not isinstance(sol.status, jax.core.Tracer):
        sol.raise_if_failed()
    return sol.e_nes, grads


# -- the box: design values <-> unit cube ------------------------------------------


@dataclasses.dataclass(frozen=True)
class Box:
    """Bounds of the design variables and the map to the unit cube (log for alpha)."""

    names: tuple[str, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]

    @property
    def log(self) -> np.ndarray:
        return np.array([n in LOG_SCALED for n in self.names])

    def _ends(self):
        lo, hi = np.array(self.lower), np.array(self.upper)
        log = self.log
        return np.where(log, np.log(np.where(log, lo, 1.0)), lo), np.where(log, np.log(np.where(log, hi, 1.0)), hi)

    def from_unit(self, u) -> np.ndarray:
        """(..., k) unit-cube coordinates -> design values."""
        a, b = self._ends()
        y = a + np.asarray(u) * (b - a)
        # clip: exp/log and the affine map round off just outside the bounds at the ends
        return np.clip(np.where(self.log, np.exp(y), y), self.lower, self.upper)

    def to_unit(self, x) -> np.ndarray:
        a, b = self._ends()
        x = np.asarray(x, float)
        y = np.where(self.log, np.log(np.where(self.log, x, 1.0)), x)
        return (y - a) / (b - a)

    def chain_factor(self, x) -> np.ndarray:
        """dx/du at design values x, to turn dE/dx into dE/du."""
        a, b = self._ends()
        return np.where(self.log, np.asarray(x) * (b - a), b - a)

    def contains(self, x, rtol: float = 1e-12) -> bool:
        x = np.asarray(x)
        span = np.array(self.upper) - np.array(self.lower)
        return bool(np.all(x >= np.array(self.lower) - rtol * span) & np.all(x <= np.array(self.upper) + rtol * span))


def make_box(design: Sequence[str] = DESIGN, bounds: Mapping[str, Sequence[float]] | None = None) -> Box:
    """Validated ``Box``: names to optimise and their (min, max); unset ones default."""
    design = _check_wrt(design, allowed=tuple(DEFAULT_BOUNDS))
    bounds = {} if bounds is None else dict(bounds)
    for name in bounds:
        if name not in DEFAULT_BOUNDS:
            raise ValueError(f"bounds: unknown design parameter {name!r}; known: {', '.join(DEFAULT_BOUNDS)}")
        if name not in design:
            raise ValueError(f"bounds given for {name!r}, which is not in design {design}")
    lower, upper = [], []
    for name in design:
        pair = bounds.get(name, DEFAULT_BOUNDS[name])
        try:
            lo, hi = (float(v) for v in pair)
        except (TypeError, ValueError):
            raise ValueError(f"bounds[{name!r}] must be a (min, max) pair of numbers, got {pair!r}") from None
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"bounds[{name!r}] must be finite, got {pair!r}")
        if lo >= hi:
            raise ValueError(f"bounds[{name!r}]: min ({lo}) must be < max ({hi})")
        if name == "xs" and (lo < -0.5 or hi > 0.5):
            raise ValueError(f"bounds['xs'] must lie on the beam, in [-0.5, 0.5], got {pair!r}")
        if name != "xs" and lo <= 0:
            raise ValueError(f"bounds[{name!r}]: min must be > 0, got {lo}")
        lower.append(lo)
        upper.append(hi)
    return Box(design, tuple(lower), tuple(upper))


def project_unit_box() -> optax.GradientTransformation:
    """Turn updates into ones that keep the parameters in [0, 1] (a projection, as a
    chain element, so every optax optimiser keeps the bounds without special cases)."""

    def update(updates, state, params):
        new = optax.projections.projection_box(optax.apply_updates(params, updates), 0.0, 1.0)
        return jax.tree_util.tree_map(jnp.subtract, new, params), state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


def default_optimizer(steps: int) -> optax.GradientTransformation:
    """Clip the gradient (it can spike where E_NES is rough), then Adam with a cosine
    learning-rate decay over ``steps`` (in unit-box units: 0.1 of the box per step at
    first, down to 0.005)."""
    lr = optax.cosine_decay_schedule(init_value=0.1, decay_steps=max(steps, 1), alpha=0.05)
    return optax.chain(optax.clip_by_global_norm(1.0), optax.adam(lr))


# -- the optimiser -----------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class OptimizeResult:
    """What ``optimize`` found.

    params: the best design evaluated (all starts, all iterations) as ``Params``.
    e_nes: its E_NES at the nominal shock; objective: its objective value (the
    robust objective when ``objective="robust"``, else equal to e_nes).
    history: ``xarray.Dataset`` over (iteration, start[, amplitude]): the design
    variables, e_nes, objective, the gradient of the objective in the unit box, status.
    n_simulations: runs made (each with its gradient); wall_seconds.
    """

    params: Params
    e_nes: float
    objective: float
    history: Any
    best_start: int
    best_iteration: int
    n_simulations: int
    wall_seconds: float
    design: tuple[str, ...]
    box: Box

    def summary(self) -> dict[str, Any]:
        """Host-side dict (for JSON): the optimum, its design, counts, bounds."""
        best = self.params.to_floats()
        return {
            "design": {n: best[n] for n in self.design},
            "params": best,
            "e_nes": self.e_nes,
            "objective": self.objective,
            "best_start": self.best_start,
            "best_iteration": self.best_iteration,
            "n_simulations": self.n_simulations,
            "wall_seconds": self.wall_seconds,
            "bounds": {n: [lo, hi] for n, lo, hi in zip(self.box.names, self.box.lower, self.box.upper)},
        }


def start_points(box: Box, n: int, seed: int = 0) -> np.ndarray:
    """``n`` quasi-random designs (scrambled Sobol', reproducible by ``seed``) in the
    box, shape (n, k): the default starts, to extend with designs of your own."""
    return box.from_unit(_starts(box, int(n), seed))


def _starts(box: Box, starts, seed: int) -> np.ndarray:
    """Unit-cube start points: a scrambled Sobol' set (int), or given designs."""
    if isinstance(starts, (int, np.integer)) and not isinstance(starts, bool):
        if starts < 1:
            raise ValueError(f"starts must be >= 1, got {starts}")
        from scipy.stats import qmc

        u = qmc.Sobol(len(box.names), scramble=True, seed=seed).random(int(starts))
        return np.clip(u, 0.0, 1.0)
    x = np.atleast_2d(np.asarray(starts, float))
    if x.ndim != 2 or x.shape[1] != len(box.names):
        raise ValueError(f"starts: expected an int or an array of shape (n, {len(box.names)}) for {box.names}")
    if not box.contains(x):
        raise ValueError(f"starts: every start must lie inside the bounds {dict(zip(box.names, zip(box.lower, box.upper)))}")
    return box.to_unit(x)


def _amplitudes(params: Params, objective: str, amplitudes) -> np.ndarray | None:
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
    if objective == "e_nes":
        if amplitudes is not None:
            raise ValueError('amplitudes are used only with objective="robust"')
        return None
    a_nom = max(float(params.A1), float(params.A2))
    amps = np.linspace(0.5 * a_nom, 1.5 * a_nom, 5) if amplitudes is None else np.atleast_1d(np.asarray(amplitudes, float))
    if amps.ndim != 1 or amps.size < 1 or not np.all(np.isfinite(amps)) or np.any(amps <= 0):
        raise ValueError(f"amplitudes must be positive finite shock amplitudes, got {amplitudes!r}")
    return amps


def robust_value(e, softmin: float | None):
    """Mean of E_NES over the amplitudes (last axis), or with ``softmin`` = tau the
    soft minimum -tau log mean exp(-E / tau), which tends to the worst case as tau -> 0.
    Returns (value, weights of each amplitude in its gradient)."""
    e = np.asarray(e)
    if softmin is None:
        return e.mean(-1), np.full(e.shape, 1.0 / e.shape[-1])
    z = -e / softmin
    zmax = z.max(-1, keepdims=True)
    w = np.exp(z - zmax)
    value = -softmin * (np.log(w.mean(-1)) + zmax[..., 0])
    return value, w / w.sum(-1, keepdims=True)


def _checkpoint_key(params, box, objective, amps, softmin, steps, u0, t_end, simulate_options) -> str:
    """Fingerprint of everything that decides the iterates (the optimizer excepted)."""
    record = {
        "params": params.to_floats(), "names": box.names, "lower": box.lower, "upper": box.upper,
        "objective": objective, "amplitudes": None if amps is None else np.asarray(amps).tolist(),
        "softmin": softmin, "steps": steps, "starts": np.asarray(u0).tolist(), "t_end": t_end,
        "options": {k: repr(v) for k, v in sorted(simulate_options.items())},
    }  # fmt: skip
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()


def _save_checkpoint(path: pathlib.Path, key: str, u, state, rec, elapsed: float) -> None:
    leaves = jax.tree_util.tree_leaves(state)
    arrays = {f"state_{i}": np.asarray(v) for i, v in enumerate(leaves)}
    arrays |= {f"rec_{k}": np.stack(v) for k, v in rec.items()}
    import io

    buf = io.BytesIO()
    np.savez(buf, key=np.array(key), u=np.asarray(u), elapsed=np.array(elapsed), **arrays)
    atomic_write_bytes(path, buf.getvalue())


def _load_checkpoint(path: pathlib.Path, key: str, state_like):
    with np.load(path) as f:
        if str(f["key"]) != key:
            raise ValueError(f"checkpoint {str(path)!r} was made with other settings (params, design, bounds, "
                             "objective, starts, steps or options); remove it or choose another file")  # fmt: skip
        treedef = jax.tree_util.tree_structure(state_like)
        state = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(f[f"state_{i}"]) for i in range(treedef.num_leaves)])
        rec = {k[4:]: list(f[k]) for k in f.files if k.startswith("rec_")}
        return np.asarray(f["u"]), state, rec, float(f["elapsed"])


def optimize(
    params: Params | None = None,
    design: Sequence[str] = DESIGN,
    bounds: Mapping[str, Sequence[float]] | None = None,
    *,
    objective: str = "e_nes",
    amplitudes=None,
    softmin: float | None = None,
    optimizer: optax.GradientTransformation | None = None,
    steps: int = 24,
    starts=8,
    seed: int = 0,
    t_end: float = 20.0,
    progress: bool = True,
    checkpoint: str | os.PathLike | None = None,
    **simulate_options,
) -> OptimizeResult:
    """Maximise E_NES (or a robust version) over the NES design, from several starts.

    params: the structure and the shock; its design fields are only the default for
        the names not optimised. design: names to optimise (subset of ms, alpha, cs,
        xs). bounds: {name: (min, max)}; defaults ms [0.01, 0.1], alpha [10, 1e4]
        (optimised in log space), cs [0.01, 1], xs [-0.5, 0.5].
    objective: "e_nes" (E_NES at t_end for the given shock) or "robust": the mean of
        E_NES over shock ``amplitudes`` (both edges' amplitudes scaled together, their
        ratio kept; default 5 values from 0.5 to 1.5 times the nominal one), or its
        soft minimum with ``softmin`` = tau (all amplitudes run as lanes of one call).
    optimizer: an optax ``GradientTransformation`` acting in the unit box (default:
        ``default_optimizer(steps)``); a projection onto the box is appended.
    steps: gradient evaluations per start (one more evaluates the last iterate).
    starts: number of quasi-random (Sobol', ``seed``) starts, or an array (n, k) of
        start designs. All starts run as lanes of one vectorised solve per iteration.
    checkpoint: a file (.npz) written atomically after every iteration; rerunning with
        the same arguments resumes from it (and refuses one made with other settings).
    Returns an ``OptimizeResult``; failed lanes (status not ok) are reported in
    ``history.status``, take no step and can never be the optimum.
    """
    import xarray as xr
    from tqdm.auto import tqdm

    params = Params() if params is None else params
    box = make_box(design, bounds)
    steps = int(steps)
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    amps = _amplitudes(params, objective, amplitudes)
    if softmin is not None and (amps is None or not (math.isfinite(softmin) and softmin > 0)):
        raise ValueError("softmin must be a positive number, and is used only with objective='robust'")
    u = _starts(box, starts, seed)
    n_starts, k = u.shape
    opt = optax.chain(default_optimizer(steps) if optimizer is None else optimizer, project_unit_box())
    # Validate everything (and build the static options) before any compile.
    prepare(params, t_end=t_end, **simulate_options)

    n_amp = 1 if amps is None else amps.size
    a_ratio = (np.array([float(params.A1), float(params.A2)]) / max(float(params.A1), float(params.A2)))

    def lanes_for(x: np.ndarray) -> Params:
        values = {n: np.repeat(x[:, i], n_amp) for i, n in enumerate(box.names)}
        if amps is not None:
            a = np.tile(amps, n_starts)
            values |= {"A1": a * a_ratio[0], "A2": a * a_ratio[1]}
        return params.replace(**{n: np.asarray(v) for n, v in values.items()})

    state = jax.vmap(opt.init)(jnp.asarray(u))
    update = jax.jit(jax.vmap(opt.update))

    rec = {key: [] for key in ("u", "x", "e", "obj", "grad", "status")}
    elapsed = 0.0
    if checkpoint is not None:
        checkpoint = pathlib.Path(checkpoint)
        ckpt_key = _checkpoint_key(params, box, objective, amps, softmin, steps, u, t_end, simulate_options)
        if checkpoint.exists():
            u, state, rec, elapsed = _load_checkpoint(checkpoint, ckpt_key, state)
    t0 = time.perf_counter()
    done = len(rec["u"])
    bar = tqdm(total=steps + 1, initial=done, desc="optimize", unit="it", disable=not progress)
    best = max([-np.inf] + [float(np.max(np.where(s == 0, o, -np.inf))) for o, s in zip(rec["obj"], rec["status"])])
    for it in range(done, steps + 1):
        x = box.from_unit(u)
        sol, grads = solve_and_grad(lanes_for(x), box.names, t_end=t_end, **simulate_options)
        e = np.asarray(sol.e_nes).reshape(n_starts, n_amp)
        status = np.asarray(sol.status).reshape(n_starts, n_amp) & ~INACCURATE
        de_dx = np.stack([np.asarray(grads[n]).reshape(n_starts, n_amp) for n in box.names], -1)
        if amps is None:
            obj, weights = e[:, 0], np.ones((n_starts, 1))
        else:
            obj, weights = robust_value(e, softmin)
        g_u = np.einsum("sa,sak->sk", weights, de_dx) * box.chain_factor(x)
        failed = np.any(status != 0, axis=1) | ~np.isfinite(obj) | ~np.all(np.isfinite(g_u), axis=1)
        g_u = np.where(failed[:, None], 0.0, g_u)
        for key, val in zip(rec, (u, x, e, obj, g_u, np.bitwise_or.reduce(status, axis=1))):
            rec[key].append(np.array(val))
        best = max(best, float(np.where(failed, -np.inf, obj).max()))
        bar.set_postfix(best=f"{best:.4f}")
        bar.update()
        if it < steps:
            # optax minimises: descend on -objective.
            upd, state = update(jnp.asarray(-g_u), state, jnp.asarray(u))
            u = np.clip(np.asarray(optax.apply_updates(jnp.asarray(u), upd)), 0.0, 1.0)  # clip: round-off only
        if checkpoint is not None:
            _save_checkpoint(checkpoint, ckpt_key, u, state, rec, elapsed + time.perf_counter() - t0)
    bar.close()
    wall = elapsed + time.perf_counter() - t0

    H = {key: np.stack(val) for key, val in rec.items()}  # (iteration, start, ...)
    score = np.where((H["status"] == 0) & np.isfinite(H["obj"]), H["obj"], -np.inf)
    if not np.isfinite(score).any():
        raise RuntimeError("optimize: every evaluation failed; see history.status for why")
    best_it, best_start = np.unravel_index(np.argmax(score), score.shape)
    x_best = H["x"][best_it, best_start]
    best_params = params.replace(**{n: float(v) for n, v in zip(box.names, x_best)})
    e_nominal = H["e"][best_it, best_start]
    if amps is not None:
        # The nominal shock's E_NES of the best robust design (one extra run).
        from nesjax.simulate import simulate

        e_best = float(simulate(best_params, t_end=t_end, **simulate_options).raise_if_failed().e_nes)
    else:
        e_best = float(e_nominal[0])

    coords = {"iteration": np.arange(steps + 1), "start": np.arange(n_starts), "name": list(box.names)}
    data = {
        "e_nes": (("iteration", "start"), H["e"][..., 0]) if amps is None else (("iteration", "start", "amplitude"), H["e"]),
        "objective": (("iteration", "start"), H["obj"]),
        "status": (("iteration", "start"), H["status"]),
        "grad_unit": (("iteration", "start", "name"), H["grad"]),
        "unit": (("iteration", "start", "name"), H["u"]),
    }
    data |= {n: (("iteration", "start"), H["x"][..., i]) for i, n in enumerate(box.names)}
    if amps is not None:
        coords["amplitude"] = amps
    history = xr.Dataset(
        data, coords=coords,
        attrs={"objective": objective, "softmin": -1.0 if softmin is None else softmin, "seed": seed,
               **{f"lower_{n}": lo for n, lo in zip(box.names, box.lower)},
               **{f"upper_{n}": hi for n, hi in zip(box.names, box.upper)}},
    )  # fmt: skip
    return OptimizeResult(
        params=best_params,
        e_nes=e_best,
        objective=float(H["obj"][best_it, best_start]),
        history=history,
        best_start=int(best_start),
        best_iteration=int(best_it),
        n_simulations=int((steps + 1) * n_starts * n_amp),
        wall_seconds=wall,
        design=box.names,
        box=box,
    )
