"""Pseudo-arclength continuation: the one driver every branch study calls.

A branch is a curve of solutions ``u`` of ``R(u) = 0`` (the last entry of ``u`` the
continuation parameter: log E for a backbone, omega for a forced response). From an
accepted point and its unit tangent the driver predicts ``u + ds * tangent``, asks
the study to correct the prediction (Newton on R with the arclength condition),
checks the orbit's discretisation (doubling the steps per period where it asks for
more), lets the study land a step that passes the end of the range on it, takes the
new tangent, guards against a corrector that jumped to another part of the curve,
records the point and adapts ``ds`` to the corrector's work. What differs between
studies is a ``Branch`` (how to correct, measure, orient, land, record and when to
stop) and a ``StepRule`` (the step's growth and shrink factors); a new continuation
study (a backbone in a second parameter, a curve of folds) is a ``Branch`` of its own.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import numpy as np

CONVERGED = 1e-10  # a corrected point counts when its residual is below this


class Corrected(NamedTuple):
    """A corrector's result: the point, its Newton iterations, residual norm and the
    Jacobian of R at it."""

    u: np.ndarray
    iterations: float
    residual: float
    J: Any


@dataclasses.dataclass(frozen=True)
class StepRule:
    """How the arclength step adapts.

    Args:
        ds0: the first step.
        ds_max: the largest step.
        easy: at most this many iterations: the step grows by ``grow``.
        hard: at least this many: it shrinks by ``shrink``.
        grow: growth factor after an easy point.
        shrink: shrink factor after a hard point.
        smallest: the branch ends when a failed corrector halves the step below
            ``smallest * ds0``.
        recorrect: after doubling the steps per period, correct the same point again
            from its corrected value (True), or predict it afresh (False).
        jump_iterations: a point that took at least this many iterations, or whose
            tangent turned by more than ``jump_cos`` (cosine), is redone with half the
            step while the step is above ``jump_floor * ds0``. None: no guard.
        jump_cos: see ``jump_iterations``.
        jump_floor: see ``jump_iterations``.
    """

    ds0: float
    ds_max: float
    easy: int = 3
    hard: int = 6
    grow: float = 1.5
    shrink: float = 0.7
    smallest: float = 1e-6
    recorrect: bool = False
    jump_iterations: int | None = None
    jump_cos: float = 0.9
    jump_floor: float = 1e-3

    def next(self, ds: float, iterations: float) -> float:
        factor = self.grow if iterations <= self.easy else self.shrink if iterations >= self.hard else 1.0
        return min(ds * factor, self.ds_max)


class Branch:
    """What a study tells the driver: override every method (``land`` is optional).

    ``n_tol`` is the discretisation tolerance and ``max_steps`` the most steps per
    period the orbit may be given.
    """

    n_tol: float = 1e-8
    max_steps: int = 8192

    def correct(self, start: np.ndarray, last: np.ndarray, tangent: np.ndarray, u_pred: np.ndarray,
                n_steps: int) -> Corrected:  # fmt: skip
        """Newton from ``start`` on R(u) = 0 and the arclength condition of the
        prediction ``u_pred`` made from the accepted point ``last`` along ``tangent``."""
        raise NotImplementedError

    def converged(self, c: Corrected) -> bool:
        """Whether a corrected point counts (default: finite residual below CONVERGED)."""
        return bool(np.isfinite(c.residual) and c.residual <= CONVERGED)

    def discretization(self, u: np.ndarray, n_steps: int) -> float:
        """The orbit's discretisation error with ``n_steps`` steps per period."""
        raise NotImplementedError

    def land(self, last: np.ndarray, c: Corrected, n_steps: int) -> Corrected | None:
        """A point that replaces ``c`` when it passed the end of the range (None: keep ``c``)."""
        return None

    def tangent(self, c: Corrected, previous: np.ndarray, last: np.ndarray) -> np.ndarray:
        """The unit tangent at ``c``, oriented along ``previous`` (the tangent at the
        accepted point ``last``)."""
        raise NotImplementedError

    def record(self, c: Corrected, tangent: np.ndarray, n_steps: int, disc: float) -> None:
        """Keep an accepted point."""
        raise NotImplementedError

    def stop(self, u: np.ndarray) -> str | None:
        """Why the branch ends at the accepted point ``u`` (None: go on)."""
        raise NotImplementedError

    def n_points(self) -> int:
        """The points recorded so far."""
        raise NotImplementedError


def continue_branch(branch: Branch, u: np.ndarray, tangent: np.ndarray, n_steps: int, rule: StepRule,
                    max_points: int) -> str:  # fmt: skip
    """Continue from the accepted point ``u`` (its unit ``tangent``, ``n_steps`` per
    period) until ``branch.stop`` says why, the corrector fails at the smallest step,
    or ``max_points`` are recorded; returns why it stopped."""
    ds = rule.ds0
    while branch.n_points() < max_points:
        u_pred = u + ds * tangent
        c = branch.correct(u_pred, u, tangent, u_pred, n_steps)
        if not branch.converged(c):
            ds *= 0.5
            if ds < rule.smallest * rule.ds0:
                return "the corrector failed at the smallest step"
            continue
        disc = branch.discretization(c.u, n_steps)
        if disc > branch.n_tol and n_steps < branch.max_steps:
            n_steps *= 2  # the orbit asks for finer steps
            if not rule.recorrect:
                continue  # predict this point afresh with them
            c = branch.correct(c.u, u, tangent, u_pred, n_steps)
            if not branch.converged(c):
                ds *= 0.5
                continue
            disc = branch.discretization(c.u, n_steps)
        landed = branch.land(u, c, n_steps)
        if landed is not None:
            c = landed
        t_new = branch.tangent(c, tangent, u)
        if rule.jump_iterations is not None and ds > rule.jump_floor * rule.ds0 \
                and (c.iterations >= rule.jump_iterations or t_new @ tangent < rule.jump_cos):  # fmt: skip
            ds *= 0.5  # the corrector may have jumped to another part of the curve
            continue
        u, tangent = c.u, t_new
        branch.record(c, tangent, n_steps, disc)
        why = branch.stop(u)
        if why is not None:
            return why
        ds = rule.next(ds, c.iterations)
    return f"max_points ({max_points}) reached"
