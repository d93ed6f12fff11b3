"""Step-size controllers: the E_NES-tied adaptive controller, and fixed steps.

A controller sees a proposed step (the scheme's result and its embedded estimate) and
decides: accept or reject, and the next step size. Its tolerances are traced values
(changing them does not recompile); its shape constants are static fields.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from nesjax import checks
from nesjax.engine.stepper import StepState, StepSystem, msum

DEFAULT_RTOL = 1.1e-3  # tuned on the 64 reference points: E_NES error <= 6.1e-4 there
# lockstep runs (maps, batches): every lane is stepped at least as finely as its own error asks;
# chosen on the cost-against-honesty curve of the 16 x 16 reference grid (benchmarks/pareto_maps.py):
# the loosest tolerance tried with no point off by more than 1e-3 without a flag
LOCKSTEP_RTOL = 6e-3


class Controller:
    """The contract of a step-size controller (``solve(..., controller=...)``).

    A controller is a frozen dataclass registered as a pytree: tolerances and step
    sizes are leaves (traced: changing them does not recompile), shape constants
    static fields. Every controller gives ``adaptive``, ``checked``, ``coarse`` and
    ``dt_max``; an adaptive one (``adaptive = True``) also ``dt0``, ``dt_min``,
    ``rtol``, ``error_ratio`` and ``next_step``, a fixed one (``adaptive = False``)
    ``dt``. ``EnesController`` and ``FixedStep`` are the two nesjax ships.
    """

    adaptive: bool = True

    def checked(self) -> Controller:
        """The controller validated on the host, before any compile (``ValueError``
        naming a bad value)."""
        raise NotImplementedError

    def coarse(self, factor: float) -> Controller:
        """The companion of an error estimate: the same controller ``factor`` times
        looser."""
        raise NotImplementedError

    def error_ratio(self, system: StepSystem, drive, layout, high: StepState, low: StepState, h, w_ref):
        """(error / allowed, local error per unit energy) per lane: accept where the
        ratio <= 1 (adaptive controllers)."""
        raise NotImplementedError

    def next_step(self, ratio, accept, h):
        """The next step size per lane (adaptive controllers)."""
        raise NotImplementedError


@jax.tree_util.register_dataclass
@checks.keywords
@dataclasses.dataclass(frozen=True)
class EnesController(Controller):
    """Adaptive steps with a local error measure tied to E_NES.

    The measure: the difference between the step and its embedded lower-order step,
    expressed as the energy it can move (dissipation and input-work increments, plus
    2 sqrt(E_stored) times the energy norm of the state difference, weighted by the
    attachments' share of the dissipation so far, plus the cubic springs' share), per
    unit of the run's energy scale (``ModalSystem.w_scale``, the loads' energy in the
    linear structure, or the input work so far where larger). A step is accepted when
    it is below rtol sqrt(h / t_ref): between error per step and error per unit time
    (the estimate is that of the 2nd-order embedded step, while the 4th-order result
    kept improves faster as h falls; on the 64 reference points the square root gave
    the same worst error with about 30 % fewer steps than rtol h).

    Args:
        rtol: tolerance, in (0, 1).
        dt0: first step.
        dt_min: smallest step.
        dt_max: largest step.
        safety: step-size safety factor (static).
        grow_max: largest growth of a step (static).
        shrink_min: smallest shrink factor of a rejected step (static).
        t_ref: time scale of the allowed error (static).
        order: the error ratio scales as h^order (static).
    """

    rtol: Any = DEFAULT_RTOL
    dt0: Any = 1e-4
    dt_min: Any = 1e-9
    dt_max: Any = 0.05
    safety: float = dataclasses.field(default=0.9, metadata=dict(static=True))
    grow_max: float = dataclasses.field(default=4.0, metadata=dict(static=True))
    shrink_min: float = dataclasses.field(default=0.2, metadata=dict(static=True))
    t_ref: float = dataclasses.field(default=1.0, metadata=dict(static=True))
    order: float = dataclasses.field(default=2.5, metadata=dict(static=True))

    adaptive = True

    def checked(self) -> EnesController:
        """Validated on the host (before any compile).

        Returns:
            The controller with its fields as floats.

        Raises:
            ValueError: naming the bad tolerance or step size.
        """
        rtol = checks.positive("rtol", self.rtol)
        if rtol >= 1:
            raise ValueError(f"rtol must be in (0, 1), got {self.rtol!r}")
        dt_min, dt_max = checks.positive("dt_min", self.dt_min), checks.positive("dt_max", self.dt_max)
        if dt_min >= dt_max:
            raise ValueError(f"dt_min ({dt_min}) must be < dt_max ({dt_max})")
        dt0 = min(max(checks.positive("dt0", self.dt0), dt_min), dt_max)
        return dataclasses.replace(self, rtol=rtol, dt0=dt0, dt_min=dt_min, dt_max=dt_max)

    def coarse(self, factor: float) -> EnesController:
        """The companion of an error estimate: rtol x factor and dt_max x the step
        growth that allows (a run pinned at dt_max is still compared with a coarser
        one).

        Args:
            factor: how much looser (> 1).

        Returns:
            The coarser controller.
        """
        return dataclasses.replace(self, rtol=self.rtol * factor, dt_max=self.dt_max * factor ** (1.0 / self.order))

    def error_ratio(self, system: StepSystem, drive, layout, high: StepState, low: StepState, h, w_ref):
        """The step's error against what is allowed; accept when the ratio <= 1.

        Args:
            system: the run's ``StepSystem``.
            drive: the run's ``StepInputs``.
            layout: the run's ``Layout``.
            high: the step's result.
            low: the embedded lower-order result.
            h: step sizes, one per lane.
            w_ref: the run's energy scale, per lane.

        Returns:
            ``(ratio, local)``: error / allowed (inf where not finite) and the local
            error per unit energy, per lane.
        """
        norm2 = msum(system.weight * (high.zb - low.zb) ** 2)
        if layout.n_rigid:
            norm2 = norm2 + 0.5 * msum((high.va - low.va) ** 2)
        if layout.n_nes:
            norm2 = norm2 + 0.5 * msum(drive.ms * (high.vs - low.vs) ** 2)
        work = high.work + drive.e0  # initial-condition energy counts as input
        stored = jnp.maximum(work - high.e_d - high.e_damp, 0.0)
        # A state error reaches E_NES only through the attachments: weight it by their
        # share of the dissipation so far (a structure whose energy goes to its own
        # dampers can carry larger state errors at no cost in E_NES).
        share = (high.e_d + 1e-3 * work) / (high.e_d + high.e_damp + 1e-3 * work + 1e-300)
        moved = jnp.abs(high.e_d - low.e_d) + jnp.abs(high.work - low.work) + 2.0 * share * jnp.sqrt(stored * norm2)
        for j, row in enumerate(layout.element_rows):
            d_high = high.chi[row] - (high.ws[j] if j < layout.n_nes else 0.0)
            d_low = low.chi[row] - (low.ws[j] if j < layout.n_nes else 0.0)
            moved = moved + jnp.abs(drive.elements[j].force(d_high) * (d_high - d_low))
        # nothing moved (no input yet): no error, whatever the scale
        local = jnp.where(moved > 0, moved / jnp.where(w_ref > 0, w_ref, 1.0), 0.0)
        ratio = local / (self.rtol * jnp.sqrt(jnp.abs(h) / self.t_ref))
        return jnp.where(jnp.isfinite(ratio), ratio, jnp.inf), local

    def next_step(self, ratio, accept, h):
        """The next step size.

        Args:
            ratio: the step's error ratio.
            accept: whether the step was accepted (a rejected one at least halves h).
            h: the step's size.

        Returns:
            The next step size, clipped to [dt_min, dt_max].
        """
        factor = jnp.clip(self.safety * ratio ** (-1.0 / self.order), self.shrink_min, self.grow_max)
        factor = jnp.where(accept, factor, jnp.minimum(factor, 0.5))
        return jnp.clip(h * factor, self.dt_min, self.dt_max)


@jax.tree_util.register_dataclass
@checks.keywords
@dataclasses.dataclass(frozen=True)
class FixedStep(Controller):
    """Constant steps of size ``dt`` (pulse ends and other load breaks are still step
    boundaries: a step before one is shortened to land on it).

    Args:
        dt: the step, > 0.
    """

    dt: Any = 1e-3

    adaptive = False

    def checked(self) -> FixedStep:
        """Validated on the host (before any compile).

        Returns:
            The controller with ``dt`` as a float.

        Raises:
            ValueError: for a step that is not finite and > 0.
        """
        return dataclasses.replace(self, dt=checks.positive("dt", self.dt))

    def coarse(self, factor: float) -> FixedStep:
        """Twice the step (the companion run of an error estimate).

        Args:
            factor: unused (a fixed-step run's companion always doubles dt).

        Returns:
            The coarser controller.
        """
        return dataclasses.replace(self, dt=self.dt * 2.0)

    @property
    def dt_max(self):
        return self.dt


def check_controller(controller) -> None:
    """``TypeError`` naming ``controller`` unless it is a ``Controller``."""
    if not isinstance(controller, Controller):
        raise TypeError(f"controller must be EnesController(...), FixedStep(dt) or another "
                        f"nesjax.engine.Controller, got {type(controller).__name__}")  # fmt: skip


def make_controller(*, rtol=DEFAULT_RTOL, dt=None, dt0=None, dt_min=1e-9, dt_max=0.05, controller=None):
    """The run's controller: ``controller`` as given (a ``Controller``), else
    ``FixedStep(dt)`` when ``dt`` is given, else ``EnesController`` (``rtol`` None:
    ``DEFAULT_RTOL``); validated. The faces' keywords are this shortcut, written once.

    Raises:
        TypeError: ``controller`` is not a ``Controller``.
        ValueError: a bad tolerance or step size, named; ``controller`` together with
            one of the keywords it replaces.
    """
    if controller is not None:
        check_controller(controller)
        given = [name for name, value, default in (("rtol", rtol, DEFAULT_RTOL), ("dt", dt, None), ("dt0", dt0, None),
                                                   ("dt_min", dt_min, 1e-9), ("dt_max", dt_max, 0.05))
                 if value is not None and value != default]  # fmt: skip
        if given:
            raise ValueError(f"give either controller= or {given[0]}=, not both (the controller holds its "
                             "tolerances and step sizes)")  # fmt: skip
        return controller.checked()
    if rtol is None:
        rtol = DEFAULT_RTOL
    if dt is not None:
        return FixedStep(dt=dt).checked()
    return EnesController(rtol=rtol, dt0=1e-4 if dt0 is None else dt0, dt_min=dt_min, dt_max=dt_max).checked()
