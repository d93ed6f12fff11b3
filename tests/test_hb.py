"""Harmonic balance: the HB curve against closed forms, against shooting (a different
discretisation: RK4 over the period) and DOP853, Hill's multipliers against the
shooting monodromy, the truncation estimate against the change a richer basis makes,
the peak's implicit-function gradient against central differences, and bad input."""

import jax
import numpy as np
import pytest

import nesjax as nj
from nesjax import frc, hb
from nesjax.reference import reference_solution


def duffing(damping=0.05, alpha=1.0, force=0.05):
    return nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=damping),
                     springs=[nj.CubicSpring(alpha=alpha, at="x")],
                     loads=[nj.Harmonic(amplitude=force, omega=1.0, at="x")])  # fmt: skip


def nltva(mass=0.05, alpha=0.0042, damping=0.013, phase=0.0, start=0.0):
    return nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.002),
                     nes=[nj.NES(mass=mass, alpha=alpha, damping=damping, linear_stiffness=0.0453, at="x")],
                     springs=[nj.CubicSpring(alpha=1.0, at="x")],
                     loads=[nj.Harmonic(amplitude=0.11, omega=1.0, at="x", phase=phase, start=start)])  # fmt: skip


@pytest.fixture(scope="module")
def duffing_curves():
    s = duffing()
    return (frc.response_curve(s, omega=(0.5, 2.0), n_points=60, method="hb"),
            frc.response_curve(s, omega=(0.5, 2.0), n_points=60))  # fmt: skip


@pytest.fixture(scope="module")
def nltva_curves():
    s = nltva()
    return (frc.response_curve(s, omega=(0.8, 1.4), n_points=100, method="hb"),
            frc.response_curve(s, omega=(0.8, 1.4), n_points=100))  # fmt: skip


def _events(curve, kind):
    return np.sort(curve["event_omega"].values[curve["event_kind"].values == kind])


def test_linear_hb_is_the_transfer_function_and_hill_gives_exp_mu_t():
    system = nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.02),
                       nes=[nj.NES(mass=0.05, alpha=0.0, damping=0.01, linear_stiffness=0.05, at="x")],
                       loads=[nj.Harmonic(amplitude=0.1, omega=1.0, at="x", phase=0.4)])  # fmt: skip
    curve = frc.response_curve(system, omega=(0.7, 1.3), n_points=30, method="hb", harmonics=2)
    M, C, K = (np.asarray(a) for a in system.matrices())
    b = np.asarray(system.point_row("x"))
    s = np.asarray(system.nes_direction(0))
    A = np.block([[np.zeros((2, 2)), np.eye(2)], [-np.linalg.solve(M, K), -np.linalg.solve(M, C)]])
    mu = np.linalg.eigvals(A)
    for i, w in enumerate(curve["omega"].values):
        Q = np.linalg.solve(K - w**2 * M + 1j * w * C, 0.1 * b)
        np.testing.assert_allclose(curve["amplitude"].values[i], [abs(Q[0]), abs(s @ Q)], rtol=1e-10)
        got = curve["multiplier_re"].values[i] + 1j * curve["multiplier_im"].values[i]
        np.testing.assert_allclose(np.sort_complex(got), np.sort_complex(np.exp(mu * 2 * np.pi / w)), atol=1e-9)
        # the NES damper's dissipation over the input work, from the closed form
        v = 1j * w * Q
        want = 0.01 * abs(s @ v) ** 2 / (0.1 * (b @ v).real) if (b @ v).real else np.nan
        assert curve["e_nes"].values[i] == pytest.approx(want, rel=1e-9)
    assert curve["stable"].values.all() and curve.sizes["event"] == 0
    assert curve["floquet_resolved"].values.all()
    assert curve.attrs["method"] == "hb" and curve.attrs["harmonics"] == 2
    assert curve["omega"].values[-1] == pytest.approx(1.3, abs=1e-12)  # the last step lands on the end


def test_duffing_folds_and_stability_match_shooting_and_orbits_close_under_dop853(duffing_curves):
    c, sh = duffing_curves
    np.testing.assert_allclose(_events(c, "fold"), _events(sh, "fold"), atol=1e-6)
    assert c.attrs["stop_reason"] == "reached the top omega"
    # the middle branch between the folds is unstable, the outer branches stable (as shooting)
    om = c["omega"].values
    turn = np.flatnonzero(np.diff(np.sign(np.diff(om))) != 0) + 1
    assert turn.size == 2
    assert not c["stable"].values[turn[0] + 1: turn[1]].any()
    assert c["stable"].values[: turn[0] - 1].all() and c["stable"].values[turn[1] + 2:].all()
    system = duffing()
    for i in np.linspace(0, c.sizes["point"] - 1, 5).astype(int):  # the HB orbit is a periodic orbit of the ODE
        w = float(om[i])
        x0 = c["x0"].values[i]
        T = 2 * np.pi / w
        one = nj.System(structure=system.structure, springs=system.springs,
                        loads=[nj.Harmonic(amplitude=0.05, omega=w, at="x"),
                               nj.InitialConditions(displacement=x0[:1], velocity=x0[1:])])  # fmt: skip
        ref = reference_solution(one, t_end=T, t_eval=np.array([T]))
        x1 = np.asarray(ref["y"])[-1, :2]
        assert np.linalg.norm(x1 - x0) <= 1e-6 * np.linalg.norm(x0), (w, np.linalg.norm(x1 - x0))


def test_nltva_events_and_stable_amplitudes_match_shooting_at_the_automatic_h(nltva_curves):
    c, sh = nltva_curves
    system = nltva()
    for kind in ("fold", "NS"):
        got, want = _events(c, kind), _events(sh, kind)
        assert got.size == want.size == 2
        np.testing.assert_allclose(got, want, atol=1e-4)
    assert "Neimark-Sacker" in c.attrs["note"]
    assert c.attrs["harmonics_rule"] == "auto" and c.attrs["harmonics"] == c["harmonics"].values.max() >= 5
    stable = np.flatnonzero(c["stable"].values)
    for i in stable[:: max(1, stable.size // 10)]:
        w = float(c["omega"].values[i])
        a = float(frc.amplitude(system, w, x0=c["x0"].values[i]))
        assert abs(c["amplitude"].values[i, 0] - a) <= 1e-4 * a, (w, c["amplitude"].values[i, 0], a)
    # the peak refined along the HB branch is shooting's peak
    p_hb, p_sh = frc.peak(system, c, "x"), frc.peak(system, sh, "x")
    assert p_hb.how == p_sh.how == "refined"
    assert p_hb.amplitude == pytest.approx(p_sh.amplitude, rel=1e-6)
    assert p_hb.omega == pytest.approx(p_sh.omega, abs=1e-4)


def test_hill_multipliers_match_the_monodromy_of_one_shooting_period(nltva_curves):
    c, _ = nltva_curves
    system = nltva()
    index = frc._harmonic_index(system)
    n = c.sizes["point"]
    for i in (3, int(np.argmax(c["amplitude"].values[:, 0])), n // 2, n - 3):
        w = float(c["omega"].values[i])
        x, A = frc._solve_orbit(system, index, w, c["x0"].values[i], 512)
        mon = np.linalg.eigvals(A + np.eye(A.shape[0]))
        hill = c["multiplier_re"].values[i] + 1j * c["multiplier_im"].values[i]
        np.testing.assert_allclose(np.sort_complex(hill), np.sort_complex(mon), atol=1e-5)
        assert bool(c["stable"].values[i]) == bool(np.all(np.abs(mon) < 1))


def test_large_hill_matrices_in_threads_give_the_exponents_of_the_fused_program(monkeypatch):
    # a curve whose Hill matrices are all "large" (HILL_FUSED 0): each accepted point's
    # eigenvalues run in the nesjax-hill threads beside the continuation; the curve, its
    # stability and its events are those of the one-program path
    import threading

    kw = dict(omega=(1.05, 1.25), n_points=40, method="hb", harmonics=5)
    fused = frc.response_curve(nltva(), **kw)
    threads = set()
    hill = hb.HBCurve._hill
    monkeypatch.setattr(hb.HBCurve, "_hill", lambda self, *a: (threads.add(threading.current_thread().name),
                                                                hill(self, *a))[1])  # fmt: skip
    monkeypatch.setattr(hb, "HILL_FUSED", 0)
    beside = frc.response_curve(nltva(), **kw)
    assert any(t.startswith("nesjax-hill") for t in threads), threads
    assert not [t for t in threading.enumerate() if t.name.startswith("nesjax-hill")]  # none left running
    np.testing.assert_allclose(beside["omega"].values, fused["omega"].values, rtol=1e-12)
    for part in ("multiplier_re", "multiplier_im"):
        np.testing.assert_allclose(beside[part].values, fused[part].values, atol=1e-10)
    assert (beside["stable"].values == fused["stable"].values).all() and not beside["stable"].values.all()
    assert list(beside["event_kind"].values) == list(fused["event_kind"].values)
    assert {"NS", "fold"} <= set(fused["event_kind"].values)
    np.testing.assert_allclose(beside["event_omega"].values, fused["event_omega"].values, atol=1e-9)


def test_a_phase_shifts_the_orbit_not_the_curve():
    a = frc.response_curve(nltva(), omega=(0.8, 1.0), n_points=20, method="hb", harmonics=3)
    b = frc.response_curve(nltva(phase=0.7), omega=(0.8, 1.0), n_points=20, method="hb", harmonics=3)
    np.testing.assert_allclose(b["amplitude"].values, a["amplitude"].values, rtol=1e-9)
    np.testing.assert_allclose(b["e_nes"].values, a["e_nes"].values, rtol=1e-9)
    assert np.abs(b["x0"].values - a["x0"].values).max() > 1e-3


def test_the_truncation_estimate_bounds_what_more_harmonics_change():
    system = duffing(force=0.1)
    coarse = frc.response_curve(system, omega=(0.8, 1.6), n_points=40, method="hb", harmonics=1)
    index = frc._harmonic_index(system)
    assert coarse["discretization"].values.max() > 1e-4  # one harmonic is not enough here
    checked = 0
    for i in np.flatnonzero(coarse["stable"].values)[::4]:
        w = float(coarse["omega"].values[i])
        a = float(frc.amplitude(system, w, x0=coarse["x0"].values[i]))
        err = abs(coarse["amplitude"].values[i, 0] - a) / a
        est = float(coarse["discretization"].values[i])
        assert err <= 2.0 * est + 1e-9, (w, err, est)
        checked += 1
    assert checked >= 3
    fine = frc.response_curve(system, omega=(0.8, 1.6), n_points=40, method="hb", n_tol=1e-8)
    assert fine["discretization"].values.max() <= 1e-8
    assert fine.attrs["harmonics"] > 3
    del index


def test_gradient_of_the_hb_peak_matches_central_differences(nltva_curves):
    c, _ = nltva_curves
    for name, x0, make in (("alpha", 0.0042, lambda v: nltva(alpha=v)),
                           ("damping", 0.013, lambda v: nltva(damping=v)),
                           ("mass", 0.05, lambda v: nltva(mass=v))):  # fmt: skip
        f = lambda v, make=make: frc.peak_amplitude(make(v), c, "x")  # noqa: E731
        g = float(jax.grad(f)(x0))
        h = 1e-4 * x0
        fd = (float(f(x0 + h)) - float(f(x0 - h))) / (2 * h)
        assert g == pytest.approx(fd, rel=1e-5), (name, g, fd)


def test_hb_curves_save_and_plot(tmp_path, nltva_curves):
    c, _ = nltva_curves
    path = frc.save_curve(c, tmp_path / "hb.nc")
    import xarray as xr

    back = xr.open_dataset(path)
    np.testing.assert_allclose(back["coefficients"].values, c["coefficients"].values)
    assert back.attrs["method"] == "hb"
    back.close()


@pytest.mark.parametrize("kw, needle", [
    (dict(method="harmonic"), "method must be one of"),
    (dict(method="hb", harmonics=0), "harmonics must be"),
    (dict(method="hb", harmonics=65), "harmonics must be"),
    (dict(method="hb", harmonics="many"), "harmonics must be a count or 'auto'"),
    (dict(method="hb", harmonics=2.5), "harmonics must be"),
    (dict(method="hb", harmonics=True), "harmonics must be"),
    (dict(method="hb", n_tol=0.0), "n_tol"),
    (dict(harmonics=3), "harmonics: for method='hb'"),
])  # fmt: skip
def test_bad_hb_options_are_named_before_any_work(kw, needle):
    with pytest.raises(ValueError, match=needle):
        frc.response_curve(duffing(), omega=(0.5, 2.0), **kw)


def test_the_cli_runs_hb_and_refuses_harmonics_without_it(tmp_path):
    from nesjax.cli import main

    path = tmp_path / "duffing.json"
    nj.save_system(duffing(), path)
    assert main(["frc", "--system", str(path), "--omega", "0.5:2", "--method", "hb", "--harmonics", "3",
                 "--quiet", "--json"]) == 0  # fmt: skip
    assert main(["frc", "--system", str(path), "--omega", "0.5:2", "--harmonics", "3", "--quiet"]) != 0


@pytest.mark.slow
def test_beam_hb_finds_shootings_neimark_sacker_pair_and_flags_unresolved_modes():
    base = nj.Params().to_system()
    system = nj.System(structure=base.structure, nes=base.nes, loads=[nj.Harmonic(amplitude=0.1, omega=5.0, at="x1")])
    c = frc.response_curve(system, omega=(5.0, 30.0), n_points=100, max_points=600, method="hb")
    ns = _events(c, "NS")
    # shooting (benchmarks/results_frc.md): NS 8.7358, 8.7372, 8.7470, 8.7473
    assert ns.size >= 2 and abs(ns[0] - 8.7358) < 1e-3 and abs(ns[-1] - 8.7473) < 1e-3
    # the beam's high modes lie beyond H omega: Hill cannot resolve them, and says so
    assert not c["floquet_resolved"].values.all()


def test_peak_map_gives_the_curves_peaks_resumes_from_its_store_and_draws(tmp_path):
    from nesjax import plots

    axes = {"nes[0].alpha": np.array([0.003, 0.006]), "nes[0].damping": np.array([0.008, 0.013, 0.02])}
    pm = frc.peak_map(nltva(), axes, omega=(0.8, 1.4), harmonics=5, n_points=150, store=tmp_path / "pm",
                      progress=False)  # fmt: skip
    assert pm["peak_amplitude"].dims == ("nes[0].alpha", "nes[0].damping", "output")
    assert (pm["status"].values == 0).all()
    for a in axes["nes[0].alpha"]:
        for d in axes["nes[0].damping"]:
            system = nltva(alpha=float(a), damping=float(d))
            curve = frc.response_curve(system, omega=(0.8, 1.4), n_points=100, method="hb", harmonics=5)
            p = frc.peak(system, curve, "x")
            got = pm.sel({"nes[0].alpha": a, "nes[0].damping": d, "output": "x"})
            assert float(got["peak_amplitude"]) == pytest.approx(p.amplitude, rel=1e-3), (a, d)
            assert float(got["peak_omega"]) == pytest.approx(p.omega, abs=5e-3), (a, d)
    # an independent check of one: shooting's peak
    system = nltva(alpha=0.006, damping=0.013)
    p_sh = frc.peak(system, frc.response_curve(system, omega=(0.8, 1.4), n_points=100), "x")
    got = float(pm["peak_amplitude"].sel({"nes[0].alpha": 0.006, "nes[0].damping": 0.013, "output": "x"}))
    assert got == pytest.approx(p_sh.amplitude, rel=1e-3)
    again = frc.peak_map(nltva(), axes, omega=(0.8, 1.4), harmonics=5, n_points=150, store=tmp_path / "pm",
                         progress=False)  # fmt: skip
    np.testing.assert_array_equal(again["peak_amplitude"].values, pm["peak_amplitude"].values)
    fig = plots.plot_map(pm, tmp_path / "pm.png", output="nes[0]")
    assert fig is not None and (tmp_path / "pm.png").stat().st_size > 1000


def test_peak_map_flags_points_its_harmonics_do_not_resolve():
    from nesjax.peak_map import TRUNCATED

    pm = frc.peak_map(duffing(force=0.1), {"springs[0].alpha": np.array([0.5, 2.0])}, omega=(0.8, 1.8),
                      harmonics=1, n_tol=1e-6, progress=False)  # fmt: skip
    assert np.all(pm["status"].values & TRUNCATED)
    assert np.all(pm["truncation"].values > 1e-6)


@pytest.mark.parametrize("kw, needle", [
    (dict(harmonics="auto"), "takes a count"),
    (dict(omega=(1.4, 0.8)), "omega"),
    (dict(axes={"nes[0].wrong": [1.0]}), "nes\\[0\\].wrong"),
    (dict(n_points=1), "n_points"),
])  # fmt: skip
def test_bad_peak_maps_are_named_before_any_work(kw, needle):
    args = dict(axes={"nes[0].alpha": [0.004]}, omega=(0.8, 1.4), progress=False) | kw
    with pytest.raises(ValueError, match=needle):
        frc.peak_map(nltva(), **args)


@pytest.mark.slow
def test_optimize_peak_lowers_the_nltva_peak_by_a_third_verified_by_shooting():
    start = {"nes[0].alpha": 0.015, "nes[0].damping": 0.005}
    r = nj.optimize(nltva(), design=tuple(start), bounds={"nes[0].alpha": (0.001, 0.02), "nes[0].damping": (0.004, 0.04)},
                    objective="peak", omega=(0.8, 1.4), output="x", starts=np.array([list(start.values())]), steps=10,
                    progress=False)  # fmt: skip
    s0 = nltva().replace(**start)
    p0 = frc.peak(s0, frc.response_curve(s0, omega=(0.8, 1.4), n_points=100), "x")
    p1 = frc.peak(r.params, frc.response_curve(r.params, omega=(0.8, 1.4), n_points=100), "x")
    assert p1.amplitude <= 0.7 * p0.amplitude, (p0, p1)
    assert r.objective == pytest.approx(p1.amplitude, rel=1e-4)  # HB's peak is shooting's
    assert r.history.attrs["objective"] == "peak" and np.isnan(r.e_nes)


def test_optimize_peak_options_are_checked_first():
    with pytest.raises(ValueError, match="omega"):
        nj.optimize(nltva(), design=("nes[0].alpha",), bounds={"nes[0].alpha": (0.001, 0.02)}, objective="peak")
    with pytest.raises(ValueError, match="output must be one of"):
        nj.optimize(nltva(), design=("nes[0].alpha",), bounds={"nes[0].alpha": (0.001, 0.02)}, objective="peak",
                    omega=(0.8, 1.4), output="y")  # fmt: skip
    with pytest.raises(ValueError, match='only with objective="peak"'):
        nj.optimize(nltva(), design=("nes[0].alpha",), bounds={"nes[0].alpha": (0.001, 0.02)}, omega=(0.8, 1.4))


def test_the_cli_writes_a_peak_map_its_csv_and_plot(tmp_path, capsys):
    import json

    from nesjax.cli import main

    path = tmp_path / "nltva.json"
    nj.save_system(nltva(), path)
    argv = ["peak-map", "--system", str(path), "--omega", "0.8:1.4", "--axis", "nes[0].alpha=0.003,0.006",
            "--axis", "nes[0].damping=0.008,0.013", "--out", str(tmp_path / "pm.csv"), "--plot",
            str(tmp_path / "pm.png"), "--json", "--quiet"]  # fmt: skip
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["n_points"] == 4 and summary["harmonics"] == 5
    rows = (tmp_path / "pm.csv").read_text().splitlines()
    assert rows[0].startswith("nes[0].alpha,nes[0].damping,output,peak_amplitude") and len(rows) == 1 + 4 * 2
    assert (tmp_path / "pm.png").stat().st_size > 1000
    assert main(["peak-map", "--system", str(path), "--omega", "0.8:1.4", "--quiet"]) != 0  # no --axis
    assert main(argv[:-4] + ["--plot", str(tmp_path / "pm.txt"), "--quiet"]) != 0  # a bad format, before any work


def test_a_quintic_nes_and_two_elements_match_shooting():
    """A PolynomialNES (degree 5: the AFT samples follow the degree) beside a grounded
    cubic spring, on a two-point chain."""
    system = nj.System(structure=nj.Chain(masses=[1.0, 1.0], stiffnesses=[1.0, 1.0], dampings=[0.02, 0.02]),
                       nes=[nj.PolynomialNES(mass=0.05, k1=0.01, k3=0.05, k5=0.02, damping=0.01, at="x2")],
                       springs=[nj.CubicSpring(alpha=0.3, at="x1")],
                       loads=[nj.Harmonic(amplitude=0.05, omega=0.5, at="x1")])  # fmt: skip
    c = frc.response_curve(system, omega=(0.4, 0.9), n_points=40, method="hb")
    assert hb.degree(system) == 5 and c.attrs["samples_per_period"] > 6 * c.attrs["harmonics"]
    for i in np.linspace(0, c.sizes["point"] - 1, 5).astype(int):
        w = float(c["omega"].values[i])
        for out in ("x1", "nes[0]"):
            a = float(frc.amplitude(system, w, out, x0=c["x0"].values[i]))
            assert c["amplitude"].sel(output=out).values[i] == pytest.approx(a, rel=1e-5), (w, out)


def test_optimize_peak_worst_case_over_forcing_amplitudes_is_the_largest_peak():
    start = np.array([[0.006, 0.013]])
    r = nj.optimize(nltva(), design=("nes[0].alpha", "nes[0].damping"),
                    bounds={"nes[0].alpha": (0.001, 0.02), "nes[0].damping": (0.004, 0.04)}, objective="peak",
                    omega=(0.8, 1.4), amplitudes=[0.06, 0.11], starts=start, steps=1, progress=False)  # fmt: skip
    peaks = r.history["peak"].isel(iteration=0, start=0).values
    assert peaks.shape == (2,) and peaks[1] > peaks[0]
    assert float(r.history["objective"].isel(iteration=0, start=0)) == pytest.approx(peaks.max(), rel=1e-12)
    s = nltva(alpha=0.006, damping=0.013)
    p = frc.peak(s, frc.response_curve(s, omega=(0.8, 1.4), n_points=100, method="hb", harmonics=5), "x")
    assert peaks[1] == pytest.approx(p.amplitude, rel=1e-6)
