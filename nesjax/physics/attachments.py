"""The nonlinear attachments (kept for imports): see ``nesjax.physics.elements``."""

from nesjax.physics.elements import NES, CubicSpring, Element, PolynomialNES

__all__ = ["NES", "CubicSpring", "Element", "PolynomialNES"]
