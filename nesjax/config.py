"""Process-wide settings, made by one explicit call: ``nesjax.configure()``.

Importing nesjax changes one process-wide setting only: JAX's 64-bit mode
(``jax_enable_x64``), since every nesjax computation is float64. Everything else that
acts on the whole process is opt-in here, because it also acts on the user's own JAX
programs:

* a persistent compilation cache, so that a new process (a rerun script, a notebook
  kernel, a test run, a map worker) loads nesjax's compiled programs from disk instead
  of compiling them again (about 10 s for the default ``simulate`` program on two
  cores). JAX's cache is process-wide and initialised once, so a library cannot
  scope it to its own programs; hence a call, not an import side effect.
* the number of in-process CPU devices, over which ``efficiency_map`` shards its
  chunks (the fastest way to use several cores for a map on CPU);
* single-threaded Eigen inside XLA:CPU's kernels (nesjax's kernels are small and
  elementwise: it costs nothing and keeps the thread pool free).

The last two act only before JAX starts its backend (the first JAX computation),
so call ``configure`` at the top of a script or notebook. The ``nesjax`` command line
calls it for you.
"""

from __future__ import annotations

import os
import pathlib
from typing import Any

CACHE_ENV = "NESJAX_CACHE_DIR"
# The cache evicts least-recently-used programs beyond this size. Setting a size also
# makes JAX lock the cache directory, which keeps concurrent writers (map worker
# processes, parallel test runs) from reading each other's half-written files.
CACHE_MAX_BYTES = 2 * 2**30
_EIGEN_FLAG = "--xla_cpu_multi_thread_eigen=false"


def default_cache_dir() -> pathlib.Path:
    """``$NESJAX_CACHE_DIR``, else ``$XDG_CACHE_HOME/nesjax/jax-<jax version>``, else
    ``~/.cache/nesjax/jax-<jax version>`` (one directory per JAX version: entries of
    another version are never used, and JAX's size-limited cache needs a directory
    that only it manages)."""
    if os.environ.get(CACHE_ENV):
        return pathlib.Path(os.environ[CACHE_ENV]).expanduser()
    import jax

    base = os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
    return pathlib.Path(base) / "nesjax" / f"jax-{jax.__version__}"


def _backend_started() -> bool:
    from jax._src import xla_bridge

    return xla_bridge.backends_are_initialized()


def configure(
    *,
    compilation_cache: bool | str | os.PathLike = True,
    cpu_devices: int | str | None = None,
    single_thread_eigen: bool = True,
) -> dict[str, Any]:
    """Set nesjax's recommended process-wide JAX options; call it once, first.

    Args:
        compilation_cache: True (default) for a persistent compilation cache in
            ``default_cache_dir()``; a path for a cache there; False to leave JAX's
            cache setting alone. Safe with several processes using one directory.
        cpu_devices: number of in-process CPU devices (``jax_num_cpu_devices``) that
            ``efficiency_map`` shards over; ``"auto"`` for one per core; None
            (default) to leave it alone. Needs the backend not started yet.
        single_thread_eigen: add ``--xla_cpu_multi_thread_eigen=false`` to
            ``XLA_FLAGS`` (before the backend starts; ignored after).

    Returns:
        The settings in effect: ``{"compilation_cache": path or None,
        "cpu_devices": int or None, "single_thread_eigen": bool}``.

    Raises:
        RuntimeError: ``cpu_devices`` is asked for after JAX's backend has started
            (the first JAX computation); call ``configure`` earlier.
        ValueError: ``cpu_devices`` is not a positive integer or ``"auto"``.
    """
    import jax

    started = _backend_started()
    out: dict[str, Any] = {"compilation_cache": None, "cpu_devices": None, "single_thread_eigen": False}
    if cpu_devices is not None:
        if cpu_devices == "auto":
            cpu_devices = os.cpu_count() or 1
        if isinstance(cpu_devices, bool) or not isinstance(cpu_devices, int) or cpu_devices < 1:
            raise ValueError(f"cpu_devices must be a positive integer or 'auto', got {cpu_devices!r}")
        if started:
            if len(jax.devices("cpu")) != cpu_devices:
                raise RuntimeError("nesjax.configure(cpu_devices=...) must come before the first JAX "
                                   "computation: JAX's backend has already started")  # fmt: skip
        else:
            jax.config.update("jax_num_cpu_devices", cpu_devices)
        out["cpu_devices"] = cpu_devices
    if single_thread_eigen:
        flags = os.environ.get("XLA_FLAGS", "")
        if "xla_cpu_multi_thread_eigen" not in flags and not started:
            os.environ["XLA_FLAGS"] = f"{flags} {_EIGEN_FLAG}".strip()
        out["single_thread_eigen"] = _EIGEN_FLAG in os.environ.get("XLA_FLAGS", "")
    if compilation_cache:
        path = default_cache_dir() if compilation_cache is True else pathlib.Path(compilation_cache).expanduser()
        path.mkdir(parents=True, exist_ok=True)
        if jax.config.jax_compilation_cache_dir is None:
            jax.config.update("jax_compilation_cache_dir", str(path))
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
            jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
            jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)
        out["compilation_cache"] = jax.config.jax_compilation_cache_dir
    return out
