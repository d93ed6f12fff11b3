"""Map axes and rules: the grid of a ``Params`` or of a ``System``'s leaf paths."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from nesjax.params import PARAM_NAMES, Params, check_params, expand_shorthands
from nesjax.physics import System
from nesjax.physics.system import SHORTHANDS, flatten_batch, resolve, with_leaves

AXIS_ALIASES = tuple(SHORTHANDS)  # k, c, A, T: both edges


def fig5_rule(params: Params) -> Params:
    """The paper's Fig. 5 scaling, per point: k1 = k2 = k, A1 = A2 = 0.5 k and
    T1 = T2 = 0.1 * 2 pi / omega_1(k), with k taken from k1.

    Args:
        params: a batch of points (``k1 == k2``).

    Returns:
        The points with k, A and T set by the rule.

    Raises:
        ValueError: if k1 and k2 differ.
    """
    from nesjax.linear import natural_frequencies

    k1 = np.asarray(params.k1, float)
    if not np.array_equal(np.broadcast_to(k1, np.shape(params.k2)), np.asarray(params.k2, float)):
        raise ValueError("rule 'fig5' needs k1 == k2 (use the axis 'k')")
    ks, inverse = np.unique(np.ravel(k1), return_inverse=True)
    base = Params.tree_unflatten(None, [np.ravel(np.asarray(v, float))[0] for v in params.as_dict().values()])
    w1 = np.array([float(natural_frequencies(base.replace(k=float(k)))[0]) for k in ks])
    period = (0.1 * 2 * np.pi / w1)[inverse].reshape(k1.shape)
    return params.replace(k=k1, A=0.5 * k1, T=period)


RULES: dict[str, Callable[[Params], Params]] = {"fig5": fig5_rule}


# ------------------------------------------------------------------------------ grid


def check_axes(axes: Mapping[str, Any], system: System | None = None) -> dict[str, np.ndarray]:
    if not isinstance(axes, Mapping) or not axes:
        raise ValueError("axes must be a non-empty mapping {parameter name: 1-D values}")
    known = set(PARAM_NAMES) | set(AXIS_ALIASES)
    out = {}
    for name, values in axes.items():
        if system is not None:
            resolve(system, name)  # ValueError naming the leaves when unknown
        elif name not in known:
            raise ValueError(f"unknown axis {name!r}: use a Params field ({', '.join(PARAM_NAMES)}) or k, c, A, T")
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
    covered = [resolve(system, n) if system is not None else expand_shorthands({n: 0.0}) for n in out]
    fields = [f for c in covered for f in c]
    if len(fields) != len(set(fields)):
        raise ValueError(f"axes {list(out)} set the same parameter twice")
    return out


def grid_points(params: Params, axes: Mapping[str, Any], rule=None) -> tuple[dict[str, np.ndarray], Params]:
    """The flat grid: (checked axes, Params with every field of shape (n_points,)).

    Points are in C order of the axes (the last axis varies fastest)."""
    axes = check_axes(axes)
    mesh = np.meshgrid(*axes.values(), indexing="ij")
    flat = params.replace(**{name: m.ravel() for name, m in zip(axes, mesh)})
    return axes, flat_points(flat, mesh[0].size, rule)


def flat_points(params: Params, n: int, rule=None) -> Params:
    """Every field broadcast to (n,), the rule applied, the values checked."""
    flat = Params.tree_unflatten(None, [np.broadcast_to(np.asarray(v, float), (n,)).copy()
                                        for v in params.as_dict().values()])  # fmt: skip
    if rule is not None:
        fn = RULES.get(rule) if isinstance(rule, str) else rule
        if fn is None:
            raise ValueError(f"unknown rule {rule!r}; known: {', '.join(RULES)}")
        flat = fn(flat)
        if not isinstance(flat, Params):
            raise TypeError("a rule must return a nesjax.Params")
        flat = Params.tree_unflatten(None, [np.broadcast_to(np.asarray(v, float), (n,)).copy()
                                            for v in flat.as_dict().values()])  # fmt: skip
    check_params(flat.as_dict())
    return flat


def system_grid(system: System, axes: Mapping[str, Any] | None, rule):
    """The flat grid of a ``System``: (checked axes, flat lanes-first System, n)."""
    from nesjax.physics.system import batch_shape

    if axes is None:
        shape = batch_shape(system)
        if len(shape) != 1:
            raise ValueError("a list of designs needs leaves with one batch axis (one value per point)")
        flat, _ = flatten_batch(system)
        n = shape[0]
        axes = {"point": np.arange(n, dtype=float)}
    else:
        if batch_shape(system) != ():
            raise ValueError("the base system must be a single design; put the varying leaves in axes")
        axes = check_axes(axes, system)
        mesh = np.meshgrid(*axes.values(), indexing="ij")
        flat = with_leaves(system, {name: m.ravel() for name, m in zip(axes, mesh)})
        flat, _ = flatten_batch(flat)
        n = mesh[0].size
    if rule is not None:
        if isinstance(rule, str) or not callable(rule):
            raise ValueError(f"rule {rule!r}: the paper's rules act on Params; for a System give a function "
                             "System -> System (flat, one value per point)")  # fmt: skip
        flat = rule(flat)
        if not isinstance(flat, System):
            raise TypeError("a rule must return a nesjax.System")
        flat, _ = flatten_batch(flat)
    flat.check()
    return axes, flat, n


def expand_axes(axes: Mapping[str, Any]) -> set[str]:
    """The Params fields the axes set (shorthands expanded; a ``point`` axis sets none)."""
    return {f for name in axes if name != "point" for f in expand_shorthands({name: 0.0})}
