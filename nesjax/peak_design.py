"""Design for harmonic forcing: the objective ``optimize(objective="peak")`` climbs.

For each start's design the forced-response curve over the band is computed by
harmonic balance (``frc.response_curve(method="hb")``), its peak (the largest amplitude
of one output along the branch, folds included) is found, and its gradient with
respect to the design comes from the implicit-function theorem on the HB equations
(``frc.peak_amplitude``). With several forcing amplitudes the objective is the worst
case: the largest of their peaks (its gradient that of the largest). ``optimize``
maximises, so the value it climbs is minus the peak.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from nesjax.forced import harmonic_index, output_names
from nesjax.physics import System, check_range
from nesjax.physics.system import with_leaves

__all__ = ["check_peak_objective", "peak_evaluator"]


def check_peak_objective(system: System, omega, amplitudes, output, harmonics) -> tuple:
    """The peak objective's options, checked before any work: ((lo, hi), forcing
    amplitudes or None, output name, harmonics)."""
    from nesjax.hb import check_harmonics

    index = harmonic_index(system)
    system.check_stable_rest("optimize")
    if omega is None:
        raise ValueError('omega: objective="peak" needs the band, e.g. omega=(0.8, 1.4)')
    band = check_range("omega", omega)
    names = output_names(system)
    if output is not None and output not in names:
        raise ValueError(f"output must be one of {names}, got {output!r}")
    amps = None
    if amplitudes is not None:
        amps = np.atleast_1d(np.asarray(amplitudes, float))
        if amps.ndim != 1 or amps.size < 1 or not np.all(np.isfinite(amps)) or np.any(amps <= 0):
            raise ValueError(f"amplitudes must be positive finite forcing amplitudes, got {amplitudes!r}")
    del index
    return band, amps, output or names[0], check_harmonics(harmonics)


def peak_evaluator(system: System, names: tuple[str, ...], chain_factor, band, amps, output: str, harmonics,
                   n_points: int = 100):  # fmt: skip
    """``evaluate(x)`` for ``optimize``'s loop: x (starts, k) -> (peaks (starts,
    amplitudes), objective = -worst peak, its gradient in the unit box, status, failed)."""
    from nesjax import frc

    index = harmonic_index(system)
    load = f"loads[{index}].amplitude"
    forcing = [None] if amps is None else [float(a) for a in amps]

    def design(xv, a):
        changes = {n: xv[i] for i, n in enumerate(names)}
        if a is not None:
            changes[load] = a
        return with_leaves(system, changes)

    def evaluate(x):
        n_starts = x.shape[0]
        peaks = np.full((n_starts, len(forcing)), np.nan)
        grads = np.zeros((n_starts, len(forcing), len(names)))
        status = np.zeros((n_starts, len(forcing)), np.int64)
        for s in range(n_starts):
            for j, a in enumerate(forcing):
                try:
                    concrete = design(jnp.asarray(x[s]), a)
                    concrete.check()
                    curve = frc.response_curve(concrete, omega=band, n_points=n_points, method="hb",
                                               harmonics=harmonics)  # fmt: skip
                    value, g = jax.value_and_grad(lambda xv, a=a, curve=curve: frc.peak_amplitude(
                        design(xv, a), curve, output))(jnp.asarray(x[s], jnp.float64))  # fmt: skip
                    peaks[s, j], grads[s, j] = float(value), np.asarray(g)
                except (ValueError, RuntimeError, np.linalg.LinAlgError):
                    status[s, j] = 1  # the curve or its peak could not be computed for this design
        worst = np.argmax(np.where(np.isfinite(peaks), peaks, -np.inf), axis=1)
        obj = -peaks[np.arange(n_starts), worst]
        g_u = -grads[np.arange(n_starts), worst] * chain_factor(x)
        failed = np.any(status != 0, axis=1) | ~np.isfinite(obj) | ~np.all(np.isfinite(g_u), axis=1)
        return peaks, obj, np.where(failed[:, None], 0.0, g_u), status, failed

    return evaluate
