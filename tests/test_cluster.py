"""Maps and studies on a Dask cluster (``nesjax.cluster``): the same numbers as without
one, a worker killed mid-map costs only its chunks in flight, a stopped cluster's map
resumes from its store, and clear errors for what cannot work."""

import json
import os
import signal
import sys
import threading
import time

import numpy as np
import pytest
import xarray as xr

import nesjax as nj
from nesjax import reproduce
from nesjax.cli import main
from nesjax.cluster import local_cluster, run_tasks, worker_pids

distributed = pytest.importorskip("distributed")

AXES = {"alpha": np.geomspace(150.0, 1800.0, 8), "xs": np.linspace(-0.45, 0.4, 4)}
T_END = 3.0
CHUNK = 4  # 32 points: 8 tasks in the first pass


def _map(**kw):
    return nj.efficiency_map(axes=AXES, t_end=T_END, chunk_size=CHUNK, progress=False, **kw)


def _same(a, b) -> None:
    for name in ("e_nes", "e_nes_upper", "status", "n_steps", "error_estimate", "refinements", "input_work"):
        np.testing.assert_array_equal(a[name].values, b[name].values, err_msg=name)


def _when_chunks(store, n: int, action, timeout: float = 300.0) -> threading.Thread:
    """Run ``action()`` in a thread once ``n`` first-pass chunks are in the store."""

    def watch():
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and len(list(store.glob("fine-*.npz"))) < n:
            time.sleep(0.02)
        action()

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread


@pytest.fixture(scope="module")
def reference():
    return _map()


@pytest.fixture(scope="module")
def cluster():
    with local_cluster(2) as client:
        yield client


@pytest.mark.slow
def test_a_worker_killed_mid_map_costs_only_its_chunks(reference, cluster, tmp_path):
    store = tmp_path / "store"
    victim = max(worker_pids(cluster).values())
    killer = _when_chunks(store, 1, lambda: os.kill(victim, signal.SIGKILL))
    ds = _map(client=cluster, store=store)
    killer.join()
    after = worker_pids(cluster)
    assert victim not in after.values(), "the worker was not killed during the map"
    assert len(list(store.glob("fine-*.npz"))) == 8
    _same(ds, reference)
    assert ds.attrs["n_processes"] == 2


@pytest.mark.slow
def test_refinement_rounds_side_by_side_on_a_cluster_give_the_numbers_of_one_process(cluster, tmp_path, monkeypatch):
    """At accuracy 2e-4 this map refines 18 points, three of them sensitive: their
    round 2 goes to the cluster in one task list with round 1 (after its chunks), and
    the rest of round 2 starts when round 1 is done, not when the run ahead is. The
    numbers are those of the map in this process, and of the same map resumed from
    its store."""
    import nesjax.maps.api as api

    seen = []
    real = api.run_sweeps

    def spy(sweeps, *args, **kw):
        seen.append([sw.name for sw in sweeps])
        return real(sweeps, *args, **kw)

    here = _map(accuracy=2e-4)
    monkeypatch.setattr(api, "run_sweeps", spy)
    there = _map(accuracy=2e-4, client=cluster, store=tmp_path / "store")
    assert seen == [["fine"], ["refine1", "refine2"], ["refine3"]]
    assert int(np.count_nonzero(there["refinements"].values == 2)) >= 3
    _same(there, here)
    kept = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "store").glob("*.npz")}
    assert {n.split("-")[0] for n in kept} == {"fine", "refine1", "refine2", "refine3"}
    _same(_map(accuracy=2e-4, client=cluster, store=tmp_path / "store"), here)
    assert {p.name: p.stat().st_mtime_ns for p in (tmp_path / "store").glob("*.npz")} == kept  # nothing rerun


@pytest.mark.slow
def test_a_stopped_cluster_map_resumes_from_its_store(reference, tmp_path):
    store = tmp_path / "store"
    with local_cluster(1) as client:  # one worker is enough to stop and start again
        stopper = _when_chunks(store, 2, lambda: client.cluster.close())
        with pytest.raises(Exception):  # noqa: B017 - whatever the client raises when its cluster goes
            _map(client=client, store=store)
        stopper.join()
    kept = {p.name: p.stat().st_mtime_ns for p in store.glob("fine-*.npz")}
    assert 2 <= len(kept) < 8, kept
    with local_cluster(1) as client:
        ds = _map(client=client, store=store)
    _same(ds, reference)
    assert {p.name: p.stat().st_mtime_ns for p in store.glob("fine-*.npz") if p.name in kept} == kept


@pytest.mark.slow
def test_optimize_starts_on_a_cluster_give_the_same_optimum(cluster):
    """Each start is a task; a start alone runs as one lane instead of one of four, which
    XLA sums in another order: the same optimum to round-off, not bit for bit."""
    kw = dict(design=("alpha", "xs"), bounds={"alpha": (100.0, 2000.0)}, steps=3, starts=4, t_end=3.0, progress=False)
    here, there = nj.optimize(**kw), nj.optimize(client=cluster, **kw)
    assert (here.best_start, here.best_iteration) == (there.best_start, there.best_iteration)
    np.testing.assert_allclose(there.e_nes, here.e_nes, rtol=1e-10)
    for name in ("e_nes", "alpha", "xs"):
        np.testing.assert_allclose(there.history[name].values, here.history[name].values, rtol=1e-8, err_msg=name)
    np.testing.assert_array_equal(there.history["status"].values, here.history["status"].values)
    with pytest.raises(ValueError, match="checkpoint: not with client="):
        nj.optimize(client=cluster, checkpoint="x.npz", **kw)


@pytest.mark.slow
def test_a_list_of_frc_curves_on_a_cluster(cluster):
    def duffing(force):
        return nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.05),
                         springs=[nj.CubicSpring(alpha=1.0, at="x")],
                         loads=[nj.Harmonic(amplitude=force, omega=1.0, at="x")])  # fmt: skip

    systems = [duffing(0.02), duffing(0.05)]
    there = nj.frc.response_curve(systems, omega=(0.6, 1.6), n_points=20, client=cluster)
    here = [nj.frc.response_curve(s, omega=(0.6, 1.6), n_points=20) for s in systems]
    assert len(there) == 2
    for a, b in zip(there, here):
        np.testing.assert_array_equal(a["amplitude"].values, b["amplitude"].values)
        np.testing.assert_array_equal(a["stable"].values, b["stable"].values)
    assert there[1]["amplitude"].values.max() > there[0]["amplitude"].values.max()
    with pytest.raises(TypeError, match=r"system\[1\]: expected a System"):
        nj.frc.response_curve([systems[0], "duffing"], client=cluster)


def _fails(x):
    raise ValueError(f"task {x} failed")


def test_run_tasks_raises_a_task_error_and_times_out_without_workers():
    with distributed.LocalCluster(n_workers=1, processes=False, dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:  # fmt: skip
        assert run_tasks(client, abs, [(-2,), (3,), (-5,)]) == [2, 3, 5]
        seen = []
        run_tasks(client, abs, [(-1,), (4,)], on_result=lambda i, v: seen.append((i, v)))
        assert sorted(seen) == [(0, 1), (1, 4)]
        with pytest.raises(ValueError, match="task 1 failed"):
            run_tasks(client, _fails, [(1,)])
        stop = threading.Event()
        threading.Timer(0.3, stop.set).start()
        t0 = time.monotonic()
        with pytest.raises(InterruptedError, match="stopped by the caller"):  # a caller that gave up
            run_tasks(client, time.sleep, [(3.0,), (3.0,)], stop=stop)
        assert time.monotonic() - t0 < 2.5
        with pytest.raises(TypeError, match="stop must be a threading.Event"):
            run_tasks(client, abs, [(1,)], stop="soon")
    with distributed.LocalCluster(n_workers=0, processes=False, dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:  # fmt: skip
        with pytest.raises(TimeoutError, match="no task finished in 1 s"):
            run_tasks(client, abs, [(1,)], timeout=1.0)


def test_map_cluster_options_are_checked_before_any_work(monkeypatch, tmp_path):
    with pytest.raises(TypeError, match="client must be a distributed.Client"):
        _map(client=3)
    with pytest.raises(ValueError, match="share: the jax.distributed round robin is retired"):
        _map(share=(0, 2))
    with pytest.raises(ValueError, match="either client= .* or workers="):
        _map(client="tcp://127.0.0.1:1", workers=2)
    with pytest.raises(ConnectionError, match="no Dask scheduler answered"):
        _map(client="tcp://127.0.0.1:1", timeout=1.0)
    with pytest.raises(ValueError, match="client: an empty scheduler address"):
        _map(client=" ")
    with pytest.raises(ValueError, match="workers must be an integer >= 1"):
        reproduce.run(tmp_path / "never", only=["table1"], workers=0, progress=False)
    assert not (tmp_path / "never").exists()
    duffing = nj.System(structure=nj.Oscillator(), springs=[nj.CubicSpring(alpha=1.0, at="x")],
                        loads=[nj.Harmonic(amplitude=0.05, omega=1.0, at="x")])  # fmt: skip
    with pytest.raises(ValueError, match="n_points"):  # a list's options are checked before any curve
        nj.frc.response_curve([duffing, duffing], n_points=1, client="tcp://127.0.0.1:1")
    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(ImportError, match=r'pip install "nesjax\[dask\]"'):
        _map(workers=2)


@pytest.mark.slow
def test_cli_map_on_a_local_dask_cluster(reference, tmp_path, capsys):
    """``--dask-workers 2`` (``efficiency_map(workers=2)``: a local cluster for the call)
    gives the map of one process, digit for digit."""
    argv = ["map", "--axis", "alpha=150:1800:8:log", "--axis", "xs=-0.45:0.4:4", "--t-end", str(T_END),
            "--chunk-size", str(CHUNK), "--json", "--quiet"]  # fmt: skip
    assert main([*argv, "--out", str(tmp_path / "here.nc")]) == 0
    here = json.loads(capsys.readouterr().out)
    assert main([*argv, "--dask-workers", "2", "--out", str(tmp_path / "there.nc")]) == 0
    there = json.loads(capsys.readouterr().out)
    same = ("n_points", "n_flagged", "e_nes_min", "e_nes_max", "best", "max_error_estimate", "lane_efficiency")
    assert {k: there[k] for k in same} == {k: here[k] for k in same}
    assert (here["n_processes"], there["n_processes"]) == (1, 2)
    a, b = (xr.open_dataset(tmp_path / f) for f in ("here.nc", "there.nc"))
    _same(a, reference)
    _same(b, reference)


@pytest.mark.parametrize("extra, needle", [
    (["--scheduler", "tcp://127.0.0.1:1", "--dask-workers", "2"], "either --scheduler"),
    (["--scheduler", " "], "--scheduler: expected a Dask scheduler address"),
    (["--dask-workers", "-2"], "--dask-workers must be an integer >= 1"),
    (["--scheduler", "tcp://127.0.0.1:1"], "no Dask scheduler answered"),
])  # fmt: skip
def test_cli_cluster_flags_are_checked(extra, needle, capsys):
    argv = ["map", "--axis", "alpha=100:1000:2:log", "--t-end", "1", "--quiet", *extra]
    assert main(argv) == 2
    assert needle in capsys.readouterr().err


@pytest.mark.slow
def test_reproduce_runs_its_maps_on_a_cluster(cluster, tmp_path):
    from nesjax.reproduce import run

    (art,) = run(tmp_path, quick=True, only=["fig4"], client=cluster, progress=False)
    ds = xr.open_dataset(tmp_path / "fig4_map.nc")
    assert ds.attrs["n_processes"] == 2 and ds.sizes == {"alpha": 24, "xs": 17}
    assert (tmp_path / "report.md").exists() and art.name == "fig4"
