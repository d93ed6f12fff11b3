"""Independent reference: scipy ``solve_ivp`` on the same equations (NumPy only).

The first-order system y = [q, q', W_in, E_d, E_sup] is integrated piecewise between
the load's kinks (the pulse ends t = T_i / 2), so a high-order method (DOP853) sees a
smooth right-hand side on each piece. At rtol 1e-12 its E_NES is a reference for the
Newmark integrator.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from scipy.integrate import solve_ivp

from nesjax.model import assemble
from nesjax.params import Params


def _system(params: Params, n_modes: int):
    model = assemble(params, n_modes)
    M = np.asarray(model.M)
    Minv = 1.0 / np.diag(M)
    K, C = np.asarray(model.K), np.asarray(model.C)
    b1, b2, s = np.asarray(model.b1), np.asarray(model.b2), np.asarray(model.s)
    p = params.to_floats()
    return M, Minv, K, C, b1, b2, s, p


def reference_solution(
    params: Params | None = None,
    *,
    t_end: float = 20.0,
    n_modes: int = 7,
    rtol: float = 1e-12,
    atol: float = 1e-14,
    method: str = "DOP853",
    t_eval=None,
) -> dict[str, Any]:
    """E_NES and the energy terms from scipy's ``solve_ivp`` (piecewise in time).

    Returns a dict with ``e_nes, input_work, nes_dissipation, support_dissipation,
    stored_energy, nfev, seconds`` and, when ``t_eval`` is given, ``t`` and ``y``.
    """
    params = Params() if params is None else params
    M, Minv, K, C, b1, b2, s, p = _system(params, n_modes)
    n = M.shape[0]
    A = np.array([p["A1"], p["A2"]])
    T = np.array([p["T1"], p["T2"]])
    alpha, cs = p["alpha"], p["cs"]

    def rhs(t, y, on):
        q, v = y[:n], y[n : 2 * n]
        F = on * A * np.sin(2 * np.pi * t / T)
        f = F[0] * b1 + F[1] * b2
        d, dd = s @ q, s @ v
        fn = alpha * d**3 + cs * dd
        acc = Minv * (f - C @ v - K @ q - fn * s)
        return np.concatenate([v, acc, [f @ v, cs * dd**2, v @ C @ v]])

    cuts = sorted({float(x) for x in 0.5 * T if 0 < x < t_end} | {0.0, float(t_end)})
    y = np.zeros(2 * n + 3)
    nfev = 0
    ts, ys = [], []
    start = time.perf_counter()
    for t0, t1 in zip(cuts[:-1], cuts[1:]):
        on = (0.5 * (t0 + t1) < 0.5 * T).astype(float)
        te = None
        if t_eval is not None:
            t_eval = np.asarray(t_eval)
            te = t_eval[(t_eval >= t0) & (t_eval <= t1)]
        sol = solve_ivp(rhs, (t0, t1), y, method=method, rtol=rtol, atol=atol, args=(on,), t_eval=te)
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed on [{t0}, {t1}]: {sol.message}")
        nfev += sol.nfev
        y = sol.y[:, -1]
        if te is not None and te.size:
            ts.append(sol.t)
            ys.append(sol.y.T)
    seconds = time.perf_counter() - start
    q, v = y[:n], y[n : 2 * n]
    stored = 0.5 * v @ M @ v + 0.5 * q @ K @ q + 0.25 * alpha * (s @ q) ** 4
    work, e_d, e_sup = y[2 * n :]
    out = {
        "e_nes": e_d / work,
        "input_work": work,
        "nes_dissipation": e_d,
        "support_dissipation": e_sup,
        "stored_energy": stored,
        "nfev": nfev,
        "seconds": seconds,
    }
    if t_eval is not None:
        out["t"] = np.concatenate(ts) if ts else np.zeros(0)
        out["y"] = np.concatenate(ys) if ys else np.zeros((0, 2 * n + 3))
    return out
