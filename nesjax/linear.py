"""Linear (modal) analysis of any ``System``: natural frequencies and mode shapes, of
the bare structure or of the structure with its absorbers linearised about rest.

The paper's ``Params`` is turned into its ``System`` first (``Params.to_system``), so
the beam's matrices are built in one place (``FreeFreeBeam.matrices``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from nesjax.params import Params, as_system
from nesjax.physics import System
from nesjax.physics.system import linear_modes


def _bare_modes(system: System):
    """Undamped frequencies and M-orthonormal shapes of the structure alone."""
    M, _, K = system.structure.matrices()
    return linear_modes(M, K)


def natural_frequencies(model: Params | System | None = None, n_modes: int = 7, with_nes: bool = False):
    """Ascending non-dimensional angular natural frequencies.

    Without the NES: the undamped frequencies of the bare structure (for the paper's
    beam, Table 1, with the two rigid-body-dominated modes first; for any ``System``,
    one per structure coordinate, rigid-body modes at 0); differentiable in every
    parameter. With the NES (``with_nes=True``): the damped frequencies Im(lambda) of
    the whole system linearised about rest (each element's linear term in K, the NES
    dampers in C; a purely cubic NES couples through its damper and mass only: paper
    Table 2). The absorbers' own non-oscillatory roots are left out; structure damping
    enters only this second form.

    Args:
        model: the paper's ``Params`` (default ``Params()``) or a ``System`` (one
            design: scalars only).
        n_modes: elastic free-free modes N of the Galerkin model (``Params`` only; a
            beam ``System`` carries its own ``n_modes``).
        with_nes: include the absorbers (damped frequencies).

    Returns:
        A JAX array of angular frequencies, ascending: one per structure coordinate
        (``n_modes + 2`` for the paper's beam); with the NES, one per oscillatory root
        (an NES with a linear spring adds its own).

    Raises:
        ValueError: for a bad ``n_modes``.
        TypeError: neither ``Params`` nor ``System``.
    """
    system = as_system(model, n_modes)
    if not with_nes:
        return _bare_modes(system)[0]
    M, C, K = (np.asarray(a) for a in system.matrices())
    n = M.shape[0]
    Minv = np.linalg.inv(M)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-Minv @ K, -Minv @ C]])
    lam = np.linalg.eigvals(A)
    tol = 1e-9 * max(1.0, float(np.max(np.abs(lam))))
    omega = np.sort(lam.imag[lam.imag > tol])
    return jnp.asarray(omega)


def mode_shapes(model: Params | System | None = None, n_modes: int = 7, x=None, n_shapes: int = 6):
    """Linear mode shapes of the bare structure (paper Fig. 3 for the beam).

    Returns ``(omega, x, shapes)``: the first ``n_shapes`` frequencies, the points and
    the deflections ``shapes[j, i]`` of mode j at point i, each scaled to a maximum
    absolute deflection of 1 with a positive largest value (a sign convention only).
    On a beam the points are positions (default 201 evenly spaced over the beam); on
    other structures, their named points (default all of them).

    Args:
        model: the paper's ``Params`` (default ``Params()``) or a ``System``.
        n_modes: elastic free-free modes N of the Galerkin model (``Params`` only).
        x: positions on the beam, or point names of the structure.
        n_shapes: how many of the lowest modes to return, at most one per coordinate.

    Returns:
        ``(omega, x, shapes)`` with shapes ``(n_shapes,)``, ``(n_x,)``, ``(n_shapes, n_x)``.

    Raises:
        ValueError: for a bad ``n_modes`` or ``n_shapes``, or points off the structure.
    """
    system = as_system(model, n_modes)
    st = system.structure
    if n_shapes < 1 or n_shapes > st.n_dof:
        raise ValueError(f"n_shapes must be in [1, {st.n_dof}], got {n_shapes}")
    if x is None:
        x = tuple(st.point_names) if st.domain is None else jnp.linspace(*st.domain, 201)
    if isinstance(x, str) or (isinstance(x, tuple | list) and x and isinstance(x[0], str)):
        names = (x,) if isinstance(x, str) else tuple(x)
        for name in names:
            st.check_point(name, "mode_shapes: x")
        rows = jnp.stack([st.point_row(name) for name in names])
        x = names
    else:
        x = jnp.asarray(x, jnp.float64)
        for v in np.atleast_1d(np.asarray(x)):
            try:
                st.check_point(float(v), "mode_shapes: x")
            except ValueError:
                raise ValueError(f"mode_shapes: x must lie on the {type(st).__name__}, got {float(v)}") from None
        rows = jax.vmap(st.point_row)(x)
    omega, vecs = _bare_modes(system)
    w = (rows @ vecs[:, :n_shapes]).T
    peak = jnp.take_along_axis(w, jnp.argmax(jnp.abs(w), axis=1)[:, None], axis=1)
    w = w / jnp.where(peak == 0, 1.0, peak)
    return omega[:n_shapes], x, w
