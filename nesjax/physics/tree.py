"""Frozen dataclasses as JAX pytrees with named leaves.

``@physics_dataclass`` registers a frozen dataclass whose fields are leaves (numbers,
arrays; batched, traced, differentiated) unless marked ``static()`` (shape-setting
integers, names). A field listed in ``_maybe_static`` is static when it holds a string
(a point name such as ``at="x1"``) and a leaf when it holds a number (a position on
the beam, which can be mapped and differentiated). Keys are attribute names, so
``jax.tree_util.tree_flatten_with_path`` names every leaf as ``nes[0].alpha``.

``_core`` gives the number of trailing axes that belong to one design (2 for a mass
matrix, 1 for a sampled load's time series, 0 for scalars); leading axes beyond
them are batch axes.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import numpy as np

from nesjax import checks


def static(default=dataclasses.MISSING, **kw):
    """A dataclass field that is pytree metadata (hashable; a change recompiles)."""
    return dataclasses.field(default=default, metadata={"static": True}, **kw)


_STATIC_MARK = "__static__"


def physics_dataclass(cls):
    """Make ``cls`` a frozen dataclass and a pytree with attribute keys (see module)."""
    cls = checks.keywords(dataclasses.dataclass(frozen=True)(cls))
    fields = [f.name for f in dataclasses.fields(cls)]
    fixed_static = {f.name for f in dataclasses.fields(cls) if f.metadata.get("static")}
    maybe = set(getattr(cls, "_maybe_static", ()))

    def flatten_with_keys(obj):
        children, aux = [], []
        for name in fields:
            value = getattr(obj, name)
            if name in fixed_static or (name in maybe and (isinstance(value, str) or value is None)):
                aux.append((name, _STATIC_MARK, value))
            else:
                aux.append((name, None, None))
                children.append((jax.tree_util.GetAttrKey(name), value))
        return children, tuple(aux)

    def unflatten(aux, children):
        obj = object.__new__(cls)  # no __post_init__: leaves may be placeholders
        it = iter(children)
        for name, mark, value in aux:
            object.__setattr__(obj, name, value if mark == _STATIC_MARK else next(it))
        return obj

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten)
    return cls


def is_traced(value) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(value))


def concrete(value) -> np.ndarray | None:
    """``value`` as a float array, or None when it is traced (not checkable)."""
    if isinstance(value, jax.core.Tracer):
        return None
    return np.asarray(value, dtype=float)


def lists_to_arrays(obj) -> None:
    """Fields given as lists or tuples of numbers become float arrays (a list would
    be a pytree node of its own: a batch of positions must be one leaf)."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if f.metadata.get("static") or not isinstance(value, list | tuple) or not len(value):
            continue
        try:
            arr = np.asarray(value)
        except (TypeError, ValueError):
            continue
        if arr.dtype.kind in "iuf":
            object.__setattr__(obj, f.name, arr.astype(float))


def check_range(name: str, value) -> tuple[float, float]:
    """A (low, high) pair of positive, finite, increasing numbers, as floats.

    Raises:
        ValueError: naming ``name`` (not a pair, not positive and finite, reversed or
            empty).
    """
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a (low, high) pair of positive numbers, got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo > 0 and hi > 0):
        raise ValueError(f"{name} range must be positive and finite, got {value!r}")
    if lo >= hi:
        raise ValueError(f"{name} range reversed or empty: low ({lo}) must be < high ({hi})")
    return lo, hi


def check_real(owner: str, name: str, value, *, positive=False, nonnegative=False, core: int = 0) -> None:
    """ValueError naming ``owner.name`` unless ``value`` is real and finite (and > 0 or
    >= 0 when asked); tracers pass unchecked."""
    if isinstance(value, jax.core.Tracer):
        return
    label = f"{owner}.{name}" if owner else name
    if value is None or isinstance(value, str | bytes | bool):
        raise ValueError(f"{label} must be a real number, got {value!r}")
    try:
        arr = np.asarray(value)
        if arr.dtype.kind not in "iuf":
            raise TypeError
        arr = arr.astype(float)
    except (TypeError, ValueError):
        raise ValueError(f"{label} must be a real number (or an array of them), got {value!r}") from None
    if arr.ndim < core:
        raise ValueError(f"{label} must have at least {core} axes, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{label} must be finite, got {value!r}")
    if positive and np.any(arr <= 0):
        raise ValueError(f"{label} must be > 0, got {value!r}")
    if nonnegative and np.any(arr < 0):
        raise ValueError(f"{label} must be >= 0, got {value!r}")


def leaf_core_ndims(tree) -> list[int]:
    """Per leaf of ``tree`` (flatten order), its number of trailing core axes, from the
    ``_core`` table of the dataclass that holds it (a leaf inside a tuple field, such
    as a ``MatrixStructure``'s point rows, takes the tuple field's entry)."""
    out = []
    for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0]:
        owner, field, node = None, None, tree
        for key in path:
            if isinstance(key, jax.tree_util.GetAttrKey):
                owner, field, node = node, key.name, getattr(node, key.name)
            elif isinstance(key, jax.tree_util.SequenceKey):
                node = node[key.idx]
            else:
                node = node[key.key]
        out.append(getattr(type(owner), "_core", {}).get(field, 0) if owner is not None else 0)
    return out


def path_name(path) -> str:
    """``nes[0].alpha`` for a key path of ``tree_flatten_with_path``."""
    return jax.tree_util.keystr(path).lstrip(".")


def named_leaves(tree) -> dict[str, Any]:
    """{leaf name: leaf} in flatten order."""
    return {path_name(p): v for p, v in jax.tree_util.tree_flatten_with_path(tree)[0]}
