"""Argument checks, one function per kind: counts, positive numbers, thresholds,
switches, choices, input and output paths, and the Datasets the studies return.

Every public function of nesjax and every CLI command checks its arguments with these,
before any compile or any long computation, so a bad value gets one clear message
that names the argument (``n_points must be an integer >= 2, got 0``). The CLI passes
its flag names (``--system``), the library its argument names. Nothing here imports
the rest of nesjax: every floor may use it.
"""

from __future__ import annotations

import math
import numbers
import os
import pathlib
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

__all__ = ["count", "positive", "number", "threshold", "switch", "choice", "input_path", "output_path",
           "dataset", "concrete"]


def _is_tracer(value) -> bool:
    import jax

    return isinstance(value, jax.core.Tracer)


def count(name: str, value, minimum: int = 1, maximum: int | None = None) -> int:
    """An integer in [minimum, maximum], as an ``int``.

    Floats that hold an integer (``4.0``) are accepted; booleans, strings, None,
    non-integers, infinities and NaN are not.

    Raises:
        ValueError: naming ``name`` and the allowed range.
    """
    allowed = f"an integer >= {minimum}" + (f" and <= {maximum}" if maximum is not None else "")
    ok = isinstance(value, numbers.Integral) and not isinstance(value, bool | np.bool_)
    if not ok and isinstance(value, numbers.Real) and not isinstance(value, bool | np.bool_):
        ok = math.isfinite(float(value)) and float(value) == int(value)
    if not ok or value < minimum or (maximum is not None and value > maximum):
        raise ValueError(f"{name} must be {allowed}, got {value!r}")
    return int(value)


def number(name: str, value) -> float:
    """A finite real number, as a ``float``.

    Raises:
        ValueError: naming ``name`` (None, a string, a boolean, NaN, an infinity, an array).
    """
    if isinstance(value, bool | np.bool_ | str | bytes) or value is None or _is_tracer(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return v


def positive(name: str, value, *, maximum: float | None = None, zero: bool = False) -> float:
    """A finite number > 0 (>= 0 with ``zero``), at most ``maximum``, as a ``float``.

    Raises:
        ValueError: naming ``name``.
    """
    try:
        v = number(name, value)
    except ValueError:
        raise ValueError(f"{name} must be a {'non-negative' if zero else 'positive'} finite number, "
                         f"got {value!r}") from None  # fmt: skip
    if v < 0 or (v == 0 and not zero):
        raise ValueError(f"{name} must be {'>= 0' if zero else '> 0'}, got {value!r}")
    if maximum is not None and v > maximum:
        raise ValueError(f"{name} must be <= {maximum:g}, got {value!r}")
    return v


def threshold(name: str, value, low: float, high: float, *, closed: bool = False) -> float:
    """A number strictly inside (low, high) (or in [low, high] with ``closed``), as a
    ``float``: relative depths, tolerances that are fractions, probabilities.

    Raises:
        ValueError: naming ``name`` and the interval.
    """
    interval = f"[{low:g}, {high:g}]" if closed else f"({low:g}, {high:g})"
    try:
        v = number(name, value)
    except ValueError:
        raise ValueError(f"{name} must be a number in {interval}, got {value!r}") from None
    inside = (low <= v <= high) if closed else (low < v < high)
    if not inside:
        raise ValueError(f"{name} must be in {interval}, got {value!r}")
    return v


def switch(name: str, value) -> bool:
    """True or False (NumPy booleans too), as a ``bool``.

    Raises:
        ValueError: naming ``name`` (0, 1, strings and None are not switches).
    """
    if not isinstance(value, bool | np.bool_):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def choice(name: str, value, options: Sequence[str]) -> str:
    """One of ``options``.

    Raises:
        ValueError: naming ``name`` and the options.
    """
    if not isinstance(value, str) or value not in options:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, options))}; got {value!r}")
    return value


def _as_path(name: str, path) -> pathlib.Path:
    if isinstance(path, bool) or not isinstance(path, str | os.PathLike):
        raise TypeError(f"{name} must be a path (a string or os.PathLike), got {type(path).__name__}")
    text = os.fspath(path)
    if isinstance(text, bytes):
        text = os.fsdecode(text)
    if not text.strip():
        raise ValueError(f"{name}: the path is empty")
    if "\x00" in text:
        raise ValueError(f"{name}: the path contains a NUL character")
    return pathlib.Path(text)


def input_path(name: str, path, suffixes: Iterable[str] | None = None) -> pathlib.Path:
    """An existing, readable file (with one of ``suffixes``, when given).

    Raises:
        TypeError: not a path.
        ValueError: an empty path, or a suffix not in ``suffixes``.
        FileNotFoundError, IsADirectoryError, PermissionError: naming ``name`` and the path.
    """
    p = _as_path(name, path)
    if suffixes is not None and p.suffix.lower() not in tuple(suffixes):
        raise ValueError(f"{name}: {str(p)!r} is not a {' or '.join(suffixes)} file")
    if p.is_dir():
        raise IsADirectoryError(f"{name}: {str(p)!r} is a directory, not a file")
    if not p.exists():
        raise FileNotFoundError(f"{name}: no such file {str(p)!r}")
    if not os.access(p, os.R_OK):
        raise PermissionError(f"{name}: {str(p)!r} is not readable")
    return p


def output_path(name: str, path, suffixes: Iterable[str] | None = None, *, directory: bool = False) -> pathlib.Path:
    """A path that can be written: its suffix one of ``suffixes`` (when given), its
    nearest existing parent a writable directory, itself not a directory (unless
    ``directory``: then not a file).

    Raises:
        TypeError: not a path.
        ValueError: an empty path, or an unknown suffix (naming the known ones).
        IsADirectoryError, NotADirectoryError, PermissionError: naming ``name`` and the path.
    """
    p = _as_path(name, path)
    if suffixes is not None:
        known = tuple(suffixes)
        if p.suffix.lower() not in known:
            raise ValueError(f"{name}: unknown format {p.suffix or '(no suffix)'!r} of {str(p)!r}; "
                             f"give one of {', '.join(known)}")  # fmt: skip
    if directory:
        if p.exists() and not p.is_dir():
            raise NotADirectoryError(f"{name}: {str(p)!r} exists and is not a directory")
    elif p.is_dir():
        raise IsADirectoryError(f"{name}: {str(p)!r} is a directory; give a file name")
    parent = p.absolute().parent if not (directory and p.exists()) else p.absolute()
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise NotADirectoryError(f"{name}: {str(parent)!r} (a parent of {str(p)!r}) is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK) or str(parent).startswith(("/proc", "/sys")):
        raise PermissionError(f"{name}: cannot write under {str(parent)!r}")
    return p


def dataset(name: str, value, variables: Sequence[str], what: str, dims: dict[str, Sequence[str]] | None = None):
    """An ``xarray.Dataset`` holding ``variables`` (each with the ``dims`` given for it).

    Args:
        name: the argument's name.
        value: what was passed.
        variables: the variables it must have.
        what: what makes such a Dataset (``"nesjax.frc.response_curve"``), for the message.
        dims: {variable: its dimensions}, where they matter.

    Raises:
        TypeError: not a Dataset.
        ValueError: a variable missing or with other dimensions (naming it).
    """
    import xarray as xr

    if not isinstance(value, xr.Dataset):
        raise TypeError(f"{name} must be the xarray.Dataset of {what}, got {type(value).__name__}")
    missing = [v for v in variables if v not in value.variables]
    if missing:
        raise ValueError(f"{name} is not a result of {what}: it has no {', '.join(map(repr, missing))}")
    for var, want in (dims or {}).items():
        got = tuple(value[var].dims)
        if got != tuple(want):
            raise ValueError(f"{name}[{var!r}] must have dimensions {tuple(want)}, got {got} (not a result of {what})")
    return value


def concrete(name: str, tree: Any) -> None:
    """ValueError naming ``name`` when any leaf of ``tree`` is a JAX tracer (inside
    ``jit``, ``vmap`` or ``grad``: the values do not exist yet)."""
    import jax

    if any(_is_tracer(leaf) for leaf in jax.tree_util.tree_leaves(tree)):
        raise ValueError(f"{name} needs concrete values: call it outside jax.jit / jax.vmap / jax.grad")


def keywords(cls):
    """Class decorator for a dataclass: an unknown keyword argument is a ``TypeError``
    that names the class's fields (Python's own message names none)."""
    import functools
    import inspect

    init = cls.__init__
    params = list(inspect.signature(init).parameters.values())[1:]
    if any(p.kind is p.VAR_KEYWORD for p in params):
        return cls
    names = [p.name for p in params if p.kind is not p.VAR_POSITIONAL and not p.name.startswith("_")]

    @functools.wraps(init)
    def __init__(self, *args, **kwargs):
        unknown = [k for k in kwargs if k not in names and not k.startswith("_")]
        if unknown:
            raise TypeError(f"{cls.__name__}: unknown field {unknown[0]!r}; its fields are {', '.join(names)}")
        if len(args) > len(names) and not any(p.kind is p.VAR_POSITIONAL for p in params):
            raise TypeError(f"{cls.__name__} takes at most {len(names)} values ({', '.join(names)}), "
                            f"got {len(args)}")  # fmt: skip
        init(self, *args, **kwargs)

    cls.__init__ = __init__
    return cls
