"""The beam's linear part in the eigenbasis of its first-order generator.

Folding the NES damper into the rank-one NES force leaves a linear beam system that
is the same for every NES design and every step size:

    y = [q_b; v_b],   y' = A y + G (F1 b1 + F2 b2 - N bs),   G = [0; M_b^-1],

with q_b the beam coordinates (theta, w_r, eta), N = alpha delta^3 + cs delta' the NES
force and bs the beam part of b(xs). With A = V diag(mu) V^-1 and z = V^-1 y, the
trapezoidal (Newmark average-acceleration) step is *diagonal* for every h:

    z1 = R(h) z0 + D(h) (P1 F1bar + P2 F2bar - Ps Nbar),
    R = (1 + h mu / 2) / (1 - h mu / 2),  D = h / (1 - h mu / 2).

So changing dt costs nothing and a step is O(n) work. The NES mass (a free mass
pushed by N) is kept in physical coordinates. A needs both supports stiff (k1, k2 > 0):
a free rigid-body motion would make it defective (not diagonalisable).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from nesjax.model import N_RIGID, WS, Model
from nesjax.modes import free_free_roots, phi_numpy


def beam_index(n_modes: int) -> np.ndarray:
    """q indices of the beam coordinates (all but the NES displacement)."""
    return np.array([i for i in range(n_modes + N_RIGID) if i != WS])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ModalSystem:
    """Eigen-decomposition of the beam's linear generator plus the point functionals.

    mu: (2nb,) complex eigenvalues. P: (3, 2nb) modal images of G b1, G b2, G bs.
    U: (3, 2nb) rows giving the deflection at x1, x2, xs from z (take the real part);
    Uv: the same for velocities. V: (2nb, 2nb) eigenvectors (z -> y).
    weight: (2nb,) energy weights, E ~ sum weight |z|^2 (exact for undamped modes).
    """

    mu: Any
    P: Any
    U: Any
    Uv: Any
    V: Any
    weight: Any


def beam_generator(model: Model):
    """A of y' = A y for the beam coordinates y = [q_b; v_b] (NES dof removed), and
    the beam index, masses and stiffness it was built from."""
    idx = beam_index(model.n_modes)
    nb = idx.size
    m_b = jnp.diag(model.M)[idx]
    k_b = model.K[jnp.ix_(idx, idx)]
    c_b = model.C[jnp.ix_(idx, idx)]
    A = jnp.block([[jnp.zeros((nb, nb)), jnp.eye(nb)], [-k_b / m_b[:, None], -c_b / m_b[:, None]]])
    return A, idx, m_b, k_b


def modal_system(model: Model, pairs: bool = False) -> ModalSystem:
    """Diagonalise the beam generator of one parameter set.

    ``pairs=True`` keeps one eigenvalue of each complex-conjugate pair (the one with
    positive imaginary part) and doubles U, Uv, V and the weights: for a real state the
    conjugate component is the conjugate, so half the work gives the same real
    response. It needs every beam mode underdamped (``underdamped`` checks).
    """
    A, idx, m_b, k_b = beam_generator(model)
    nb = idx.size
    # The eigenvalues are simple (distinct frequencies, stiff supports), so the
    # eigenvector derivatives are valid; the gauge of V cancels against inv(V).
    mu, V = jax.lax.linalg.eig(A, compute_left_eigenvectors=False, enable_eigvec_derivs=True)
    Vinv = jnp.linalg.inv(V)
    if pairs:
        keep = jnp.argsort(-jnp.imag(mu))[:nb]
        mu, Vinv = mu[keep], Vinv[keep]
        V = 2.0 * V[:, keep]
    points = jnp.stack([model.b1[idx], model.b2[idx], model.bs[idx]])  # (3, nb)
    G_points = jnp.concatenate([jnp.zeros((3, nb)), points / m_b], axis=1)  # rows of G b
    P = G_points.astype(V.dtype) @ Vinv.T
    U = points.astype(V.dtype) @ V[:nb]
    Uv = points.astype(V.dtype) @ V[nb:]
    W = jax.scipy.linalg.block_diag(k_b, jnp.diag(m_b)).astype(V.dtype)
    # E ~ sum weight |z|^2; with pairs V is doubled, so weight = 2 (V/2)^H W (V/2) / 2
    weight = (0.25 if pairs else 0.5) * jnp.real(jnp.einsum("ij,ik,kj->j", V.conj(), W, V))
    return ModalSystem(mu=mu, P=P, U=U, Uv=Uv, V=V, weight=weight)


def underdamped(k1, k2, c1, c2, n_modes: int) -> bool:
    """True when every beam mode is an underdamped oscillation for all the supports
    given (arrays broadcast); then ``modal_system(..., pairs=True)`` is exact."""
    cols = [
        np.ravel(a) for a in np.broadcast_arrays(*(np.asarray(v, float) for v in (k1, k2, c1, c2)))
    ]
    rows = np.unique(np.stack(cols, axis=1), axis=0)
    return all(_underdamped_one(*map(float, row), int(n_modes)) for row in rows)


@functools.lru_cache(maxsize=4096)
def _underdamped_one(k1: float, k2: float, c1: float, c2: float, n_modes: int) -> bool:
    # NumPy only, no JAX: an eager JAX assembly compiles ~60 one-op programs on a
    # fresh process (1.5 s), before the simulation's own compile.
    rows = np.stack([beam_point_row(x, n_modes) for x in (-0.5, 0.5)])  # (2, nb)
    nb = rows.shape[1]
    m = np.concatenate([[1.0 / 12.0, 1.0], np.ones(n_modes)])
    k = np.diag(np.concatenate([[0.0, 0.0], free_free_roots(n_modes) ** 4]))
    k = k + k1 * np.outer(rows[0], rows[0]) + k2 * np.outer(rows[1], rows[1])
    c = c1 * np.outer(rows[0], rows[0]) + c2 * np.outer(rows[1], rows[1])
    A = np.block([[np.zeros((nb, nb)), np.eye(nb)], [-k / m[:, None], -c / m[:, None]]])
    mu = np.linalg.eigvals(A)
    return not np.any(np.abs(mu.imag) <= 1e-9 * np.abs(mu))


def beam_point_row(x: float, n_modes: int) -> np.ndarray:
    """b(x) on the beam coordinates [theta, w_r, eta_1..eta_N], in NumPy."""
    return np.concatenate([[-x, 1.0], np.asarray(phi_numpy(x, n_modes))])
