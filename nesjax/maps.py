"""Efficiency maps: E_NES over a grid of parameters, batched, sharded, resumable.

``efficiency_map(params, {"alpha": ..., "xs": ...})`` flattens the grid, runs it in
fixed-size chunks through the lanes-last solver (one compiled program for every
chunk), each chunk split over all local devices with ``shard_map`` (every device runs
its own ``while_loop`` on its lanes: no per-step synchronisation), and returns an
``xarray.Dataset`` with one dimension per axis.

Per-point error estimate: every point is run twice, at the requested ``rtol`` and at
``COARSE_FACTOR`` times it. The estimate is |E_NES(rtol) - E_NES(coarse)|: with the
controller's error roughly proportional to rtol, this exceeds the fine run's own error
by a wide margin where the error is regular, and it flags the hypersensitive points
where it is not. Points whose error bound (twice the estimate, ``HONESTY``) exceeds
``accuracy`` are refined, and flagged INACCURATE if refinement does not settle them.

Lanes of a vmapped or batched ``while_loop`` all run until the slowest one finishes.
The coarse pass tells us each point's cost (its step count), so the fine pass runs the
points sorted by it: chunks hold points of similar cost. ``lane_efficiency`` in the
attributes is useful lane-steps / lane-steps paid.

With ``store=DIR`` every finished chunk is written atomically (``os.replace``) as a
small ``.npz`` next to a manifest that fingerprints every point's parameters and the
options; a rerun skips finished chunks, and a store made for another map is refused.
Under ``jax.distributed`` (several processes), process p takes chunks p, p + P, ...,
and all of them meet at the store (a shared directory) before assembling the result.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import pathlib
import time
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from nesjax.engine import (
    COARSE_FACTOR,
    DEFAULT_ACCURACY,
    MAX_REFINE,
    Options,
    Static,
    final_status,
    lane_bucket,
    make_options,
    make_scheme,
    make_static,
    refine_runs,
    solve_lanes,
)
from nesjax.io import atomic_path, atomic_write_bytes, commit
from nesjax.params import PARAM_NAMES, Params, check_params, expand_shorthands
from nesjax.physics import System
from nesjax.physics.system import SHORTHANDS, flatten_batch, resolve, with_leaves
from nesjax.physics.tree import named_leaves
from nesjax.simulate import check_input, make_controller

DEFAULT_CHUNK = 64  # lockstep chunks sorted by cost: small enough that chunk mates want similar steps
AXIS_ALIASES = tuple(SHORTHANDS)  # k, c, A, T: both edges
RESULT_FIELDS = ("e_nes", "e_nes_upper", "status", "n_steps", "n_rejected", "input_work",
                 "stored_energy", "energy_residual", "n_wanted")  # fmt: skip
LOCKSTEP_RTOL = 3e-3  # lockstep maps: E_NES error <= 7.3e-4 at the 64 reference points, estimate honest at all
LOCKSTEP_BLOCK = 32  # lockstep free phase: steps per controller decision


# ----------------------------------------------------------------------------- rules


def fig5_rule(params: Params) -> Params:
    """The paper's Fig. 5 scaling, per point: k1 = k2 = k, A1 = A2 = 0.5 k and
    T1 = T2 = 0.1 * 2 pi / omega_1(k), with k taken from k1.

    Args:
        params: a batch of points (``k1 == k2``).

    Returns:
        The points with k, A and T set by the rule.

    Raises:
        ValueError: if k1 and k2 differ.
    """
    from nesjax.linear import natural_frequencies

    k1 = np.asarray(params.k1, float)
    if not np.array_equal(np.broadcast_to(k1, np.shape(params.k2)), np.asarray(params.k2, float)):
        raise ValueError("rule 'fig5' needs k1 == k2 (use the axis 'k')")
    ks, inverse = np.unique(np.ravel(k1), return_inverse=True)
    base = Params.tree_unflatten(None, [np.ravel(np.asarray(v, float))[0] for v in params.as_dict().values()])
    w1 = np.array([float(natural_frequencies(base.replace(k=float(k)))[0]) for k in ks])
    period = (0.1 * 2 * np.pi / w1)[inverse].reshape(k1.shape)
    return params.replace(k=k1, A=0.5 * k1, T=period)


RULES: dict[str, Callable[[Params], Params]] = {"fig5": fig5_rule}


# ------------------------------------------------------------------------------ grid


def _check_axes(axes: Mapping[str, Any], system: System | None = None) -> dict[str, np.ndarray]:
    if not isinstance(axes, Mapping) or not axes:
        raise ValueError("axes must be a non-empty mapping {parameter name: 1-D values}")
    known = set(PARAM_NAMES) | set(AXIS_ALIASES)
    out = {}
    for name, values in axes.items():
        if system is not None:
            resolve(system, name)  # ValueError naming the leaves when unknown
        elif name not in known:
            raise ValueError(f"unknown axis {name!r}: use a Params field ({', '.join(PARAM_NAMES)}) or k, c, A, T")
        raw = np.asarray(values)
        if raw.dtype.kind not in "iuf":
            raise ValueError(f"axis {name!r} must hold real numbers, got {values!r}")
        arr = raw.astype(float)
        if arr.ndim != 1:
            raise ValueError(f"axis {name!r} must be 1-D, got shape {arr.shape}")
        if arr.size == 0:
            raise ValueError(f"axis {name!r} is empty")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"axis {name!r} has non-finite values")
        if np.unique(arr).size != arr.size:
            raise ValueError(f"axis {name!r} has repeated values")
        out[name] = arr
    covered = [resolve(system, n) if system is not None else expand_shorthands({n: 0.0}) for n in out]
    fields = [f for c in covered for f in c]
    if len(fields) != len(set(fields)):
        raise ValueError(f"axes {list(out)} set the same parameter twice")
    return out


def grid_points(params: Params, axes: Mapping[str, Any], rule=None) -> tuple[dict[str, np.ndarray], Params]:
    """The flat grid: (checked axes, Params with every field of shape (n_points,)).

    Points are in C order of the axes (the last axis varies fastest)."""
    axes = _check_axes(axes)
    mesh = np.meshgrid(*axes.values(), indexing="ij")
    flat = params.replace(**{name: m.ravel() for name, m in zip(axes, mesh)})
    return axes, _flat_points(flat, mesh[0].size, rule)


def _flat_points(params: Params, n: int, rule=None) -> Params:
    """Every field broadcast to (n,), the rule applied, the values checked."""
    flat = Params.tree_unflatten(None, [np.broadcast_to(np.asarray(v, float), (n,)).copy()
                                        for v in params.as_dict().values()])  # fmt: skip
    if rule is not None:
        fn = RULES.get(rule) if isinstance(rule, str) else rule
        if fn is None:
            raise ValueError(f"unknown rule {rule!r}; known: {', '.join(RULES)}")
        flat = fn(flat)
        if not isinstance(flat, Params):
            raise TypeError("a rule must return a nesjax.Params")
        flat = Params.tree_unflatten(None, [np.broadcast_to(np.asarray(v, float), (n,)).copy()
                                            for v in flat.as_dict().values()])  # fmt: skip
    check_params(flat.as_dict())
    return flat


# ----------------------------------------------------------------------------- store


def _fingerprint(points: System, record: dict) -> str:
    h = hashlib.sha256(json.dumps(record, sort_keys=True).encode())
    for path, v in named_leaves(points).items():
        h.update(path.encode() + np.ascontiguousarray(v, dtype=np.float64).tobytes())
    return h.hexdigest()


class StoreWarning(UserWarning):
    """A chunk file of a map store could not be trusted and is being recomputed."""


CHUNK_FORMAT = "nesjax-map-chunk/3"


def _digest(data: Mapping[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for key in sorted(data):
        arr = np.ascontiguousarray(data[key])
        h.update(key.encode() + str(arr.dtype).encode() + str(arr.shape).encode() + arr.tobytes())
    return h.hexdigest()


class _Store:
    """A directory of finished chunks (``<pass>-<index>.npz``) and a manifest.

    Every chunk carries the fingerprint of the whole map (its points and options),
    its pass and index, and a digest of its arrays; a chunk that fails any check on
    load (unreadable, from another map, another chunk's file, altered) is recomputed
    with a ``StoreWarning`` naming the file. The manifest records the map's settings
    for people, and makes a rerun with other settings fail early with a clear error.
    """

    def __init__(self, path, key: str, record: dict):
        self.path = pathlib.Path(path)
        self.key = key
        if self.path.exists() and not self.path.is_dir():
            raise ValueError(f"store {str(self.path)!r} exists and is not a directory")
        self.path.mkdir(parents=True, exist_ok=True)
        manifest = self.path / "manifest.json"
        mine = {"format": "nesjax-map-store/2", "key": key, "record": record}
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
            elif any(data.get(f) is None or np.shape(data[f]) != expected_index.shape for f in RESULT_FIELDS):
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


# ---------------------------------------------------------------------------- runner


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
        _RUNNERS[key] = (jax.jit(fn), NamedSharding(mesh, P("lanes")))
    return _RUNNERS[key]


def _run_chunk(points: System, idx: np.ndarray, controller, opts: Options, static: Static, chunk: int) -> dict:
    fn, sharding = _runner(static)
    pad = np.concatenate([idx, np.full(chunk - idx.size, idx[-1])])  # repeat the last point
    sub = jax.tree_util.tree_map(lambda v: jax.device_put(jnp.asarray(np.asarray(v)[pad]), sharding), points)
    sol = fn(sub, controller, opts)
    if sol.n_wanted is None:  # per-lane clocks: every lane took what it wanted
        sol = dataclasses.replace(sol, n_wanted=sol.n_steps.astype(np.float64))
    out = {name: np.asarray(getattr(sol, name))[: idx.size] for name in RESULT_FIELDS}
    out["index"] = idx
    return out


def _wait_for(store: _Store, name: str, n_chunks: int, timeout: float, tick=None) -> None:
    """Multi-process: wait until every process has written its chunks of a pass."""
    deadline = time.monotonic() + timeout
    while not all(store.chunk_path(name, i).exists() for i in range(n_chunks)):
        if time.monotonic() > deadline:
            raise TimeoutError(f"waited {timeout:.0f} s for the other processes' chunks in {store.path}")
        if tick is not None:
            tick()
        for proc in _WORKERS:
            if proc.poll() not in (None, 0):
                raise RuntimeError(_worker_failure(proc))
        time.sleep(0.2)


def _sweep(name, points, order, controller, opts, static, chunk, store, progress, timeout, share) -> tuple[dict, float]:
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
    try:
        for i in todo:
            idx = order[i * chunk : (i + 1) * chunk]
            t0 = time.perf_counter()
            pieces[i] = _run_chunk(points, idx, controller, opts, static, chunk)
            seconds += time.perf_counter() - t0
            if store is not None:
                store.save(name, i, pieces[i])
            show_progress()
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


def _lane_efficiency(wanted_in_order: np.ndarray, steps_in_order: np.ndarray, chunk: int, n_dev: int) -> float:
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


def _in_point_order(results: dict, order: np.ndarray, n: int) -> dict:
    out = {}
    for f, v in results.items():
        out[f] = np.empty(n, dtype=v.dtype)
        out[f][order] = v
    return out


# ------------------------------------------------------------------------------- API


def _system_grid(system: System, axes: Mapping[str, Any] | None, rule):
    """The flat grid of a ``System``: (checked axes, flat lanes-first System, n)."""
    from nesjax.physics.system import batch_shape

    if axes is None:
        shape = batch_shape(system)
        if len(shape) != 1:
            raise ValueError("a list of designs needs leaves with one batch axis (one value per point)")
        flat, _ = flatten_batch(system)
        n = shape[0]
        axes = {"point": np.arange(n, dtype=float)}
    else:
        if batch_shape(system) != ():
            raise ValueError("the base system must be a single design; put the varying leaves in axes")
        axes = _check_axes(axes, system)
        mesh = np.meshgrid(*axes.values(), indexing="ij")
        flat = with_leaves(system, {name: m.ravel() for name, m in zip(axes, mesh)})
        flat, _ = flatten_batch(flat)
        n = mesh[0].size
    if rule is not None:
        if isinstance(rule, str) or not callable(rule):
            raise ValueError(f"rule {rule!r}: the paper's rules act on Params; for a System give a function "
                             "System -> System (flat, one value per point)")  # fmt: skip
        flat = rule(flat)
        if not isinstance(flat, System):
            raise TypeError("a rule must return a nesjax.System")
        flat, _ = flatten_batch(flat)
    flat.check()
    return axes, flat, n


def efficiency_map(
    params: Params | System | None = None,
    axes: Mapping[str, Any] | None = None,
    *,
    t_end: float = 20.0,
    rule: str | Callable | None = None,
    chunk_size: int = DEFAULT_CHUNK,
    store: str | os.PathLike | None = None,
    progress: bool = True,
    accuracy: float = DEFAULT_ACCURACY,
    estimate: bool = True,
    sort: bool = True,
    workers: int = 1,
    share: tuple[int, int] | None = None,
    timeout: float = 3600.0,
    n_modes: int = 7,
    rtol: float | None = None,
    dt: float | None = None,
    dt0: float | None = None,
    dt_min: float = 1e-9,
    dt_max: float = 0.05,
    max_steps: int | None = None,
    scheme: str = "yoshida4",
    cubic: str = "discrete_gradient",
    lockstep: bool = True,
    refine: int = MAX_REFINE,
):
    """E_NES over a grid of parameters (or a list of designs), as an ``xarray.Dataset``.

    Args:
        params: the base design: the paper's ``Params`` (default) or any ``System``;
            with ``axes=None``, a list of designs (leaves with one batch axis, one
            value per point; the result has a ``point`` dimension).
        axes: {name: 1-D values}. For ``Params``: any field, or the shorthands
            k, c, A, T (both supports / pulses). For a ``System``: any leaf path
            (``"nes[0].alpha"``, ``"structure.k1"``, ``"loads[0].amplitude"``) or a
            paper alias that resolves on it.
        t_end: final time.
        rule: ``"fig5"`` or a function deriving other parameters per point (it gets
            and returns flat arrays: ``Params -> Params``, or ``System -> System``).
        chunk_size: lanes per compiled call (memory is bounded by it, not by the
            grid size); split over all local devices.
        store: a directory where every finished chunk is kept, verified on load
            (resume by calling again with the same arguments).
        progress: a progress bar per pass (the whole map's, across processes).
        accuracy: points whose error bound (twice the estimate) exceeds it are
            refined (``refine``) and, if the answer still does not settle, flagged
            INACCURATE.
        estimate: run the coarse pass that gives the per-point error estimate (and
            the cost used to sort points into chunks).
        sort: run the fine pass in chunks of similar cost (needs ``estimate``).
        lockstep: the lanes of a chunk share one step-size sequence, set by the
            lane that needs the finest steps (``nesjax.engine.lockstep``: several
            times faster per point); False gives every point its own steps, the same
            as ``simulate`` of that point.
        refine: rounds of refinement (``nesjax.engine.refine``): a point whose
            error bound exceeds ``accuracy`` is rerun at rtol / 4 and dt_max /
            4^(1/2.5) (all such points batched), then / 16, ..., until two successive
            refinements agree within ``accuracy / 2``; the finest run is kept, its
            ``error_estimate`` is that last difference, ``refinements`` counts the
            rounds, and a point that never settles keeps INACCURATE. 0: none.
        workers: worker processes sharing the chunks through the store (on CPU,
            in-process devices, ``nesjax.configure(cpu_devices=...)``, are faster).
        share: (i, n): this process's share under ``jax.distributed``.
        timeout: seconds to wait for other processes' chunks.
        n_modes: as for ``simulate`` (``Params`` only).
        rtol: as for ``simulate`` (default: 3e-3 in lockstep, where every lane is
            stepped at least as finely as its own error asks; 1.1e-3 otherwise).
        dt: as for ``simulate``.
        dt0: as for ``simulate``.
        dt_min: as for ``simulate``.
        dt_max: as for ``simulate``.
        max_steps: as for ``simulate``.
        scheme: as for ``simulate``.
        cubic: as for ``simulate``.

    Returns:
        A Dataset with one dimension per axis and the variables ``e_nes``,
        ``e_nes_upper``, ``status``, ``n_steps``, ``n_rejected``, ``error_estimate``
        (NaN when ``estimate=False``), ``e_nes_coarse``, ``refinements``,
        ``n_wanted`` (the steps a point alone would have taken), ``input_work``,
        ``stored_energy``, ``energy_residual``, the per-point values of parameters a
        rule changed, and the base parameters and run settings as attributes.

    Raises:
        TypeError, ValueError: bad arguments, named, before any compile.
    """
    import xarray as xr

    import nesjax

    wall0 = time.perf_counter()
    params = Params() if params is None else params
    call_params, call_axes = params, axes  # as given: what worker processes are started with
    if not isinstance(params, Params | System):
        raise TypeError(f"params must be a nesjax.Params or nesjax.System, got {type(params).__name__}")
    if isinstance(chunk_size, bool) or int(chunk_size) != chunk_size or chunk_size < 1:
        raise ValueError(f"chunk_size must be an integer >= 1, got {chunk_size!r}")
    if not (isinstance(accuracy, int | float) and math.isfinite(accuracy) and accuracy > 0):
        raise ValueError(f"accuracy must be finite and > 0, got {accuracy!r}")
    if isinstance(workers, bool) or int(workers) != workers or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    if share is None:
        share = (jax.process_index(), jax.process_count())
    me, n_share = (int(share[0]), int(share[1]))
    if not 0 <= me < n_share:
        raise ValueError(f"share must be (i, n) with 0 <= i < n, got {share!r}")
    if n_share > 1 and store is None:
        raise ValueError("several processes (workers, jax.distributed) need a shared store= directory")
    if not isinstance(lockstep, bool):
        raise ValueError(f"lockstep must be True or False, got {lockstep!r}")
    if isinstance(refine, bool) or not isinstance(refine, int | np.integer) or not 0 <= refine <= 8:
        raise ValueError(f"refine must be an integer in 0..8, got {refine!r}")
    if not isinstance(estimate, bool):
        raise ValueError(f"estimate must be True or False, got {estimate!r}")
    if rtol is None:
        rtol = LOCKSTEP_RTOL if lockstep else nesjax.engine.DEFAULT_RTOL
    controller = make_controller(rtol=rtol, dt=dt, dt0=dt0, dt_min=dt_min, dt_max=dt_max)
    scheme_obj = make_scheme(scheme, cubic)
    derived, base_attrs = {}, {}
    if isinstance(params, Params):
        ndims = [np.ndim(v) for v in params.as_dict().values()]
        if axes is None and not any(ndims):
            raise ValueError("axes is required, e.g. {'alpha': np.geomspace(50, 2000, 64)}")
        if axes is not None and any(ndims):
            raise ValueError("params must be a single design (scalar fields); put the varying ones in axes")
        if axes is None and max(ndims) > 1:
            raise ValueError("a list of designs needs 1-D params fields (one value per point)")
        if axes is None:  # a list of designs: params fields are (n,) arrays, broadcast
            n = np.broadcast_shapes(*(np.shape(v) for v in params.as_dict().values()))[0]
            pts = _flat_points(params, n, rule)
            axes = {"point": np.arange(n, dtype=float)}
            params = Params.tree_unflatten(None, [float(np.ravel(v)[0]) for v in pts.as_dict().values()])
        else:
            axes, pts = grid_points(params, axes, rule)
        if isinstance(n_modes, bool) or not isinstance(n_modes, int | np.integer) or n_modes < 1:
            raise ValueError(f"n_modes must be an integer >= 1, got {n_modes!r}")
        base_flat = params.to_floats()
        base_attrs = {f"param_{k}": v for k, v in base_flat.items()}
        for name, v in pts.as_dict().items():
            if name not in expand_axes(axes) and not np.all(v == base_flat[name]):
                derived[name] = v
        points, _ = flatten_batch(pts.to_system(n_modes=int(n_modes)))
        n = pts.alpha.shape[0]
        description = {"base": base_flat, "n_modes": int(n_modes)}
    else:
        axes, points, n = _system_grid(params, axes, rule)
        description = {"base": {k: np.asarray(v).tolist() for k, v in named_leaves(params).items()}
                       if call_axes is not None else "list", "system": repr(jax.tree_util.tree_structure(params))}  # fmt: skip
    check_input(points)
    opts = make_options(t_end, controller, max_steps)
    chunk = int(chunk_size)
    n_dev = len(jax.local_devices())
    chunk = n_dev * math.ceil(chunk / n_dev)  # every device gets the same number of lanes
    chunk = min(chunk, n_dev * math.ceil(n / n_dev))
    static = make_static(points, n, _template(points), scheme_obj, controller,
                         lockstep_block=LOCKSTEP_BLOCK if lockstep else 0)  # fmt: skip
    record = {
        "axes": {k: v.tolist() for k, v in axes.items()}, "rule": getattr(rule, "__name__", rule),
        **description, "options": {**{k: float(v) for k, v in opts._asdict().items()},
                                   **{k: float(v) for k, v in named_leaves(controller).items()}},
        "static": repr(static), "chunk": chunk, "estimate": bool(estimate), "sort": bool(sort),
        "coarse_factor": COARSE_FACTOR, "refine": int(refine), "accuracy": float(accuracy),
    }  # fmt: skip
    tmp_store = None
    if workers > 1 and n_share == 1:
        if store is None:
            import tempfile

            tmp_store = tempfile.TemporaryDirectory(prefix="nesjax-map-")
            store = tmp_store.name
        share, n_share = (0, workers), workers
        me = 0
    st = _Store(store, _fingerprint(points, record), record) if store is not None else None
    procs = []
    if workers > 1 and me == 0 and share == (0, workers):
        procs = _start_workers(
            dict(params=call_params, axes=call_axes, t_end=t_end, rule=rule, chunk_size=chunk_size, store=store,
                 progress=False, accuracy=accuracy, estimate=estimate, sort=sort, timeout=timeout, n_modes=n_modes,
                 rtol=rtol, dt=dt, dt0=dt0, dt_min=dt_min, dt_max=dt_max, max_steps=max_steps, scheme=scheme,
                 cubic=cubic, lockstep=lockstep, refine=refine),
            workers, store,
        )  # fmt: skip

    natural = np.arange(n)
    timings = {}
    coarse = None
    def sweep(name, order, ctl):
        size = chunk
        if name.startswith("refine"):  # a few points: a small program (one per power of two) of as many lanes
            size = min(chunk, n_dev * lane_bucket(math.ceil(order.size / n_dev)))
        return _sweep(name, points, order, ctl, opts, static, size, st, progress, timeout, (me, n_share))

    try:
        if estimate:
            res, timings["coarse_seconds"] = sweep("coarse", natural, controller.coarse(COARSE_FACTOR))
            coarse = _in_point_order(res, natural, n)
        order = natural
        if coarse is not None and sort:
            order = np.argsort(coarse["n_wanted"], kind="stable")
        res, timings["fine_seconds"] = sweep("fine", order, controller)
        fine = _in_point_order(res, order, n)
        efficiency = _lane_efficiency(res["n_wanted"], res["n_steps"], chunk, n_dev)
        err = np.abs(fine["e_nes"] - coarse["e_nes"]) if coarse is not None else np.full(n, np.nan)
        refinements, unsettled = np.zeros(n, np.int32), np.zeros(n, bool)
        if coarse is not None and controller.adaptive and refine:
            fine, err, refinements, unsettled, timings["refine_seconds"] = _refine(fine, err, sweep, controller,
                                                                                   accuracy, refine)  # fmt: skip
    except BaseException:
        _stop_workers(procs, kill=True)
        raise
    _stop_workers(procs)
    for proc in procs:
        if proc.returncode != 0:
            raise RuntimeError(_worker_failure(proc))
    if tmp_store is not None:
        tmp_store.cleanup()

    shape = tuple(v.size for v in axes.values())
    dims = tuple(axes)
    status = final_status(fine["status"], err, unsettled, accuracy) if coarse is not None else fine["status"]
    data = {name: (dims, fine[name].reshape(shape)) for name in RESULT_FIELDS}
    data["status"] = (dims, status.reshape(shape))
    data["error_estimate"] = (dims, err.reshape(shape))
    data["refinements"] = (dims, refinements.reshape(shape))
    if coarse is not None:
        data["e_nes_coarse"] = (dims, coarse["e_nes"].reshape(shape))
    for name, v in derived.items():
        data[name] = (dims, v.reshape(shape))
    lay = static.layout
    attrs = dict(base_attrs)
    attrs.update(
        nesjax_version=nesjax.__version__, t_end=float(opts.t_end),
        rtol=float(controller.rtol) if controller.adaptive else 0.0,
        n_modes=int(n_modes) if isinstance(call_params, Params) else 0, structure=lay.structure,
        scheme=scheme_obj.name, cubic=scheme_obj.cubic,
        fixed_dt=float(controller.dt) if not controller.adaptive else 0.0, rule=str(record["rule"] or ""),
        accuracy=float(accuracy), coarse_factor=COARSE_FACTOR if estimate else 0.0,
        chunk_size=chunk, n_devices=n_dev, n_processes=n_share,
        n_points=n, n_flagged=int(np.count_nonzero(status)),
        lane_efficiency=efficiency,
        lockstep=int(lockstep), n_refined=int(np.count_nonzero(refinements)),
        n_unsettled=int(np.count_nonzero(unsettled)),
        **{k: float(v) for k, v in timings.items()}, wall_seconds=time.perf_counter() - wall0,
    )  # fmt: skip
    coords = {name: (name, v) for name, v in axes.items()}
    ds = xr.Dataset(data, coords=coords, attrs=attrs)
    _annotate(ds)
    return ds


def _refine(fine: dict, err: np.ndarray, sweep, controller, accuracy: float, rounds: int):
    """``nesjax.engine.refine`` over map points: each round's points in one batched
    sweep, sorted by their wanted steps. Returns the refined results, estimates,
    rounds per point, unsettled points and the seconds spent."""
    seconds = [0.0]

    def run(todo, ctl):
        by_cost = np.argsort(fine["n_wanted"][todo], kind="stable")
        res, sec = sweep(f"refine{len(seconds)}", todo[by_cost], ctl)
        seconds.append(sec)
        back = np.argsort(by_cost)  # the sweep's results are in its order
        return {f: v[back] for f, v in res.items()}

    done = refine_runs(fine, err, run, controller, accuracy, rounds)
    return done.results, done.err, done.refinements, done.unsettled, sum(seconds)


def _template(flat: System) -> System:
    """One design of a flat system (for its layout: shapes and point names)."""
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[0], flat)


def _annotate(ds) -> None:
    """Long names and units of a map's variables."""
    meta = {
        "e_nes": ("NES efficiency E_d / W_in at t_end", "1"),
        "e_nes_upper": ("(E_d + stored) / W_in at t_end: upper end of E_NES(infinity)", "1"),
        "e_nes_coarse": (f"E_NES of the coarse companion run (rtol x {COARSE_FACTOR:g})", "1"),
        "refinements": ("refinement rounds (rtol / 4 each) until two successive runs agreed; 0: none needed", "1"),
        "n_wanted": ("steps the point alone would have taken (lockstep chunks step as their finest lane)", "1"),
        "error_estimate": (f"|E_NES(rtol) - E_NES({COARSE_FACTOR:g} rtol)|, the E_NES error estimate", "1"),
        "status": ("status bits (0 ok; 16: error estimate above accuracy; see nesjax.describe_status)", "1"),
        "n_steps": ("accepted steps", "1"), "n_rejected": ("rejected steps", "1"),
        "input_work": ("input work W_in at t_end", "EI / L"), "stored_energy": ("energy stored at t_end", "EI / L"),
        "energy_residual": ("W_in - stored - dissipated (discrete energy balance)", "EI / L"),
    }  # fmt: skip
    for name, (long_name, units) in meta.items():
        if name in ds:
            ds[name].attrs.update(long_name=long_name, units=units)


_WORKERS: list = []  # the worker processes of the map in progress (this process's)


def worker_entry(path: str, index: int, workers: int) -> None:
    """A worker process: load the map's arguments and run its share of the chunks."""
    import pickle

    from nesjax.config import configure

    with open(path, "rb") as fh:
        kwargs, cache_dir = pickle.load(fh)
    configure(compilation_cache=cache_dir or False)  # the parent's compiled programs
    efficiency_map(**kwargs, share=(index, workers))


def _start_workers(kwargs: dict, workers: int, store_path) -> list:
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
        log = open(pathlib.Path(store_path) / f".worker-{i}.log", "wb")  # noqa: SIM115 - closed in _stop_workers
        proc = subprocess.Popen([sys.executable, "-c", code, str(path), str(i), str(workers)],
                                stdout=log, stderr=subprocess.STDOUT)  # fmt: skip
        proc.log = log
        procs.append(proc)
    _WORKERS[:] = procs
    return procs


def _worker_failure(proc) -> str:
    proc.log.flush()
    tail = pathlib.Path(proc.log.name).read_text(errors="replace").strip().splitlines()[-5:]
    return f"map worker process exited with code {proc.returncode}: " + " | ".join(tail)


def _stop_workers(procs, *, kill: bool = False) -> None:
    for proc in procs:
        if kill and proc.poll() is None:
            proc.kill()
        proc.wait()
        proc.log.close()
    _WORKERS.clear()


def expand_axes(axes: Mapping[str, Any]) -> set[str]:
    """The Params fields the axes set (shorthands expanded; a ``point`` axis sets none)."""
    return {f for name in axes if name != "point" for f in expand_shorthands({name: 0.0})}


def points_per_second(ds) -> float:
    """Throughput of a map: points / wall-clock seconds of the whole call (both passes,
    compilation and worker start-up included)."""
    seconds = ds.attrs.get("wall_seconds", 0.0)
    return ds.attrs["n_points"] / seconds if seconds > 0 else float("nan")


# --------------------------------------------------------------------------- writing


def save_map(ds, path) -> pathlib.Path:
    """Write a map atomically: ``.nc`` (NetCDF3 through scipy) or ``.zarr`` (a directory).

    Args:
        ds: the ``xarray.Dataset`` of ``efficiency_map`` (or any Dataset).
        path: the file (``.nc``) or directory (``.zarr``) to write.

    Returns:
        The path written.

    Raises:
        ValueError: the suffix is neither ``.nc`` nor ``.zarr``.
    """
    import shutil

    path = pathlib.Path(path)
    if path.suffix not in (".nc", ".zarr"):
        raise ValueError(f"map output must end in .nc or .zarr, got {str(path)!r}")
    path, tmp = atomic_path(path)
    try:
        if path.suffix == ".nc":
            ds.to_netcdf(tmp, engine="scipy", format="NETCDF3_64BIT")
            commit(tmp, path)
        else:
            tmp.unlink()
            ds.to_zarr(tmp, mode="w", zarr_format=2)  # v2: readable by every zarr reader
            if path.exists():
                shutil.rmtree(path)
            commit(tmp, path)
    finally:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
    return path


def save_mat(ds, path) -> pathlib.Path:
    """MATLAB export: every variable and axis as an array (axes in dimension order).

    Args:
        ds: the ``xarray.Dataset`` of ``efficiency_map``.
        path: a ``.mat`` file name.

    Returns:
        The path written.

    Raises:
        ValueError: the suffix is not ``.mat``.
    """
    import scipy.io

    path = pathlib.Path(path)
    if path.suffix != ".mat":
        raise ValueError(f"--mat needs a .mat file name, got {str(path)!r}")
    out = {name: np.asarray(ds[name].values, dtype=float) for name in ds.data_vars}
    for name in ds.dims:
        out[f"axis_{name}"] = np.asarray(ds[name].values, dtype=float)
    out["axis_names"] = np.array(list(ds.dims), dtype=object)
    out["attrs"] = {k: v for k, v in ds.attrs.items()}
    path, tmp = atomic_path(path)
    try:
        scipy.io.savemat(tmp, out, do_compression=True)
        commit(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
