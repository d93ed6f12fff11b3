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

    def finer(self, n_steps: int) -> int:
        """The next, finer discretisation (default: twice the steps per period)."""
        return 2 * n_steps

    # -- events (``locate_events``) ------------------------------------------------------
    def test_functions(self, u, J, tangent) -> dict[str, float]:
        """The events' test functions at a point (u, its Jacobian and tangent): an event
        of a kind lies between two points where its function changes sign."""
        raise NotImplementedError

    def crossing(self, kind: str, ga: dict, gb: dict) -> bool:
        """Whether the test functions ``ga``, ``gb`` of two neighbouring points bracket
        an event of ``kind`` (default: a sign change)."""
        return bool(np.sign(ga[kind]) != np.sign(gb[kind]))

    def arclength(self, last: np.ndarray, tangent: np.ndarray, u: np.ndarray) -> float:
        """The arclength from ``last`` to ``u`` along ``tangent`` (the step the
        prediction ``last + s tangent`` needs to reach ``u``'s hyperplane)."""
        return float(tangent @ (u - last))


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
            n_steps = branch.finer(n_steps)  # the orbit asks for a finer discretisation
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


def locate_events(branch: Branch, points, kinds: tuple[str, ...], iterations: int = 12, tol: float = 1e-9,
                  illinois: bool = False, s_tol: float = 1e-9) -> list[dict]:  # fmt: skip
    """The events between accepted points (each with ``u``, its Jacobian ``J``, unit
    ``tangent`` and discretisation ``n_steps``): for each pair of neighbours whose test
    functions bracket an event (``Branch.crossing``), a root search in arclength along
    the first one's tangent, each trial point corrected onto the branch (residual below
    ``tol``). The search is bisection (``iterations`` halvings), or with ``illinois``
    the Illinois variant of regula falsi, which stops when a step moves less than
    ``s_tol`` of the interval (a handful of corrections where bisection takes a dozen).
    Returns one dict per event: ``kind``, ``u``, ``J``, ``n_steps``."""
    found = []
    for a, b in zip(points[:-1], points[1:]):
        ga, gb = branch.test_functions(a.u, a.J, a.tangent), branch.test_functions(b.u, b.J, b.tangent)
        for kind in kinds:
            if not branch.crossing(kind, ga, gb):
                continue
            s_lo, s_hi, g_lo, g_hi = 0.0, branch.arclength(a.u, a.tangent, b.u), ga[kind], gb[kind]
            best = (b.u, b.J)
            side, s_prev, width = 0, None, abs(s_hi)
            for _ in range(iterations):
                s = 0.5 * (s_lo + s_hi)
                if illinois and g_hi != g_lo:
                    t = (s_lo * g_hi - s_hi * g_lo) / (g_hi - g_lo)
                    if min(s_lo, s_hi) < t < max(s_lo, s_hi):
                        s = t
                u_pred = a.u + s * a.tangent
                c = branch.correct(u_pred, a.u, a.tangent, u_pred, b.n_steps)
                if not (np.isfinite(c.residual) and c.residual <= tol):
                    break
                g = branch.test_functions(c.u, c.J, branch.tangent(c, a.tangent, a.u))[kind]
                best = (c.u, c.J)
                if np.sign(g) == np.sign(g_lo):
                    s_lo, g_lo = s, g
                    if side == -1:
                        g_hi *= 0.5  # Illinois: the stale end's value halved
                    side = -1
                else:
                    s_hi, g_hi = s, g
                    if side == 1:
                        g_lo *= 0.5
                    side = 1
                if illinois and (g == 0 or (s_prev is not None and abs(s - s_prev) <= s_tol * width)):
                    break
                s_prev = s
            found.append(dict(kind=kind, u=best[0], J=best[1], n_steps=b.n_steps))
    return found


def null_tangent(J, previous=None) -> np.ndarray:
    """The branch direction at a point: the null vector of the (m, m + 1) Jacobian of
    R, oriented along ``previous`` (or towards a growing parameter), unit length."""
    A = np.vstack([J, np.ones((1, J.shape[1])) if previous is None else previous[None]])
    t = np.linalg.solve(A, np.concatenate([np.zeros(J.shape[0]), [1.0]]))
    t /= np.linalg.norm(t)
    if previous is None and t[-1] < 0:
        t = -t
    return t


def floquet_tests(multipliers, tangent_parameter: float, pd: float | None = None) -> dict[str, float]:
    """The test functions of a periodic orbit's events from its Floquet multipliers:
    ``fold`` the tangent's parameter component, ``PD`` prod(1 + mu) (``pd`` when the
    caller has det(monodromy + I) itself), ``NS`` the largest modulus of a complex pair
    minus 1 (-1 when there is no complex pair)."""
    mult = np.asarray(multipliers)
    cplx = np.abs(mult.imag) > 1e-8 * np.maximum(np.abs(mult), 1e-300)
    if pd is None:
        pd = float(np.real(np.prod(1.0 + mult)))
    return {"fold": float(tangent_parameter), "PD": pd,
            "NS": float(np.abs(mult[cplx]).max() - 1.0) if np.any(cplx) else -1.0}  # fmt: skip


def floquet_crossing(kind: str, ga: dict, gb: dict) -> bool:
    """``Branch.crossing`` for ``floquet_tests``: a sign change, where for NS both
    points have a complex pair (a pair turning real is no Neimark-Sacker point)."""
    if kind == "NS" and (ga["NS"] == -1.0 or gb["NS"] == -1.0):
        return False
    return bool(np.sign(ga[kind]) != np.sign(gb[kind]))
