"""The one continuation driver (``nesjax.continuation``) on a closed form: the unit
circle x^2 + lam^2 = 1 continued in lam from (1, 0) through its fold at lam = 1 to
the far side, a study written as one small ``Branch``; and its step rule."""

import numpy as np
import pytest

from nesjax.continuation import CONVERGED, Branch, Corrected, StepRule, continue_branch


class Circle(Branch):
    """u = (x, lam) on R(u) = x^2 + lam^2 - 1 = 0; a fake discretisation error that asks
    for 64 steps per period, to exercise the doubling."""

    def __init__(self, wanted_steps: int = 64):
        self.points, self.steps, self.wanted = [], [], wanted_steps

    def correct(self, start, last, tangent, u_pred, n_steps):
        u, updates = np.array(start, float), 0
        while updates < 20:
            r = np.array([u @ u - 1.0, tangent @ (u - u_pred)])
            if np.linalg.norm(r) < 1e-13:
                break
            u = u - np.linalg.solve(np.array([2 * u, tangent]), r)
            updates += 1
        return Corrected(u, updates, abs(u @ u - 1.0), np.array([2 * u]))

    def discretization(self, u, n_steps):
        return 0.0 if n_steps >= self.wanted else 1.0

    def tangent(self, c, previous, last):
        t = np.array([-c.J[0, 1], c.J[0, 0]])  # the null vector of the 1 x 2 Jacobian
        t /= np.linalg.norm(t)
        return -t if t @ previous < 0 else t

    def record(self, c, tangent, n_steps, disc):
        self.points.append(c.u)
        self.steps.append(n_steps)

    def stop(self, u):
        return "reached the far side" if u[0] < -0.99 else None

    def n_points(self):
        return len(self.points) + 1


@pytest.mark.parametrize("recorrect", [False, True])
def test_the_driver_follows_a_circle_through_its_fold(recorrect):
    circle = Circle()
    why = continue_branch(circle, np.array([1.0, 0.0]), np.array([0.0, 1.0]), 16,
                          StepRule(ds0=0.1, ds_max=0.3, recorrect=recorrect), max_points=200)  # fmt: skip
    u = np.array(circle.points)
    assert why == "reached the far side"
    np.testing.assert_allclose(np.hypot(u[:, 0], u[:, 1]), 1.0, atol=CONVERGED)
    angle = np.unwrap(np.arctan2(u[:, 1], u[:, 0]))
    assert np.all(np.diff(angle) > 0)  # one way round: through the fold at lam = 1, not back
    assert np.any((u[:, 0] < 0) & (u[:, 1] > 0.5))  # past the fold at lam = 1, on the upper half
    # predicting afresh doubles until the orbit is fine (twice here); correcting the
    # point again doubles once per point (the backbone's way: the next point doubles on)
    assert circle.steps == ([32] if recorrect else [64]) + [64] * (len(circle.points) - 1)
    chords = np.linalg.norm(np.diff(u, axis=0), axis=1)
    assert 0.29 < chords.max() < 0.31  # easy points: the step grew to ds_max (0.3 along the tangent)


def test_the_branch_ends_at_max_points_and_the_step_rule_adapts():
    circle = Circle(wanted_steps=1)
    why = continue_branch(circle, np.array([1.0, 0.0]), np.array([0.0, 1.0]), 16, StepRule(ds0=0.01, ds_max=0.01),
                          max_points=5)  # fmt: skip
    assert why == "max_points (5) reached" and len(circle.points) == 4
    rule = StepRule(ds0=1.0, ds_max=2.0, easy=3, hard=6, grow=1.5, shrink=0.7)
    assert rule.next(1.0, 2) == 1.5 and rule.next(1.0, 4) == 1.0 and rule.next(1.0, 6) == 0.7
    assert rule.next(1.9, 1) == 2.0


class Stuck(Circle):
    """A corrector that never converges: the step halves until the driver gives up."""

    def correct(self, start, last, tangent, u_pred, n_steps):
        return Corrected(start, 12, np.inf, None)


def test_the_branch_ends_when_the_corrector_fails_at_the_smallest_step():
    why = continue_branch(Stuck(), np.array([1.0, 0.0]), np.array([0.0, 1.0]), 16, StepRule(ds0=0.1, ds_max=0.1),
                          max_points=10)  # fmt: skip
    assert why == "the corrector failed at the smallest step"
