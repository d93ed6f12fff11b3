"""``efficiency_map``: a grid (or list) of designs in, an ``xarray.Dataset`` out."""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax
import numpy as np

from nesjax import checks
from nesjax.cluster import check_client, client_for, devices_per_worker, require_distributed
from nesjax.engine import (
    COARSE_FACTOR,
    DEFAULT_ACCURACY,
    DEFAULT_RTOL,
    LOCKSTEP_RTOL,
    MAX_REFINE,
    REFINE_BLOCK,
    Controller,
    Refinement,
    Scheme,
    final_status,
    lane_bucket,
    make_controller,
    make_options,
    make_scheme,
    make_static,
    rule_from,
)
from nesjax.maps.axes import system_grid
from nesjax.maps.dataset import annotate
from nesjax.maps.store import RESULT_FIELDS, Store, fingerprint
from nesjax.maps.sweep import (
    Sweep,
    in_point_order,
    lane_efficiency,
    refine_points,
    run_sweeps,
    template,
)
from nesjax.params import Params, as_system, in_form_of, paper_labels, paper_values, system_function
from nesjax.physics import System
from nesjax.physics.inputs import check_input
from nesjax.physics.system import resolve
from nesjax.physics.tree import named_leaves
from nesjax.version import __version__

# Lanes per device per compiled call: a lockstep group (points that share a clock). Small
# enough that group mates want similar steps, large enough that a step's kernels are
# not all overhead; the groups do not depend on the number of devices.
DEFAULT_CHUNK = 64
MAX_CHUNK = 1 << 20


LOCKSTEP_BLOCK = 128  # lockstep free phase: steps per controller decision
COMPANION = 2  # the estimate's companion: the same run at this multiple of the step ((p, q): p / q)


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
    client: Any = None,
    share: tuple[int, int] | None = None,
    timeout: float = 3600.0,
    n_modes: int = 7,
    rtol: float | None = None,
    dt: float | None = None,
    dt0: float | None = None,
    dt_min: float = 1e-9,
    dt_max: float = 0.05,
    max_steps: int | None = None,
    scheme: str | Scheme = "yoshida4",
    cubic: str | None = None,
    lockstep: bool = True,
    refine: int | Refinement = MAX_REFINE,
    controller: Controller | None = None,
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
        chunk_size: lanes per device per compiled call (memory is bounded by it, not
            by the grid size): a lockstep group of consecutive points, the same
            whatever the number of devices, so a map gives the same numbers on one
            device or several.
        store: a directory where every finished chunk is kept, verified on load
            (resume by calling again with the same arguments).
        progress: a progress bar per pass (the whole map's, across processes).
        accuracy: points whose error bound (twice the estimate) exceeds it are
            refined (``refine``) and, if the answer still does not settle, flagged
            INACCURATE.
        estimate: the per-point error estimate: in lockstep each lane's companion,
            the same run at twice the step in the same loop (``e_nes_coarse``);
            with per-lane clocks a coarse pass at 4 x rtol, which also sorts the fine
            pass by cost.
        sort: run the refinement rounds (and, with per-lane clocks, the fine pass)
            in chunks of similar cost.
        lockstep: the lanes of a chunk share one step-size sequence, set by the
            lane that needs the finest steps (``nesjax.engine.lockstep``: several
            times faster per point); False gives every point its own steps, the same
            as ``simulate`` of that point.
        refine: rounds of refinement (``nesjax.engine.refine``): a point whose
            error bound exceeds ``accuracy`` is rerun at rtol / 4 and dt_max /
            4^(1/2.5) (all such points batched), then / 16. In lockstep a refined run
            settles when its own companion and the run before it both agree with it
            within ``accuracy / 2`` (``refine_paired``; two rounds for a point whose
            first bound exceeded ``SENSITIVE`` accuracies), with per-lane clocks when
            two successive refinements agree; the finest run is kept, ``refinements``
            counts the rounds, and a point that does not settle keeps INACCURATE.
            0: none. Or the whole rule, ``nj.Refinement(accuracy=..., rounds=...,
            honesty=..., ladder=...)``, which then carries the accuracy.
        workers: > 1: run on a Dask cluster of that many worker processes on this
            machine (``nesjax.cluster.local_cluster``; needs ``nesjax[dask]``). On
            CPU, in-process devices (``nesjax.configure(cpu_devices=...)``) cost
            less: no second compile, no transfers.
        client: a ``distributed.Client`` or a scheduler address: every chunk of
            every pass is a task on that cluster, handed to workers as they free up
            and rerun elsewhere if a worker dies (``nesjax.cluster``); a task is one
            lockstep group per device of the largest worker, so the numbers are
            those of the same map without a client on as many devices. Results
            come back here and into ``store`` as they finish.
        share: retired (the ``jax.distributed`` round robin); use ``client``.
        timeout: with a cluster, seconds without any task finishing before the
            map gives up with a ``TimeoutError`` (no workers, or all stuck).
        n_modes: as for ``simulate`` (``Params`` only).
        rtol: as for ``simulate`` (default: 6e-3 in lockstep, where every lane is
            stepped at least as finely as its own error asks; 1.1e-3 otherwise).
        dt: as for ``simulate``.
        dt0: as for ``simulate``.
        dt_min: as for ``simulate``.
        dt_max: as for ``simulate``.
        max_steps: as for ``simulate``.
        scheme: as for ``simulate``.
        cubic: as for ``simulate``.
        controller: as for ``simulate`` (instead of rtol, dt, dt0, dt_min, dt_max).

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
    wall0 = time.perf_counter()
    # as given: what worker processes are started with
    params = Params() if params is None else params
    system = as_system(params, n_modes)  # the model given, as the System the map runs
    refinement = rule_from(refine, accuracy, MAX_REFINE)
    _check_options(chunk_size, refinement.accuracy, workers, client, share, store, lockstep, refinement.rounds, estimate, sort,
                   progress, timeout)  # fmt: skip
    if rtol is None and controller is None:
        rtol = LOCKSTEP_RTOL if lockstep else DEFAULT_RTOL
    controller = make_controller(rtol=rtol, dt=dt, dt0=dt0, dt_min=dt_min, dt_max=dt_max, controller=controller)
    scheme_obj = make_scheme(scheme, cubic)
    grid = _grid(params, system, axes, rule, n_modes)
    check_input(grid.points)
    opts = make_options(t_end, controller, max_steps)
    with client_for(client, workers, timeout) as cluster:
        n_dev = len(jax.local_devices()) if cluster is None else devices_per_worker(cluster)
        n_proc = 1 if cluster is None else len(cluster.nthreads())
        # one group of lanes per device and call: consecutive points of the run's order,
        # the same groups whatever the number of devices (a call of fewer points pads)
        group = min(int(chunk_size), lane_bucket(grid.n))
        chunk = n_dev * group
        static = make_static(grid.points, grid.n, template(grid.points), scheme_obj, controller,
                             lockstep_block=LOCKSTEP_BLOCK if lockstep else 0)  # fmt: skip
        # the estimate rides along in lockstep: the same run at twice the step, in the same loop
        paired = bool(estimate and lockstep and controller.adaptive)
        static = static._replace(companion=(COMPANION,) if paired else ())
        record = _record(grid, rule, opts, controller, static, chunk, estimate, sort, refinement)
        st = Store(store, fingerprint(grid.points, record), record) if store is not None else None

        sweep_many = _sweeper(grid.points, static, group, n_dev, opts, st, progress, cluster, timeout)
        run_passes = _paired_passes if paired else _passes
        passes = run_passes(sweep_many, grid.n, controller, estimate, sort, refinement, chunk, n_dev)
    attrs = _attrs(opts, controller, system, static, scheme_obj, str(record["rule"] or ""), refinement, estimate,
                   chunk, n_dev, n_proc, lockstep)  # fmt: skip
    return _dataset(grid, passes, attrs, refinement, wall0)


def _attrs(opts, controller, system, static, scheme, rule: str, refinement: Refinement, estimate, chunk, n_dev,
           n_proc, lockstep) -> dict:  # fmt: skip
    """The run settings a map's Dataset carries as attributes."""
    return dict(
        t_end=float(opts.t_end), rtol=float(controller.rtol) if controller.adaptive else 0.0,
        n_modes=int(getattr(system.structure, "n_modes", 0)), structure=static.layout.structure,
        scheme=scheme.name, cubic=scheme.form,
        fixed_dt=float(controller.dt) if not controller.adaptive else 0.0, rule=rule,
        accuracy=float(refinement.accuracy), coarse_factor=refinement.coarse_factor if estimate else 0.0,
        chunk_size=chunk, n_devices=n_dev, n_processes=n_proc, lockstep=int(lockstep),
        refine=int(refinement.rounds), honesty=float(refinement.honesty),
    )  # fmt: skip


def _record(grid, rule, opts, controller, static, chunk: int, estimate, sort, refinement: Refinement) -> dict:
    """Everything that decides a map's numbers: the store's manifest (a store made
    with another record is refused, not resumed). A rule with other than the default
    honesty, sensitivity, ladder or companion factor is recorded too (the default's
    record is the one stores were always made with)."""
    record = {
        "axes": {k: v.tolist() for k, v in grid.axes.items()}, "rule": getattr(rule, "__name__", rule),
        **grid.description, "options": {**{k: float(v) for k, v in opts._asdict().items()},
                                        **{k: float(v) for k, v in named_leaves(controller).items()}},
        "static": repr(static), "chunk": chunk, "estimate": bool(estimate), "sort": bool(sort),
        "coarse_factor": COARSE_FACTOR, "refine": int(refinement.rounds), "accuracy": float(refinement.accuracy),
    }  # fmt: skip
    default = Refinement()
    other = {f: getattr(refinement, f) for f in ("honesty", "sensitive", "ladder", "coarse_factor")
             if getattr(refinement, f) != getattr(default, f)}  # fmt: skip
    if other:
        record["refinement"] = {k: list(v) if isinstance(v, tuple) else v for k, v in other.items()}
    return record


def _sweeper(points, static, group: int, n_dev: int, opts, store, progress, cluster, timeout):
    """``sweep_many([(name, order, controller), ...]) -> [(results, seconds), ...]``:
    passes over the points ``order`` in calls of ``n_dev`` lockstep groups of
    ``group``, several at once side by side (``run_sweeps``); a refinement round
    (``refine*``) of few points runs a small program (one per power of two) of as
    many lanes, with ``REFINE_BLOCK`` steps per decision."""

    def one(name, order, ctl) -> Sweep:
        if not name.startswith("refine"):
            return Sweep(name, order, ctl, static, group)
        run_static = static._replace(block=REFINE_BLOCK) if static.lockstep else static  # few lanes, many steps
        return Sweep(name, order, ctl, run_static, min(group, lane_bucket(order.size)))

    def sweep_many(jobs):
        # a refinement round is a few groups: over several devices here, each group goes
        # to the next free device (the first pass fills them all as it is); rounds that
        # can overlap do so in threads on one device, on a cluster's workers, or on the
        # devices (32 x 32 map, 2 CPU devices: refinement 0.88-1.33 s, 1.39-1.74 s before)
        pool = cluster is None and n_dev > 1 and jobs[0][0].startswith("refine")
        return run_sweeps([one(*job) for job in jobs], points, opts, n_dev, store, progress, cluster, timeout,
                          pool)  # fmt: skip

    return sweep_many


class Grid(NamedTuple):
    """The points of a map: its axes, the flat system of every point, how many, what
    describes them in the store's manifest, the per-point values a rule changed, and
    the base design's attributes."""

    axes: dict
    points: System
    n: int
    description: dict
    derived: dict
    base_attrs: dict


class Passes(NamedTuple):
    """What the passes of a map give, in point order."""

    fine: dict
    coarse: dict | None
    err: np.ndarray
    refinements: np.ndarray
    unsettled: np.ndarray
    efficiency: float
    timings: dict


def _check_options(chunk_size, accuracy, workers, client, share, store, lockstep, refine, estimate, sort, progress,
                   timeout) -> None:  # fmt: skip
    """``ValueError`` (``TypeError``, ``ImportError``) naming a bad option."""
    checks.count("chunk_size", chunk_size, 1, MAX_CHUNK)
    checks.positive("accuracy", accuracy)
    checks.count("workers", workers, 1, 256)
    checks.count("refine", refine, 0, 8)
    for name, value in (("lockstep", lockstep), ("estimate", estimate), ("sort", sort), ("progress", progress)):
        checks.switch(name, value)
    checks.positive("timeout", timeout)
    if share is not None:
        raise ValueError("share: the jax.distributed round robin is retired; run the map on a Dask cluster "
                         "with client= (nesjax.cluster, docs: Running on a cluster)")  # fmt: skip
    if client is not None and workers > 1:
        raise ValueError("give either client= (a cluster) or workers= (a local one), not both")
    if client is not None:
        check_client(client)
    elif workers > 1:
        require_distributed()  # ImportError with the install hint, before any work
    if store is not None:
        checks.output_path("store", store, directory=True)


def _grid(model, system: System, axes, rule, n_modes: int) -> Grid:
    """The points of a map: axes over leaf paths or the paper's names (or a list of
    designs), checked in the terms of the model given; the per-point values of leaves
    that are not axes and differ from the base design (a rule's, a list's) are kept,
    named as the paper names them where it does."""
    grid_axes, points, n = system_grid(system, axes, system_function(rule, model, n_modes),
                                       check=lambda flat: in_form_of(model, flat))  # fmt: skip
    base, labels, per_point = named_leaves(system), paper_labels(system), named_leaves(points)
    by_axes = {p for name in grid_axes if name != "point" for p in resolve(system, name)}
    derived = {labels.get(path, path): v for path, v in per_point.items()
               if np.ndim(v) == 1 and path not in by_axes
               and not np.all(v == (v[0] if axes is None else base[path]))}  # fmt: skip
    description = {"base": {k: np.asarray(v).tolist() for k, v in base.items()} if axes is not None else "list",
                   "system": repr(jax.tree_util.tree_structure(system))}  # fmt: skip
    if axes is None:  # a list: the paper's parameters it holds constant
        values = {labels[p]: float(v[0]) for p, v in per_point.items()
                  if p in labels and np.ndim(v) == 1 and np.all(v == v[0])}  # fmt: skip
    else:
        values = paper_values(system) or {}
    return Grid(axes=grid_axes, points=points, n=n, description=description, derived=derived,
                base_attrs={f"param_{k}": v for k, v in values.items()})  # fmt: skip


def _passes(sweep_many, n, controller, estimate, sort, refinement: Refinement, chunk, n_dev) -> Passes:
    """Per-lane clocks (or no estimate): the coarse pass (the estimate and each point's
    cost), the fine pass in cost order, and the refinement rounds."""
    natural = np.arange(n)
    timings, coarse = {}, None
    if estimate:
        res, timings["coarse_seconds"] = sweep_many([("coarse", natural, controller.coarse(refinement.coarse_factor))])[0]
        coarse = in_point_order(res, natural, n)
    order = np.argsort(coarse["n_wanted"], kind="stable") if coarse is not None and sort else natural
    res, timings["fine_seconds"] = sweep_many([("fine", order, controller)])[0]
    fine = in_point_order(res, order, n)
    efficiency = lane_efficiency(res["n_wanted"], res["n_steps"], chunk, n_dev)
    err = np.abs(fine["e_nes"] - coarse["e_nes"]) if coarse is not None else np.full(n, np.nan)
    refinements, unsettled = np.zeros(n, np.int32), np.zeros(n, bool)
    if coarse is not None and controller.adaptive and refinement.rounds:
        fine, err, refinements, unsettled, timings["refine_seconds"] = refine_points(fine, err, sweep_many,
                                                                               controller, refinement)  # fmt: skip
    return Passes(fine, coarse, err, refinements, unsettled, efficiency, timings)


def _paired_passes(sweep_many, n, controller, estimate, sort, refinement: Refinement, chunk, n_dev) -> Passes:
    """Lockstep with a companion: one pass gives each point's E_NES and its estimate
    (the difference from the same run at twice the step, in the same loop); the
    refinement rounds rerun the unverified points, sorted by their wanted steps when
    ``sort``, each with its own companion (``nesjax.engine.refine_paired``)."""
    natural = np.arange(n)
    timings = {}
    res, timings["fine_seconds"] = sweep_many([("fine", natural, controller)])[0]
    fine = in_point_order(res, natural, n)
    efficiency = lane_efficiency(res["n_wanted"], res["n_steps"], chunk, n_dev)
    err = np.abs(fine["e_nes"] - fine["e_nes_companion"])
    coarse = {"e_nes": fine["e_nes_companion"].copy()}
    refinements, unsettled = np.zeros(n, np.int32), np.zeros(n, bool)
    if refinement.rounds:
        fine, err, refinements, unsettled, timings["refine_seconds"] = refine_points(
            fine, err, sweep_many, controller, refinement, paired=True, sort=sort)  # fmt: skip
    return Passes(fine, coarse, err, refinements, unsettled, efficiency, timings)


def _dataset(grid: Grid, passes: Passes, attrs: dict, refinement: Refinement, wall0: float):
    """The map as an ``xarray.Dataset`` (one dimension per axis)."""
    import xarray as xr

    shape = tuple(v.size for v in grid.axes.values())
    dims = tuple(grid.axes)
    fine, coarse = passes.fine, passes.coarse
    status = final_status(fine["status"], passes.err, passes.unsettled, refinement, fine["e_nes"]) \
        if coarse is not None else fine["status"]  # fmt: skip
    data = {name: (dims, fine[name].reshape(shape)) for name in RESULT_FIELDS if name != "e_nes_companion"}
    data["status"] = (dims, status.reshape(shape))
    data["error_estimate"] = (dims, passes.err.reshape(shape))
    data["refinements"] = (dims, passes.refinements.reshape(shape))
    if coarse is not None:
        data["e_nes_coarse"] = (dims, coarse["e_nes"].reshape(shape))
    for name, v in grid.derived.items():
        data[name] = (dims, v.reshape(shape))
    attrs = {**grid.base_attrs, "nesjax_version": __version__, **attrs, "n_points": grid.n,
             "n_flagged": int(np.count_nonzero(status)), "lane_efficiency": passes.efficiency,
             "n_refined": int(np.count_nonzero(passes.refinements)),
             "n_unsettled": int(np.count_nonzero(passes.unsettled)),
             **{k: float(v) for k, v in passes.timings.items()}, "wall_seconds": time.perf_counter() - wall0}  # fmt: skip
    ds = xr.Dataset(data, coords={name: (name, v) for name, v in grid.axes.items()}, attrs=attrs)
    annotate(ds, grid.points.structure.units)
    return ds
