"""Harmonic balance (HB): periodic forced responses as Fourier series, continued in
omega by the same pseudo-arclength driver as shooting (``nesjax.continuation``).

**The unknowns.** Under one ``Harmonic`` load of frequency omega, a periodic response
with H harmonics is q(t) = a_0 + sum_{k=1..H} (a_k cos k theta + b_k sin k theta),
theta = omega t: the coefficients c = (a_0, a_1, b_1, ..., a_H, b_H), each a vector over
the system's coordinates, shape (2H + 1, n).

**The residual.** M q'' + C q' + K q + f_nl(q) = b F sin(omega t + phase) projected on
the 2H + 1 basis functions. The linear part is exact in the coefficients:
omega^2 D^2 c M + omega D c C + c K, with D the derivative in theta (cos k -> -k sin k,
sin k -> k cos k). The nonlinear forces go by the alternating frequency-time scheme
(AFT): q sampled at N points of the period, f_nl evaluated there, projected back by the
discrete Fourier transform. With polynomial elements of degree p the forces have
harmonics up to pH, and N > (p + 1) H samples project them without aliasing: the
residual is then the exact Galerkin projection.

**Stability (Hill's method).** A perturbation e^{lambda t} p(t) with p periodic in the
same basis satisfies (lambda^2 D2 + lambda D1 + J) p = 0, J the HB Jacobian in c,
D1 = 2 omega D (x) M + I (x) C, D2 = I (x) M: a quadratic eigenproblem of size
n (2H + 1). Its eigenvalues are the Floquet exponents shifted by i m omega; the 2n
with the smallest |imaginary part| are kept (the ones the truncation resolves best),
and the Floquet multipliers are exp(lambda T). Folds, period doublings and
Neimark-Sacker points follow from them and the tangent as in shooting.

**Convergence in H.** The harmonics H + 1 .. 2H that the truncated solution's forces
carry but the basis drops give an estimate of what a richer basis would add:
delta c_k = -(K - (k omega)^2 M + i k omega C)^-1 f_k. Its bound on the change of the
amplitude, relative to the amplitude, is each point's ``discretization``;
``harmonics="auto"`` raises H (by two) wherever it exceeds the tolerance.
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
from concurrent.futures import Future, ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

from nesjax import checks
from nesjax.continuation import (
    Corrected,
    StepRule,
    continue_branch,
    floquet_tests,
    locate_events,
    null_tangent,
)
from nesjax.engine import jit
from nesjax.forced import ForcedBranch, OrbitPoint, linear_start, on_host, output_names, output_rows
from nesjax.physics import System

__all__ = ["harmonic_curve", "check_harmonics", "AUTO_START", "MAX_HARMONICS"]

AUTO_START = 3  # the harmonics ``harmonics="auto"`` starts from
MAX_HARMONICS = 64
EVENT_KINDS = ("fold", "PD", "NS")
HILL_FUSED = 128  # Hill matrices up to this size are solved with every point (beyond: once per accepted point,
# in threads beside the continuation: the beam's 270 x 270 ``eigvals`` is ~27 ms, its point's Newton ~2 ms)
HILL_THREADS = max(1, min(4, (os.cpu_count() or 1)))
AMPLITUDE_SAMPLES = 16  # samples per basis function where the amplitude's maximum is sought


def check_harmonics(harmonics) -> int | str:
    """``harmonics``: a count in 1 .. MAX_HARMONICS, or ``"auto"`` (ValueError naming
    it otherwise)."""
    if isinstance(harmonics, str):
        if harmonics != "auto":
            raise ValueError(f"harmonics must be a count or 'auto', got {harmonics!r}")
        return harmonics
    return checks.count("harmonics", harmonics, 1, MAX_HARMONICS)


# -- the basis ----------------------------------------------------------------------------------


def degree(system: System) -> int | None:
    """The highest power of any element's law (1 when all are linear); None when an
    element has no polynomial ``terms`` (its forces are then sampled generously, and
    aliasing is not excluded)."""
    p = 1
    for el in tuple(system.nes) + tuple(system.springs):
        try:
            terms = el.terms()
        except NotImplementedError:
            return None
        p = max([p] + [int(n) for n, c in terms if c is not None])
    return p


def samples(H: int, p: int | None, extra: int = 0) -> int:
    """Time samples per period that project forces of degree p in a series of H
    harmonics onto harmonics up to H + extra without aliasing: N > p H + H + extra."""
    if p is None:
        return 8 * (2 * (H + extra) + 1)
    return max(p * H + H + extra + 1, 2 * (H + extra) + 1)


def beyond(H: int, p: int | None) -> tuple[int, int]:
    """(H2, N2): the highest harmonic of the forces of a series of H harmonics (p H for
    degree p, 3H when the degree is unknown) and the samples that project them onto
    harmonics up to H2 without aliasing."""
    H2 = max(p * H, H + 1) if p is not None else 3 * H
    return H2, samples(H, p, H2 - H)


@functools.cache
def _basis(H: int, N: int):
    """(E, P, D): E (N, 2H + 1) the basis at the samples, P (2H + 1, N) the projection
    (P E = I), D (2H + 1, 2H + 1) the derivative in theta on the coefficients."""
    theta = 2 * np.pi * np.arange(N) / N
    k = np.arange(1, H + 1)
    E = np.empty((N, 2 * H + 1))
    E[:, 0] = 1.0
    E[:, 1::2] = np.cos(np.outer(theta, k))
    E[:, 2::2] = np.sin(np.outer(theta, k))
    P = E.T * (2.0 / N)
    P[0] /= 2.0
    D = np.zeros((2 * H + 1, 2 * H + 1))
    for j in k:
        D[2 * j - 1, 2 * j] = j  # d/dtheta (b sin) = j b cos
        D[2 * j, 2 * j - 1] = -j  # d/dtheta (a cos) = -j a sin
    return E, P, D


@jit
def _matrices(system: System):
    """(M, C, K) compiled (eager assembly costs more than the whole solve on small systems)."""
    return system.matrices()


def _eval(c, theta, H: int):
    """The series c (2H + 1, ...) at the angles theta (s,): (s, ...)."""
    k = jnp.arange(1, H + 1)
    ang = theta[:, None] * k[None]
    return c[0] + jnp.tensordot(jnp.cos(ang), c[1::2], 1) + jnp.tensordot(jnp.sin(ang), c[2::2], 1)


# -- the residual ------------------------------------------------------------------------------------


def forced_parts(system: System, index: int):
    """(M, C, K, b, F, phase at t = 0) of the forced system."""
    M, C, K = system.matrices()
    ld = system.loads[index]
    b = system.point_row(ld.at)
    return M, C, K, b, jnp.asarray(ld.amplitude, jnp.float64), jnp.asarray(ld.phase, jnp.float64), \
        jnp.asarray(ld.start, jnp.float64)  # fmt: skip


_parts_jit = jit(forced_parts, static_argnames=("index",))


def _forcing(H: int, n: int, b, F, phase, start, omega):
    """The load's coefficients: F b sin(omega (t - start) + phase) = F b (sin phi cos + cos phi sin)."""
    phi = phase - omega * start
    f = jnp.zeros((2 * H + 1, n))
    return f.at[1].set(F * b * jnp.sin(phi)).at[2].set(F * b * jnp.cos(phi))


def residual(system: System, index: int, c, omega, H: int, N: int):
    """The HB residual (2H + 1, n) of the coefficients c (2H + 1, n) at omega."""
    E, P, D = _basis(H, N)
    M, C, K, b, F, phase, start = forced_parts(system, index)
    lin = omega**2 * (D @ D) @ c @ M.T + omega * D @ c @ C.T + c @ K.T
    fnl = jax.vmap(system.nonlinear_force)(E @ c)
    return lin + P @ fnl - _forcing(H, system.n_dof, b, F, phase, start, omega)


def _scaled(system, index, u, scale, kscale, H: int, N: int):
    """R(u) for u = (c / scale, omega): the residual / (scale kscale), flat."""
    n = system.n_dof
    c = u[:-1].reshape(2 * H + 1, n) * scale
    return residual(system, index, c, u[-1], H, N).reshape(-1) / (scale * kscale)


def _residual_and_jacobian(system, parts, u, scale, kscale, H: int, N: int):
    """R(u) (``_scaled``) and its Jacobian (m, m + 1) in closed form: the linear part
    omega^2 D^2 (x) M + omega D (x) C + I (x) K, the AFT part P diag(f_nl'(q_j)) E
    from the tangent stiffness at the samples, and d R / d omega."""
    n = system.n_dof
    E, P, D = _basis(H, N)
    M, C, K, b, F, phase, start = parts
    c = u[:-1].reshape(2 * H + 1, n) * scale
    omega = u[-1]
    D2 = D @ D
    q = E @ c
    fnl = jax.vmap(system.nonlinear_force)(q)
    kt = jax.vmap(jax.jacfwd(system.nonlinear_force))(q)  # (N, n, n)
    phi = phase - omega * start
    f_ext = jnp.zeros((2 * H + 1, n)).at[1].set(F * b * jnp.sin(phi)).at[2].set(F * b * jnp.cos(phi))
    r = omega**2 * D2 @ c @ M.T + omega * D @ c @ C.T + c @ K.T + P @ fnl - f_ext
    eye = jnp.eye(2 * H + 1)
    jc = omega**2 * jnp.kron(D2, M) + omega * jnp.kron(D, C) + jnp.kron(eye, K) \
        + jnp.einsum("hj,jab,jk->hakb", P, kt, E).reshape(r.size, r.size)  # fmt: skip
    d_ext = jnp.zeros((2 * H + 1, n)).at[1].set(start * F * b * jnp.cos(phi)).at[2].set(-start * F * b * jnp.sin(phi))
    j_omega = 2 * omega * D2 @ c @ M.T + D @ c @ C.T + d_ext
    J = jnp.concatenate([jc / kscale, (j_omega.reshape(-1) / (scale * kscale))[:, None]], axis=1)
    return r.reshape(-1) / (scale * kscale), J


@functools.partial(jit, static_argnames=("H", "N", "fixed", "max_iter"))
def newton(system, parts, u0, w, u_pred, scale, kscale, *, H: int, N: int, fixed: bool, max_iter: int,
            tol: float = 1e-12):  # fmt: skip
    """Newton on R(u) = 0 with omega fixed, or with the arclength condition
    w . (u - u_pred) = 0: (u, iterations, residual norm, Jacobian (m, m + 1) at u)."""
    def evaluate(u):
        r, J = _residual_and_jacobian(system, parts, u, scale, kscale, H, N)
        arc = jnp.where(fixed, 0.0, w @ (u - u_pred))
        res = jnp.sqrt(r @ r + arc**2)
        return r, J, arc, jnp.where(jnp.isfinite(res), res, jnp.inf)

    def cond(carry):
        _, _, _, _, res, it = carry
        return (res > tol) & (it < max_iter) & jnp.isfinite(res)

    def body(carry):
        u, r, J, arc, _, it = carry
        if fixed:
            du = jnp.concatenate([jnp.linalg.solve(J[:, :-1], -r), jnp.zeros(1)])
        else:
            du = jnp.linalg.solve(jnp.vstack([J, w[None]]), -jnp.concatenate([r, arc[None]]))
        u = u + du
        r, J, arc, res = evaluate(u)
        return u, r, J, arc, res, it + 1

    r, J, arc, res = evaluate(u0)
    u, r, J, arc, res, it = jax.lax.while_loop(cond, body, (u0, r, J, arc, res, 0))
    return u, it, res, J


def truncation_bound(system, parts, c, omega, out, *, H: int, H2: int, N2: int):
    """The bound on each output's amplitude change that the harmonics H + 1 .. H2 of
    the truncated solution's forces would bring (one linear solve per harmonic; H2 and
    N2 from ``beyond``: where forces of degree p end, and samples that project them
    without aliasing)."""
    E2, P2, _ = _basis(H2, N2)
    M, C, K, _, _, _, _ = parts
    fnl = P2 @ jax.vmap(system.nonlinear_force)(E2 @ jnp.concatenate([c, jnp.zeros((2 * (H2 - H), c.shape[1]))]))
    k = jnp.arange(H + 1, H2 + 1)
    f = fnl[2 * k - 1] - 1j * fnl[2 * k]  # a - i b: the complex amplitude of a cos + b sin
    Z = K[None] - (k * omega)[:, None, None] ** 2 * M[None] + 1j * (k * omega)[:, None, None] * C[None]
    dz = jnp.linalg.solve(Z, -f[..., None])[..., 0]  # (H, n)
    return jnp.sum(jnp.abs(dz @ out.T), axis=0)


@functools.partial(jit, static_argnames=("H",))
def amplitudes(c, out, *, H: int):
    """max over the period of |out . q| per output: the largest of dense samples, then
    Newton on the series' derivative (the maximum to rounding)."""
    w = c @ out.T  # (2H + 1, n_out)
    S = AMPLITUDE_SAMPLES * (2 * H + 1)
    theta = 2 * jnp.pi * jnp.arange(S) / S
    vals = _eval(w, theta, H)
    th = theta[jnp.argmax(jnp.abs(vals), axis=0)]  # (n_out,)
    k = jnp.arange(1, H + 1)
    a, b = w[1::2].T, w[2::2].T  # (n_out, H)

    def refine(th, _):
        s, co = jnp.sin(th[:, None] * k), jnp.cos(th[:, None] * k)
        d1 = jnp.sum(k * (b * co - a * s), axis=1)
        d2 = -jnp.sum(k**2 * (a * co + b * s), axis=1)
        return th - jnp.where(d2 != 0, d1 / jnp.where(d2 == 0, 1.0, d2), 0.0), None

    th_n, _ = jax.lax.scan(refine, th, None, length=4)
    at = lambda t: w[0] + jnp.sum(a * jnp.cos(t[:, None] * k) + b * jnp.sin(t[:, None] * k), axis=1)  # noqa: E731
    return jnp.maximum(jnp.abs(at(th_n)), jnp.abs(vals).max(axis=0))


@functools.partial(jit, static_argnames=("H", "N", "H2", "N2", "fixed", "max_iter", "hill"))
def _point(system, parts, u0, w, u_pred, scale, kscale, out, *, H: int, N: int, H2: int, N2: int, fixed: bool,
           max_iter: int, hill: bool):  # fmt: skip
    """Everything a continuation point needs, in one program: Newton (``newton``), the
    tangent oriented by the arclength row ``w`` (ones when omega is fixed), the
    amplitudes, the truncation bound and, with ``hill``, the Floquet exponents
    (``_hill_at``; small systems, where they cost less than a second dispatch)."""
    u, it, res, J = newton(system, parts, u0, w, u_pred, scale, kscale, H=H, N=N, fixed=fixed,
                            max_iter=max_iter)  # fmt: skip
    m = J.shape[0]
    row = jnp.ones(m + 1) if fixed else w
    t = jnp.linalg.solve(jnp.vstack([J, row[None]]), jnp.zeros(m + 1).at[-1].set(1.0))
    c = u[:-1].reshape(2 * H + 1, -1) * scale
    amp = amplitudes(c, out, H=H)
    bound = truncation_bound(system, parts, c, u[-1], out, H=H, H2=H2, N2=N2)
    extra = [_hill_at(parts, J, u[-1], kscale, H=H)] if hill else []
    # one flat vector: a single transfer to the host
    return jnp.concatenate([u, jnp.stack([it.astype(u.dtype), res]), J.reshape(-1), t, amp, bound] + extra)


@functools.partial(jit, static_argnames=("H",))
def _hill_at(parts, J, omega, kscale, *, H: int):
    """The Floquet exponents (``_hill_jax``) of a point from its scaled Jacobian J
    (m, m + 1) and the number of them in the strip |Im| <= omega / 2 (all 2n there:
    every exponent resolved by the basis)."""
    M, C, _, _, _, _, _ = parts
    lam, strip = _hill_jax(J[:, :-1] * kscale, M, C, omega, H)
    return jnp.concatenate([lam.real, lam.imag, strip[None].astype(jnp.float64)])


def _hill_jax(J, M, C, omega, H: int):
    """``hill_exponents`` in JAX (traced omega and matrices), with the count of
    eigenvalues in the strip |Im| <= omega / 2: fewer than 2n there when modes lie
    beyond what H harmonics of omega resolve (their exponents are then copies of
    others, not their own)."""
    n = M.shape[0]
    m = n * (2 * H + 1)
    _, _, D = _basis(H, 2 * H + 1)
    minv = jnp.linalg.inv(M)
    eye = jnp.eye(2 * H + 1)
    lower_left = -jnp.einsum("ij,hjk->hik", minv, J.reshape(2 * H + 1, n, m)).reshape(m, m)
    lower_right = -(2 * omega * jnp.kron(D, jnp.eye(n)) + jnp.kron(eye, minv @ C))
    A = jnp.block([[jnp.zeros((m, m)), jnp.eye(m)], [lower_left, lower_right]])
    lam = jnp.linalg.eigvals(A)
    strip = jnp.sum(jnp.abs(lam.imag) <= 0.5 * omega * (1 + 1e-3))
    return lam[jnp.argsort(jnp.abs(lam.imag), stable=True)[: 2 * n]], strip


# -- Hill's method -----------------------------------------------------------------------------------


def hill_exponents(J, M, C, omega: float, H: int) -> np.ndarray:
    """The 2n Floquet exponents of an HB solution from its Jacobian J in the
    coefficients (n (2H + 1) square, unscaled): the quadratic eigenproblem
    (lambda^2 D2 + lambda D1 + J) p = 0 linearised, and of its eigenvalues the 2n
    with the smallest |imaginary part|."""
    lam, _ = _hill_jax(jnp.asarray(J), jnp.asarray(M), jnp.asarray(C), float(omega), int(H))
    return np.asarray(lam)


# -- the branch --------------------------------------------------------------------------------------


def arclength_metric(span: float):
    """The weights of the arclength: coefficients relative to their own size (at least
    1), omega relative to the band's width."""

    def metric(u):
        return np.concatenate([np.full(u.size - 1, 1.0 / max(np.linalg.norm(u[:-1]), 1.0)), [1.0 / span]])

    return metric


def _pad(u: np.ndarray, n: int, H: int) -> np.ndarray:
    """u = (c flat, omega) of fewer harmonics, padded with zeros to H harmonics."""
    c = u[:-1].reshape(-1, n)
    if c.shape[0] == 2 * H + 1:
        return u
    full = np.zeros((2 * H + 1, n))
    full[: c.shape[0]] = c[: 2 * H + 1]
    return np.concatenate([full.reshape(-1), u[-1:]])


class HBCurve(ForcedBranch):
    """A forced-response curve by harmonic balance for ``continue_branch``: u =
    (c / scale, omega); a point's ``n_steps`` is its number of harmonics H."""

    def __init__(self, system, index, scale, kscale, omega_range, metric, *, n_tol, max_harmonics, p, progress):
        self.system, self.index, self.scale, self.kscale = system, index, scale, kscale
        self.lo, self.hi = omega_range
        self.metric, self.progress, self.p = metric, progress, p
        self.n_tol, self.max_steps = n_tol, max_harmonics
        self.parts = tuple(np.asarray(a) for a in _parts_jit(system, index=index))
        self.M, self.C = self.parts[0], self.parts[1]
        self.out = np.asarray(output_rows(system))
        ld = system.loads[index]
        k = len(system.nes)
        self.work_parts = (np.array([np.asarray(system.nes_direction(j)) for j in range(k)]).reshape(k, system.n_dof),
                           np.array([float(nes.damping) for nes in system.nes]), np.asarray(system.point_row(ld.at)),
                           (float(ld.amplitude), float(ld.phase), float(ld.start)))  # fmt: skip
        self.points: list[OrbitPoint] = []
        self._measures: dict[bytes, tuple] = {}
        self._exponents: dict[bytes, tuple] = {}
        self._tangents: dict[bytes, np.ndarray] = {}
        self._pending: dict[bytes, Future] = {}
        self._pool: ThreadPoolExecutor | None = None
        self._hill_programs: set[int] = set()  # the H whose Hill program this curve has run

    # -- numerics -------------------------------------------------------------------
    def solve(self, start, H: int, *, w=None, u_pred=None, max_iter: int = 12) -> Corrected:
        """Newton from ``start`` with H harmonics, omega fixed (``w`` None) or on the
        arclength hyperplane w . (u - u_pred) = 0; the point's measures, tangent and
        exponents are kept for ``measures``, ``exponents`` and ``tangent``."""
        n = self.system.n_dof
        start = _pad(np.asarray(start, float), n, H)
        fixed = w is None
        w = np.zeros_like(start) if fixed else _pad(np.asarray(w, float), n, H)
        u_pred = start if u_pred is None else _pad(np.asarray(u_pred, float), n, H)
        hill = 2 * (start.size - 1) <= HILL_FUSED
        H2, N2 = beyond(H, self.p)
        flat = np.asarray(_point(self.system, self.parts, start, w, u_pred, self.scale, self.kscale, self.out,
                                 H=H, N=samples(H, self.p), H2=H2, N2=N2, fixed=fixed,
                                 max_iter=max_iter, hill=hill))  # fmt: skip
        u, it, res, J, t, amp, bound, lam = np.split(flat, np.cumsum(
            [start.size, 1, 1, (start.size - 1) * start.size, start.size, self.out.shape[0], self.out.shape[0]]))  # fmt: skip
        it, res, J = it[0], res[0], J.reshape(start.size - 1, start.size)
        key = u.tobytes()
        if hill:
            self._exponents[key] = lam[: 2 * n] + 1j * lam[2 * n: 4 * n], bool(lam[-1] >= 2 * n)
        self._measures[key] = amp, float(bound.max() / max(amp.max(), 1e-300))
        self._tangents[key] = t
        return Corrected(u, int(it), float(res), J)

    def coefficients(self, u, H: int) -> np.ndarray:
        return np.asarray(u[:-1]).reshape(2 * H + 1, self.system.n_dof) * self.scale

    def measures(self, u, H: int) -> tuple[np.ndarray, float]:
        """(amplitude per output, relative amplitude change the next harmonics would
        bring: the largest over the outputs, relative to the largest amplitude) of a
        point ``solve`` returned."""
        return self._measures[u.tobytes()]

    def exponents(self, u, J, H: int) -> tuple[np.ndarray, bool]:
        """The Floquet exponents (Hill's method) at u, computed once per point, and
        whether all of them are resolved by the basis (``_hill_at``)."""
        key = u.tobytes()
        if key not in self._exponents:
            n = self.system.n_dof
            pending = self._pending.pop(key, None)
            flat = pending.result() if pending is not None else self._hill(J, float(u[-1]), H)
            self._exponents[key] = flat[: 2 * n] + 1j * flat[2 * n: 4 * n], bool(flat[-1] >= 2 * n)
        return self._exponents[key]

    def _hill(self, J, omega: float, H: int) -> np.ndarray:
        return np.asarray(_hill_at(self.parts, J, omega, self.kscale, H=H))

    @contextlib.contextmanager
    def hill_beside(self):
        """While it lasts, ``record`` hands each accepted point's large Hill matrix to
        threads (``HILL_THREADS``) and ``exponents`` waits for it; BLAS and LAPACK run
        on one thread each meanwhile (process-wide, by ``threadpoolctl``): two 270 x 270
        ``eigvals`` side by side then take the time of one, while on two BLAS threads
        each they took longer than one after the other."""
        self._pool = ThreadPoolExecutor(HILL_THREADS, thread_name_prefix="nesjax-hill")
        try:
            with _blas().limit(limits=1, user_api="blas"):
                yield self
        finally:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
            self._pending.clear()

    # -- Branch ------------------------------------------------------------------------
    def correct(self, start, last, tangent, u_pred, n_steps) -> Corrected:
        m = _pad(self.metric(last), self.system.n_dof, n_steps)
        t = _pad(tangent, self.system.n_dof, n_steps)
        return self.solve(start, n_steps, w=t * m * m, u_pred=u_pred)

    def converged(self, c: Corrected) -> bool:
        return super().converged(c) and c.u[-1] > 0

    def discretization(self, u, n_steps) -> float:
        return self.measures(u, n_steps)[1]

    def finer(self, n_steps: int) -> int:
        return min(n_steps + 2, self.max_steps)

    def land(self, last, c: Corrected, n_steps) -> Corrected | None:
        if c.u[-1] > self.hi > last[-1]:  # past the end: land on it (omega fixed at hi)
            a = _pad(last, self.system.n_dof, n_steps)
            s = (self.hi - a[-1]) / (c.u[-1] - a[-1])
            guess = a + s * (c.u - a)
            guess[-1] = self.hi
            landed = self.solve(guess, n_steps)
            if np.isfinite(landed.residual) and landed.residual <= 1e-10:
                return landed
        return None

    def tangent(self, c: Corrected, previous, last) -> np.ndarray:
        H = (c.u.size - 1) // self.system.n_dof // 2
        m = _pad(self.metric(last), self.system.n_dof, H)
        row = _pad(previous, self.system.n_dof, H) * m * m
        t = self._tangents.get(c.u.tobytes())
        if t is None or t @ row <= 0:  # not kept, or kept with another orientation row
            t = null_tangent(c.J, row)
        return t / np.linalg.norm(t * self.metric(c.u))

    def record(self, c: Corrected, tangent, n_steps, disc) -> None:
        self.points.append(OrbitPoint(c.u, c.J, tangent, c.iterations, c.residual, n_steps, disc))
        key = c.u.tobytes()
        if self._pool is not None and key not in self._exponents and key not in self._pending:
            # a large Hill matrix: its eigenvalues start now, in a thread, while the branch goes on; the
            # first of each H here, so its program is compiled (or read from the cache) in this thread only
            if n_steps in self._hill_programs:
                self._pending[key] = self._pool.submit(self._hill, np.asarray(c.J), float(c.u[-1]), n_steps)
            else:
                self.exponents(c.u, c.J, n_steps)
                self._hill_programs.add(n_steps)
        if self.progress:
            print(f"point {len(self.points):4d}: omega {c.u[-1]:.6g}, {c.iterations} iterations, H {n_steps}",
                  file=sys.stderr, flush=True)  # fmt: skip

    def test_functions(self, u, J, tangent) -> dict[str, float]:
        lam, _ = self.exponents(u, J, (u.size - 1) // self.system.n_dof // 2)
        return floquet_tests(np.exp(lam * 2 * np.pi / u[-1]), tangent[-1])

    def arclength(self, last, tangent, u) -> float:
        H = (u.size - 1) // self.system.n_dof // 2
        m = _pad(self.metric(last), self.system.n_dof, H)
        return float((_pad(tangent, self.system.n_dof, H) * m * m) @ (u - _pad(last, self.system.n_dof, H)))


# -- the curve ---------------------------------------------------------------------------------------


def harmonic_curve(system: System, index: int, omega_range, n_points: int, max_points: int, harmonics, n_tol: float,
                   progress: bool):  # fmt: skip
    """The forced-response curve by HB (``frc.response_curve(method="hb")``; the
    arguments checked there): an ``xarray.Dataset`` with the fields of the shooting
    curve, ``harmonics`` per point and the coefficients."""
    lo, hi = omega_range
    auto = harmonics == "auto"
    H = AUTO_START if auto else int(harmonics)
    M, C, K = (np.asarray(a) for a in _matrices(system))
    kscale = float(max(np.abs(K).max(), 1e-300))
    c_lin = _linear_coefficients(system, index, lo, H)
    scale = float(max(np.linalg.norm(c_lin), 1e-300))
    metric = arclength_metric(hi - lo)
    curve = HBCurve(system, index, scale, kscale, (lo, hi), metric, n_tol=n_tol if auto else np.inf,
                    max_harmonics=MAX_HARMONICS if auto else H, p=degree(system), progress=progress)  # fmt: skip
    u = np.concatenate([c_lin.reshape(-1) / scale, [lo]])
    while True:
        first = curve.solve(u, H, max_iter=30)
        if not np.isfinite(first.residual) or first.residual > 1e-10:
            raise ValueError(f"the first orbit (omega {lo:g}) did not converge from the linear response "
                             f"(residual {first.residual:.2g}); start the range where the response is nearly "
                             "linear")  # fmt: skip
        disc = curve.measures(first.u, H)[1]
        if not auto or disc <= n_tol or H >= MAX_HARMONICS:
            break
        H = curve.finer(H)
        u = first.u
    t0 = null_tangent(first.J)
    t0 = t0 / np.linalg.norm(t0 * metric(first.u))
    ds0 = 2.0 / n_points
    with curve.hill_beside():
        curve.record(first, t0, H, disc)
        why = continue_branch(curve, first.u, t0, H, StepRule(ds0=ds0, ds_max=8 * ds0), max_points)
        found = locate_events(curve, curve.points, EVENT_KINDS, iterations=30, illinois=True)
        return _dataset(curve, found, why, (lo, hi), auto, n_tol)


@functools.cache
def _blas():
    # made once (finding the loaded BLAS libraries takes milliseconds; a limit then ~20 us)
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


def _linear_coefficients(system: System, index: int, omega: float, H: int) -> np.ndarray:
    """The linear response at omega as HB coefficients (2H + 1, n): q = Im(Z e^{i theta})
    = Im Z cos theta + Re Z sin theta."""
    n = system.n_dof
    x = linear_start(system, index, omega)  # (q(0), v(0)) of the first harmonic
    # q(t) = a cos + b sin: q(0) = a, v(0) = omega b
    c = np.zeros((2 * H + 1, n))
    c[1], c[2] = x[:n], x[n:] / omega
    return c


def _dataset(curve: HBCurve, found, stop_reason: str, omega_range, auto: bool, n_tol: float):
    import xarray as xr

    system = curve.system
    n = system.n_dof
    names = output_names(system)
    H_max = max(p.n_steps for p in curve.points)
    amp, e_nes, mult, expo, coef, x0, resolved = _per_point(curve, H_max)
    stable = np.all(np.abs(mult) < 1.0 + 1e-9, axis=1)
    ev_amp = [curve.measures(ev["u"], ev["n_steps"])[0] for ev in found]
    state_names = [f"q:{d}" for d in system.dof_names] + [f"v:{d}" for d in system.dof_names]
    terms = ["a0"] + [f"{ab}{k}" for k in range(1, H_max + 1) for ab in ("a", "b")]
    data = {
        "omega": ("point", np.array([p.u[-1] for p in curve.points])),
        "amplitude": (("point", "output"), np.array(amp)),
        "e_nes": ("point", np.array(e_nes)),
        "multiplier_re": (("point", "floquet"), mult.real), "multiplier_im": (("point", "floquet"), mult.imag),
        "multiplier_abs": (("point", "floquet"), np.abs(mult)),
        "exponent_re": (("point", "floquet"), expo.real), "exponent_im": (("point", "floquet"), expo.imag),
        "stable": ("point", stable),
        "floquet_resolved": ("point", np.array(resolved, bool)),
        "x0": (("point", "state"), np.array(x0)),
        "coefficients": (("point", "term", "dof"), np.array(coef)),
        "newton_iterations": ("point", np.array([p.iterations for p in curve.points], np.int32)),
        "residual": ("point", np.array([p.residual for p in curve.points])),
        "harmonics": ("point", np.array([p.n_steps for p in curve.points], np.int32)),
        "discretization": ("point", np.array([p.discretization for p in curve.points])),
        "event_kind": ("event", np.array([ev["kind"] for ev in found], dtype=object).astype(str)
                       if found else np.array([], dtype="<U4")),
        "event_omega": ("event", np.array([ev["u"][-1] for ev in found], float)),
        "event_amplitude": (("event", "output"), np.array(ev_amp).reshape(len(found), len(names))),
    }  # fmt: skip
    ds = xr.Dataset(data, coords={"point": np.arange(len(curve.points)), "output": list(names),
                                  "state": state_names, "term": terms, "dof": list(system.dof_names),
                                  "event": np.arange(len(found))})  # fmt: skip
    ds = ds.set_coords("omega")
    ds.attrs.update(stop_reason=stop_reason, n_unstable=int(np.count_nonzero(~stable)), omega_low=omega_range[0],
                    omega_high=omega_range[1], n_dof=n, method="hb", harmonics=int(H_max),
                    harmonics_rule="auto" if auto else "fixed",
                    samples_per_period=int(samples(H_max, curve.p)),
                    aliasing="none (polynomial forces)" if curve.p is not None else "not excluded (a non-polynomial "
                    "element: forces sampled at 8 x the basis size)",
                    method_detail="harmonic balance (AFT), Hill stability, pseudo-arclength")  # fmt: skip
    if auto:
        ds.attrs["harmonics_tol"] = n_tol
    ns = np.sort(ds["event_omega"].values[ds["event_kind"].values == "NS"])
    if ns.size:
        ds.attrs["note"] = (f"Neimark-Sacker points at omega {', '.join(f'{w:.6g}' for w in ns)}: past them the periodic "
                            "orbit is unstable and the response that a run settles on is quasi-periodic or strongly "
                            "modulated (frc.sweep shows it); HB, like shooting, follows the unstable periodic orbit")  # fmt: skip
    for k, v in _LONG_NAMES.items():
        ds[k].attrs["long_name"] = v
    return ds


_LONG_NAMES = {
    "amplitude": "max over the period of |displacement| (structure points) or |stretch| (NES)",
    "e_nes": "NES damper dissipation / input work over one period",
    "stable": "all Floquet multipliers (Hill's method) inside the unit circle",
    "coefficients": "Fourier coefficients of q: a0 + sum a_k cos(k omega t) + b_k sin(k omega t)",
    "harmonics": "harmonics H of the point's basis",
    "floquet_resolved": "all 2n Floquet exponents resolved by Hill's method with H harmonics (False: some "
                        "modes lie beyond H omega, their exponents are not computed and stable reads the "
                        "resolved ones only)",
    "discretization": "bound on the relative amplitude change from harmonics H+1..2H",
}  # fmt: skip


def _per_point(curve: HBCurve, H_max: int):
    """Each point's amplitudes, E_NES, Floquet multipliers and exponents, Fourier
    coefficients (zero-padded to H_max harmonics), state at t = 0 and whether Hill's
    method resolved all its exponents, as arrays over the points."""
    n = curve.system.n_dof
    amp, e_nes, mult, expo, coef, x0, resolved = [], [], [], [], [], [], []
    for p in curve.points:
        H = p.n_steps
        c = curve.coefficients(p.u, H)
        omega = float(p.u[-1])
        amp.append(curve.measures(p.u, H)[0])
        e_nes.append(_e_nes(curve, c, omega, H))
        lam, ok = curve.exponents(p.u, p.J, H)
        resolved.append(ok)
        expo.append(lam)
        mult.append(np.exp(lam * 2 * np.pi / omega))
        full = np.zeros((2 * H_max + 1, n))
        full[: 2 * H + 1] = c
        coef.append(full)
        x0.append(_state_at_zero(c, omega, H))
    return amp, e_nes, np.array(mult), np.array(expo), coef, x0, resolved


def _state_at_zero(c, omega: float, H: int) -> np.ndarray:
    """(q(0), v(0)) of the series: q(0) = a0 + sum a_k, v(0) = omega sum k b_k."""
    k = np.arange(1, H + 1)
    return np.concatenate([c[0] + c[1::2].sum(axis=0), omega * (k[:, None] * c[2::2]).sum(axis=0)])


def _mean_product(x, y) -> float:
    """(1/T) int x y dt of two series (2H + 1,) by Parseval."""
    return float(x[0] * y[0] + 0.5 * np.sum(x[1:] * y[1:]))


def _e_nes(curve: HBCurve, c, omega: float, H: int) -> float:
    """NES damper dissipation / input work over one period, exactly (Parseval)."""
    _, _, D = _basis(H, 2 * H + 1)
    v = omega * D @ c  # (2H + 1, n)
    s, c_nes, b, (F, phase, start) = curve.work_parts
    diss = sum(c_nes[j] * _mean_product(v @ s[j], v @ s[j]) for j in range(len(c_nes)))
    phi = phase - omega * start
    load = np.zeros(2 * H + 1)
    load[1], load[2] = F * np.sin(phi), F * np.cos(phi)
    work = _mean_product(load, v @ b)
    return diss / work if work > 0 else float("nan")


# -- the peak and its derivative -----------------------------------------------------------------------


def _curve_branch(system: System, index: int, curve, i: int) -> tuple[HBCurve, int]:
    """An ``HBCurve`` around point i of an HB curve Dataset (scaled at that point) and
    the harmonics there (the most of its neighbours')."""
    lo, hi = float(curve.attrs.get("omega_low", curve["omega"].min())), float(curve.attrs.get("omega_high",
                                                                                            curve["omega"].max()))
    hh = curve["harmonics"].values
    H = int(hh[max(i - 1, 0): i + 2].max())
    K = np.asarray(_matrices(system)[2])
    coef = curve["coefficients"].values[:, : 2 * H + 1]
    scale = float(max(np.linalg.norm(coef[i]), 1e-300))
    metric = arclength_metric(max(hi - lo, 1e-300))
    branch = HBCurve(system, index, scale, float(max(np.abs(K).max(), 1e-300)), (lo, hi), metric, n_tol=np.inf,
                     max_harmonics=H, p=degree(system), progress=False)  # fmt: skip
    return branch, H


def _point_u(curve, k: int, H: int, scale: float) -> np.ndarray:
    return np.concatenate([curve["coefficients"].values[k, : 2 * H + 1].reshape(-1) / scale,
                           [float(curve["omega"].values[k])]])  # fmt: skip


def peak_point(system: System, index: int, curve, j: int):
    """The largest amplitude of output j along an HB curve, refined between the
    curve's points by Brent's method in arclength (each trial orbit on the hyperplane
    normal to the secant of the neighbours): (omega, amplitude, how, the branch, u,
    Jacobian, H, fixed omega). ``how``: "refined", "end" or "point" (the refining
    orbits did not converge)."""
    from scipy.optimize import minimize_scalar

    amp = curve["amplitude"].values[:, j]
    i = int(np.argmax(amp))
    branch, H = _curve_branch(system, index, curve, i)
    u_i = _point_u(curve, i, H, branch.scale)
    if i == 0 or i == amp.size - 1:
        c = branch.solve(u_i, H)
        return float(u_i[-1]), float(branch.measures(c.u, H)[0][j]), "end", branch, c.u, c.J, H, True
    u_a, u_b = (_point_u(curve, k, H, branch.scale) for k in (i - 1, i + 1))
    secant = u_b - u_a
    found = {}

    def neg(s):
        u_pred = u_a + s * secant
        c = branch.solve(u_pred, H, w=secant, u_pred=u_pred)
        if not (np.isfinite(c.residual) and c.residual <= 1e-10):
            raise RuntimeError("the corrector did not converge")
        a = float(branch.measures(c.u, H)[0][j])
        found[a] = c
        return -a

    try:
        r = minimize_scalar(neg, bounds=(0.0, 1.0), method="bounded", options={"xatol": 1e-10})
    except RuntimeError:
        c = branch.solve(u_i, H)
        return float(u_i[-1]), float(amp[i]), "point", branch, c.u, c.J, H, True
    a = -float(r.fun)
    c = found[a]
    return float(c.u[-1]), a, "refined", branch, c.u, c.J, H, False


def peak_amplitude(system: System, index: int, curve, j: int):
    """The peak amplitude of output j along an HB curve, differentiable with respect to
    the system's leaves by the implicit-function theorem: the host finds the peak's
    orbit u* (the largest amplitude along the branch) and the Jacobian there; the
    traced part takes one Newton step u* - A^-1 (R(u*; leaves), 0), A = (J; tangent):
    its derivative is that of the branch's maximum (the amplitude's gradient is normal
    to the tangent there; at an end of the curve, omega is held instead)."""
    amp = curve["amplitude"].values[:, j]
    i = int(np.argmax(amp))
    H = int(curve["harmonics"].values[max(i - 1, 0): i + 2].max())
    scale = float(max(np.linalg.norm(curve["coefficients"].values[i, : 2 * H + 1]), 1e-300))
    m = system.n_dof * (2 * H + 1)
    leaves, treedef = jax.tree_util.tree_flatten(system)

    def host(*values):
        concrete = jax.tree_util.tree_unflatten(treedef, [np.asarray(v) for v in values])
        _, _, _, branch, u, J, _, fixed = peak_point(concrete, index, curve, j)
        if fixed:
            row = np.zeros(u.size)
            row[-1] = 1.0
        else:
            row = null_tangent(J)
        return np.asarray(u, np.float64), np.vstack([J, row[None]]), np.float64(branch.kscale)

    shapes = (jax.ShapeDtypeStruct((m + 1,), jnp.float64), jax.ShapeDtypeStruct((m + 1, m + 1), jnp.float64),
              jax.ShapeDtypeStruct((), jnp.float64))  # fmt: skip
    u_star, A, kscale = on_host(host, shapes, *[jax.lax.stop_gradient(jnp.asarray(v)) for v in leaves])
    r = _scaled(system, index, u_star, scale, kscale, H, samples(H, degree(system)))
    u = u_star - jnp.linalg.solve(A, jnp.concatenate([r, jnp.zeros(1)]))
    c = u[:-1].reshape(2 * H + 1, system.n_dof) * scale
    return amplitudes(c, output_rows(system), H=H)[j]

