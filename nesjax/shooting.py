"""Shooting for periodic responses to a harmonic load: the system's first-order form
(``Forced``), its RK4 flow over one period, the shooting residual phi_T(x0) - x0 and
its Jacobian (``jax.jacfwd`` through the steps: the monodromy matrix), Newton and
chord corrections, the Floquet multipliers and the orbit's peak. ``nesjax.frc``
continues these orbits in omega; ``nesjax.hb`` computes the same curves by harmonic
balance.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nesjax.continuation import floquet_tests
from nesjax.forced import output_rows
from nesjax.physics import System


def frequencies(name: str, omega) -> np.ndarray:
    """A 1-D array of positive, finite frequencies (ValueError naming ``name``)."""
    try:
        om = np.asarray(omega, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a 1-D array of positive, finite frequencies, got {omega!r}") from None
    if om.ndim != 1 or om.size < 1 or not np.all(np.isfinite(om)) or np.any(om <= 0):
        raise ValueError(f"{name} must be a 1-D array of positive, finite frequencies, got {omega!r}")
    return om


# -- the forced system ----------------------------------------------------------------------


class Forced(NamedTuple):
    """The first-order form of a system under its harmonic load (a pytree; every field
    a JAX array, so a traced system gives traced fields).

    minv_k, minv_c: M^-1 K and M^-1 C. minv_b: M^-1 b (b the load's row).
    force: (F, phase) of the load. c_nes: (k,) NES dampers; s: (k, n) their directions.
    out: (n_out, n) output rows (structure points, then each NES's stretch).
    """

    minv_k: Any
    minv_c: Any
    minv_b: Any
    b: Any
    force: Any
    c_nes: Any
    s: Any
    out: Any


def forced(system: System, index: int) -> Forced:
    M, C, K = system.matrices()
    ld = system.loads[index]
    b = system.point_row(ld.at)
    n = system.n_dof
    k = len(system.nes)
    s = jnp.stack([system.nes_direction(j) for j in range(k)]) if k else jnp.zeros((0, n))
    c_nes = jnp.stack([jnp.asarray(nes.damping, jnp.float64) for nes in system.nes]) if k else jnp.zeros(0)
    out = output_rows(system)
    # the load starts at ``start``: sin(omega (t - start) + phase) = sin(omega t + phase')
    phase = jnp.asarray(ld.phase, jnp.float64)
    return Forced(minv_k=jnp.linalg.solve(M, K), minv_c=jnp.linalg.solve(M, C), minv_b=jnp.linalg.solve(M, b), b=b,
                  force=(jnp.asarray(ld.amplitude, jnp.float64), phase, jnp.asarray(ld.start, jnp.float64)),
                  c_nes=c_nes, s=s, out=out)  # fmt: skip


def minv_nl(system: System):
    M, _, _ = system.matrices()
    minv = jnp.linalg.inv(M)
    return lambda q: minv @ system.nonlinear_force(q)


def flow(system: System, f: Forced, x0, omega, n_steps: int, t0=0.0, record: bool = False):
    """RK4 over one period from the state x0 = (q, v) at t0: the final (q, v), the NES
    dissipation and input work over the period, and with ``record`` every step's
    state (n_steps + 1, 2n)."""
    n = system.n_dof
    T = 2.0 * jnp.pi / omega
    h = T / n_steps
    F, phase, start = f.force
    nonlinear = minv_nl(system)

    def rhs(t, y):
        q, v = y[:n], y[n : 2 * n]
        load = F * jnp.sin(omega * (t - start) + phase)
        a = f.minv_b * load - f.minv_k @ q - f.minv_c @ v - nonlinear(q)
        return jnp.concatenate([v, a, jnp.stack([jnp.sum(f.c_nes * (f.s @ v) ** 2), load * (f.b @ v)])])

    def step(y, i):
        t = t0 + i * h
        k1 = rhs(t, y)
        k2 = rhs(t + 0.5 * h, y + 0.5 * h * k1)
        k3 = rhs(t + 0.5 * h, y + 0.5 * h * k2)
        k4 = rhs(t + h, y + h * k3)
        y = y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return y, (y[: 2 * n] if record else None)

    y0 = jnp.concatenate([x0, jnp.zeros(2)])
    if record:  # a static number of steps (the samples have a shape)
        y, states = jax.lax.scan(step, y0, jnp.arange(n_steps, dtype=jnp.float64))
        return y[: 2 * n], y[2 * n], y[2 * n + 1], jnp.concatenate([x0[None], states])
    # a traced number of steps: one compiled program whatever the steps per period
    y = jax.lax.fori_loop(0, n_steps, lambda i, y: step(y, i)[0], y0)
    return y[: 2 * n], y[2 * n], y[2 * n + 1], None


# -- shooting -------------------------------------------------------------------------------


def shooting_residual(system, index, u, scale, n_steps):
    """Residual (phi_T(x0) - x0) / scale of u = (x0 / scale, omega)."""
    f = forced(system, index)
    x0 = u[:-1] * scale
    x1, _, _, _ = flow(system, f, x0, u[-1], n_steps)
    return (x1 - x0) / scale


def residual_and_jacobian_impl(system, index, u, scale, n_steps):
    fun = lambda u_: shooting_residual(system, index, u_, scale, n_steps)  # noqa: E731
    return fun(u), jax.jacfwd(fun)(u)


residual_and_jacobian = jax.jit(residual_and_jacobian_impl, static_argnames=("index",))


def orbit_impl(system, index, x0, omega, n_steps):
    f = forced(system, index)
    x1, e_d, w_in, states = flow(system, f, x0, omega, n_steps, record=True)
    return x1, e_d, w_in, states, f.out


orbit = jax.jit(orbit_impl, static_argnames=("index", "n_steps"))


def orbit_peak(states, out, n_dof: int, omega, n_steps: int) -> np.ndarray:
    """max over the period of |out_row . q| per output, refined between samples by the
    cubic Hermite interpolant of (w, w') (4th-order accurate in the step)."""
    q, v = states[:, :n_dof], states[:, n_dof:]
    w, dw = q @ out.T, v @ out.T  # (samples, n_out)
    h = 2 * np.pi / omega / n_steps
    k = np.argmax(np.abs(w[:-1]), axis=0)
    best = np.abs(w[k, np.arange(w.shape[1])])
    s = np.linspace(0.0, 1.0, 33)[:, None]
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    m = w.shape[0] - 1
    for j in range(w.shape[1]):
        for a in (k[j] - 1, k[j]):
            a = a % m
            b = a + 1
            seg = h00 * w[a, j] + h10 * h * dw[a, j] + h01 * w[b, j] + h11 * h * dw[b, j]
            best[j] = max(best[j], float(np.abs(seg).max()))
    return best


def stable_steps(system: System, omega: float) -> int:
    """Steps per period (a power of two) that keep h |lambda| <= 1 for every eigenvalue
    of the linear generator: inside RK4's stability region (|h lambda| <= 2.8 on the
    negative axis) with room for the cubic terms' stiffening."""
    M, C, K = (np.asarray(a) for a in system.matrices())
    n = M.shape[0]
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-np.linalg.solve(M, K), -np.linalg.solve(M, C)]])
    lam = float(np.abs(np.linalg.eigvals(A)).max())
    need = 2 * np.pi / omega * lam
    return int(2 ** math.ceil(math.log2(max(need, 1.0))))


def residual_impl(system, index, u, scale, n_steps):
    return shooting_residual(system, index, u, scale, n_steps)


residual = jax.jit(residual_impl, static_argnames=("index",))


def chord_steps(system, index, u, scale, n_steps, J0, tangent, u_pred, fixed_omega, tol, max_iter=8):
    """Newton's iteration with a fixed Jacobian J0: residuals only, each a primal flow
    (a Jacobian costs ~14 of them on the beam). Returns u when the
    residual and the arclength condition are below tol (and the iterations taken),
    else None."""
    A = J0[:, :-1] if fixed_omega else np.vstack([J0, tangent[None]])
    for k in range(max_iter):
        r = np.asarray(residual(system, index, jnp.asarray(u), scale, n_steps))
        if not np.all(np.isfinite(r)):
            return None
        arc = 0.0 if fixed_omega else float(tangent @ (u - u_pred))
        if np.linalg.norm(r) <= tol and abs(arc) <= tol:
            return u, k
        rhs = -r if fixed_omega else -np.concatenate([r, [arc]])
        du = np.linalg.solve(A, rhs)
        u = u + (np.concatenate([du, [0.0]]) if fixed_omega else du)
    return None


def correct(system, index, u, scale, n_steps, *, tangent=None, u_pred=None, fixed_omega=False, max_iter=12,
             tol=1e-10, chord: bool = False):  # fmt: skip
    """Gauss-Newton on the shooting equations (+ the arclength condition, or omega
    fixed). With ``chord``, after the first Newton step the iteration goes on with that
    step's Jacobian (``chord_steps``: residuals only) and the next Newton iteration confirms
    the result with the Jacobian there. Returns (u, iterations, residual norm,
    Jacobian at u); chord steps count as half iterations."""
    res = np.inf
    J = None
    extra = 0
    for it in range(1, max_iter + 1):
        r, J = (np.asarray(a) for a in residual_and_jacobian(system, index, jnp.asarray(u), scale, n_steps))
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(J))):
            return u, it + extra, np.inf, J
        arc = 0.0 if fixed_omega else float(tangent @ (u - u_pred))
        res = float(np.linalg.norm(r))
        if res <= tol and abs(arc) <= tol:
            return u, it + extra, res, J
        if fixed_omega:
            du = np.concatenate([np.linalg.solve(J[:, :-1], -r), [0.0]])
        else:
            du = np.linalg.solve(np.vstack([J, tangent[None]]), -np.concatenate([r, [arc]]))
        u = u + du
        if chord and it == 1:
            done = chord_steps(system, index, u, scale, n_steps, J, tangent, u_pred, fixed_omega, tol)
            if done is not None:
                u, extra = done[0], done[1] // 2
    return u, max_iter + extra, res, J


def unit(t, m) -> np.ndarray:
    return t / np.linalg.norm(t * m)


def multipliers(J) -> np.ndarray:
    n2 = J.shape[0]
    return np.linalg.eigvals(J[:, :n2] + np.eye(n2))  # d phi / d x0 (the scale cancels)


def test_functions(J, tangent) -> dict[str, float]:
    """Fold: the tangent's omega component; PD: det(monodromy + I); NS: the largest
    modulus of a complex pair minus 1 (-1 when there is none)."""
    n2 = J.shape[0]
    return floquet_tests(multipliers(J), tangent[-1], pd=float(np.real(np.linalg.det(J[:, :n2] + 2 * np.eye(n2)))))
