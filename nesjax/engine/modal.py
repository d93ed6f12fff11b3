"""The structure's linear part in the eigenbasis of its first-order generator.

Folding each attachment's damper into its own (rank-one) force leaves a linear
structure that is the same for every attachment design and every step size:

    y = [q_f; v_f],  y' = A y + G (sum of point forces),  G = [0; M_f^-1],

with A = V diag(mu) V^-1 and z = V^-1 y, so the trapezoidal (Newmark average-
acceleration) step is *diagonal* for every h:

    z1 = R(h) z0 + D(h) (P_rows . mean forces),
    R = (1 + h mu / 2) / (1 - h mu / 2),  D = h / (1 - h mu / 2).

Free rigid-body motions (K v = 0 and C v = 0: a free-free beam without supports, a
free-flying chain) would make A defective (a Jordan block at mu = 0); they are split
off first, q = N a + Q q_f with N^T M N = I, N^T M Q = 0, and move as free unit
masses (a'' = N^T f, integrated exactly by the trapezoidal rule). The NES masses stay
in physical coordinates.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from nesjax.engine.layout import Layout, row_vectors
from nesjax.physics.system import System


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ModalSystem:
    """One design's linear part (see the module docstring); leaves lanes-last once
    stacked by ``modal_lanes``.

    mu: (nz,) eigenvalues (one per conjugate pair when ``layout.pairs``).
    P: (n_force_rows, nz) modal images of G b for the force rows.
    U: (n_rows, nz) the point deflections are Re(U z) (+ the rigid part).
    Uv: (n_rows, nz) the same for velocities.
    V: (2m, nz) eigenvectors (z -> y, doubled with pairs); Vinv: (nz, 2m), y -> z.
    Q: (n_s, m), N: (n_s, r).
    weight: (nz,) energy weights, stored linear energy ~ sum weight |z|^2.
    B: (n_rows, r) rows of the rigid-body modes: w = Re(U z) + B a.
    cond: condition number of V (huge: a defective generator, flagged).
    z0, a0, va0, ws0, vs0: the initial state from the initial-condition loads;
    e0: its energy (kinetic + elastic + attachments), booked as input.
    w_scale: the energy the loads give the linear structure, mode by mode from the
        loads' transforms, plus e0: the controller's error scale.
    """

    mu: Any
    P: Any
    U: Any
    Uv: Any
    V: Any
    Vinv: Any
    Q: Any
    N: Any
    weight: Any
    B: Any
    cond: Any
    z0: Any
    a0: Any
    va0: Any
    ws0: Any
    vs0: Any
    e0: Any
    w_scale: Any


def _rigid_split(M, C, K, r: int):
    """(N, Q): an M-orthonormal basis N of the r-dimensional null space of [K; C] and a
    basis Q of its M-orthogonal complement."""
    n = M.shape[0]
    lam, vec = jnp.linalg.eigh(K.T @ K + C.T @ C)
    N = vec[:, :r]
    N = N @ _inv_sqrt_sym(N.T @ M @ N)
    proj = jnp.eye(n) - N @ N.T @ M  # M-orthogonal projector on the complement
    w, basis = jnp.linalg.eigh(proj @ proj.T)
    return N, basis[:, r:]


def _inv_sqrt_sym(A):
    w, v = jnp.linalg.eigh(A)
    return (v / jnp.sqrt(w)) @ v.T


def _generator(system: System, layout: Layout):
    """The flexible first-order generator A of one design's structure (its rigid-body
    motions split off) and what ``modal_system`` builds on it: (A, N, Q, Mf, Kf)."""
    M, C, K = system.structure.matrices()
    r = layout.n_rigid
    if r:
        _, Q = _rigid_split(M, C, K, r)
        Mf, Cf, Kf = Q.T @ M @ Q, Q.T @ C @ Q, Q.T @ K @ Q
    else:
        Mf, Cf, Kf = M, C, K
    m = Mf.shape[0]
    if _is_diagonal(system):  # lumped or modal mass: no solve
        minv = 1.0 / jnp.diag(Mf)
        Ak, Ac = -Kf * minv[:, None], -Cf * minv[:, None]
    else:
        Ak, Ac = -jnp.linalg.solve(Mf, Kf), -jnp.linalg.solve(Mf, Cf)
    return jnp.block([[jnp.zeros((m, m)), jnp.eye(m)], [Ak, Ac]])


def generator_eig(system: System, layout: Layout):
    """(mu, V, V^-1, cond(V)): the eigen-decomposition ``modal_system`` uses."""
    mu, V = jax.lax.linalg.eig(_generator(system, layout), compute_left_eigenvectors=False,
                               enable_eigvec_derivs=True)  # fmt: skip
    Vinv = jnp.linalg.inv(V)
    return mu, V, Vinv, jnp.linalg.norm(V, 2) * jnp.linalg.norm(Vinv, 2)


def modal_system(system: System, layout: Layout, t_end=jnp.inf, eig=None) -> ModalSystem:
    """Diagonalise one design's flexible generator (see the module docstring);
    ``eig``: its ``generator_eig`` when the caller has it (designs that share a
    structure share it)."""
    M, C, K = system.structure.matrices()
    n, r = layout.n_s, layout.n_rigid
    if r:
        N, Q = _rigid_split(M, C, K, r)
        Mf, Cf, Kf = Q.T @ M @ Q, Q.T @ C @ Q, Q.T @ K @ Q
    else:
        N, Q = jnp.zeros((n, 0)), None
        Mf, Cf, Kf = M, C, K
    m = Mf.shape[0]
    del Cf  # (the generator holds it)
    rows = row_vectors(system, layout)  # (R, n)
    rows_f = rows if Q is None else rows @ Q  # (R, m)
    if _is_diagonal(system):  # lumped or modal mass: no solve
        g_rows = rows_f[: layout.n_force_rows] / jnp.diag(Mf)
    else:
        g_rows = jnp.linalg.solve(Mf, rows_f[: layout.n_force_rows].T).T
    # Simple eigenvalues (rigid motions split off, distinct frequencies): the
    # eigenvector derivatives are valid, and the gauge of V cancels against inv(V).
    mu, V, Vinv, cond = generator_eig(system, layout) if eig is None else eig
    if layout.pairs:
        keep = jnp.argsort(-jnp.imag(mu))[:m]
        mu, Vinv = mu[keep], Vinv[keep]
        V = 2.0 * V[:, keep]
    G = jnp.concatenate([jnp.zeros_like(g_rows), g_rows], axis=1)  # rows of G b
    P = G.astype(V.dtype) @ Vinv.T
    U = rows_f.astype(V.dtype) @ V[:m]
    Uv = rows_f.astype(V.dtype) @ V[m:]
    W = jax.scipy.linalg.block_diag(Kf, Mf).astype(V.dtype)
    weight = (0.25 if layout.pairs else 0.5) * jnp.real(jnp.einsum("ij,ik,kj->j", V.conj(), W, V))
    B = rows @ N
    k = len(system.nes)
    if layout.n_initial:
        q0, v0 = system.initial_state()
        Mfull, _, _ = system.matrices()
        e0 = 0.5 * v0 @ Mfull @ v0 + system.potential(q0)
        qs, vs = q0[:n], v0[:n]
        a0, va0 = N.T @ M @ qs, N.T @ M @ vs
        if Q is None:
            qf, vf = qs, vs
        else:  # M-orthogonal projection on the complement, in Q's coordinates
            proj = jnp.linalg.solve(Mf, Q.T @ M)
            qf, vf = proj @ qs, proj @ vs
        z0 = Vinv @ jnp.concatenate([qf, vf]).astype(Vinv.dtype)
        ws0, vs0 = q0[n:], v0[n:]
    else:
        z0, a0, va0 = jnp.zeros(mu.shape, mu.dtype), jnp.zeros(r), jnp.zeros(r)
        ws0, vs0, e0 = jnp.zeros(k), jnp.zeros(k), jnp.zeros(())
    w_scale = linear_input_energy(system, layout, mu, P, weight, B, t_end) + e0
    return ModalSystem(mu=mu, P=P, U=U, Uv=Uv, V=V, Vinv=Vinv, Q=jnp.eye(n) if Q is None else Q, N=N, weight=weight, B=B,
                       cond=cond, z0=z0, a0=a0, va0=va0, ws0=ws0, vs0=vs0, e0=e0, w_scale=w_scale)  # fmt: skip


def linear_input_energy(system: System, layout: Layout, mu, P, weight, B, t_end):
    """Energy the force loads give the structure without its attachments, at the end
    of the last load: sum_j weight_j |z_j|^2 with z_j = sum_l P_lj e^(mu_j (t_e -
    t_l)) R_l(mu_j) (``Load.response``: the mode's response at the load's own end t_l),
    plus 1/2 |sum_l B_l R_l(0)|^2 for the rigid modes. Exact for a linear structure
    whose modes decouple in energy (undamped, or classically damped)."""
    loads = system.force_loads
    if not loads:
        return jnp.zeros(())
    ends = [jnp.minimum(ld.end_time(t_end), t_end) for ld in loads]
    t_e = functools.reduce(jnp.maximum, ends)
    z = sum(P[row] * jnp.exp(mu * (t_e - end)) * ld.response(mu, t_end)
            for ld, row, end in zip(loads, layout.load_rows, ends))  # fmt: skip
    e = jnp.sum(weight * jnp.abs(z) ** 2)
    if layout.n_rigid:
        zero = jnp.zeros((), jnp.complex128)
        impulse = sum(B[row] * jnp.real(ld.response(zero, t_end)) for ld, row in zip(loads, layout.load_rows))
        e = e + 0.5 * jnp.sum(impulse**2)
    return e


def _is_diagonal(system: System) -> bool:
    return bool(getattr(system.structure, "diagonal_mass", False))


def modal_lanes(flat: System, layout: Layout, t_end=jnp.inf, shared: bool = False) -> ModalSystem:
    """``modal_system`` of every design of a flat (lanes-first) system, lanes last
    (``shared``: every lane has the same structure, so one eigen-decomposition).

    One design per LAPACK call (a sequential map, not vmap): jaxlib 0.10's batched
    LAPACK kernels split a batch over the thread pool that runs the program's other
    kernels and block on it, so two batched calls at once can deadlock a small pool
    (seen on 2 cores)."""
    eig = None
    if shared:  # one structure for every lane: one eigen-decomposition
        eig = generator_eig(jax.tree_util.tree_map(lambda a: a[0], flat), layout)
    systems = jax.lax.map(lambda s: modal_system(s, layout, t_end, eig), flat)
    return jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, 0, -1), systems)


# -- host-side analysis (concrete values): rigid modes and damping regime --------------

_HOST_TOL = 1e-9


def structure_matrices_numpy(structure) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(M, C, K) of one concrete design as NumPy arrays, through one small compiled
    program per structure type and shape (no eager one-op programs; cached on disk).
    A compiled program runs on concrete values even inside an outer jit trace."""
    leaves, treedef = jax.tree_util.tree_flatten(structure)
    leaves = [np.asarray(v, np.float64) for v in leaves]
    key = (treedef, tuple(v.shape for v in leaves))
    if key not in _COMPILED:
        args = jax.tree_util.tree_unflatten(treedef, leaves)
        _COMPILED[key] = jax.jit(lambda s: s.matrices()).lower(args).compile()
    return tuple(np.asarray(a) for a in _COMPILED[key](jax.tree_util.tree_unflatten(treedef, leaves)))


_COMPILED: dict = {}


@functools.lru_cache(maxsize=4096)
def _analyse(key: bytes, n: int, M_bytes: bytes, C_bytes: bytes, K_bytes: bytes) -> tuple[int, bool]:
    M, C, K = (np.frombuffer(b).reshape(n, n) for b in (M_bytes, C_bytes, K_bytes))
    sv = np.linalg.svd(np.vstack([K, C]), compute_uv=False)
    scale = max(sv.max() if sv.size else 0.0, np.abs(M).max(), 1e-300)
    r = int(np.count_nonzero(sv <= _HOST_TOL * scale))
    if r:
        # the complement's generator, as the engine builds it
        import jax.numpy as jnp_

        N, Q = (np.asarray(a) for a in _rigid_split(jnp_.asarray(M), jnp_.asarray(C), jnp_.asarray(K), r))
        M, C, K = Q.T @ M @ Q, Q.T @ C @ Q, Q.T @ K @ Q
    m = M.shape[0]
    if m == 0:
        return r, True
    Minv = np.linalg.inv(M)
    A = np.block([[np.zeros((m, m)), np.eye(m)], [-Minv @ K, -Minv @ C]])
    mu = np.linalg.eigvals(A)
    real = np.abs(mu.imag) <= _HOST_TOL * np.maximum(np.abs(mu), 1e-300)
    pairs = not np.any(real)
    defective = _defective_real_eigenvalue(A, np.sort(mu.real[real]), scale=max(np.abs(A).max(), 1e-300))
    if defective is not None:  # a Jordan block: no eigenbasis for the diagonal step
        raise ValueError(f"the structure has a critically damped mode (a double real eigenvalue {defective:.6g} "
                         "with one eigenvector): nesjax's modal step needs an eigenbasis; move the damping off "
                         "critical by a relative 1e-6 (the response changes by about as much)")  # fmt: skip
    return r, bool(pairs)


def _defective_real_eigenvalue(A: np.ndarray, re: np.ndarray, scale: float) -> float | None:
    """A repeated real eigenvalue of A with fewer eigenvectors than its multiplicity
    (critical damping), or None. A repeated eigenvalue with a full eigenspace is
    physics, not a defect: two damped rigid-body motions of a structure on dampers
    alone both have the eigenvalue 0, each with its own eigenvector."""
    i = 0
    while i < re.size:
        j = i + 1
        while j < re.size and abs(re[j] - re[i]) <= 1e-6 * max(abs(re[i]), 1e-8 * scale):
            j += 1
        if j - i > 1:
            lam = float(np.mean(re[i:j]))
            sv = np.linalg.svd(A - lam * np.eye(A.shape[0]), compute_uv=False)
            # the eigenspace's dimension: singular values at the level of the eigenvalues' spread
            tol = max(1e-7 * scale, 10 * abs(re[j - 1] - re[i]))
            if np.count_nonzero(sv <= tol) < j - i:
                return lam
        i = j
    return None


def analyse_structures(flat_structure, n_lanes: int) -> tuple[int, bool]:
    """(number of free rigid-body modes, every flexible mode underdamped) over all
    designs of a flat structure with concrete leaves (distinct designs analysed once).

    Raises:
        ValueError: designs of one batch differ in their number of rigid-body modes.
    """
    leaves = jax.tree_util.tree_leaves(flat_structure)
    table = np.concatenate([np.asarray(leaf, np.float64).reshape(n_lanes, -1) for leaf in leaves], axis=1) if leaves \
        else np.zeros((n_lanes, 0))
    _, first = np.unique(table, axis=0, return_index=True)
    results = []
    for i in first:
        one = jax.tree_util.tree_map(lambda a, i=i: np.asarray(a)[i], flat_structure)
        mats = structure_matrices_numpy(one)
        n = mats[0].shape[0]
        key = type(flat_structure).__name__.encode() + table[i].tobytes()
        results.append(_analyse(key, n, *(np.ascontiguousarray(a, dtype=np.float64).tobytes() for a in mats)))
    ranks = sorted({r for r, _ in results})
    if len(ranks) > 1:
        raise ValueError(f"the designs of one batch have different numbers of free rigid-body modes "
                         f"({ranks}): run them in separate batches")  # fmt: skip
    return (ranks[0] if ranks else 0), all(p for _, p in results)
