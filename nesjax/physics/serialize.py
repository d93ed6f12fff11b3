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

import json
import pathlib
from typing import Any

from nesjax import checks
from nesjax.physics.plain import FORMAT, part_from_dict, part_to_dict, parts_to_dict, system_parts
from nesjax.physics.system import System

__all__ = ["FORMAT", "part_to_dict", "part_from_dict", "system_to_dict", "system_from_dict", "save_system",
           "load_system", "MAX_FILE_BYTES"]  # fmt: skip


def system_to_dict(system: System) -> dict[str, Any]:
    """A system as plain data (see the module docstring); ``System.to_dict``."""
    return parts_to_dict(system)


def system_from_dict(data: dict[str, Any]) -> System:
    """The system a ``system_to_dict`` dict describes; ``System.from_dict``.

    Raises:
        ValueError: another format or version, a missing structure, unknown parts or
            fields, bad values (each named by its place).
    """
    return System(**system_parts(data))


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
    from nesjax.atomic import atomic_write_text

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
