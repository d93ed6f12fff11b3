"""What the two periodic-orbit methods (shooting in ``nesjax.frc``, harmonic balance in
``nesjax.hb``) share about a system under one ``Harmonic`` load: its outputs (the
structure's named points, then each NES's stretch), the linear response that starts a
curve, and the bridge that lets a host-side solve sit inside a differentiable function.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from nesjax.continuation import Branch, floquet_crossing
from nesjax.physics import System
from nesjax.physics.loads import Harmonic
from nesjax.physics.system import batch_shape

__all__ = ["ForcedBranch", "OrbitPoint", "check_forced", "harmonic_index", "point_names", "output_names", "output_rows", "linear_start", "on_host"]


def check_forced(system: System) -> System:
    """``system`` when it can have a periodic forced response: one ``Harmonic`` load
    acting for the whole run and no other load, one design, a structure whose
    periodic orbits are isolated (every mode held by a stiffness and damped).

    Raises:
        TypeError, ValueError: naming what to change.
    """
    harmonic_index(system)
    return system


def harmonic_index(system: System) -> int:
    """The one Harmonic load of a system (ValueError naming ``loads`` otherwise)."""
    if not isinstance(system, System):
        raise TypeError(f"expected a nesjax.System, got {type(system).__name__}")
    harmonic = [i for i, ld in enumerate(system.loads) if isinstance(ld, Harmonic)]
    others = [i for i, ld in enumerate(system.loads) if not isinstance(ld, Harmonic)]
    if len(harmonic) != 1:
        raise ValueError(f"loads: a forced response needs exactly one Harmonic load, got {len(harmonic)}")
    if others:
        raise ValueError(f"loads[{others[0]}]: a forced response has the Harmonic as its only load, got "
                         f"{type(system.loads[others[0]]).__name__} too")  # fmt: skip
    ld = system.loads[harmonic[0]]
    if ld.duration is not None:
        raise ValueError(f"loads[{harmonic[0]}].duration must be None (forcing for the whole run) for a "
                         "periodic response")  # fmt: skip
    if batch_shape(system) != ():
        raise ValueError("a forced response takes one design (no batch axes)")
    _check_held(system)
    return harmonic[0]


def _check_held(system: System) -> None:
    """ValueError when the structure has a mode no stiffness holds (a rigid-body mode:
    its periodic orbits are not isolated, any constant offset is one too) and no
    grounded spring restores it."""
    if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(system.structure)):
        return
    if system.springs:  # a grounded spring's nonlinear terms may hold the mode
        return
    _, _, K = (np.asarray(a) for a in jax.jit(lambda st: st.matrices())(system.structure))
    sv = np.linalg.svd(K, compute_uv=False)
    if sv.size and sv.min() <= 1e-12 * max(sv.max(), 1e-300):
        raise ValueError(f"structure: {type(system.structure).__name__} has a mode that no stiffness holds (K is "
                         "singular: a rigid-body mode); its forced periodic orbits are not isolated (any constant "
                         "offset is one too): give the structure a stiffness (supports) for a forced response")


def point_names(system: System) -> tuple[str, ...]:
    """The structure's named points."""
    return tuple(system.structure.point_names)


def output_names(system: System) -> tuple[str, ...]:
    """The ``output`` coordinate of a curve: the structure's named points, then each
    NES's relative displacement (``"nes[0]"``, ...)."""
    return point_names(system) + tuple(f"nes[{j}]" for j in range(len(system.nes)))


def output_rows(system: System):
    """The rows of the outputs over the coordinates (n_out, n): the structure's named
    points, then each NES's stretch."""
    k = len(system.nes)
    points = [system.point_row(p) for p in system.structure.point_names]
    return jnp.stack(points + [system.nes_direction(j) for j in range(k)])


def linear_start(system: System, index: int, omega: float) -> np.ndarray:
    """The periodic response of the linear part at omega (the cubic terms off):
    q(t) = Im(Q e^{i omega (t - start) + i phase}), Q = (K - omega^2 M + i omega C)^-1 b F."""
    M, C, K = (np.asarray(a) for a in system.matrices())
    ld = system.loads[index]
    b = np.asarray(system.point_row(ld.at))
    try:
        Q = np.linalg.solve(K - omega**2 * M + 1j * omega * C, b * float(ld.amplitude))
    except np.linalg.LinAlgError:
        raise ValueError(f"omega {omega:g} is a resonance of the undamped linear structure (its linear response "
                         "is unbounded there): start the range off the resonance, or give the structure damping") \
            from None  # fmt: skip
    z = Q * np.exp(1j * (float(ld.phase) - omega * float(ld.start)))
    return np.concatenate([z.imag, (1j * omega * z).imag])


def on_host(host, shapes, *args):
    """``host(*args)`` (a NumPy-side solve that itself runs JAX programs): called directly
    when the arguments are concrete (plain use, eager ``jax.grad``), through
    ``jax.pure_callback`` only under ``jit`` / ``vmap``, since JAX run from inside a
    callback is not safe on every backend."""
    if not any(isinstance(a, jax.core.Tracer) for a in args):
        return jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float64), host(*args))
    return jax.pure_callback(host, shapes, *args)


class ForcedBranch(Branch):
    """What a forced-response branch (shooting's or harmonic balance's) does alike: it
    runs over omega in [``lo``, ``hi``], keeps its accepted ``points`` and brackets
    the periodic-orbit events (``floquet_crossing``)."""

    lo: float
    hi: float
    points: list

    def stop(self, u) -> str | None:
        if u[-1] >= self.hi:
            return "reached the top omega"
        if u[-1] < self.lo - 1e-12 * (self.hi - self.lo):
            return "turned back below the low omega"
        return None

    def n_points(self) -> int:
        return len(self.points)

    def crossing(self, kind: str, ga: dict, gb: dict) -> bool:
        return floquet_crossing(kind, ga, gb)


@dataclasses.dataclass
class OrbitPoint:
    """An accepted point of a forced-response branch: u (the method's unknowns, omega
    last), the Jacobian there, the unit tangent, its Newton iterations and residual,
    its discretisation ``n_steps`` (steps per period, or harmonics) and that
    discretisation's error estimate."""

    u: np.ndarray
    J: np.ndarray
    tangent: np.ndarray
    iterations: float
    residual: float
    n_steps: int
    discretization: float
