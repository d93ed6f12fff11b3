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


def initial_state(system: ModalSystem) -> StepState:
    zero = jnp.zeros(())
    return StepState(
        t=zero, z=jnp.zeros_like(system.mu), ws=zero, vs=zero, chi=jnp.zeros(3),
        work=zero, e_d=zero, e_sup=zero,
    )  # fmt: skip


def _cubic(d0, d1, cubic: str):
    if cubic == "discrete_gradient":
        return 0.25 * (d0**3 + d0**2 * d1 + d0 * d1**2 + d1**3), 0.25 * (d0**2 + 2 * d0 * d1 + 3 * d1**2)
    return 0.5 * (d0**3 + d1**3), 1.5 * d1**2


def substep(system: ModalSystem, drive: Drive, on, state: StepState, h, cubic: str):
    """One trapezoidal step of size h (may be negative inside a composition).

    ``on`` (2,) selects the smooth piece of each half-sine load used for the whole
    step (1 during the pulse, 0 after), so that a composition's substeps, which reach
    outside [t, t + h], see a smooth load. Returns (new state, Newton converged).
    """
    t0, t1 = state.t, state.t + h
    amp = drive.A * on
    f0 = amp * jnp.sin(2.0 * jnp.pi * t0 / drive.T)
    f1 = amp * jnp.sin(2.0 * jnp.pi * t1 / drive.T)
    fbar = 0.5 * (f0 + f1)
    den = 1.0 - 0.5 * h * system.mu
    R = (1.0 + 0.5 * h * system.mu) / den
    D = h / den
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
    step = jnp.zeros(())
    for _ in range(N_NEWTON):
        g, dg, _ = residual(d1)
        step = g / dg
        d1 = d1 - step
    _, _, n_bar = residual(d1)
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
        work=state.work + fbar @ dchi[:2],
        e_d=state.e_d + drive.cs * d_delta**2 / h,
        e_sup=state.e_sup + drive.c @ dchi[:2] ** 2 / h,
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
