"""Galerkin model of the beam on spring-dampers with an NES (docs/model.md).

Generalised coordinates ``q = [theta, w_r, w_s, eta_1 .. eta_N]``: rigid rotation, rigid
translation of the mass centre, absolute NES displacement and the N elastic free-free
modal amplitudes. The deflection of a beam point is ``chi(x) = b(x) . q`` with
``b(x) = [-x, 1, 0, phi_1(x), .., phi_N(x)]``; the NES stretch is ``delta = s . q`` with
``s = b(xs) - e_ws``. The equations of motion are

    M q'' + C q' + K q + s (alpha delta^3 + cs delta') = f(t).

Everything here is a pure JAX function of ``Params``; ``n_modes`` is static.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from nesjax.modes import free_free_roots, phi
from nesjax.params import Params

# Indices of the named degrees of freedom in q.
THETA, WR, WS = 0, 1, 2
N_RIGID = 3


def point_vector(x, n_modes: int):
    """b(x): the row that maps q to the beam deflection at x (NES column zero)."""
    x = jnp.asarray(x, dtype=jnp.float64)
    head = jnp.stack([-x, jnp.ones_like(x), jnp.zeros_like(x)], axis=-1)
    return jnp.concatenate([head, phi(x, n_modes)], axis=-1)


def half_sine(t, amplitude, period):
    """F(t) = A sin(2 pi t / T) for 0 <= t <= T/2, else 0 (paper eq. 16)."""
    on = (t >= 0.0) & (t <= 0.5 * period)
    return jnp.where(on, amplitude * jnp.sin(2.0 * jnp.pi * t / period), 0.0)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Model:
    """Assembled Galerkin model of the paper's beam: matrices and point vectors.

    Coordinates q = (rotation, translation, NES displacement, elastic modes), n =
    n_modes + 3. The NES damper and cubic spring act along ``s`` and are not in C, K.

    Attributes:
        params: the parameters it was assembled from.
        M: (n, n) mass matrix.
        C: (n, n) support damping.
        K: (n, n) stiffness (modes and supports).
        b1: b(x) at the left edge x = -1/2 (where F1 acts).
        b2: b(x) at the right edge x = +1/2 (where F2 acts).
        bs: b(x) at the attachment point xs.
        s: the NES direction (s @ q = NES displacement minus the beam's at xs).
    """

    params: Params
    M: Any
    C: Any
    K: Any
    b1: Any
    b2: Any
    bs: Any
    s: Any

    @property
    def n_dof(self) -> int:
        return self.M.shape[-1]

    @property
    def n_modes(self) -> int:
        return self.M.shape[-1] - N_RIGID

    def force(self, t):
        """Load vector f(t) = F1(t) b(x1) + F2(t) b(x2).

        Args:
            t: time (scalar).

        Returns:
            The (n,) generalised force.
        """
        p = self.params
        return half_sine(t, p.A1, p.T1) * self.b1 + half_sine(t, p.A2, p.T2) * self.b2

    def nes_force(self, delta, ddelta):
        """Scalar NES force alpha delta^3 + cs delta' (acts along s).

        Args:
            delta: relative NES displacement s @ q.
            ddelta: its rate s @ v.

        Returns:
            The force, shaped like ``delta``.
        """
        return self.params.alpha * delta**3 + self.params.cs * ddelta

    def energies(self, q, v):
        """Kinetic, linear elastic (beam + supports) and NES spring energies.

        Args:
            q: (n,) generalised coordinates.
            v: (n,) generalised velocities.

        Returns:
            ``(kinetic, elastic, nes)`` scalars.
        """
        kinetic = 0.5 * v @ self.M @ v
        elastic = 0.5 * q @ self.K @ q
        nes = 0.25 * self.params.alpha * (self.s @ q) ** 4
        return kinetic, elastic, nes


def assemble(params: Params, n_modes: int = 7) -> Model:
    """The paper's Galerkin model: M, C, K, b(x1), b(x2), b(xs) and s.

    Args:
        params: the paper's parameters (scalars).
        n_modes: elastic free-free modes N.

    Returns:
        A ``Model``.

    Raises:
        ValueError: for ``n_modes`` not an integer >= 1.
    """
    if int(n_modes) != n_modes or n_modes < 1:
        raise ValueError(f"n_modes must be an integer >= 1, got {n_modes!r}")
    p = params
    beta4 = free_free_roots(n_modes) ** 4
    b1 = point_vector(-0.5, n_modes)
    b2 = point_vector(0.5, n_modes)
    bs = point_vector(p.xs, n_modes)
    e_ws = jnp.zeros(n_modes + N_RIGID).at[WS].set(1.0)
    s = bs - e_ws
    rigid = jnp.stack([jnp.asarray(1.0 / 12.0), jnp.asarray(1.0), jnp.asarray(p.ms, jnp.float64)])
    mass = jnp.concatenate([rigid, jnp.ones(n_modes)])
    modal = jnp.concatenate([jnp.zeros(N_RIGID), jnp.asarray(beta4)])
    K = jnp.diag(modal) + p.k1 * jnp.outer(b1, b1) + p.k2 * jnp.outer(b2, b2)
    C = p.c1 * jnp.outer(b1, b1) + p.c2 * jnp.outer(b2, b2)
    return Model(params=p, M=jnp.diag(mass), C=C, K=K, b1=b1, b2=b2, bs=bs, s=s)
