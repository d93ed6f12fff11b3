"""Hostile input to the newer surface (forced response, polynomial elements, system
files, lockstep): every input is a clear error naming what to change, a right answer
(checked independently), or a flagged one; never silent, never a hang, never an error
from deep inside numpy / jax / json."""

import json

import jax
import numpy as np
import pytest

import nesjax as nj
from nesjax import frc
from nesjax.cli import main
from nesjax.engine import INACCURATE, MAX_STEPS, FixedStep
from nesjax.physics.serialize import load_system, save_system
from nesjax.reference import reference_solution


def lo_harmonic(damping=0.05, stiffness=1.0, loads=None):
    return nj.System(structure=nj.Oscillator(mass=1.0, stiffness=stiffness, damping=damping),
                     springs=[nj.CubicSpring(alpha=1.0, at="x")] if stiffness else [],
                     loads=loads if loads is not None else [nj.Harmonic(amplitude=0.05, omega=1.0, at="x")])  # fmt: skip


# -- thresholds, counts, Datasets -----------------------------------------------------------


@pytest.mark.parametrize("value", [-1.0, float("nan"), 0.0, 1.0, "0.1", None])
def test_sweep_modulation_threshold_is_checked(value):
    with pytest.raises(ValueError, match="modulation_threshold"):
        frc.sweep(lo_harmonic(), [0.9, 1.0], modulation_threshold=value)


@pytest.mark.parametrize("omega", [["a", "b"], [1.0, None], "fast", [[1.0, 2.0]], []])
def test_sweep_frequencies_are_checked(omega):
    with pytest.raises(ValueError, match="omega"):
        frc.sweep(lo_harmonic(), omega)


@pytest.mark.parametrize("omega", [-1.0, 0.0, float("nan"), "1"])
def test_amplitude_needs_a_positive_frequency(omega):
    with pytest.raises(ValueError, match="omega"):
        frc.amplitude(lo_harmonic(), omega)


def test_events_says_what_it_needs():
    import xarray as xr

    sweep_like = xr.Dataset({"amplitude": (("omega", "output"), np.zeros((2, 1)))})
    for junk in (None, {"event_kind": []}, xr.Dataset(), sweep_like, 3.0):
        with pytest.raises((TypeError, ValueError), match="curve"):
            frc.events(junk)
    bad_dims = xr.Dataset({"omega": ("point", [1.0]), "amplitude": (("point", "output"), [[1.0]]),
                           "x0": (("point", "state"), [[0.0, 0.0]]), "event_kind": ("x", ["fold"]),
                           "event_omega": ("event", [1.0]), "event_amplitude": (("event", "output"), [[1.0]])})  # fmt: skip
    with pytest.raises(ValueError, match="event_kind"):
        frc.events(bad_dims)


@pytest.mark.parametrize("kw", [dict(max_points=0), dict(max_points=1), dict(max_points=2.5), dict(n_points=0),
                                dict(n_tol=-1.0), dict(n_tol=float("inf")), dict(progress="yes")])  # fmt: skip
def test_backbone_counts_and_tolerances_are_checked(kw):
    system = nj.System(structure=nj.Oscillator(), nes=[nj.NES(mass=0.05, alpha=1.0, damping=0.01, at="x")])
    name = next(iter(kw))
    with pytest.raises(ValueError, match=name):
        nj.fep.backbone(system, mode=1, energy=(1e-4, 1.0), **kw)


@pytest.mark.parametrize("value", ["64", None, float("inf"), float("nan"), 0, 2.5, True, 10**9])
def test_map_chunk_size_is_a_count(value):
    with pytest.raises(ValueError, match="chunk_size"):
        nj.efficiency_map(axes={"alpha": [100.0, 200.0]}, chunk_size=value, progress=False)


def test_a_store_that_cannot_be_written_is_named(tmp_path):
    with pytest.raises(PermissionError, match="store"):
        nj.efficiency_map(axes={"alpha": [100.0, 200.0]}, store="/proc/nesjax-store", progress=False)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises((NotADirectoryError, ValueError), match="store"):
        nj.efficiency_map(axes={"alpha": [100.0, 200.0]}, store=blocker, progress=False)


def test_unknown_fields_name_the_valid_ones():
    with pytest.raises(TypeError, match=r"Params: unknown field 'bogus'.*alpha"):
        nj.Params(bogus=1)
    with pytest.raises(TypeError, match=r"NES: unknown field 'masss'.*mass"):
        nj.NES(masss=1.0)
    with pytest.raises(TypeError, match=r"EnesController: unknown field 'rtl'.*rtol"):
        nj.EnesController(rtl=1e-3)
    with pytest.raises(TypeError, match="System: unknown field"):
        nj.System(structure=nj.Oscillator(), nes_list=[])


# -- lockstep: bounded, steps counted as steps --------------------------------------------


@pytest.mark.parametrize("lockstep", [10**9, 2**63, -1, 1.5, "8"])
def test_lockstep_is_bounded(lockstep):
    with pytest.raises(ValueError, match="lockstep"):
        nj.engine.solve(nj.Params().to_system(), t_end=1.0, lockstep=lockstep)


def test_lockstep_with_fixed_steps_is_named():
    with pytest.raises(ValueError, match="lockstep.*FixedStep"):
        nj.engine.solve(nj.Params().to_system(), t_end=1.0, lockstep=8, controller=FixedStep(1e-3))


def test_lockstep_max_steps_counts_steps_not_decisions():
    """A block of 512 steps per decision used to count as one step: max_steps=10 then
    let a run take thousands."""
    sol = nj.engine.solve(nj.Params(alpha=np.array([300.0, 600.0])).to_system(), t_end=1.0, lockstep=512,
                          max_steps=600)  # fmt: skip
    assert np.all(np.asarray(sol.status) & MAX_STEPS)
    assert np.all(np.asarray(sol.n_steps) + np.asarray(sol.n_rejected) <= 600 + 512)


# -- system files ---------------------------------------------------------------------------


def test_system_files_that_are_not_json_are_named(tmp_path):
    binary = tmp_path / "b.json"
    binary.write_bytes(bytes(range(256)))
    nested = tmp_path / "n.json"
    nested.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ValueError, match=r"b\.json.*not a text"):
        load_system(binary)
    with pytest.raises(ValueError, match=r"n\.json.*nested too deeply"):
        load_system(nested)
    with pytest.raises(IsADirectoryError, match="is a directory"):
        load_system(tmp_path)
    with pytest.raises(FileNotFoundError, match="no such file"):
        load_system(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="empty"):
        load_system("")


def test_save_system_takes_params_and_refuses_tracers(tmp_path):
    path = save_system(nj.Params(alpha=321.0), tmp_path / "p.json")
    assert float(load_system(path).nes[0].alpha) == 321.0
    with pytest.raises(ValueError, match="save_system needs concrete values"):
        jax.jit(lambda a: save_system(nj.Params(alpha=a).to_system(), tmp_path / "q.json") and 0.0)(1.0)
    with pytest.raises(TypeError, match="save_system"):
        save_system({"structure": None}, tmp_path / "r.json")
    with pytest.raises(ValueError, match="unknown format"):
        save_system(nj.Params(), tmp_path / "p.txt")


# -- the command line -----------------------------------------------------------------------


@pytest.mark.parametrize("argv, needle", [(["simulate", "--system", ""], "--system: the path is empty"),
                                          (["simulate", "--system", "/nonexistent/x.json"], "--system: no such file"),
                                          (["map", "--system", "/", "--axis", "nes[0].alpha=1:2:2"],
                                           "--system: '/' is a directory"),
                                          (["simulate", "--save", "out.xlsx"], "--save: unknown format '.xlsx'"),
                                          (["simulate", "--plot", "out.txt"], "--plot: unknown format '.txt'"),
                                          (["map", "--axis", "alpha=1:2:2", "--mat", "m.txt"], "--mat"),
                                          (["fep", "--out", "/proc/x.nc"], "--out: cannot write")])  # fmt: skip
def test_cli_paths_are_checked_before_any_work(argv, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert needle in capsys.readouterr().err


def _write(tmp_path, system, name="s.json"):
    return str(save_system(system, tmp_path / name))


def test_cli_frc_refuses_two_harmonic_loads_as_the_library_does(tmp_path, capsys):
    two = lo_harmonic(loads=[nj.Harmonic(amplitude=0.05, omega=1.0, at="x"),
                             nj.Harmonic(amplitude=0.02, omega=1.0, at="x")])  # fmt: skip
    with pytest.raises(ValueError, match="exactly one Harmonic load, got 2"):
        frc.response_curve(two, omega=(0.8, 1.2))
    assert main(["frc", "--system", _write(tmp_path, two), "--omega", "0.8:1.2"]) == 2
    assert "exactly one Harmonic load, got 2" in capsys.readouterr().err


def test_cli_frc_checks_output_name_before_the_curve(tmp_path, capsys):
    assert main(["frc", "--system", _write(tmp_path, lo_harmonic()), "--omega", "0.8:1.2", "--output",
                 "bogus"]) == 2  # fmt: skip
    assert "--output must be one of x" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_frc_json_is_the_only_stdout_and_its_peak_is_refined(tmp_path, capsys):
    soft = lo_harmonic(loads=[nj.Harmonic(amplitude=0.005, omega=1.0, at="x")])  # no fold: a smooth peak
    assert main(["frc", "--system", _write(tmp_path, soft), "--omega", "0.8:1.2", "--n-points", "12",
                 "--json"]) == 0  # fmt: skip
    out = capsys.readouterr()
    summary = json.loads(out.out)  # progress went to stderr
    assert "point" in out.err
    curve = frc.response_curve(soft, omega=(0.8, 1.2), n_points=12)
    assert summary["peak_found"] == "refined"
    assert summary["peak_amplitude"] > float(curve["amplitude"].values[:, 0].max())
    # a maximum of the orbit amplitude at fixed omega: lower on both sides
    x0 = curve["x0"].values[int(np.argmax(curve["amplitude"].values[:, 0]))]
    for dw in (-1e-3, 1e-3):
        assert float(frc.amplitude(soft, summary["peak_omega"] + dw, x0=x0)) < summary["peak_amplitude"]


@pytest.mark.slow
def test_the_peak_of_a_curve_that_folds_is_refined_along_the_branch():
    """At a fold the amplitude has no smooth maximum in omega; along the branch it
    does: the refined peak is above every computed point and at least as high as the
    located fold, and a finer curve does not find a higher one."""
    system = lo_harmonic()
    curve = frc.response_curve(system, omega=(0.8, 1.6), n_points=20)
    peak = frc.peak(system, curve)
    assert peak.how == "refined"
    assert peak.amplitude >= float(curve["amplitude"].values[:, 0].max())
    ev = frc.events(curve)
    assert peak.amplitude >= float(ev["amplitude"].values[ev["kind"].values == "fold", 0].max()) - 1e-9
    fine = frc.response_curve(system, omega=(0.8, 1.6), n_points=200)
    assert float(fine["amplitude"].values[:, 0].max()) <= peak.amplitude + 1e-9
    again = frc.peak(system, fine)  # refined from other points: the same maximum
    assert abs(again.amplitude - peak.amplitude) < 1e-8 and abs(again.omega - peak.omega) < 1e-6


# -- forced response of systems without isolated orbits ---------------------------------------


def test_frc_of_a_structure_without_stiffness_is_named():
    system = nj.System(structure=nj.Oscillator(mass=1.0, stiffness=0.0, damping=0.1),
                       nes=[nj.NES(mass=0.05, alpha=1.0, damping=0.01, at="x")],
                       loads=[nj.Harmonic(amplitude=0.1, omega=1.0, at="x")])  # fmt: skip
    for call in (lambda: frc.response_curve(system, omega=(0.5, 1.5)), lambda: frc.sweep(system, [1.0, 1.1]),
                 lambda: frc.amplitude(system, 1.0)):  # fmt: skip
        with pytest.raises(ValueError, match="no stiffness holds"):
            call()


def test_frc_starting_on_an_undamped_resonance_is_named():
    system = nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.0),
                       loads=[nj.Harmonic(amplitude=0.1, omega=1.0, at="x")])  # fmt: skip
    with pytest.raises(ValueError, match="omega 1 is a resonance of the undamped"):
        frc.response_curve(system, omega=(1.0, 1.5))


@pytest.mark.slow
def test_a_coarse_curve_reaches_the_end_and_lands_on_it():
    curve = frc.response_curve(lo_harmonic(), omega=(0.5, 2.0), n_points=2)
    assert curve.attrs["stop_reason"] == "reached the top omega"
    assert curve["omega"].values[-1] == pytest.approx(2.0, abs=1e-12)
    assert curve["omega"].values.max() <= 2.0 + 1e-12


# -- structures on dampers alone --------------------------------------------------------------


@pytest.mark.slow
def test_a_free_free_beam_on_dampers_alone_runs_and_matches_dop853():
    """Two damped rigid-body motions share the eigenvalue 0, each with its own
    eigenvector: a full eigenspace, not a Jordan block."""
    p = nj.Params(k1=0.0, k2=0.0, c1=0.02, c2=0.02)
    sol = nj.simulate(p, t_end=5.0)
    ref = reference_solution(p, t_end=5.0, rtol=1e-11, atol=1e-14)
    assert int(sol.status) == 0
    assert abs(float(sol.e_nes) - ref["e_nes"]) < 1e-4
    assert abs(float(sol.e_nes) - ref["e_nes"]) <= 2 * float(sol.error_estimate)


def test_a_matrix_structure_with_two_damped_rigid_modes_is_accepted():
    M = np.eye(2)
    C = np.array([[0.03, 0.0], [0.0, 0.02]])
    structure = nj.MatrixStructure(M=M, C=C, K=np.zeros((2, 2)), points={"a": [1.0, 0.0], "b": [0.0, 1.0]})
    system = nj.System(structure=structure, nes=[nj.NES(mass=0.05, alpha=1.0, damping=0.01, at="a")],
                       loads=[nj.Impulse(impulse=1.0, at="a")])  # fmt: skip
    sol = nj.simulate(system, t_end=5.0, estimate=False)
    ref = reference_solution(system, t_end=5.0, rtol=1e-11, atol=1e-14)
    assert abs(float(sol.e_nes) - ref["e_nes"]) < 1e-4


def test_critical_damping_is_still_refused_with_its_fix():
    system = nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=2.0),
                       nes=[nj.NES(mass=0.05, alpha=1.0, damping=0.01, at="x")],
                       loads=[nj.Impulse(impulse=1.0, at="x")])  # fmt: skip
    with pytest.raises(ValueError, match="critically damped"):
        nj.simulate(system, t_end=1.0)


# -- bistable elements -------------------------------------------------------------------------


def test_continuation_studies_refuse_a_bistable_element_saying_why():
    nes = nj.PolynomialNES(mass=0.05, k1=-0.02, k3=1.0, damping=0.01, at="x")
    forced = nj.System(structure=nj.Oscillator(damping=0.05), nes=[nes], loads=[nj.Harmonic(0.1, 1.0, "x")])
    with pytest.raises(ValueError, match=r"nes\[0\]\.k1 = -0.02 < 0 makes rest an unstable equilibrium"):
        frc.response_curve(forced, omega=(0.5, 1.5))
    with pytest.raises(ValueError, match=r"fep: nes\[0\]\.k1"):
        nj.fep.backbone(forced, mode=1, energy=(1e-4, 1.0))


@pytest.mark.slow
def test_bistable_e_nes_is_bounded_by_the_energy_its_wells_release():
    """E_NES = E_d / W_in can exceed 1 for a bistable NES released on its hilltop; the
    energy balance bounds it by 1 + dV / W_in, dV = k1^2 / (4 k3)."""
    nes = nj.PolynomialNES(mass=0.05, k1=-0.02, k3=1.0, damping=0.05, at="x")
    system = nj.System(structure=nj.Oscillator(damping=0.05), nes=[nes], loads=[nj.Impulse(impulse=0.005, at="x")])
    sol = nj.simulate(system, t_end=300.0)
    d_v = 0.02**2 / 4
    assert float(sol.e_nes) > 1.0  # the wells gave more than the load
    assert float(sol.nes_dissipation) <= float(sol.input_work) + d_v + 1e-9
    ref = reference_solution(system, t_end=300.0, rtol=1e-10, atol=1e-14)
    assert abs(float(sol.e_nes) - ref["e_nes"]) < 1e-3 * float(sol.e_nes) or int(sol.status)


# -- an estimate that vouches for nothing -----------------------------------------------------


def test_an_exactly_zero_estimate_of_pinned_steps_is_flagged_not_accurate():
    """A Sampled load whose samples are closer than the steps the controller wants pins
    every step to a sample time: the companion takes the very same steps and the
    estimate is exactly 0. That vouches for nothing: the run is INACCURATE (and not
    rerun: a finer tolerance pins the same steps)."""
    t = np.linspace(0.0, 0.2, 2001)
    system = nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.05),
                       nes=[nj.NES(mass=0.05, alpha=1.0, damping=0.01, at="x")],
                       loads=[nj.Sampled(t=t, f=np.sin(40 * t), at="x")])  # fmt: skip
    sol = nj.simulate(system, t_end=0.2)
    assert float(sol.error_estimate) == 0.0 and int(sol.n_steps) == 2000
    assert int(sol.status) & INACCURATE
    assert int(sol.refinements) == 0
    # an estimate of zero for a zero E_NES (no NES damper: nothing dissipated) is exact
    quiet = system.replace(**{"nes[0].damping": 0.0})
    assert int(nj.simulate(quiet, t_end=0.2).status) == 0


def test_cli_map_and_python_map_share_one_chunk_default(tmp_path, capsys):
    """One default chunk size, in one place: the CLI's map is the Python map, number
    for number (lockstep results depend on the chunking)."""
    import xarray as xr

    out = tmp_path / "m.nc"
    assert main(["map", "--axis", "alpha=300:900:3", "--axis", "xs=-0.5:0.5:3", "--t-end", "1", "--out", str(out),
                 "--quiet", "--json"]) == 0  # fmt: skip
    json.loads(capsys.readouterr().out)
    cli = xr.open_dataset(out)
    py = nj.efficiency_map(axes={"alpha": np.linspace(300, 900, 3), "xs": np.linspace(-0.5, 0.5, 3)}, t_end=1.0,
                           progress=False)  # fmt: skip
    assert cli.attrs["chunk_size"] == py.attrs["chunk_size"]
    np.testing.assert_array_equal(cli.e_nes.values, py.e_nes.values)


def test_counts_that_would_run_for_days_and_positions_that_are_not_numbers_are_refused():
    with pytest.raises(ValueError, match="n_points must be an integer >= 2 and <= 100000"):
        frc.response_curve(lo_harmonic(), omega=(0.5, 2.0), n_points=10**12)
    with pytest.raises(ValueError, match="n_points"):
        nj.fep.backbone(nj.System(structure=nj.Oscillator(), nes=[nj.NES(mass=0.05, alpha=1.0, at="x")]), mode=1,
                        energy=(1e-4, 1.0), n_points=10**9)  # fmt: skip
    for at in (float("nan"), float("inf"), None):
        with pytest.raises(ValueError, match="NES.at"):
            nj.NES(at=at)


@pytest.mark.slow
def test_cli_analyze_takes_a_system_file(tmp_path, capsys):
    """``analyze --system``: a one-dof oscillator with an NES (no paper masks fit it:
    automatic masks, as many IMFs as the signal holds); its dominant frequency is the
    oscillator's."""
    lo = nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.01),
                   nes=[nj.NES(mass=0.05, alpha=1.0, damping=0.002, at="x")], loads=[nj.Impulse(1.0, "x")])  # fmt: skip
    path = _write(tmp_path, lo)
    assert main(["analyze", "--system", path, "--t-end", "100", "--n-samples", "4001", "--signal", "edge",
                 "--json"]) == 0  # fmt: skip
    out = json.loads(capsys.readouterr().out)
    assert out["linear_frequencies"] == pytest.approx([1.0])
    assert min(abs(w - 1.0) for w in out["dominant_frequencies"]) < 0.1
    assert "system" in out and out["imf_mean_frequencies"]["beam"]
    assert main(["analyze", "--system", path, "--alpha", "3"]) == 2  # a file and a paper flag


def test_matlab_names_and_a_zarr_map_that_reads_back(tmp_path):
    import scipy.io
    import xarray as xr

    from nesjax.maps import save_map, save_mat
    from nesjax.maps.dataset import matlab_name

    system = nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.05),
                       nes=[nj.NES(mass=0.05, alpha=1.0, damping=0.01, at="x")], loads=[nj.Impulse(1.0, "x")])  # fmt: skip
    ds = nj.efficiency_map(system, {"nes[0].alpha": [0.5, 1.0]}, t_end=20.0, progress=False)
    save_mat(ds, tmp_path / "m.mat")
    mat = scipy.io.loadmat(tmp_path / "m.mat")
    names = [k for k in mat if not k.startswith("__")]
    assert all(__import__("re").fullmatch(r"[A-Za-z][A-Za-z0-9_]{0,62}", k) for k in names), names
    assert "axis_nes_0_alpha" in names and matlab_name("nes[0].alpha") == "nes_0_alpha"
    np.testing.assert_array_equal(mat["axis_nes_0_alpha"].ravel(), [0.5, 1.0])
    save_map(ds, tmp_path / "m.zarr")
    back = xr.open_zarr(tmp_path / "m.zarr").load()
    np.testing.assert_array_equal(back.e_nes.values, ds.e_nes.values)


def test_plots_leave_the_backend_alone_return_figures_and_draw_into_an_axes(tmp_path):
    """Importing nesjax (and its plots) in a notebook kernel must not switch the
    process's matplotlib backend; every plot returns its Figure, saves only when given
    a path, and the one-panel ones draw into a given Axes."""
    code = ("import matplotlib; matplotlib.use('svg'); import nesjax, nesjax.plots; import matplotlib as m; "
            "print(m.get_backend())")
    r = __import__("subprocess").run([__import__("sys").executable, "-c", code], capture_output=True, text=True,
                                     timeout=300)  # fmt: skip
    assert r.stdout.strip().lower() == "svg", r.stderr[-500:]
    from matplotlib.figure import Figure

    ds = nj.efficiency_map(axes={"alpha": [300.0, 600.0, 900.0]}, t_end=1.0, progress=False)
    fig = nj.plot_map(ds)
    assert isinstance(fig, Figure) and not list(tmp_path.iterdir())
    fig = nj.plot_map(ds, tmp_path / "m.png")
    assert (tmp_path / "m.png").stat().st_size > 1000
    outer = Figure()
    ax = outer.subplots()
    assert nj.plot_map(ds, ax=ax) is outer and ax.lines


# -- CSV, units, module entry -------------------------------------------------------------------


def _lo_nes():
    return nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.05),
                     nes=[nj.NES(mass=0.05, alpha=1.0, damping=0.01, at="x")], loads=[nj.Impulse(1.0, "x")])  # fmt: skip


def test_cli_writes_csv_a_row_per_sample_point_and_iteration(tmp_path, capsys):
    """A spreadsheet user's CSV: one row per sample (simulate), per point (map, frc)
    and per iteration and start (optimize), each value the one in the .nc file."""
    import pandas as pd
    import xarray as xr

    lo = _write(tmp_path, _lo_nes())
    assert main(["simulate", "--system", lo, "--t-end", "5", "--n-samples", "51", "--save",
                 str(tmp_path / "s.csv"), "--json"]) == 0  # fmt: skip
    s = pd.read_csv(tmp_path / "s.csv", comment="#")
    assert len(s) == 51 and {"t", "q[x]", "w_s", "input_work", "D"} <= set(s.columns)
    sol = nj.simulate(_lo_nes(), t_end=5.0, n_samples=51)
    np.testing.assert_allclose(s["q[x]"], np.asarray(sol.samples.q)[:, 0], rtol=1e-12, atol=1e-15)

    args = ["map", "--system", lo, "--axis", "nes[0].alpha=0.5:1.0:3", "--axis", "nes[0].damping=0.01:0.02:2",
            "--t-end", "5"]  # fmt: skip
    assert main([*args, "--out", str(tmp_path / "m.csv")]) == 0
    assert main([*args, "--out", str(tmp_path / "m.nc")]) == 0
    m = pd.read_csv(tmp_path / "m.csv", comment="#")
    nc = xr.open_dataset(tmp_path / "m.nc").load()
    assert len(m) == 6 and list(m.columns[:2]) == ["nes[0].alpha", "nes[0].damping"]
    np.testing.assert_array_equal(m["e_nes"].to_numpy(), nc["e_nes"].values.ravel())
    np.testing.assert_array_equal(m["status"].to_numpy(), nc["status"].values.ravel())

    duff = _write(tmp_path, lo_harmonic(), "duff.json")
    assert main(["frc", "--system", duff, "--omega", "0.8:1.2", "--out", str(tmp_path / "f.csv"), "--quiet"]) == 0
    f = pd.read_csv(tmp_path / "f.csv", comment="#")
    curve = frc.response_curve(lo_harmonic(), omega=(0.8, 1.2))
    np.testing.assert_allclose(f["omega"], curve["omega"].values, rtol=1e-12)
    np.testing.assert_allclose(f["amplitude[x]"], curve["amplitude"].values[:, 0], rtol=1e-12)

    assert main(["optimize", "--system", lo, "--design", "nes[0].alpha,nes[0].damping", "--bounds",
                 "nes[0].alpha=0.5:2,nes[0].damping=0.005:0.05", "--steps", "2", "--starts", "2", "--t-end", "5",
                 "--out", str(tmp_path / "o.csv"), "--quiet"]) == 0  # fmt: skip
    o = pd.read_csv(tmp_path / "o.csv", comment="#")
    assert len(o) == 3 * 2 and {"iteration", "start", "e_nes", "grad_unit[nes[0].alpha]"} <= set(o.columns)


def test_results_of_a_general_system_are_in_its_own_units(tmp_path):
    """The paper's scales (EI / L, t0) label the beams' results only."""
    import xarray as xr

    from nesjax.io import save_samples

    sol = nj.simulate(_lo_nes(), t_end=2.0, n_samples=11)
    save_samples(sol, _lo_nes(), tmp_path / "lo.nc")
    lo = xr.open_dataset(tmp_path / "lo.nc")
    assert "system's own units" in lo.attrs["units"] and "EI" not in lo["input_work"].attrs["units"]
    assert "EI" not in lo["t"].attrs["units"]
    beam = nj.simulate(nj.Params(), t_end=1.0, n_samples=11)
    save_samples(beam, nj.Params(), tmp_path / "beam.nc")
    b = xr.open_dataset(tmp_path / "beam.nc")
    assert b["input_work"].attrs["units"] == "EI / L" and "paper eq. 14" in b.attrs["units"]
    ds = nj.efficiency_map(_lo_nes(), {"nes[0].alpha": [0.5, 1.0]}, t_end=2.0, progress=False)
    assert "EI" not in ds["input_work"].attrs["units"] and "system's own units" in ds.attrs["units"]


def test_python_m_nesjax_is_the_command():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "nesjax", "--help"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "simulate" in r.stdout


def test_optimize_names_an_option_it_does_not_take():
    with pytest.raises(TypeError, match=r"unknown option 'wrt' \(the names to optimise are design=\)"):
        nj.optimize(_lo_nes(), wrt=("nes[0].alpha",), bounds={"nes[0].alpha": (0.5, 2.0)})


def test_a_table_of_what_is_not_a_dataset_or_of_unknown_rows_is_named():
    import xarray as xr

    from nesjax.io import dataset_table

    for bad in (None, {"e_nes": [1.0]}):
        with pytest.raises(TypeError, match="ds must be the xarray.Dataset"):
            dataset_table(bad)
    with pytest.raises(ValueError, match="rows: no dimension"):
        dataset_table(xr.Dataset())
    ds = xr.Dataset({"e": (("a",), np.arange(3.0))}, coords={"a": [1, 2, 3]})
    with pytest.raises(ValueError, match="rows: unknown dimension 'b'"):
        dataset_table(ds, rows=("b",))
    assert list(dataset_table(ds)["e"]) == [0.0, 1.0, 2.0]


def test_an_unknown_compiler_options_setting_is_named(monkeypatch):
    from nesjax.engine import programs

    monkeypatch.setenv("NESJAX_COMPILER_OPTIONS", "fast")
    programs.compiler_options.cache_clear()
    try:
        with pytest.raises(ValueError, match="NESJAX_COMPILER_OPTIONS must be unset or 'none'"):
            programs.compiler_options()
    finally:
        monkeypatch.delenv("NESJAX_COMPILER_OPTIONS")
        programs.compiler_options.cache_clear()
