"""Frequency-energy plots: nonlinear normal modes by shooting and continuation.

The frequency-energy plot (FEP) of a system is the family of periodic orbits of its
conservative part (every damper removed, no loads) drawn as frequency against
energy. Each branch (backbone) continues a linear mode of the structure from low
energy, where the NES rests and the orbit is the linear mode, to high energy, where
the attachments' cubic springs detune it.

**Shooting.** A periodic orbit is a state x0 = (q0, v0) and a period T with
phi_T(x0) = x0, phi the flow of the conservative system. phi is the engine's
fixed-step scheme (the energy-conserving trapezoidal step with the discrete-gradient
cubic, composed to 4th order, ``Yoshida4``), n steps per period. The Jacobian of the
shooting residual, the monodromy matrix included, comes from ``jax.jacfwd`` through
those steps: no hand-coded sensitivities. Its eigenvalues are the Floquet
multipliers (``stable`` where none exceeds 1 in modulus beyond ``STABILITY_TOL``).

**How n is chosen.** Each branch starts with ``steps_per_period`` (64) steps; at
every converged point the orbit is checked against 2n steps: when the periodicity
residual over 2n steps exceeds ``n_tol`` (relative), n doubles and the point is
solved again. ``steps_per_period`` in the result records the n of each point.

**Continuation.** Pseudo-arclength in scaled unknowns u = (xi, T / T0, log E), with
x0 = sqrt(E) xi (so the orbit's shape is O(1) over many decades of energy) and the
conditions: periodicity, a phase condition (the velocity of the structure's dof with
the largest modal amplitude is zero at t = 0: the orbit starts at a turning point)
and H(x0) = E. The 2n + 2 equations in 2n + 2 unknowns have a one-dimensional
solution set (one periodicity equation is redundant: energy is conserved), traced
with a tangent predictor and Gauss-Newton corrector (least squares, SVD) on the
equations plus the arclength condition. The step length adapts to the corrector's
iterations, and halves on a failure, on a hard correction or on a sharp turn of the
tangent (cos < 0.9: a step that may have jumped to another part of the curve). Turning points in energy and the excursions of
internal-resonance tongues are followed like any other part of the curve (arclength,
not energy, parametrises it). The zero-stiffness NES at low energy (a purely cubic
spring has no linear stiffness: a double multiplier at 1, a near-singular Jacobian)
is handled by the least-squares solve, which takes the minimum-norm correction and so
leaves the resting NES at rest.

Damping and loads of the system are dropped for the FEP.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nesjax import checks
from nesjax.continuation import Branch, Corrected, StepRule, continue_branch
from nesjax.engine import FlowMap, flow_map
from nesjax.params import Params, as_system
from nesjax.physics import check_range
from nesjax.physics.system import System, batch_shape, linear_modes

STABILITY_TOL = 1e-5  # |multiplier| above 1 + this: unstable
MAX_STEPS_PER_PERIOD = 8192  # n stops doubling here (points beyond n_tol are flagged)
STALL_POINTS = 25  # a branch that moves less than this many points' worth ...
STALL_LOG_E, STALL_FREQ = 1e-3, 1e-5  # ... in log energy and relative frequency is stopped
N_TOL = 1e-7  # relative periodicity residual over 2n steps that makes n double (measured on the
# beam and the Duffing oscillator: the frequency error is about 1/50 of it)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Conservative:
    """The conservative system, ready to integrate (one design, one lane); a pytree
    (its layout is static)."""

    system: System  # undamped, no loads
    flow: FlowMap
    M: np.ndarray
    K: np.ndarray
    omega: np.ndarray  # linear frequencies of the structure (NES at rest), ascending
    shapes: np.ndarray  # (n_s, modes) M-normalised linear mode shapes

    @property
    def n_dof(self) -> int:
        return self.system.n_dof


def conservative(system: System) -> Conservative:
    """Prepare the conservative part of ``system`` (see the module docstring).

    Raises:
        ValueError: a batched system, no nonlinear element, or free rigid-body modes.
    """
    system = as_system(system)
    if batch_shape(system) != ():
        raise ValueError("fep: give one design (no batch axes)")
    if not system.nes and not system.springs:
        raise ValueError("fep: the system has no nonlinear element (NES or cubic spring): its periodic orbits are "
                         "the linear modes, at every energy")  # fmt: skip
    system.check_stable_rest("fep")
    cons = system.undamped()
    try:
        flow_ = flow_map(cons)
    except ValueError as e:
        raise ValueError(f"fep: {e} (their orbits are not periodic)") from None
    M, _, K = (np.asarray(a) for a in jax.jit(lambda s: s.matrices())(cons))
    ns = cons.structure.n_dof
    Ms, Ks = M[:ns, :ns], K[:ns, :ns]
    omega, shapes = (np.asarray(a) for a in linear_modes(Ms, Ks))  # the NES held at rest
    return Conservative(system=cons, flow=flow_, M=M, K=K, omega=omega, shapes=shapes)


def flow(c: Conservative, q0, v0, period, n_steps):
    """(q, v) after ``n_steps`` steps of size period / n_steps from (q0, v0)."""
    return c.flow(q0, v0, period, n_steps)


def energy(c: Conservative, q, v):
    """Conservative energy: kinetic + elastic + the cubic springs' alpha delta^4 / 4."""
    return 0.5 * v @ c.M @ v + c.system.potential(q)


def _shooting_residual(c: Conservative, u, n_steps, phase: int, t0):
    """R(u) = [periodicity (2n), phase, energy] for u = (xi, T / t0, log E)."""
    n = c.n_dof
    lam = u[-1]
    scale = jnp.exp(0.5 * lam)
    xi = u[: 2 * n]
    period = u[2 * n] * t0
    q0, v0 = scale * xi[:n], scale * xi[n:]
    q1, v1 = flow(c, q0, v0, period, n_steps)
    per = (jnp.concatenate([q1, v1]) - jnp.concatenate([q0, v0])) / scale
    e = energy(c, q0, v0) / jnp.exp(lam) - 1.0
    return jnp.concatenate([per, xi[n + phase][None], e[None]])


_residual = jax.jit(_shooting_residual, static_argnames=("phase",))


@functools.partial(jax.jit, static_argnames=("phase",))
def _residual_and_jacobian(c: Conservative, u, n_steps, phase: int, t0):
    """The residual and its Jacobian (``jax.jacfwd``)."""

    def residual(u):
        return _shooting_residual(c, u, n_steps, phase, t0)

    return residual(u), jax.jacfwd(residual)(u)


def _periodicity(c: Conservative, u, n_steps, t0) -> float:
    n = c.n_dof
    scale = math.exp(0.5 * float(u[-1]))
    q0, v0 = scale * u[:n], scale * u[n : 2 * n]
    q1, v1 = _flow_jit(c, jnp.asarray(q0), jnp.asarray(v0), float(u[2 * n]) * t0, n_steps)
    x0 = np.concatenate([q0, v0])
    return float(np.linalg.norm(np.concatenate([q1, v1]) - x0) / max(np.linalg.norm(x0), 1e-300))


_flow_jit = jax.jit(flow)


def _lstsq(A, b):
    return np.linalg.lstsq(A, b, rcond=1e-13)[0]


def _null_vector(J, previous=None) -> np.ndarray:
    """The branch's tangent: the null vector of J. Where J has more near-null
    directions (the zero-stiffness NES at low energy: its offset costs no energy), the
    one in that subspace closest to the previous tangent (continuity)."""
    _, s, vt = np.linalg.svd(J)
    if previous is None:
        return vt[-1]
    near = vt[s < max(1e-7 * s[0], s[-1] * 1e3)] if s.size else vt[-1:]
    near = np.vstack([near, vt[-1:]]) if near.shape[0] == 0 else near
    t = near.T @ (near @ previous)
    norm = np.linalg.norm(t)
    return t / norm if norm > 1e-3 else vt[-1]


def _correct(c, u, n_steps, phase, t0, tangent=None, u_pred=None, fixed_lambda=False, max_iter=10, tol=1e-10):
    """Gauss-Newton on R(u) = 0 (+ the arclength condition, or with log E fixed):
    (u, evaluations, residual norm, Jacobian at u). Converged when the residual
    (periodicity and energy relative, phase in units of the orbit's scale) is below
    ``tol``; the Jacobian returned is that of the final u."""
    for it in range(1, max_iter + 1):
        r, J = (np.asarray(a) for a in _residual_and_jacobian(c, jnp.asarray(u), n_steps, phase, t0))
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(J))):
            return u, it, np.inf, J
        arc = 0.0 if fixed_lambda else float(tangent @ (u - u_pred))
        res = float(np.linalg.norm(r))
        if res <= tol and abs(arc) <= tol:
            return u, it, res, J
        if fixed_lambda:
            du = np.concatenate([_lstsq(J[:, :-1], -r), [0.0]])
        else:
            du = _lstsq(np.vstack([J, tangent[None]]), -np.concatenate([r, [arc]]))
        u = u + du
        if it == 1 and not fixed_lambda:
            # go on with this Jacobian (residuals only: a Jacobian costs ~20 flows);
            # the next iteration confirms the result with the Jacobian there
            u = _chord(c, u, n_steps, phase, t0, J, tangent, u_pred, tol)
    return u, max_iter, res, J


def _chord(c, u, n_steps, phase, t0, J, tangent, u_pred, tol, max_iter=6):
    """Newton steps with a fixed Jacobian; returns the last iterate whose residual
    fell (the Newton iteration that follows checks and finishes it)."""
    A = np.vstack([J, tangent[None]])
    best, best_res = u, np.inf
    for _ in range(max_iter):
        r = np.asarray(_residual(c, jnp.asarray(u), n_steps, phase, t0))
        arc = float(tangent @ (u - u_pred))
        res = float(np.linalg.norm(r)) + abs(arc)
        if not np.isfinite(res) or res >= best_res:
            break
        best, best_res = u, res
        if res <= tol:
            break
        u = u + _lstsq(A, -np.concatenate([r, [arc]]))
    return best


ENERGY_LIMITS = (1e-30, 1e30)  # conservative energies a backbone may span


MIN_MAX_POINTS = 200  # the default max_points of a coarse branch (small n_points)
MAX_POINTS = 100_000  # n_points beyond this would take days: refused


def check_energy_range(energy_range) -> tuple[float, float]:
    """A backbone's (low, high) energy range, validated (``check_range`` and
    ``ENERGY_LIMITS``).

    Raises:
        ValueError: naming ``energy``.
    """
    lo, hi = check_range("energy", energy_range)
    if lo < ENERGY_LIMITS[0] or hi > ENERGY_LIMITS[1]:
        raise ValueError(f"energy range must lie within {ENERGY_LIMITS} (outside, the cubic terms under- or overflow "
                         f"float64), got {energy_range!r}")  # fmt: skip
    return lo, hi


def backbone(
    system: System | Params,
    mode: int = 1,
    energy: Sequence[float] = (1e-6, 1e2),
    *,
    n_points: int = 60,
    max_points: int | None = None,
    steps_per_period: int = 64,
    n_tol: float = N_TOL,
    progress: bool = False,
):
    """The branch of periodic orbits that continues linear mode ``mode`` of the
    structure (the NES at rest) from ``energy[0]`` up to ``energy[1]``.

    Damping and loads of ``system`` are dropped (the FEP is a property of its
    conservative part).

    Args:
        system: a ``System`` (one design) or the paper's ``Params``.
        mode: 1 for the lowest linear mode of the structure, 2 for the next, ...
        energy: (low, high) conservative energies.
        n_points: about how many points the branch gets (sets the first step).
        max_points: hard limit on points, >= 2 (default 6 n_points, at least 200).
        steps_per_period: steps per period to start with (doubled where needed).
        n_tol: relative periodicity residual over twice the steps that makes the
            steps double.
        progress: print one line per point.

    Returns:
        An ``xarray.Dataset`` over ``point``: ``energy``, ``frequency`` (angular,
        2 pi / period), ``period``, ``q0`` and ``v0`` (over ``dof``),
        ``multipliers`` (Floquet, complex as ``multiplier_re``/``_im``, and
        ``multiplier_abs``), ``stable``, ``newton_iterations``, ``residual``,
        ``steps_per_period``, ``discretization`` (the periodicity residual over
        twice the steps: the frequency error is about 1/50 of it); attributes: the
        mode, its linear frequency, ``reached`` (whether the branch got to
        energy[1]) and ``stop_reason``.

    Raises:
        ValueError: an unknown mode, a reversed or non-positive energy range, a
            system with no nonlinear element.
    """
    lo, hi = check_energy_range(energy)
    c = conservative(system)
    _check_branch_args(c, mode, n_points, steps_per_period)
    max_points = max(6 * int(n_points), MIN_MAX_POINTS) if max_points is None else \
        checks.count("max_points", max_points, 2, 6 * MAX_POINTS)  # fmt: skip
    n_tol = checks.threshold("n_tol", n_tol, 0.0, 1.0)
    checks.switch("progress", progress)
    start = _first_orbit(c, mode, lo, int(steps_per_period), n_tol)
    branch = _Branch(c, start, progress)
    reached, stop_reason = _continue(branch, start, lo, hi, n_points, max_points, n_tol)
    return _branch_dataset(branch.records, c, mode, start.omega0, start.phase, reached, stop_reason, lo, hi)


def _check_branch_args(c: Conservative, mode, n_points, steps_per_period) -> None:
    n_modes = c.omega.size
    if isinstance(mode, bool) or not isinstance(mode, int | np.integer) or not 1 <= mode <= n_modes:
        raise ValueError(f"mode must be an integer in 1..{n_modes} (the structure's linear modes), got {mode!r}")
    checks.count("n_points", n_points, 2, MAX_POINTS)
    if float(c.omega[mode - 1]) <= 0:
        raise ValueError(f"mode {mode} has zero frequency (a rigid-body mode): no backbone")
    if isinstance(steps_per_period, bool) or not isinstance(steps_per_period, int | np.integer) \
            or not 4 <= steps_per_period <= MAX_STEPS_PER_PERIOD:
        raise ValueError(f"steps_per_period must be an integer in 4..{MAX_STEPS_PER_PERIOD}, got {steps_per_period!r}")


class _Start(NamedTuple):
    """The branch's first orbit and what the continuation keeps fixed."""

    u: np.ndarray
    it: int
    res: float
    J: np.ndarray
    n_steps: int
    disc: float
    phase: int  # the dof whose velocity is zero at t = 0
    t0: float  # the linear period (the unknown period is u[2n] t0)
    omega0: float


def _first_orbit(c: Conservative, mode: int, lo: float, n_steps: int, n_tol: float) -> _Start:
    """The linear mode at energy ``lo`` (the NES at rest), corrected, with as many steps
    per period as it needs."""
    n, ns = c.n_dof, c.system.structure.n_dof
    omega0 = float(c.omega[mode - 1])
    shape = c.shapes[:, mode - 1]
    phase = int(np.argmax(np.abs(shape)))
    amp = math.sqrt(2.0 * lo) / omega0  # E = 1/2 omega^2 a^2 (M-normalised)
    q0 = np.concatenate([amp * shape, np.zeros(n - ns)])
    t0 = 2 * math.pi / omega0
    u = np.concatenate([q0 / math.sqrt(lo), np.zeros(n), [1.0], [math.log(lo)]])
    while True:
        u, it, res, J = _correct(c, u, n_steps, phase, t0, fixed_lambda=True)
        if not np.isfinite(res):
            raise ValueError(f"the first orbit (energy {lo:g}, mode {mode}) could not be computed: its shooting "
                             f"residual is not finite with {n_steps} steps per period")  # fmt: skip
        disc = _periodicity(c, u, 2 * n_steps, t0)
        if disc <= n_tol or n_steps >= MAX_STEPS_PER_PERIOD:
            return _Start(u, it, res, J, n_steps, disc, phase, t0, omega0)
        n_steps *= 2


class _Branch:
    """The points of a branch so far (one record per accepted orbit)."""

    def __init__(self, c: Conservative, start: _Start, progress: bool):
        self.c, self.t0, self.omega0, self.progress = c, start.t0, start.omega0, progress
        self.records: list[dict] = []

    def record(self, u, it, res, J, n_steps, disc) -> None:
        n = self.c.n_dof
        mono = J[: 2 * n, : 2 * n] + np.eye(2 * n)  # d phi_T / d x0 (xi scaling cancels)
        e = math.exp(u[-1])
        self.records.append(dict(energy=e, period=u[2 * n] * self.t0, q0=u[:n] * math.sqrt(e),
                                 v0=u[n : 2 * n] * math.sqrt(e), mult=np.linalg.eigvals(mono), it=it, res=res,
                                 n=n_steps, disc=disc))  # fmt: skip
        if self.progress:
            print(f"point {len(self.records):4d}: E {e:.4g}, omega {self.omega0 / u[2 * n]:.6g}, {it} iterations, "
                  f"{n_steps} steps/period", file=sys.stderr, flush=True)  # fmt: skip

    def stalled(self) -> bool:
        """No progress in energy or frequency over the last points (a fold or a tongue's tip)."""
        if len(self.records) <= STALL_POINTS:
            return False
        last = self.records[-STALL_POINTS:]
        log_e = np.log([r["energy"] for r in last])
        freq = np.array([1.0 / r["period"] for r in last])
        return np.ptp(log_e) < STALL_LOG_E and np.ptp(freq) < STALL_FREQ * freq.mean()


def _continue(branch: _Branch, start: _Start, lo, hi, n_points, max_points, n_tol) -> tuple[bool, str]:
    """Pseudo-arclength continuation (``nesjax.continuation``) in (xi, T, log E) from the
    first orbit: predict along the tangent, correct, double the steps per period where
    the orbit needs them (correcting the point again), shorten the step where the
    corrector struggles or the tangent turns sharply. Returns (reached the top energy,
    why it stopped)."""
    lam_lo, lam_hi = math.log(lo), math.log(hi)
    ds0 = (lam_hi - lam_lo) / (n_points - 1)
    rule = StepRule(ds0=ds0, ds_max=1.25 * ds0, easy=3, hard=7, grow=1.4, shrink=0.6, recorrect=True,
                    jump_iterations=7, jump_cos=0.9, jump_floor=1e-3)  # fmt: skip
    tangent = _null_vector(start.J)
    if tangent[-1] < 0:
        tangent = -tangent
    branch.record(start.u, start.it, start.res, start.J, start.n_steps, start.disc)
    why = continue_branch(_Backbone(branch, start, lam_lo, lam_hi, n_tol), start.u, tangent, start.n_steps, rule,
                          max_points)  # fmt: skip
    return why == TOP, why


TOP = "reached the top energy"


class _Backbone(Branch):
    """A backbone for ``continue_branch``: u = (xi, T / t0, log E), the orbits of the
    conservative system with the ``phase`` dof's velocity zero at t = 0."""

    max_steps = MAX_STEPS_PER_PERIOD

    def __init__(self, branch: _Branch, start: _Start, lam_lo: float, lam_hi: float, n_tol: float):
        self.branch, self.c, self.phase, self.t0 = branch, branch.c, start.phase, start.t0
        self.lam_lo, self.lam_hi, self.n_tol = lam_lo, lam_hi, n_tol

    def correct(self, start, last, tangent, u_pred, n_steps) -> Corrected:
        return Corrected(*_correct(self.c, start, n_steps, self.phase, self.t0, tangent=tangent, u_pred=u_pred))

    def discretization(self, u, n_steps) -> float:
        return _periodicity(self.c, u, 2 * n_steps, self.t0)  # against twice as many steps

    def tangent(self, c: Corrected, previous, last) -> np.ndarray:
        t = _null_vector(c.J, previous)
        return -t if t @ previous < 0 else t

    def record(self, c: Corrected, tangent, n_steps, disc) -> None:
        self.branch.record(c.u, c.iterations, c.residual, c.J, n_steps, disc)

    def stop(self, u) -> str | None:
        if u[-1] >= self.lam_hi:
            return TOP
        if u[-1] < self.lam_lo - 2.0:
            return "turned back below the start energy"
        if self.branch.stalled():
            return "stalled: no progress in energy or frequency (a fold or a tongue's tip)"
        return None

    def n_points(self) -> int:
        return len(self.branch.records)


def _branch_dataset(records, c: Conservative, mode, omega0, phase, reached, stop_reason, lo, hi):
    import xarray as xr

    mult = np.array([r["mult"] for r in records])
    ab = np.abs(mult)
    column = lambda key: np.array([r[key] for r in records])  # noqa: E731
    data = {
        "energy": ("point", column("energy")),
        "period": ("point", column("period")),
        "frequency": ("point", 2 * np.pi / column("period")),
        "q0": (("point", "dof"), column("q0")),
        "v0": (("point", "dof"), column("v0")),
        "multiplier_re": (("point", "floquet"), mult.real),
        "multiplier_im": (("point", "floquet"), mult.imag),
        "multiplier_abs": (("point", "floquet"), ab),
        "stable": ("point", np.all(ab <= 1.0 + STABILITY_TOL, axis=1)),
        "newton_iterations": ("point", column("it")),
        "residual": ("point", column("res")),
        "steps_per_period": ("point", column("n")),
        "discretization": ("point", column("disc")),
    }
    ds_out = xr.Dataset(data, coords={"point": np.arange(len(records)), "dof": list(c.system.dof_names)},
                        attrs={"mode": int(mode), "linear_frequency": omega0, "reached": int(reached),
                               "stop_reason": stop_reason,
                               "energy_low": lo, "energy_high": hi, "phase_dof": c.system.dof_names[phase]})  # fmt: skip
    ds_out["energy"].attrs.update(long_name="conservative energy of the orbit")
    ds_out["frequency"].attrs.update(long_name="angular frequency 2 pi / T")
    return ds_out


def frequencies(system: System | Params) -> np.ndarray:
    """Linear natural frequencies of the structure (NES detached), ascending: the
    low-energy limits of the backbones.

    Args:
        system: a ``System`` or the paper's ``Params``.

    Returns:
        A NumPy array of angular frequencies, one per structure coordinate.

    Raises:
        ValueError: for a structure with free rigid-body modes, or no NES or cubic spring.
    """
    return conservative(system).omega


# -- the overlay: the damped response on the FEP ------------------------------------


def response_ridge(system: System | Params, *, t_end: float = 20.0, n_samples: int = 20001, signal: str = "delta",
                   bands=None):  # fmt: skip
    """The wavelet-transform ridge of a damped run and its instantaneous conservative
    energy: (t, ridge angular frequency, energy(t)), for drawing over the FEP.

    Args:
        system: the system with its damping and loads (what ``simulate`` runs).
        t_end: the run's span.
        n_samples: its samples.
        signal: "delta" (the first NES's stretch, default) or a point name of the
            structure (its deflection).
        bands: the WT's bands (default: split around the spectral peaks).

    Returns:
        ``(t, omega, energy)``: sample times, the ridge's angular frequency and the
        conservative energy at each time (NumPy arrays).
    """
    from nesjax.analysis import cwt
    from nesjax.engine import (
        DEFAULT_ACCURACY,
        MAX_REFINE,
        SaveAt,
        make_controller,
        make_scheme,
        solve,
    )
    from nesjax.physics.inputs import check_input

    system = as_system(system)
    check_input(system)
    # simulate's run: its default scheme and controller, estimated and refined
    sol = solve(system, t_end=t_end, scheme=make_scheme("yoshida4", "discrete_gradient"), controller=make_controller(),
                saveat=SaveAt(n=n_samples), estimate=True, accuracy=DEFAULT_ACCURACY, refine=MAX_REFINE)  # fmt: skip
    sol.raise_if_failed()
    s = sol.samples
    t = np.asarray(s.t)
    x = np.asarray(s.delta if signal == "delta" else s.at(signal))
    if x.ndim > 1:
        x = x[:, 0]
    wt = cwt(x, float(t[1] - t[0]), bands=bands)
    return t, wt.ridge(), np.asarray(s.stored_energy), wt
