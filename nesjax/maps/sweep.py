"""Sweeps of a map: chunks over the local devices (``shard_map``), in a cost order, and the
refinement rounds; results back in point order."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from nesjax.engine import (
    Options,
    Static,
    refine_paired,
    refine_runs,
    solve_lanes,
)
from nesjax.maps.store import RESULT_FIELDS, Store
from nesjax.maps.workers import WORKERS, worker_failure
from nesjax.physics import System

_RUNNERS: dict[tuple, Callable] = {}


def _runner(static: Static) -> tuple[Callable, Any]:
    """(compiled chunk function, input sharding over the local devices)."""
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    devices = jax.local_devices()
    key = (static, tuple(d.id for d in devices))
    if key not in _RUNNERS:
        mesh = Mesh(np.array(devices), ("lanes",))
        fn = jax.shard_map(
            lambda p, c, o: solve_lanes(p, c, o, static),
            mesh=mesh, in_specs=(P("lanes"), P(), P()), out_specs=P("lanes"), check_vma=False,
        )  # fmt: skip
        # XLA's default emitters, not nesjax.engine.jit's: a map's runtime is its product,
        # and on these chunk programs they ran 8-12 % faster (and compiled 2x slower)
        _RUNNERS[key] = (jax.jit(fn), NamedSharding(mesh, P("lanes")))
    return _RUNNERS[key]


def _launch_chunk(points: System, idx: np.ndarray, controller, opts: Options, static: Static, chunk: int):
    """Start a chunk on the devices (JAX dispatches asynchronously): its result handle."""
    fn, sharding = _runner(static)
    pad = np.concatenate([idx, np.full(chunk - idx.size, idx[-1])])  # repeat the last point
    sub = jax.tree_util.tree_map(lambda v: jax.device_put(jnp.asarray(np.asarray(v)[pad]), sharding), points)
    return fn(sub, controller, opts)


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


def _wait_for(store: Store, name: str, n_chunks: int, timeout: float, tick=None) -> None:
    """Multi-process: wait until every process has written its chunks of a pass."""
    deadline = time.monotonic() + timeout
    while not all(store.chunk_path(name, i).exists() for i in range(n_chunks)):
        if time.monotonic() > deadline:
            raise TimeoutError(f"waited {timeout:.0f} s for the other processes' chunks in {store.path}")
        if tick is not None:
            tick()
        for proc in WORKERS:
            if proc.poll() not in (None, 0):
                raise RuntimeError(worker_failure(proc))
        time.sleep(0.2)


def run_sweep(name, points, order, controller, opts, static, chunk, store, progress, timeout, share) -> tuple[dict, float]:
    """Run the points ``order`` (indices into ``points``) in chunks; returns the results
    aligned with ``order`` and the wall time spent computing."""
    n = order.size
    n_chunks = math.ceil(n / chunk)
    pieces = [None] * n_chunks
    me, n_proc = share
    todo = []
    for i in range(n_chunks):
        loaded = store.load(name, i, order[i * chunk : (i + 1) * chunk]) if store is not None else None
        if loaded is not None:
            pieces[i] = loaded
        elif i % n_proc == me:
            todo.append(i)
    sizes = [min(chunk, n - i * chunk) for i in range(n_chunks)]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        done = sum(p["index"].size for p in pieces if p is not None)
        label = f"{name} pass" + (f" ({n_proc} processes)" if n_proc > 1 else "")
        bar = tqdm(total=n, initial=done, desc=label, unit="pt", smoothing=0.3)

    def show_progress():  # the whole map's: chunks written by every process count
        if bar is None:
            return
        if n_proc > 1:
            bar.n = sum(s for i, s in enumerate(sizes) if pieces[i] is not None or store.chunk_path(name, i).exists())
            bar.refresh()
        else:
            bar.n = sum(s for i, s in enumerate(sizes) if pieces[i] is not None)
            bar.refresh()

    seconds = 0.0
    t0 = time.perf_counter()
    try:
        # One chunk in flight ahead of the one being collected: a device that finishes
        # its group early starts on the next chunk instead of waiting for the others.
        flying = None
        for i in [*todo, None]:
            launched = None
            if i is not None:
                idx = order[i * chunk : (i + 1) * chunk]
                launched = (i, idx, _launch_chunk(points, idx, controller, opts, static, chunk))
            if flying is not None:
                j, jdx, sol = flying
                pieces[j] = _collect(sol, jdx)
                if store is not None:
                    store.save(name, j, pieces[j])
                show_progress()
            flying = launched
        seconds = time.perf_counter() - t0 if todo else 0.0
        if n_proc > 1:
            _wait_for(store, name, n_chunks, timeout, show_progress)
            show_progress()
    finally:
        if bar is not None:
            bar.close()
    if n_proc > 1:
        for i, p in enumerate(pieces):
            if p is None:
                idx = order[i * chunk : (i + 1) * chunk]
                pieces[i] = store.load(name, i, idx)
                if pieces[i] is None:  # another process's chunk failed its check: redo it here
                    pieces[i] = _run_chunk(points, idx, controller, opts, static, chunk)
                    store.save(name, i, pieces[i])
    return {f: np.concatenate([p[f] for p in pieces]) for f in RESULT_FIELDS}, seconds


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


def refine_points(fine: dict, err: np.ndarray, sweep, controller, accuracy: float, rounds: int,
                  paired: bool = False, sort: bool = True):  # fmt: skip
    """``nesjax.engine.refine`` over map points: each round's points in one batched
    sweep, sorted by their wanted steps (``sort``); ``paired``: the runs carry their
    own companion (``refine_paired``). Returns the refined results, estimates, rounds
    per point, unsettled points and the seconds spent."""
    seconds = [0.0]

    def run(todo, ctl):
        by_cost = np.argsort(fine["n_wanted"][todo], kind="stable") if sort else np.arange(todo.size)
        res, sec = sweep(f"refine{len(seconds)}", todo[by_cost], ctl)
        seconds.append(sec)
        back = np.argsort(by_cost)  # the sweep's results are in its order
        return {f: v[back] for f, v in res.items()}

    done = (refine_paired if paired else refine_runs)(fine, err, run, controller, accuracy, rounds)
    return done.results, done.err, done.refinements, done.unsettled, sum(seconds)


def template(flat: System) -> System:
    """One design of a flat system (for its layout: shapes and point names)."""
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[0], flat)
