"""Efficiency maps: lanes equal single runs, devices and processes agree, stores resume
and refuse mismatches, error estimates are honest against the scipy reference."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import xarray as xr

import nesjax
from nesjax import Params, efficiency_map, simulate
from nesjax.engine import HONESTY, INACCURATE, SENSITIVE
from nesjax.maps import fig5_rule, save_map, save_mat

ROOT = pathlib.Path(__file__).resolve().parents[1]
SMALL = {"alpha": np.array([200.0, 900.0, 1800.0]), "xs": np.array([-0.5, -0.2, 0.1, 0.4])}
T_END = 2.0


def _run_python(code: str, timeout: float = 300, **env):
    full_env = {**os.environ, **env}
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          timeout=timeout, env=full_env, cwd=ROOT)  # fmt: skip


def test_map_lane_equals_single_simulate():
    """Per-lane clocks (lockstep=False): a map point is exactly the simulate run."""
    ds = efficiency_map(axes=SMALL, t_end=T_END, chunk_size=5, progress=False, lockstep=False)
    assert ds["e_nes"].dims == ("alpha", "xs") and ds["e_nes"].shape == (3, 4)
    assert ds.attrs["lockstep"] == 0
    for a, x in [(200.0, -0.5), (900.0, 0.1), (1800.0, 0.4)]:
        single = simulate(Params(alpha=a, xs=x), t_end=T_END)
        lane = ds.sel(alpha=a, xs=x)
        assert float(lane.e_nes) == pytest.approx(float(single.e_nes), rel=1e-12, abs=1e-15)
        assert int(lane.n_steps) == int(single.n_steps)
    assert {"e_nes", "e_nes_upper", "status", "n_steps", "error_estimate"} <= set(ds.data_vars)
    assert ds.attrs["param_alpha"] == 570.0 and ds.attrs["t_end"] == T_END
    assert np.all(ds.e_nes_upper >= ds.e_nes)


def test_lockstep_map_agrees_with_tight_single_runs():
    """Lockstep chunks (the default) step every lane at least as finely as its own error
    asks: each point agrees with a tight per-lane run within its error estimate, no
    point is flagged, and a chunk takes one step sequence (n_steps equal within it)."""
    ds = efficiency_map(axes=SMALL, t_end=T_END, chunk_size=16, progress=False)
    assert ds.attrs["lockstep"] == 1 and np.all(ds.status == 0)
    first = ds.refinements.values == 0  # (a refined point keeps its refined run)
    assert np.unique(ds.n_steps.values[first]).size == 1  # one chunk: one clock
    assert np.all(ds.n_wanted <= ds.n_steps)  # no lane wanted finer steps than it got
    for a, x in [(200.0, -0.5), (900.0, 0.1), (1800.0, 0.4)]:
        tight = float(simulate(Params(alpha=a, xs=x), t_end=T_END, rtol=1e-5).e_nes)
        lane = ds.sel(alpha=a, xs=x)
        assert abs(float(lane.e_nes) - tight) <= max(2 * float(lane.error_estimate), 1e-6)


@pytest.mark.slow
def test_chunk_size_does_not_change_the_map():
    a = efficiency_map(axes=SMALL, t_end=T_END, chunk_size=3, progress=False, lockstep=False)
    b = efficiency_map(axes=SMALL, t_end=T_END, chunk_size=64, progress=False, lockstep=False)
    np.testing.assert_allclose(a.e_nes, b.e_nes, rtol=1e-12)
    np.testing.assert_array_equal(a.n_steps, b.n_steps)
    # lockstep: other chunk mates give other step sequences, within the estimates
    c = efficiency_map(axes=SMALL, t_end=T_END, chunk_size=3, progress=False)
    d = efficiency_map(axes=SMALL, t_end=T_END, chunk_size=64, progress=False)
    assert np.all(np.abs(c.e_nes - d.e_nes) <= 2 * np.maximum(c.error_estimate, d.error_estimate) + 1e-9)


@pytest.mark.slow
def test_one_and_two_cpu_devices_give_identical_maps(tmp_path):
    one = efficiency_map(axes=SMALL, t_end=T_END, chunk_size=8, progress=False, lockstep=False)
    one_lock = efficiency_map(axes=SMALL, t_end=T_END, chunk_size=8, progress=False, rtol=1e-2)
    out, out_lock = tmp_path / "two.nc", tmp_path / "two_lock.nc"
    r = _run_python(f"""
        import jax
        jax.config.update("jax_num_cpu_devices", 2)
        import numpy as np, nesjax
        import nesjax.maps.sweep as sweep
        assert len(jax.local_devices()) == 2
        axes = {{"alpha": np.array([200.0, 900.0, 1800.0]), "xs": np.array([-0.5, -0.2, 0.1, 0.4])}}
        ds = nesjax.efficiency_map(axes=axes, t_end={T_END}, chunk_size=8, progress=False, lockstep=False)
        assert ds.attrs["n_devices"] == 2
        nesjax.save_map(ds, {str(out)!r})
        pooled, real = [], sweep._on_devices  # a refinement round's groups: each to the next free device
        sweep._on_devices = lambda parts, *a: (pooled.append([p.sweep.name for p in parts]), real(parts, *a))
        nesjax.save_map(nesjax.efficiency_map(axes=axes, t_end={T_END}, chunk_size=8, progress=False, rtol=1e-2),
                        {str(out_lock)!r})
        assert pooled and all(name.startswith("refine") for names in pooled for name in names), pooled
    """)
    assert r.returncode == 0, r.stderr[-2000:]
    # lockstep: the groups are chunk_size consecutive points per device whatever the
    # number of devices, so the same steps and the same refinements (a call of fewer
    # points pads the other device); the values equal to round-off (below)
    two_lock = xr.open_dataset(out_lock, engine="scipy")
    assert int(one_lock.refinements.sum()) > 0  # refinement ran too
    for name in ("n_steps", "status", "refinements"):
        np.testing.assert_array_equal(two_lock[name], one_lock[name])
    np.testing.assert_allclose(two_lock.e_nes, one_lock.e_nes, rtol=1e-10)
    np.testing.assert_allclose(two_lock.error_estimate, one_lock.error_estimate, rtol=1e-6, atol=1e-12)
    two = xr.open_dataset(out, engine="scipy")
    # Not bitwise: each device's kernels see another lane count, so XLA's vectorised
    # arithmetic may round differently (seen: up to 8.8e-12 relative). Documented bound:
    np.testing.assert_allclose(two.e_nes, one.e_nes, rtol=1e-10)
    np.testing.assert_array_equal(two.n_steps, one.n_steps)
    np.testing.assert_array_equal(two.status, one.status)


@pytest.mark.slow
def test_batched_gradients_and_two_device_maps_do_not_deadlock():
    """jaxlib 0.10's batched LAPACK kernels wait on the thread pool that runs the
    program's other kernels; two at once hung a 2-core machine on the second 54-design
    gradient call, and on the first 2-device map. A hang fails here by timeout."""
    code = """
        import jax
        jax.config.update("jax_num_cpu_devices", 2)
        import numpy as np, nesjax
        n = 54
        p = nesjax.Params(A1=np.linspace(20, 120, n), A2=np.linspace(20, 120, n),
                          alpha=np.geomspace(50, 2000, n), xs=np.linspace(-0.5, 0.5, n))
        for _ in range(3):
            sol, g = nesjax.solve_and_grad(p, ("alpha", "xs"), t_end=0.05)
            assert np.all(np.isfinite(np.asarray(g["xs"])))
        axes = {"alpha": np.geomspace(50, 2000, 8), "xs": np.linspace(-0.5, 0.5, 8)}
        for _ in range(3):
            ds = nesjax.efficiency_map(axes=axes, t_end=1.0, chunk_size=32, progress=False, estimate=False)
            assert ds.attrs["n_devices"] == 2 and np.all(ds["status"].values == 0)
        print("done")
    """
    try:
        r = _run_python(code, timeout=240)
    except subprocess.TimeoutExpired:
        pytest.fail("hung for 240 s (it takes about 15 s): the batched-LAPACK deadlock is back")
    assert r.returncode == 0 and "done" in r.stdout, r.stderr[-2000:]

@pytest.mark.slow
def test_resume_after_sigkill_gives_identical_dataset(tmp_path):
    store = tmp_path / "store"
    axes = {"alpha": np.geomspace(100, 2000, 4), "xs": np.array([-0.5, 0.0, 0.3])}
    code = f"""
        import numpy as np, nesjax
        nesjax.efficiency_map(axes={{"alpha": np.geomspace(100, 2000, 4), "xs": np.array([-0.5, 0.0, 0.3])}},
                              t_end=6.0, chunk_size=2, store={str(store)!r}, progress=False)
    """
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and len(list(store.glob("fine-*.npz"))) < 2:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    finished = sorted(p.name for p in store.glob("*.npz"))
    assert any(n.startswith("fine-") for n in finished)
    assert len([n for n in finished if n.startswith("fine-")]) < 6, "the sweep was not interrupted"
    resumed = efficiency_map(axes=axes, t_end=6.0, chunk_size=2, store=store, progress=False)
    fresh = efficiency_map(axes=axes, t_end=6.0, chunk_size=2, progress=False)
    xr.testing.assert_identical(resumed.drop_attrs(), fresh.drop_attrs())
    # a rerun of a finished store computes nothing
    again = efficiency_map(axes=axes, t_end=6.0, chunk_size=2, store=store, progress=False)
    assert again.attrs["fine_seconds"] == 0.0 and again.attrs.get("refine_seconds", 0.0) == 0.0
    xr.testing.assert_identical(again.drop_attrs(), fresh.drop_attrs())


@pytest.mark.slow
def test_store_with_other_parameters_is_refused(tmp_path):
    store = tmp_path / "store"
    efficiency_map(axes={"alpha": [300.0, 600.0]}, t_end=1.0, store=store, progress=False)
    with pytest.raises(ValueError, match="other settings.*base"):
        efficiency_map(Params(ms=0.05), axes={"alpha": [300.0, 600.0]}, t_end=1.0, store=store, progress=False)
    with pytest.raises(ValueError, match="other settings.*axes"):
        efficiency_map(axes={"alpha": [300.0, 700.0]}, t_end=1.0, store=store, progress=False)
    with pytest.raises(ValueError, match="other settings.*options"):
        efficiency_map(axes={"alpha": [300.0, 600.0]}, t_end=2.0, store=store, progress=False)


@pytest.mark.parametrize(
    "kwargs, needle",
    [
        ({"axes": {"beta": [1.0]}}, "unknown axis 'beta'"),
        ({"axes": {"alpha": []}}, "axis 'alpha' is empty"),
        ({"axes": {}}, "non-empty"),
        ({"axes": {"alpha": [[1.0, 2.0]]}}, "1-D"),
        ({"axes": {"alpha": [1.0, float("nan")]}}, "non-finite"),
        ({"axes": {"alpha": [1.0, 1.0]}}, "repeated"),
        ({"axes": {"k": [100.0], "k1": [50.0]}}, "twice"),
        ({"axes": {"ms": [-0.1, 0.1]}}, "ms"),
        ({"axes": {"xs": [0.2, 0.7]}}, "xs"),
        ({"axes": {"alpha": [100.0]}, "chunk_size": 0}, "chunk_size"),
        ({"axes": {"alpha": [100.0]}, "accuracy": 0.0}, "accuracy"),
        ({"axes": {"alpha": [100.0]}, "rtol": -1.0}, "rtol"),
        ({"axes": {"alpha": [100.0]}, "rule": "fig6"}, "unknown rule"),
        ({"axes": {"alpha": [100.0]}, "workers": 0}, "workers"),
        ({"axes": None}, "axes is required"),
    ],
)
def test_bad_map_arguments_are_clear_errors(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        efficiency_map(**kwargs, progress=False)


def test_fig5_rule_sets_amplitude_period_and_both_supports():
    p = fig5_rule(Params(alpha=np.array([300.0, 300.0]), k1=np.array([40.0, 200.0]), k2=np.array([40.0, 200.0])))
    k = np.array([40.0, 200.0])
    np.testing.assert_allclose(p.A1, 0.5 * k)
    np.testing.assert_allclose(p.A2, 0.5 * k)
    w1 = [float(nesjax.natural_frequencies(Params().replace(k=kk))[0]) for kk in k]
    np.testing.assert_allclose(p.T1, 0.1 * 2 * np.pi / np.array(w1), rtol=1e-12)
    np.testing.assert_allclose(p.k2, k)
    ds = efficiency_map(axes={"alpha": [300.0], "k": [40.0, 200.0]}, rule="fig5", t_end=1.0, progress=False)
    np.testing.assert_allclose(ds["A1"].values.ravel(), 0.5 * k)
    np.testing.assert_allclose(ds["T2"].values.ravel(), p.T2, rtol=1e-12)


def _reference_points():
    pts, ref = [], []
    for name in ("reference_points.json", "reference_map_points.json"):
        for entry in json.loads((ROOT / "benchmarks" / name).read_text()).values():
            pts.append(entry["params"])
            ref.append(entry["e_nes"])
    params = Params(**{k: np.array([p[k] for p in pts]) for k in pts[0]})
    return params, np.array(ref)


def test_error_estimate_is_honest_against_scipy_reference():
    """True error <= 2x estimate at >= 95 % of the points with a DOP853 (rtol 1e-12)
    reference (64 points over both map planes); default settings reach 1e-3."""
    params, ref = _reference_points()
    assert ref.size >= 60
    ds = efficiency_map(params, progress=False, chunk_size=64)
    err = np.abs(ds.e_nes.values - ref)
    est = ds.error_estimate.values
    assert np.max(err) <= 1e-3
    assert np.mean(err <= 2 * est) >= 0.95
    assert np.all(est > 0)


def test_flags_catch_every_point_off_by_more_than_the_accuracy():
    """At a looser rtol (5e-3, per-lane clocks, no refinement) a quarter of the 64
    reference points are off by more than 1e-3 (measured: 14): every one of them must
    carry INACCURATE."""
    params, ref = _reference_points()
    ds = efficiency_map(params, progress=False, chunk_size=64, rtol=5e-3, lockstep=False, refine=0)
    err = np.abs(ds.e_nes.values - ref)
    flagged = (ds.status.values & INACCURATE) != 0
    assert np.count_nonzero(err > 1e-3) >= 5  # the check has something to catch
    assert np.all(flagged[err > 1e-3])


def test_refinement_settles_loose_maps_and_says_what_it_refined():
    """At rtol 1e-2 (lockstep) some of the 64 reference points have estimates above the
    accuracy (their error bound, HONESTY x the estimate, above it); refinement reruns
    exactly those at rtol / 4, / 16, ... until a refined run agrees with its own
    companion and with the run before (two rounds where the first disagreement was
    more than SENSITIVE accuracies), after which every refined point is within 1e-3
    of the DOP853 reference or still flagged."""
    params, ref = _reference_points()
    raw = efficiency_map(params, progress=False, chunk_size=64, rtol=1e-2, refine=0)
    ds = efficiency_map(params, progress=False, chunk_size=64, rtol=1e-2)
    asked = (HONESTY * raw.error_estimate.values > 1e-3) & ((raw.status.values & ~INACCURATE) == 0)
    assert asked.sum() >= 3  # there is something to refine
    refined = ds.refinements.values > 0
    np.testing.assert_array_equal(refined, asked)
    sensitive = HONESTY * raw.error_estimate.values > SENSITIVE * 1e-3
    assert np.any(sensitive & refined)
    settled = refined & ((ds.status.values & INACCURATE) == 0)
    assert np.all(ds.refinements.values[settled & sensitive] >= 2)  # a sensitive point needs two rounds
    # a settled point's estimate covers its own companion and the run before it
    assert np.all(HONESTY * ds.error_estimate.values[settled] <= 1e-3)
    assert ds.attrs["n_refined"] == asked.sum()
    err = np.abs(ds.e_nes.values - ref)
    bad = refined & (err > 1e-3)
    assert np.all((ds.status.values[bad] & INACCURATE) != 0)
    assert np.max(err[refined & (ds.status.values == 0)], initial=0.0) <= 1e-3
    # the rule as an object: Refinement() is the keywords' rule; with honesty 1 a point
    # is rerun when its estimate itself, not twice it, exceeds the accuracy
    same = efficiency_map(params, progress=False, chunk_size=64, rtol=1e-2, refine=nesjax.Refinement())
    np.testing.assert_array_equal(same.e_nes.values, ds.e_nes.values)
    one = efficiency_map(params, progress=False, chunk_size=64, rtol=1e-2, refine=nesjax.Refinement(honesty=1.0))
    asked_one = (raw.error_estimate.values > 1e-3) & ((raw.status.values & ~INACCURATE) == 0)
    np.testing.assert_array_equal(one.refinements.values > 0, asked_one)
    assert 0 < asked_one.sum() < asked.sum() and one.attrs["honesty"] == 1.0


def test_list_of_designs_and_writers(tmp_path):
    ds = efficiency_map(Params(alpha=np.array([300.0, 900.0]), xs=-0.3), t_end=1.0, progress=False)
    assert ds.e_nes.dims == ("point",)
    for name in ("m.nc", "m.zarr"):
        save_map(ds, tmp_path / name)
        back = xr.open_dataset(tmp_path / name, engine="scipy" if name.endswith(".nc") else "zarr")
        np.testing.assert_array_equal(back.e_nes.values, ds.e_nes.values)
    import scipy.io

    save_mat(ds, tmp_path / "m.mat")
    mat = scipy.io.loadmat(tmp_path / "m.mat")
    np.testing.assert_allclose(mat["e_nes"].ravel(), ds.e_nes.values)
    with pytest.raises(ValueError, match=".nc, .zarr or .csv"):
        save_map(ds, tmp_path / "m.xlsx")


@pytest.mark.slow
def test_plot_map_2d(tmp_path):
    from nesjax.plots import plot_map

    ds = efficiency_map(axes=SMALL, t_end=T_END, progress=False)
    plot_map(ds, tmp_path / "map.png")
    assert (tmp_path / "map.png").stat().st_size > 10_000


def test_sweeps_side_by_side_hand_back_the_first_and_raise_the_others_errors():
    """``run_sweeps``' several-sweep path (``_first_of``): the first sweep's results come
    back as soon as it is in while the others still run; an error of a later sweep is
    raised where its results are asked for, one that stops the first before it is in
    is raised at once, and a caller that gives up stops the thread."""
    import threading

    from nesjax.maps.store import RESULT_FIELDS
    from nesjax.maps.sweep import Sweep, _Chunks, _first_of

    def parts():
        return [_Chunks(Sweep(f"refine{k}", np.arange(4), None, None, 2), 1, None, False, "") for k in (1, 2)]

    def piece(part, i):
        idx = part.indices(i)
        return {**{f: np.full(idx.size, float(i)) for f in RESULT_FIELDS}, "index": idx}

    gate = threading.Event()

    def later_fails(ps, first_done, stop):
        for i in ps[0].todo:
            ps[0].finished(i, piece(ps[0], i))
        first_done()
        gate.wait(30)  # the caller has the first back before this goes on
        raise RuntimeError("the run ahead failed")

    first, later = _first_of(parts(), later_fails)
    assert first[0]["e_nes"].tolist() == [0.0, 0.0, 1.0, 1.0] and first[1] > 0
    gate.set()
    with pytest.raises(RuntimeError, match="the run ahead failed"):
        later.result()

    def first_fails(ps, first_done, stop):
        raise ValueError("no chunk came back")

    with pytest.raises(ValueError, match="no chunk came back"):
        _first_of(parts(), first_fails)

    stopped = threading.Event()

    def runs_on(ps, first_done, stop):
        for i in ps[0].todo:
            ps[0].finished(i, piece(ps[0], i))
        first_done()
        if stop.wait(30):
            stopped.set()

    _, later = _first_of(parts(), runs_on)
    later.cancel()
    assert stopped.wait(5), "cancel did not reach the thread"
