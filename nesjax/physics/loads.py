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
* ``transform(mu, t_end)``: int_0^t_end F(t) e^(-mu t) dt for complex mu, from which
  the energy this load gives a linear structure follows mode by mode (the
  integrator's error scale, before the run's own input work has built up).

Initial conditions act at t = 0 only; their energy counts as input.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import numpy as np

from nesjax.physics._tree import check_real, concrete, physics_dataclass


def _phi1(x):
    """(e^x - 1) / x, also for x -> 0 (complex x)."""
    small = jnp.abs(x) < 1e-6
    safe = jnp.where(small, 1.0, x)
    return jnp.where(small, 1.0 + 0.5 * x + x * x / 6.0, (jnp.exp(safe) - 1.0) / safe)


class Load:
    """A point force (see the module docstring)."""

    is_initial = False

    def breaks(self):
        raise NotImplementedError

    def end(self):
        raise NotImplementedError


@physics_dataclass
class HalfSine(Load):
    """F(t) = amplitude sin(2 pi (t - start) / period) for start <= t <= start + period/2,
    else 0: the paper's shock (eq. 16).

    Args:
        amplitude: peak force. period: the sine's period (the pulse lasts period / 2).
        at: point name or position. start: when the pulse begins.
    """

    amplitude: Any = 70.0
    period: Any = 0.07
    at: Any = "x1"
    start: Any = 0.0

    _maybe_static = ("at",)

    def __post_init__(self):
        self.check()

    def check(self, label="HalfSine"):
        check_real(label, "amplitude", self.amplitude)
        check_real(label, "period", self.period, positive=True)
        check_real(label, "start", self.start, nonnegative=True)

    def breaks(self):
        return jnp.stack([jnp.asarray(self.start, jnp.float64), self.start + 0.5 * self.period])

    def end(self):
        return self.start + 0.5 * self.period

    def piece(self, t):
        return ((t >= self.start) & (t < self.start + 0.5 * self.period)).astype(jnp.float64)

    def force(self, t, piece, sin=jnp.sin):
        return self.amplitude * piece * sin(2.0 * jnp.pi * (t - self.start) / self.period)

    def transform(self, mu, t_end):
        w0 = 2.0 * jnp.pi / self.period
        shift = jnp.exp(-mu * self.start)
        return shift * self.amplitude * w0 * (1.0 + jnp.exp(-mu * 0.5 * self.period)) / (mu**2 + w0**2)


@physics_dataclass
class Rectangular(Load):
    """F(t) = amplitude for start <= t <= start + duration, else 0 (a step load).

    Args:
        amplitude, duration, at, start.
    """

    amplitude: Any = 1.0
    duration: Any = 1.0
    at: Any = "x1"
    start: Any = 0.0

    _maybe_static = ("at",)

    def __post_init__(self):
        self.check()

    def check(self, label="Rectangular"):
        check_real(label, "amplitude", self.amplitude)
        check_real(label, "duration", self.duration, positive=True)
        check_real(label, "start", self.start, nonnegative=True)

    def breaks(self):
        return jnp.stack([jnp.asarray(self.start, jnp.float64), self.start + self.duration])

    def end(self):
        return self.start + self.duration

    def piece(self, t):
        return ((t >= self.start) & (t < self.start + self.duration)).astype(jnp.float64)

    def force(self, t, piece, sin=jnp.sin):
        return self.amplitude * piece + 0.0 * t

    def transform(self, mu, t_end):
        d = jnp.minimum(self.duration, jnp.maximum(t_end - self.start, 0.0))
        # int_s^{s+d} A e^(-mu t) dt = A e^(-mu s) d phi1(-mu d)
        return self.amplitude * jnp.exp(-mu * self.start) * d * _phi1(-mu * d)


@physics_dataclass
class Harmonic(Load):
    """F(t) = amplitude sin(omega (t - start) + phase) for start <= t <= start + duration
    (duration None: until the end of the run).

    Args:
        amplitude, omega (angular frequency), at, duration, start, phase.
    """

    amplitude: Any = 1.0
    omega: Any = 1.0
    at: Any = "x1"
    duration: Any = None
    start: Any = 0.0
    phase: Any = 0.0

    _maybe_static = ("at", "duration")

    def __post_init__(self):
        self.check()

    def check(self, label="Harmonic"):
        check_real(label, "amplitude", self.amplitude)
        check_real(label, "omega", self.omega, positive=True)
        check_real(label, "start", self.start, nonnegative=True)
        check_real(label, "phase", self.phase)
        if self.duration is not None:
            check_real(label, "duration", self.duration, positive=True)

    def _stop(self):
        return jnp.inf if self.duration is None else self.start + self.duration

    def breaks(self):
        return jnp.stack([jnp.asarray(self.start, jnp.float64), jnp.asarray(self._stop(), jnp.float64)])

    def end(self):
        return self._stop()

    def piece(self, t):
        return ((t >= self.start) & (t < self._stop())).astype(jnp.float64)

    def force(self, t, piece, sin=jnp.sin):
        return self.amplitude * piece * sin(self.omega * (t - self.start) + self.phase)

    def transform(self, mu, t_end):
        stop = jnp.minimum(self._stop(), t_end)
        d = jnp.maximum(stop - self.start, 0.0)
        # sin(w tau + p) = Im e^{i(w tau + p)}, so with e(x) = int_0^d e^{x tau} dtau:
        # int_0^d sin(w tau + p) e^{-mu tau} dtau = (e^{ip} e(iw - mu) - e^{-ip} e(-iw - mu)) / 2i
        def integral(x):
            return d * _phi1(x * d)

        iw = 1j * self.omega
        val = (jnp.exp(1j * self.phase) * integral(iw - mu) - jnp.exp(-1j * self.phase) * integral(-iw - mu)) / 2j
        return self.amplitude * jnp.exp(-mu * self.start) * val


@physics_dataclass
class Sampled(Load):
    """A force given by samples, linear between them and zero outside [t[0], t[-1]]
    (a measured or computed load history). Every sample time is a step boundary.

    Args:
        t: (m,) increasing sample times, m >= 2. f: (m,) forces. at: point.
    """

    t: Any = (0.0, 1.0)
    f: Any = (0.0, 0.0)
    at: Any = "x1"

    _maybe_static = ("at",)
    _core = {"t": 1, "f": 1}

    def __post_init__(self):
        for name in ("t", "f"):
            v = getattr(self, name)
            if isinstance(v, list | tuple):
                object.__setattr__(self, name, np.asarray(v, dtype=float))
        self.check()

    def check(self, label="Sampled"):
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

    def breaks(self):
        return jnp.asarray(self.t, jnp.float64)

    def end(self):
        return jnp.asarray(self.t, jnp.float64)[-1]  # (the integrator's loads are lanes-last)

    # Inside the integrator leaves are lanes-last: the sample axis is the first one.
    def piece(self, t):
        ts = jnp.asarray(self.t, jnp.float64)
        i = jnp.clip(jnp.sum(ts <= t, axis=0) - 1, 0, ts.shape[0] - 2)
        on = ((t >= ts[0]) & (t < ts[-1])).astype(jnp.float64)
        return i, on

    def force(self, t, piece, sin=jnp.sin):
        i, on = piece
        ts, fs = jnp.asarray(self.t, jnp.float64), jnp.asarray(self.f, jnp.float64)

        def at(a, j):
            return jnp.take_along_axis(a, jnp.broadcast_to(j, a.shape[1:])[None], axis=0)[0]

        t0, t1, f0, f1 = at(ts, i), at(ts, i + 1), at(fs, i), at(fs, i + 1)
        return on * (f0 + (f1 - f0) * (t - t0) / (t1 - t0))

    def transform(self, mu, t_end):
        # exact for the piecewise-linear force: sum over segments [a, b] of
        # int (f_a + s (t - a)) e^{-mu t} dt, written with phi-functions
        ts, fs = jnp.asarray(self.t, jnp.float64), jnp.asarray(self.f, jnp.float64)
        a, b = ts[:-1], ts[1:]
        fa, fb = fs[:-1], fs[1:]
        h = b - a
        x = -mu[..., None] * h
        e_a = jnp.exp(-mu[..., None] * a)
        phi1 = _phi1(x)
        # int_0^h (fa + (fb - fa) u / h) e^{x u / h} du = h [fa phi1 + (fb - fa) phi2], phi2 = (phi1 - 1) / x
        small = jnp.abs(x) < 1e-4
        phi2 = jnp.where(small, 0.5 + x / 6.0, (phi1 - 1.0) / jnp.where(small, 1.0, x))
        inside = (a < t_end).astype(jnp.float64)
        return jnp.sum(inside * e_a * h * (fa * phi1 + (fb - fa) * phi2), axis=-1)


@physics_dataclass
class Impulse(Load):
    """An impulse (momentum) delivered at t = 0 at a point: initial velocities
    v0 = M^-1 b(at) impulse, from rest. How the targeted-energy-transfer literature
    excites its linear oscillator + NES systems.

    Args:
        impulse: the momentum delivered. at: point name or position.
    """

    impulse: Any = 1.0
    at: Any = "x"

    _maybe_static = ("at",)
    is_initial = True

    def __post_init__(self):
        self.check()

    def check(self, label="Impulse"):
        check_real(label, "impulse", self.impulse)

    def breaks(self):
        return jnp.zeros((0,))

    def end(self):
        return 0.0


@physics_dataclass
class InitialConditions(Load):
    """Given displacements and velocities at t = 0 over all degrees of freedom of the
    system (the structure's, then one per NES), in ``System.dof_names`` order; their
    energy counts as input.

    Args:
        displacement: (n,) or None (zeros). velocity: (n,) or None (zeros).
    """

    displacement: Any = None
    velocity: Any = None

    _maybe_static = ("displacement", "velocity")
    _core = {"displacement": 1, "velocity": 1}
    is_initial = True
    at = None

    def __post_init__(self):
        for name in ("displacement", "velocity"):
            v = getattr(self, name)
            if isinstance(v, list | tuple):
                object.__setattr__(self, name, np.asarray(v, dtype=float))
        self.check()

    def check(self, label="InitialConditions"):
        if self.displacement is None and self.velocity is None:
            raise ValueError(f"{label}: give a displacement or a velocity (or both)")
        for name in ("displacement", "velocity"):
            if getattr(self, name) is not None:
                check_real(label, name, getattr(self, name), core=1)

    def breaks(self):
        return jnp.zeros((0,))

    def end(self):
        return 0.0


FORCE_LOADS = (HalfSine, Rectangular, Harmonic, Sampled)
INITIAL_LOADS = (Impulse, InitialConditions)
