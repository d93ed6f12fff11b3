"""Nonlinear attachments: the nonlinear energy sink and the grounded cubic spring.

Both act along the influence row b(at) of a structure point. An ``NES`` is a mass of
its own (one more degree of freedom w_s) tied to the point by a purely cubic spring
(plus an optional linear one) and a damper: with the stretch delta = w(at) - w_s,

    force on the structure at ``at`` = -(alpha delta^3 + k delta + c delta'),
    ms w_s'' = alpha delta^3 + k delta + c delta'.

A ``CubicSpring`` ties the point to the ground: force -alpha w(at)^3 (a nonlinear
support, or the cubic term of a Duffing oscillator).
"""

from __future__ import annotations

from typing import Any

from nesjax.physics._tree import check_real, lists_to_arrays, physics_dataclass


@physics_dataclass
class NES:
    """A nonlinear energy sink: mass, cubic spring (and optional linear spring), damper.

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

    def __post_init__(self):
        lists_to_arrays(self)
        self.check()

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
        if self.at is None:
            raise ValueError(f"{label}.at must name a point or give a position, got None")


@physics_dataclass
class CubicSpring:
    """A cubic spring from a structure point to the ground (force alpha w(at)^3).

    Attributes:
        alpha: cubic stiffness (alpha >= 0: hardening).
        at: a point name of the structure or a position (a number, on beams).
    """

    alpha: Any = 1.0
    at: Any = "x"

    _maybe_static = ("at",)

    def __post_init__(self):
        lists_to_arrays(self)
        self.check()

    def check(self, label: str = "CubicSpring") -> None:
        """Validate the fields (run at construction on concrete values).

        Args:
            label: the name used in messages (``"nes[0]"``).

        Raises:
            ValueError: naming the field at fault.
        """
        check_real(label, "alpha", self.alpha, nonnegative=True)
        if self.at is None:
            raise ValueError(f"{label}.at must name a point or give a position, got None")
