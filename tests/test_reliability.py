"""No wrong number without a flag: error scales for any support stiffness, honest map
estimates, a store that trusts nothing it has not verified, and clear errors for bad
input (a table of cases, each a ValueError naming what is wrong)."""

import json
import pathlib
import shutil
import warnings

import numpy as np
import pytest
import xarray as xr

import nesjax
from nesjax import Params, analysis, efficiency_map, simulate
from nesjax.engine import DT_MIN, INACCURATE, NO_INPUT, NONFINITE, OK
from nesjax.maps import StoreWarning

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _support_references():
    data = json.loads((ROOT / "benchmarks" / "reference_supports.json").read_text())
    return [(v["params"], v["t_end"], v["e_nes"]) for v in data.values()]


def test_stiff_and_soft_supports_match_the_scipy_reference():
    """k = 1e4, 1e6 (stiff) and 0.1, 1, 2 (soft), t_end 5, against DOP853 at rtol 1e-12.
    The controller's error scale comes from the run's own structure and loads: with the
    scale of a rigid, unsupported beam (1e6 too large at k = 1e6) every step was taken at
    dt_max and E_NES was 0.0075 instead of 0.0296, with status 0."""
    refs = _support_references()
    assert len(refs) == 5
    for params, t_end, ref in refs:
        sol = simulate(Params(**params), t_end=t_end, estimate=True)
        err = abs(float(sol.e_nes) - ref)
        assert int(sol.status) == OK, (params["k1"], nesjax.describe_status(sol.status))
        assert err <= 1e-3, (params["k1"], float(sol.e_nes), ref)
        assert 0 < float(sol.error_estimate) < 1e-3  # not flagged, and rightly so


def test_map_estimate_is_never_zero_for_a_run_pinned_at_dt_max():
    """With every step at dt_max, fine and coarse runs used to take the same steps and
    report an estimate of exactly 0; the coarse run now has a coarser dt_max too."""
    for lockstep in (False, True):
        ds = efficiency_map(axes={"alpha": [300.0, 900.0]}, t_end=1.0, dt_max=1e-4, progress=False,
                            lockstep=lockstep)  # fmt: skip
        if lockstep:  # blocks of 32 steps, the last one shrunk to land on t_end
            assert np.all(ds.n_steps.values >= 10_000)
        else:
            assert np.all(ds.n_steps.values == 10_002)  # pinned at dt_max throughout
        assert np.all(ds.error_estimate.values > 0)


def test_very_large_shock_is_flagged():
    """A = 1e4 is hypersensitive: DOP853 itself gives 0.2265 at rtol 1e-9 and 0.2208 at
    1e-11 (t_end 20). The estimate sees it and sets INACCURATE."""
    sol = simulate(Params().replace(A=1e4), estimate=True)
    assert int(sol.status) & INACCURATE
    assert float(sol.error_estimate) > 1e-3
    assert "error bound (2 x estimate) above requested accuracy" in nesjax.describe_status(sol.status)


def test_zero_input_is_a_clear_error_or_its_own_status_bit():
    with pytest.raises(ValueError, match="A1' and 'A2' are both 0"):
        simulate(Params(A1=0.0, A2=0.0))
    with pytest.raises(ValueError, match="A1' and 'A2' are both 0 at 1 of 2"):
        efficiency_map(axes={"A": [0.0, 70.0]}, t_end=1.0, progress=False)
    # traced inputs are not checked on the host: the lane reports NO_INPUT, not garbage
    import jax
    import jax.numpy as jnp

    out = jax.jit(jax.vmap(lambda a: simulate(Params().replace(A=a), t_end=0.5)))(jnp.array([70.0, 0.0]))
    status = np.asarray(out.status)
    assert status[0] == OK and status[1] == NO_INPUT
    assert nesjax.describe_status(NO_INPUT) == "no input energy (E_NES undefined)"


def test_no_accepted_step_is_not_also_called_non_finite():
    sol = simulate(Params(), t_end=1.0, rtol=1e-14, dt_min=1e-3)
    assert int(sol.n_steps) == 0
    assert int(sol.status) == DT_MIN and not int(sol.status) & NONFINITE
    assert nesjax.describe_status(sol.status) == "dt below dt_min"


# -- the store --------------------------------------------------------------------

AXES = {"alpha": [300.0, 600.0, 900.0, 1200.0]}


def _map(store=None, t_end=1.0):
    return efficiency_map(axes=AXES, t_end=t_end, store=store, progress=False, chunk_size=1)


def _warnings_of(fn):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = fn()
    return out, [str(w.message) for w in caught if issubclass(w.category, StoreWarning)]


def test_store_without_manifest_does_not_reuse_chunks_of_another_map(tmp_path):
    store = tmp_path / "s"
    _map(store, t_end=1.0)
    (store / "manifest.json").unlink()
    ds, msgs = _warnings_of(lambda: _map(store, t_end=2.0))
    # every chunk the second map looks for (its first pass: one per point) is refused
    assert len(msgs) >= 4 and all("belongs to another map" in m for m in msgs)
    xr.testing.assert_identical(ds.drop_attrs(), _map(t_end=2.0).drop_attrs())


def test_store_of_an_earlier_engine_is_recomputed_with_a_warning(tmp_path):
    """A store whose manifest names another engine (or none: made before engines were
    named) is not read, even where its settings look the same: one StoreWarning, its
    chunks deleted, the map recomputed (equal to a fresh one)."""
    import json

    store = tmp_path / "s"
    _map(store, t_end=1.0)
    manifest = json.loads((store / "manifest.json").read_text())
    manifest.pop("engine")
    (store / "manifest.json").write_text(json.dumps(manifest))
    ds, msgs = _warnings_of(lambda: _map(store, t_end=1.0))
    assert len(msgs) == 1 and "earlier nesjax engine" in msgs[0]
    xr.testing.assert_identical(ds.drop_attrs(), _map(t_end=1.0).drop_attrs())
    assert json.loads((store / "manifest.json").read_text())["engine"]
    _, msgs = _warnings_of(lambda: _map(store, t_end=1.0))  # now a store of this engine: reused quietly
    assert not msgs


def test_store_recomputes_swapped_truncated_and_random_chunks(tmp_path):
    store = tmp_path / "s"
    fresh = _map(store)
    shutil.copy(store / "fine-00001.npz", store / "fine-00000.npz")  # another valid chunk
    p = store / "fine-00002.npz"
    p.write_bytes(p.read_bytes()[:200])  # truncated
    (store / "fine-00003.npz").write_bytes(np.random.default_rng(0).bytes(3000))  # random
    ds, msgs = _warnings_of(lambda: _map(store))
    names = sorted(m.split("ignoring ")[1].split(":")[0].rsplit("/", 1)[-1] for m in msgs)
    assert names == ["fine-00000.npz", "fine-00002.npz", "fine-00003.npz"]
    assert any("holds chunk fine-1, not fine-0" in m for m in msgs)
    assert sum("unreadable" in m for m in msgs) == 2
    xr.testing.assert_identical(ds.drop_attrs(), fresh.drop_attrs())
    _, again = _warnings_of(lambda: _map(store))  # the bad chunks were rewritten
    assert again == []


def test_store_detects_an_altered_chunk(tmp_path):
    store = tmp_path / "s"
    fresh = _map(store)
    path = store / "fine-00001.npz"
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    data["e_nes"] = data["e_nes"] + 0.1  # valid file, wrong numbers
    np.savez(path, **data)
    ds, msgs = _warnings_of(lambda: _map(store))
    assert len(msgs) == 1 and "do not match its digest" in msgs[0]
    xr.testing.assert_identical(ds.drop_attrs(), fresh.drop_attrs())


def test_cli_map_with_a_bad_chunk_warns_and_succeeds(tmp_path, capsys):
    from nesjax.cli import main

    store = tmp_path / "s"
    argv = ["map", "--axis", "alpha=300:900:3", "--t-end", "1", "--store", str(store), "--chunk-size", "1",
            "--workers", "1", "--json", "--quiet"]
    assert main(argv) == 0
    capsys.readouterr()
    (store / "fine-00000.npz").write_bytes(b"not a chunk")
    assert main(argv) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["n_points"] == 3
    # the bad chunk is named in one warning line on stderr, and recomputed
    lines = [ln for ln in out.err.splitlines() if "warning" in ln]
    assert len(lines) == 1 and "fine-00000.npz" in lines[0], out.err


# -- bad input: each a ValueError naming what is wrong, before any compile --------


def _cwt(**kw):
    t = np.arange(0, 5, 1e-3)
    return lambda: analysis.cwt(kw.pop("x", np.sin(10 * t) + np.sin(100 * t)), kw.pop("dt", 1e-3), **kw)


def _emd(**kw):
    t = np.arange(0, 5, 1e-3)
    return lambda: analysis.masked_emd(kw.pop("x", np.sin(10 * t)), kw.pop("dt", 1e-3), **kw)


def _hilbert(imfs=None, dt=1e-3):
    imfs = np.sin(10 * np.arange(0, 5, 1e-3))[:, None] if imfs is None else imfs
    return lambda: analysis.hilbert(imfs, dt)


BAD_INPUT = [
    ("alpha None", lambda: Params(alpha=None), "alpha"),
    ("alpha string", lambda: Params(alpha="570"), "alpha"),
    ("ms bool", lambda: Params(ms=True), "ms"),
    ("mismatched batch shapes", lambda: Params(alpha=np.ones(3), xs=np.zeros(4)), "broadcast"),
    ("negative mass", lambda: Params(ms=-0.01), "ms"),
    ("attachment off the beam", lambda: Params(xs=0.6), "xs"),
    ("NaN amplitude", lambda: Params(A1=float("nan")), "A1"),
    ("zero input", lambda: simulate(Params(A1=0.0, A2=0.0)), "A1"),
    ("n_modes None", lambda: simulate(n_modes=None), "n_modes"),
    ("n_modes string", lambda: simulate(n_modes="7"), "n_modes"),
    ("n_modes 2.5", lambda: simulate(n_modes=2.5), "n_modes"),
    ("rtol 0", lambda: simulate(rtol=0.0), "rtol"),
    ("rtol 1", lambda: simulate(rtol=1.0), "rtol"),
    ("rtol 5", lambda: simulate(rtol=5.0), "rtol"),
    ("rtol string", lambda: simulate(rtol="1e-3"), "rtol"),
    ("t_end NaN", lambda: simulate(t_end=float("nan")), "t_end"),
    ("dt negative", lambda: simulate(dt=-1e-3), "dt"),
    ("accuracy 0", lambda: simulate(accuracy=0.0), "accuracy"),
    ("Refinement accuracy NaN", lambda: nesjax.Refinement(accuracy=float("nan")), "Refinement.accuracy"),
    ("Refinement rounds 1.5", lambda: nesjax.Refinement(rounds=1.5), "Refinement.rounds"),
    ("Refinement honesty 0", lambda: nesjax.Refinement(honesty=0.0), "Refinement.honesty"),
    ("Refinement ladder falling", lambda: nesjax.Refinement(ladder=(16, 4)), "Refinement.ladder"),
    ("Refinement ladder empty", lambda: nesjax.Refinement(ladder=()), "Refinement.ladder"),
    ("Refinement coarse_factor 1", lambda: nesjax.Refinement(coarse_factor=1.0), "Refinement.coarse_factor"),
    ("refine string", lambda: simulate(refine="two"), "refine"),
    ("accuracy beside a Refinement", lambda: simulate(refine=nesjax.Refinement(accuracy=1e-4), accuracy=1e-2),
     "accuracy in the Refinement"),
    ("map accuracy string beside a Refinement", lambda: efficiency_map(
        axes={"alpha": [100.0]}, refine=nesjax.Refinement(), accuracy="x", progress=False), "accuracy"),
    ("n_samples too large for memory", lambda: simulate(n_samples=10**11), "n_samples"),
    ("n_samples float", lambda: simulate(n_samples=10.5), "n_samples"),
    ("string axis values", lambda: efficiency_map(axes={"alpha": ["100", "200"]}, progress=False), "alpha"),
    ("axis of None", lambda: efficiency_map(axes={"alpha": [None, 1.0]}, progress=False), "alpha"),
    ("map rtol above 1", lambda: efficiency_map(axes={"alpha": [100.0]}, rtol=2.0, progress=False), "rtol"),
    ("cwt fewer centres than bands", _cwt(bands=[(5, 20), (60, 200)], centre=[4.0]), "centre"),
    ("cwt bands=[]", _cwt(bands=[]), "bands"),
    ("cwt malformed bands", _cwt(bands=[(5,)]), "bands"),
    ("cwt empty signal", _cwt(x=np.array([])), "signal"),
    ("cwt NaN signal", _cwt(x=np.full(100, np.nan)), "signal"),
    ("cwt dt 0", _cwt(dt=0.0), "dt"),
    ("hilbert dt negative", _hilbert(dt=-1e-3), "dt"),
    ("hilbert dt 0", _hilbert(dt=0.0), "dt"),
    ("hilbert empty", _hilbert(imfs=np.zeros((0, 1))), "imfs"),
    ("hilbert NaN", _hilbert(imfs=np.full((100, 1), np.nan)), "imfs"),
    ("hilbert zero IMF", _hilbert(imfs=np.zeros((100, 1))), "IMF 1"),
    ("emd zero signal", _emd(x=np.zeros(1000)), "constant"),
    ("emd masks=[]", _emd(masks=[]), "masks"),
    ("emd malformed masks", _emd(masks=[(0.1,)]), "masks"),
    ("emd masks of numbers", _emd(masks=[0.1, 50.0]), "masks"),
    ("emd mask above Nyquist", _emd(masks=[(0.1, 1e5)]), "mask"),
    ("emd NaN signal", _emd(x=np.full(100, np.nan)), "signal"),
    ("emd empty signal", _emd(x=np.array([])), "signal"),
]


@pytest.mark.parametrize("what, call, needle", BAD_INPUT, ids=[b[0] for b in BAD_INPUT])
def test_bad_input_is_a_clear_value_error(what, call, needle):
    with pytest.raises(ValueError, match=needle):
        call()


def test_results_agree_across_batch_layouts():
    """Same design alone or inside a batch on its own clock (lockstep=False): equal to
    round-off (reduction order in XLA's vectorised kernels), documented as 1e-12
    relative; in a lockstep batch (the default for a batch) within both estimates."""
    alone = simulate(Params(alpha=900.0, xs=0.1), t_end=3.0)
    designs = Params(alpha=np.array([300.0, 900.0, 1500.0]), xs=0.1)
    batch = simulate(designs, t_end=3.0, lockstep=False)
    assert float(batch.e_nes[1]) == pytest.approx(float(alone.e_nes), rel=1e-12)
    lock = simulate(designs, t_end=3.0)
    assert np.all(np.asarray(lock.status) == 0)
    bound = 2 * (float(lock.error_estimate[1]) + float(alone.error_estimate))
    assert abs(float(lock.e_nes[1]) - float(alone.e_nes)) <= bound
