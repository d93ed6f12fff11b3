"""Map axes and rules: the grid of a ``System``'s leaf paths (the paper's names are
aliases of them); ``grid_points`` gives the same grid as ``Params``."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import jax
import numpy as np

from nesjax.params import (
    PAPER_PATHS,
    SHORTHANDS,
    Params,
    as_system,
    expand_shorthands,
    in_form_of,
    system_function,
)
from nesjax.physics import System
from nesjax.physics.system import flatten_batch, resolve, with_leaves
from nesjax.physics.tree import named_leaves

AXIS_ALIASES = tuple(SHORTHANDS)  # k, c, A, T: both edges


def fig5_rule(model):
    """The paper's Fig. 5 scaling, per point: k1 = k2 = k, A1 = A2 = 0.5 k and
    T1 = T2 = 0.1 * 2 pi / omega_1(k), with k taken from k1.

    Args:
        model: a batch of points, as ``Params`` (``k1 == k2``) or as a ``System`` with
            the paper's supports and two shocks (the leaves ``k``, ``A``, ``T`` stand
            for: ``nesjax.params.PAPER_PATHS``).

    Returns:
        The points with k, A and T set by the rule, in the form given.

    Raises:
        ValueError: if k1 and k2 differ, or the system has no such leaves.
    """
    return in_form_of(model, _fig5(as_system(model)))


def _fig5(system: System) -> System:
    from nesjax.linear import natural_frequencies

    try:
        for name in ("k", "A", "T"):
            resolve(system, name)
    except ValueError:
        raise ValueError("rule 'fig5' needs the paper's two supports and two shocks (k1, k2, A1, A2, T1, T2); "
                         "for another system give a function System -> System") from None  # fmt: skip
    leaves = named_leaves(system)
    k1 = np.asarray(leaves[PAPER_PATHS["k1"]], float)
    if not np.array_equal(np.broadcast_to(k1, np.shape(leaves[PAPER_PATHS["k2"]])),
                          np.asarray(leaves[PAPER_PATHS["k2"]], float)):  # fmt: skip
        raise ValueError("rule 'fig5' needs k1 == k2 (use the axis 'k')")
    ks, inverse = np.unique(np.ravel(k1), return_inverse=True)
    base = jax.tree_util.tree_map(lambda v: np.ravel(np.asarray(v, float))[0], system)  # omega_1 needs one design
    w1 = np.array([float(natural_frequencies(with_leaves(base, {"k": float(k)}))[0]) for k in ks])
    period = (0.1 * 2 * np.pi / w1)[inverse].reshape(k1.shape)
    return with_leaves(system, {"k": k1, "A": 0.5 * k1, "T": period})


RULES: dict[str, Callable] = {"fig5": fig5_rule}  # each takes and gives Params or a System


# ------------------------------------------------------------------------------ grid


def check_axes(axes: Mapping[str, Any], system: System) -> dict[str, np.ndarray]:
    """{name: float array}, each name a leaf of ``system`` (or an alias), each axis
    1-D, finite, non-empty, without repeats; ``ValueError`` naming the axis."""
    if not isinstance(axes, Mapping) or not axes:
        raise ValueError("axes must be a non-empty mapping {parameter name: 1-D values}")
    out = {}
    for name, values in axes.items():
        resolve(system, name, what="axis")  # ValueError naming the leaves when unknown
        raw = np.asarray(values)
        if raw.dtype.kind not in "iuf":
            raise ValueError(f"axis {name!r} must hold real numbers, got {values!r}")
        arr = raw.astype(float)
        if arr.ndim != 1:
            raise ValueError(f"axis {name!r} must be 1-D, got shape {arr.shape}")
        if arr.size == 0:
            raise ValueError(f"axis {name!r} is empty")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"axis {name!r} has non-finite values")
        if np.unique(arr).size != arr.size:
            raise ValueError(f"axis {name!r} has repeated values")
        out[name] = arr
    fields = [f for n in out for f in resolve(system, n)]
    if len(fields) != len(set(fields)):
        raise ValueError(f"axes {list(out)} set the same parameter twice")
    return out


def grid_points(params: Params, axes: Mapping[str, Any], rule=None) -> tuple[dict[str, np.ndarray], Params]:
    """The flat grid of the paper's model: (checked axes, Params with every field of
    shape (n_points,)), as ``system_grid`` makes it.

    Points are in C order of the axes (the last axis varies fastest)."""
    axes, flat, _ = system_grid(as_system(params), axes, system_function(rule, params),
                                check=lambda points: in_form_of(params, points))  # fmt: skip
    return axes, Params.from_system(flat)


def system_grid(system: System, axes: Mapping[str, Any] | None, rule=None, check: Callable | None = None):
    """The flat grid of a ``System``: (checked axes, flat lanes-first System, n).

    Args:
        system: the base design (single), or a list of designs (leaves with one batch
            axis) when ``axes`` is None.
        axes: {leaf path or paper alias: 1-D values}, C order (the last varies fastest).
        rule: a name in ``RULES`` or a function System -> System (flat, one value per
            point).
        check: called on the points before the system's own checks (the faces check
            in the user's terms: ``nesjax.params.in_form_of``).
    """
    from nesjax.physics.system import batch_shape

    if axes is None:
        shape = batch_shape(system)
        if shape == ():
            raise ValueError("axes is required, e.g. {'alpha': np.geomspace(50, 2000, 64)} (or give a list of "
                             "designs: leaves with one batch axis)")  # fmt: skip
        if len(shape) != 1:
            raise ValueError("a list of designs needs leaves with one batch axis (one value per point)")
        flat, _ = flatten_batch(system)
        n = shape[0]
        axes = {"point": np.arange(n, dtype=float)}
    else:
        if batch_shape(system) != ():
            raise ValueError("the base system must be a single design (scalar leaves); put the varying ones in axes")
        axes = check_axes(axes, system)
        mesh = np.meshgrid(*axes.values(), indexing="ij")
        flat = with_leaves(system, {name: m.ravel() for name, m in zip(axes, mesh)})
        flat, _ = flatten_batch(flat)
        n = mesh[0].size
    if rule is not None:
        fn = RULES.get(rule) if isinstance(rule, str) else rule
        if fn is None or not callable(fn):
            raise ValueError(f"unknown rule {rule!r}; known: {', '.join(RULES)} (or a function System -> System)")
        flat = fn(flat)
        if not isinstance(flat, System):
            raise TypeError("a rule must return a nesjax.System")
        flat, _ = flatten_batch(flat)
    if check is not None:
        check(flat)
    flat.check()
    return axes, flat, n


def expand_axes(axes: Mapping[str, Any]) -> set[str]:
    """The Params fields the axes set (shorthands expanded; a ``point`` axis sets none)."""
    return {f for name in axes if name != "point" for f in expand_shorthands({name: 0.0})}
