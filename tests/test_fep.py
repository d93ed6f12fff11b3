"""Frequency-energy plots: backbones against closed forms, orbits against DOP853,
monodromy matrices against finite differences."""

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.special

import nesjax as nj
from nesjax import fep
from nesjax.reference import reference_solution

DUFFING = nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.0),
                    springs=[nj.CubicSpring(alpha=1.0, at="x")])  # fmt: skip
TWO_DOF = nj.System(structure=nj.MatrixStructure(np.eye(2), np.zeros((2, 2)), np.array([[2.0, -1.0], [-1.0, 2.0]]),
                                                 points={"x1": [1.0, 0.0], "x2": [0.0, 1.0]}),
                    springs=[nj.CubicSpring(alpha=0.5, at="x1")])  # fmt: skip


@pytest.fixture(scope="module")
def duffing_branch():
    return fep.backbone(DUFFING, mode=1, energy=(1e-3, 10.0), n_points=60)


def test_duffing_frequency_matches_the_elliptic_integral_along_the_branch(duffing_branch):
    """x'' + x + x^3 = 0 with amplitude A: omega = pi sqrt(1 + A^2) / (2 K(m)),
    m = A^2 / (2 (1 + A^2)), energy E = A^2 / 2 + A^4 / 4."""
    b = duffing_branch
    assert b.attrs["reached"] == 1 and b.point.size >= 30
    e, w = b["energy"].values, b["frequency"].values
    a2 = -1.0 + np.sqrt(1.0 + 4.0 * e)
    exact = np.pi * np.sqrt(1.0 + a2) / (2.0 * scipy.special.ellipk(a2 / (2.0 * (1.0 + a2))))
    assert np.max(np.abs(w / exact - 1.0)) <= 1e-6
    assert np.all(np.diff(w) > 0)  # hardening
    assert w[-1] > 1.5  # the branch spans a real range, not the linear limit only


@pytest.mark.slow
def test_each_branch_starts_at_the_linear_frequency():
    low = fep.backbone(DUFFING, mode=1, energy=(1e-8, 1e-7), n_points=3)
    assert low["frequency"].values[0] == pytest.approx(1.0, rel=1e-6)
    paper = nj.Params().to_system()
    for mode in (1, 2):
        b = fep.backbone(paper, mode=mode, energy=(1e-7, 2e-7), n_points=3)
        assert b["frequency"].values[0] == pytest.approx(fep.frequencies(paper)[mode - 1], rel=1e-6)


@pytest.mark.slow
def test_two_dof_backbones_start_at_1_and_sqrt3_harden_and_pass_the_3_to_1_tongue():
    """x1'' + (2 x1 - x2) + 0.5 x1^3 = 0, x2'' + (2 x2 - x1) = 0. The in-phase branch
    runs into the 3:1 internal resonance with the out-of-phase mode (3 x 1.405 = its
    frequency there): the branch folds back in energy (a tongue) and comes out again;
    the continuation must get past it to the top energy."""
    for mode, omega in ((1, 1.0), (2, np.sqrt(3.0))):  # the low-energy limits
        low = fep.backbone(TWO_DOF, mode=mode, energy=(1e-8, 1e-7), n_points=3)
        assert low["frequency"].values[0] == pytest.approx(omega, rel=1e-6)
    first = fep.backbone(TWO_DOF, mode=1, energy=(1e-4, 1e4), n_points=120)
    second = fep.backbone(TWO_DOF, mode=2, energy=(1e-4, 1e2), n_points=40)
    for b in (first, second):  # hardening
        assert b["frequency"].values[-1] > b["frequency"].values[0] * 1.3
    e = first["energy"].values
    folds = np.flatnonzero(np.diff(np.sign(np.diff(np.log(e)))) != 0)
    assert folds.size >= 2  # into the tongue and out of it
    assert first.attrs["reached"] == 1 and e[-1] >= 1e4


@pytest.mark.parametrize("system, mode, energy", [(DUFFING, 1, (0.1, 2.0)), (TWO_DOF, 1, (0.1, 5.0)),
                                                  (TWO_DOF, 2, (0.1, 5.0))])  # fmt: skip
@pytest.mark.slow
def test_every_orbit_closes_under_dop853_and_keeps_its_energy(system, mode, energy):
    b = fep.backbone(system, mode=mode, energy=energy, n_points=6)
    cons = system.undamped()
    for i in range(b.point.size):
        q0, v0, T = b["q0"].values[i], b["v0"].values[i], float(b["period"].values[i])
        run = nj.System(structure=cons.structure, nes=cons.nes, springs=cons.springs,
                        loads=[nj.InitialConditions(displacement=q0, velocity=v0)])  # fmt: skip
        ts = np.linspace(0.0, T, 9)
        ref = reference_solution(run, t_end=T, rtol=1e-11, atol=1e-14, t_eval=ts)
        n = cons.n_dof
        x0, x1 = np.concatenate([q0, v0]), ref["y"][-1, : 2 * n]
        assert np.linalg.norm(x1 - x0) <= 1e-7 * np.linalg.norm(x0), i
        c = fep.conservative(cons)
        e = [float(fep.energy(c, jnp.asarray(y[:n]), jnp.asarray(y[n : 2 * n]))) for y in ref["y"]]
        assert np.ptp(e) <= 1e-9 * np.mean(e)
        assert np.mean(e) == pytest.approx(float(b["energy"].values[i]), rel=1e-9)


@pytest.mark.slow
def test_autodiff_monodromy_equals_finite_differences_and_multipliers_pair_up():
    b = fep.backbone(TWO_DOF, mode=1, energy=(0.5, 1.0), n_points=3)
    c = fep.conservative(TWO_DOF)
    q0, v0, T = b["q0"].values[-1], b["v0"].values[-1], float(b["period"].values[-1])
    n_steps = int(b["steps_per_period"].values[-1])
    x0 = np.concatenate([q0, v0])
    n = c.n_dof

    def phi(x):
        q, v = fep._flow_jit(c, jnp.asarray(x[:n]), jnp.asarray(x[n:]), T, n_steps)
        return np.concatenate([np.asarray(q), np.asarray(v)])

    import jax

    auto = np.asarray(jax.jacfwd(lambda x: jnp.concatenate(fep.flow(c, x[:n], x[n:], T, n_steps)))(jnp.asarray(x0)))
    h = 1e-6
    fd = np.column_stack([(phi(x0 + h * e) - phi(x0 - h * e)) / (2 * h) for e in np.eye(2 * n)])
    assert np.max(np.abs(auto - fd)) <= 1e-6 * max(1.0, np.max(np.abs(auto)))
    mult = np.linalg.eigvals(auto)
    # conservative (symplectic): the multipliers come in reciprocal pairs, two at 1
    # every multiplier's reciprocal is a multiplier too
    gap = np.abs(mult[:, None] - (1.0 / mult)[None, :]).min(axis=0)
    assert np.all(gap <= 1e-6 * np.maximum(1.0, np.abs(1.0 / mult))), gap
    assert np.sum(np.abs(mult - 1.0) < 1e-4) == 2
    # the Dataset's multipliers are those of this matrix
    np.testing.assert_allclose(np.sort(b["multiplier_abs"].values[-1]), np.sort(np.abs(mult)), rtol=1e-6)


@pytest.mark.parametrize("kwargs, needle", [
    (dict(energy=(10.0, 1.0)), "reversed"), (dict(energy=(0.0, 1.0)), "positive"),
    (dict(energy=(-1.0, 1.0)), "positive"), (dict(mode=3), "mode"), (dict(mode=0), "mode"),
])  # fmt: skip
def test_bad_input(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        fep.backbone(TWO_DOF, **{"mode": 1, "energy": (0.1, 1.0), **kwargs})


def test_a_system_without_nonlinear_elements_is_refused():
    with pytest.raises(ValueError, match="no nonlinear element"):
        fep.backbone(nj.System(structure=nj.Oscillator()), mode=1, energy=(0.1, 1.0))


def test_damping_and_loads_are_dropped():
    damped = nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.3),
                       springs=[nj.CubicSpring(alpha=1.0, at="x")], loads=[nj.Impulse(impulse=1.0, at="x")])  # fmt: skip
    a = fep.backbone(damped, mode=1, energy=(0.1, 0.2), n_points=3)
    b = fep.backbone(DUFFING, mode=1, energy=(0.1, 0.2), n_points=3)
    np.testing.assert_allclose(a["frequency"].values, b["frequency"].values, rtol=1e-12)


def test_fep_is_reachable_after_a_plain_import():
    import subprocess
    import sys

    code = "import nesjax as nj; assert callable(nj.fep.backbone); print('ok')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-500:]
