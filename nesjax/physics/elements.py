"""Nonlinear elements: the ``Element`` interface and the NES, polynomial NES and
grounded cubic spring built on it.

An element acts along one structure point's influence row b(at) through a scalar
stretch d: for an absorber (an element with a mass of its own, one more degree of
freedom w_s) d = w(at) - w_s; for a grounded element d = w(at). Its law is a
restoring force f(d) = V'(d) from a potential V, plus (absorbers) a viscous damper:

    force on the structure at ``at`` = -(f(d) + damping d'),
    mass w_s'' = f(d) + damping d'          (absorbers only).

The interface is all that the rest of nesjax asks of an element: the engine's step
(``mean_force``: the force averaged over a step and its derivatives, for the Newton
solve and the written-out tangents), its error controller (``force``), the energy
bookkeeping (``potential``), ``System.matrices`` (``linear_coefficient``: the part of
the law that is linear goes into K) and the reference integrator
(``nonlinear_force``). A polynomial law needs only ``terms()``, the (power,
coefficient) pairs of f(d) = sum c d^n; every method is derived from them here, so a
new polynomial element is a dataclass with its fields, ``terms`` and ``check``.
A non-polynomial element overrides the five methods.

Every method takes plain floats, NumPy or JAX arrays (element-wise: batched lanes
are the arrays' shape) and uses arithmetic only.
"""

from __future__ import annotations

import functools
import operator
from typing import Any, ClassVar

from nesjax.physics.tree import check_real, lists_to_arrays, physics_dataclass

DISCRETE_GRADIENT = "discrete_gradient"
TEXTBOOK = "textbook"
MEAN_FORMS = (DISCRETE_GRADIENT, TEXTBOOK)


def _product(coef: int, x, a: int, y, b: int):
    """coef x^a y^b, with unit factors left out (exactly as written by hand)."""
    parts = ([x if a == 1 else x**a] if a else []) + ([y if b == 1 else y**b] if b else [])
    if coef != 1:
        parts = [coef * parts[0]] + parts[1:] if parts else [float(coef)]
    return functools.reduce(operator.mul, parts) if parts else 1.0


def _sum(values):
    return functools.reduce(operator.add, values)


class Element:
    """The interface of a nonlinear element (see the module docstring).

    Subclasses are ``physics_dataclass`` es with an ``at`` field (a point name or a
    position) and, for absorbers, ``mass`` and ``damping`` fields.

    Class attributes:
        grounded: True for an element between the point and the ground (no mass of
            its own; ``System.springs``), False for an absorber (``System.nes``).
        optional: coefficient fields the engine may leave out of its step when they
            are zero in every run of a batch (a term that is never built costs
            nothing).
    """

    grounded: ClassVar[bool] = False
    optional: ClassVar[tuple[str, ...]] = ()

    # -- the law: a polynomial element only needs this -------------------------------
    def terms(self) -> tuple[tuple[int, Any], ...]:
        """The law as monomials (coefficients left out of the engine's step are None and
        skipped by the methods below).

        Returns:
            (power n >= 1, coefficient c) pairs: f(d) = sum c d^n.
        """
        raise NotImplementedError(f"{type(self).__name__} must define terms() or override the force methods")

    def _terms(self):
        return tuple((n, c) for n, c in self.terms() if c is not None)

    @property
    def viscous(self):
        """The damper's coefficient, or None (grounded elements have no damper)."""
        return None if self.grounded else self.damping

    # -- derived from the law ----------------------------------------------------------
    def force(self, d):
        """The restoring force.

        Args:
            d: the stretch.

        Returns:
            f(d) = V'(d).
        """
        return _sum([c * _product(1, d, n, d, 0) for n, c in self._terms()] or [0.0 * d])

    def stiffness(self, d):
        """The tangent stiffness.

        Args:
            d: the stretch.

        Returns:
            f'(d).
        """
        return _sum([_product(n, c, 1, d, n - 1) for n, c in self._terms()] or [0.0 * d])

    def potential(self, d):
        """The potential energy.

        Args:
            d: the stretch.

        Returns:
            V(d), zero at d = 0.
        """
        return _sum([c * _product(1, d, n + 1, d, 0) / (n + 1) for n, c in self._terms()] or [0.0 * d])

    def linear_coefficient(self):
        """The law's linear part, which ``System.matrices`` puts into K.

        Returns:
            The coefficient of the linear term (0.0 without one).
        """
        return _sum([c for n, c in self._terms() if n == 1] or [0.0])

    def nonlinear_force(self, d):
        """The force beside K.

        Args:
            d: the stretch.

        Returns:
            f(d) without its linear term.
        """
        return _sum([c * _product(1, d, n, d, 0) for n, c in self._terms() if n != 1] or [0.0 * d])

    def nonlinear_potential(self, d):
        """The potential beside K's energy.

        Args:
            d: the stretch.

        Returns:
            V(d) without the linear term's energy.
        """
        return _sum([c * _product(1, d, n + 1, d, 0) / (n + 1) for n, c in self._terms() if n != 1] or [0.0 * d])

    def mean_force(self, d0, d1, form: str = DISCRETE_GRADIENT):
        """The restoring force averaged over a step, what the engine's Newton solve uses.

        ``"discrete_gradient"``: fbar = (V(d1) - V(d0)) / (d1 - d0) in closed form
        (per term c / (n + 1) sum_i d0^(n-i) d1^i): the step then balances energy
        exactly. ``"textbook"``: fbar = (f(d0) + f(d1)) / 2 (plain Newmark).

        Args:
            d0: the stretch at the step's start.
            d1: the stretch at its end.
            form: ``"discrete_gradient"`` or ``"textbook"``.

        Returns:
            (fbar, d fbar / d d1, d fbar / d d0).
        """
        units = self.unit_means(d0, d1, form)
        zero = [0.0 * (d1 - d0)]
        return tuple(_sum([c * u[i] for _, c, *u in units] or zero) for i in range(3))

    def unit_means(self, d0, d1, form: str = DISCRETE_GRADIENT):
        """The step averages of the law's monomials.

        Args:
            d0: the stretch at the step's start.
            d1: the stretch at its end.
            form: ``"discrete_gradient"`` or ``"textbook"``.

        Returns:
            Per term, (n, c, a, a1, a0): the unit term d^n's average over the step and
            its derivatives in d1 and d0 (``mean_force`` is sum c (a, a1, a0); a is
            also d fbar / d c, what tangents along a coefficient need).

        Raises:
            ValueError: an unknown form.
        """
        out = []
        for n, c in self._terms():
            if form == DISCRETE_GRADIENT:
                w = 1.0 / (n + 1)
                a = w * _sum([_product(1, d0, n - i, d1, i) for i in range(n + 1)])
                a1 = w * _sum([_product(i, d0, n - i, d1, i - 1) for i in range(1, n + 1)])
                a0 = w * _sum([_product(n - i, d0, n - i - 1, d1, i) for i in range(n)])
            elif form == TEXTBOOK:
                a = 0.5 * (_product(1, d0, n, d0, 0) + _product(1, d1, n, d1, 0))
                a1, a0 = _product(0.5 * n, d1, n - 1, d1, 0), _product(0.5 * n, d0, n - 1, d0, 0)
            else:
                raise ValueError(f"form must be one of {MEAN_FORMS}, got {form!r}")
            out.append((n, c, a, a1, a0))
        return tuple(out)

    def without(self, fields) -> Element:
        """The engine's form of an element whose optional terms are zero in every run.

        Args:
            fields: coefficient field names to leave out.

        Returns:
            A copy with those fields None (no check: values may be placeholders).
        """
        out = object.__new__(type(self))
        for name in self.__dataclass_fields__:
            object.__setattr__(out, name, None if name in fields else getattr(self, name))
        return out


def _check_at(label: str, at) -> None:
    if at is None:
        raise ValueError(f"{label}.at must name a point or give a position, got None")
    if not isinstance(at, str):
        check_real(label, "at", at)


@physics_dataclass
class NES(Element):
    """A nonlinear energy sink: mass, cubic spring (and optional linear spring), damper.

    Law: f(d) = alpha d^3 + linear_stiffness d.

    Attributes:
        mass: the NES mass (non-dimensional, e.g. in units of the beam's mass).
        alpha: cubic stiffness (force alpha delta^3).
        damping: viscous damping of the NES damper (force damping * delta').
        at: a point name of the structure (``"x1"``) or a position (a number, on beams).
        linear_stiffness: a linear spring in parallel (0: the purely cubic NES).
    """

    mass: Any = 0.04
    alpha: Any = 570.0
    damping: Any = 0.1
    at: Any = -0.5
    linear_stiffness: Any = 0.0

    _maybe_static = ("at",)
    optional = ("linear_stiffness",)

    def __post_init__(self):
        lists_to_arrays(self)
        self.check()

    def terms(self):
        return ((3, self.alpha), (1, self.linear_stiffness))

    def check(self, label: str = "NES") -> None:
        """Validate the fields (run at construction on concrete values).

        Args:
            label: the name used in messages (``"nes[0]"``).

        Raises:
            ValueError: naming the field at fault.
        """
        check_real(label, "mass", self.mass, positive=True)
        check_real(label, "alpha", self.alpha, nonnegative=True)
        check_real(label, "damping", self.damping, nonnegative=True)
        check_real(label, "linear_stiffness", self.linear_stiffness, nonnegative=True)
        _check_at(label, self.at)


@physics_dataclass
class PolynomialNES(Element):
    """An NES with a polynomial spring: f(d) = k1 d + k3 d^3 + k5 d^5.

    A negative ``k1`` with a hardening ``k3`` (or ``k5``) is the bistable NES: two
    stable equilibria at d^2 = -k1 / k3 (k5 = 0) and a snap-through between them.
    Released at rest (d = 0, the hilltop) it can give up dV = V(0) - min V of its own
    (k1^2 / (4 k3) for k5 = 0): E_NES, the dissipation over the loads' input work,
    is then bounded by 1 + dV / W_in and can exceed 1 for small inputs. ``fep`` and
    ``frc`` continue from rest and refuse it.

    Attributes:
        mass: the NES mass.
        k1: linear coefficient (may be negative: bistable).
        k3: cubic coefficient.
        k5: quintic coefficient (>= 0).
        damping: viscous damping of the NES damper.
        at: a point name of the structure or a position (a number, on beams).

    Raises:
        ValueError: a field not real and finite, a non-positive mass, negative damping,
            or a potential unbounded below (the leading nonzero coefficient of d^6, d^4,
            d^2 must be positive).
    """

    mass: Any = 0.04
    k1: Any = 0.0
    k3: Any = 570.0
    k5: Any = 0.0
    damping: Any = 0.1
    at: Any = -0.5

    _maybe_static = ("at",)
    optional = ("k1", "k5")

    def __post_init__(self):
        lists_to_arrays(self)
        self.check()

    def terms(self):
        return ((1, self.k1), (3, self.k3), (5, self.k5))

    def check(self, label: str = "PolynomialNES") -> None:
        """Validate the fields (see the class docstring).

        Args:
            label: the name used in messages (``"nes[0]"``).
        """
        import jax
        import numpy as np

        check_real(label, "mass", self.mass, positive=True)
        for name in ("k1", "k3", "k5"):
            check_real(label, name, getattr(self, name))
        check_real(label, "k5", self.k5, nonnegative=True)
        check_real(label, "damping", self.damping, nonnegative=True)
        _check_at(label, self.at)
        if any(isinstance(v, jax.core.Tracer) for v in (self.k1, self.k3, self.k5)):
            return
        k1, k3, k5 = np.broadcast_arrays(*(np.asarray(v, float) for v in (self.k1, self.k3, self.k5)))
        unbounded = (k5 == 0) & ((k3 < 0) | ((k3 == 0) & (k1 < 0)))
        if np.any(unbounded):
            raise ValueError(f"{label}: the potential k1 d^2/2 + k3 d^4/4 + k5 d^6/6 is unbounded below "
                             f"(k1={self.k1!r}, k3={self.k3!r}, k5={self.k5!r}); its leading term must be > 0")


@physics_dataclass
class CubicSpring(Element):
    """A cubic spring from a structure point to the ground (force alpha w(at)^3).

    Attributes:
        alpha: cubic stiffness (alpha >= 0: hardening).
        at: a point name of the structure or a position (a number, on beams).
    """

    alpha: Any = 1.0
    at: Any = "x"

    _maybe_static = ("at",)
    grounded = True

    def __post_init__(self):
        lists_to_arrays(self)
        self.check()

    def terms(self):
        return ((3, self.alpha),)

    def check(self, label: str = "CubicSpring") -> None:
        """Validate the fields (run at construction on concrete values).

        Args:
            label: the name used in messages (``"nes[0]"``).

        Raises:
            ValueError: naming the field at fault.
        """
        check_real(label, "alpha", self.alpha, nonnegative=True)
        _check_at(label, self.at)


ELEMENTS = (NES, PolynomialNES, CubicSpring)
