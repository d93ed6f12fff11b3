"""Checkpoints of ``optimize``: the iterates, the optimiser's state and the history so
far in one ``.npz`` written atomically, under a key over everything that decides the
iterates, so that an interrupted optimisation resumes where it stopped and a changed
one is refused instead of resumed."""

from __future__ import annotations

import hashlib
import io
import json
import pathlib
import zipfile

import jax
import jax.numpy as jnp
import numpy as np

from nesjax.atomic import atomic_write_bytes


def key(params, box, objective, amps, softmin, steps, u0, t_end, simulate_options) -> str:
    """Fingerprint of everything that decides the iterates (the optimizer excepted)."""
    record = {
        "params": params.to_floats(), "names": box.names, "lower": box.lower, "upper": box.upper,
        "objective": objective, "amplitudes": None if amps is None else np.asarray(amps).tolist(),
        "softmin": softmin, "steps": steps, "starts": np.asarray(u0).tolist(), "t_end": t_end,
        "options": {k: repr(v) for k, v in sorted(simulate_options.items())},
    }  # fmt: skip
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()


def save(path: pathlib.Path, key: str, u, state, rec, elapsed: float) -> None:
    leaves = jax.tree_util.tree_leaves(state)
    arrays = {f"state_{i}": np.asarray(v) for i, v in enumerate(leaves)}
    arrays |= {f"rec_{k}": np.stack(v) for k, v in rec.items()}
    buf = io.BytesIO()
    np.savez(buf, key=np.array(key), u=np.asarray(u), elapsed=np.array(elapsed), **arrays)
    atomic_write_bytes(path, buf.getvalue())


def check_path(checkpoint) -> pathlib.Path:
    path = pathlib.Path(checkpoint)
    if path.is_dir():
        raise ValueError(f"checkpoint must be a file path (.npz), got the directory {str(path)!r}")
    if not path.parent.is_dir():
        raise ValueError(f"checkpoint {str(path)!r}: its folder {str(path.parent)!r} does not exist")
    return path


def load(path: pathlib.Path, key: str, state_like):
    try:
        return read(path, key, state_like)
    except (OSError, EOFError, KeyError, zipfile.BadZipFile) as e:
        raise ValueError(f"checkpoint {str(path)!r} is not a readable nesjax optimize checkpoint ({e}); remove it "
                         "or choose another file") from None  # fmt: skip
    except ValueError as e:
        if "other settings" in str(e):
            raise
        raise ValueError(f"checkpoint {str(path)!r} is not a readable nesjax optimize checkpoint ({e}); remove it "
                         "or choose another file") from None  # fmt: skip


def read(path: pathlib.Path, key: str, state_like):
    with np.load(path, allow_pickle=False) as f:
        if str(f["key"]) != key:
            raise ValueError(f"checkpoint {str(path)!r} was made with other settings (params, design, bounds, "
                             "objective, starts, steps or options); remove it or choose another file")  # fmt: skip
        treedef = jax.tree_util.tree_structure(state_like)
        state = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(f[f"state_{i}"]) for i in range(treedef.num_leaves)])
        rec = {k[4:]: list(f[k]) for k in f.files if k.startswith("rec_")}
        return np.asarray(f["u"]), state, rec, float(f["elapsed"])


def resume(path: pathlib.Path, key: str, u, state, rec):
    """(u, state, rec, elapsed) from the checkpoint at ``path`` when there is one (made
    with the same ``key``, else ValueError), else the given start and 0 s."""
    if not path.exists():
        return u, state, rec, 0.0
    return load(path, key, state)
