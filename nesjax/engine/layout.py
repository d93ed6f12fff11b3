"""The static layout of a system for the integrator: which point rows it needs, which
load, damper and attachment each row serves, and the shape of the packed state.

Rows are the linear functionals w = b . q the step evaluates: one per distinct point
used by a force load, an attachment or a structure damper. Points given by name are
shared (a load and a damper at ``"x1"`` use one row); a position given as a number
(a leaf, which may be mapped or differentiated) has a row of its own. Rows that take
forces (loads, attachments) come first, damper-only rows last.

Everything here is hashable and fixed per compile: changing it recompiles.
"""

from __future__ import annotations

from typing import NamedTuple

from nesjax.physics.system import System


class Layout(NamedTuple):
    """Shapes and row assignments (static)."""

    structure: str  # the structure's class name (for messages)
    n_s: int  # structure coordinates
    n_rigid: int  # free rigid-body modes (K and C both singular on them)
    pairs: bool  # one eigenvalue per complex-conjugate pair (all flexible modes underdamped)
    n_rows: int  # point rows
    n_force_rows: int  # rows that take forces (the first ones)
    load_rows: tuple[int, ...]  # per force load
    load_kinds: tuple[str, ...]  # per force load: its class name
    damper_rows: tuple[int, ...]  # per structure damper
    nes_rows: tuple[int, ...]  # per NES
    spring_rows: tuple[int, ...]  # per cubic spring
    row_points: tuple  # per row: the point name, or None (a position)
    n_initial: int  # initial-condition loads (their energy is booked as input at t = 0)
    row_labels: tuple = ()  # per row: the point name, or what the row belongs to ("nes[0].at")
    element_kinds: tuple[str, ...] = ()  # per element (NES first, then springs): its class name
    # per element: its optional coefficient fields that are zero in every run (never built)
    absent_terms: tuple[tuple[str, ...], ...] = ()

    @property
    def n_nes(self) -> int:
        return len(self.nes_rows)

    @property
    def n_elements(self) -> int:
        """Nonlinear elements: the NES first, then the springs."""
        return len(self.nes_rows) + len(self.spring_rows)

    @property
    def element_rows(self) -> tuple[int, ...]:
        return self.nes_rows + self.spring_rows

    @property
    def n_loads(self) -> int:
        return len(self.load_rows)

    @property
    def n_dampers(self) -> int:
        return len(self.damper_rows)


def _maybe_nonzero(value) -> bool:
    import jax
    import numpy as np

    if isinstance(value, jax.core.Tracer):
        return True
    return bool(np.any(np.asarray(value) != 0))


def make_layout(system: System, *, n_rigid: int, pairs: bool, keep: tuple[str, ...] = ()) -> Layout:
    """The rows of ``system`` (see the module docstring); ``keep``: leaf paths that are
    differentiated, whose terms are built even where their value is zero."""
    keys: list = []
    points: list = []

    labels: list = []

    def row(at, owner):
        key = ("name", at) if isinstance(at, str) else owner
        if key not in keys:
            keys.append(key)
            points.append(at if isinstance(at, str) else None)
            labels.append(at if isinstance(at, str) else _label(owner, system))
        return keys.index(key)

    force_loads = system.force_loads
    elements = system.nes + system.springs
    paths = [f"nes[{j}]" for j in range(len(system.nes))] + [f"springs[{j}]" for j in range(len(system.springs))]
    load_rows = tuple(row(ld.at, ("load", i)) for i, ld in enumerate(force_loads))
    nes_rows = tuple(row(n.at, ("nes", j)) for j, n in enumerate(system.nes))
    spring_rows = tuple(row(sp.at, ("spring", j)) for j, sp in enumerate(system.springs))
    n_force = len(keys)
    damper_points = system.structure.damper_points()
    damper_rows = tuple(row(p, ("damper", d)) if p is not None else row(0.0, ("damper", d))
                        for d, p in enumerate(damper_points))  # fmt: skip
    return Layout(
        structure=type(system.structure).__name__, n_s=system.structure.n_dof, n_rigid=int(n_rigid),
        pairs=bool(pairs), n_rows=len(keys), n_force_rows=n_force, load_rows=load_rows,
        load_kinds=tuple(type(ld).__name__ for ld in force_loads), damper_rows=damper_rows,
        nes_rows=nes_rows, spring_rows=spring_rows, row_points=tuple(points), row_labels=tuple(labels),
        n_initial=len(system.initial_loads),
        element_kinds=tuple(type(el).__name__ for el in elements),
        absent_terms=tuple(tuple(f for f in el.optional if not _maybe_nonzero(getattr(el, f))
                                 and f"{path}.{f}" not in keep) for el, path in zip(elements, paths)),
    )  # fmt: skip


def _label(owner, system: System) -> str:
    kind, i = owner
    if kind == "load":
        i = system.loads.index(system.force_loads[i])
        return f"loads[{i}].at"
    if kind == "damper":
        return system.structure.damper_names()[i]
    return f"{'nes' if kind == 'nes' else 'springs'}[{i}].at"


def row_vectors(system: System, layout: Layout):
    """The (n_rows, n_s) influence rows of one design, in layout order."""
    import jax.numpy as jnp

    st = system.structure
    rows = [None] * layout.n_rows
    for ld, r in zip(system.force_loads, layout.load_rows):
        rows[r] = st.point_row(ld.at)
    for n, r in zip(system.nes, layout.nes_rows):
        rows[r] = st.point_row(n.at)
    for sp, r in zip(system.springs, layout.spring_rows):
        rows[r] = st.point_row(sp.at)
    _, damper_rows = st.dampers()
    for d, r in enumerate(layout.damper_rows):
        if rows[r] is None:
            rows[r] = damper_rows[d]
    return jnp.stack(rows) if rows else jnp.zeros((0, layout.n_s))
