"""Loads: point forces F(t) along the influence row of a structure point, and initial
conditions (an impulse, or given displacements and velocities).

A force load gives the integrator what it needs, and nothing about how it integrates:

* ``breaks()``: times where F or its derivative jumps (pulse ends, sample times);
  the integrator makes them step boundaries, so no step straddles a kink;
* ``piece(t)``: which smooth piece of F holds at time t (the piece of a step's
  midpoint is used for the whole step, so that the substeps of a composition, which
  reach outside the step, see a smooth force);
* ``force(t, piece, sin)``: F(t) on that piece (``sin``: the integrator's sine);
* ``end()``: the time after which F is zero for good (inf: never);
* ``response(mu, t_end)``: the response of a mode z' = mu z + F(t), z(0) = 0, at the
  end of the load (``end_time``): int F(tau) e^(mu (t_e - tau)) dtau for complex mu
  with Re mu <= 0, written so that no exponential grows. From it the energy this
  load gives a linear structure follows mode by mode (the integrator's error scale,
  before the run's own input work has built up).

Initial conditions act at t = 0 only; their energy counts as input.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import numpy as np

from nesjax.physics.tree import check_real, concrete, lists_to_arrays, physics_dataclass

DENSE_SEARCH = 32  # up to this many sorted times, a comparison against all is cheaper than a bisection


def count_at_most(ts, t):
    """How many of the times ``ts`` (sorted along axis 0, other axes lanes) are <= t
    (broadcast against ``ts.shape[1:]``): ``searchsorted(ts, t, side="right")`` per lane.
    A bisection (log2 m gathers) for many times, so a load of 1e6 samples costs a
    step 20 comparisons, not 1e6."""
    m = ts.shape[0]
    if m <= DENSE_SEARCH:
        return jnp.sum(ts <= t, axis=0)
    shape = jnp.broadcast_shapes(ts.shape[1:], jnp.shape(t))
    full = jnp.broadcast_to(ts, (m, *shape))
    lo, hi = jnp.zeros(shape, jnp.int32), jnp.full(shape, m, jnp.int32)
    for _ in range(int(m).bit_length()):  # hi - lo halves each time: m < 2^bits
        mid = (lo + hi) // 2
        v = jnp.take_along_axis(full, jnp.minimum(mid, m - 1)[None], axis=0)[0]
        go = (mid < hi) & (v <= t)
        lo, hi = jnp.where(go, mid + 1, lo), jnp.where(go, hi, mid)
    return lo


def next_break(t, breaks):
    """The first of ``breaks`` after t per lane (inf when none); ``breaks`` as for
    ``count_at_most`` (sorted along axis 0 when there are more than ``DENSE_SEARCH``)."""
    if breaks.shape[0] <= DENSE_SEARCH:
        return jnp.min(jnp.where(breaks > t, breaks, jnp.inf), axis=0)
    i = count_at_most(breaks, t)
    full = jnp.broadcast_to(breaks, (breaks.shape[0], *i.shape))
    nxt = jnp.take_along_axis(full, jnp.minimum(i, breaks.shape[0] - 1)[None], axis=0)[0]
    return jnp.where(i < breaks.shape[0], nxt, jnp.inf)


def _phi1(x):
    """(e^x - 1) / x, also for x -> 0 (complex x)."""
    small = jnp.abs(x) < 1e-6
    safe = jnp.where(small, 1.0, x)
    return jnp.where(small, 1.0 + 0.5 * x + x * x / 6.0, (jnp.exp(safe) - 1.0) / safe)


def _psi(x):
    """int_0^1 u e^(x u) du = (e^x (x - 1) + 1) / x^2, also for x -> 0."""
    small = jnp.abs(x) < 1e-4
    safe = jnp.where(small, 1.0, x)
    return jnp.where(small, 0.5 + x / 3.0 + x * x / 8.0, (jnp.exp(safe) * (safe - 1.0) + 1.0) / safe**2)


def _expdiff(x, y, d):
    """(e^(x d) - e^(y d)) / (x - y), also for x -> y: d e^(y d) (1 + w/2 + w^2/6),
    w = (x - y) d. Both exponentials stay bounded for Re x, Re y <= 0."""
    w = (x - y) * d
    small = jnp.abs(w) < 1e-6
    safe = jnp.where(small, 1.0, x - y)
    return jnp.where(small, d * jnp.exp(y * d) * (1.0 + 0.5 * w + w * w / 6.0),
                     (jnp.exp(x * d) - jnp.exp(y * d)) / safe)  # fmt: skip


def _silent(value) -> np.ndarray | None:
    """value == 0 as a bool array, or None when traced."""
    arr = concrete(value) if not isinstance(value, list | tuple) else np.asarray(value, float)
    return None if arr is None else arr == 0


def _f(value) -> float:
    return float(np.asarray(value))


QUADRATURE_POINTS = 16


class Load:
    """The interface of a point force F(t) acting along a structure point's row: what
    the engine asks of one (a new kind subclasses it as a ``physics_dataclass``)."""

    is_initial = False

    def breaks(self):
        """Times where F or its derivative jumps; the integrator makes them step
        boundaries, so no step straddles a kink.

        Returns:
            A 1-D JAX array of times (sorted).
        """
        raise NotImplementedError

    def end(self):
        """The time after which F is zero for good.

        Returns:
            A scalar (``inf``: never).
        """
        raise NotImplementedError

    def piece(self, t):
        """Which smooth piece of F holds at t (the piece of a step's midpoint is used
        for the whole step, so the substeps of a composition, which reach outside the
        step, see a smooth force).

        Args:
            t: time, per lane.

        Returns:
            The piece (an array, or a tuple of arrays), passed back to ``force``.
        """
        raise NotImplementedError

    def force(self, t, piece, sin=jnp.sin):
        """F(t) on a piece.

        Args:
            t: time, per lane.
            piece: what ``piece`` returned for the step.
            sin: the sine to use (the integrator passes a cheaper one of equal accuracy).

        Returns:
            F(t), per lane.
        """
        raise NotImplementedError

    def end_time(self, t_end):
        """The time at which ``response`` is taken (the load's end, within the run).

        Args:
            t_end: the run's end time.

        Returns:
            A scalar time.
        """
        raise NotImplementedError

    def response(self, mu, t_end):
        """The response of a mode z' = mu z + F(t), z(0) = 0, at ``end_time``:
        int F(tau) e^(mu (t_e - tau)) dtau, written so that no exponential grows.

        The default integrates ``force`` by Gauss-Legendre quadrature
        (``QUADRATURE_POINTS`` per smooth piece between the breaks): a new load needs
        no closed form, only pieces that are smooth and hold few oscillations (the
        built-in loads override it with their closed forms).

        Args:
            mu: complex modal eigenvalues (Re mu <= 0), any shape.
            t_end: the run's end time.

        Returns:
            A complex array shaped like ``mu`` (the error scale's input energy follows).
        """
        t_e = jnp.asarray(self.end_time(t_end), jnp.float64)
        edges = jnp.sort(jnp.clip(jnp.concatenate([jnp.zeros(1), jnp.ravel(self.breaks()), t_e[None]]), 0.0, t_e))
        x, w = np.polynomial.legendre.leggauss(QUADRATURE_POINTS)
        mid, half = 0.5 * (edges[1:] + edges[:-1]), 0.5 * (edges[1:] - edges[:-1])
        tau = mid[:, None] + half[:, None] * x  # (pieces, points)
        f = self.force(tau, self.piece(mid[:, None]))
        kernel = jnp.exp(jnp.asarray(mu)[..., None, None] * (t_e - tau))  # bounded: Re mu <= 0, tau <= t_e
        return jnp.sum(half[:, None] * w * f * kernel, axis=(-2, -1))

    def check(self, label: str = "Load") -> None:
        """Validate the fields (run at construction on concrete values).

        Args:
            label: the name used in messages (``"loads[0]"``).

        Raises:
            ValueError: naming the load and the field at fault.
        """

    def silent(self):
        """Where this load puts no energy in (the input check before a run).

        Returns:
            A bool array over the load's batch shape (True: zero force, or zero
            initial conditions), or None when its values are traced (not checkable).
        """
        raise TypeError(f"{type(self).__name__} does not implement Load.silent(), so its input cannot be checked")

    def numpy_force(self):
        """A NumPy twin of the force for the reference integrator (one design, written
        apart from the JAX ``force``, so the reference does not share its code).

        Returns:
            ``(f, breaks, support)``: f(t, on) in NumPy (``on``: whether the
            integration piece lies in the support), the break times, and the support
            (start, stop).
        """
        raise TypeError(f"{type(self).__name__} does not implement Load.numpy_force(): no reference for it")


@physics_dataclass
class HalfSine(Load):
    """F(t) = amplitude sin(2 pi (t - start) / period) for start <= t <= start + period/2,
    else 0: the paper's shock (eq. 16).

    Attributes:
        amplitude: peak force.
        period: the sine's period (the pulse lasts period / 2).
        at: point name or position.
        start: when the pulse begins.
    """

    amplitude: Any = 70.0
    period: Any = 0.07
    at: Any = "x1"
    start: Any = 0.0

    _maybe_static = ("at",)

    def __post_init__(self):
        lists_to_arrays(self)
        self.check()

    def check(self, label: str = "HalfSine") -> None:
        check_real(label, "amplitude", self.amplitude)
        check_real(label, "period", self.period, positive=True)
        check_real(label, "start", self.start, nonnegative=True)

    def silent(self):
        return _silent(self.amplitude)

    def numpy_force(self):
        A, T, s = _f(self.amplitude), _f(self.period), _f(self.start)
        return (lambda t, on: on * A * np.sin(2 * np.pi * (t - s) / T)), [s, s + 0.5 * T], (s, s + 0.5 * T)

    def breaks(self):
        return jnp.stack([jnp.asarray(self.start, jnp.float64), self.start + 0.5 * self.period])

    def end(self):
        return self.start + 0.5 * self.period

    def piece(self, t):
        return ((t >= self.start) & (t < self.start + 0.5 * self.period)).astype(jnp.float64)

    def force(self, t, piece, sin=jnp.sin):
        return self.amplitude * piece * sin(2.0 * jnp.pi * (t - self.start) / self.period)

    def end_time(self, t_end):
        return self.start + 0.5 * self.period

    def response(self, mu, t_end):
        # int_0^{T/2} A sin(w0 u) e^(mu (T/2 - u)) du = A w0 (e^(mu T/2) + 1) / (mu^2 + w0^2)
        w0 = 2.0 * jnp.pi / self.period
        return self.amplitude * w0 * (jnp.exp(mu * 0.5 * self.period) + 1.0) / (mu**2 + w0**2)


@physics_dataclass
class Rectangular(Load):
    """F(t) = amplitude for start <= t <= start + duration, else 0 (a step load).

    Attributes:
        amplitude: the force.
        duration: how long it acts.
        at: point name or position.
        start: when it begins.
    """

    amplitude: Any = 1.0
    duration: Any = 1.0
    at: Any = "x1"
    start: Any = 0.0

    _maybe_static = ("at",)

    def __post_init__(self):
        lists_to_arrays(self)
        self.check()

    def check(self, label: str = "Rectangular") -> None:
        check_real(label, "amplitude", self.amplitude)
        check_real(label, "duration", self.duration, positive=True)
        check_real(label, "start", self.start, nonnegative=True)

    def silent(self):
        return _silent(self.amplitude)

    def numpy_force(self):
        A, d, s = _f(self.amplitude), _f(self.duration), _f(self.start)
        return (lambda t, on: on * A), [s, s + d], (s, s + d)

    def breaks(self):
        return jnp.stack([jnp.asarray(self.start, jnp.float64), self.start + self.duration])

    def end(self):
        return self.start + self.duration

    def piece(self, t):
        return ((t >= self.start) & (t < self.start + self.duration)).astype(jnp.float64)

    def force(self, t, piece, sin=jnp.sin):
        return self.amplitude * piece + 0.0 * t

    def end_time(self, t_end):
        return jnp.minimum(self.start + self.duration, jnp.maximum(t_end, self.start))

    def response(self, mu, t_end):
        d = self.end_time(t_end) - self.start
        return self.amplitude * d * _phi1(mu * d)  # int_0^d A e^(mu u) du


@physics_dataclass
class Harmonic(Load):
    """F(t) = amplitude sin(omega (t - start) + phase) for start <= t <= start + duration
    (duration None: until the end of the run).

    Attributes:
        amplitude: peak force.
        omega: angular frequency.
        at: point name or position.
        duration: how long it acts (None: to the end of the run).
        start: when it begins.
        phase: phase at the start.
    """

    amplitude: Any = 1.0
    omega: Any = 1.0
    at: Any = "x1"
    duration: Any = None
    start: Any = 0.0
    phase: Any = 0.0

    _maybe_static = ("at", "duration")

    def __post_init__(self):
        lists_to_arrays(self)
        self.check()

    def check(self, label: str = "Harmonic") -> None:
        check_real(label, "amplitude", self.amplitude)
        check_real(label, "omega", self.omega, positive=True)
        check_real(label, "start", self.start, nonnegative=True)
        check_real(label, "phase", self.phase)
        if self.duration is not None:
            check_real(label, "duration", self.duration, positive=True)

    def _stop(self):
        # shaped like start (lanes): a bare inf would not stack with the other breaks
        return self.start + (jnp.inf if self.duration is None else self.duration)

    def silent(self):
        return _silent(self.amplitude)

    def numpy_force(self):
        A, w, s, ph = _f(self.amplitude), _f(self.omega), _f(self.start), _f(self.phase)
        stop = np.inf if self.duration is None else s + _f(self.duration)
        return (lambda t, on: on * A * np.sin(w * (t - s) + ph)), [s, stop], (s, stop)

    def breaks(self):
        return jnp.stack([jnp.asarray(self.start, jnp.float64), jnp.asarray(self._stop(), jnp.float64)])

    def end(self):
        return self._stop()

    def piece(self, t):
        return ((t >= self.start) & (t < self._stop())).astype(jnp.float64)

    def force(self, t, piece, sin=jnp.sin):
        return self.amplitude * piece * sin(self.omega * (t - self.start) + self.phase)

    def end_time(self, t_end):
        return jnp.minimum(self._stop(), jnp.maximum(t_end, self.start))

    def response(self, mu, t_end):
        # sin(w u + p) = (e^{i(w u + p)} - e^{-i(w u + p)}) / 2i and
        # int_0^d e^{x u} e^{mu (d - u)} du = (e^{x d} - e^{mu d}) / (x - mu)
        d = self.end_time(t_end) - self.start
        iw = 1j * self.omega
        val = (jnp.exp(1j * self.phase) * _expdiff(iw, mu, d) - jnp.exp(-1j * self.phase) * _expdiff(-iw, mu, d)) / 2j
        return self.amplitude * val


@physics_dataclass
class Sampled(Load):
    """A force given by samples, linear between them and zero outside [t[0], t[-1]]
    (a measured or computed load history). Every sample time is a step boundary.

    Attributes:
        t: (m,) increasing sample times, m >= 2.
        f: (m,) forces.
        at: point name or position.
    """

    t: Any = (0.0, 1.0)
    f: Any = (0.0, 0.0)
    at: Any = "x1"

    _maybe_static = ("at",)
    _core = {"t": 1, "f": 1}

    def __post_init__(self):
        lists_to_arrays(self)
        self.check()

    def check(self, label: str = "Sampled") -> None:
        check_real(label, "t", self.t, core=1)
        check_real(label, "f", self.f, core=1)
        if np.shape(self.t)[-1] != np.shape(self.f)[-1]:
            raise ValueError(f"{label}: t and f need the same number of samples, got {np.shape(self.t)[-1]} and "
                             f"{np.shape(self.f)[-1]}")  # fmt: skip
        if np.shape(self.t)[-1] < 2:
            raise ValueError(f"{label}: at least 2 samples are needed, got {np.shape(self.t)[-1]}")
        t = concrete(self.t)
        if t is not None:
            if np.any(np.diff(t, axis=-1) <= 0):
                raise ValueError(f"{label}.t must be strictly increasing")
            if np.any(t[..., 0] < 0):
                raise ValueError(f"{label}.t must start at t >= 0, got {np.min(t[..., 0])}")

    def silent(self):
        z = _silent(self.f)
        return None if z is None else np.all(z, axis=-1)

    def numpy_force(self):
        ts, fs = np.asarray(self.t, float), np.asarray(self.f, float)
        return (lambda t, on: on * np.interp(t, ts, fs)), list(ts), (ts[0], ts[-1])

    def breaks(self):
        return jnp.asarray(self.t, jnp.float64)

    def end(self):
        return jnp.asarray(self.t, jnp.float64)[-1]  # (the integrator's loads are lanes-last)

    # Inside the integrator leaves are lanes-last: the sample axis is the first one.
    def piece(self, t):
        ts = jnp.asarray(self.t, jnp.float64)
        i = jnp.clip(count_at_most(ts, t) - 1, 0, ts.shape[0] - 2)
        on = ((t >= ts[0]) & (t < ts[-1])).astype(jnp.float64)
        return i, on

    def force(self, t, piece, sin=jnp.sin):
        i, on = piece
        ts, fs = jnp.asarray(self.t, jnp.float64), jnp.asarray(self.f, jnp.float64)

        def at(a, j):
            return jnp.take_along_axis(a, jnp.broadcast_to(j, a.shape[1:])[None], axis=0)[0]

        t0, t1, f0, f1 = at(ts, i), at(ts, i + 1), at(fs, i), at(fs, i + 1)
        return on * (f0 + (f1 - f0) * (t - t0) / (t1 - t0))

    def end_time(self, t_end):
        return jnp.asarray(self.t, jnp.float64)[..., -1]

    def response(self, mu, t_end):
        # exact for the piecewise-linear force: per segment [a, b] (h = b - a), with
        # v = b - tau: int_0^h (f_b - s v) e^(mu v) dv = f_b h phi1(mu h) - s h^2 psi(mu h),
        # carried to the end by e^(mu (t_e - b)) (bounded)
        ts, fs = jnp.asarray(self.t, jnp.float64), jnp.asarray(self.f, jnp.float64)
        a, b = ts[:-1], ts[1:]
        fa, fb = fs[:-1], fs[1:]
        h = b - a
        m = mu[..., None]
        seg = fb * h * _phi1(m * h) - (fb - fa) * h * _psi(m * h)
        return jnp.sum(jnp.exp(m * (ts[-1] - b)) * seg, axis=-1)


@physics_dataclass
class Impulse(Load):
    """An impulse (momentum) delivered at t = 0 at a point: initial velocities
    v0 = M^-1 b(at) impulse, from rest. How the targeted-energy-transfer literature
    excites its linear oscillator + NES systems.

    Attributes:
        impulse: the momentum delivered.
        at: point name or position.
    """

    impulse: Any = 1.0
    at: Any = "x"

    _maybe_static = ("at",)
    is_initial = True

    def __post_init__(self):
        lists_to_arrays(self)
        self.check()

    def check(self, label: str = "Impulse") -> None:
        check_real(label, "impulse", self.impulse)

    def silent(self):
        return _silent(self.impulse)

    def breaks(self):
        return jnp.zeros((0,))

    def end(self):
        return 0.0


@physics_dataclass
class InitialConditions(Load):
    """Given displacements and velocities at t = 0 over all degrees of freedom of the
    system (the structure's, then one per NES), in ``System.dof_names`` order; their
    energy counts as input.

    Attributes:
        displacement: (n,) or None (zeros).
        velocity: (n,) or None (zeros).
    """

    displacement: Any = None
    velocity: Any = None

    _maybe_static = ("displacement", "velocity")
    _core = {"displacement": 1, "velocity": 1}
    is_initial = True
    at = None

    def __post_init__(self):
        lists_to_arrays(self)
        for name in ("displacement", "velocity"):
            v = getattr(self, name)
            if isinstance(v, list | tuple):
                object.__setattr__(self, name, np.asarray(v, dtype=float))
        self.check()

    def check(self, label: str = "InitialConditions") -> None:
        if self.displacement is None and self.velocity is None:
            raise ValueError(f"{label}: give a displacement or a velocity (or both)")
        for name in ("displacement", "velocity"):
            if getattr(self, name) is not None:
                check_real(label, name, getattr(self, name), core=1)

    def silent(self):
        parts = [_silent(v) for v in (self.displacement, self.velocity) if v is not None]
        if any(p is None for p in parts):
            return None
        return np.logical_and.reduce([np.all(p, axis=-1) for p in parts])

    def breaks(self):
        return jnp.zeros((0,))

    def end(self):
        return 0.0


FORCE_LOADS = (HalfSine, Rectangular, Harmonic, Sampled)
INITIAL_LOADS = (Impulse, InitialConditions)
