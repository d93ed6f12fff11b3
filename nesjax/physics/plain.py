"""Parts of a system as plain data: the ``nesjax-system/1`` format's pieces.

Each structure, attachment or load is a dict with its class name under ``"type"``
and its fields by name (arrays as nested lists, point names as strings); a
``MatrixStructure`` stores ``M``, ``C``, ``K`` and ``points`` ({name: row}).
``system_parts`` reads a whole description into the parts a ``System`` is made of.
This module knows the parts, not ``System`` (which uses it for ``to_dict`` and
``from_dict``); ``nesjax.physics.serialize`` adds the files.
"""


from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from nesjax.physics import elements, loads, structures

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




def parts_to_dict(system) -> dict[str, Any]:
    """A system (anything with ``structure``, ``nes``, ``springs``, ``loads``) as plain
    data: ``System.to_dict``."""
    return {"format": FORMAT, "structure": part_to_dict(system.structure),
            "nes": [part_to_dict(p) for p in system.nes], "springs": [part_to_dict(p) for p in system.springs],
            "loads": [part_to_dict(p) for p in system.loads]}  # fmt: skip


def system_parts(data: dict[str, Any]) -> dict[str, Any]:
    """The parts (``structure``, ``nes``, ``springs``, ``loads``) a system description
    holds: ``System(**system_parts(data))`` is ``System.from_dict(data)``.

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
    parts = {"structure": part_from_dict(data["structure"], "structure")}
    for key in ("nes", "springs", "loads"):
        items = data.get(key, [])
        if not isinstance(items, list):
            raise ValueError(f"{key} must be a list, got {type(items).__name__}")
        parts[key] = [part_from_dict(d, f"{key}[{i}]") for i, d in enumerate(items)]
    return parts
