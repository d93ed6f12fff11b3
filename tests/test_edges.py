"""Edge and hostile inputs: each either runs correctly (checked against a closed form
or the scipy reference) or is a clear error naming what is wrong; and behaviours
that had no test of their own (loads, initial conditions, gradients, CLI paths)."""

import subprocess
import sys

import jax
import numpy as np
import pytest

import nesjax as nj
from nesjax.engine import NO_INPUT, OK
from nesjax.reference import reference_solution


def _lo_nes(**loads):
    return nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.05),
                     nes=[nj.NES(mass=0.05, alpha=1.0, damping=0.01, at="x")], **loads)  # fmt: skip


# -- loads where the structure cannot move ---------------------------------------------


@pytest.mark.parametrize("structure, at", [(nj.CantileverBeam(0.01), -0.5), (nj.PinnedBeam(), 0.5),
                                           (nj.PinnedBeam(), -0.5)])  # fmt: skip
def test_a_load_at_a_point_that_cannot_move_is_an_error_naming_it(structure, at):
    """A clamped or pinned end's influence row is exactly zero (the mode sums left
    round-off, ~1e-16, which let a load there put ~1e-32 in and report E_NES with
    status 0)."""
    assert not np.any(np.asarray(structure.point_row(at)))
    system = nj.System(structure=structure, nes=[nj.NES(at=0.1)], loads=[nj.HalfSine(70.0, 0.07, at)])
    with pytest.raises(ValueError, match=r"loads\[0\] acts at .*cannot move"):
        nj.simulate(system, t_end=1.0)


@pytest.mark.slow
def test_a_pulse_after_t_end_is_no_input_not_a_nonfinite_state():
    system = _lo_nes(loads=[nj.HalfSine(1.0, 1.0, "x", start=30.0)])
    sol = nj.simulate(system, t_end=20.0, estimate=False)
    assert int(sol.status) == NO_INPUT
    assert float(sol.input_work) == 0.0 and np.isnan(float(sol.e_nes))


# -- structures at the edges -------------------------------------------------------------


@pytest.mark.slow
def test_an_all_rigid_structure_runs_and_gives_the_closed_form():
    """A free mass (no spring, no damper) with an NES, hit by an impulse: momentum is
    conserved, so the two masses end moving together and the NES damper has taken
    the kinetic energy difference, E_NES = ms / (1 + ms) (0.047619 for ms 0.05)."""
    system = nj.System(structure=nj.Oscillator(1.0, 0.0, 0.0), nes=[nj.NES(mass=0.05, alpha=1.0, damping=0.01,
                       at="x")], loads=[nj.Impulse(impulse=1.0, at="x")])  # fmt: skip
    sol = nj.simulate(system, t_end=200.0)
    assert int(sol.status) == OK
    assert abs(float(sol.e_nes) - 0.05 / 1.05) <= 1e-4
    assert abs(float(sol.e_nes) - reference_solution(system, t_end=200.0)["e_nes"]) <= 1e-5


def test_a_zero_by_zero_matrix_structure_is_an_error_naming_m():
    z = np.zeros((0, 0))
    with pytest.raises(ValueError, match=r"MatrixStructure\.M must be at least 1 x 1"):
        nj.MatrixStructure(z, z, z)


@pytest.mark.slow
def test_critical_damping_is_an_error_saying_why_and_near_critical_runs():
    """Exactly critical damping is a double real eigenvalue (no eigenbasis for the
    modal step): a clear error; 2 (1 + 1e-5) runs and matches the reference."""
    def system(c):
        return nj.System(structure=nj.Oscillator(damping=c), nes=[nj.NES(mass=0.05, alpha=1.0, damping=0.01,
                         at="x")], loads=[nj.Impulse(impulse=1.0, at="x")])  # fmt: skip

    with pytest.raises(ValueError, match="critically damped"):
        nj.simulate(system(2.0), t_end=20.0)
    near = system(2.0 * (1 + 1e-5))
    sol = nj.simulate(near, t_end=20.0)
    assert int(sol.status) == OK
    assert abs(float(sol.e_nes) - reference_solution(near, t_end=20.0)["e_nes"]) <= 1e-5


@pytest.mark.slow
def test_a_list_of_positions_is_a_batch_of_designs():
    """``NES(at=[0.1, 0.2])`` is two designs (a list became a pytree of its own and
    failed deep in the engine)."""
    def system(at):
        return nj.System(structure=nj.FreeFreeBeam(), nes=[nj.NES(at=at)], loads=[nj.HalfSine(70.0, 0.07, -0.5)])

    both = nj.simulate(system([0.1, 0.2]), t_end=2.0, estimate=False)
    assert np.shape(both.e_nes) == (2,)
    for i, x in enumerate((0.1, 0.2)):
        assert float(both.e_nes[i]) == pytest.approx(float(nj.simulate(system(x), t_end=2.0, estimate=False).e_nes),
                                                     abs=1e-9)  # fmt: skip


# -- weak messages -----------------------------------------------------------------------


def test_one_part_alone_is_a_list_of_one_and_bad_parts_are_named():
    one = nj.System(structure=nj.Oscillator(), loads=nj.HalfSine(1.0, 1.0, "x"))
    assert len(one.loads) == 1
    with pytest.raises(ValueError, match=r"System\.loads must be a list"):
        nj.System(structure=nj.Oscillator(), loads=3)
    with pytest.raises(ValueError, match=r"Sampled\.f must be a real number"):
        nj.Sampled(t=[0.0, 1.0], f=["a", "b"])


@pytest.mark.parametrize("kw, needle", [(dict(estimate="no"), "estimate must be True or False"),
                                        (dict(refine=-1), "refine must be an integer"),
                                        (dict(refine=1.5), "refine must be an integer"),
                                        (dict(accuracy=0.0), "accuracy")])  # fmt: skip
def test_bad_estimate_options_are_named(kw, needle):
    with pytest.raises(ValueError, match=needle):
        nj.simulate(_lo_nes(loads=[nj.Impulse(impulse=1.0, at="x")]), t_end=1.0, **kw)


@pytest.mark.parametrize("kw, needle", [(dict(steps_per_period=1), "steps_per_period"),
                                        (dict(energy=(1e-300, 1e-6)), "energy range must lie within"),
                                        (dict(energy=(1.0, 1e300)), "energy range must lie within")])  # fmt: skip
def test_fep_extremes_are_named(kw, needle):
    system = nj.System(structure=nj.Oscillator(1.0, 1.0, 0.0), nes=[nj.NES(mass=0.05, alpha=1.0, damping=0.0,
                       at="x")])  # fmt: skip
    with pytest.raises(ValueError, match=needle):
        nj.fep.backbone(system, **kw)


@pytest.mark.slow
def test_optimize_checkpoint_paths_are_checked(tmp_path):
    with pytest.raises(ValueError, match="checkpoint must be a file path"):
        nj.optimize(steps=1, starts=1, checkpoint=tmp_path)
    with pytest.raises(ValueError, match="does not exist"):
        nj.optimize(steps=1, starts=1, checkpoint=tmp_path / "missing" / "c.npz")
    bad = tmp_path / "c.npz"
    bad.write_bytes(b"\x80\x04not a checkpoint")
    with pytest.raises(ValueError, match="not a readable nesjax optimize checkpoint"):
        nj.optimize(steps=1, starts=1, t_end=0.5, checkpoint=bad)


# -- loads and initial conditions against the reference -----------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("loads", [
    [nj.Harmonic(amplitude=0.1, omega=1.0, at="x")],  # no duration: to the end of the run
    [nj.Rectangular(amplitude=0.5, duration=2.0, at="x", start=1.0)],
    [nj.InitialConditions(displacement=[0.5, 0.0], velocity=[0.0, 0.2])],
    [nj.InitialConditions(velocity=[1.0, 0.0]), nj.HalfSine(0.3, 2.0, "x", start=3.0)],
], ids=["harmonic to the end", "rectangular", "initial conditions", "initial conditions + pulse"])  # fmt: skip
def test_loads_and_initial_conditions_match_the_reference(loads):
    system = _lo_nes(loads=loads)
    sol = nj.simulate(system, t_end=30.0, rtol=1e-6)
    ref = reference_solution(system, t_end=30.0)
    assert int(sol.status) == OK
    assert abs(float(sol.e_nes) - ref["e_nes"]) <= 1e-6
    assert float(sol.input_work) == pytest.approx(ref["input_work"], rel=1e-6)


@pytest.mark.slow
def test_jax_grad_through_simulate_matches_central_differences():
    def e_nes(c):
        system = nj.System(structure=nj.Oscillator(damping=0.05), nes=[nj.NES(mass=0.05, alpha=1.0, damping=c,
                           at="x")], loads=[nj.Impulse(impulse=1.0, at="x")])  # fmt: skip
        return nj.simulate(system, t_end=20.0, dt=0.01, estimate=False).e_nes

    g = float(jax.grad(e_nes)(0.02))
    h = 1e-5
    fd = (float(e_nes(0.02 + h)) - float(e_nes(0.02 - h))) / (2 * h)
    assert g == pytest.approx(fd, rel=1e-5)


@pytest.mark.slow
def test_the_estimate_under_grad_is_reported_and_the_gradient_is_that_of_e_nes():
    """Under ``jax.grad`` the estimate's companion carries no tangents; the primal
    still has its estimate and flag (refinement needs concrete values)."""
    def run(c):
        system = nj.System(structure=nj.Oscillator(damping=0.05), nes=[nj.NES(mass=0.05, alpha=1.0, damping=c,
                           at="x")], loads=[nj.Impulse(impulse=1.0, at="x")])  # fmt: skip
        sol = nj.simulate(system, t_end=20.0)
        return sol.e_nes, sol.error_estimate

    (e, est), vjp = jax.vjp(run, 0.02)
    assert np.isfinite(float(est)) and float(est) < 1e-3
    (g_e,) = vjp((1.0, 0.0))
    (g_est,) = vjp((0.0, 1.0))
    h = 1e-5
    fd = (float(run(0.02 + h)[0]) - float(run(0.02 - h)[0])) / (2 * h)
    assert float(g_e) == pytest.approx(fd, rel=1e-3)
    assert np.isfinite(float(g_est))


# -- command line --------------------------------------------------------------------------


@pytest.mark.slow
def test_cli_os_errors_are_one_line_and_missing_folders_are_made(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    base = [sys.executable, "-m", "nesjax.cli", "map", "--axis", "alpha=300:900:2", "--t-end", "0.5", "--quiet"]
    r = subprocess.run([*base, "--store", str(blocker / "store")], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    png = tmp_path / "new" / "folder" / "map.png"
    r = subprocess.run([*base, "--plot", str(png)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert png.stat().st_size > 0


@pytest.mark.slow
def test_cli_simulate_exits_1_on_a_flagged_run_and_fep_runs(tmp_path):
    # max_steps is not a CLI flag: a huge rtol is not either, so a flagged run is one
    # with no estimate possible at a fixed step too coarse for the accuracy
    r = subprocess.run([sys.executable, "-m", "nesjax.cli", "simulate", "--t-end", "2", "--dt", "0.01",
                        "--accuracy", "1e-12", "--json"], capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 1, r.stderr
    out = tmp_path / "fep.nc"
    r = subprocess.run([sys.executable, "-m", "nesjax.cli", "fep", "--modes", "1", "--energy", "1e-4:1e-2",
                        "--n-points", "4", "--n-modes", "2", "--quiet", "--out", str(out)], capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 0, r.stderr
    import xarray as xr

    ds = xr.open_dataset(out, engine="scipy")
    energy = ds["energy"].sel(mode=1).values
    assert energy.size >= 4 and np.all(np.diff(energy) > 0) and energy[-1] >= 1e-2 * (1 - 1e-9)


def test_configure_reports_its_settings_and_refuses_late_devices():
    from nesjax.config import configure

    settings = configure(compilation_cache=False)
    assert set(settings) >= {"compilation_cache", "cpu_devices", "single_thread_eigen"}
    with pytest.raises(RuntimeError, match="backend"):  # the backend runs already in the test process
        configure(cpu_devices=len(jax.devices("cpu")) + 1)
    with pytest.raises((ValueError, TypeError)):
        configure(cpu_devices="many")
