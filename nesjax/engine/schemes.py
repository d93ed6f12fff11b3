"""Time-stepping schemes built from the trapezoidal substep (``nesjax.engine.stepper``).

The trapezoidal step is symmetric (its adjoint is itself), so the composition of
substeps g1 h, g0 h, g1 h with g1 = 1/(2 - 2^(1/3)), g0 = 1 - 2 g1 is 4th order
(Yoshida 1990) and keeps the exact discrete energy identity of the discrete-gradient
cubic. A scheme's ``step`` returns the new state and whether every Newton solve
converged; ``step_and_embedded`` also returns a lower-order result over the same h,
whose difference is the controller's local error estimate.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from nesjax import checks
from nesjax.engine.stepper import CUBIC_FORMS, StepState, substep

_CBRT2 = 2.0 ** (1.0 / 3.0)
YOSHIDA_G1 = 1.0 / (2.0 - _CBRT2)
YOSHIDA_G0 = 1.0 - 2.0 * YOSHIDA_G1


@dataclasses.dataclass(frozen=True)
class Scheme:
    """Base of the schemes: ``fractions`` of h of the trapezoidal substeps.

    Args:
        cubic: the cubic force's average over a substep, ``"discrete_gradient"`` (exact
            energy balance) or ``"textbook"`` (the mean of the end-point forces).

    Raises:
        ValueError: for an unknown ``cubic``.
    """

    cubic: str = "discrete_gradient"
    name = "scheme"
    fractions: tuple = ()

    @property
    def adaptive_fractions(self) -> tuple:
        """The substeps of an adaptive step, whose error the plain step of the same h
        (the embedded lower-order result) estimates."""
        return self.fractions

    def __post_init__(self):
        if self.cubic not in CUBIC_FORMS:
            raise ValueError(f"cubic must be one of {CUBIC_FORMS}, got {self.cubic!r}")

    def step(self, system, drive, layout, pieces, state: StepState, h):
        """One step of size h (no embedded estimate: fixed-step runs).

        Args:
            system: the run's ``StepSystem``.
            drive: the run's ``StepInputs``.
            layout: the run's ``Layout``.
            pieces: the loads' active pieces, or None after the loads.
            state: the state at the step's start.
            h: step sizes, one per lane.

        Returns:
            ``(state after the step, every Newton solve converged)``.
        """
        ok = jnp.array(True)
        for f in self.fractions:
            state, conv = substep(system, drive, layout, pieces, state, f * h, self.cubic)
            ok = ok & conv
        return state, ok


@checks.keywords
@dataclasses.dataclass(frozen=True)
class Newmark(Scheme):
    """Plain trapezoidal (Newmark average-acceleration) steps, 2nd order; adaptive
    runs estimate the error by step doubling (two half steps against one).

    Args:
        cubic: ``"discrete_gradient"`` (default) or ``"textbook"``.
    """

    name = "newmark"
    fractions: tuple = (1.0,)

    @property
    def adaptive_fractions(self) -> tuple:
        return (0.5, 0.5)

    def step_and_embedded(self, system, drive, system_pair, drive_pair, layout, pieces, state, h):
        """Two half steps and, for the error estimate, one full step.

        Args:
            system: the run's ``StepSystem`` (eigenbasis, point rows, lanes last).
            drive: the run's ``StepInputs`` (elements, NES masses, loads).
            system_pair: ``system`` with a stacked pair axis (``with_pair_axis``).
            drive_pair: ``drive`` with the same pair axis.
            layout: the run's ``Layout`` (static row bookkeeping).
            pieces: the loads' active pieces on this step, or None after the loads.
            state: the state at the step's start.
            h: step sizes, one per lane.

        Returns:
            ``(high, low, converged)``: the step's result, the embedded lower-order
            result, and whether every Newton solve converged (per lane).
        """
        half, ok1 = substep(system, drive, layout, pieces, state, 0.5 * h, self.cubic)
        high, ok2 = substep(system, drive, layout, pieces, half, 0.5 * h, self.cubic)
        low, ok3 = substep(system, drive, layout, pieces, state, h, self.cubic)
        return high, low, ok1 & ok2 & ok3


@checks.keywords
@dataclasses.dataclass(frozen=True)
class Yoshida4(Scheme):
    """The 4th-order composition of three trapezoidal substeps (default), with the
    plain trapezoidal step over the same h as its embedded 2nd-order estimate.

    Args:
        cubic: ``"discrete_gradient"`` (default) or ``"textbook"``.
    """

    name = "yoshida4"
    fractions: tuple = (YOSHIDA_G1, YOSHIDA_G0, YOSHIDA_G1)

    def step_and_embedded(self, system, drive, system_pair, drive_pair, layout, pieces, state, h):
        """The composition's first substep (g1 h) and the embedded step (h) start from
        the same state, so they run as one substep on a stacked pair axis: one set of
        kernels instead of two (``system_pair``, ``drive_pair``: ``with_pair_axis`` of the
        others, made once per run).

        Args:
            system: the run's ``StepSystem`` (eigenbasis, point rows, lanes last).
            drive: the run's ``StepInputs`` (elements, NES masses, loads).
            system_pair: ``system`` with a stacked pair axis (``with_pair_axis``).
            drive_pair: ``drive`` with the same pair axis.
            layout: the run's ``Layout`` (static row bookkeeping).
            pieces: the loads' active pieces on this step, or None after the loads.
            state: the state at the step's start.
            h: step sizes, one per lane.

        Returns:
            ``(high, low, converged)``: the step's result, the embedded lower-order
            result, and whether every Newton solve converged (per lane).
        """
        pair = lambda y: jnp.broadcast_to(y[:, None], (y.shape[0], 2, *y.shape[1:]))  # noqa: E731
        h2 = jnp.stack([YOSHIDA_G1 * h, h])
        pieces2 = None if pieces is None else jax.tree_util.tree_map(lambda p: jnp.expand_dims(p, -2), pieces)
        both, ok2 = substep(system_pair, drive_pair, layout, pieces2, StepState(y=pair(state.y), rows=state.rows), h2,
                            self.cubic)  # fmt: skip
        first = StepState(y=both.y[:, 0], rows=state.rows)
        low = StepState(y=both.y[:, 1], rows=state.rows)
        high, ok = first, ok2[0] & ok2[1]
        for f in self.fractions[1:]:
            high, conv = substep(system, drive, layout, pieces, high, f * h, self.cubic)
            ok = ok & conv
        return high, low, ok


def with_pair_axis(tree):
    """Every leaf with a size-1 axis before its last (lane) axis: broadcasts against
    states of shape (rows, 2, lanes) in ``step_and_embedded``."""
    return jax.tree_util.tree_map(lambda a: jnp.expand_dims(a, -2) if jnp.ndim(a) else a, tree)


SCHEMES = {"yoshida4": Yoshida4, "newmark": Newmark}


def make_scheme(scheme, cubic: str | None = None) -> Scheme:
    """A ``Scheme`` from an instance or a name ("yoshida4", "newmark").

    Raises:
        ValueError: an unknown name or cubic form.
    """
    if isinstance(scheme, Scheme):
        if cubic is not None and cubic != scheme.cubic:
            return dataclasses.replace(scheme, cubic=cubic)
        return scheme
    if scheme not in SCHEMES:
        raise ValueError(f"scheme must be one of {tuple(SCHEMES)} or a Scheme, got {scheme!r}")
    return SCHEMES[scheme](cubic=cubic or "discrete_gradient")
