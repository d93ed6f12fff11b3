"""Dask as nesjax's engine beyond one process: the one place that submits work to a
cluster.

Every embarrassingly parallel study (a map's chunks, ``optimize``'s starts, a list of
forced-response curves) hands its independent pieces to ``run_tasks``: each piece is
a Dask task on a ``distributed`` cluster, given to the next worker that frees up
(a slow worker takes fewer), rerun elsewhere when its worker dies, and returned to
the caller as soon as it finishes (``on_result``: a map writes it to its store and
moves its progress bar). Workers are Python processes that each run JAX on their own
devices; on its first task a worker calls ``nesjax.configure`` with the caller's
persistent compilation cache, so a program is compiled once per cluster when that
cache is on a path every worker reaches.

Dask is an optional dependency: ``pip install "nesjax[dask]"``.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from typing import Any

INSTALL_HINT = 'pip install "nesjax[dask]"'


def require_distributed():
    try:
        import distributed
    except ImportError:
        raise ImportError(f"client=: Dask's distributed scheduler is not installed; {INSTALL_HINT}") from None
    return distributed


def connect(client, timeout: float = 30.0) -> Any:
    """A ``distributed.Client`` from a client, or a scheduler address string
    (``"tcp://host:8786"``, given ``timeout`` seconds, at most 10, to answer); ``TypeError`` for
    anything else."""
    distributed = require_distributed()
    check_client(client)
    if isinstance(client, distributed.Client):
        return client
    try:
        return distributed.Client(client.strip(), timeout=f"{min(float(timeout), 10.0)}s")
    except (OSError, TimeoutError) as exc:
        raise ConnectionError(f"client: no Dask scheduler answered at {client!r} ({exc})") from None


def check_client(client) -> None:
    """``client`` is a ``distributed.Client`` or a non-empty scheduler address (before
    any work): ``ImportError`` naming the extra without Dask, ``TypeError`` /
    ``ValueError`` naming ``client``."""
    distributed = require_distributed()
    if isinstance(client, str):
        if not client.strip():
            raise ValueError("client: an empty scheduler address; give one such as tcp://host:8786")
    elif not isinstance(client, distributed.Client):
        raise TypeError(f"client must be a distributed.Client or a scheduler address string, "
                        f"got {type(client).__name__}")  # fmt: skip


@contextlib.contextmanager
def local_cluster(n_workers: int, *, threads_per_worker: int = 1) -> Iterator[Any]:
    """A client of a cluster of ``n_workers`` worker processes on this machine, closed
    on exit. The scheduler and workers are fresh interpreters (Dask's
    ``SubprocessCluster``), so the calling script needs no
    ``if __name__ == "__main__"`` guard."""
    from nesjax import checks

    checks.count("n_workers", n_workers, 1, 1024)
    distributed = require_distributed()
    from distributed.deploy.subprocess import SubprocessCluster

    cluster = SubprocessCluster(n_workers=int(n_workers), threads_per_worker=int(threads_per_worker),
                                dashboard_address=None, silence_logs=40)  # fmt: skip
    client = distributed.Client(cluster)
    try:
        client.wait_for_workers(int(n_workers), timeout=300)
        yield client
    finally:
        client.close()
        cluster.close()


@contextlib.contextmanager
def client_for(client=None, workers: int = 1, timeout: float = 30.0) -> Iterator[Any]:
    """The client a study runs on: ``client`` (a ``Client`` or an address) as given,
    else a ``local_cluster(workers)`` for ``workers > 1`` (closed on exit), else None
    (run in this process)."""
    from nesjax import checks

    workers = checks.count("workers", workers, 1, 1024)
    if client is not None:
        if workers > 1:
            raise ValueError("give either client= or workers=, not both")
        owned = not is_client(client)
        c = connect(client, timeout)
        try:
            yield c
        finally:
            if owned:
                c.close()
    elif workers > 1:
        with local_cluster(workers) as c:
            yield c
    else:
        yield None


def is_client(obj) -> bool:
    try:
        import distributed
    except ImportError:
        return False
    return isinstance(obj, distributed.Client)


_PREPARED: dict[str, Any] = {}


def _prepare(cache_dir: str | None) -> None:
    """On a worker, once per process: nesjax's settings, with the caller's
    compilation cache (a worker that already has one keeps it)."""
    if _PREPARED:
        return
    import jax

    from nesjax.config import configure

    if jax.config.jax_compilation_cache_dir:
        cache_dir = None
    _PREPARED["settings"] = configure(compilation_cache=cache_dir if cache_dir else False)


def _call(cache_dir: str | None, payload: bytes) -> Any:
    """A task on a worker: ``fn(*args)`` from the pickled ``(fn, args)``. The task's
    arguments travel as one opaque blob, so the scheduler neither unpickles them
    (nor imports nesjax and JAX to do so) nor spends time on them."""
    import cloudpickle

    _prepare(cache_dir)
    fn, args = cloudpickle.loads(payload)
    return fn(*args)


def _device_count(cache_dir: str | None) -> int:
    _prepare(cache_dir)  # before the backend starts: configure's settings apply
    import jax

    return len(jax.local_devices())


def devices_per_worker(client) -> int:
    """The most JAX devices any worker of ``client`` has (1 when none is up yet)."""
    import jax

    counts = client.run(_device_count, jax.config.jax_compilation_cache_dir or None)
    return max(counts.values(), default=1)


def worker_pids(client) -> dict[str, int]:
    """{worker address: process id} (what a fault test kills)."""
    return client.run(os.getpid)


def run_tasks(client, fn: Callable, argsets: Iterable[tuple], *, name: str = "task", timeout: float = 3600.0,
              on_result: Callable[[int, Any], None] | None = None, window: int | None = None,
              stop: threading.Event | None = None) -> list:  # fmt: skip
    """``[fn(*args) for args in argsets]``, each call a task on the cluster of ``client``.

    ``fn`` must be importable by the workers (a module-level function of an installed
    module). At most ``window`` tasks are out at once (default: one per thread of
    the cluster, counted again as workers come and go), so the caller holds
    only the arguments in flight and a long list streams through; ``argsets`` is
    consumed lazily in order. ``on_result(i, value)`` is called in the caller as
    each task finishes (in finishing order). A task whose worker dies is rerun by
    Dask elsewhere; one that raises cancels the rest and its error is raised here.
    ``stop`` set (by a caller that gave up, from another thread) cancels the tasks out
    and raises ``InterruptedError`` within half a second.

    Raises:
        TimeoutError: no task finished for ``timeout`` seconds (no workers, or all
            of them stuck).
    """
    distributed = require_distributed()
    import cloudpickle
    import jax

    if stop is not None and not callable(getattr(stop, "is_set", None)):
        raise TypeError(f"stop must be a threading.Event (or None), got {type(stop).__name__}")
    cache_dir = jax.config.jax_compilation_cache_dir or None
    token = uuid.uuid4().hex[:8]
    pending = iter(enumerate(argsets))
    results: dict[int, Any] = {}
    flying: dict[Any, int] = {}

    def size() -> int:
        # one task per worker thread: a task queued on a busy worker (Dask sends up to
        # 1.1 x threads, rounded up) would wait there while another worker idles
        return window or max(1, sum(client.nthreads().values()))

    def submit(n: int) -> None:
        for i, args in itertools.islice(pending, n):
            payload = cloudpickle.dumps((fn, tuple(args)))
            fut = client.submit(_call, cache_dir, payload, key=f"nesjax-{name}-{token}-{i}", pure=False)
            flying[fut] = i

    try:
        submit(size())
        last = time.monotonic()
        while flying:
            try:
                done, _ = distributed.wait(list(flying), timeout=0.5 if stop is not None else timeout,
                                           return_when="FIRST_COMPLETED")  # fmt: skip
            except TimeoutError:
                done = ()
            if stop is not None and stop.is_set():
                raise InterruptedError(f"{name}: stopped by the caller")
            if done:
                last = time.monotonic()
            elif time.monotonic() - last < timeout:
                continue
            else:
                raise TimeoutError(f"{name}: no task finished in {timeout:.0f} s on the cluster at "
                                   f"{client.scheduler.address} ({len(client.nthreads())} workers)")  # fmt: skip
            for fut in done:
                i = flying.pop(fut)
                value = fut.result()  # a task's own error is raised here
                fut.release()  # the caller keeps the value, the cluster need not
                results[i] = value
                if on_result is not None:
                    on_result(i, value)
            submit(max(0, size() - len(flying)))
    except BaseException:
        for fut in flying:
            fut.cancel()
        raise
    return [results[i] for i in range(len(results))]
