"""The Newmark-Newton integrator: physics checks against independent references."""

import json
import pathlib

import numpy as np
import pytest
import scipy.linalg

import nesjax
from nesjax import Params, simulate
from nesjax.engine import DT_MIN, MAX_STEPS, NONFINITE, OK
from nesjax.model import assemble
from nesjax.reference import reference_solution

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_undamped_energy_conserved_to_roundoff():
    """No damping anywhere: after the pulse the stored energy must equal the input
    work exactly with the discrete-gradient form, linear or cubic NES."""
    for alpha in (0.0, 570.0):
        p = Params(c1=0.0, c2=0.0, cs=0.0, alpha=alpha)
        s = simulate(p, t_end=5.0, rtol=0.05)
        assert int(s.status) == OK
        assert float(s.nes_dissipation) == 0.0 and float(s.support_dissipation) == 0.0
        # exact per step: what is left is round-off, a few ulps per step at most
        bound = 4 * np.finfo(float).eps * int(s.n_steps) * float(s.input_work)
        assert abs(float(s.stored_energy) - float(s.input_work)) <= bound
        # and the energy does not drift while the beam rings freely
        e = np.asarray(simulate(p, t_end=5.0, dt=1e-3, n_samples=11).samples.stored_energy)[2:]
        assert np.ptp(e) <= 1e-5 * e.mean()  # samples are interpolated inside steps


def _exact_linear(p: Params, t_out, n_modes=7):
    """Exact response of the linear system (alpha = 0): particular solution of the
    sine load plus the matrix exponential for the homogeneous part, then free decay."""
    m = assemble(p, n_modes)
    M, K, C, s = map(np.asarray, (m.M, m.K, m.C, m.s))
    C = C + p.cs * np.outer(s, s)
    n = M.shape[0]
    Minv = np.linalg.inv(M)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-Minv @ K, -Minv @ C]])
    g = np.concatenate([np.zeros(n), Minv @ (p.A1 * np.asarray(m.b1) + p.A2 * np.asarray(m.b2))])
    w = 2 * np.pi / p.T1
    c2 = -w * np.linalg.solve(A @ A + w**2 * np.eye(2 * n), g)
    c1 = A @ c2 / w
    yp = lambda t: c1 * np.sin(w * t) + c2 * np.cos(w * t)  # noqa: E731
    tp = 0.5 * p.T1
    y_end = yp(tp) + scipy.linalg.expm(A * tp) @ (np.zeros(2 * n) - yp(0.0))
    return np.array([scipy.linalg.expm(A * (t - tp)) @ y_end for t in t_out])


@pytest.mark.slow
def test_linear_case_matches_exact_modal_solution():
    p = Params(alpha=0.0)
    sol = simulate(p, t_end=4.0, rtol=1e-5, n_samples=9)
    t = np.asarray(sol.samples.t)[1:]
    y = _exact_linear(p, t)
    q = np.asarray(sol.samples.q)[1:]
    # the exact solution is in the paper's order [theta, w_r, w_s, eta..]; the
    # system's is [theta, w_r, eta.., w_s]
    order = [0, 1, *range(3, 10), 2]
    y = y[:, order + [10 + i for i in order]]
    scale = np.max(np.abs(y[:, :10]))
    assert np.max(np.abs(q - y[:, :10])) <= 1e-6 * scale
    # fixed-step plain Newmark converges to it at second order
    errs = []
    dts = [1e-3, 5e-4, 2.5e-4]  # asymptotic range: omega_max dt < 0.6
    for dt in dts:
        s = simulate(p, t_end=4.0, dt=dt, scheme="newmark", n_samples=9)
        errs.append(np.max(np.abs(np.asarray(s.samples.q)[1:] - y[:, :10])))  # (same order as above)
    slope = np.polyfit(np.log(dts), np.log(errs), 1)[0]
    assert 1.8 < slope < 2.2


@pytest.mark.parametrize("scheme, dts, order", [("newmark", [1e-3, 5e-4, 2.5e-4], 2), ("yoshida4", [2e-3, 1e-3, 5e-4], 4)])
@pytest.mark.slow
def test_fixed_step_convergence_order(scheme, dts, order):
    """Regress log error on log dt (as diffrax's order tests do) on the nonlinear
    system; the pulse end t = 0.035 is not on the grid, so the slope also shows the
    kink is a step boundary (straddling it would cap the order at 1-2)."""
    p = Params()
    ref = float(simulate(p, t_end=1.0, dt=2.5e-5).input_work)
    errs = [abs(float(simulate(p, t_end=1.0, dt=dt, scheme=scheme).input_work) - ref) for dt in dts]
    slope = np.polyfit(np.log(dts), np.log(errs), 1)[0]
    assert order - 0.3 < slope < order + 0.5, (errs, slope)


REFERENCE_POINTS = [
    ("paper", Params()),
    ("alpha 800 xs 0.25", Params(alpha=800.0, xs=0.25)),
    ("soft supports, T1 != T2", Params(k1=40.0, k2=60.0, A1=20.0, A2=30.0, T1=0.15, T2=0.1, alpha=300.0, xs=0.1)),
]


@pytest.mark.parametrize("name, p", REFERENCE_POINTS, ids=[n for n, _ in REFERENCE_POINTS])
@pytest.mark.slow
def test_e_nes_against_scipy_reference(name, p):
    ref = reference_solution(p, t_end=20.0, rtol=1e-10, atol=1e-13)
    default = simulate(p)
    assert int(default.status) == OK
    assert abs(float(default.e_nes) - ref["e_nes"]) <= 1e-3
    tight = simulate(p, rtol=1e-5)
    assert abs(float(tight.e_nes) - ref["e_nes"]) <= 1e-5
    assert float(tight.input_work) == pytest.approx(ref["input_work"], rel=1e-6)
    # the bracket holds the limit's lower bound and is consistent
    assert float(default.e_nes) <= float(default.e_nes_upper) <= 1.0


def test_energy_balance_closes():
    p = Params()
    dg = simulate(p)
    assert abs(float(dg.energy_residual)) <= 1e-9 * float(dg.input_work)
    res = [abs(float(simulate(p, dt=dt, scheme="newmark", cubic="textbook").energy_residual)) for dt in (1e-3, 5e-4, 2.5e-4)]
    ratios = np.array(res[:-1]) / np.array(res[1:])
    assert np.all((ratios > 3.0) & (ratios < 5.0)), res  # O(dt^2)
    assert res[0] > 1e-6 * float(dg.input_work)  # the textbook form does not close it


@pytest.mark.slow
def test_samples_are_consistent():
    p = Params()
    sol = simulate(p, n_samples=2001)
    s = sol.samples
    t = np.asarray(s.t)
    assert t.shape == (2001,) and t[0] == 0.0 and t[-1] == 20.0
    for name in ("q", "v", "delta", "w_left", "w_s", "stored_energy", "D"):
        assert np.all(np.isfinite(np.asarray(getattr(s, name)))), name
    assert np.all(np.asarray(s.q)[0] == 0.0)  # starts from rest
    D = np.asarray(s.D)
    assert np.all((D >= 0) & (D <= 1 + 1e-12))
    # the last sample is the final state: same energies as the solution
    assert float(s.input_work[-1]) == pytest.approx(float(sol.input_work), rel=1e-12)
    assert float(s.stored_energy[-1]) == pytest.approx(float(sol.stored_energy), rel=1e-10)
    # derived series agree with q
    q = np.asarray(s.q)
    np.testing.assert_allclose(np.asarray(s.delta), q @ np.asarray(p.to_system().nes_direction(0)), atol=1e-14)
    np.testing.assert_allclose(np.asarray(s.w_attach), np.asarray(s.w_left), atol=1e-14)  # NES at x = -1/2
    # sampling does not change the run (same steps; the two programs fuse differently,
    # so agreement is to rounding, not bitwise)
    plain = simulate(p)
    assert int(sol.n_steps) == int(plain.n_steps)
    assert float(sol.e_nes) == pytest.approx(float(plain.e_nes), rel=1e-12)


def test_max_steps_reported_not_hanging():
    s = simulate(Params(), max_steps=100)
    assert int(s.status) & MAX_STEPS and int(s.n_steps) + int(s.n_rejected) == 100
    with pytest.raises(RuntimeError, match="max_steps"):
        s.raise_if_failed()


def test_dt_min_reported():
    s = simulate(Params(), rtol=1e-12, dt_min=1e-4, dt_max=1e-3)
    assert int(s.status) & DT_MIN


def test_nan_parameters_error_or_status():
    with pytest.raises(ValueError, match="alpha"):
        Params(alpha=float("nan"))
    # Inside a transformation values are not checked: a NaN lane reports NONFINITE.
    import jax
    import jax.numpy as jnp

    run = jax.jit(jax.vmap(lambda a: simulate(Params().replace(alpha=a), t_end=1.0)))
    out = run(jnp.array([570.0, jnp.nan]))
    status = np.asarray(out.status)
    assert status[0] == OK and status[1] & NONFINITE
    assert np.isfinite(float(out.e_nes[0]))


def test_vmapped_lane_equals_single_run():
    alphas = np.array([300.0, 900.0])
    batch = simulate(Params(alpha=alphas), t_end=3.0, lockstep=False)
    for i, a in enumerate(alphas):
        single = simulate(Params(alpha=float(a)), t_end=3.0)
        assert float(batch.e_nes[i]) == pytest.approx(float(single.e_nes), rel=1e-12)
        assert int(batch.n_steps[i]) == int(single.n_steps)


@pytest.mark.parametrize(
    "kwargs, needle",
    [
        ({"t_end": 0.0}, "t_end"), ({"t_end": -1.0}, "t_end"), ({"rtol": 0.0}, "rtol"),
        ({"rtol": -1e-3}, "rtol"), ({"dt": 0.0}, "dt"), ({"n_modes": 0}, "n_modes"),
        ({"max_steps": 0}, "max_steps"), ({"scheme": "rk4"}, "scheme"), ({"cubic": "x"}, "cubic"),
        ({"n_samples": 1}, "n_samples"), ({"n_samples": 10, "save_every": 0.1}, "n_samples"),
        ({"rtol": float("nan")}, "rtol"), ({"dt_min": 1.0, "dt_max": 0.1}, "dt_min"),
    ],
)
def test_argument_validation(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        simulate(Params(), **kwargs)


@pytest.mark.slow
def test_free_free_beam_without_supports_runs_its_rigid_motions_exactly():
    """k = c = 0: the rigid rotation and translation are free (a defective generator
    before they are split off). The run matches DOP853 on the same equations, and
    its energy balance still closes to round-off. (Simulating this used to be refused.)"""
    p = Params(k1=0.0, k2=0.0, c1=0.0, c2=0.0, A2=30.0)
    sol = simulate(p, t_end=3.0, rtol=1e-6)
    ref = reference_solution(p, t_end=3.0, rtol=1e-11, atol=1e-13)
    assert int(sol.status) == OK
    assert float(sol.e_nes) == pytest.approx(ref["e_nes"], abs=1e-5)
    assert float(sol.input_work) == pytest.approx(ref["input_work"], rel=1e-6)
    assert abs(float(sol.energy_residual)) <= 1e-11 * float(sol.input_work)


@pytest.mark.slow
def test_save_every_and_saving(tmp_path):
    from nesjax.io import save_samples

    p = Params()
    sol = simulate(p, t_end=2.0, save_every=0.01)
    assert np.asarray(sol.samples.t).shape == (201,)
    for name in ("out.nc", "out.npz"):
        path = save_samples(sol, p, tmp_path / name)
        assert path.stat().st_size > 1000
    import xarray as xr

    ds = xr.open_dataset(tmp_path / "out.nc", engine="scipy")
    np.testing.assert_allclose(ds["D"].values, np.asarray(sol.samples.D))
    assert ds.attrs["param_alpha"] == 570.0


def test_summary_and_describe():
    s = simulate(Params(), t_end=1.0)
    d = s.summary()
    assert d["status_text"] == "ok" and set(d) >= {"e_nes", "input_work", "n_steps", "n_rejected"}
    assert nesjax.describe_status(MAX_STEPS | NONFINITE) == "max_steps reached, non-finite state"


@pytest.mark.slow
def test_defaults_through_the_rough_region_of_the_lo_nes_impulse_sweep():
    """LO + NES (m 1, k 1, c 0.002; NES 0.05, alpha 1, damping 0.01), impulse 1.9 .. 2.1,
    t_end 300: E_NES is rough in the impulse there (the response changes branch) and
    a run at the default rtol was off by up to 4e-3 with status 0. At the defaults
    (estimate, refinement) every run is within 1e-3 of DOP853 or flagged, and most
    are within 1e-3. The references (``benchmarks/make_reference.py rough``) are at
    rtol 1e-12 and 1e-11; where the two differ by more than 1e-4 the reference cannot
    vouch and the point is left out. One of them is recomputed here, so the stored
    file cannot drift from the model it stands for."""
    data = sorted(json.loads((ROOT / "benchmarks" / "reference_rough_region.json").read_text()).values(),
                  key=lambda e: e["impulse"])  # fmt: skip
    impulses = np.array([e["impulse"] for e in data])
    np.testing.assert_allclose(impulses, np.linspace(1.9, 2.1, 9), atol=1e-12)
    system = nesjax.System(structure=nesjax.Oscillator(mass=1.0, stiffness=1.0, damping=0.002),
                           nes=[nesjax.NES(mass=0.05, alpha=1.0, damping=0.01, at="x")],
                           loads=[nesjax.Impulse(impulse=impulses, at="x")])  # fmt: skip
    spot = nesjax.System(structure=system.structure, nes=system.nes, loads=[nesjax.Impulse(impulse=2.0, at="x")])
    stored = next(e for e in data if e["impulse"] == 2.0)["e_nes"]["1e-11"]
    assert abs(reference_solution(spot, t_end=300.0, rtol=1e-11)["e_nes"] - stored) <= 1e-8
    sol = simulate(system, t_end=300.0)
    ok, off, flagged = 0, [], 0
    for i, entry in enumerate(data):
        ref = entry["e_nes"]["1e-12"]
        if abs(ref - entry["e_nes"]["1e-11"]) > 1e-4:
            continue
        err = abs(float(sol.e_nes[i]) - ref)
        is_flagged = int(sol.status[i]) != OK
        flagged += is_flagged
        if err > 1e-3 and not is_flagged:
            off.append((float(impulses[i]), err, float(sol.error_estimate[i])))
        ok += err <= 1e-3 and not is_flagged
    assert not off, off
    assert ok >= 6, (ok, flagged)
    assert np.count_nonzero(np.asarray(sol.refinements)) >= 1  # the region needed refinement
