"""Sweeps of a map: chunks over the local devices (``shard_map``) or as tasks on a Dask
cluster, in a cost order, and the refinement rounds; results back in point order."""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nesjax.engine import (
    Options,
    Static,
    refine_paired,
    refine_runs,
    resolved,
    side_by_side,
    solve_lanes,
    stored_call,
)
from nesjax.maps.store import RESULT_FIELDS
from nesjax.physics import System

_RUNNERS: dict[tuple, Callable] = {}
_RUNNERS_LOCK = threading.Lock()  # refinement rounds run side by side in threads: one jit per key


def _runner(static: Static, devices=None) -> tuple[Callable, Any]:
    """(compiled chunk function, input sharding over ``devices``, default the local ones)."""
    devices = jax.local_devices() if devices is None else list(devices)
    key = (static, tuple(d.id for d in devices))
    with _RUNNERS_LOCK:
        if key not in _RUNNERS:
            _RUNNERS[key] = _make_runner(static, devices)
        return _RUNNERS[key]


def _make_runner(static: Static, devices) -> tuple[Callable, Any]:
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    mesh = Mesh(np.array(devices), ("lanes",))
    fn = jax.shard_map(
        lambda p, c, o: solve_lanes(p, c, o, static),
        mesh=mesh, in_specs=(P("lanes"), P(), P()), out_specs=P("lanes"), check_vma=False,
    )  # fmt: skip
    # XLA's default emitters, not nesjax.engine.jit's: a map's runtime is its product,
    # and on these chunk programs they ran 8-12 % faster (and compiled 2x slower)
    return jax.jit(fn), NamedSharding(mesh, P("lanes"))


def _launch_chunk(points: System, idx: np.ndarray, controller, opts: Options, static: Static, chunk: int,
                  devices=None):  # fmt: skip
    """Start a chunk on ``devices`` (default: the local ones; JAX dispatches
    asynchronously): its result handle."""
    fn, sharding = _runner(static, devices)
    pad = np.concatenate([idx, np.full(chunk - idx.size, idx[-1])])  # repeat the last point
    sub = jax.tree_util.tree_map(lambda v: jax.device_put(jnp.asarray(np.asarray(v)[pad]), sharding), points)
    return stored_call("map_chunk", fn, (sub, controller, opts), (static, len(sharding.mesh.devices.flat)))


def _collect(sol, idx: np.ndarray) -> dict:
    """A launched chunk's results on the host (waits for it)."""
    if sol.n_wanted is None:  # per-lane clocks: every lane took what it wanted
        sol = dataclasses.replace(sol, n_wanted=sol.n_steps.astype(np.float64))
    if sol.e_nes_companion is None:
        sol = dataclasses.replace(sol, e_nes_companion=np.full(np.shape(sol.e_nes), np.nan))
    out = {name: np.asarray(getattr(sol, name))[: idx.size] for name in RESULT_FIELDS}
    out["index"] = idx
    return out


def _run_chunk(points: System, idx: np.ndarray, controller, opts: Options, static: Static, chunk: int) -> dict:
    return _collect(_launch_chunk(points, idx, controller, opts, static, chunk), idx)


def _subset(points: System, idx: np.ndarray) -> System:
    return jax.tree_util.tree_map(lambda v: np.asarray(v)[idx], points)


def chunk_task(sub: System, controller, opts: Options, static: Static, group: int) -> dict:
    """A cluster task (``nesjax.cluster``): the points of one chunk, run on this
    worker's devices in calls of one lockstep group of ``group`` lanes per device (the
    groups, so the numbers, are the caller's whatever the worker's devices)."""
    n = int(np.shape(jax.tree_util.tree_leaves(sub)[0])[0])
    size = len(jax.local_devices()) * group
    pieces = [_run_chunk(sub, np.arange(s, min(n, s + size)), controller, opts, static, size)
              for s in range(0, n, size)]  # fmt: skip
    return {f: np.concatenate([p[f] for p in pieces]) for f in RESULT_FIELDS}


class Sweep(NamedTuple):
    """One pass over the points ``order`` (indices into the map's points) at
    ``controller``, in lockstep groups of ``group`` points under ``static``; the
    store keeps its chunks under ``name``."""

    name: str
    order: np.ndarray
    controller: Any
    static: Static
    group: int


class _Chunks:
    """A sweep's chunks: those the store has, those left to run, and a finished chunk
    into the store and the progress bar as it arrives."""

    def __init__(self, sweep: Sweep, per_call: int, store, progress: bool, label: str):
        self.sweep, self.store, self.chunk = sweep, store, per_call * sweep.group
        order = sweep.order
        n_chunks = math.ceil(order.size / self.chunk)
        self.pieces: list = [None] * n_chunks
        self.todo = []
        for i in range(n_chunks):
            loaded = store.load(sweep.name, i, self.indices(i)) if store is not None else None
            if loaded is not None:
                self.pieces[i] = loaded
            else:
                self.todo.append(i)
        self.bar = None
        if progress:
            from tqdm.auto import tqdm

            done = sum(p["index"].size for p in self.pieces if p is not None)
            self.bar = tqdm(total=order.size, initial=done, desc=f"{sweep.name} pass{label}", unit="pt",
                            smoothing=0.3)  # fmt: skip

    def indices(self, i: int) -> np.ndarray:
        return self.sweep.order[i * self.chunk : (i + 1) * self.chunk]

    def finished(self, i: int, piece: dict) -> None:
        self.pieces[i] = piece
        if self.store is not None:
            self.store.save(self.sweep.name, i, piece)
        if self.bar is not None:
            self.bar.update(piece["index"].size)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def complete(self) -> bool:
        return all(p is not None for p in self.pieces)

    def results(self) -> dict:
        return {f: np.concatenate([p[f] for p in self.pieces]) for f in RESULT_FIELDS}


def run_sweeps(sweeps: list[Sweep], points, opts, per_call: int, store, progress, client=None,
               timeout: float = 3600.0, pool: bool = False) -> list:  # fmt: skip
    """Run each sweep in chunks of ``per_call`` lockstep groups, here or (``client``)
    as tasks on a Dask cluster, or (``pool``) one group at a time on the next of this
    process's devices that frees up; each finished chunk goes to the store as it
    arrives. Returns ``(results, seconds)`` for each sweep: its results aligned with
    its ``order`` and the wall time spent computing.

    Several sweeps run side by side: here in threads (a small chunk leaves cores
    idle), on a cluster or a pool as one list of tasks in the order given, so the
    first sweep's chunks (the one the next round waits on) go out first and the
    others fill the workers or devices it leaves idle. The call returns when the
    first is done; the others' pairs are then futures (``.result()``, see
    ``nesjax.engine.resolved``). The groups, so the numbers, are the same every way."""
    if client is None and not pool:
        if len(sweeps) > 1:
            return side_by_side(lambda sw: _sweep_in_process(sw, points, opts, per_call, store, progress),
                                [(sw,) for sw in sweeps])  # fmt: skip
        return [_sweep_in_process(sweeps[0], points, opts, per_call, store, progress)]
    if client is None:
        label, per_call = f" ({len(jax.local_devices())} devices)", 1

        def execute(parts, first_done=None, stop=None):
            _on_devices(parts, points, opts, first_done, stop)
    else:
        label = f" ({len(client.nthreads())} workers)"

        def execute(parts, first_done=None, stop=None):
            _on_cluster(parts, points, opts, client, timeout, first_done, stop)

    parts = [_Chunks(sw, per_call, store, progress, label) for sw in sweeps]
    if len(parts) == 1:
        t0 = time.perf_counter()
        try:
            execute(parts)
        finally:
            parts[0].close()
        return [(parts[0].results(), time.perf_counter() - t0 if parts[0].todo else 0.0)]
    return _first_of(parts, execute)


def _sweep_in_process(sw: Sweep, points, opts, per_call, store, progress) -> tuple[dict, float]:
    """One sweep on this process's devices: ``(results, seconds)``."""
    part = _Chunks(sw, per_call, store, progress, "")
    t0 = time.perf_counter()
    try:
        _sweep_here(points, sw.order, part.todo, part.chunk, sw.controller, opts, sw.static, part.finished)
    finally:
        part.close()
    return part.results(), time.perf_counter() - t0 if part.todo else 0.0


class _FirstPart:
    """Counts the first part's chunks in; ``first_done()`` when all are."""

    def __init__(self, parts: list, first_done):
        self.first, self.left, self.first_done = parts[0], len(parts[0].todo), first_done
        if first_done is not None and not self.left:
            first_done()

    def arrived(self, part) -> None:
        if part is self.first:
            self.left -= 1
            if not self.left and self.first_done is not None:
                self.first_done()


def _in_task_order(parts: list[_Chunks]) -> list[tuple[_Chunks, int]]:
    """(part, chunk) in the order they go out: the parts in order, each one's chunks
    last first. A refinement round's chunks are sorted by cost, cheapest first, so its
    costliest starts first rather than last, when the others are done (longest task
    first); a first pass is in point order, where the order does not matter."""
    return [(part, i) for part in parts for i in reversed(part.todo)]


def _on_cluster(parts: list[_Chunks], points, opts, client, timeout: float, first_done=None, stop=None) -> None:
    """Every part's chunks as one list of tasks on the cluster, in the parts' order;
    ``first_done()`` when the first part has all its chunks; ``stop`` set: stop."""
    from nesjax.cluster import run_tasks

    jobs = _in_task_order(parts)
    first = _FirstPart(parts, first_done)

    def with_index(j: int, res: dict) -> None:
        part, i = jobs[j]
        part.finished(i, {**res, "index": part.indices(i)})
        first.arrived(part)

    argsets = ((_subset(points, part.indices(i)), part.sweep.controller, opts, part.sweep.static, part.sweep.group)
               for part, i in jobs)  # fmt: skip
    name = "-".join(part.sweep.name for part in parts)
    run_tasks(client, chunk_task, argsets, name=f"map-{name}", timeout=timeout, on_result=with_index, stop=stop)


def _on_devices(parts: list[_Chunks], points, opts, first_done=None, stop=None) -> None:
    """Every part's groups, in the parts' order, each on the next of this process's
    devices that frees up (a thread per device); ``first_done()`` when the first part
    has all its groups; ``stop`` set: no group more (``InterruptedError``). A group
    alone on one device runs the program of one group per device, so its numbers are
    those of the group beside others."""
    from concurrent.futures import ThreadPoolExecutor

    jobs = iter(_in_task_order(parts))
    lock, failed = threading.Lock(), stop or threading.Event()
    first = _FirstPart(parts, first_done)

    def serve(device) -> None:
        while not failed.is_set():
            with lock:
                job = next(jobs, None)
            if job is None:
                return
            part, i = job
            sw, idx = part.sweep, part.indices(i)
            try:
                piece = _collect(_launch_chunk(points, idx, sw.controller, opts, sw.static, part.chunk, (device,)), idx)
            except BaseException:
                failed.set()
                raise
            with lock:
                part.finished(i, piece)
                first.arrived(part)

    with ThreadPoolExecutor(len(jax.local_devices())) as threads:
        for done in [threads.submit(serve, d) for d in jax.local_devices()]:
            done.result()
    if not all(part.complete() for part in parts):
        raise InterruptedError("the sweep was stopped by its caller")


def _first_of(parts: list[_Chunks], execute) -> list:
    """Several parts through ``execute(parts, first_done, stop)`` in a thread: the
    first's ``(results, seconds)`` once it is done, the others' as ``_Later``s (a
    caller that gives up while it waits, or ``cancel``s them, stops the thread)."""
    from concurrent.futures import ThreadPoolExecutor

    t0 = time.perf_counter()
    first, stop = threading.Event(), threading.Event()

    def first_done() -> None:
        parts[0].close()
        first.set()

    def run() -> float:
        try:
            execute(parts, first_done, stop)
        finally:
            first.set()  # an error wakes the caller too
            for part in parts:
                part.close()
        return time.perf_counter() - t0

    pool = ThreadPoolExecutor(1)
    whole = pool.submit(run)
    pool.shutdown(wait=False)
    try:
        first.wait()
    except BaseException:  # interrupted: the thread stops too
        stop.set()
        raise
    if not parts[0].complete():
        whole.result()  # the error that stopped it
    return [(parts[0].results(), time.perf_counter() - t0 if parts[0].todo else 0.0),
            *(_Later(part, whole, stop) for part in parts[1:])]  # fmt: skip


class _Later:
    """A part still running (on a cluster or the devices): ``result()`` waits for it,
    ``(results, seconds)``; ``cancel()`` stops it."""

    def __init__(self, part: _Chunks, whole, stop: threading.Event):
        self.part, self.whole, self.stop = part, whole, stop

    def result(self) -> tuple[dict, float]:
        try:
            seconds = self.whole.result()
        except BaseException:
            self.stop.set()
            raise
        return self.part.results(), seconds if self.part.todo else 0.0

    def cancel(self) -> None:
        self.stop.set()


def _sweep_here(points, order, todo, chunk, controller, opts, static, finished) -> None:
    """The chunks ``todo`` on this process's devices: one chunk in flight ahead of the
    one being collected, so a device that finishes its group early starts on the next
    chunk instead of waiting for the others."""
    flying = None
    for i in [*todo, None]:
        launched = None
        if i is not None:
            idx = order[i * chunk : (i + 1) * chunk]
            launched = (i, idx, _launch_chunk(points, idx, controller, opts, static, chunk))
        if flying is not None:
            j, jdx, sol = flying
            finished(j, _collect(sol, jdx))
        flying = launched


def lane_efficiency(wanted_in_order: np.ndarray, steps_in_order: np.ndarray, chunk: int, n_dev: int) -> float:
    """Useful lane-steps (what each point wanted) / lane-steps paid (every device's
    lanes run as long as its slowest, or in lockstep as its finest-stepping lane)."""
    paid = 0.0
    per_dev = math.ceil(chunk / n_dev)
    for i in range(0, steps_in_order.size, chunk):
        block = steps_in_order[i : i + chunk]
        padded = np.concatenate([block, np.full(chunk - block.size, block[-1])])
        for d in range(0, chunk, per_dev):
            paid += padded[d : d + per_dev].max() * per_dev
    return float(wanted_in_order.sum() / paid)


def in_point_order(results: dict, order: np.ndarray, n: int) -> dict:
    out = {}
    for f, v in results.items():
        out[f] = np.empty(n, dtype=v.dtype)
        out[f][order] = v
    return out


def refine_points(fine: dict, err: np.ndarray, sweep_many, controller, rule, paired: bool = False,
                  sort: bool = True):  # fmt: skip
    """``nesjax.engine.refine`` over map points under ``rule`` (a ``Refinement``): each
    round's points in one batched sweep, sorted by their wanted steps (``sort``),
    through ``sweep_many([(name, order, controller), ...])`` (``run_sweeps``);
    ``paired``: the runs carry their own companion (``refine_paired``: the rounds it
    can run at once go to ``sweep_many`` together, which runs them side by side). Returns the refined results, estimates, rounds per point, unsettled
    points and the wall seconds spent (0 when every run came from the store)."""
    names = iter(range(1, 1 << 30))  # refine1, refine2, ...: fixed by the order of the calls (the store's names)
    computed, running = [], []

    def run_many(jobs):
        costs = [np.argsort(fine["n_wanted"][todo], kind="stable") if sort else np.arange(todo.size)
                 for todo, _ in jobs]  # fmt: skip
        out = sweep_many([(f"refine{next(names)}", todo[by_cost], ctl) for (todo, ctl), by_cost in zip(jobs, costs)])
        later = [_InOrder(pair, np.argsort(by_cost), computed) for pair, by_cost in zip(out, costs)]  # lanes' order
        running.extend(later[1:])
        return [later[0].result(), *later[1:]]  # the first is done; the others may be running still

    def run(todo, ctl):
        return run_many([(todo, ctl)])[0]

    t0 = time.perf_counter()
    try:
        if paired:
            done = refine_paired(fine, err, run, controller, rule, run_many=run_many)
        else:
            done = refine_runs(fine, err, run, controller, rule)
    except BaseException:  # interrupted or failed: what still runs ahead stops too
        for later in running:
            later.cancel()
        raise
    seconds = time.perf_counter() - t0 if any(computed) else 0.0
    return done.results, done.err, done.refinements, done.unsettled, seconds


class _InOrder:
    """A sweep's ``(results, seconds)`` (or a future of them), its results put back in
    the order of the lanes asked for: ``result()``; whether it computed anything is
    appended to ``computed``."""

    def __init__(self, pair, back: np.ndarray, computed: list):
        self.pair, self.back, self.computed = pair, back, computed

    def result(self) -> dict:
        res, seconds = resolved(self.pair)
        self.computed.append(seconds > 0)
        return {f: v[self.back] for f, v in res.items()}

    def cancel(self) -> None:
        if hasattr(self.pair, "cancel"):
            self.pair.cancel()  # a future not yet running, or a cluster's or devices' thread


def template(flat: System) -> System:
    """One design of a flat system (for its layout: shapes and point names)."""
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[0], flat)
