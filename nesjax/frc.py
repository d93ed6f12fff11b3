"""Forced response: frequency-response curves (FRC) with stability and bifurcations,
and brute-force frequency sweeps that find strongly modulated responses (SMR).

**The periodic orbits.** A system whose loads are one ``Harmonic`` (force
``amplitude sin(omega t + phase)`` at a point, acting for the whole run) has, at each
omega, periodic responses of period T = 2 pi / omega. ``response_curve`` finds them
by shooting: the state x0 = (q0, v0) at t = 0 such that the flow over one period
returns to it, phi_T(x0) = x0, and continues the solutions in omega by
pseudo-arclength through folds. The flow is a classical 4th-order Runge-Kutta
integration of M q'' + C q' + K q + f_cubic(q) = b F(t) over a fixed number of
steps per period (doubled until the orbit computed with twice as many steps agrees
to ``n_tol``); its Jacobian, the monodromy matrix d phi_T / d x0, comes from
``jax.jacfwd`` through the steps, and its eigenvalues are the Floquet multipliers:
the orbit is stable when all lie inside the unit circle.

**Harmonic balance.** ``method="hb"`` computes the same curve from Fourier series
(``nesjax.hb``: AFT, Hill's stability, the harmonics chosen by a truncation estimate),
with the same continuation, Dataset and events; ``peak_map`` maps the peak over a
band on a parameter grid (``nesjax.peak_map``).

**Events.** Along the branch, a real multiplier crossing +1 is a fold (omega turns
back), one crossing -1 a period doubling (PD), a complex pair leaving the unit circle
a Neimark-Sacker (NS) point, where the periodic response loses stability to a
quasi-periodic or strongly modulated one. Each is located by bisection in arclength
on its test function (the omega component of the tangent; det(monodromy + I); the
largest modulus of a complex pair minus 1).

**Sweeps.** ``sweep`` integrates at each omega of a list, each run starting from the
last one's final state (as a slowly swept experiment), discards the transient
periods, and classifies the steady response by the modulation depth of its
amplitude envelope (the analysis layer's Hilbert amplitude): periodic, or modulated
(a strongly modulated response when the NES works in relaxation cycles).

**Gradients.** ``amplitude`` is differentiable with respect to any leaf of the
system through the implicit-function theorem on the shooting equations (one Newton
step with the Jacobian held fixed reproduces the exact derivative), and the peak of
a branch moves with its amplitude at fixed omega (d amplitude / d omega = 0 there).
"""

from __future__ import annotations

import functools
import sys
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nesjax import checks, shooting
from nesjax.continuation import (
    Corrected,
    StepRule,
    continue_branch,
    locate_events,
)
from nesjax.continuation import null_tangent as _tangent
from nesjax.forced import ForcedBranch, OrbitPoint, check_forced, output_names
from nesjax.forced import harmonic_index as _harmonic_index
from nesjax.forced import linear_start as _linear_start
from nesjax.forced import on_host as _on_host
from nesjax.hb import check_harmonics, harmonic_curve, peak_point
from nesjax.hb import peak_amplitude as hb_peak_amplitude
from nesjax.peak_map import peak_map
from nesjax.physics import System, check_range

__all__ = ["response_curve", "peak_map", "events", "sweep", "amplitude", "peak", "Peak", "peak_amplitude", "save_curve", "output_names",
           "check_forced",
           "STEPS_PER_PERIOD"]

STEPS_PER_PERIOD = 128  # RK4 steps per period to start with (doubled where the orbit asks)
MAX_STEPS_PER_PERIOD = 8192
EVENT_KINDS = ("fold", "PD", "NS")
MIN_MAX_POINTS = 200  # the default max_points of a coarse curve (small n_points)
MAX_POINTS = 100_000  # n_points beyond this would take days: refused


def response_curve(
    system: System,
    omega=(0.5, 2.0),
    *,
    n_points: int = 100,
    max_points: int | None = None,
    steps_per_period: int = STEPS_PER_PERIOD,
    n_tol: float | None = None,
    progress: bool = False,
    client=None,
    method: str = "shooting",
    harmonics: int | str | None = None,
):
    """The frequency-response curve: periodic orbits continued in omega through folds,
    with their Floquet multipliers, stability and the events on the branch, by
    shooting (RK4 over one period, monodromy by forward differentiation) or by
    harmonic balance (``method="hb"``: Fourier coefficients, forces by AFT, Hill's
    method; ``nesjax.hb``).

    Args:
        system: a ``System`` whose only load is one ``Harmonic`` (its ``omega`` is the
            continuation parameter; ``duration`` must be None); or a list of them,
            for a list of curves (every system checked before any work).
        omega: (low, high) forcing frequencies (angular); the branch starts at low
            from the linear response and ends when it passes high.
        n_points: the resolution: arclength steps start at 2 / n_points (omega
            relative to the range, x0 relative to its size) and adapt to the Newton
            iterations between half and 8 times that; straight stretches get few
            points, resonances and folds more.
        max_points: most points, >= 2 (default 6 x n_points, at least 200).
        steps_per_period: shooting: RK4 steps per period to start with; doubled (up
            to 8192) while an orbit computed with twice as many steps differs by more
            than ``n_tol`` (relative).
        n_tol: the discretization tolerance (default: 1e-8 for shooting; for HB,
            1e-6: the bound on the relative amplitude change that harmonics H + 1 ..
            2H would bring, which ``harmonics="auto"`` keeps below it).
        progress: print a line per point to stderr (a list: a progress bar over the
            curves).
        client: a ``distributed.Client`` or a scheduler address: with a list of
            systems, each curve is a task on that cluster (``nesjax.cluster``).
        method: ``"shooting"`` or ``"hb"`` (harmonic balance).
        harmonics: HB only: the number of harmonics H, or ``"auto"`` (the default:
            start at 3, raise by 2 wherever a point's truncation estimate exceeds
            ``n_tol``; the H of each point is the ``harmonics`` field).

    Returns:
        An ``xarray.Dataset`` along ``point``: ``omega``, ``amplitude`` (point,
        output: max over the period of |displacement| at each structure point, and
        of each NES's stretch), ``e_nes`` (NES damper dissipation / input work over
        one period), ``multiplier_re/_im/_abs`` (point, floquet), ``stable``,
        ``x0`` (point, state: the orbit's state at t = 0), ``newton_iterations``,
        ``residual``, ``steps_per_period`` (shooting) or ``harmonics``,
        ``coefficients`` (point, term, dof) and ``exponent_re/_im`` (HB),
        ``discretization``; the events along ``event`` (``event_kind``,
        ``event_omega``, ``event_amplitude``; see ``events``); attributes
        ``method``, ``stop_reason`` and ``n_unstable``. For a list of systems, the
        list of their curves, in order.

    Raises:
        ValueError: no Harmonic load, two of them, another load, a Harmonic with a
            duration, a reversed or non-positive omega range, bad counts.
    """
    options = (omega, n_points, max_points, steps_per_period, n_tol, method, harmonics)
    if isinstance(system, (list, tuple)):
        return _curves(list(system), client, progress, options)
    if client is not None:
        raise ValueError("client: one curve runs here; pass a list of systems to run the curves on the cluster")
    return _curve(system, *options, progress)


def _curves(systems: list, client, progress, options: tuple) -> list:
    """A list of curves: each system and the options checked first, then the curves
    here (in order) or as tasks on a cluster; ``options``: ``_curve``'s (omega,
    n_points, max_points, steps_per_period, n_tol, method, harmonics)."""
    if not systems:
        raise ValueError("system: an empty list of systems")
    checks.switch("progress", progress)
    for i, s in enumerate(systems):
        if not isinstance(s, System):
            raise TypeError(f"system[{i}]: expected a System, got {type(s).__name__}")
        _harmonic_index(s)
        s.check_stable_rest(f"frc.response_curve: system[{i}]")
    _curve_options(*options)
    from tqdm.auto import tqdm

    bar = tqdm(total=len(systems), desc="frc curves", unit="curve", disable=not progress, file=sys.stderr)
    argsets = ((s, *options, False) for s in systems)
    try:
        if client is None:
            out = []
            for args in argsets:
                out.append(_curve(*args))
                bar.update()
            return out
        from nesjax.cluster import client_for, run_tasks

        with client_for(client) as c:
            return run_tasks(c, _curve, argsets, name="frc", on_result=lambda i, _: bar.update())
    finally:
        bar.close()


METHODS = ("shooting", "hb")
N_TOL = {"shooting": 1e-8, "hb": 1e-6}  # the default discretisation tolerance of each method


def _curve_options(omega, n_points, max_points, steps_per_period, n_tol, method="shooting", harmonics=None):
    """A curve's options, checked (``ValueError`` naming the bad one): ((lo, hi),
    n_points, max_points, steps per period, n_tol, method, harmonics)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if harmonics is not None and method != "hb":
        raise ValueError(f"harmonics: for method='hb' (harmonic balance); method={method!r} takes steps_per_period")
    harmonics = check_harmonics("auto" if harmonics is None else harmonics)
    omega = check_range("omega", omega)
    n_points = checks.count("n_points", n_points, 2, MAX_POINTS)
    max_points = max(6 * n_points, MIN_MAX_POINTS) if max_points is None else \
        checks.count("max_points", max_points, 2, 6 * MAX_POINTS)  # fmt: skip
    n_steps = checks.count("steps_per_period", steps_per_period, 16)
    n_tol = N_TOL[method] if n_tol is None else checks.threshold("n_tol", n_tol, 0.0, 1.0)
    return omega, n_points, max_points, n_steps, n_tol, method, harmonics


def _curve(system: System, omega, n_points, max_points, steps_per_period, n_tol, method, harmonics, progress):
    """One system's curve (``response_curve``)."""
    import xarray as xr

    index = _harmonic_index(system)
    system.check_stable_rest("frc.response_curve")
    (lo, hi), n_points, max_points, n_steps, n_tol, method, harmonics = _curve_options(
        omega, n_points, max_points, steps_per_period, n_tol, method, harmonics)  # fmt: skip
    checks.switch("progress", progress)
    if method == "hb":
        return harmonic_curve(system, index, (lo, hi), n_points, max_points, harmonics, n_tol, progress)
    n = system.n_dof
    x_lin = _linear_start(system, index, lo)
    scale = float(max(np.linalg.norm(x_lin), 1e-300))
    # arclength in (x0 / max(|x0|, scale), omega / span): relative changes of the orbit
    # and of omega weigh alike wherever the amplitude is
    span = hi - lo

    def metric(u):
        return np.concatenate([np.full(2 * n, 1.0 / max(np.linalg.norm(u[:-1]), 1.0)), [1.0 / span]])

    first = _first_orbit(system, index, x_lin, lo, scale, max(n_steps, shooting.stable_steps(system, lo)), n_tol, metric)
    curve, stop_reason = _continue(system, index, first, scale, n_tol, (lo, hi), 2.0 / n_points, max_points,
                                   metric, progress)  # fmt: skip
    found = locate_events(curve, curve.points, EVENT_KINDS)
    return _dataset(xr, system, index, curve.points, scale, found, stop_reason, (lo, hi))


def _first_orbit(system, index, x_lin, lo: float, scale: float, n_steps: int, n_tol: float, metric) -> OrbitPoint:
    """The orbit at the lowest omega, corrected from the linear response, with as many
    steps per period as its discretisation error asks.

    Raises:
        ValueError: it does not converge (the range starts where the response is far
            from linear).
    """
    u = np.concatenate([x_lin / scale, [lo]])
    while True:
        u, it, res, J = shooting.correct(system, index, u, scale, n_steps, fixed_omega=True)
        if not np.isfinite(res) or res > 1e-8:
            raise ValueError(f"the first orbit (omega {lo:g}) did not converge from the linear response "
                             f"(residual {res:.2g}); start the range where the response is nearly linear")
        disc = _discretization(system, index, u, scale, n_steps)
        if disc <= n_tol or n_steps >= MAX_STEPS_PER_PERIOD:
            return OrbitPoint(u, J, shooting.unit(_tangent(J), metric(u)), it, res, n_steps, disc)
        n_steps *= 2


def _continue(system, index, first: OrbitPoint, scale: float, n_tol: float, omega_range, ds0: float, max_points: int,
              metric, progress: bool) -> tuple[_Curve, str]:  # fmt: skip
    """Pseudo-arclength continuation (``nesjax.continuation``) from ``first`` until omega
    leaves the range, the corrector fails at the smallest step or ``max_points``:
    (the branch with its points, why it stopped). A point whose discretisation error exceeds ``n_tol`` is
    predicted again with twice the steps per period."""
    curve = _Curve(system, index, first, scale, n_tol, omega_range, metric, progress)
    why = continue_branch(curve, first.u, first.tangent, first.n_steps, StepRule(ds0=ds0, ds_max=8 * ds0),
                          max_points)  # fmt: skip
    return curve, why


class _Curve(ForcedBranch):
    """A forced-response curve for ``continue_branch``: u = (x0 / scale, omega), the
    arclength measured in ``metric`` (relative changes of the orbit and of omega)."""

    max_steps = MAX_STEPS_PER_PERIOD

    def __init__(self, system, index, first: OrbitPoint, scale, n_tol, omega_range, metric, progress):
        self.system, self.index, self.scale, self.n_tol = system, index, scale, n_tol
        self.lo, self.hi = omega_range
        self.metric, self.progress = metric, progress
        self.points = [first]

    def correct(self, start, last, tangent, u_pred, n_steps) -> Corrected:
        m = self.metric(last)
        return Corrected(*shooting.correct(self.system, self.index, start, self.scale, n_steps, tangent=tangent * m * m,
                                   u_pred=u_pred, chord=True))  # fmt: skip

    def converged(self, c: Corrected) -> bool:
        return super().converged(c) and c.u[-1] > 0

    def discretization(self, u, n_steps) -> float:
        return _discretization(self.system, self.index, u, self.scale, n_steps)

    def land(self, last, c: Corrected, n_steps) -> Corrected | None:
        if c.u[-1] > self.hi > last[-1]:  # past the end: land on it (omega fixed at hi)
            landed = _land(self.system, self.index, last, c.u, self.hi, self.scale, n_steps)
            if landed is not None:
                return Corrected(*landed)
        return None

    def tangent(self, c: Corrected, previous, last) -> np.ndarray:
        m = self.metric(last)
        return shooting.unit(_tangent(c.J, previous * m * m), self.metric(c.u))

    def record(self, c: Corrected, tangent, n_steps, disc) -> None:
        self.points.append(OrbitPoint(c.u, c.J, tangent, c.iterations, c.residual, n_steps, disc))
        if self.progress:
            print(f"point {len(self.points):4d}: omega {c.u[-1]:.6g}, {c.iterations} iterations, {n_steps} "
                  "steps/period", file=sys.stderr, flush=True)  # fmt: skip

    def test_functions(self, u, J, tangent) -> dict[str, float]:
        return shooting.test_functions(J, tangent)

    def arclength(self, last, tangent, u) -> float:
        m = self.metric(last)
        return float((tangent * m * m) @ (u - last))


def _land(system, index, u0, u1, omega, scale, n_steps):
    """The orbit at exactly ``omega``, between the points u0 and u1 that bracket it:
    (u, iterations, residual, Jacobian), or None when it does not converge."""
    s = (omega - u0[-1]) / (u1[-1] - u0[-1])
    guess = u0 + s * (u1 - u0)
    guess[-1] = omega
    u, it, res, J = shooting.correct(system, index, guess, scale, n_steps, fixed_omega=True)
    return (u, it, res, J) if np.isfinite(res) and res <= 1e-10 else None


def _period_map_impl(system, index, x0, omega, n_steps):
    return shooting.flow(system, shooting.forced(system, index), x0, omega, n_steps)[0]


_period_map = jax.jit(_period_map_impl, static_argnames=("index",))


def _discretization(system, index, u, scale, n_steps) -> float:
    """Relative difference of the period map with 2 n_steps against the periodic x0."""
    x0 = u[:-1] * scale
    x1 = _period_map(system, index, jnp.asarray(x0), float(u[-1]), 2 * n_steps)
    return float(np.linalg.norm(np.asarray(x1) - x0) / max(np.linalg.norm(x0), 1e-300))


def _dataset(xr, system, index, points, scale, found, stop_reason, omega_range):
    n = system.n_dof
    names = output_names(system)
    amp, e_nes, mult = [], [], []
    for p in points:
        a, e = _orbit_measures(system, index, p.u, scale, p.n_steps)
        amp.append(a)
        e_nes.append(e)
        mult.append(shooting.multipliers(p.J))
    mult = np.array(mult)
    stable = np.all(np.abs(mult) < 1.0 + 1e-9, axis=1)
    ev_amp = [_orbit_measures(system, index, ev["u"], scale, ev["n_steps"])[0] for ev in found]
    state_names = [f"q:{d}" for d in system.dof_names] + [f"v:{d}" for d in system.dof_names]
    data = {
        "omega": ("point", np.array([p.u[-1] for p in points])),
        "amplitude": (("point", "output"), np.array(amp)),
        "e_nes": ("point", np.array(e_nes)),
        "multiplier_re": (("point", "floquet"), mult.real), "multiplier_im": (("point", "floquet"), mult.imag),
        "multiplier_abs": (("point", "floquet"), np.abs(mult)),
        "stable": ("point", stable),
        "x0": (("point", "state"), np.array([p.u[:-1] * scale for p in points])),
        "newton_iterations": ("point", np.array([p.iterations for p in points], np.int32)),
        "residual": ("point", np.array([p.residual for p in points])),
        "steps_per_period": ("point", np.array([p.n_steps for p in points], np.int32)),
        "discretization": ("point", np.array([p.discretization for p in points])),
        "event_kind": ("event", np.array([ev["kind"] for ev in found], dtype=object).astype(str)
                       if found else np.array([], dtype="<U4")),
        "event_omega": ("event", np.array([ev["u"][-1] for ev in found], float)),
        "event_amplitude": (("event", "output"), np.array(ev_amp).reshape(len(found), len(names))),
    }  # fmt: skip
    ds = xr.Dataset(data, coords={"point": np.arange(len(points)), "output": list(names), "state": state_names,
                                  "event": np.arange(len(found))})  # fmt: skip
    ds = ds.set_coords("omega")
    ds.attrs.update(stop_reason=stop_reason, n_unstable=int(np.count_nonzero(~stable)), omega_low=omega_range[0],
                    omega_high=omega_range[1], n_dof=n, method="shooting",
                    method_detail="shooting (RK4), pseudo-arclength")  # fmt: skip
    meta = {"amplitude": "max over the period of |displacement| (structure points) or |stretch| (NES)",
            "e_nes": "NES damper dissipation / input work over one period",
            "stable": "all Floquet multipliers inside the unit circle",
            "discretization": "relative change of the period map with twice the steps"}  # fmt: skip
    for k, v in meta.items():
        ds[k].attrs["long_name"] = v
    return ds


def _orbit_measures(system, index, u, scale, n_steps):
    x0 = u[:-1] * scale
    _, e_d, w_in, states, out = shooting.orbit(system, index, jnp.asarray(x0), float(u[-1]), n_steps)
    amp = shooting.orbit_peak(np.asarray(states), np.asarray(out), system.n_dof, float(u[-1]), n_steps)
    w = float(w_in)
    return amp, (float(e_d) / w if w > 0 else np.nan)


def events(curve):
    """The events of a response curve: a Dataset along ``event`` with ``kind``
    ("fold", "PD", "NS"), ``omega`` and ``amplitude`` (event, output).

    Args:
        curve: a ``response_curve`` result.

    Returns:
        An ``xarray.Dataset``.
    """
    import xarray as xr

    _check_curve("curve", curve)
    return xr.Dataset({"kind": curve["event_kind"], "omega": curve["event_omega"],
                       "amplitude": curve["event_amplitude"]})  # fmt: skip


def _check_curve(name: str, curve):
    """A ``response_curve`` Dataset (TypeError / ValueError naming ``name`` otherwise)."""
    return checks.dataset(name, curve, ("omega", "amplitude", "x0", "event_kind", "event_omega", "event_amplitude"),
                          "nesjax.frc.response_curve",
                          dims={"omega": ("point",), "amplitude": ("point", "output"), "x0": ("point", "state"),
                                "event_kind": ("event",), "event_omega": ("event",),
                                "event_amplitude": ("event", "output")})  # fmt: skip


def save_curve(curve, path):
    """Write a response curve to NetCDF (``.nc``), atomically; event kinds become a
    char variable and ``stable`` 0/1 (NetCDF3 has no strings or booleans).

    Args:
        curve: a ``response_curve`` result.
        path: the ``.nc`` file.

    Returns:
        The path written.
    """
    from nesjax.io import save_dataset

    _check_curve("curve", curve)
    out = curve.assign(stable=curve["stable"].astype("i1"),
                       event_kind=curve["event_kind"].astype("S4"))  # fmt: skip
    return save_dataset(out, path)


# -- sweeps -----------------------------------------------------------------------------------


def _sweep_impl(system, index, omegas, x_start, n_transient: int, n_measure: int, n_steps: int):
    """One compiled program for a whole sweep: at each omega, n_transient periods from
    the last state, then n_measure periods sampled at every step."""
    f = shooting.forced(system, index)

    def one(x, omega):
        def period(x, _):
            x1, _, _, states = shooting.flow(system, f, x, omega, n_steps, record=True)
            return x1, states[:-1]

        x, _ = jax.lax.scan(lambda x, _: (shooting.flow(system, f, x, omega, n_steps)[0], None), x, None, length=n_transient)
        x, states = jax.lax.scan(period, x, None, length=n_measure)
        states = states.reshape(-1, states.shape[-1])
        n = system.n_dof
        return x, (states[:, :n] @ f.out.T, states[:, n:] @ f.out.T)

    _, (w, dw) = jax.lax.scan(one, x_start, omegas)
    return w, dw  # (n_omega, samples, n_out) each


_sweep_program = jax.jit(_sweep_impl, static_argnames=("index", "n_transient", "n_measure", "n_steps"))


def sweep(
    system: System,
    omega,
    *,
    direction: str = "up",
    n_transient: int = 200,
    n_measure: int = 100,
    steps_per_period: int = 64,
    modulation_threshold: float = 0.05,
):
    """A brute-force frequency sweep: at each omega the response after transients,
    each run starting from the last one's final state.

    Args:
        system: a ``System`` whose only load is one ``Harmonic``.
        omega: the forcing frequencies (1-D, increasing); the sweep runs through them
            upwards, or downwards with ``direction="down"``.
        direction: "up" or "down".
        n_transient: periods discarded at each omega.
        n_measure: periods measured after them.
        steps_per_period: RK4 steps per period (at least what keeps RK4 stable on
            the structure's fastest mode).
        modulation_threshold: the envelope's relative modulation depth above which a
            response is "modulated".

    Returns:
        An ``xarray.Dataset`` along ``omega`` (in the order run): ``amplitude``
        (omega, output: max |displacement| over the measured periods),
        ``envelope_min``, ``envelope_max`` (of the first output's Hilbert
        amplitude), ``modulation_depth`` ((max - min) / (max + min)),
        ``slow_period`` (the envelope's dominant period; NaN when periodic) and
        ``regime`` ("periodic" or "modulated").

    Raises:
        ValueError: bad system, omega list, direction or counts.
    """
    import xarray as xr

    from nesjax.analysis import hilbert

    index = _harmonic_index(system)
    om = shooting.frequencies("omega", omega)
    if om.size > 1 and np.any(np.diff(om) <= 0):
        raise ValueError("omega must be increasing (give direction='down' to sweep downwards)")
    if direction not in ("up", "down"):
        raise ValueError(f"direction must be 'up' or 'down', got {direction!r}")
    n_transient = checks.count("n_transient", n_transient, 1)
    n_measure = checks.count("n_measure", n_measure, 4)
    # the depth (max - min) / (max + min) of a positive envelope lies in [0, 1]
    modulation_threshold = checks.threshold("modulation_threshold", modulation_threshold, 0.0, 1.0)
    n_steps = max(checks.count("steps_per_period", steps_per_period, 16), shooting.stable_steps(system, float(om.min())))
    run = om if direction == "up" else om[::-1]
    x_start = _linear_start(system, index, float(run[0]))
    w, dw = (np.asarray(a) for a in _sweep_program(system, index, jnp.asarray(run), jnp.asarray(x_start),
                                                    n_transient, n_measure, n_steps))  # fmt: skip
    names = output_names(system)
    amp = np.empty((run.size, len(names)))
    for i, om_i in enumerate(run):  # the sampled maximum, refined by the cubic through (w, w')
        h = 2 * np.pi / om_i / n_steps
        for j in range(len(names)):
            k = int(np.argmax(np.abs(w[i, 1:-1, j]))) + 1
            amp[i, j] = float(_refined_peak(w[i, :, j], dw[i, :, j], k, h))
    env_min, env_max, depth, slow = (np.empty(run.size) for _ in range(4))
    for i, om_i in enumerate(run):
        dt = 2 * np.pi / om_i / n_steps
        env = hilbert(w[i, :, :1], dt).amplitude[:, 0]
        trim = max(2 * n_steps, env.size // 20)  # Hilbert end effects
        env = env[trim:-trim]
        env_min[i], env_max[i] = env.min(), env.max()
        depth[i] = (env_max[i] - env_min[i]) / max(env_max[i] + env_min[i], 1e-300)
        slow[i] = _dominant_period(env, dt) if depth[i] > modulation_threshold else np.nan
    regime = np.where(depth > modulation_threshold, "modulated", "periodic")
    ds = xr.Dataset({"amplitude": (("omega", "output"), amp), "envelope_min": ("omega", env_min),
                     "envelope_max": ("omega", env_max), "modulation_depth": ("omega", depth),
                     "slow_period": ("omega", slow), "regime": ("omega", regime)},
                    coords={"omega": run, "output": list(names)})  # fmt: skip
    ds.attrs.update(direction=direction, n_transient=n_transient, n_measure=n_measure, steps_per_period=n_steps,
                    modulation_threshold=modulation_threshold, envelope_of=names[0])  # fmt: skip
    return ds


def _dominant_period(env: np.ndarray, dt: float) -> float:
    x = env - env.mean()
    spec = np.abs(np.fft.rfft(x * np.hanning(x.size)))
    spec[0] = 0.0
    k = int(np.argmax(spec))
    return float(x.size * dt / k) if k > 0 else np.nan


# -- differentiable amplitudes ----------------------------------------------------------------


def _solve_orbit(system, index, omega, x_guess, n_steps):
    """Newton at fixed omega on the host: the periodic x0 (concrete)."""
    scale = float(max(np.linalg.norm(x_guess), 1e-300))
    u = np.concatenate([np.asarray(x_guess) / scale, [omega]])
    u, it, res, J = shooting.correct(system, index, u, scale, n_steps, fixed_omega=True, max_iter=30)
    if not (np.isfinite(res) and res <= 1e-9):
        raise RuntimeError(f"the periodic orbit at omega {omega:g} did not converge (residual {res:.2g})")
    return u[:-1] * scale, J[:, :-1]  # d(phi - x)/d(x / scale) / scale = d phi / dx - I


def amplitude(system: System, omega: float, output: str | None = None, *, x0=None,
              steps_per_period: int = 512):  # fmt: skip
    """The periodic response's amplitude (max over the period of |displacement|) at
    one output and forcing frequency, differentiable with respect to the system's
    leaves: ``jax.grad(lambda c: amplitude(make_system(c), omega))``.

    The orbit is found by Newton from ``x0`` (default: the linear response) on the
    host (a callback with the leaves' values); its dependence on the leaves enters
    through one Newton step with the Jacobian held fixed, which carries the
    implicit-function derivative exactly.

    Args:
        system: a ``System`` with one ``Harmonic`` load (its leaves may be traced).
        omega: the forcing frequency (a number).
        output: an output name (default: the first, the structure's first point).
        x0: a starting guess of the orbit's state at t = 0 (e.g. a curve's ``x0``).
        steps_per_period: RK4 steps per period.

    Returns:
        A scalar (a JAX value).

    Raises:
        ValueError: bad system or output name.
        RuntimeError: the orbit did not converge from ``x0``.
    """
    index = _harmonic_index(system)
    j = _output_index(system, output)
    n_steps = checks.count("steps_per_period", steps_per_period, 16)
    omega = checks.positive("omega", omega)
    if x0 is not None:
        x0 = _state_guess("x0", x0, 2 * system.n_dof)
    return _amplitude(system, index, jnp.asarray(float(omega)), j, None if x0 is None else np.asarray(x0, float),
                      n_steps)  # fmt: skip


def _state_guess(name: str, x0, size: int) -> np.ndarray:
    try:
        x = np.asarray(x0, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a state vector of {size} numbers, got {x0!r}") from None
    if x.shape != (size,) or not np.all(np.isfinite(x)):
        raise ValueError(f"{name} must be a finite state vector of shape ({size},), got shape {x.shape}")
    return x


def _output_index(system: System, output) -> int:
    names = output_names(system)
    if output is not None and output not in names:
        raise ValueError(f"output must be one of {names}, got {output!r}")
    return 0 if output is None else names.index(output)


def _amplitude(system, index, omega, j, guess, n_steps):
    """``amplitude`` with omega a (constant) JAX scalar."""
    leaves, treedef = jax.tree_util.tree_flatten(system)
    n2 = 2 * system.n_dof

    def host(om, *values):
        concrete = jax.tree_util.tree_unflatten(treedef, [np.asarray(v) for v in values])
        om = float(om)
        start = _linear_start(concrete, index, om) if guess is None else guess
        x, A = _solve_orbit(concrete, index, om, start, n_steps)
        return np.asarray(x, np.float64), np.asarray(A, np.float64)

    shapes = (jax.ShapeDtypeStruct((n2,), jnp.float64), jax.ShapeDtypeStruct((n2, n2), jnp.float64))
    omega = jax.lax.stop_gradient(omega)
    x_star, A = _on_host(host, shapes, omega, *[jax.lax.stop_gradient(jnp.asarray(v)) for v in leaves])
    return _peak_of_orbit(system, omega, x_star, A, index=index, j=j, n_steps=int(n_steps))


@functools.partial(jax.jit, static_argnames=("index", "j", "n_steps"))
def _peak_of_orbit(system, omega, x_star, A, *, index: int, j: int, n_steps: int):
    """The differentiable part of ``amplitude`` (compiled, not dispatched op by op):
    one Newton step from the host's orbit with its Jacobian held fixed (the
    implicit-function derivative), then the refined peak of output j."""
    f = shooting.forced(system, index)
    x1, _, _, _ = shooting.flow(system, f, x_star, omega, n_steps)
    # one Newton step of phi(x) - x = 0 with A = d phi / dx - I held fixed
    x = x_star - jnp.linalg.solve(A, x1 - x_star)
    _, _, _, states = shooting.flow(system, f, x, omega, n_steps, record=True)
    n = system.n_dof
    w, dw = states[:, :n] @ f.out[j], states[:, n:] @ f.out[j]
    return _refined_peak(w, dw, jnp.argmax(jnp.abs(jax.lax.stop_gradient(w[:-1]))), 2 * jnp.pi / omega / n_steps)


def _refined_peak(w, dw, k: int, h: float):
    """|w| at its sampled maximum k, refined by the cubic through (w, w') of the two
    neighbouring intervals, at the point where the cubic's slope vanishes."""
    m = w.shape[0] - 1
    best = jnp.abs(w[k])
    for a in ((k - 1) % m, k % m):
        b = a + 1
        w0, w1, d0, d1 = w[a], w[b], h * dw[a], h * dw[b]
        # p(s) = w0 + d0 s + c2 s^2 + c3 s^3 on [0, 1]
        c2 = 3 * (w1 - w0) - 2 * d0 - d1
        c3 = 2 * (w0 - w1) + d0 + d1
        # p'(s) = d0 + 2 c2 s + 3 c3 s^2 = 0
        disc = jnp.maximum(c2**2 - 3 * c3 * d0, 0.0)
        for sign in (1.0, -1.0):
            s = jnp.where(jnp.abs(c3) > 1e-300, (-c2 + sign * jnp.sqrt(disc)) / (3 * jnp.where(c3 == 0, 1.0, c3)),
                          -d0 / jnp.where(c2 == 0, 1.0, 2 * c2))  # fmt: skip
            ok = (s > 0) & (s < 1)
            s = jnp.clip(s, 0.0, 1.0)
            val = jnp.abs(w0 + d0 * s + c2 * s**2 + c3 * s**3)
            best = jnp.where(ok & (val > best), val, best)
    return best


class Peak(NamedTuple):
    """A response curve's largest amplitude at one output: where (``omega``), how
    large, and how it was found: ``"refined"`` (the maximum along the branch between
    the curve's points, by Brent's method in arclength: it holds at folds too, where
    the amplitude has no smooth maximum in omega), ``"end"`` (at an end of the
    curve) or ``"point"`` (the largest computed point: the refining orbits did not
    converge)."""

    omega: float
    amplitude: float
    how: str


def peak(system: System, curve, output: str | None = None) -> Peak:
    """The largest amplitude of a response curve at one output, refined between the
    curve's points along the branch (plain floats; ``peak_amplitude`` is its
    differentiable twin, for smooth peaks).

    Args:
        system: the curve's system (concrete).
        curve: its ``response_curve``.
        output: an output name (default: the first).

    Returns:
        A ``Peak``.
    """
    from scipy.optimize import minimize_scalar

    index = _harmonic_index(system)
    j = _output_index(system, output)
    checks.concrete("peak", system)
    _check_curve("curve", curve)
    if _is_hb(system, curve):
        omega, a, how = peak_point(system, index, curve, j)[:3]
        return Peak(omega, a, how)
    amp = curve["amplitude"].values[:, j]
    om = curve["omega"].values
    i = int(np.argmax(amp))
    if i == 0 or i == amp.size - 1:
        return Peak(float(om[i]), float(amp[i]), "end")
    x0 = curve["x0"].values
    n_steps = int(curve["steps_per_period"].values[i]) if "steps_per_period" in curve else STEPS_PER_PERIOD
    scale = float(max(np.linalg.norm(x0[i]), 1e-300))
    u_a, u_b = (np.concatenate([x0[k] / scale, [om[k]]]) for k in (i - 1, i + 1))
    secant = u_b - u_a
    found = {}

    def neg(s):  # the orbit on the hyperplane through u_a + s secant, normal to the secant
        u_pred = u_a + s * secant
        u, _, res, _ = shooting.correct(system, index, u_pred, scale, n_steps, tangent=secant, u_pred=u_pred)
        if not (np.isfinite(res) and res <= 1e-9):
            raise RuntimeError("the corrector did not converge")
        a = float(_orbit_measures(system, index, u, scale, n_steps)[0][j])
        found[a] = float(u[-1])
        return -a

    try:
        r = minimize_scalar(neg, bounds=(0.0, 1.0), method="bounded", options={"xatol": 1e-9})
    except RuntimeError:
        return Peak(float(om[i]), float(amp[i]), "point")
    a = -float(r.fun)
    if a < amp[i]:
        return Peak(float(om[i]), float(amp[i]), "point")
    return Peak(found[a], a, "refined")


def _is_hb(system: System, curve) -> bool:
    """Whether ``curve`` is a harmonic-balance curve (then its peak is refined, and
    differentiated, by HB); ValueError when it is not one of this system's."""
    if curve.attrs.get("method") != "hb":
        return False
    if "coefficients" not in curve or curve.sizes["point"] == 0 or curve.sizes["dof"] != system.n_dof:
        raise ValueError(f"curve: not a harmonic-balance curve of this system (the system has {system.n_dof} "
                         "coordinates)")
    return True


def _peak_search(system, index: int, j: int, curve, n_steps: int):
    """(refined omega of the peak, the curve point it starts from)."""
    from scipy.optimize import minimize_scalar

    _check_curve("curve", curve)
    if curve.sizes["point"] == 0 or curve["x0"].shape[1] != 2 * system.n_dof:
        raise ValueError(f"curve: not a response curve of this system (it has {curve.sizes['point']} points of "
                         f"state size {curve['x0'].shape[1]}; the system's state has {2 * system.n_dof})")
    amp = curve["amplitude"].values[:, j]
    i = int(np.argmax(amp))
    om = curve["omega"].values
    lo, hi = om[max(i - 1, 0)], om[min(i + 1, om.size - 1)]
    if lo == hi:
        return float(om[i]), i
    x_guess = curve["x0"].values[i]

    def neg(w):
        x, _ = _solve_orbit(system, index, float(w), x_guess, n_steps)
        return -float(_amplitude(system, index, jnp.asarray(w), j, x, n_steps))

    r = minimize_scalar(neg, bounds=(min(lo, hi), max(lo, hi)), method="bounded", options={"xatol": 1e-10})
    return float(r.x), i


def peak_amplitude(system: System, curve, output: str | None = None, *, steps_per_period: int = 512):
    """The largest amplitude of a response curve at one output, differentiable with
    respect to the system's leaves. The peak's omega is refined between the curve's
    points (Brent's method on the amplitude at fixed omega); there d amplitude /
    d omega = 0, so the peak moves with the amplitude at that omega (the envelope
    theorem). A peak at a fold (the branch turns there) is not a smooth maximum of
    the amplitude in omega: the derivative holds on the curve's own branch only.

    For a harmonic-balance curve (``method="hb"``) the peak is the largest amplitude
    along the branch, folds included, and its derivative comes from the
    implicit-function theorem on the HB equations (``nesjax.hb.peak_amplitude``).

    Args:
        system: the curve's system (its leaves may be traced).
        curve: its ``response_curve``.
        output: an output name (default: the first).
        steps_per_period: RK4 steps per period (shooting curves).

    Returns:
        A scalar (a JAX value).
    """
    index = _harmonic_index(system)
    j = _output_index(system, output)
    n_steps = checks.count("steps_per_period", steps_per_period, 16)
    _check_curve("curve", curve)
    if _is_hb(system, curve):
        return hb_peak_amplitude(system, index, curve, j)
    x_guess = curve["x0"].values[int(np.argmax(curve["amplitude"].values[:, j]))] if curve.sizes["point"] else None
    leaves, treedef = jax.tree_util.tree_flatten(system)

    def host(*values):
        concrete = jax.tree_util.tree_unflatten(treedef, [np.asarray(v) for v in values])
        return np.asarray(_peak_search(concrete, index, j, curve, n_steps)[0], np.float64)

    omega = _on_host(host, jax.ShapeDtypeStruct((), jnp.float64), *[jax.lax.stop_gradient(jnp.asarray(v)) for v in leaves])
    return _amplitude(system, index, omega, j, x_guess, n_steps)
