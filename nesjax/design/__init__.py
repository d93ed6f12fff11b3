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
import math
import os
import time
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from nesjax.design import checkpoints
from nesjax.engine import (
    DEFAULT_ACCURACY,
    DEFAULT_RTOL,
    INACCURATE,
    MAX_REFINE,
    Controller,
    Forward,
    Reverse,
    SaveAt,
    Scheme,
    Solution,
    make_controller,
    make_scheme,
    plan,
    solve,
)
from nesjax.params import PARAM_NAMES, Params, as_system, in_form_of, paper_labels, paper_values
from nesjax.physics import System
from nesjax.physics.inputs import check_input
from nesjax.physics.system import resolve

DESIGN = ("ms", "alpha", "cs", "xs")
SYSTEM_DESIGN = ("nes[0].mass", "nes[0].alpha", "nes[0].damping", "nes[0].at")
DEFAULT_BOUNDS: dict[str, tuple[float, float]] = {
    "ms": (0.01, 0.1),  # a realistic mass budget: 1 to 10 % of the beam's mass
    "alpha": (10.0, 1e4),
    "cs": (0.01, 1.0),
    "xs": (-0.5, 0.5),
}
# the same bounds under the leaf paths of a system's first NES
DEFAULT_BOUNDS |= {"nes[0].mass": DEFAULT_BOUNDS["ms"], "nes[0].alpha": DEFAULT_BOUNDS["alpha"],
                   "nes[0].damping": DEFAULT_BOUNDS["cs"], "nes[0].at": DEFAULT_BOUNDS["xs"]}  # fmt: skip
LOG_SCALED = frozenset({"alpha"})  # optimised in log space (spans decades); so is every "*.alpha" leaf
OBJECTIVES = ("e_nes", "robust", "peak")
GRAD_MODES = ("forward", "reverse")
GRADIENT_NAMES = PARAM_NAMES


def _check_wrt(wrt: Sequence[str], system: System | None = None, allowed: Sequence[str] | None = None) -> tuple[str, ...]:
    """The names to differentiate with respect to: ``Params`` fields (and k, c, A, T),
    or for a ``System`` any leaf path or paper alias resolving on it."""
    if isinstance(wrt, str):
        wrt = (wrt,)
    wrt = tuple(wrt)
    if not wrt:
        raise ValueError("wrt must name at least one parameter")
    for name in wrt:
        if allowed is not None:
            if name not in allowed:
                raise ValueError(f"wrt: cannot differentiate with respect to {name!r}; choose from {', '.join(allowed)}")
        elif system is not None:
            try:
                resolve(system, name)
            except ValueError as exc:
                raise ValueError(f"wrt: {exc}") from None
    if len(set(wrt)) != len(wrt):
        raise ValueError(f"wrt names a parameter twice: {wrt}")
    return wrt


def system_design(system: System) -> tuple[str, ...]:
    """The default design of a ``System``: its first NES's mass, alpha and damping, and
    its position when that is a number (a named point cannot move); named as the paper
    names them (ms, alpha, cs, xs) in a system of the paper's form.

    Raises:
        ValueError: the first absorber is not an ``NES`` (name the leaves instead).
    """
    if not system.nes or type(system.nes[0]).__name__ != "NES":
        raise ValueError("design: the default design is an NES's (mass, alpha, damping, at); this system has "
                         "none first: name the leaves to optimise (design=...) and their bounds")
    paths = SYSTEM_DESIGN[: 4 if not isinstance(system.nes[0].at, str) else 3]
    labels = paper_labels(system) if paper_values(system) is not None else {}
    return tuple(labels.get(p, p) for p in paths)


def solve_and_grad(
    params: Params | System | None = None,
    wrt: Sequence[str] = DESIGN,
    *,
    t_end: float = 20.0,
    mode: str = "forward",
    n_modes: int = 7,
    rtol: float = DEFAULT_RTOL,
    dt: float | None = None,
    dt0: float | None = None,
    dt_min: float = 1e-9,
    dt_max: float = 0.05,
    max_steps: int | None = None,
    scheme: str | Scheme = "yoshida4",
    cubic: str | None = None,
    group_size: int = 0,
    n_samples: int | None = None,
    save_every: float | None = None,
    controller: Controller | None = None,
) -> tuple[Solution, dict[str, Any]]:
    """The full ``Solution`` (status included) and {name: dE_NES/dname}.

    Args:
        params: the paper's ``Params`` or any ``System``; leaves may be batched
            (every output then has the batch shape).
        wrt: names to differentiate with respect to: ``Params`` fields (default: the
            NES design ``("ms", "alpha", "cs", "xs")``; ``k``, ``c``, ``A``, ``T``
            set both edges), or for a ``System`` any leaf path (``"nes[1].alpha"``,
            ``"structure.k1"``, ``"loads[0].amplitude"``) or paper alias.
        t_end: final time.
        mode: "forward" (default: sensitivities carried through the loop, written out
            for one NES's design, jvp for any other leaf) or "reverse" (a tape of the
            accepted steps walked backwards with the step's vjp; forward mode is used
            instead under jit/vmap or when the tape would exceed 1.5 GiB). Both give
            the same derivative of the discrete scheme (tested to 1e-9).
        group_size: tangents stacked per group in the written-out forward mode
            (0: the default, pairs).
        n_modes: as for ``simulate``.
        rtol: as for ``simulate``.
        dt: as for ``simulate``.
        dt0: as for ``simulate``.
        dt_min: as for ``simulate``.
        dt_max: as for ``simulate``.
        max_steps: as for ``simulate``.
        scheme: as for ``simulate``.
        cubic: as for ``simulate``.
        n_samples: refused (no time series here).
        save_every: refused.
        controller: as for ``simulate`` (instead of rtol, dt, dt0, dt_min, dt_max).

    Returns:
        (Solution, {name: derivative of E_NES}) with the batch shape.

    Raises:
        ValueError: unknown names, bad options.
    """
    if n_samples or save_every:
        raise ValueError("solve_and_grad computes no time series: drop n_samples/save_every")
    system = as_system(params, n_modes)
    check_input(system)
    wrt = _check_wrt(wrt, system)
    if mode not in GRAD_MODES:
        raise ValueError(f"mode must be one of {GRAD_MODES}, got {mode!r}")
    controller = make_controller(rtol=rtol, dt=dt, dt0=dt0, dt_min=dt_min, dt_max=dt_max, controller=controller)
    paths = {name: resolve(system, name) for name in wrt}
    leaves = tuple(dict.fromkeys(p for ps in paths.values() for p in ps))  # distinct leaf paths
    adjoint = Forward(leaves, int(group_size)) if mode == "forward" else Reverse(leaves)
    sol = solve(system, t_end=t_end, scheme=make_scheme(scheme, cubic), controller=controller, max_steps=max_steps,
                adjoint=adjoint)  # fmt: skip
    grads = {name: sum(sol.gradients[p] for p in ps) for name, ps in paths.items()}  # k = both supports: the sum
    return sol, grads


def e_nes_and_grad(
    params: Params | System | None = None,
    wrt: Sequence[str] = DESIGN,
    *,
    t_end: float = 20.0,
    check: bool = True,
    **options,
) -> tuple[Any, dict[str, Any]]:
    """E_NES(t_end) and its gradient {name: dE_NES/dname} with respect to ``wrt``.

    Args:
        params: see ``solve_and_grad``.
        wrt: see ``solve_and_grad``.
        t_end: final time.
        check: raise when a run failed (concrete inputs only).
        **options: ``solve_and_grad``'s (``mode``, ``rtol``, ``dt``, ...).

    Returns:
        (E_NES, {name: derivative}) with the batch shape.

    Raises:
        RuntimeError: a run failed (status other than ok) and ``check`` is true;
            otherwise its values are meaningless: read the status with
            ``solve_and_grad``.
        ValueError: unknown names, bad options.
    """
    sol, grads = solve_and_grad(params, wrt, t_end=t_end, **options)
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
        return np.array([n in LOG_SCALED or n.endswith(".alpha") for n in self.names])

    def _ends(self):
        lo, hi = np.array(self.lower), np.array(self.upper)
        log = self.log
        return np.where(log, np.log(np.where(log, lo, 1.0)), lo), np.where(log, np.log(np.where(log, hi, 1.0)), hi)

    def from_unit(self, u) -> np.ndarray:
        """(..., k) unit-cube coordinates -> design values."""
        a, b = self._ends()
        y = a + np.asarray(u) * (b - a)
        # clip: exp/log and the affine map round off just outside the bounds at the ends
        return np.clip(np.where(self.log, np.exp(np.where(self.log, y, 0.0)), y), self.lower, self.upper)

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


def make_box(design: Sequence[str] = DESIGN, bounds: Mapping[str, Sequence[float]] | None = None,
             system: System | None = None) -> Box:  # fmt: skip
    """Validated ``Box``: names to optimise and their (min, max); unset ones default
    (the NES design: ms, alpha, cs, xs, or the paths of a system's first NES). For a
    ``System`` any leaf may be a design variable, with bounds given.

    Raises:
        ValueError: unknown names, bounds for names not optimised, bad bounds.
    """
    bounds = {} if bounds is None else dict(bounds)
    if system is None:
        design = _check_wrt(design, allowed=DESIGN)
    else:
        design = _check_wrt(design, system)
        for name in design:
            if name not in DEFAULT_BOUNDS and name not in bounds:
                raise ValueError(f"bounds: give (min, max) for {name!r} (defaults exist for {', '.join(DEFAULT_BOUNDS)})")
    for name in bounds:
        if system is None and name not in DEFAULT_BOUNDS:
            raise ValueError(f"bounds: unknown design parameter {name!r}; known: {', '.join(DESIGN)}")
        if name not in design:
            raise ValueError(f"bounds given for {name!r}, which is not in design {design}")
    lower, upper = [], []
    for name in design:
        pair = bounds[name] if name in bounds else DEFAULT_BOUNDS[name]
        try:
            lo, hi = (float(v) for v in pair)
        except (TypeError, ValueError):
            raise ValueError(f"bounds[{name!r}] must be a (min, max) pair of numbers, got {pair!r}") from None
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"bounds[{name!r}] must be finite, got {pair!r}")
        if lo >= hi:
            raise ValueError(f"bounds[{name!r}]: min ({lo}) must be < max ({hi})")
        position = name in ("xs",) or name.endswith(".at")
        if position and (lo < -0.5 or hi > 0.5):
            raise ValueError(f"bounds[{name!r}] must lie on the beam, in [-0.5, 0.5], got {pair!r}")
        if not position and lo <= 0 and (system is None or name in DEFAULT_BOUNDS or name.endswith(".alpha")):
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

    Attributes:
        params: the best design evaluated (all starts, all iterations), a ``Params``
            or a ``System`` like the one optimised.
        e_nes: its E_NES at the nominal shock.
        objective: its objective value (the robust objective when
            ``objective="robust"``, else equal to e_nes).
        history: ``xarray.Dataset`` over (iteration, start[, amplitude]): the design
            variables, e_nes, objective, the gradient of the objective in the unit
            box, status.
        best_start: the start the best design came from.
        best_iteration: the iteration it was found at.
        n_simulations: runs made (each with its gradient).
        wall_seconds: the optimisation's wall time.
        design: the names of the design variables.
        box: the bounds and their log/linear scaling.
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
        """Host-side dict (for JSON): the optimum, its design, counts, bounds.

        Returns:
            A dict of plain Python values.
        """
        return {
            "design": {n: float(self.history[n].values[self.best_iteration, self.best_start]) for n in self.design},
            "params": self.params.to_floats(),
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

        # The first n points of the next power-of-two set: the same points as
        # random(n), without scipy's warning that n is not a power of two.
        m = max(0, math.ceil(math.log2(int(starts))))
        u = qmc.Sobol(len(box.names), scramble=True, seed=seed).random_base2(m)[: int(starts)]
        return np.clip(u, 0.0, 1.0)
    x = np.atleast_2d(np.asarray(starts, float))
    if x.ndim != 2 or x.shape[1] != len(box.names):
        raise ValueError(f"starts: expected an int or an array of shape (n, {len(box.names)}) for {box.names}")
    if not box.contains(x):
        raise ValueError(f"starts: every start must lie inside the bounds {dict(zip(box.names, zip(box.lower, box.upper)))}")
    return box.to_unit(x)


def _amplitude_leaves(system: System) -> tuple[list[str], np.ndarray]:
    """The paths of the shock amplitudes a robust objective scales together (their
    ratio kept): every force load's amplitude."""
    names = [f"loads[{i}].amplitude" for i, ld in enumerate(system.loads) if hasattr(ld, "amplitude")]
    if not names:
        return [], np.ones(0)
    return names, np.array([float(system.get(n)) for n in names])


def _amplitudes(system: System, objective: str, amplitudes) -> np.ndarray | None:
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
    if objective == "e_nes":
        if amplitudes is not None:
            raise ValueError('amplitudes are used only with objective="robust"')
        return None
    names, values = _amplitude_leaves(system)
    if not names:
        raise ValueError("objective='robust' needs loads with an amplitude to scale")
    a_nom = float(np.max(np.abs(values)))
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
    client=None,
    omega=None,
    output: str | None = None,
    harmonics: int | str = 5,
    **simulate_options,
) -> OptimizeResult:
    """Maximise E_NES (or a robust version) over the NES design, from several starts;
    or (``objective="peak"``) minimise the peak of the forced response over a band.

    Args:
        params: the structure and the shock (``Params`` or a ``System``); its design
            values are the default of the names not optimised.
        design: names to optimise: leaf paths or the paper's names (ms, alpha, cs, xs
            have default bounds; any other leaf needs its bounds). Default: the first
            NES's mass, alpha, damping and (numeric) position, named ms, alpha, cs, xs
            in a system of the paper's form (``Params``), else by path.
        bounds: {name: (min, max)}; defaults ms [0.01, 0.1], alpha [10, 1e4]
            (optimised in log space), cs [0.01, 1], xs [-0.5, 0.5].
        objective: "e_nes" (E_NES at t_end for the given shock), "robust": the mean
            of E_NES over shock ``amplitudes``, or "peak": the largest amplitude of
            ``output`` along the forced-response curve over the band ``omega`` (the
            system's one ``Harmonic`` load; harmonic balance with ``harmonics``),
            minimised; with ``amplitudes`` (forcing amplitudes) its worst case over
            them (``nesjax.peak_design``). ``objective`` and ``history.objective``
            then hold the peak itself, ``e_nes`` is NaN.
        amplitudes: the robust objective's shock amplitudes (both edges scaled
            together, their ratio kept; default 5 values from 0.5 to 1.5 times the
            nominal one), all run as lanes of one call.
        softmin: with "robust", a soft minimum with this temperature instead of the mean.
        optimizer: an optax ``GradientTransformation`` acting in the unit box
            (default ``default_optimizer(steps)``); a projection onto the box is appended.
        steps: gradient evaluations per start (one more evaluates the last iterate).
        starts: number of quasi-random (Sobol', ``seed``) starts, or an array (n, k)
            of start designs; all starts run as lanes of one solve per iteration.
        seed: seed of the Sobol' starts.
        t_end: final time of every run.
        progress: a progress bar.
        checkpoint: a file (.npz) written atomically after every iteration; rerunning
            with the same arguments resumes from it (and refuses one made with other
            settings). Not with ``client``.
        client: a ``distributed.Client`` or a scheduler address: each start is a task
            on that cluster (``nesjax.cluster``), its whole descent on one worker;
            the same result as without a client (every start's lanes have their own
            clock, so a start's numbers do not depend on the others).
        omega: the band (lo, hi) of the "peak" objective.
        output: the "peak" objective's output (default: the structure's first point).
        harmonics: the "peak" objective's harmonics (a count, or "auto").
        **simulate_options: ``solve_and_grad``'s (rtol, dt, n_modes, ...).

    Returns:
        An ``OptimizeResult``; failed lanes (status not ok) are reported in
        ``history.status``, take no step and can never be the optimum.

    Raises:
        ValueError: bad names, bounds, starts, steps or options, before any compile.
        RuntimeError: every evaluation failed.
    """
    params = Params() if params is None else params
    system = as_system(params, simulate_options.get("n_modes", 7))  # the model given, as the System it runs
    if tuple(design) == DESIGN:
        design = system_design(system)
    box = make_box(design, bounds, system)
    if objective == "peak":
        return _optimize_peak(params, system, box, amplitudes, optimizer, steps, starts, seed, progress, checkpoint,
                              client, omega, output, harmonics, simulate_options)  # fmt: skip
    steps, amps, checkpoint = _check_e_nes_options(system, objective, amplitudes, softmin, steps, omega, output,
                                                   checkpoint, client)  # fmt: skip
    u = _starts(box, starts, seed)
    n_starts, k = u.shape
    opt = optax.chain(default_optimizer(steps) if optimizer is None else optimizer, project_unit_box())
    _check_run(system, t_end, simulate_options)  # everything validated before any compile
    n_amp = 1 if amps is None else amps.size
    state = jax.vmap(opt.init)(jnp.asarray(u))
    rec = {key: [] for key in ("u", "x", "e", "obj", "grad", "status")}
    elapsed, save = 0.0, None
    if checkpoint is not None:  # resume from it, and save every iteration to it
        ckpt_key = checkpoints.key(params, box, objective, amps, softmin, steps, u, t_end, simulate_options)
        u, state, rec, elapsed = checkpoints.resume(checkpoint, ckpt_key, u, state, rec)
        save = functools.partial(checkpoints.save, checkpoint, ckpt_key)

    if client is not None:
        H, wall = _starts_on_cluster(client, system, box, amps, softmin, opt, steps, u, t_end, simulate_options,
                                     progress)  # fmt: skip
    else:
        H, wall = descend(system, box, amps, softmin, opt, steps, u, t_end, simulate_options, progress,
                          state=state, rec=rec, elapsed=elapsed, save=save)  # fmt: skip
    return _e_nes_result(params, system, H, box, amps, objective, softmin, seed, int((steps + 1) * n_starts * n_amp),
                         wall, t_end, simulate_options)  # fmt: skip


def _e_nes_result(params, system, H, box, amps, objective, softmin, seed, n_simulations, wall, t_end,
                  simulate_options) -> OptimizeResult:  # fmt: skip
    """The ``OptimizeResult`` of a descent's history ``H`` (its best iterate rerun)."""
    best_it, best_start, best_system, e_best = _best(H, system, box, amps, t_end, simulate_options)
    return OptimizeResult(
        params=in_form_of(params, best_system),
        e_nes=e_best,
        objective=float(H["obj"][best_it, best_start]),
        history=_history(H, box, amps, objective, softmin, seed),
        best_start=int(best_start),
        best_iteration=int(best_it),
        n_simulations=n_simulations,
        wall_seconds=wall,
        design=box.names,
        box=box,
    )


def _check_e_nes_options(system: System, objective: str, amplitudes, softmin, steps, omega, output, checkpoint,
                         client):  # fmt: skip
    """The E_NES objectives' options, checked: (steps, shock amplitudes or None,
    checkpoint path or None)."""
    if client is not None and checkpoint is not None:
        raise ValueError("checkpoint: not with client= (each start runs whole on one worker); drop one of them")
    if omega is not None or output is not None:
        raise ValueError('omega and output are used only with objective="peak"')
    steps = int(steps)
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    amps = _amplitudes(system, objective, amplitudes)
    if softmin is not None and (amps is None or not (math.isfinite(softmin) and softmin > 0)):
        raise ValueError("softmin must be a positive number, and is used only with objective='robust'")
    return steps, amps, (checkpoints.check_path(checkpoint) if checkpoint is not None else None)


def _optimize_peak(params, system, box, amplitudes, optimizer, steps, starts, seed, progress, checkpoint, client,
                   omega, output, harmonics, simulate_options) -> OptimizeResult:  # fmt: skip
    """``optimize(objective="peak")``: every option checked first, then the same optax
    loop in the unit box with ``nesjax.peak_design``'s evaluation."""
    from nesjax.peak_design import check_peak_objective, peak_evaluator

    band, amps, output, harmonics = check_peak_objective(system, omega, amplitudes, output, harmonics)
    for what, value in (("checkpoint", checkpoint), ("client", client)):
        if value is not None:
            raise ValueError(f'{what}: not with objective="peak" (its curves run here, one start after another)')
    if simulate_options:
        raise ValueError(f'objective="peak" takes no simulation options, got {sorted(simulate_options)}')
    steps = int(steps)
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    u = _starts(box, starts, seed)
    opt = optax.chain(default_optimizer(steps) if optimizer is None else optimizer, project_unit_box())
    state = jax.vmap(opt.init)(jnp.asarray(u))
    rec = {key: [] for key in ("u", "x", "e", "obj", "grad", "status")}
    evaluate = peak_evaluator(system, box.names, box.chain_factor, band, amps, output, harmonics)
    wall = _iterate(u, state, rec, 0.0, steps, box, evaluate, jax.jit(jax.vmap(opt.update)), None, progress)
    H = {key: np.stack(val) for key, val in rec.items()}
    score = np.where((H["status"] == 0) & np.isfinite(H["obj"]), H["obj"], -np.inf)
    if not np.isfinite(score).any():
        raise RuntimeError("optimize: every evaluation failed; see history.status for why")
    best_it, best_start = np.unravel_index(np.argmax(score), score.shape)
    best = system.replace(**{n: float(v) for n, v in zip(box.names, H["x"][best_it, best_start])})
    H["obj"] = -H["obj"]  # the peak itself, minimised
    history = _history(H, box, None if amps is None else amps, "peak", None, seed)
    history = history.rename({"e_nes": "peak"}) if "e_nes" in history else history
    history.attrs.update(omega_low=band[0], omega_high=band[1], output=output, minimised=1)
    return OptimizeResult(params=in_form_of(params, best), e_nes=float("nan"),
                          objective=float(H["obj"][best_it, best_start]), history=history,
                          best_start=int(best_start), best_iteration=int(best_it),
                          n_simulations=int((steps + 1) * u.shape[0] * (1 if amps is None else amps.size)),
                          wall_seconds=wall, design=box.names, box=box)  # fmt: skip


def descend(system: System, box: Box, amps, softmin, opt, steps: int, u: np.ndarray, t_end, simulate_options,
            progress: bool = False, *, state=None, rec=None, elapsed: float = 0.0, save=None) -> tuple[dict, float]:  # fmt: skip
    """The descent of the starts ``u`` (unit box, (starts, k)), all as lanes of one
    solve per iteration: the history {u, x, e, obj, grad, status} as arrays
    (iteration, start, ...) and the wall time (a cluster task: one start's)."""
    n_starts = u.shape[0]
    lanes_for = _lanes(system, box, amps, n_starts)
    if state is None:
        state = jax.vmap(opt.init)(jnp.asarray(u))
    if rec is None:
        rec = {key: [] for key in ("u", "x", "e", "obj", "grad", "status")}

    def evaluate(x):
        return _evaluate(lanes_for(x), x, box, amps, softmin, n_starts, t_end, simulate_options)

    wall = _iterate(u, state, rec, elapsed, steps, box, evaluate, jax.jit(jax.vmap(opt.update)), save, progress)
    return {key: np.stack(val) for key, val in rec.items()}, wall


def _starts_on_cluster(client, system, box, amps, softmin, opt, steps, u, t_end, simulate_options, progress):
    """Every start's descent as a task (``nesjax.cluster.run_tasks``), the histories
    joined along the start axis; the wall time of the whole."""
    from tqdm.auto import tqdm

    from nesjax.cluster import client_for, run_tasks

    t0 = time.perf_counter()
    bar = tqdm(total=u.shape[0], desc="optimize (starts)", unit="start", disable=not progress)
    with client_for(client) as c:
        parts = run_tasks(c, descend, ((system, box, amps, softmin, opt, steps, u[i : i + 1], t_end, simulate_options)
                                       for i in range(u.shape[0])),
                          name="optimize", on_result=lambda i, _: bar.update())  # fmt: skip
    bar.close()
    H = {key: np.concatenate([h[key] for h, _ in parts], axis=1) for key in parts[0][0]}
    return H, time.perf_counter() - t0


def _iterate(u, state, rec: dict, elapsed: float, steps: int, box: Box, evaluate, update, save, progress: bool) -> float:
    """Iterations ``len(rec["u"])`` .. ``steps`` (appended to ``rec``): evaluate every
    start, take one optax step in the unit box, checkpoint (``save``); the wall time,
    earlier runs' included."""
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    done = len(rec["u"])
    bar = tqdm(total=steps + 1, initial=done, desc="optimize", unit="it", disable=not progress)
    best = max([-np.inf] + [float(np.max(np.where(s == 0, o, -np.inf))) for o, s in zip(rec["obj"], rec["status"])])
    for it in range(done, steps + 1):
        x = box.from_unit(u)
        e, obj, g_u, status, failed = evaluate(x)
        for key, val in zip(rec, (u, x, e, obj, g_u, np.bitwise_or.reduce(status, axis=1))):
            rec[key].append(np.array(val))
        best = max(best, float(np.where(failed, -np.inf, obj).max()))
        bar.set_postfix(best=f"{best:.4f}")
        bar.update()
        if it < steps:
            # optax minimises: descend on -objective.
            upd, state = update(jnp.asarray(-g_u), state, jnp.asarray(u))
            u = np.clip(np.asarray(optax.apply_updates(jnp.asarray(u), upd)), 0.0, 1.0)  # clip: round-off only
        if save is not None:
            save(u, state, rec, elapsed + time.perf_counter() - t0)
    bar.close()
    return elapsed + time.perf_counter() - t0


def _best(H: dict, system: System, box: Box, amps, t_end, simulate_options):
    """(iteration, start, design, E_NES) of the best successful evaluation; for a
    robust objective the E_NES of the nominal shock (one extra run)."""
    score = np.where((H["status"] == 0) & np.isfinite(H["obj"]), H["obj"], -np.inf)
    if not np.isfinite(score).any():
        raise RuntimeError("optimize: every evaluation failed; see history.status for why")
    best_it, best_start = np.unravel_index(np.argmax(score), score.shape)
    best = system.replace(**{n: float(v) for n, v in zip(box.names, H["x"][best_it, best_start])})
    if amps is None:
        return best_it, best_start, best, float(H["e"][best_it, best_start][0])
    # the nominal shock's E_NES as simulate gives it: estimated, refined where unsure
    sol = solve(best, t_end=t_end, **_engine_options(simulate_options), estimate=True, accuracy=DEFAULT_ACCURACY,
                refine=MAX_REFINE)  # fmt: skip
    return best_it, best_start, best, float(sol.raise_if_failed().e_nes)


def _engine_options(simulate_options) -> dict:
    """``solve``'s scheme, controller and max_steps from ``simulate``'s options."""
    return dict(scheme=make_scheme(simulate_options.get("scheme", "yoshida4"), simulate_options.get("cubic")),
                controller=make_controller(**{k: v for k, v in simulate_options.items()
                                              if k in ("rtol", "dt", "dt0", "dt_min", "dt_max", "controller")}),
                max_steps=simulate_options.get("max_steps"))  # fmt: skip


def _check_run(system: System, t_end, simulate_options) -> None:
    """The run's input and options, validated on the host (``ValueError`` naming them;
    a keyword ``solve_and_grad`` does not take, or one ``optimize`` sets itself, is a
    ``TypeError`` naming it)."""
    import inspect

    taken = set(inspect.signature(solve_and_grad).parameters) - {"params", "wrt", "t_end"}
    unknown = sorted(set(simulate_options) - taken)
    if unknown:
        hint = " (the names to optimise are design=)" if "wrt" in unknown else ""
        raise TypeError(f"optimize: unknown option {unknown[0]!r}{hint}; the run's options are "
                        f"{', '.join(sorted(taken))}")  # fmt: skip
    check_input(system)
    plan(system, t_end=t_end, saveat=SaveAt(), **_engine_options(simulate_options))


def _lanes(system: System, box: Box, amps, n_starts: int):
    """x (starts, k) -> the batch of designs one iteration runs: every start, and for a
    robust objective every shock amplitude (the amplitudes' ratio kept)."""
    n_amp = 1 if amps is None else amps.size
    amp_names, amp_values = _amplitude_leaves(system)
    a_ratio = amp_values / np.max(np.abs(amp_values)) if amp_values.size else amp_values

    def lanes_for(x: np.ndarray):
        values = {n: np.repeat(x[:, i], n_amp) for i, n in enumerate(box.names)}
        if amps is not None:
            a = np.tile(amps, n_starts)
            values |= {n: a * r for n, r in zip(amp_names, a_ratio)}
        return system.replace(**{n: np.asarray(v) for n, v in values.items()})

    return lanes_for


def _evaluate(batch, x, box: Box, amps, softmin, n_starts: int, t_end, simulate_options):
    """One iteration's E_NES (starts, amplitudes), objective, gradient in the unit box
    (zero where a run failed), status and failed starts."""
    n_amp = 1 if amps is None else amps.size
    sol, grads = solve_and_grad(batch, box.names, t_end=t_end, **simulate_options)
    e = np.asarray(sol.e_nes).reshape(n_starts, n_amp)
    status = np.asarray(sol.status).reshape(n_starts, n_amp) & ~INACCURATE
    de_dx = np.stack([np.asarray(grads[n]).reshape(n_starts, n_amp) for n in box.names], -1)
    if amps is None:
        obj, weights = e[:, 0], np.ones((n_starts, 1))
    else:
        obj, weights = robust_value(e, softmin)
    g_u = np.einsum("sa,sak->sk", weights, de_dx) * box.chain_factor(x)
    failed = np.any(status != 0, axis=1) | ~np.isfinite(obj) | ~np.all(np.isfinite(g_u), axis=1)
    return e, obj, np.where(failed[:, None], 0.0, g_u), status, failed


def _history(H: dict, box: Box, amps, objective: str, softmin, seed: int):
    """The optimisation history as an ``xarray.Dataset`` (iteration x start)."""
    import xarray as xr

    n_it, n_starts = H["obj"].shape
    coords = {"iteration": np.arange(n_it), "start": np.arange(n_starts), "name": list(box.names)}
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
    return history
