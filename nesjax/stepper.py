"""One Newmark average-acceleration (trapezoidal) step with a scalar Newton solve, and
its 4th-order symmetric composition (Yoshida's triple jump).

The NES force acts along a single direction, so once the linear (diagonal, see
``nesjax.modal``) part of the step is known, the step reduces to one scalar equation
for the new NES stretch delta1:

    G(delta1) = delta1 - a + c * Nbar(delta0, delta1) = 0,
    Nbar = alpha * P(delta0, delta1) + cs * (delta1 - delta0) / h,

with a the stretch the step would give without NES force and c > 0 its compliance to
that force. G is strictly increasing, so Newton converges to the unique root.

Two forms of the cubic average P (``cubic=``):

* ``"discrete_gradient"`` (default): P = (d0^3 + d0^2 d1 + d0 d1^2 + d1^3) / 4, the
  discrete gradient of delta^4 / 4. The step then satisfies the energy identity
  exactly: stored(t1) - stored(t0) = work in - NES and support dissipation, to
  round-off, for any step size. Same order and cost as the textbook form.
* ``"textbook"``: P = (d0^3 + d1^3) / 2, plain Newmark (the equation of motion at both
  ends of the step); its energy balance closes only to O(dt^2).

The trapezoidal step is symmetric (its adjoint is itself), so the composition of
substeps g1 h, g0 h, g1 h with g1 = 1/(2 - 2^(1/3)), g0 = 1 - 2 g1 is 4th order
(Yoshida 1990), and keeps the exact energy identity of the discrete-gradient form.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from nesjax.modal import ModalSystem

CUBIC_FORMS = ("discrete_gradient", "textbook")
SCHEMES = ("yoshida4", "newmark")

_CBRT2 = 2.0 ** (1.0 / 3.0)
YOSHIDA_G1 = 1.0 / (2.0 - _CBRT2)
YOSHIDA_G0 = 1.0 - 2.0 * YOSHIDA_G1
N_NEWTON = 3


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StepState:
    """Evolving values: time, modal beam state z, NES displacement/velocity, the beam
    deflections chi at (x1, x2, xs) and the running energies."""

    t: Any
    z: Any
    ws: Any
    vs: Any
    chi: Any
    work: Any  # W_in: input work
    e_d: Any  # NES damper dissipation
    e_sup: Any  # support damper dissipation

    @property
    def delta(self):
        return self.chi[2] - self.ws


class Drive(NamedTuple):
    """What the step needs of the parameters: NES, loads, support damping."""

    alpha: Any
    cs: Any
    ms: Any
    A: Any  # (2,) shock amplitudes
    T: Any  # (2,) shock periods
    c: Any  # (2,) support dampings
    one: Any = 1.0  # a run-time 1.0 for ``materialize`` (a constant would be folded away)


def materialize(x, one):
    """x, computed once per lane and stored, not recomputed by every consumer.

    XLA fuses cheap per-lane arithmetic into each kernel that uses it, recomputing
    it once per mode (and per consumer); a division by a run-time 1.0 counts as
    expensive, so XLA keeps it, and what feeds it, in a kernel of its own.
    """
    return x / one


def initial_state(system: ModalSystem) -> StepState:
    """Rest at t = 0, with the lane axes of ``system.mu`` (modes first, lanes last)."""
    zero = jnp.zeros(system.mu.shape[1:])
    return StepState(
        t=zero, z=jnp.zeros_like(system.mu), ws=zero, vs=zero, chi=jnp.zeros((3, *zero.shape)),
        work=zero, e_d=zero, e_sup=zero,
    )  # fmt: skip


_SIN_COEFFS = tuple((-1.0) ** k / math.factorial(2 * k + 1) for k in range(12))


def fast_sin(x):
    """sin(x) to ~1 ulp from a Taylor polynomial after reduction to [-pi/2, pi/2].

    A dozen fused multiply-adds; XLA's CPU sine is several times dearer, and it is
    evaluated once per mode and lane (XLA fuses it into the per-mode kernels).
    """
    r = x - 2.0 * math.pi * jnp.round(x / (2.0 * math.pi))  # [-pi, pi]
    r = jnp.where(r > 0.5 * math.pi, math.pi - r, jnp.where(r < -0.5 * math.pi, -math.pi - r, r))
    r2 = r * r
    acc = jnp.full_like(r, _SIN_COEFFS[-1])
    for c in _SIN_COEFFS[-2::-1]:
        acc = acc * r2 + c
    return r * acc


def _cubic(d0, d1, cubic: str):
    if cubic == "discrete_gradient":
        return 0.25 * (d0**3 + d0**2 * d1 + d0 * d1**2 + d1**3), 0.25 * (d0**2 + 2 * d0 * d1 + 3 * d1**2)
    return 0.5 * (d0**3 + d1**3), 1.5 * d1**2


def substep(system: ModalSystem, drive: Drive, on, state: StepState, h, cubic: str):
    """One trapezoidal step of size h (may be negative inside a composition).

    Layout: modes first, lanes (independent runs) last; every per-run quantity (h,
    the drive, the state's scalars) has the lane shape, so one call advances a whole
    batch with vectorised elementwise kernels.

    ``on`` (2, lanes) selects the smooth piece of each half-sine load used for the
    whole step (1 during the pulse, 0 after), so that a composition's substeps, which
    reach outside [t, t + h], see a smooth load; ``on=None`` is the free phase after
    both pulses (no load terms are built at all: per-lane load values would be fused
    into, and recomputed by, every per-mode kernel). Returns (new state, converged).
    """
    t1 = state.t + h
    den = 1.0 - 0.5 * h * system.mu
    R = (1.0 + 0.5 * h * system.mu) / den
    D = h / den
    if on is None:  # free phase: no load, nothing to evaluate
        fbar = None
        z_lin = R * state.z
    else:
        amp = drive.A * on
        f0 = amp * fast_sin(2.0 * jnp.pi * state.t / drive.T)
        f1 = amp * fast_sin(2.0 * jnp.pi * t1 / drive.T)
        fbar = materialize(0.5 * (f0 + f1), drive.one)
        z_lin = R * state.z + D * (fbar[0] * system.P[0] + fbar[1] * system.P[1])
    dz_n = -D * system.P[2]  # change of z per unit NES force
    # Elementwise products + sums fuse; tiny dot ops would each be a separate kernel.
    chi_lin = jnp.sum(jnp.real(system.U * z_lin), axis=1)
    chi_n = jnp.sum(jnp.real(system.U * dz_n), axis=1)
    # NES mass: ms (vs1 - vs0) / h = Nbar,  ws1 = ws0 + h (vs0 + vs1) / 2
    d0 = state.delta
    a = chi_lin[2] - state.ws - h * state.vs
    c = -chi_n[2] + 0.5 * h**2 / drive.ms

    def residual(d1):
        p, dp = _cubic(d0, d1, cubic)
        n_bar = drive.alpha * p + drive.cs * (d1 - d0) / h
        return d1 - a + c * n_bar, 1.0 + c * (drive.alpha * dp + drive.cs / h), n_bar

    # Start from the step linearised about delta0, then Newton (unrolled, fixed count).
    d1 = d0 + (a - d0 - c * drive.alpha * d0**3) / (1.0 + c * (1.5 * drive.alpha * d0**2 + drive.cs / h))
    # Derivatives (jvp) need only the last iteration: with the earlier iterates held
    # constant, its tangent is the implicit-function derivative -G_p / G' (exact once
    # converged), at a third of the cost of differentiating every iteration.
    d1 = jax.lax.stop_gradient(d1)
    step = jnp.zeros(())
    for i in range(N_NEWTON):
        g, dg, _ = residual(d1)
        step = g / dg
        d1 = d1 - step
        if i < N_NEWTON - 2:
            d1 = jax.lax.stop_gradient(d1)
    _, _, n_bar = residual(d1)
    n_bar = materialize(n_bar, drive.one)
    scale = jnp.abs(d1) + jnp.abs(d0) + jnp.abs(a) + 1e-300
    converged = jnp.abs(step) <= 1e-10 * scale

    z1 = z_lin + n_bar * dz_n
    chi1 = chi_lin + n_bar * chi_n
    vs1 = state.vs + h * n_bar / drive.ms
    ws1 = state.ws + 0.5 * h * (state.vs + vs1)
    dchi = chi1 - state.chi
    d_delta = (chi1[2] - ws1) - d0
    new = StepState(
        t=t1, z=z1, ws=ws1, vs=vs1, chi=chi1,
        work=state.work if fbar is None else state.work + jnp.sum(fbar * dchi[:2], axis=0),
        e_d=state.e_d + drive.cs * d_delta**2 / h,
        e_sup=state.e_sup + jnp.sum(drive.c * dchi[:2] ** 2, axis=0) / h,
    )  # fmt: skip
    return new, converged


def step(system: ModalSystem, drive: Drive, on, state: StepState, h, cubic: str, scheme: str):
    """One step of the chosen scheme; returns (state, all Newton solves converged)."""
    if scheme == "newmark":
        return substep(system, drive, on, state, h, cubic)
    ok = jnp.array(True)
    for g in (YOSHIDA_G1, YOSHIDA_G0, YOSHIDA_G1):
        state, conv = substep(system, drive, on, state, g * h, cubic)
        ok = ok & conv
    return state, ok
