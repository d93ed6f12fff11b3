"""Time-stepping schemes built from the trapezoidal substep (``nesjax.engine.stepper``).

The trapezoidal step is symmetric (its adjoint is itself), so the composition of
substeps g1 h, g0 h, g1 h with g1 = 1/(2 - 2^(1/3)), g0 = 1 - 2 g1 is 4th order
(Yoshida 1990) and keeps the exact discrete energy identity of the discrete-gradient
mean force (``form``). A scheme's ``step`` returns the new state and whether every Newton solve
converged; ``step_and_embedded`` also returns a lower-order result over the same h,
whose difference is the controller's local error estimate.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from nesjax import checks
from nesjax.engine.stepper import StepState, substep
from nesjax.physics.elements import DISCRETE_GRADIENT, MEAN_FORMS

_CBRT2 = 2.0 ** (1.0 / 3.0)
YOSHIDA_G1 = 1.0 / (2.0 - _CBRT2)
YOSHIDA_G0 = 1.0 - 2.0 * YOSHIDA_G1


class _FormAlias(type):
    """Takes ``cubic=`` (the faces' name of the mean-force form) for ``form=`` in the
    constructor of every scheme, a user's subclass too (a metaclass: a dataclass writes
    its own ``__init__``)."""

    def __call__(cls, *args, cubic: str | None = None, **kwargs):
        if cubic is not None:
            if cubic not in MEAN_FORMS:
                raise ValueError(f"cubic must be one of {MEAN_FORMS}, got {cubic!r}")
            if kwargs.get("form", cubic) != cubic:
                raise ValueError(f"{cls.__name__}: give form or cubic, not both ({kwargs['form']!r}, {cubic!r})")
            kwargs["form"] = cubic
        return super().__call__(*args, **kwargs)


@dataclasses.dataclass(frozen=True)
class Scheme(metaclass=_FormAlias):
    """Base of the schemes: ``fractions`` of h of the trapezoidal substeps.

    Args:
        form: the elements' mean force over a substep (``Element.mean_force``),
            ``"discrete_gradient"`` (exact energy balance) or ``"textbook"`` (the mean of
            the end-point forces).
        cubic: the same, by the name the faces' ``cubic=`` keyword gives it (read back
            as ``scheme.cubic``); give one of the two.

    Raises:
        ValueError: for an unknown form, or ``form`` and ``cubic`` that differ.
    """

    form: str = DISCRETE_GRADIENT
    name = "scheme"
    fractions: tuple = ()
    pair_embedded = False  # the first adaptive substep and the embedded step run as one paired substep

    @property
    def cubic(self) -> str:
        """The mean-force form (``form``) by the faces' name for it."""
        return self.form

    @property
    def adaptive_fractions(self) -> tuple:
        """The substeps of an adaptive step, whose error the plain step of the same h
        (the embedded lower-order result) estimates."""
        return self.fractions

    def __post_init__(self):
        if self.form not in MEAN_FORMS:
            raise ValueError(f"form must be one of {MEAN_FORMS}, got {self.form!r}")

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
            state, conv = substep(system, drive, layout, pieces, state, f * h, self.form)
            ok = ok & conv
        return state, ok

    def advance(self, system, drive, layout, pieces, state: StepState, h, adaptive: bool) -> StepState:
        """The state after one step of size h as a run takes it (``adaptive``: the
        substeps of ``adaptive_fractions``), without the embedded estimate: what an
        adjoint recomputes from its tape."""
        for f in self.adaptive_fractions if adaptive else self.fractions:
            state = substep(system, drive, layout, pieces, state, f * h, self.form)[0]
        return state

    def step_and_embedded(self, system, drive, system_pair, drive_pair, layout, pieces, state, h):
        """One adaptive step and its embedded lower-order result over the same h
        (``compose_embedded`` with plain substeps).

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
        form = self.form

        def one(st, hh):
            return substep(system, drive, layout, pieces, st, hh, form)

        def pair(st, h_first, hh):
            return paired_substep(system_pair, drive_pair, layout, pieces, st, h_first, hh, form)

        return compose_embedded(self, one, pair, one, state, h)


def compose_embedded(scheme: Scheme, one, pair, plain, carry, h):
    """An adaptive step of ``scheme`` from substep functions, whatever they carry
    beside the state (an adjoint's tangents): the substeps of
    ``scheme.adaptive_fractions`` and the embedded plain step over h, the first
    substep and the embedded one as one paired substep where ``scheme.pair_embedded``
    (they start from the same state).

    Args:
        scheme: the scheme.
        one: ``one(carry, h) -> (carry, converged)``: a substep of size h.
        pair: ``pair(carry, h_first, h) -> (carry after h_first, embedded StepState,
            converged)``: the first substep and the embedded step at once.
        plain: ``plain(carry, h) -> (StepState, converged)``: the embedded step alone.
        carry: the start (a ``StepState``, or what ``one`` carries).
        h: step sizes, one per lane.

    Returns:
        ``(high carry, low StepState, converged)``.
    """
    fractions = scheme.adaptive_fractions
    if scheme.pair_embedded:
        high, low, ok = pair(carry, fractions[0] * h, h)
        fractions = fractions[1:]
    else:
        high, low, ok = carry, None, None
    for f in fractions:
        high, conv = one(high, f * h)
        ok = conv if ok is None else ok & conv
    if low is None:
        low, conv = plain(carry, h)
        ok = conv if ok is None else ok & conv
    return high, low, ok


def pair_pieces(pieces):
    """The loads' pieces with the pair axis of ``paired_substep``."""
    return None if pieces is None else jax.tree_util.tree_map(lambda p: jnp.expand_dims(p, -2), pieces)


def paired_substep(system_pair, drive_pair, layout, pieces, state: StepState, h_first, h, form):
    """Two substeps from the same state, of sizes h_first and h, as one substep on a
    stacked pair axis (one set of kernels instead of two): (the first's StepState,
    the second's, both converged)."""
    h2, pieces2 = jnp.stack([h_first, h]), pair_pieces(pieces)
    y2 = jnp.broadcast_to(state.y[:, None], (state.y.shape[0], 2, *state.y.shape[1:]))
    both, ok2 = substep(system_pair, drive_pair, layout, pieces2, StepState(y=y2, rows=state.rows), h2, form)
    return StepState(y=both.y[:, 0], rows=state.rows), StepState(y=both.y[:, 1], rows=state.rows), ok2[0] & ok2[1]


@checks.keywords
@dataclasses.dataclass(frozen=True)
class Newmark(Scheme):
    """Plain trapezoidal (Newmark average-acceleration) steps, 2nd order; adaptive
    runs estimate the error by step doubling (two half steps against one).

    Args:
        form: ``"discrete_gradient"`` (default) or ``"textbook"`` (``cubic=``: the same).
    """

    name = "newmark"
    fractions: tuple = (1.0,)

    @property
    def adaptive_fractions(self) -> tuple:
        return (0.5, 0.5)


@checks.keywords
@dataclasses.dataclass(frozen=True)
class Yoshida4(Scheme):
    """The 4th-order composition of three trapezoidal substeps (default), with the
    plain trapezoidal step over the same h as its embedded 2nd-order estimate.

    Args:
        form: ``"discrete_gradient"`` (default) or ``"textbook"`` (``cubic=``: the same).
    """

    name = "yoshida4"
    fractions: tuple = (YOSHIDA_G1, YOSHIDA_G0, YOSHIDA_G1)
    # the first substep (g1 h) and the embedded step (h) start from the same state
    pair_embedded = True


def with_pair_axis(tree):
    """Every leaf with a size-1 axis before its last (lane) axis: broadcasts against
    states of shape (rows, 2, lanes) in ``step_and_embedded``."""
    return jax.tree_util.tree_map(lambda a: jnp.expand_dims(a, -2) if jnp.ndim(a) else a, tree)


SCHEMES = {"yoshida4": Yoshida4, "newmark": Newmark}


def make_scheme(scheme, cubic: str | None = None) -> Scheme:
    """A ``Scheme`` from an instance or a name ("yoshida4", "newmark"), with the
    faces' ``cubic`` keyword (the elements' mean-force ``form``) when given.

    Raises:
        ValueError: an unknown name or form (naming ``cubic``).
    """
    if cubic is not None and cubic not in MEAN_FORMS:
        raise ValueError(f"cubic must be one of {MEAN_FORMS}, got {cubic!r}")
    if isinstance(scheme, Scheme):
        if cubic is not None and cubic != scheme.form:
            return dataclasses.replace(scheme, form=cubic)
        return scheme
    if scheme not in SCHEMES:
        raise ValueError(f"scheme must be one of {tuple(SCHEMES)} or a Scheme, got {scheme!r}")
    return SCHEMES[scheme](form=cubic or DISCRETE_GRADIENT)
