"""Programs kept across processes: a fresh process skips tracing and lowering.

JAX's persistent compilation cache keeps compiled executables, but a fresh process
still traces and lowers each program before it can look one up: for the default
``simulate`` that is about 1.2 s of the first call's 1.7 s on two cores, and for
jvp through the loop (a gradient for any leaf) 10-20 s. Here the integrator's
programs and the forward-mode gradient programs are kept as ``jax.export`` artifacts (serialized StableHLO) in
that cache's directory; a later process deserializes one (milliseconds) and calls it, and the
compilation cache then finds its executable. Every run, the first in a process too,
goes through the exported program, so its numbers do not depend on whether it was
stored.

An artifact is found by a key over everything its trace depended on: nesjax's source
files, the JAX and jaxlib versions, the backend and its devices, the JAX settings
that change a trace, the inputs' tree structure (with the pytree metadata, which
holds the static fields), their shapes and dtypes, and the program's static options.
A program whose inputs or options refer to code outside nesjax, JAX and NumPy (a
user's own structure class) is not stored: its code is not in the key. Stored
programs are used only with a persistent compilation cache (``nesjax.configure()``)
and never under a JAX transformation; ``NESJAX_STORED_PROGRAMS=0`` turns them off.
An edit of nesjax's files changes the key; replacing its functions at run time
(monkeypatching) does not, so turn stored programs off for that.
"""

from __future__ import annotations

import functools
import hashlib
import io
import os
import pathlib
import pickle
import pickletools
import threading
from collections.abc import Callable
from typing import Any

import jax
import jaxlib
import numpy as np

from nesjax.atomic import atomic_write_bytes
from nesjax.engine.programs import top_level

ENV = "NESJAX_STORED_PROGRAMS"
FORMAT = 1  # bump when the artifact layout changes
MAX_BYTES = 512 * 2**20  # the least recently used artifacts beyond this size are removed
_TRUSTED = ("nesjax", "jax", "jaxlib", "numpy", "builtins", "collections", "copyreg", "_codecs", "ml_dtypes")
# settings that change what a trace produces (the compile options are the compilation cache's)
_SETTINGS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_rank_promotion",
             "jax_numpy_dtype_promotion", "jax_enable_checks", "jax_debug_nans", "jax_debug_infs",
             "jax_default_prng_impl", "jax_dynamic_shapes")  # fmt: skip

_MEMO: dict[str, tuple[Callable, Any]] = {}
_UNSTORABLE: set[str] = set()
_LOCK = threading.Lock()


@functools.cache
def source_digest() -> str:
    """SHA-256 over nesjax's Python sources (paths and contents)."""
    root = pathlib.Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def directory() -> pathlib.Path | None:
    """Where artifacts are kept: ``nesjax-programs/`` inside the persistent compilation
    cache's directory (JAX's eviction and size count read only its own ``*-cache``
    files there), so a cache directory removed takes them along; None when there is
    no such cache or ``NESJAX_STORED_PROGRAMS=0``."""
    choice = os.environ.get(ENV, "").strip().lower()
    if choice not in ("", "1", "on", "true", "yes", "0", "off", "false", "no"):
        raise ValueError(f"{ENV} must be unset, 1/on or 0/off, got {choice!r}")
    if choice in ("0", "off", "false", "no"):
        return None
    cache = jax.config.jax_compilation_cache_dir
    if not cache or jax.config.jax_disable_jit:
        return None
    return pathlib.Path(cache) / "nesjax-programs"


def _trusted_pickle(obj) -> bytes | None:
    """``pickle.dumps(obj)``, or None when it fails or names a global outside nesjax,
    JAX and NumPy (code the key would not cover)."""
    try:
        data = pickle.dumps(obj, protocol=2)  # protocol 2: every global spelled out (GLOBAL "module name")
    except Exception:
        return None
    for op, arg, _ in pickletools.genops(io.BytesIO(data)):
        if op.name == "STACK_GLOBAL" or (op.name == "GLOBAL" and str(arg).split(" ")[0].split(".")[0] not in _TRUSTED):
            return None
    return data


def _key(name: str, leaves, treedef, static) -> str | None:
    described = _trusted_pickle((treedef, static))
    if described is None:
        return None
    h = hashlib.sha256()
    for part in (f"nesjax-stored-{FORMAT}", name, source_digest(), jax.__version__, jaxlib.__version__,
                 jax.default_backend(), repr([(d.platform, d.device_kind) for d in jax.local_devices()]),
                 repr([(s, getattr(jax.config, s, None)) for s in _SETTINGS]),
                 repr([(np.shape(x), str(getattr(x, "dtype", None) or np.result_type(x)), _weak(x)) for x in leaves])):  # fmt: skip
        h.update(part.encode())
        h.update(b"\0")
    h.update(described)
    return h.hexdigest()


def _weak(x) -> bool:
    return bool(getattr(x, "weak_type", False)) or isinstance(x, int | float | complex)


def call(name: str, fun: Callable, args: tuple, static, compiler_options: dict | None = None) -> Any:
    """``fun(*args)`` through a stored program when it can be one (see module):
    ``fun`` a ``jax.jit``-ed function of ``args`` (pytrees of arrays) whose code
    depends on nothing but nesjax's sources and ``static`` (hashable options it
    closes over; part of the key); ``compiler_options`` those ``fun`` is compiled
    with (``nesjax.engine.programs``), so the stored program compiles the same way."""
    folder = directory()
    if folder is None or not top_level(args):
        return fun(*args)
    leaves, treedef = jax.tree_util.tree_flatten(args)
    key = _key(name, leaves, treedef, static)
    if key is None or key in _UNSTORABLE:
        return fun(*args)
    entry = _MEMO.get(key)
    if entry is None:
        with _LOCK:  # one thread loads or exports a program; the others wait for it
            path = folder / f"{name}-{key[:40]}.bin"
            entry = (_MEMO.get(key) or _load(path, compiler_options)
                     or _export(fun, leaves, treedef, path, compiler_options))  # fmt: skip
            if entry is None:
                _UNSTORABLE.add(key)
                return fun(*args)
            _MEMO[key] = entry
    program, out_tree = entry
    return jax.tree_util.tree_unflatten(out_tree, program(*leaves))


def _load(path: pathlib.Path, compiler_options: dict | None):
    try:
        blob, out_tree = pickle.loads(path.read_bytes())
        exported = jax.export.deserialize(bytearray(blob))
    except FileNotFoundError:
        return None
    except Exception:  # a damaged or foreign file: made again
        path.unlink(missing_ok=True)
        return None
    try:
        os.utime(path)  # recently used: kept by the eviction
    except OSError:
        pass
    return jax.jit(exported.call, compiler_options=compiler_options), out_tree


def _export(fun: Callable, leaves, treedef, path: pathlib.Path, compiler_options: dict | None):
    box = []

    def flat(*xs):
        out_leaves, out_tree = jax.tree_util.tree_flatten(fun(*jax.tree_util.tree_unflatten(treedef, xs)))
        box.append(out_tree)
        return out_leaves

    try:
        exported = jax.export.export(jax.jit(flat))(*leaves)
        blob = pickle.dumps((bytes(exported.serialize()), box[0]), protocol=4)
    except Exception:  # something export cannot carry (an effect, a host callback): plain jit
        return None
    try:
        atomic_write_bytes(path, blob)
        _evict(path.parent)
    except OSError:  # a read-only or full disk: this process still runs it
        pass
    return jax.jit(exported.call, compiler_options=compiler_options), box[0]


def _evict(folder: pathlib.Path) -> None:
    files = []
    for path in folder.glob("*.bin"):
        try:
            st = path.stat()
        except FileNotFoundError:  # another process evicted it
            continue
        files.append((st.st_mtime, st.st_size, path))
    total = sum(size for _, size, _ in files)
    for _, size, path in sorted(files):
        if total <= MAX_BYTES:
            break
        path.unlink(missing_ok=True)
        total -= size
