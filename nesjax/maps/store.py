"""The chunk store of a map: atomic per-chunk files, a fingerprinted manifest, resume."""

from __future__ import annotations

import hashlib
import json
import pathlib
import warnings
from collections.abc import Mapping

import jax
import numpy as np

from nesjax.atomic import atomic_write_bytes
from nesjax.physics import System
from nesjax.physics.tree import named_leaves


def fingerprint(points: System, record: dict) -> str:
    h = hashlib.sha256(json.dumps(record, sort_keys=True).encode())
    for path, v in named_leaves(points).items():
        h.update(path.encode() + np.ascontiguousarray(v, dtype=np.float64).tobytes())
    return h.hexdigest()


RESULT_FIELDS = ("e_nes", "e_nes_upper", "status", "n_steps", "n_rejected", "input_work",
                 "stored_energy", "energy_residual", "n_wanted", "e_nes_companion")  # fmt: skip


class StoreWarning(UserWarning):
    """A chunk file of a map store could not be trusted and is being recomputed."""


CHUNK_FORMAT = "nesjax-map-chunk/3"
# Changes whenever the engine may give other numbers for the same settings, or the
# manifest's record changes form: a store made by another engine is recomputed (with a
# StoreWarning), never read.
STORE_ENGINE = "companion/1"


def _digest(data: Mapping[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for key in sorted(data):
        arr = np.ascontiguousarray(data[key])
        h.update(key.encode() + str(arr.dtype).encode() + str(arr.shape).encode() + arr.tobytes())
    return h.hexdigest()


class Store:
    """A directory of finished chunks (``<pass>-<index>.npz``) and a manifest.

    Every chunk carries the fingerprint of the whole map (its points and options),
    its pass and index, and a digest of its arrays; a chunk that fails any check on
    load (unreadable, from another map, another chunk's file, altered) is recomputed
    with a ``StoreWarning`` naming the file. The manifest records the map's settings
    for people, and makes a rerun with other settings fail early with a clear error;
    a store made by an earlier engine (``STORE_ENGINE``) is recomputed with a
    ``StoreWarning``.
    """

    def __init__(self, path, key: str, record: dict, fields: tuple[str, ...] = RESULT_FIELDS):
        self.path = pathlib.Path(path)
        self.key = key
        self.fields = fields
        if self.path.exists() and not self.path.is_dir():
            raise ValueError(f"store {str(self.path)!r} exists and is not a directory")
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise PermissionError(f"store: cannot make the directory {str(self.path)!r} ({e.strerror})") from None
        manifest = self.path / "manifest.json"
        mine = {"format": "nesjax-map-store/2", "key": key, "record": record, "engine": STORE_ENGINE}
        theirs = None
        if manifest.exists():
            try:
                theirs = json.loads(manifest.read_text())
                if not isinstance(theirs, dict):
                    raise ValueError
            except (ValueError, OSError, UnicodeDecodeError):
                warnings.warn(f"store: {manifest} is unreadable; rewriting it (every chunk is still "
                              "checked on its own)", StoreWarning, stacklevel=3)  # fmt: skip
                theirs = None
        if theirs is not None and theirs.get("engine") != STORE_ENGINE:
            warnings.warn(f"store {str(self.path)!r} was made by an earlier nesjax engine "
                          f"({theirs.get('engine', 'before elements/1')}); its chunks are recomputed",
                          StoreWarning, stacklevel=3)  # fmt: skip
            if jax.process_index() == 0:
                for old in self.path.glob("*.npz"):
                    old.unlink()
            theirs = None
        if theirs is not None and theirs.get("key") != key:
            old = theirs.get("record", {}) if isinstance(theirs.get("record"), dict) else {}
            diff = sorted(k for k in set(record) | set(old) if record.get(k) != old.get(k))
            what = ", ".join(diff) if diff else "the per-point parameters"
            raise ValueError(
                f"store {str(self.path)!r} holds a map made with other settings (differs in: "
                f"{what}); use a new store path or delete this one"
            )
        if theirs is None and jax.process_index() == 0:
            atomic_write_bytes(manifest, json.dumps(mine, indent=1, sort_keys=True).encode())

    def chunk_path(self, name: str, i: int) -> pathlib.Path:
        return self.path / f"{name}-{i:05d}.npz"

    def load(self, name: str, i: int, expected_index: np.ndarray):
        """The chunk's arrays, or None when it is missing or fails a check (warned)."""
        p = self.chunk_path(name, i)
        if not p.exists():
            return None
        why = None
        try:
            with open(p, "rb") as fh, np.load(fh, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
            meta = json.loads(str(data.pop("meta")))
            if meta.get("format") != CHUNK_FORMAT:
                why = "it has an unknown format"
            elif meta.get("key") != self.key:
                why = "it belongs to another map (other points or options)"
            elif meta.get("pass") != name or meta.get("chunk") != i:
                why = f"it holds chunk {meta.get('pass')}-{meta.get('chunk')}, not {name}-{i}"
            elif meta.get("digest") != _digest(data):
                why = "its contents do not match its digest"
            elif not np.array_equal(data.get("index"), expected_index):
                why = "its point indices are not this chunk's"
            elif any(data.get(f) is None or np.shape(data[f])[:1] != expected_index.shape for f in self.fields):
                why = "a result field is missing or has the wrong size"
        except Exception as exc:  # noqa: BLE001 - any unreadable file is recomputed
            why = f"it is unreadable ({type(exc).__name__}: {str(exc)[:80]})"
        if why is not None:
            warnings.warn(f"store: ignoring {p}: {why}; recomputing it", StoreWarning, stacklevel=3)
            return None
        return data

    def save(self, name: str, i: int, data: dict) -> None:
        import io

        meta = {"format": CHUNK_FORMAT, "key": self.key, "pass": name, "chunk": i, "digest": _digest(data)}
        buf = io.BytesIO()
        np.savez(buf, meta=np.array(json.dumps(meta)), **data)
        atomic_write_bytes(self.chunk_path(name, i), buf.getvalue())
