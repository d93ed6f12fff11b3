"""A ``System``: a linear structure, nonlinear attachments and loads, as one pytree.

Coordinates of a system: the structure's own (``structure.dof_names``), then one
displacement per NES (``"w_s1"``, ...). Every leaf can be batched (leading axes,
broadcast together), mapped (``efficiency_map`` axes) and differentiated
(``e_nes_and_grad``), and is named by its path: ``structure.k1``, ``nes[0].alpha``,
``loads[1].amplitude``. A preset's names (the paper's ``k1``, ``alpha``, ...: see
``nesjax.params``) are aliases of paths, registered in ``ALIASES``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from nesjax.physics.elements import Element
from nesjax.physics.loads import Impulse, InitialConditions, Load
from nesjax.physics.structures import Structure
from nesjax.physics.tree import leaf_core_ndims, named_leaves, path_name, physics_dataclass, static

# Names that stand for leaf paths (name -> paths), filled by the presets that own them
# (``register_aliases``: the paper's ``nesjax.params`` at import); ``resolve`` reads it.
# Physics itself knows no preset.
ALIASES: dict[str, tuple[str, ...]] = {}


def register_aliases(table: Mapping[str, str | Sequence[str]]) -> None:
    """Let ``resolve`` (map axes, design variables, gradients, ``replace``) take each
    name of ``table`` for its leaf paths, on any system that has all of them.

    Args:
        table: ``{name: leaf path, or a sequence of them}``.

    Raises:
        ValueError: a name or path that is not a non-empty string, no paths, or a
            name already registered for other paths (nothing is registered then).
    """
    if not isinstance(table, Mapping):
        raise ValueError(f"register_aliases: table must be a mapping of names to leaf paths, got {table!r}")
    checked = {}
    for name, paths in table.items():
        paths = (paths,) if isinstance(paths, str) else tuple(paths) if isinstance(paths, Sequence) else ()
        if not isinstance(name, str) or not name or not paths \
                or not all(isinstance(p, str) and p for p in paths):  # fmt: skip
            raise ValueError(f"register_aliases: {name!r} must be a name for one or more leaf paths, got {paths!r}")
        if ALIASES.get(name, paths) != paths:
            raise ValueError(f"alias {name!r} already stands for {ALIASES[name]}, not {paths}")
        checked[name] = paths
    ALIASES.update(checked)


@physics_dataclass
class System:
    """A linear structure with NES, cubic springs and loads.

    Args:
        structure: a ``Structure`` (``FreeFreeBeam``, ``Oscillator``, ``Chain``,
            ``PinnedBeam``, ``CantileverBeam``, ``MatrixStructure``).
        nes: absorbers, elements with a mass of their own (``NES``, ``PolynomialNES``;
            a list: one or several, or none).
        springs: grounded elements (``CubicSpring``); ``nesjax.physics.elements``
            describes the ``Element`` interface.
        loads: force loads (``HalfSine``, ``Rectangular``, ``Harmonic``, ``Sampled``)
            and initial conditions (``Impulse``, ``InitialConditions``).

    Raises:
        ValueError: an attachment or load at an unknown point or off the structure,
            bad values (named by path), batch shapes that do not broadcast.
    """

    structure: Any
    nes: tuple = ()
    springs: tuple = ()
    loads: tuple = ()
    labels: tuple = static(())

    def __init__(self, structure, nes: Sequence = (), springs: Sequence = (), loads: Sequence = ()):
        object.__setattr__(self, "structure", structure)
        object.__setattr__(self, "nes", _parts("nes", nes, Element))
        object.__setattr__(self, "springs", _parts("springs", springs, Element))
        object.__setattr__(self, "loads", _parts("loads", loads, Load))
        object.__setattr__(self, "labels", ())
        self.check()

    # -- validation -----------------------------------------------------------------
    def check(self) -> None:
        """Validate the parts (run by the constructor and by ``replace``).

        Raises:
            ValueError: naming the part and the parameter at fault.
        """
        if not isinstance(self.structure, Structure):
            raise ValueError(f"System.structure must be a nesjax structure, got {type(self.structure).__name__}")
        for name, items, kind in (("nes", self.nes, "an absorber element (NES, PolynomialNES)"),
                                  ("springs", self.springs, "a grounded element (CubicSpring)"),
                                  ("loads", self.loads, "a Load")):  # fmt: skip
            for i, item in enumerate(items):
                ok = isinstance(item, Load) if name == "loads" else \
                    isinstance(item, Element) and item.grounded == (name == "springs")  # fmt: skip
                if not ok:
                    raise ValueError(f"System.{name}[{i}] must be {kind}, got {type(item).__name__}")
        self.structure.check()
        for i, item in enumerate(self.nes):
            item.check(f"nes[{i}]")
            self.structure.check_point(item.at, f"nes[{i}].at")
        for i, item in enumerate(self.springs):
            item.check(f"springs[{i}]")
            self.structure.check_point(item.at, f"springs[{i}].at")
        for i, item in enumerate(self.loads):
            item.check(f"loads[{i}]")
            if isinstance(item, InitialConditions):
                for field in ("displacement", "velocity"):
                    v = getattr(item, field)
                    if v is not None and np.shape(v)[-1] != self.n_dof:
                        raise ValueError(f"loads[{i}].{field} needs {self.n_dof} entries ({', '.join(self.dof_names)}),"
                                         f" got {np.shape(v)[-1]}")  # fmt: skip
            else:
                self.structure.check_point(item.at, f"loads[{i}].at")
        batch_shape(self)  # raises when the batch shapes do not broadcast

    # -- plain data -----------------------------------------------------------------
    def to_dict(self) -> dict:
        """The system as plain data (the ``nesjax-system/1`` format of
        ``nesjax.physics.plain``; JSON-ready).

        Returns:
            ``{"format", "structure", "nes", "springs", "loads"}``.
        """
        from nesjax.physics.plain import parts_to_dict

        return parts_to_dict(self)

    @staticmethod
    def from_dict(data: dict) -> System:
        """The system a ``to_dict`` dict (or a hand-written one) describes.

        Args:
            data: the dict.

        Returns:
            A ``System``.

        Raises:
            ValueError: another format, unknown parts or fields, bad values (named).
        """
        from nesjax.physics.plain import system_parts

        return System(**system_parts(data))

    # -- coordinates ----------------------------------------------------------------
    @property
    def n_dof(self) -> int:
        return self.structure.n_dof + len(self.nes)

    @property
    def dof_names(self) -> tuple[str, ...]:
        return tuple(self.structure.dof_names) + tuple(f"w_s{i + 1}" for i in range(len(self.nes)))

    @property
    def force_loads(self) -> tuple:
        return tuple(ld for ld in self.loads if not ld.is_initial)

    @property
    def initial_loads(self) -> tuple:
        return tuple(ld for ld in self.loads if ld.is_initial)

    def matrices(self):
        """Full (M, C, K) over all coordinates, the linear terms of every element's law
        and the NES dampers included (``Element.linear_coefficient``; the rest of the
        laws is ``nonlinear_force``).

        Returns:
            (M, C, K), each ``(n_dof, n_dof)``: the structure's coordinates first,
            then one per NES.
        """
        Ms, Cs, Ks = self.structure.matrices()
        ns, k = self.structure.n_dof, len(self.nes)
        n = ns + k
        M = jnp.zeros((n, n)).at[:ns, :ns].set(Ms)
        C = jnp.zeros((n, n)).at[:ns, :ns].set(Cs)
        K = jnp.zeros((n, n)).at[:ns, :ns].set(Ks)
        for j, nes in enumerate(self.nes):
            s = self.nes_direction(j)
            M = M.at[ns + j, ns + j].set(nes.mass)
            C = C + nes.damping * jnp.outer(s, s)
            K = K + nes.linear_coefficient() * jnp.outer(s, s)
        for sp in self.springs:
            b = self.point_row(sp.at)
            K = K + sp.linear_coefficient() * jnp.outer(b, b)
        return M, C, K

    def point_row(self, at):
        """The row b of a structure point over all coordinates: w(at) = b @ q.

        Args:
            at: a point name or (beams) a position.

        Returns:
            A ``(n_dof,)`` JAX array (zero in the NES columns).
        """
        return jnp.concatenate([self.structure.point_row(at), jnp.zeros(len(self.nes))])

    def nes_direction(self, j: int):
        """The direction s_j of NES j: its stretch is delta_j = s_j @ q.

        Args:
            j: index into ``nes``.

        Returns:
            A ``(n_dof,)`` JAX array.
        """
        s = self.point_row(self.nes[j].at)
        return s.at[self.structure.n_dof + j].add(-1.0)

    def nonlinear_force(self, q):
        """The forces of every element beside K (``Element.nonlinear_force``, e.g.
        alpha delta^3), on all coordinates (for the reference integrator, FEP, FRC).

        Args:
            q: ``(n_dof,)`` coordinates.

        Returns:
            A ``(n_dof,)`` JAX array.
        """
        f = jnp.zeros(self.n_dof)
        for j, nes in enumerate(self.nes):
            s = self.nes_direction(j)
            f = f + nes.nonlinear_force(s @ q) * s
        for sp in self.springs:
            b = self.point_row(sp.at)
            f = f + sp.nonlinear_force(b @ q) * b
        return f

    def potential(self, q):
        """Elastic energy: 1/2 q^T K q plus every element's nonlinear potential
        (alpha delta^4 / 4 for a cubic one).

        Args:
            q: ``(n_dof,)`` coordinates.

        Returns:
            A scalar.
        """
        _, _, K = self.matrices()
        e = 0.5 * q @ K @ q
        for j, nes in enumerate(self.nes):
            e = e + nes.nonlinear_potential(self.nes_direction(j) @ q)
        for sp in self.springs:
            e = e + sp.nonlinear_potential(self.point_row(sp.at) @ q)
        return e

    def initial_state(self):
        """The initial state from the initial-condition loads: impulses give
        v0 = M^-1 b I.

        Returns:
            (q0, v0), each ``(n_dof,)``; zeros without initial-condition loads.
        """
        M, _, _ = self.matrices()
        q0, v0 = jnp.zeros(self.n_dof), jnp.zeros(self.n_dof)
        for ld in self.initial_loads:
            if isinstance(ld, Impulse):
                v0 = v0 + jnp.linalg.solve(M, self.point_row(ld.at) * ld.impulse)
            else:
                if ld.displacement is not None:
                    q0 = q0 + jnp.asarray(ld.displacement, jnp.float64)
                if ld.velocity is not None:
                    v0 = v0 + jnp.asarray(ld.velocity, jnp.float64)
        return q0, v0

    def check_stable_rest(self, study: str) -> None:
        """ValueError when an element's rest position (stretch 0) is an unstable
        equilibrium (a negative linear coefficient: the bistable NES): the branches of
        periodic orbits that ``study`` continues from the linear modes at rest do not
        exist there (every orbit near rest leaves it for one of the wells).

        Args:
            study: the caller's name, for the message (``"fep"``).

        Raises:
            ValueError: naming the element and its negative linear coefficient.
        """
        for name, elements in (("nes", self.nes), ("springs", self.springs)):
            for j, el in enumerate(elements):
                k = el.linear_coefficient()
                if isinstance(k, jax.core.Tracer) or not np.any(np.asarray(k) < 0):
                    continue
                field = "k1" if hasattr(el, "k1") else "linear_stiffness"
                raise ValueError(f"{study}: {name}[{j}].{field} = {float(np.min(k)):g} < 0 makes rest an unstable "
                                 "equilibrium (a bistable element, its wells away from 0): the branch from the "
                                 "linear modes at rest does not exist; nesjax continues from rest only. Simulate "
                                 "the transient (nesjax.simulate) to follow the wells")  # fmt: skip

    def undamped(self) -> System:
        """The conservative system (what a frequency-energy plot is drawn for).

        Returns:
            A ``System`` with every damper (structure and NES) removed and no loads.
        """
        out = object.__new__(System)
        object.__setattr__(out, "structure", self.structure.undamped())
        object.__setattr__(out, "nes", tuple(dataclasses.replace(n, damping=0.0) for n in self.nes))
        object.__setattr__(out, "springs", self.springs)
        object.__setattr__(out, "loads", ())
        object.__setattr__(out, "labels", ())
        return out

    # -- leaves by name -------------------------------------------------------------
    def leaf_names(self) -> tuple[str, ...]:
        """Paths of every leaf.

        Returns:
            Names such as ``structure.k1``, ``nes[0].alpha``, ``loads[1].amplitude``,
            in leaf order (what ``get``, ``replace`` and map axes accept).
        """
        return tuple(named_leaves(self))

    def to_floats(self) -> dict:
        """Host-side plain values by leaf path, for JSON and reports (as
        ``Params.to_floats``).

        Returns:
            ``{leaf path: float, or nested lists for arrays}``.
        """
        return {k: np.asarray(v).tolist() for k, v in named_leaves(self).items()}

    def get(self, name: str):
        """The leaf at a path.

        Args:
            name: a leaf path (``"nes[0].alpha"``) or, for a system made by
                ``Params.to_system``, a paper alias (``"alpha"``).

        Returns:
            The leaf's value.

        Raises:
            ValueError: for an unknown path, listing the known ones.
        """
        paths = resolve(self, name)
        return named_leaves(self)[paths[0]]

    def replace(self, **changes) -> System:
        """A copy with leaves changed.

        Args:
            **changes: new values by leaf path (``system.replace(**{"nes[0].alpha": 900})``)
                or paper alias (``alpha=900``).

        Returns:
            A new, validated ``System``.

        Raises:
            ValueError: for an unknown path or an invalid value.
        """
        out = with_leaves(self, changes)
        out.check()
        return out


def resolve(system: System, name: str, what: str = "leaf") -> tuple[str, ...]:
    """Leaf paths a name stands for: itself, or a paper alias (``k`` -> both supports).

    Raises:
        ValueError: the name matches no leaf of this system.
    """
    leaves = named_leaves(system)
    if name in leaves:
        return (name,)
    if name in ALIASES and all(p in leaves for p in ALIASES[name]):
        return ALIASES[name]
    close = [n for n in leaves if n.split(".")[-1] == name.split(".")[-1]]
    hint = f"; did you mean {', '.join(close)}?" if close else ""
    paper = [a for a, paths in ALIASES.items() if all(p in leaves for p in paths)]
    also = f" (or the paper's names {', '.join(paper)})" if paper else ""
    raise ValueError(f"unknown {what} {name!r} of this system; its leaves are {', '.join(leaves)}{also}{hint}")


def with_leaves(system: System, changes: Mapping[str, Any]) -> System:
    """``system`` with leaves replaced by path or alias (no validation: values may be
    tracers). A numeric position replaces a point name only if the leaf exists."""
    flat, treedef = jax.tree_util.tree_flatten_with_path(system)
    index = {path_name(p): i for i, (p, _) in enumerate(flat)}
    values = [v for _, v in flat]
    for name, value in changes.items():
        for path in resolve(system, name):
            values[index[path]] = value
    return jax.tree_util.tree_unflatten(treedef, values)


def linear_modes(M, K):
    """Undamped eigenpairs of K y = omega^2 M y (M symmetric positive definite): the one
    eigen-analysis behind ``nj.natural_frequencies``, ``nj.mode_shapes`` and the FEP's
    starting modes. Differentiable (JAX).

    Args:
        M: (n, n) mass matrix.
        K: (n, n) stiffness matrix.

    Returns:
        ``(omega, Y)``: n angular frequencies ascending (rigid-body modes at 0) and the
        M-orthonormal mode shapes as columns.
    """
    M, K = jnp.asarray(M, jnp.float64), jnp.asarray(K, jnp.float64)
    L = jnp.linalg.cholesky(M)
    Linv = jax.scipy.linalg.solve_triangular(L, jnp.eye(M.shape[0]), lower=True)
    lam, y = jnp.linalg.eigh(Linv @ K @ Linv.T)
    return jnp.sqrt(jnp.clip(lam, 0.0, None)), Linv.T @ y


def _parts(name: str, value, kind) -> tuple:
    """A list of parts as a tuple; one part alone is a list of one."""
    if isinstance(value, kind):
        return (value,)
    try:
        return tuple(value)
    except TypeError:
        raise ValueError(f"System.{name} must be a list of {kind.__name__} objects, got {type(value).__name__}") from None


def batch_shape(tree) -> tuple[int, ...]:
    """Broadcast batch shape of a system's (or any physics pytree's) leaves.

    Raises:
        ValueError: naming the leaves whose batch shapes do not broadcast.
    """
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    cores = leaf_core_ndims(tree)
    shapes = {}
    for (path, leaf), core in zip(flat, cores):
        shape = np.shape(leaf)
        shapes[path_name(path)] = shape[: len(shape) - core] if core else shape
    try:
        return tuple(np.broadcast_shapes(*shapes.values())) if shapes else ()
    except ValueError:
        batched = {n: s for n, s in shapes.items() if s}
        raise ValueError(f"the batch shapes of the system's leaves do not broadcast together: {batched}") from None


def flatten_batch(system: System, n_pad: int = 0) -> tuple[System, tuple[int, ...]]:
    """Every leaf broadcast to the batch shape and flattened to one lane axis (the
    first; core axes kept), with ``n_pad`` copies of the last design appended; returns
    (flat system, batch shape). Concrete leaves stay NumPy (no device work)."""
    shape = batch_shape(system)
    n = int(np.prod(shape))
    flat, treedef = jax.tree_util.tree_flatten(system)
    cores = leaf_core_ndims(system)
    out = []
    for leaf, core in zip(flat, cores):
        leaf_shape = np.shape(leaf)
        core_shape = leaf_shape[len(leaf_shape) - core :] if core else ()
        if isinstance(leaf, jax.core.Tracer):
            a = jnp.broadcast_to(jnp.asarray(leaf, jnp.float64), shape + core_shape).reshape((n,) + core_shape)
        else:
            a = np.broadcast_to(np.asarray(leaf, np.float64), shape + core_shape).reshape((n,) + core_shape)
            if n_pad:
                a = np.concatenate([a, np.repeat(a[-1:], n_pad, axis=0)])
        out.append(a)
    return jax.tree_util.tree_unflatten(treedef, out), shape


def lane(system: System, i: int) -> System:
    """Design i of a flat (lanes-first) system."""
    return jax.tree_util.tree_map(lambda a: a[i], system)


