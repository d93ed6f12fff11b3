"""A ``System`` as plain data: ``system_to_dict`` / ``system_from_dict`` and JSON files.

The format (``"format": "nesjax-system/1"``) is a dict of the system's parts, each a
dict with its class name under ``"type"`` and its fields by name (arrays as nested
lists, point names as strings)::

    {"format": "nesjax-system/1",
     "structure": {"type": "Oscillator", "mass": 1.0, "stiffness": 1.0, "damping": 0.002},
     "nes": [{"type": "NES", "mass": 0.05, "alpha": 1.0, "damping": 0.01, "at": "x",
              "linear_stiffness": 0.0}],
     "springs": [],
     "loads": [{"type": "Impulse", "impulse": 2.0, "at": "x"}]}

A ``MatrixStructure`` stores ``M``, ``C``, ``K`` and ``points`` ({name: row}). Unknown
types, formats or fields are errors naming them; the parts' own checks run as the
system is built.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Any

import numpy as np

from nesjax import checks
from nesjax.physics import elements, loads, structures
from nesjax.physics.system import System

FORMAT = "nesjax-system/1"

_TYPES = {cls.__name__: cls for cls in (*structures.STRUCTURES, *elements.ELEMENTS,
                                        loads.HalfSine, loads.Rectangular, loads.Harmonic, loads.Sampled,
                                        loads.Impulse, loads.InitialConditions)}  # fmt: skip


def _plain(value):
    if isinstance(value, str | bool | int | float) or value is None:
        return value
    arr = np.asarray(value)
    if arr.dtype.kind not in "iuf":
        raise TypeError(f"cannot write {type(value).__name__} values to a system file")
    return arr.astype(float).tolist()


def part_to_dict(part) -> dict[str, Any]:
    """One structure, attachment or load as ``{"type": class name, field: value}``.

    Args:
        part: a nesjax structure, ``NES``, ``CubicSpring`` or load.

    Returns:
        A dict of plain values (floats, lists, strings).

    Raises:
        TypeError: a part of a kind the format does not know, or traced values.
    """
    name = type(part).__name__
    if name not in _TYPES:
        raise TypeError(f"a system file cannot hold a {name}")
    if isinstance(part, structures.MatrixStructure):
        return {"type": name, "M": _plain(part.M), "C": _plain(part.C), "K": _plain(part.K),
                "points": {n: _plain(r) for n, r in zip(part.names, part.rows)}}  # fmt: skip
    return {"type": name, **{f.name: _plain(getattr(part, f.name)) for f in dataclasses.fields(part)}}


def part_from_dict(data: dict[str, Any], where: str):
    """The part a ``part_to_dict`` dict describes.

    Args:
        data: the dict.
        where: its place in the system, for messages (``"nes[0]"``).

    Returns:
        The part.

    Raises:
        ValueError: no or an unknown type, unknown fields, bad values (named).
    """
    if not isinstance(data, dict) or "type" not in data:
        raise ValueError(f"{where}: expected a dict with a 'type', got {data!r}")
    kind = data["type"]
    if kind not in _TYPES:
        raise ValueError(f"{where}: unknown type {kind!r}; known: {', '.join(sorted(_TYPES))}")
    cls = _TYPES[kind]
    fields = {k: v for k, v in data.items() if k != "type"}
    if cls is structures.MatrixStructure:
        unknown = set(fields) - {"M", "C", "K", "points"}
        if unknown:
            raise ValueError(f"{where}: unknown field(s) {sorted(unknown)} of MatrixStructure")
        return cls(fields.get("M"), fields.get("C"), fields.get("K"), fields.get("points") or {})
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = set(fields) - known
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {sorted(unknown)} of {kind}; its fields are {sorted(known)}")
    try:
        return cls(**fields)
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None


def system_to_dict(system: System) -> dict[str, Any]:
    """A system as plain data (see the module docstring); ``System.to_dict``."""
    return {"format": FORMAT, "structure": part_to_dict(system.structure),
            "nes": [part_to_dict(p) for p in system.nes], "springs": [part_to_dict(p) for p in system.springs],
            "loads": [part_to_dict(p) for p in system.loads]}  # fmt: skip


def system_from_dict(data: dict[str, Any]) -> System:
    """The system a ``system_to_dict`` dict describes; ``System.from_dict``.

    Raises:
        ValueError: another format or version, a missing structure, unknown parts or
            fields, bad values (each named by its place).
    """
    if not isinstance(data, dict):
        raise ValueError(f"a system description must be a dict, got {type(data).__name__}")
    fmt = data.get("format")
    if fmt != FORMAT:
        raise ValueError(f"system format {fmt!r} is not {FORMAT!r} (this nesjax reads that one)")
    unknown = set(data) - {"format", "structure", "nes", "springs", "loads"}
    if unknown:
        raise ValueError(f"unknown key(s) {sorted(unknown)} in the system description")
    if "structure" not in data:
        raise ValueError("the system description has no 'structure'")
    parts = {}
    for key in ("nes", "springs", "loads"):
        items = data.get(key, [])
        if not isinstance(items, list):
            raise ValueError(f"{key} must be a list, got {type(items).__name__}")
        parts[key] = [part_from_dict(d, f"{key}[{i}]") for i, d in enumerate(items)]
    return System(structure=part_from_dict(data["structure"], "structure"), **parts)


def save_system(system: System, path) -> pathlib.Path:
    """Write a system to a JSON file (atomically).

    Args:
        system: the system (concrete values), or the paper's ``Params`` (written as
            its ``to_system()``).
        path: a ``.json`` file.

    Returns:
        The path written.

    Raises:
        TypeError: not a system.
        ValueError: another suffix, or traced values (inside ``jax.jit``).
    """
    from nesjax.io import atomic_write_text

    if not isinstance(system, System) and callable(getattr(system, "to_system", None)):
        system = system.to_system()
    if not isinstance(system, System):
        raise TypeError(f"save_system: expected a nesjax.System (or Params), got {type(system).__name__}")
    checks.concrete("save_system", system)
    path = checks.output_path("path", path, (".json",))
    atomic_write_text(path, json.dumps(system_to_dict(system), indent=2) + "\n")
    return path


MAX_FILE_BYTES = 64 << 20  # a system file holds matrices of a few thousand dofs at most


def load_system(path) -> System:
    """Read a system from a JSON file written by ``save_system`` (or by hand).

    Args:
        path: the JSON file.

    Returns:
        The ``System``.

    Raises:
        ValueError: not UTF-8 JSON, nested too deeply, too large, or not a system
            description (each naming the file).
        FileNotFoundError, IsADirectoryError, PermissionError: the path cannot be read.
    """
    path = checks.input_path("system file", path)
    if path.stat().st_size > MAX_FILE_BYTES:
        raise ValueError(f"{str(path)!r} is {path.stat().st_size >> 20} MiB: too large for a system file")
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError:
        raise ValueError(f"{str(path)!r} is not a text (UTF-8 JSON) file") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{str(path)!r} is not JSON: {e}") from None
    except RecursionError:
        raise ValueError(f"{str(path)!r}: the JSON is nested too deeply for a system file") from None
    try:
        return system_from_dict(data)
    except ValueError as e:
        raise ValueError(f"{str(path)!r}: {e}") from None
    except RecursionError:
        raise ValueError(f"{str(path)!r}: the JSON is nested too deeply for a system file") from None
