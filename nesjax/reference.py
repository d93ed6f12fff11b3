"""Independent reference: scipy ``solve_ivp`` on the same equations, in physical
coordinates with the full matrices (no modal basis, no Newmark), NumPy only.

The first-order system y = [q, q', W_in, E_d (per NES), E_damp] is integrated
piecewise between the loads' break times (pulse ends, sample times), so a high-order
method (DOP853) sees a smooth right-hand side on each piece. At rtol 1e-12 its E_NES
is a reference for the integrator, for the paper's ``Params`` or any ``System``.
"""

from __future__ import annotations

import time
from typing import Any

import jax
import numpy as np
from scipy.integrate import solve_ivp

from nesjax.params import Params, as_system
from nesjax.physics import System


def _on_host(element):
    """An element with plain-float leaves (its law then runs as NumPy scalars)."""
    return jax.tree_util.tree_map(lambda v: float(np.asarray(v)), element)


def _host(system: System):
    """Matrices, element rows and laws, and the load functions of one concrete design,
    in NumPy. K holds the laws' linear terms (``System.matrices``); the rest of each
    law comes from the element's ``nonlinear_force`` / ``nonlinear_potential``."""
    M, C, K = (np.asarray(a) for a in jax.jit(lambda s: s.matrices())(system))
    n = system.n_dof
    S = np.array([np.asarray(system.nes_direction(j)) for j in range(len(system.nes))]).reshape(-1, n)
    R = np.array([np.asarray(system.point_row(sp.at)) for sp in system.springs]).reshape(-1, n)
    rows = np.concatenate([S, R])  # every element's stretch: rows @ q
    elements = [_on_host(el) for el in system.nes + system.springs]
    c_nes = np.array([float(nes.damping) for nes in system.nes])
    loads = [(ld.numpy_force(), np.asarray(system.point_row(ld.at))) for ld in system.force_loads]  # Load interface
    # the structure's own damping, without the NES dampers (booked apart)
    C_struct = C - (S.T * c_nes) @ S if len(system.nes) else C
    return M, C, C_struct, K, S, c_nes, rows, elements, loads


def _element_force(rows, elements, q):
    d = rows @ q
    return rows.T @ np.array([el.nonlinear_force(x) for el, x in zip(elements, d)]) if elements else 0.0


def _energy(M, K, rows, elements, q, v):
    return 0.5 * v @ M @ v + 0.5 * q @ K @ q + sum(el.nonlinear_potential(x) for el, x in zip(elements, rows @ q))


def reference_solution(
    model: Params | System | None = None,
    *,
    t_end: float = 20.0,
    n_modes: int = 7,
    rtol: float = 1e-12,
    atol: float = 1e-14,
    method: str = "DOP853",
    t_eval=None,
) -> dict[str, Any]:
    """E_NES and the energy terms from scipy's ``solve_ivp`` (piecewise in time).

    Args:
        model: the paper's ``Params`` (default) or a ``System`` (one design).
        t_end: final time.
        n_modes: elastic modes (``Params`` only).
        rtol: ``solve_ivp``'s relative tolerance.
        atol: its absolute tolerance.
        method: its method.
        t_eval: optional output times (then ``t`` and ``y`` are returned too).

    Returns:
        A dict with ``e_nes, e_nes_each, input_work, nes_dissipation,
        support_dissipation, stored_energy, nfev, seconds`` (and ``t``, ``y``).

    Raises:
        RuntimeError: ``solve_ivp`` failed on a piece.
    """
    system = as_system(model, n_modes)
    M, C, C_struct, K, S, c_nes, rows, elements, loads = _host(system)
    n, k = M.shape[0], S.shape[0]
    Minv = np.linalg.inv(M)

    def rhs(t, y, pieces):
        q, v = y[:n], y[n : 2 * n]
        f = sum((force(t, on) * row for ((force, _, _), row), on in zip(loads, pieces)), np.zeros(n))
        dd = S @ v
        acc = Minv @ (f - C @ v - K @ q - _element_force(rows, elements, q))
        return np.concatenate([v, acc, [f @ v], c_nes * dd**2, [v @ C_struct @ v]])

    q0, v0 = (np.asarray(a) for a in jax.jit(lambda s: s.initial_state())(system))
    e0 = _energy(M, K, rows, elements, q0, v0) if system.initial_loads else 0.0
    y0 = np.concatenate([q0, v0, [0.0], np.zeros(k), [0.0]])
    start = time.perf_counter()
    y, nfev, ts, ys = _piecewise(rhs, y0, _cuts(loads, t_end), loads, t_eval, method, rtol, atol)
    seconds = time.perf_counter() - start
    q, v = y[:n], y[n : 2 * n]
    work = y[2 * n] + e0
    e_d_each = y[2 * n + 1 : 2 * n + 1 + k]
    out = {
        "e_nes": float(np.sum(e_d_each) / work),
        "e_nes_each": (e_d_each / work).tolist(),
        "input_work": float(work),
        "nes_dissipation": float(np.sum(e_d_each)),
        "support_dissipation": float(y[2 * n + 1 + k]),
        "stored_energy": float(_energy(M, K, rows, elements, q, v)),
        "nfev": nfev,
        "seconds": seconds,
    }
    if t_eval is not None:
        out["t"] = np.concatenate(ts) if ts else np.zeros(0)
        out["y"] = np.concatenate(ys) if ys else np.zeros((0, 2 * n + 3))
    return out


def _cuts(loads, t_end) -> list[float]:
    """0, every load break inside the run, t_end: the pieces on which the force is smooth."""
    breaks = {0.0, float(t_end)}
    for (_, times, _), _row in loads:
        breaks |= {float(b) for b in times if 0 < b < t_end}
    return sorted(breaks)


def _piecewise(rhs, y, cuts, loads, t_eval, method, rtol, atol):
    """``solve_ivp`` piece by piece (each load switched on where the piece lies in its
    support). Returns (final state, evaluations, sample times, samples)."""
    nfev, ts, ys = 0, [], []
    for t0, t1 in zip(cuts[:-1], cuts[1:]):
        mid = 0.5 * (t0 + t1)
        pieces = [float(lo <= mid < hi) for (_, _, (lo, hi)), _row in loads]
        te = None
        if t_eval is not None:
            t_eval = np.asarray(t_eval)
            te = t_eval[(t_eval >= t0) & (t_eval <= t1)]
        sol = solve_ivp(rhs, (t0, t1), y, method=method, rtol=rtol, atol=atol, args=(pieces,), t_eval=te)
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed on [{t0}, {t1}]: {sol.message}")
        nfev += sol.nfev
        y = sol.y[:, -1]
        if te is not None and te.size:
            ts.append(sol.t)
            ys.append(sol.y.T)
    return y, nfev, ts, ys
