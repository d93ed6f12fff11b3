"""Forced response: the FRC against closed forms and DOP853, its folds, stability and
Neimark-Sacker points, sweeps against the curve, gradients against finite
differences, and bad input."""

import jax
import numpy as np
import pytest
from scipy.optimize import minimize_scalar

import nesjax as nj
from nesjax import frc
from nesjax.reference import reference_solution

pytestmark = pytest.mark.slow


def duffing(damping=0.05, alpha=1.0, force=0.05):
    return nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=damping),
                     springs=[nj.CubicSpring(alpha=alpha, at="x")],
                     loads=[nj.Harmonic(amplitude=force, omega=1.0, at="x")])  # fmt: skip


def nltva():
    return nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.002),
                     nes=[nj.NES(mass=0.05, alpha=0.0042, damping=0.013, linear_stiffness=0.0453, at="x")],
                     springs=[nj.CubicSpring(alpha=1.0, at="x")],
                     loads=[nj.Harmonic(amplitude=0.11, omega=1.0, at="x")])  # fmt: skip


@pytest.fixture(scope="module")
def duffing_curve():
    return frc.response_curve(duffing(), omega=(0.5, 2.0), n_points=60)


def test_linear_frc_is_the_transfer_function_and_its_multipliers_exp_mu_t():
    system = nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.02),
                       nes=[nj.NES(mass=0.05, alpha=0.0, damping=0.01, linear_stiffness=0.05, at="x")],
                       loads=[nj.Harmonic(amplitude=0.1, omega=1.0, at="x")])  # fmt: skip
    curve = frc.response_curve(system, omega=(0.7, 1.3), n_points=30, n_tol=1e-10)
    M, C, K = (np.asarray(a) for a in system.matrices())
    b = np.asarray(system.point_row("x"))
    s = np.asarray(system.nes_direction(0))
    A = np.block([[np.zeros((2, 2)), np.eye(2)], [-np.linalg.solve(M, K), -np.linalg.solve(M, C)]])
    mu = np.linalg.eigvals(A)
    for i, w in enumerate(curve["omega"].values):
        Q = np.linalg.solve(K - w**2 * M + 1j * w * C, 0.1 * b)
        want = [abs(Q[0]), abs(s @ Q)]
        np.testing.assert_allclose(curve["amplitude"].values[i], want, rtol=1e-8)
        got = curve["multiplier_re"].values[i] + 1j * curve["multiplier_im"].values[i]
        np.testing.assert_allclose(np.sort_complex(got), np.sort_complex(np.exp(mu * 2 * np.pi / w)), atol=1e-8)
    assert curve["stable"].values.all() and curve.sizes["event"] == 0


def test_duffing_passes_both_folds_with_an_unstable_middle_branch(duffing_curve):
    c = duffing_curve
    ev = frc.events(c)
    folds = np.sort(ev["omega"].values[ev["kind"].values == "fold"])
    assert folds.size == 2
    assert abs(folds[0] - 1.11) < 0.01 and abs(folds[1] - 1.23) < 0.01
    assert c.attrs["stop_reason"] == "reached the top omega"
    # between the folds in arclength: the middle branch, all unstable; the rest stable
    om = c["omega"].values
    turn = np.flatnonzero(np.diff(np.sign(np.diff(om))) != 0) + 1  # the points where omega turns back
    assert turn.size == 2
    middle = np.arange(turn[0] + 1, turn[1])
    assert not c["stable"].values[middle].any()
    outer = np.r_[np.arange(0, turn[0] - 1), np.arange(turn[1] + 2, om.size)]
    assert c["stable"].values[outer].all()


def test_duffing_orbits_close_under_dop853_and_amplitudes_match_long_runs(duffing_curve):
    c = duffing_curve
    system = duffing()
    for i in np.linspace(0, c.sizes["point"] - 1, 6).astype(int):  # unstable ones included
        w = float(c["omega"].values[i])
        x0 = c["x0"].values[i]
        T = 2 * np.pi / w
        one = nj.System(structure=system.structure, springs=system.springs,
                        loads=[nj.Harmonic(amplitude=0.05, omega=w, at="x"),
                               nj.InitialConditions(displacement=x0[:1], velocity=x0[1:])])  # fmt: skip
        ref = reference_solution(one, t_end=T, t_eval=np.array([T]))
        x1 = np.asarray(ref["y"])[-1, :2]
        assert np.linalg.norm(x1 - x0) <= 1e-8 * np.linalg.norm(x0), (w, np.linalg.norm(x1 - x0))
    for w in (0.6, 1.8):  # single-valued there: a long run from rest settles on the orbit
        T = 2 * np.pi / w
        t_end = np.ceil(800.0 / T) * T  # transients decay as exp(-0.025 t): 2e-9 left
        one = nj.System(structure=system.structure, springs=system.springs,
                        loads=[nj.Harmonic(amplitude=0.05, omega=w, at="x")])  # fmt: skip
        t = np.linspace(t_end - T, t_end, 20001)
        ref = reference_solution(one, t_end=t_end, t_eval=t)
        long_run = float(np.abs(np.asarray(ref["y"])[:, 0]).max())
        assert float(frc.amplitude(system, w)) == pytest.approx(long_run, rel=1e-6)


def test_sweeps_land_on_the_stable_branches_and_jump_at_the_folds(duffing_curve):
    c = duffing_curve
    system = duffing()
    ev = frc.events(c)
    low_fold, high_fold = np.sort(ev["omega"].values[ev["kind"].values == "fold"])
    omega = np.linspace(0.8, 1.5, 36)
    stable = c["stable"].values
    for direction in ("up", "down"):
        sw = frc.sweep(system, omega, direction=direction, n_transient=250, n_measure=10, steps_per_period=256)
        amp = sw["amplitude"].sel(output="x").values
        run = sw["omega"].values
        for w, a in zip(run, amp):
            if min(abs(w - low_fold), abs(w - high_fold)) < 0.03:
                continue  # slow transients next to a fold
            # the stable orbits of the curve at this omega (from the nearest point of each
            # stable segment), solved exactly there
            cands = set()
            for seg in np.split(np.arange(stable.size), np.flatnonzero(np.diff(stable.astype(int))) + 1):
                if stable[seg[0]]:
                    k = seg[np.argmin(np.abs(c["omega"].values[seg] - w))]
                    if abs(c["omega"].values[k] - w) < 0.05:
                        try:
                            cands.add(float(frc.amplitude(system, w, x0=c["x0"].values[k])))
                        except Exception:  # that branch ends before this omega (past its fold)
                            pass
            assert min(abs(a - v) for v in cands) <= 1e-4, (direction, w, a, cands)
        assert (sw["regime"].values == "periodic").all()
        jump = np.abs(np.diff(amp)).argmax()
        where = 0.5 * (run[jump] + run[jump + 1])
        fold = high_fold if direction == "up" else low_fold
        assert abs(where - fold) <= 0.03, (direction, where, fold)


def test_nltva_neimark_sacker_points_bound_the_modulated_sweep():
    system = nltva()
    curve = frc.response_curve(system, omega=(0.8, 1.4), n_points=100)
    ev = frc.events(curve)
    ns = np.sort(ev["omega"].values[ev["kind"].values == "NS"])
    assert ns.size == 2
    omega = np.linspace(1.0, 1.3, 31)
    sw = frc.sweep(system, omega, direction="up")
    modulated = sw["omega"].values[sw["regime"].values == "modulated"]
    assert modulated.size >= 4
    assert ns[0] - 0.01 <= modulated.min() and modulated.max() <= ns[1] + 0.01
    inside = omega[(omega > ns[0] + 0.01) & (omega < ns[1] - 0.01)]
    assert set(np.round(inside, 6)) <= set(np.round(modulated, 6))
    assert np.all(np.isfinite(sw["slow_period"].values[sw["regime"].values == "modulated"]))


def test_gradient_of_the_peak_amplitude_matches_central_differences():
    def make(c):
        return duffing(damping=c, alpha=0.05)  # a smooth peak (no fold)

    curve = frc.response_curve(make(0.05), omega=(0.5, 1.5), n_points=40)
    assert curve.sizes["event"] == 0
    g = float(jax.grad(lambda c: frc.peak_amplitude(make(c), curve))(0.05))

    def peak(c):
        r = minimize_scalar(lambda w: -float(frc.amplitude(make(c), w)), bounds=(0.95, 1.1), method="bounded",
                            options={"xatol": 1e-10})  # fmt: skip
        return -r.fun

    h = 1e-5
    fd = (peak(0.05 + h) - peak(0.05 - h)) / (2 * h)
    assert g == pytest.approx(fd, rel=1e-5)


def test_gradient_of_an_amplitude_matches_central_differences():
    def amp(c):
        return frc.amplitude(duffing(damping=c), 0.9)

    g = float(jax.grad(amp)(0.05))
    h = 1e-5
    assert g == pytest.approx((float(amp(0.05 + h)) - float(amp(0.05 - h))) / (2 * h), rel=1e-5)


@pytest.mark.parametrize("kw, needle", [
    (dict(loads=[]), "loads: a forced response needs exactly one Harmonic"),
    (dict(loads=[nj.Harmonic(0.1, 1.0, "x"), nj.Harmonic(0.1, 2.0, "x")]), "exactly one Harmonic"),
    (dict(loads=[nj.Harmonic(0.1, 1.0, "x"), nj.Impulse(1.0, "x")]), r"loads\[1\]"),
    (dict(loads=[nj.Harmonic(0.1, 1.0, "x", duration=5.0)]), "duration"),
], ids=["none", "two", "another load", "duration"])  # fmt: skip
def test_bad_systems_are_named(kw, needle):
    system = nj.System(structure=nj.Oscillator(), springs=[nj.CubicSpring(1.0, "x")], **kw)
    with pytest.raises(ValueError, match=needle):
        frc.response_curve(system, omega=(0.5, 2.0))


@pytest.mark.parametrize("omega, needle", [((2.0, 0.5), "reversed"), ((0.0, 1.0), "positive"),
                                           ((-1.0, 1.0), "positive"), ((0.5,), "pair")])  # fmt: skip
def test_bad_omega_ranges_are_named(omega, needle):
    with pytest.raises(ValueError, match=f"omega.*{needle}|{needle}.*omega"):
        frc.response_curve(duffing(), omega=omega)


def test_frc_is_reachable_after_a_plain_import_and_the_cli_writes_curve_and_plot(tmp_path):
    import subprocess
    import sys

    import xarray as xr

    assert nj.frc.response_curve is frc.response_curve
    out, png = tmp_path / "frc.nc", tmp_path / "frc.png"
    r = subprocess.run([sys.executable, "-m", "nesjax.cli", "frc", "--omega", "6:7", "--amplitude", "0.05",
                        "--n-points", "6", "--n-modes", "2", "--quiet", "--json", "--out", str(out), "--plot",
                        str(png)], capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 0, r.stderr
    ds = xr.open_dataset(out, engine="scipy")
    assert ds.sizes["point"] >= 3 and png.stat().st_size > 0
    assert float(ds["omega"].max()) >= 7.0
