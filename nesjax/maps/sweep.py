"""Sweeps of a map: chunks over the local devices (``shard_map``) or as tasks on a Dask
cluster, in a cost order, and the refinement rounds; results back in point order."""

from __future__ import annotations

import dataclasses
import math
import threading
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
    side_by_side,
    solve_lanes,
    stored_call,
)
from nesjax.maps.store import RESULT_FIELDS
from nesjax.physics import System

_RUNNERS: dict[tuple, Callable] = {}
_RUNNERS_LOCK = threading.Lock()  # refinement rounds run side by side in threads: one jit per key


def _runner(static: Static) -> tuple[Callable, Any]:
    """(compiled chunk function, input sharding over the local devices)."""
    devices = jax.local_devices()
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


def _launch_chunk(points: System, idx: np.ndarray, controller, opts: Options, static: Static, chunk: int):
    """Start a chunk on the devices (JAX dispatches asynchronously): its result handle."""
    fn, sharding = _runner(static)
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


def run_sweep(name, points, order, controller, opts, static, group: int, per_call: int, store, progress,
              client=None, timeout: float = 3600.0) -> tuple[dict, float]:  # fmt: skip
    """Run the points ``order`` (indices into ``points``) in chunks of ``per_call``
    lockstep groups of ``group`` points, here or (``client``) as tasks on a Dask
    cluster; each finished chunk goes to the store as it arrives. Returns the results
    aligned with ``order`` and the wall time spent computing."""
    chunk = per_call * group
    n = order.size
    n_chunks = math.ceil(n / chunk)
    pieces = [None] * n_chunks
    todo = []
    for i in range(n_chunks):
        loaded = store.load(name, i, order[i * chunk : (i + 1) * chunk]) if store is not None else None
        if loaded is not None:
            pieces[i] = loaded
        else:
            todo.append(i)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        done = sum(p["index"].size for p in pieces if p is not None)
        label = f"{name} pass" + (f" ({len(client.nthreads())} workers)" if client is not None else "")
        bar = tqdm(total=n, initial=done, desc=label, unit="pt", smoothing=0.3)

    def finished(i: int, piece: dict) -> None:
        pieces[i] = piece
        if store is not None:
            store.save(name, i, piece)
        if bar is not None:
            bar.update(piece["index"].size)

    t0 = time.perf_counter()
    try:
        if client is None:
            _sweep_here(points, order, todo, chunk, controller, opts, static, finished)
        else:
            from nesjax.cluster import run_tasks

            def with_index(j: int, res: dict) -> None:
                i = todo[j]
                finished(i, {**res, "index": order[i * chunk : (i + 1) * chunk]})

            argsets = ((_subset(points, order[i * chunk : (i + 1) * chunk]), controller, opts, static, group)
                       for i in todo)  # fmt: skip
            run_tasks(client, chunk_task, argsets, name=f"map-{name}", timeout=timeout, on_result=with_index)
    finally:
        if bar is not None:
            bar.close()
    seconds = time.perf_counter() - t0 if todo else 0.0
    return {f: np.concatenate([p[f] for p in pieces]) for f in RESULT_FIELDS}, seconds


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


def refine_points(fine: dict, err: np.ndarray, sweep, controller, rule, paired: bool = False, sort: bool = True,
                  threads: bool = True):  # fmt: skip
    """``nesjax.engine.refine`` over map points under ``rule`` (a ``Refinement``): each round's points in one batched
    sweep, sorted by their wanted steps (``sort``); ``paired``: the runs carry their
    own companion (``refine_paired``; ``threads``: the rounds it can run at once run
    side by side in threads, here, not on a cluster). Returns the refined results, estimates,
    rounds per point, unsettled points and the seconds spent."""
    seconds = [0.0]
    names = iter(range(1, 1 << 30))  # refine1, refine2, ...: fixed by the order of the calls (the store's names)

    def run(todo, ctl, name=None):
        name = name or f"refine{next(names)}"
        by_cost = np.argsort(fine["n_wanted"][todo], kind="stable") if sort else np.arange(todo.size)
        res, sec = sweep(name, todo[by_cost], ctl)
        seconds.append(sec)
        back = np.argsort(by_cost)  # the sweep's results are in its order
        return {f: v[back] for f, v in res.items()}

    def run_many(jobs):
        """Several rounds' sweeps side by side (``side_by_side``); the wall time counts once."""
        labelled = [(lanes, ctl, f"refine{next(names)}") for lanes, ctl in jobs]
        t0, before = time.perf_counter(), len(seconds)
        out = side_by_side(run, labelled)
        del seconds[before:]
        seconds.append(time.perf_counter() - t0)
        return out

    if paired:
        done = refine_paired(fine, err, run, controller, rule, run_many=run_many if threads else None)
    else:
        done = refine_runs(fine, err, run, controller, rule)
    return done.results, done.err, done.refinements, done.unsettled, sum(seconds)


def template(flat: System) -> System:
    """One design of a flat system (for its layout: shapes and point names)."""
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[0], flat)
