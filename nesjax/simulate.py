"""The driver: an adaptive (or fixed-step) loop in one jitted ``lax.while_loop``.

Pieces: ``nesjax.stepper`` makes a step, ``error_ratio`` below (the controller) judges
it and picks the next dt, ``_write_samples`` interpolates uniformly spaced output
inside accepted steps, and ``simulate`` validates its arguments on the host, calls
the compiled solver and wraps the result in a ``Solution`` pytree.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nesjax.modal import ModalSystem, modal_system, underdamped
from nesjax.model import N_RIGID, WS, assemble
from nesjax.params import PARAM_NAMES as PARAM_FIELDS
from nesjax.params import Params, check_params
from nesjax.stepper import (
    CUBIC_FORMS,
    SCHEMES,
    Drive,
    SplitSystem,
    StepState,
    initial_state,
    materialize,
    msum,
    split,
    step,
    step_and_embedded,
    substep,
    to_nes_coordinates,
    with_pair_axis,
)

# Status bits (OR-ed per run; 0 means ok).
OK = 0
MAX_STEPS = 1
DT_MIN = 2
NEWTON_FAILED = 4
NONFINITE = 8
INACCURATE = 16  # set when the E_NES error estimate exceeds the requested accuracy
NO_INPUT = 32  # the loads put no energy in: E_NES = E_d / W_in is undefined (NaN)
STATUS_NAMES = {
    MAX_STEPS: "max_steps reached",
    DT_MIN: "dt below dt_min",
    NEWTON_FAILED: "Newton not converged",
    NONFINITE: "non-finite state",
    INACCURATE: "error estimate above requested accuracy",
    NO_INPUT: "no input energy (E_NES undefined)",
}
# Bits that mean the numbers are not to be used at all (INACCURATE: use with care).
FAILED = MAX_STEPS | DT_MIN | NEWTON_FAILED | NONFINITE | NO_INPUT

DEFAULT_RTOL = 1.1e-3  # tuned on the 64 reference points: E_NES error <= 6.9e-4 there
DEFAULT_ACCURACY = 1e-3  # E_NES error estimates above it set INACCURATE
COARSE_FACTOR = 4.0  # the estimate's companion run: rtol x 4 (adaptive) or dt x 2 (fixed)
SAFETY = 0.9
GROW_MAX = 4.0
SHRINK_MIN = 0.2
T_REF = 1.0  # time scale of the allowed local error rtol * sqrt(h / T_REF)
RATIO_ORDER = 2.5  # the error ratio scales as h^2.5 (see error_ratio)


def describe_status(status: int) -> str:
    """Human-readable list of the bits set in a status word."""
    status = int(status)
    if status == OK:
        return "ok"
    return ", ".join(name for bit, name in STATUS_NAMES.items() if status & bit)


class Static(NamedTuple):
    """Options that set shapes or code paths (hashable; a change recompiles)."""

    n_modes: int
    scheme: str
    cubic: str
    adaptive: bool
    n_samples: int  # 0: no time series
    pairs: bool = False  # one eigenvalue per conjugate pair (all beam modes underdamped)


class Options(NamedTuple):
    """Numeric options (traced: changing them does not recompile)."""

    t_end: Any
    rtol: Any
    dt: Any  # fixed step, or the first step when adaptive
    dt_min: Any
    dt_max: Any
    max_steps: Any


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Samples:
    """Uniformly sampled time series of a run (cubic Hermite interpolation inside the
    steps). Every field has the sample axis first (after any batch axes); all values
    are non-dimensional.

    Attributes:
        t: sample times, 0 to t_end.
        q, v: generalised coordinates [theta, w_r, w_s, eta_1..eta_N] and their
            velocities, shape (n, N + 3).
        w_attach: beam deflection at the attachment point x_s.
        w_left, w_right: beam deflection at x = -1/2 and x = +1/2.
        w_s: NES displacement.
        delta: NES stretch w(x_s) - w_s.
        input_work, nes_dissipation, support_dissipation: running energies
            W_in(t), E_d(t), E_support(t).
        stored_energy: kinetic + elastic + NES spring energy.
        nes_energy: kinetic and spring energy of the NES.
        D: nes_energy / stored_energy, a fraction in [0, 1] (paper eq. 13; the
            plots show it in percent).
    """

    t: Any
    q: Any
    v: Any
    w_attach: Any
    w_left: Any
    w_right: Any
    w_s: Any
    delta: Any
    input_work: Any
    nes_dissipation: Any
    support_dissipation: Any
    stored_energy: Any
    nes_energy: Any
    D: Any

    def __repr__(self) -> str:
        t = np.asarray(self.t)
        return (f"Samples({t.shape[-1]} samples, t in [{t.min():.4g}, {t.max():.4g}], batch {t.shape[:-1]}; "
                f"fields: {', '.join(f.name for f in dataclasses.fields(self))})")


# Units and long names of the sampled series (for files and plots).
SAMPLE_META = {
    "t": ("time", "t0 = sqrt(m L^4 / EI)"),
    "q": ("generalised coordinates [theta, w_r, w_s, eta_1..eta_N]", "L (theta: rad)"),
    "v": ("generalised velocities", "L / t0 (theta: rad / t0)"),
    "w_attach": ("beam deflection at the attachment point x_s", "L"),
    "w_left": ("beam deflection at x = -1/2", "L"),
    "w_right": ("beam deflection at x = +1/2", "L"),
    "w_s": ("NES displacement", "L"),
    "delta": ("NES stretch w(x_s) - w_s", "L"),
    "input_work": ("input work W_in(t)", "EI / L"),
    "nes_dissipation": ("energy dissipated by the NES damper E_d(t)", "EI / L"),
    "support_dissipation": ("energy dissipated by the support dampers", "EI / L"),
    "stored_energy": ("kinetic + elastic + NES spring energy", "EI / L"),
    "nes_energy": ("kinetic + spring energy of the NES", "EI / L"),
    "D": ("share of the stored energy held by the NES (paper eq. 13)", "1 (fraction)"),
}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Solution:
    """Result of ``simulate`` (a pytree: for a batch every field gains its batch axes).

    Attributes:
        e_nes: E_d(t_end) / W_in(t_end), the NES efficiency (paper eq. 12).
        e_nes_upper: (E_d + stored) / W_in. The limit E_NES(infinity) lies in
            [e_nes, e_nes_upper]: the energy still stored is eventually dissipated by
            the NES or by the supports.
        input_work, nes_dissipation, support_dissipation, stored_energy: energies at
            t_end (non-dimensional).
        energy_residual: W_in - stored - E_d - E_support, the discrete energy balance
            (round-off with the default discrete-gradient cubic).
        error_estimate: estimated error of ``e_nes``, in E_NES units:
            |E_NES - E_NES of a coarser companion run| (``simulate(estimate=True)``);
            NaN when not estimated.
        local_error_sum: the step-size controller's accumulated local error
            measure (per unit input energy). A conservative figure of the controller,
            not an estimate of the E_NES error; 0 in fixed-step mode.
        status: OR of the status bits (0 = ok; see ``describe_status``).
        n_steps, n_rejected: accepted and rejected steps.
        t_final: time reached (t_end unless the run stopped early).
        samples: ``Samples`` (uniform time series) or None.
    """

    e_nes: Any
    e_nes_upper: Any
    input_work: Any
    nes_dissipation: Any
    support_dissipation: Any
    stored_energy: Any
    energy_residual: Any
    error_estimate: Any
    local_error_sum: Any
    status: Any
    n_steps: Any
    n_rejected: Any
    t_final: Any
    samples: Samples | None = None

    @property
    def ok(self):
        """True (per lane) where no status bit is set."""
        return self.status == OK

    def raise_if_failed(self) -> Solution:
        """Raise on the host if any run (lane) failed.

        INACCURATE alone (an error estimate above the requested accuracy) is not a
        failure: the numbers are usable with their estimate.

        Returns:
            The solution itself, so that calls chain.

        Raises:
            RuntimeError: naming how many lanes failed and why the first one did.
        """
        status = np.atleast_1d(np.asarray(self.status))
        bad = np.flatnonzero(status & FAILED)
        if bad.size:
            first = int(bad[0])
            raise RuntimeError(
                f"{bad.size} of {status.size} run(s) failed; first (index {first}): "
                f"{describe_status(status[first])}"
            )
        return self

    def summary(self) -> dict[str, Any]:
        """Host-side dict of the scalar results (for JSON), with ``status_text``."""
        out = {}
        for f in dataclasses.fields(self):
            if f.name == "samples":
                continue
            val = np.asarray(getattr(self, f.name))
            out[f.name] = val.tolist()
        out["status_text"] = (
            describe_status(out["status"]) if np.ndim(out["status"]) == 0 else None
        )
        return out

    def __repr__(self) -> str:
        shape = np.shape(self.e_nes)
        if shape:
            e = np.asarray(self.e_nes)
            bad = int(np.count_nonzero(np.asarray(self.status) & FAILED))
            return (f"Solution(batch {shape}, e_nes in [{np.nanmin(e):.4g}, {np.nanmax(e):.4g}], "
                    f"{bad} failed, samples={'yes' if self.samples is not None else 'no'})")
        est = float(self.error_estimate)
        est_txt = "not estimated" if math.isnan(est) else f"{est:.1e}"
        return (f"Solution(e_nes={float(self.e_nes):.6g}, e_nes_upper={float(self.e_nes_upper):.6g}, "
                f"error_estimate={est_txt}, input_work={float(self.input_work):.4g}, "
                f"status={int(self.status)} ({describe_status(self.status)}), n_steps={int(self.n_steps)}, "
                f"samples={'yes' if self.samples is not None else 'no'})")


class _Loop(NamedTuple):
    state: StepState
    h: Any  # proposed next step
    n_steps: Any
    n_rejected: Any
    status: Any
    err_sum: Any
    k_sample: Any
    buffers: Any
    tape: Any = None  # (n_tape, n_fields, lanes): start state and h of every accepted step
    tangents: Any = None  # tuple of (n_rows, lanes, K): d state / d theta (forward sensitivities)


def _drive(params: Params) -> Drive:
    return Drive(
        alpha=params.alpha,
        cs=params.cs,
        ms=params.ms,
        A=jnp.stack([params.A1, params.A2]),
        T=jnp.stack([params.T1, params.T2]),
        c=jnp.stack([params.c1, params.c2]),
    )


def linear_input_energy(system: ModalSystem, params: Params):
    """Energy the two half-sine pulses give the structure without its NES, from its
    modes: sum_j weight_j |sum_l P_lj F_l(mu_j)|^2 with F(mu) = int f(t) e^(-mu t) dt
    over the pulse (exact for undamped modes; light damping changes it little). The
    controller's error scale before the run's own input work has built up.
    (lanes last)"""
    mu = system.mu  # (2nb | nb, lanes)
    amps = jnp.stack([params.A1, params.A2])  # (2, lanes)
    periods = jnp.stack([params.T1, params.T2])
    w0 = 2.0 * jnp.pi / periods
    # int_0^{T/2} A sin(w0 t) e^(-mu t) dt = A w0 (1 + e^(-mu T/2)) / (mu^2 + w0^2)
    F = amps[:, None] * w0[:, None] * (1.0 + jnp.exp(-mu[None] * 0.5 * periods[:, None])) / (
        mu[None] ** 2 + w0[:, None] ** 2
    )
    z = jnp.sum(system.P[:2] * F, axis=0)
    return jnp.sum(system.weight * jnp.abs(z) ** 2, axis=0)


def _lanes_last(tree):
    return jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, 0, -1), tree)


def _physical(system: ModalSystem, state: StepState):
    """(q, v), shape (n_dof, lanes), with the NES dof inserted, from the modal state."""
    y = jnp.sum(jnp.real(system.V * state.z[None]), axis=1)
    nb = y.shape[0] // 2
    q_b, v_b = y[:nb], y[nb:]
    q = jnp.concatenate([q_b[:WS], state.ws[None], q_b[WS:]])
    v = jnp.concatenate([v_b[:WS], state.vs[None], v_b[WS:]])
    return q, v


def _stored(model, q, v):
    kinetic, elastic, nes = model.energies(q, v)
    return kinetic + elastic + nes


def error_ratio(system: SplitSystem, drive: Drive, high: StepState, low: StepState, h, w_ref, rtol):
    """Local error of a step relative to what is allowed for it (accept when <= 1).

    The measure is tied to E_NES, not to all displacements equally: the difference
    between the step and an embedded lower-order step, expressed as the energy it can
    move (E_d and W_in increments, plus 2 sqrt(E_stored) times the energy norm of the
    state difference, plus the NES spring's share), per unit of input work.

    What is allowed for a step of size h is ``rtol * sqrt(h / T_REF)``: between error
    per step and error per unit time. The estimate is that of the 2nd-order embedded
    step (it scales as h^3), while the 4th-order result kept is more accurate the
    smaller h is; equidistributing the estimate per unit time (rtol h) spent steps
    where it was most pessimistic. On the 64 reference points the square root gave
    the same worst E_NES error with about 30 % fewer steps, and a 4x smaller median
    error (``benchmarks/results_integrator.md``). The ratio scales as h^2.5.
    """
    e_vs = high.vs - low.vs
    e_delta = high.delta - low.delta
    nz2 = 2 * high.nz
    norm2 = msum(system.weight * (high.y[:nz2] - low.y[:nz2]) ** 2)
    norm2 = norm2 + 0.5 * drive.ms * e_vs**2
    stored = jnp.maximum(high.work - high.e_d - high.e_sup, 0.0)
    # A state error reaches E_NES only through the NES: weight it by the NES's share
    # of the dissipation so far (a beam whose energy goes to its supports can carry
    # larger state errors at no cost in E_NES).
    share = (high.e_d + 1e-3 * high.work) / (high.e_d + high.e_sup + 1e-3 * high.work + 1e-300)
    moved = (
        jnp.abs(high.e_d - low.e_d)
        + jnp.abs(high.work - low.work)
        + 2.0 * share * jnp.sqrt(stored * norm2)
        + jnp.abs(drive.alpha * high.delta**3 * e_delta)
    )
    # nothing moved (no input yet): no error, whatever the scale
    local = jnp.where(moved > 0, moved / jnp.where(w_ref > 0, w_ref, 1.0), 0.0)
    ratio = local / (rtol * jnp.sqrt(jnp.abs(h) / T_REF))
    return jnp.where(jnp.isfinite(ratio), ratio, jnp.inf), local


def _next_break(t, breaks):
    later = jnp.where(breaks > t, breaks, jnp.inf)
    return jnp.min(later, axis=0)


def _record(model, q, v, tk, u, e0, e1):
    """One lane's sample at time tk: q, v interpolated, the running energies
    e = (work, e_d, e_sup) linear inside the step."""
    p = model.params
    lin = lambda i: (1 - u) * e0[i] + u * e1[i]  # noqa: E731
    delta = model.s @ q
    nes_energy = 0.5 * p.ms * v[WS] ** 2 + 0.25 * p.alpha * delta**4
    stored = _stored(model, q, v)
    return dict(
        t=tk, q=q, v=v, w_attach=model.bs @ q, w_left=model.b1 @ q, w_right=model.b2 @ q,
        w_s=q[WS], delta=delta, input_work=lin(0), nes_dissipation=lin(1), support_dissipation=lin(2),
        stored_energy=stored, nes_energy=nes_energy,
        D=jnp.where(stored > 0, nes_energy / jnp.where(stored > 0, stored, 1.0), 0.0),
    )  # fmt: skip


def _write_samples(models, system, s0: StepState, s1: StepState, accept, k, buffers, ts):
    """Fill every sample time in (s0.t, s1.t] of the accepting lanes by cubic Hermite
    interpolation. Buffers are (n_samples, lanes, ...); ``k`` (lanes,) the next index."""
    q0, v0 = _physical(system, s0)
    q1, v1 = _physical(system, s1)
    h = s1.t - s0.t
    h = jnp.where(h > 0, h, 1.0)  # the t = 0 sample is written with s0 = s1
    n = ts.shape[0]
    lanes = jnp.arange(k.shape[0])
    e0, e1 = (s0.work, s0.e_d, s0.e_sup), (s1.work, s1.e_d, s1.e_sup)

    def pending(k):
        return accept & (k < n) & (ts[jnp.minimum(k, n - 1)] <= s1.t)

    def body(c):
        k, buf = c
        write = pending(k)
        tk = ts[jnp.minimum(k, n - 1)]
        u = jnp.clip((tk - s0.t) / h, 0.0, 1.0)
        h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
        d00, d10, d01, d11 = (6 * u**2 - 6 * u) / h, 3 * u**2 - 4 * u + 1, (-6 * u**2 + 6 * u) / h, 3 * u**2 - 2 * u
        q = h00 * q0 + h10 * h * v0 + h01 * q1 + h11 * h * v1
        v = d00 * q0 + d10 * v0 + d01 * q1 + d11 * v1
        rec = jax.vmap(_record, in_axes=(0, 1, 1, 0, 0, 0, 0))(models, q, v, tk, u, e0, e1)
        idx = jnp.where(write, k, n)  # out of range: dropped
        buf = {key: buf[key].at[idx, lanes].set(rec[key], mode="drop") for key in buf}
        return k + write, buf

    return jax.lax.while_loop(lambda c: jnp.any(pending(c[0])), body, (k, buffers))


def _empty_buffers(n: int, n_lanes: int, n_dof: int):
    shapes = {"q": (n, n_lanes, n_dof), "v": (n, n_lanes, n_dof)}
    names = [f.name for f in dataclasses.fields(Samples) if f.name != "t"]
    return {name: jnp.zeros(shapes.get(name, (n, n_lanes))) for name in names}


def _lane_models(params: Params, static: Static):
    """Per-lane Model (lanes first) and ModalSystem (lanes last)."""

    models = jax.vmap(lambda p: assemble(p, static.n_modes))(params)
    # One lane per LAPACK call (a sequential map, not vmap): jaxlib 0.10's batched
    # LAPACK kernels split a batch over the same thread pool that runs the program's
    # independent thunks and block on it, so two batched calls at once can deadlock a
    # small pool (seen on 2 cores: a 54-design gradient hung on its second call).
    systems = jax.lax.map(lambda m: modal_system(m, static.pairs), models)
    return models, _lanes_last(systems)


@functools.partial(jax.jit, static_argnames=("static",))
def _solve_lanes(params: Params, opts: Options, static: Static) -> Solution:
    """Integrate a flat batch of runs (every ``params`` field of shape (lanes,)).

    One ``while_loop`` advances all lanes together with lanes as the last (vectorised)
    axis; each lane has its own t, dt, status and step counts, and stops updating when
    it is done. The loop ends when every lane is done.
    """
    return _run(params, opts, static, 0)[0]


def pack_state(state: StepState, h):
    """One real (n_fields, lanes) array of a state and its step (for the tape)."""
    return jnp.concatenate([state.y, h[None]])


def unpack_state(rows, nz: int) -> tuple[StepState, Any]:
    """Inverse of ``pack_state``: (StepState, h)."""
    return StepState(y=rows[:-1], nz=nz), rows[-1]


def _run(params: Params, opts: Options, static: Static, n_tape: int, sensitivities=None, lanes=None):
    """The loop of ``_solve_lanes``; with ``n_tape`` > 0 it also records the start state
    and step of every accepted step (the tape of the reverse-mode gradient).

    ``sensitivities``: a tuple of ``stepper.Tangent``, one per design parameter theta
    (``nesjax.design``); the loop then carries d state / d theta along the accepted
    steps (dt held fixed) and also returns dE_NES / d theta.

    ``lanes``: the ``_lane_models`` of ``params`` where the caller has them already.
    """
    models, system = _lane_models(params, static) if lanes is None else lanes
    split_sys = split(system)  # once, outside the loop
    w_scale = linear_input_energy(system, params)
    one = jnp.asarray(opts.dt_min, jnp.float64) / opts.dt_min
    drive = _drive(params)._replace(one=one)
    sys2, drive2 = with_pair_axis((split_sys, drive))
    sens = sensitivities or ()  # stepper.Tangent's (their y unused here)
    n_lanes = params.alpha.shape[0]
    t_end = jnp.asarray(opts.t_end, jnp.float64)
    # Two loops: while a pulse acts (to the end of the later pulse), then free
    # vibration, whose step builds no load terms at all. Pulse ends are breaks: no
    # step straddles a kink of the load.
    t_pulse = jnp.minimum(0.5 * jnp.maximum(params.T1, params.T2), t_end)
    breaks = jnp.stack([0.5 * params.T1, 0.5 * params.T2, t_pulse])
    breaks = jnp.where(breaks < t_end, breaks, t_end)
    n = static.n_samples
    ts = t_end * jnp.arange(n) / max(n - 1, 1)

    n_dof = static.n_modes + N_RIGID
    buffers = _empty_buffers(n, n_lanes, n_dof) if n else {}
    k0 = jnp.zeros(n_lanes, jnp.int32)
    state0 = initial_state(system)
    if n:  # the sample at t = 0 is the rest state
        k0, buffers = _write_samples(models, system, state0, state0, k0 == 0, k0, buffers, ts)
    lane_ones = jnp.ones(n_lanes)

    def live(c: _Loop, t_stop):
        return (c.state.t < t_stop) & (c.status == OK)

    def body(c: _Loop, forced: bool):
        t_stop = t_pulse if forced else t_end
        s0 = c.state
        running = live(c, t_stop)
        tb = _next_break(s0.t, breaks) if forced else t_end
        gap = tb - s0.t
        h_prop = jax.lax.stop_gradient(c.h)
        hits = h_prop >= gap
        h = jnp.where(hits, gap, jnp.where(h_prop > 0.5 * gap, 0.5 * gap, h_prop))
        h = jnp.where(running, h, opts.dt_max)  # finished lanes: a harmless step, discarded
        h = materialize(jax.lax.stop_gradient(h), one)
        t_new = jnp.where(hits, tb, s0.t + h)
        on = (s0.t + 0.5 * h < 0.5 * drive.T).astype(jnp.float64) if forced else None

        tans = tuple(t._replace(y=y) for t, y in zip(sens, c.tangents)) if sens else None
        tans_high = None
        if static.adaptive and static.scheme == "newmark":  # step doubling
            half, ok1, *th = substep(split_sys, drive, on, s0, 0.5 * h, static.cubic, tans)
            high, ok2, *th = substep(split_sys, drive, on, half, 0.5 * h, static.cubic, th[0] if th else None)
            tans_high = th[0] if th else None
            # The embedded estimate: one plain trapezoidal step over the same h.
            low, ok_low = substep(split_sys, drive, on, s0, h, static.cubic)
            newton_ok = ok1 & ok2 & ok_low
        elif static.adaptive:
            high, low, newton_ok, *th = step_and_embedded(split_sys, drive, sys2, drive2, on, s0, h, static.cubic,
                                                          tans)  # fmt: skip
            tans_high = th[0] if th else None
        else:
            high, newton_ok, *th = step(split_sys, drive, on, s0, h, static.cubic, static.scheme, tans)
            tans_high = th[0] if th else None
        high = high.with_rows(t=t_new)
        finite = jnp.all(jnp.isfinite(high.y), axis=0)
        # What went wrong in this step (0: nothing), computed once per lane.
        faults = jnp.where(finite, 0, NONFINITE) | jnp.where(newton_ok, 0, NEWTON_FAILED)
        faults = materialize(faults.astype(jnp.float64), one).astype(jnp.int32)
        if static.adaptive:
            # The controller only picks dt, which is held constant under jvp: no
            # tangent flows through it (nor through the embedded step, which then
            # costs nothing in forward-mode derivatives).
            sg = jax.lax.stop_gradient
            # The error scale is the energy this run's loads put into this structure:
            # its linear estimate, or the input work so far where that is larger. It is
            # taken at the step's start, so a wrong step cannot inflate its own scale.
            w_ref = jnp.maximum(jnp.abs(sg(s0.work)), sg(w_scale))
            ratio, local = error_ratio(sg(split_sys), sg(drive), sg(high), sg(low), h, w_ref, opts.rtol)
            ratio = jnp.where(faults == 0, ratio, jnp.inf)
            accept = ratio <= 1.0
            factor = jnp.clip(SAFETY * ratio ** (-1.0 / RATIO_ORDER), SHRINK_MIN, GROW_MAX)
            factor = jnp.where(accept, factor, jnp.minimum(factor, 0.5))
            h_next = jnp.clip(h * factor, opts.dt_min, opts.dt_max)
            # A step at the floor that still fails ends the run instead of looping.
            stuck = (~accept) & (h <= opts.dt_min * (1 + 1e-12))
            status = jnp.where(stuck, DT_MIN | faults, OK)
            h_next = jnp.where(accept, jnp.maximum(h_next, jnp.where(hits, h_prop, 0.0)), h_next)
        else:
            accept = jnp.ones(n_lanes, bool)
            local = jnp.zeros(n_lanes)
            status = faults
            h_next = opts.dt * lane_ones
        accept = materialize(jnp.where(accept & running, 1.0, 0.0), one) > 0.5
        status = jnp.where(running, status, OK)

        new_state = jax.tree_util.tree_map(lambda a, b: jnp.where(accept, a, b), high, s0)
        new_tans = c.tangents
        if sens:
            new_tans = tuple(jnp.where(accept[:, None], th.y, y) for th, y in zip(tans_high, c.tangents))
        n_steps = c.n_steps + accept
        n_rej = c.n_rejected + (running & ~accept)
        over = (n_steps + n_rej >= opts.max_steps) & (t_new < t_end) & running
        status = status | jnp.where(over, MAX_STEPS, 0)
        k, buffers = c.k_sample, c.buffers
        if n:
            k, buffers = _write_samples(models, system, s0, high, accept, k, buffers, ts)
        tape = c.tape
        if n_tape:
            idx = jnp.where(accept, c.n_steps, n_tape)  # rejected or done lanes: dropped
            tape = tape.at[idx, :, jnp.arange(n_lanes)].set(pack_state(s0, h).T, mode="drop")
        return _Loop(
            state=new_state, h=jnp.where(running, h_next, c.h), n_steps=n_steps, n_rejected=n_rej,
            status=c.status | status, err_sum=c.err_sum + jnp.where(accept, local, 0.0),
            k_sample=k, buffers=buffers, tape=tape, tangents=new_tans,
        )  # fmt: skip

    zeros_i = jnp.zeros(n_lanes, jnp.int32)
    init = _Loop(
        state=state0, h=opts.dt * lane_ones, n_steps=zeros_i, n_rejected=zeros_i,
        status=zeros_i, err_sum=jnp.zeros(n_lanes), k_sample=k0, buffers=buffers,
        tape=jnp.zeros((n_tape, pack_state(state0, lane_ones).shape[0], n_lanes)) if n_tape else None,
        tangents=tuple(jnp.zeros((*state0.y.shape, len(t.drive[0]))) for t in sens) if sens else None,
    )  # fmt: skip
    out = jax.lax.while_loop(lambda c: jnp.any(live(c, t_pulse)), lambda c: body(c, True), init)
    if sens:  # load-free from here on: the tangents switch to NES-weighted coordinates
        tans = tuple(to_nes_coordinates(t._replace(y=y), out.state).y for t, y in zip(sens, out.tangents))
        out = out._replace(tangents=tans)
    out = jax.lax.while_loop(lambda c: jnp.any(live(c, t_end)), lambda c: body(c, False), out)
    s = out.state
    q, v = _physical(system, s)
    stored = jax.vmap(_stored, in_axes=(0, 1, 1))(models, q, v)
    samples = None
    if n:
        fields = {key: jnp.moveaxis(val, 0, 1) for key, val in out.buffers.items()}
        samples = Samples(t=jnp.broadcast_to(ts, (n_lanes, n)), **fields)
    work_safe = jnp.where(s.work != 0, s.work, jnp.nan)
    sol = Solution(
        e_nes=s.e_d / work_safe,
        e_nes_upper=(s.e_d + stored) / work_safe,
        input_work=s.work,
        nes_dissipation=s.e_d,
        support_dissipation=s.e_sup,
        stored_energy=stored,
        energy_residual=s.work - stored - s.e_d - s.e_sup,
        error_estimate=jnp.full(n_lanes, jnp.nan),
        local_error_sum=out.err_sum,
        status=out.status | _final_bits(s.e_d / work_safe, w_scale, out.n_steps),
        n_steps=out.n_steps,
        n_rejected=out.n_rejected,
        t_final=s.t,
        samples=samples,
    )
    if sens:  # d(E_d / W_in) from the carried sensitivities
        d = StepState(y=jnp.concatenate(out.tangents, axis=-1), nz=s.nz)  # (rows, lanes, all K)
        de = tuple(jnp.moveaxis((d.e_d - sol.e_nes[:, None] * d.work) / work_safe[:, None], -1, 0))
        return sol, (out.tape, s, de)
    return sol, (out.tape, s)


def _final_bits(e_nes, w_scale, n_steps):
    """NO_INPUT where the loads put no energy in; NONFINITE where E_NES is not finite
    although steps were taken and there was input (no step at all: DT_MIN says why)."""
    no_input = w_scale == 0
    bad = ~jnp.isfinite(e_nes) & ~no_input & (n_steps > 0)
    return jnp.where(no_input, NO_INPUT, 0) | jnp.where(bad, NONFINITE, 0)


def _solve(params: Params, opts: Options, static: Static) -> Solution:
    """One run (scalar ``params`` fields): ``_solve_lanes`` with a single lane."""
    flat = jax.tree_util.tree_map(lambda a: jnp.reshape(jnp.asarray(a, jnp.float64), (1,)), params)
    sol = _solve_lanes(flat, opts, static)
    return jax.tree_util.tree_map(lambda a: a[0], sol)


def _positive(name, value, *, allow_none=False):
    if value is None and allow_none:
        return None
    if isinstance(value, bool | str) or value is None:
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number, got {value!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return v


def _positive_int(name, value, minimum=1):
    ok = isinstance(value, int | np.integer) and not isinstance(value, bool)
    if not ok and isinstance(value, float | np.floating) and math.isfinite(value) and value == int(value):
        ok = True
    if not ok or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


# Output buffers larger than this share of the machine's memory are refused up front.
_MEMORY_SHARE = 0.5


def _physical_memory() -> float:
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):  # not POSIX: assume 8 GiB
        return 8.0 * 2**30


def check_sample_memory(n_samples: int, n_lanes: int, n_dof: int) -> None:
    """Refuse a time series that would not fit in memory (before any compile)."""
    per_sample = (2 * n_dof + 13) * 8.0  # q, v and the scalar series, float64
    need = n_samples * n_lanes * per_sample * 2  # buffers plus the result copy
    limit = _MEMORY_SHARE * _physical_memory()
    if need > limit:
        raise ValueError(
            f"n_samples={n_samples} for {n_lanes} run(s) needs about {need / 2**30:.1f} GiB for the time "
            f"series, more than {limit / 2**30:.1f} GiB ({_MEMORY_SHARE:.0%} of this machine's memory); "
            "use fewer samples, a shorter t_end or smaller batches"
        )


def check_input(params: Params) -> None:
    """ValueError when a design (lane) has no load at all: E_NES = E_d / W_in is then
    undefined. Traced values are not checked (those lanes get the NO_INPUT bit)."""
    amps = [params.A1, params.A2]
    if any(isinstance(a, jax.core.Tracer) for a in amps):
        return
    none = (np.asarray(amps[0], float) == 0) & (np.asarray(amps[1], float) == 0)
    if np.any(none):
        where = "" if np.ndim(none) == 0 else f" at {int(np.count_nonzero(none))} of {none.size} design(s)"
        raise ValueError(f"parameters 'A1' and 'A2' are both 0{where}: no load, no input energy, so "
                         "E_NES = E_d / W_in is undefined; give at least one non-zero shock amplitude")


def prepare(
    params: Params,
    *,
    t_end: float = 20.0,
    n_modes: int = 7,
    rtol: float = DEFAULT_RTOL,
    dt: float | None = None,
    dt0: float | None = None,
    dt_min: float = 1e-9,
    dt_max: float = 0.05,
    max_steps: int | None = None,
    n_samples: int | None = None,
    save_every: float | None = None,
    scheme: str = "yoshida4",
    cubic: str = "discrete_gradient",
) -> tuple[Options, Static]:
    """Validate ``simulate``'s options on the host and split them into traced/static.

    Raises:
        TypeError: ``params`` is not a ``Params``.
        ValueError: naming the first invalid parameter or option.
    """
    if not isinstance(params, Params):
        raise TypeError(f"params must be a nesjax.Params, got {type(params).__name__}")
    check_params(params.as_dict())
    for name in ("k1", "k2"):
        val = getattr(params, name)
        if not isinstance(val, jax.core.Tracer) and np.any(np.asarray(val) <= 0):
            raise ValueError(
                f"parameter {name!r} must be > 0 for simulation (a free rigid-body motion "
                f"has no equilibrium to return to), got {val!r}"
            )
    check_input(params)
    t_end = _positive("t_end", t_end)
    rtol = _positive("rtol", rtol)
    if rtol >= 1:
        raise ValueError(f"rtol must be in (0, 1), got {rtol!r}")
    dt = _positive("dt", dt, allow_none=True)
    dt_min = _positive("dt_min", dt_min)
    dt_max = _positive("dt_max", dt_max)
    n_modes = _positive_int("n_modes", n_modes)
    if scheme not in SCHEMES:
        raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")
    if cubic not in CUBIC_FORMS:
        raise ValueError(f"cubic must be one of {CUBIC_FORMS}, got {cubic!r}")
    if dt_min >= dt_max:
        raise ValueError(f"dt_min ({dt_min}) must be < dt_max ({dt_max})")
    if n_samples is not None and save_every is not None:
        raise ValueError("give n_samples or save_every, not both")
    if save_every is not None:
        save_every = _positive("save_every", save_every)
        n_samples = int(round(t_end / save_every)) + 1
        if not math.isclose((n_samples - 1) * save_every, t_end, rel_tol=1e-9):
            raise ValueError(f"save_every ({save_every}) must divide t_end ({t_end})")
    n_samples = 0 if n_samples is None else _positive_int("n_samples", n_samples, minimum=2)
    if n_samples:
        check_sample_memory(n_samples, batch_size(params), n_modes + N_RIGID)
    adaptive = dt is None
    if max_steps is None:
        max_steps = 2_000_000 if adaptive else int(math.ceil(t_end / dt)) + 8
    max_steps = _positive_int("max_steps", max_steps)
    if adaptive:
        h0 = 1e-4 if dt0 is None else _positive("dt0", dt0)
        h0 = min(max(h0, dt_min), dt_max)
    else:
        h0 = dt
    opts = Options(
        t_end=t_end, rtol=rtol, dt=h0, dt_min=dt_min, dt_max=dt_max, max_steps=max_steps
    )
    supports = [getattr(params, name) for name in ("k1", "k2", "c1", "c2")]
    concrete = not any(isinstance(v, jax.core.Tracer) for v in supports)
    pairs = concrete and underdamped(*supports, n_modes)
    return opts, Static(n_modes, scheme, cubic, adaptive, n_samples, pairs)


def coarse_options(opts: Options, static: Static) -> Options:
    """Options of the companion run behind an error estimate: rtol x ``COARSE_FACTOR``
    and dt_max x the step growth that rtol change allows (so that a run pinned at
    dt_max is still compared with a coarser one), or twice the fixed dt."""
    if static.adaptive:
        grow = COARSE_FACTOR ** (1.0 / RATIO_ORDER)
        return opts._replace(rtol=opts.rtol * COARSE_FACTOR, dt_max=opts.dt_max * grow)
    dt = 2.0 * opts.dt
    return opts._replace(dt=dt, max_steps=int(math.ceil(opts.t_end / dt)) + 8)


def with_estimate(fine: Solution, coarse: Solution, accuracy: float) -> Solution:
    """``fine`` with its error estimate |E_NES(fine) - E_NES(coarse)| and the
    INACCURATE bit where that exceeds ``accuracy`` (or cannot be computed)."""
    leaves = (fine.e_nes, coarse.e_nes, fine.status)
    xp = jnp if any(isinstance(a, jax.core.Tracer) for a in leaves) else np  # no eager device ops
    e_fine, e_coarse, status = (xp.asarray(a) for a in leaves)
    err = xp.abs(e_fine - e_coarse)
    failed = (status & FAILED) != 0
    bad = ~failed & ((err > accuracy) | ~xp.isfinite(err))
    status = status | xp.where(bad, INACCURATE, 0).astype(status.dtype)
    return dataclasses.replace(fine, error_estimate=err, status=status)


def simulate(
    params: Params | None = None,
    *,
    t_end: float = 20.0,
    n_modes: int = 7,
    rtol: float = DEFAULT_RTOL,
    dt: float | None = None,
    dt0: float | None = None,
    dt_min: float = 1e-9,
    dt_max: float = 0.05,
    max_steps: int | None = None,
    n_samples: int | None = None,
    save_every: float | None = None,
    scheme: str = "yoshida4",
    cubic: str = "discrete_gradient",
    estimate: bool = False,
    accuracy: float = DEFAULT_ACCURACY,
) -> Solution:
    """Integrate the beam-NES system from rest under the two half-sine shocks.

    Fields of ``params`` may be arrays (a batch of designs, broadcast together): the
    runs then advance together in one compiled loop and every field of the
    ``Solution`` gets that batch shape.

    Args:
        params: the non-dimensional parameters (default: the paper's design).
        t_end: final time.
        n_modes: number of elastic free-free modes N.
        rtol: controller tolerance: each step's local error measure, per unit of
            input energy, is kept below rtol sqrt(dt). Must be in (0, 1).
        dt: a fixed step size instead of the adaptive controller.
        dt0, dt_min, dt_max: first, smallest and largest adaptive step.
        max_steps: limit on accepted + rejected steps (default 2e6 adaptive).
        n_samples: number of uniformly spaced output samples on [0, t_end]
            (interpolated inside steps); or ``save_every``: their spacing.
        scheme: "yoshida4" (4th-order composition of trapezoidal steps, default)
            or "newmark" (plain trapezoidal steps).
        cubic: "discrete_gradient" (exact discrete energy balance, default) or
            "textbook" (the cubic force averaged over the step's ends).
        estimate: also run a coarser companion (rtol x 4, or dt x 2) and report
            ``error_estimate`` = |difference of E_NES|, an estimate of the E_NES
            error in E_NES units; costs about 60 % of another run.
        accuracy: with ``estimate``, runs whose estimate exceeds it get INACCURATE.

    Returns:
        A ``Solution``; failures are reported in ``status`` (``raise_if_failed()``
        raises on the host).

    Raises:
        TypeError: ``params`` is not a ``Params``.
        ValueError: an invalid parameter or option (named in the message).
    """
    params = Params() if params is None else params
    opts, static = prepare(
        params, t_end=t_end, n_modes=n_modes, rtol=rtol, dt=dt, dt0=dt0, dt_min=dt_min, dt_max=dt_max,
        max_steps=max_steps, n_samples=n_samples, save_every=save_every, scheme=scheme, cubic=cubic,
    )  # fmt: skip
    accuracy = _positive("accuracy", accuracy)
    flat, shape = flatten_lanes(params)
    traced = any(isinstance(v, jax.core.Tracer) for v in flat.as_dict().values())
    solve = _differentiable_solve if traced else _solve_lanes
    sol = solve(flat, opts, static)
    if estimate:  # same static options: the compiled program is reused
        sol = with_estimate(sol, solve(flat, coarse_options(opts, static), static), accuracy)
    return unflatten_lanes(sol, shape)


@functools.partial(jax.custom_jvp, nondiff_argnums=(1, 2))
def _differentiable_solve(flat: Params, opts: Options, static: Static) -> Solution:
    """``_solve_lanes`` that ``jax.grad`` and ``jax.vjp`` can go through.

    Reverse mode cannot differentiate a ``while_loop``; this rule computes the
    Jacobian of every output with respect to all 12 parameters by forward mode
    (12 stacked tangents through the loop, dt held fixed) and returns J @ tangent,
    which is linear in the tangent, so JAX can transpose it. ``e_nes_and_grad``
    computes only the gradient asked for, several times faster.
    """
    return _solve_lanes(flat, opts, static)


@_differentiable_solve.defjvp
def _differentiable_solve_jvp(opts, static, primals, tangents):
    (flat,), (d_flat,) = primals, tangents
    sol, jac = _solve_jacobian(flat, opts, static)
    d_leaves = jax.tree_util.tree_leaves(d_flat)  # 12 of shape (lanes,)

    def push(out, j):
        if not jnp.issubdtype(out.dtype, jnp.floating):
            return np.zeros(out.shape, jax.dtypes.float0)
        extra = (1,) * (out.ndim - 1)
        return sum(j[i] * d.reshape(d.shape + extra) for i, d in enumerate(d_leaves))

    return sol, jax.tree_util.tree_map(push, sol, jac)


@functools.partial(jax.jit, static_argnames=("static",))
def _solve_jacobian(flat: Params, opts: Options, static: Static):
    """The solution and d(every float output)/d(each parameter), stacked first."""
    n = len(PARAM_FIELDS)
    lanes = flat.alpha.shape[0]

    def run(p):
        sol = _solve_lanes(p, opts, static)
        floats = jax.tree_util.tree_map(lambda a: a if jnp.issubdtype(a.dtype, jnp.floating) else jnp.zeros(a.shape), sol)
        return floats, sol

    def push(i):
        tangent = Params.tree_unflatten(None, [jnp.where(i == k, 1.0, 0.0) * jnp.ones(lanes) for k in range(n)])
        _, d_sol, sol = jax.jvp(run, (flat,), (tangent,), has_aux=True)
        return d_sol, sol

    jac, sol = jax.vmap(push, out_axes=(0, None))(jnp.arange(n))
    return sol, jac


def batch_size(params: Params) -> int:
    """Number of designs (lanes) in ``params`` once its fields are broadcast.

    Raises:
        ValueError: the fields' shapes do not broadcast together.
    """
    shapes = {n: np.shape(v) for n, v in params.as_dict().items()}
    try:
        shape = np.broadcast_shapes(*shapes.values())
    except ValueError:
        bad = {n: s for n, s in shapes.items() if s}
        raise ValueError(f"the Params fields' batch shapes do not broadcast together: {bad}") from None
    return int(np.prod(shape))


def lane_bucket(n: int) -> int:
    """Lanes a batch of n designs is run with: 1, then powers of two up to 256, then
    multiples of 256. Padding (copies of the last design) costs a little arithmetic;
    every distinct lane count is a compile of its own (seconds)."""
    if n <= 1:
        return 1
    if n <= 256:
        return 1 << (n - 1).bit_length()
    return 256 * math.ceil(n / 256)


def flatten_lanes(params: Params) -> tuple[Params, tuple[int, ...]]:
    """Broadcast every field to the batch shape and flatten it to lanes (a scalar
    design is one lane), padded to ``lane_bucket`` lanes when the values are concrete;
    returns (flat params, batch shape)."""
    shape = np.broadcast_shapes(*(np.shape(v) for v in params.as_dict().values()))
    values = list(params.as_dict().values())
    traced = any(isinstance(v, jax.core.Tracer) for v in values)
    n = int(np.prod(shape))
    pad = 0 if traced else lane_bucket(n) - n

    def flat(v):  # host values stay NumPy (no eager device ops: each compiles in a new process)
        if isinstance(v, jax.core.Tracer):
            return jnp.broadcast_to(jnp.asarray(v, jnp.float64), shape).reshape(-1)
        a = np.broadcast_to(np.asarray(v, np.float64), shape).reshape(-1)
        return np.concatenate([a, np.repeat(a[-1:], pad)]) if pad else a

    return Params.tree_unflatten(None, [flat(v) for v in values]), shape


def unflatten_lanes(tree, shape: tuple[int, ...]):
    """Undo ``flatten_lanes`` on every leaf of a result (lanes first; padding lanes
    dropped). Concrete results come back as NumPy arrays: reshaping on the device would
    compile one small program per leaf and shape in every new process."""
    n = int(np.prod(shape))

    def back(a):
        if isinstance(a, jax.core.Tracer):
            return a[:n].reshape(shape + a.shape[1:])
        return np.asarray(a)[:n].reshape(shape + a.shape[1:])

    return jax.tree_util.tree_map(back, tree)
