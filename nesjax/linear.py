"""Linear (modal) analysis of the beam on springs, with or without the NES."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from nesjax.model import N_RIGID, WS, assemble, point_vector
from nesjax.params import Params


# Beam degrees of freedom: every q index but the NES displacement.
def beam_index(n_modes: int) -> np.ndarray:
    return np.array([i for i in range(n_modes + N_RIGID) if i != WS])


def _check_n_modes(n_modes) -> int:
    if isinstance(n_modes, bool) or int(n_modes) != n_modes or n_modes < 1:
        raise ValueError(f"n_modes must be an integer >= 1, got {n_modes!r}")
    return int(n_modes)


def _bare_eigh(params: Params, n_modes: int):
    model = assemble(params, n_modes)
    idx = beam_index(n_modes)
    m = jnp.diag(model.M)[idx]
    k = model.K[jnp.ix_(idx, idx)]
    scale = 1.0 / jnp.sqrt(m)
    lam, y = jnp.linalg.eigh(scale[:, None] * k * scale[None, :])
    return lam, scale[:, None] * y  # M-orthonormal eigenvectors in q_beam


def natural_frequencies(params: Params | None = None, n_modes: int = 7, with_nes: bool = False):
    """Ascending non-dimensional angular natural frequencies (``n_modes + 2`` values).

    Without the NES: the undamped frequencies of the beam on its springs (paper Table 1,
    with the two rigid-body-dominated modes first); differentiable in every parameter.
    With the NES (``with_nes=True``): the damped frequencies Im(lambda) of the linearised
    system (the cubic spring has no linear part, so the NES couples through its damper
    ``cs`` and mass ``ms`` only; paper Table 2). The NES's own non-oscillatory roots (a
    zero root and a real decaying one) are left out. Support damping c1, c2 enters only
    this second form.

    Args:
        params: the paper's parameters (default ``Params()``); scalars only.
        n_modes: elastic free-free modes N of the Galerkin model.
        with_nes: include the NES's mass and damper (damped frequencies).

    Returns:
        A JAX array of ``n_modes + 2`` angular frequencies, ascending.

    Raises:
        ValueError: for a bad ``n_modes``.
    """
    params = Params() if params is None else params
    n_modes = _check_n_modes(n_modes)
    if not with_nes:
        lam, _ = _bare_eigh(params, n_modes)
        return jnp.sqrt(jnp.clip(lam, 0.0, None))
    model = assemble(params, n_modes)
    n = model.n_dof
    M, K = np.asarray(model.M), np.asarray(model.K)
    C = np.asarray(model.C) + float(params.cs) * np.outer(np.asarray(model.s), np.asarray(model.s))
    Minv = np.linalg.inv(M)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-Minv @ K, -Minv @ C]])
    lam = np.linalg.eigvals(A)
    tol = 1e-9 * max(1.0, float(np.max(np.abs(lam))))
    omega = np.sort(lam.imag[lam.imag > tol])
    return jnp.asarray(omega[: n_modes + 2])


def mode_shapes(params: Params | None = None, n_modes: int = 7, x=None, n_shapes: int = 6):
    """Linear mode shapes of the bare beam on its springs (paper Fig. 3).

    Returns ``(omega, x, shapes)``: the first ``n_shapes`` frequencies, the grid (default
    201 points on [-1/2, 1/2]) and the deflections ``shapes[j, i]`` of mode j at x_i,
    each scaled to a maximum absolute deflection of 1 with a positive largest value at
    the left edge side (a sign convention only).

    Args:
        params: the paper's parameters (default ``Params()``).
        n_modes: elastic free-free modes N of the Galerkin model.
        x: positions on [-1/2, 1/2] (default 201 evenly spaced points).
        n_shapes: how many of the lowest modes to return, at most ``n_modes + 2``.

    Returns:
        ``(omega, x, shapes)`` with shapes ``(n_shapes,)``, ``(n_x,)``, ``(n_shapes, n_x)``.

    Raises:
        ValueError: for a bad ``n_modes`` or ``n_shapes``, or x off the beam.
    """
    params = Params() if params is None else params
    n_modes = _check_n_modes(n_modes)
    if n_shapes < 1 or n_shapes > n_modes + 2:
        raise ValueError(f"n_shapes must be in [1, {n_modes + 2}], got {n_shapes}")
    x = jnp.linspace(-0.5, 0.5, 201) if x is None else jnp.asarray(x, jnp.float64)
    if jnp.any((x < -0.5) | (x > 0.5)):
        raise ValueError("mode_shapes: x must lie on the beam, in [-0.5, 0.5]")
    lam, vecs = _bare_eigh(params, n_modes)
    idx = beam_index(n_modes)
    rows = point_vector(x, n_modes)[:, idx]  # (len(x), n_beam)
    w = (rows @ vecs[:, :n_shapes]).T
    peak = jnp.take_along_axis(w, jnp.argmax(jnp.abs(w), axis=1)[:, None], axis=1)
    w = w / peak
    return jnp.sqrt(jnp.clip(lam[:n_shapes], 0.0, None)), x, w
