"""The input check every run makes: a design whose loads put no energy in has no E_NES
(E_d / W_in is undefined), and an incomplete load is named."""

from __future__ import annotations

import jax
import numpy as np

from nesjax.physics.system import System, batch_shape


def _has_tracer(tree) -> bool:
    return any(isinstance(v, jax.core.Tracer) for v in jax.tree_util.tree_leaves(tree))


def _motionless(system: System, ld):
    """True (per design) where a force load's point cannot move (a clamped or pinned
    point: its influence row is zero), so the load does no work; None if traced."""
    if _has_tracer((ld.at, system.structure)):
        return None  # traced: not checkable here
    return ~np.asarray(system.structure.can_move(ld.at))


def check_input(system: System) -> None:
    """ValueError when a design (lane) of ``system`` has no input at all (every force
    zero or at a point that cannot move, and no initial conditions): E_NES = E_d /
    W_in is then undefined. Traced values are not checked (those lanes report
    NO_INPUT)."""
    shape = batch_shape(system)
    none = np.ones(shape, bool)
    still = []
    for i, ld in enumerate(system.loads):
        try:
            z = ld.silent()
        except TypeError as e:
            raise TypeError(f"loads[{i}]: {e}") from None
        if z is not None and not ld.is_initial:
            m = _motionless(system, ld)
            if m is not None and np.any(m):
                still.append(f"loads[{i}] acts at {ld.at!r}, where {type(system.structure).__name__} cannot move")
            z = None if m is None else (z | m)
        if z is None:
            return
        none = none & np.broadcast_to(z, shape)
    if np.any(none):
        where = "" if none.ndim == 0 else f" at {int(np.count_nonzero(none))} of {none.size} design(s)"
        why = f" ({'; '.join(still)})" if still else ""
        raise ValueError(f"the loads put no energy in{where}{why}: every force is zero or acts where the "
                         "structure cannot move, and no initial condition: E_NES = E_d / W_in is undefined")
