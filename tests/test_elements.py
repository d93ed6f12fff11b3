"""The ``Element`` interface: one force law per element, used by the step, the
controller, the tangents, the energies and the reference; proven by the polynomial
NES (linear + cubic + quintic; a negative linear term is the bistable NES), which is
added through the interface alone and checked against scipy's DOP853."""

import numpy as np
import pytest
from numpy.polynomial import Polynomial

import nesjax as nj
from nesjax.design import e_nes_and_grad
from nesjax.physics.elements import DISCRETE_GRADIENT, TEXTBOOK
from nesjax.reference import reference_solution

BISTABLE = nj.PolynomialNES(mass=0.05, k1=-0.02, k3=1.0, k5=0.5, damping=0.01, at="x")
QUINTIC = nj.PolynomialNES(mass=0.05, k1=0.0, k3=0.0, k5=3.0, damping=0.01, at="x")


def _lo(nes, impulse=1.0):
    return nj.System(nj.Oscillator(), nes=[nes], loads=[nj.Impulse(impulse=impulse, at="x")])


def _law(element) -> Polynomial:
    """The element's force law as a NumPy polynomial, from its fields (not its methods)."""
    c = np.zeros(6)
    if isinstance(element, nj.PolynomialNES):
        c[1], c[3], c[5] = element.k1, element.k3, element.k5
    elif isinstance(element, nj.NES):
        c[1], c[3] = element.linear_stiffness, element.alpha
    else:
        c[3] = element.alpha
    return Polynomial(c)


@pytest.mark.parametrize("element", [BISTABLE, QUINTIC, nj.NES(alpha=3.0, linear_stiffness=0.4),
                                     nj.CubicSpring(alpha=2.0)], ids=["bistable", "quintic", "nes", "spring"])
def test_law_energy_and_step_average_against_numpy_polynomials(element):
    """force, stiffness and potential are f, f' and the integral of f; the discrete
    gradient average is (V(d1) - V(d0)) / (d1 - d0) and the textbook one the mean of
    the end forces; their derivatives match central differences."""
    f = _law(element)
    V = f.integ()
    rng = np.random.default_rng(0)
    d0, d1 = rng.uniform(-1.5, 1.5, 20), rng.uniform(-1.5, 1.5, 20)
    np.testing.assert_allclose(element.force(d0), f(d0), rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(element.stiffness(d0), f.deriv()(d0), rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(element.potential(d0), V(d0), rtol=1e-13, atol=1e-13)
    lin = f.coef[1]
    np.testing.assert_allclose(element.nonlinear_force(d0), f(d0) - lin * d0, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(element.nonlinear_potential(d0), V(d0) - 0.5 * lin * d0**2, rtol=1e-13, atol=1e-13)
    assert element.linear_coefficient() == lin
    fbar, g1, g0 = element.mean_force(d0, d1, DISCRETE_GRADIENT)
    np.testing.assert_allclose(fbar, (V(d1) - V(d0)) / (d1 - d0), rtol=1e-10, atol=1e-12)
    tb, t1, t0 = element.mean_force(d0, d1, TEXTBOOK)
    np.testing.assert_allclose(tb, 0.5 * (f(d0) + f(d1)), rtol=1e-13, atol=1e-13)
    h = 1e-6
    for form, (_, a1, a0) in ((DISCRETE_GRADIENT, (fbar, g1, g0)), (TEXTBOOK, (tb, t1, t0))):
        fd1 = (element.mean_force(d0, d1 + h, form)[0] - element.mean_force(d0, d1 - h, form)[0]) / (2 * h)
        fd0 = (element.mean_force(d0 + h, d1, form)[0] - element.mean_force(d0 - h, d1, form)[0]) / (2 * h)
        np.testing.assert_allclose(a1, fd1, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(a0, fd0, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("nes", [BISTABLE, QUINTIC], ids=["bistable", "quintic"])
def test_polynomial_nes_matches_the_scipy_reference(nes):
    """One tight run (rtol 1e-7) within 1e-8 of DOP853 at rtol 1e-12 (checked against a
    second tolerance); the defaults within 1e-3 or flagged; the energy balance of the
    discrete-gradient step closes to round-off."""
    system = _lo(nes)
    ref = reference_solution(system, t_end=60.0, rtol=1e-12)["e_nes"]
    assert abs(ref - reference_solution(system, t_end=60.0, rtol=1e-11)["e_nes"]) < 1e-9
    tight = nj.simulate(system, t_end=60.0, estimate=False, rtol=1e-7)
    assert int(tight.status) == 0
    assert abs(float(tight.e_nes) - ref) < 1e-8
    assert abs(float(tight.energy_residual)) < 1e-10 * float(tight.input_work)
    default = nj.simulate(system, t_end=60.0)
    assert abs(float(default.e_nes) - ref) < 1e-3 or int(default.status) & nj.engine.INACCURATE


def test_bistable_nes_crosses_its_barrier():
    """The impulse's energy (0.5) is far above the barrier k1^2 / (4 k3) = 1e-4: the
    stretch visits both wells (its sign changes), as in the reference."""
    system = _lo(BISTABLE)
    sol = nj.simulate(system, t_end=60.0, estimate=False, rtol=1e-7, n_samples=601)
    delta = np.asarray(sol.samples.delta).reshape(-1)
    assert delta.max() > np.sqrt(0.02) and delta.min() < -np.sqrt(0.02)
    t = np.asarray(sol.samples.t).reshape(-1)
    ref = reference_solution(system, t_end=60.0, rtol=1e-12, t_eval=t)
    q = ref["y"][:, : system.n_dof]
    at = np.searchsorted(t, ref["t"])
    assert len(at) >= 590 and np.allclose(t[at], ref["t"])
    np.testing.assert_allclose(delta[at], q[:, 0] - q[:, 1], atol=1e-5)


def test_cubic_polynomial_nes_is_the_nes_bit_for_bit():
    a = nj.simulate(_lo(nj.NES(mass=0.05, alpha=1.0, damping=0.01, at="x")), t_end=30.0)
    b = nj.simulate(_lo(nj.PolynomialNES(mass=0.05, k3=1.0, damping=0.01, at="x")), t_end=30.0)
    assert float(a.e_nes) == float(b.e_nes) and int(a.n_steps) == int(b.n_steps)


def test_polynomial_coefficient_gradients_match_finite_differences():
    """Fixed steps (a smooth map of the parameters): forward tangents through the loop
    against central differences."""
    system = _lo(BISTABLE)
    wrt = ("nes[0].k1", "nes[0].k3", "nes[0].k5")
    _, grads = e_nes_and_grad(system, wrt=wrt, t_end=30.0, dt=0.01)
    for name in wrt:
        base = float(getattr(BISTABLE, name.split(".")[1]))
        h = 1e-5
        f = [float(nj.simulate(system.replace(**{name: base + s * h}), t_end=30.0, estimate=False, dt=0.01).e_nes)
             for s in (1, -1)]  # fmt: skip
        assert float(grads[name]) == pytest.approx((f[0] - f[1]) / (2 * h), rel=1e-5)


def test_gradient_along_a_zero_optional_term_is_not_dropped():
    """A linear spring of zero stiffness is left out of the step, unless it is
    differentiated: dE_NES/d(linear_stiffness) at 0 against a one-sided second-order
    difference (the stiffness cannot be negative)."""
    system = _lo(nj.NES(mass=0.05, alpha=1.0, damping=0.01, at="x"))
    _, grads = e_nes_and_grad(system, wrt=("nes[0].linear_stiffness",), t_end=30.0, dt=0.01)
    h = 1e-5
    f = [float(nj.simulate(system.replace(**{"nes[0].linear_stiffness": k * h}), t_end=30.0, estimate=False,
                           dt=0.01).e_nes) for k in (0, 1, 2)]  # fmt: skip
    fd = (-3 * f[0] + 4 * f[1] - f[2]) / (2 * h)
    assert abs(fd) > 0.1
    assert float(grads["nes[0].linear_stiffness"]) == pytest.approx(fd, rel=1e-4)


def test_map_over_a_polynomial_coefficient_equals_single_runs():
    k1 = np.array([-0.04, 0.0, 0.04])
    ds = nj.efficiency_map(_lo(BISTABLE), {"nes[0].k1": k1}, t_end=20.0, progress=False, refine=0)
    for i, v in enumerate(k1):
        one = nj.simulate(_lo(BISTABLE).replace(**{"nes[0].k1": v}), t_end=20.0, estimate=False)
        assert float(ds.e_nes.values[i]) == pytest.approx(float(one.e_nes), abs=1e-3)


@pytest.mark.parametrize("kwargs, needle", [
    (dict(k5=-1.0), "k5 must be >= 0"),
    (dict(k1=-1.0, k3=0.0), "unbounded below"),
    (dict(k3=-1.0), "unbounded below"),
    (dict(mass=0.0), "mass must be > 0"),
    (dict(damping=-0.1), "damping must be >= 0"),
    (dict(k1=float("nan")), "k1 must be finite"),
], ids=["k5", "k1", "k3", "mass", "damping", "nan"])  # fmt: skip
def test_polynomial_nes_bad_input_is_named(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        nj.PolynomialNES(**kwargs)


def test_absorbers_and_grounded_elements_go_in_their_own_lists():
    with pytest.raises(ValueError, match=r"springs\[0\] must be a grounded element"):
        nj.System(nj.Oscillator(), springs=[BISTABLE])
    with pytest.raises(ValueError, match=r"nes\[0\] must be an absorber"):
        nj.System(nj.Oscillator(), nes=[nj.CubicSpring(at="x")])


def test_polynomial_nes_round_trips_through_a_system_file(tmp_path):
    system = _lo(BISTABLE)
    back = nj.load_system(nj.save_system(system, tmp_path / "bistable.json"))
    assert back.to_dict() == system.to_dict()
    assert isinstance(back.nes[0], nj.PolynomialNES)
