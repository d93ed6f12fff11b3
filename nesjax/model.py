"""Galerkin model of the beam on spring-dampers with an NES (docs/model.md).

Generalised coordinates ``q = [theta, w_r, w_s, eta_1 .. eta_N]``: rigid rotation, rigid
translation of the mass centre, absolute NES displacement and the N elastic free-free
modal amplitudes. The deflection of a beam point is ``chi(x) = b(x) . q`` with
``b(x) = [-x, 1, 0, phi_1(x), .., phi_N(x)]``; the NES stretch is ``delta = s . q`` with
``s = b(xs) - e_ws``. The equations of motion are

    M q'' + C q' + K q + s (alpha delta^3 + cs delta') = f(t).

The matrices come from ``Params.to_system()`` (the ``FreeFreeBeam``): this module
only reorders them into the paper's coordinates; ``n_modes`` is static.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from nesjax.params import Params

# Indices of the named degrees of freedom in q.
THETA, WR, WS = 0, 1, 2
N_RIGID = 3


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
        nes: the NES element of ``params.to_system`` (its law gives the energy).
    """

    params: Params
    M: Any
    C: Any
    K: Any
    b1: Any
    b2: Any
    bs: Any
    s: Any
    nes: Any = None

    @property
    def n_dof(self) -> int:
        return self.M.shape[-1]

    @property
    def n_modes(self) -> int:
        return self.M.shape[-1] - N_RIGID

    def force(self, t):
        """Load vector f(t) = F1(t) b(x1) + F2(t) b(x2) (the ``HalfSine`` loads of
        ``Params.to_system``).

        Args:
            t: time (scalar).

        Returns:
            The (n,) generalised force.
        """
        loads = self.params.to_system(n_modes=self.n_modes).loads
        t = jnp.asarray(t, jnp.float64)
        return sum(ld.force(t, ld.piece(t)) * b for ld, b in zip(loads, (self.b1, self.b2)))

    def nes_force(self, delta, ddelta):
        """Scalar NES force alpha delta^3 + cs delta' (acts along s): the ``NES``
        element's law plus its damper.

        Args:
            delta: relative NES displacement s @ q.
            ddelta: its rate s @ v.

        Returns:
            The force, shaped like ``delta``.
        """
        return self.nes.force(delta) + self.params.cs * ddelta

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
        return kinetic, elastic, self.nes.potential(self.s @ q)


def assemble(params: Params, n_modes: int = 7) -> Model:
    """The paper's Galerkin model: M, C, K, b(x1), b(x2), b(xs) and s, in the order
    q = [theta, w_r, w_s, eta_1 .. eta_N].

    The matrices are those of ``params.to_system(n_modes)`` (``FreeFreeBeam``, where
    the beam is built), with the NES coordinate moved to third place.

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
    system = params.to_system(n_modes=int(n_modes))
    ns = system.structure.n_dof
    order = jnp.array([THETA, WR, ns] + list(range(N_RIGID - 1, ns)))  # the system's q is [theta, w_r, eta, w_s]
    M, _, K = system.matrices()  # no linear NES spring: K is the beam's and the supports'
    _, C, _ = system.structure.matrices()
    C = jnp.zeros_like(M).at[:ns, :ns].set(C)  # the supports' dampers (the NES damper acts along s)
    pick = lambda a: a[jnp.ix_(order, order)]  # noqa: E731
    row = lambda at: system.point_row(at)[order]  # noqa: E731
    return Model(params=params, M=pick(M), C=pick(C), K=pick(K), b1=row("x1"), b2=row("x2"), bs=row(params.xs),
                 s=system.nes_direction(0)[order], nes=system.nes[0])  # fmt: skip
