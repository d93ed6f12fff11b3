"""What the two periodic-orbit methods (shooting in ``nesjax.frc``, harmonic balance in
``nesjax.hb``) share about a system under one ``Harmonic`` load: its outputs (the
structure's named points, then each NES's stretch), the linear response that starts a
curve, and the bridge that lets a host-side solve sit inside a differentiable function.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from nesjax.physics import System

__all__ = ["point_names", "output_names", "output_rows", "linear_start", "on_host"]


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
