"""The flow map of a load-free system over a fixed number of steps, in physical
coordinates: what shooting methods (``nesjax.fep``'s periodic orbits) need of the
engine, built from the same step as ``solve`` (modal basis, Newton over the
``Element`` interface, the energy-conserving discrete gradient).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp

from nesjax.engine.layout import make_layout
from nesjax.engine.modal import analyse_structures, modal_lanes
from nesjax.engine.saving import physical
from nesjax.engine.schemes import Scheme, Yoshida4
from nesjax.engine.solve import make_drive
from nesjax.engine.stepper import StepState, block_form, rows_of
from nesjax.physics.system import System, batch_shape, flatten_batch


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FlowMap:
    """(q0, v0) -> (q, v) after ``n_steps`` steps of one design without loads; call it
    (``flow(q0, v0, duration, n_steps)``); a pytree, so it can be passed into ``jit``.

    Attributes:
        n_dof: coordinates of (q, v): the structure's, then one per NES.
    """

    layout: Any = dataclasses.field(metadata=dict(static=True))
    scheme: Any = dataclasses.field(metadata=dict(static=True))
    modal: Any = None
    step_system: Any = None
    drive: Any = None

    @property
    def n_dof(self) -> int:
        return self.layout.n_s + self.layout.n_nes

    def state(self, q, v) -> StepState:
        """The packed step state (one lane) of a physical state (q, v)."""
        lay = self.layout
        ns = lay.n_s
        y_f = jnp.concatenate([q[:ns], v[:ns]])
        z = self.modal.Vinv[..., 0] @ y_f.astype(self.modal.Vinv.dtype)
        chi = jnp.real(self.modal.U[..., 0] @ z)
        parts = [jnp.real(z), jnp.imag(z), q[ns:], v[ns:], chi, jnp.zeros(lay.n_loads), jnp.zeros(lay.n_nes),
                 jnp.zeros(lay.n_dampers), jnp.zeros(1)]  # fmt: skip
        return StepState(y=jnp.concatenate(parts)[:, None], rows=rows_of(lay, z.shape[0]))

    def __call__(self, q0, v0, duration, n_steps):
        """Integrate.

        Args:
            q0: initial coordinates, ``(n_dof,)``.
            v0: initial velocities, ``(n_dof,)``.
            duration: the time to integrate over (traced).
            n_steps: the number of equal steps (traced: one program for every count).

        Returns:
            ``(q, v)`` at ``duration``.
        """
        h = jnp.reshape(duration / n_steps, (1,))

        def body(_, st):
            return self.scheme.step(self.step_system, self.drive, self.layout, None, st, h)[0]

        state = jax.lax.fori_loop(0, n_steps, body, self.state(q0, v0))
        q, v = physical(self.modal, state, self.layout)
        return q[:, 0], v[:, 0]


def flow_map(system: System, scheme: Scheme | None = None) -> FlowMap:
    """The ``FlowMap`` of one load-free design.

    Args:
        system: one design (no batch axes); its loads are ignored.
        scheme: the step (default ``Yoshida4()``).

    Returns:
        A ``FlowMap``.

    Raises:
        ValueError: a batched system, or free rigid-body modes (the flow's modal
            basis needs every structure mode to oscillate).
    """
    if batch_shape(system) != ():
        raise ValueError("flow_map: give one design (no batch axes)")
    free = System(system.structure, system.nes, system.springs) if system.loads else system
    flat, _ = flatten_batch(free)
    n_rigid, _ = analyse_structures(flat.structure, 1)
    if n_rigid:
        raise ValueError("flow_map: structures with free rigid-body modes are not supported")
    layout = make_layout(free, n_rigid=0, pairs=True)
    modal, step_system, drive = _prepare(flat, layout)
    return FlowMap(layout=layout, scheme=Yoshida4() if scheme is None else scheme, modal=modal,
                   step_system=step_system, drive=drive)  # fmt: skip


@functools.partial(jax.jit, static_argnames=("layout",))
def _prepare(flat: System, layout):
    # compiled, as in ``solve``: the eigen-analysis is not run op by op
    modal = modal_lanes(flat, layout, 1.0)
    return modal, block_form(modal), make_drive(flat, layout, modal, jnp.ones(()))
