"""``simulate``: one call for a run (or a batch of runs) of the paper's model or of any
``System``, with the options users know; the integration itself is ``nesjax.engine``.
"""

from __future__ import annotations

import numpy as np

from nesjax import checks
from nesjax.engine import (
    DEFAULT_ACCURACY,
    DEFAULT_RTOL,
    LOCKSTEP_RTOL,
    MAX_REFINE,
    Controller,
    Refinement,
    SaveAt,
    Scheme,
    Solution,
    make_controller,
    make_scheme,
    solve,
)
from nesjax.params import Params, as_system
from nesjax.physics import System
from nesjax.physics.inputs import check_input
from nesjax.physics.system import batch_shape

__all__ = ["simulate", "to_system"]  # a face: the engine's names are nesjax.engine's


def to_system(model: Params | System | None, n_modes: int = 7) -> System:
    """The ``System`` of a ``Params`` (``Params.to_system``) or a ``System`` itself
    (``nesjax.params.as_system``).

    Raises:
        TypeError: neither.
    """
    return as_system(model, n_modes)


def simulate(
    model: Params | System | None = None,
    *,
    t_end: float = 20.0,
    n_modes: int = 7,
    rtol: float | None = None,
    dt: float | None = None,
    dt0: float | None = None,
    dt_min: float = 1e-9,
    dt_max: float = 0.05,
    max_steps: int | None = None,
    n_samples: int | None = None,
    save_every: float | None = None,
    scheme: str | Scheme = "yoshida4",
    cubic: str | None = None,
    estimate: bool = True,
    accuracy: float = DEFAULT_ACCURACY,
    refine: int | Refinement = MAX_REFINE,
    lockstep: bool | None = None,
    controller: Controller | None = None,
) -> Solution:
    """Integrate a system from its initial state (rest, unless it has initial
    conditions) under its loads.

    Leaves may be arrays (a batch of designs, broadcast together): the runs then
    advance together in one compiled loop and every field of the ``Solution`` gets
    that batch shape. Works under ``jax.jit``, ``jax.vmap``, ``jax.jvp`` and
    ``jax.grad`` (reverse mode through a forward-mode Jacobian: ``e_nes_and_grad``
    computes a few derivatives several times faster).

    Args:
        model: the paper's ``Params`` (default: its design) or any ``System``.
        t_end: final time.
        n_modes: number of elastic free-free modes N (``Params`` only; a ``System``
            carries its own).
        rtol: controller tolerance: each step's local error measure, per unit of the
            run's energy scale, is kept below rtol sqrt(dt). Must be in (0, 1).
            Default: 1.1e-3 (``DEFAULT_RTOL``) for runs on their own clock, 6e-3
            (``LOCKSTEP_RTOL``) in lockstep batches, where every design is stepped at
            least as finely as its own error asks and the companion estimate with
            refinement vouches for the result.
        dt: a fixed step size instead of the adaptive controller.
        dt0: first adaptive step.
        dt_min: smallest adaptive step.
        dt_max: largest adaptive step.
        max_steps: limit on accepted + rejected steps (default 2e6 adaptive).
        n_samples: number of uniformly spaced output samples on [0, t_end]
            (interpolated inside steps).
        save_every: their spacing instead (must divide t_end).
        scheme: "yoshida4" (4th-order composition of trapezoidal steps, default)
            or "newmark" (plain trapezoidal steps), or a ``Scheme`` instance.
        cubic: "discrete_gradient" (exact discrete energy balance, the default) or
            "textbook" (the cubic force averaged over the step's ends); None: the
            default, or a ``Scheme`` instance's own.
        estimate: run a companion too and report ``error_estimate`` = |difference of
            E_NES|, an estimate of the E_NES error in E_NES units: in a lockstep
            batch the same run at twice the step in the same loop (about half a run
            more), otherwise a coarser run (rtol x 4 and dt_max x 1.74, or dt x 2;
            about 60 % of another run). False: one run, no estimate, no refinement
            (for inner loops that need speed; such a run cannot vouch for its E_NES).
        accuracy: the E_NES accuracy wanted: a run whose error bound (twice its
            estimate) exceeds it is refined, and flagged INACCURATE if refinement
            does not settle it (or is off).
        refine: most refinement rounds of such a run: reruns at rtol / 4, / 16
            (dt_max / 1.74 each), all such runs of a batch together, until the
            refined run is vouched for (lockstep batches: by its own companion and
            the run before it; otherwise two successive refinements agree within
            accuracy / 2); the finest run is returned and ``refinements`` counts the
            rounds. 0: flag only. Adaptive
            runs outside JAX transformations only (under ``jit``/``grad`` the
            decision needs concrete values; fixed steps are the caller's choice). Or
            the whole rule, ``nj.Refinement(accuracy=..., rounds=..., honesty=...,
            ladder=...)``, which then carries the accuracy.
        lockstep: how a batch runs. None (default): a batch of two or more designs
            with an estimate and no time series runs as a map does (lockstep chunks
            of ``BATCH_CHUNK`` designs, each with its companion at twice the step in
            the same loop, refinement in chunks of similar cost): several times faster
            per design; a design's result then depends, within its estimate, on the
            others of its chunk. False: every design its own clock, its results
            bit-identical to a run of it alone. True: lockstep for any batch.
        controller: a step-size controller (``nj.EnesController(...)``,
            ``nj.FixedStep(dt)`` or another ``nesjax.engine.Controller``) instead of
            the keywords rtol, dt, dt0, dt_min, dt_max (which are its shortcut).

    Returns:
        A ``Solution``; failures are reported in ``status`` (``raise_if_failed()``
        raises on the host).

    Raises:
        TypeError: ``model`` is neither a ``Params`` nor a ``System``.
        ValueError: an invalid parameter or option (named in the message).
    """
    system = to_system(model, n_modes)
    check_input(system)
    if lockstep is not None:
        checks.switch("lockstep", lockstep)
    saveat = SaveAt(n=n_samples, every=save_every)
    fixed = dt is not None or (controller is not None and not getattr(controller, "adaptive", True))
    batched = _lockstep_batch(system, lockstep, estimate, fixed, saveat, t_end)
    if rtol is None and controller is None:
        rtol = LOCKSTEP_RTOL if batched else DEFAULT_RTOL
    controller = make_controller(rtol=rtol, dt=dt, dt0=dt0, dt_min=dt_min, dt_max=dt_max, controller=controller)
    return solve(system, t_end=t_end, scheme=make_scheme(scheme, cubic), controller=controller, saveat=saveat,
                 max_steps=max_steps, estimate=estimate, accuracy=accuracy, refine=refine,
                 lockstep=LOCKSTEP_BLOCK if batched else 0)  # fmt: skip


LOCKSTEP_BLOCK = 128  # lockstep batches: free-phase steps per controller decision (as maps)


def _lockstep_batch(system: System, lockstep, estimate, fixed: bool, saveat: SaveAt, t_end) -> bool:
    """Whether ``simulate`` runs this system in lockstep chunks (see its ``lockstep``)."""
    import jax

    traced = any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(system))
    if lockstep is False:
        return False
    possible = not fixed and not traced and not saveat.count(checks.positive("t_end", t_end))
    if lockstep is True:
        if not possible:
            raise ValueError("simulate: lockstep=True needs an adaptive run (no dt) with no time series, outside "
                             "jax transformations")  # fmt: skip
        return True
    return possible and bool(estimate is True) and int(np.prod(batch_shape(system))) >= 2
