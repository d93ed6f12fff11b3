"""Elastic modes of the free-free beam on x in [-1/2, 1/2] (non-dimensional).

phi_j(s) = cosh(b s) + cos(b s) - sigma_j (sinh(b s) + sin(b s)),  s = x + 1/2,
sigma_j = (cosh b - cos b) / (sinh b - sin b),  cos(b) cosh(b) = 1.

With this form int phi_j^2 dx = 1 and int phi_j''^2 dx = b_j^4. The hyperbolic part is
evaluated in the exponentially stable form

cosh(bs) - sigma sinh(bs) = (1 + sigma)/2 e^{-bs} + g e^{b(s - 1)},
g = (cos b - sin b - e^{-b}) / (1 - e^{-2b} - 2 e^{-b} sin b),

in which no exponential exceeds one, so modes stay accurate far beyond b = 30.
"""

from __future__ import annotations

import functools
import math

import jax.numpy as jnp
import numpy as np


@functools.cache
def free_free_roots(n: int) -> np.ndarray:
    """The first ``n`` positive roots b_j of cos(b) cosh(b) = 1 (b_1 = 4.7300...).

    Args:
        n: how many roots.

    Returns:
        A NumPy array of shape ``(n,)``, ascending.

    Raises:
        ValueError: for a negative ``n``.
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    # cos b - sech b changes sign once on each [j pi, (j+1) pi], j >= 1.
    f = lambda b: math.cos(b) - 1.0 / math.cosh(b)  # noqa: E731
    return np.array([_bisect(f, j * math.pi, (j + 1) * math.pi) for j in range(1, n + 1)], dtype=np.float64)


def _bisect(f, a: float, b: float) -> float:
    """The root of ``f`` in [a, b] (one sign change), to the last bit: bisection until
    the bracket holds no float between its ends. Plain Python: scipy.optimize would
    cost a second to import on a first run."""
    fa = f(a)
    while True:
        m = 0.5 * (a + b)
        if m <= a or m >= b:
            return a if abs(fa) <= abs(f(b)) else b
        fm = f(m)
        if fm == 0.0:
            return m
        if (fm < 0) == (fa < 0):
            a, fa = m, fm
        else:
            b = m


@functools.cache
def _coefficients(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    b = free_free_roots(n)
    e = np.exp(-b)
    den = 1.0 - e**2 - 2.0 * e * np.sin(b)  # = 2 e^{-b} (sinh b - sin b)
    sigma = (1.0 + e**2 - 2.0 * e * np.cos(b)) / den
    g = (np.cos(b) - np.sin(b) - e) / den
    return b, sigma, g


def _parts(x, n: int):
    b, sigma, g = _coefficients(n)
    s = jnp.asarray(x)[..., None] + 0.5
    bs = b * s
    decay = 0.5 * (1.0 + sigma) * jnp.exp(-bs)
    grow = g * jnp.exp(b * (s - 1.0))
    return b, sigma, bs, decay, grow


def phi(x, n: int):
    """Free-free mode shapes phi_1..phi_n (unit mean square on the beam).

    Args:
        x: positions on [-1/2, 1/2], any shape.
        n: how many elastic modes.

    Returns:
        A JAX array of shape ``x.shape + (n,)``.
    """
    b, sigma, bs, decay, grow = _parts(x, n)
    return jnp.cos(bs) - sigma * jnp.sin(bs) + decay + grow


def phi_numpy(x, n: int) -> np.ndarray:
    """``phi`` in NumPy, for host-side checks that must not start JAX computations."""
    b, sigma, g = _coefficients(n)
    s = np.asarray(x, dtype=float)[..., None] + 0.5
    bs = b * s
    return np.cos(bs) - sigma * np.sin(bs) + 0.5 * (1.0 + sigma) * np.exp(-bs) + g * np.exp(b * (s - 1.0))


def dphi(x, n: int):
    """First derivatives d phi_j / dx of the free-free modes.

    Args:
        x: positions on [-1/2, 1/2], any shape.
        n: how many elastic modes.

    Returns:
        A JAX array of shape ``x.shape + (n,)``.
    """
    b, sigma, bs, decay, grow = _parts(x, n)
    return b * (-jnp.sin(bs) - sigma * jnp.cos(bs) - decay + grow)


def ddphi(x, n: int):
    """Second derivatives d^2 phi_j / dx^2 (curvatures) of the free-free modes.

    Args:
        x: positions on [-1/2, 1/2], any shape.
        n: how many elastic modes.

    Returns:
        A JAX array of shape ``x.shape + (n,)``.
    """
    b, sigma, bs, decay, grow = _parts(x, n)
    return b**2 * (-jnp.cos(bs) + sigma * jnp.sin(bs) + decay + grow)


# -- other boundary conditions (beam on x in [-1/2, 1/2], s = x + 1/2) ----------------


def pinned_phi(x, n: int):
    """Pinned-pinned (simply supported) modes sqrt(2) sin(j pi s), j = 1..n; modal
    stiffness (j pi)^4, unit modal mass."""
    xp = np if isinstance(x, int | float | np.ndarray | np.floating) else jnp
    j = np.arange(1, n + 1)
    s = xp.asarray(x)[..., None] + 0.5
    at_pin = (s == 0.0) | (s == 1.0)  # exactly 0 there (sin(j pi) leaves round-off)
    return xp.where(at_pin, 0.0, math.sqrt(2.0) * xp.sin(j * math.pi * s))


def pinned_roots(n: int) -> np.ndarray:
    """b_j = j pi (pinned-pinned), so that the modal stiffness is b_j^4."""
    return math.pi * np.arange(1, n + 1, dtype=np.float64)


@functools.cache
def cantilever_roots(n: int) -> np.ndarray:
    """The first ``n`` positive roots of cos(b) cosh(b) = -1 (b_1 = 1.8751...)."""
    f = lambda b: math.cos(b) + 1.0 / math.cosh(b)  # noqa: E731
    # cos b + sech b changes sign once on each [(j - 1) pi, j pi], j >= 1
    brackets = [(0.5, math.pi)] + [((j - 1) * math.pi, j * math.pi) for j in range(2, n + 1)]
    return np.array([_bisect(f, a, b) for a, b in brackets], dtype=np.float64)


@functools.cache
def _cantilever_coefficients(n: int):
    b = cantilever_roots(n)
    e = np.exp(-b)
    den = 1.0 - e**2 + 2.0 * e * np.sin(b)  # = 2 e^{-b} (sinh b + sin b)
    sigma = (1.0 + e**2 + 2.0 * e * np.cos(b)) / den  # (cosh b + cos b) / (sinh b + sin b)
    g = (np.sin(b) - np.cos(b) - e) / den  # (1 - sigma) e^{b} / 2, rewritten without overflow
    return b, sigma, g


def cantilever_phi(x, n: int):
    """Clamped (x = -1/2) - free (x = +1/2) modes
    cosh(bs) - cos(bs) - sigma (sinh(bs) - sin(bs)), normalised to int phi^2 = 1
    (modal stiffness b_j^4), in the overflow-free form of ``phi``."""
    xp = np if isinstance(x, int | float | np.ndarray | np.floating) else jnp
    b, sigma, g = _cantilever_coefficients(n)
    s = xp.asarray(x)[..., None] + 0.5
    bs = b * s
    # cosh(bs) - sigma sinh(bs) = (1 + sigma)/2 e^{-bs} + (1 - sigma)/2 e^{bs}
    hyper = 0.5 * (1.0 + sigma) * xp.exp(-bs) + g * xp.exp(b * (s - 1.0))
    # exactly 0 at the clamped end (the sum leaves round-off, which would let a load
    # there put a little energy in)
    return xp.where(s == 0.0, 0.0, hyper - xp.cos(bs) + sigma * xp.sin(bs))
