"""Worker processes of a map: fresh interpreters that share its store."""

from __future__ import annotations

import os
import pathlib

import jax

from nesjax.io import atomic_write_bytes

WORKERS: list = []  # the worker processes of the map in progress (this process's)


def worker_entry(path: str, index: int, workers: int) -> None:
    """A worker process: load the map's arguments and run its share of the chunks."""
    import pickle

    from nesjax.config import configure
    from nesjax.maps.api import efficiency_map

    with open(path, "rb") as fh:
        kwargs, cache_dir = pickle.load(fh)
    configure(compilation_cache=cache_dir or False)  # the parent's compiled programs
    efficiency_map(**kwargs, share=(index, workers))


def start_workers(kwargs: dict, workers: int, store_path) -> list:
    """Worker processes 1 .. workers-1 (this process is worker 0): fresh interpreters
    started with ``python -c`` that import nesjax, not the caller's script (so a plain
    script with no ``if __name__ == "__main__"`` guard works)."""
    import pickle
    import subprocess
    import sys

    rule = kwargs.get("rule")
    if callable(rule) and getattr(rule, "__module__", None) in ("__main__", None):
        raise ValueError("rule: worker processes cannot import a rule function defined in the running script "
                         "(__main__); put it in a module, or use workers=1 with nesjax.configure(cpu_devices=...)")
    try:
        payload = pickle.dumps((kwargs, jax.config.jax_compilation_cache_dir))
    except (pickle.PicklingError, AttributeError, TypeError) as exc:
        raise ValueError(f"workers: the map's arguments cannot be sent to worker processes ({exc}); "
                         "use workers=1") from None
    path = pathlib.Path(store_path) / f".workers-{os.getpid()}.pkl"
    atomic_write_bytes(path, payload)
    code = "import sys; from nesjax.maps import worker_entry; worker_entry(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))"
    procs = []
    for i in range(1, workers):
        log = open(pathlib.Path(store_path) / f".worker-{i}.log", "wb")  # noqa: SIM115 - closed in stop_workers
        proc = subprocess.Popen([sys.executable, "-c", code, str(path), str(i), str(workers)],
                                stdout=log, stderr=subprocess.STDOUT)  # fmt: skip
        proc.log = log
        procs.append(proc)
    WORKERS[:] = procs
    return procs


def worker_failure(proc) -> str:
    proc.log.flush()
    tail = pathlib.Path(proc.log.name).read_text(errors="replace").strip().splitlines()[-5:]
    return f"map worker process exited with code {proc.returncode}: " + " | ".join(tail)


def stop_workers(procs, *, kill: bool = False) -> None:
    for proc in procs:
        if kill and proc.poll() is None:
            proc.kill()
        proc.wait()
        proc.log.close()
    WORKERS.clear()
