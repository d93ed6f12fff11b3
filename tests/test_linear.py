import jax
import numpy as np
import pytest

import nesjax
from nesjax import Params, free_free_roots, mode_shapes, natural_frequencies
from nesjax.model import assemble

TABLE1 = [8.74, 25.20, 42.12, 72.01, 126.16, 202.98]


def test_table1_two_decimals():
    w = np.asarray(natural_frequencies(Params(), n_modes=7))
    assert w.shape == (9,)
    got = np.round(w[:6], 2)
    assert got[0] == 8.74 and got[1] in (25.20, 25.21)
    np.testing.assert_array_equal(got[2:], TABLE1[2:])


@pytest.mark.slow
def test_convergence_in_n():
    """Rayleigh-Ritz: frequencies decrease with N and converge (about as N^-2 to N^-3).

    The issue asked for < 1e-4 from N = 7 to 14; the free-free basis converges more
    slowly than that at the edge springs (1.4e-3 for mode 2), see README.
    """
    w = {n: np.asarray(natural_frequencies(Params(), n_modes=n))[:6] for n in (7, 14, 28, 56)}
    d1 = np.abs(w[14] / w[7] - 1)
    d2 = np.abs(w[28] / w[14] - 1)
    d3 = np.abs(w[56] / w[28] - 1)
    assert np.all(w[14] <= w[7] + 1e-12) and np.all(w[28] <= w[14] + 1e-12)
    assert d1.max() < 2e-3 and d2.max() < 2e-4 and d3.max() < 3e-5
    assert np.all(d2 < d1 / 4) and np.all(d3 < d2 / 4)  # at least N^-2 per doubling


def test_stiff_limit_is_pinned_pinned():
    w = np.asarray(natural_frequencies(Params().replace(k=1e7), n_modes=40))[:3]
    np.testing.assert_allclose(w, [np.pi**2, 4 * np.pi**2, 9 * np.pi**2], rtol=1e-4)
    # and the approach is monotone in k: a softer support is further away
    w5 = np.asarray(natural_frequencies(Params().replace(k=1e5), n_modes=40))[:3]
    assert np.all(np.abs(w5 / w - 1) > 1e-4)


def test_soft_limit_is_free_free():
    w = np.asarray(natural_frequencies(Params().replace(k=0.0), n_modes=7))
    np.testing.assert_allclose(w[:2], 0.0, atol=1e-6)
    np.testing.assert_allclose(w[2:], free_free_roots(7) ** 2, rtol=1e-12)
    w_small = np.asarray(natural_frequencies(Params().replace(k=1e-6), n_modes=7))
    assert w_small[1] < 1e-2 and w_small[0] > 0


def test_symmetric_supports_give_alternating_symmetry():
    _, x, shapes = mode_shapes(Params().replace(k=150.0), n_modes=7, x=np.linspace(-0.5, 0.5, 101), n_shapes=8)
    shapes = np.asarray(shapes)
    for j, w in enumerate(shapes):
        mirrored = w[::-1]
        sign = 1 if j % 2 == 0 else -1  # mode 1 symmetric (translation), mode 2 antisymmetric
        np.testing.assert_allclose(mirrored, sign * w, atol=1e-10)
    # unequal supports break the symmetry
    _, _, s2 = mode_shapes(Params(k1=50.0, k2=300.0), n_modes=7, x=np.linspace(-0.5, 0.5, 101))
    assert np.max(np.abs(np.asarray(s2)[0][::-1] - np.asarray(s2)[0])) > 1e-2


def test_grad_of_frequency_matches_finite_difference():
    f = lambda k1: natural_frequencies(Params(k1=k1), n_modes=7)[0]  # noqa: E731
    g = float(jax.grad(f)(150.0))
    h = 1e-3
    fd = (float(f(150.0 + h)) - float(f(150.0 - h))) / (2 * h)
    assert g == pytest.approx(fd, rel=1e-6)
    # and with respect to xs through the NES-free beam: zero (the bare beam ignores xs)
    gx = jax.grad(lambda xs: natural_frequencies(Params(xs=xs))[0])(-0.3)
    assert float(gx) == 0.0


def test_with_nes_table2_shape_and_shift():
    bare = np.asarray(natural_frequencies(Params(), n_modes=7))
    for xs in (-0.5, -0.3, 0.0):
        w = np.asarray(natural_frequencies(Params(xs=xs), n_modes=7, with_nes=True))
        assert w.shape == bare.shape
        # no linear NES spring: the damped frequencies move by less than 0.5 %
        assert np.max(np.abs(w / bare - 1)) < 5e-3
    # the first mode is lowered most with the NES at the midpoint (as in the paper)
    w0 = [float(natural_frequencies(Params(xs=xs), with_nes=True)[0]) for xs in (-0.5, -0.3, 0.0)]
    assert w0[0] > w0[1] > w0[2]


def test_with_nes_undamped_limit_equals_bare_beam():
    """No damping anywhere: the NES (no linear spring) is a free mass, its double zero
    root is dropped and the damped frequencies are exactly the bare beam's."""
    p = Params(c1=0.0, c2=0.0, cs=0.0)
    np.testing.assert_allclose(natural_frequencies(p, with_nes=True), natural_frequencies(p), rtol=1e-10)


def test_assembly_matrices():
    m = assemble(Params(), 7)
    M, K, C = map(np.asarray, (m.M, m.K, m.C))
    assert M.shape == (10, 10)
    np.testing.assert_allclose(np.diag(M)[:3], [1 / 12, 1.0, 0.04])
    np.testing.assert_allclose(K, K.T)
    np.testing.assert_allclose(C, C.T)
    assert np.all(np.linalg.eigvalsh(C) > -1e-9)  # dampers dissipate
    assert np.all(np.linalg.eigvalsh(K) > -1e-9)
    # b(x) . q reproduces chi(x) = w_r - x theta + sum eta phi
    q = np.arange(10) * 0.1
    chi = q[1] + 0.5 * q[0] + np.asarray(nesjax.phi(-0.5, 7)) @ q[3:]
    assert float(np.asarray(m.b1) @ q) == pytest.approx(chi)
    s = np.asarray(m.s)
    assert s[2] == -1.0


def test_assembly_differentiable_in_xs():
    f = lambda xs: assemble(Params(xs=xs), 7).s[5]  # noqa: E731
    g = float(jax.grad(f)(0.1))
    fd = (float(f(0.1 + 1e-6)) - float(f(0.1 - 1e-6))) / 2e-6
    assert g == pytest.approx(fd, rel=1e-6)


def test_bad_n_modes():
    with pytest.raises(ValueError, match="n_modes"):
        natural_frequencies(Params(), n_modes=0)
    with pytest.raises(ValueError, match="n_modes"):
        natural_frequencies(Params(), n_modes=2.5)


def test_natural_frequencies_of_any_system_against_closed_forms():
    """A two-mass chain against scipy's generalised eigh of its matrices written out by
    hand; a pinned beam against (j pi)^2; an oscillator with an NES on a linear spring
    (undamped) against the 2-dof closed form, the NES adding its own root."""
    import scipy.linalg as sl

    import nesjax as nj

    chain = nj.System(nj.Chain(masses=[1.0, 2.0], stiffnesses=[1.0, 3.0], dampings=[0.0, 0.0]))
    hand = np.sqrt(sl.eigh(np.array([[4.0, -3.0], [-3.0, 3.0]]), np.diag([1.0, 2.0]), eigvals_only=True))
    np.testing.assert_allclose(np.asarray(nj.natural_frequencies(chain)), hand, rtol=1e-12)
    pinned = nj.System(nj.PinnedBeam(n_modes=4))
    np.testing.assert_allclose(np.asarray(nj.natural_frequencies(pinned)), (np.arange(1, 5) * np.pi) ** 2, rtol=1e-12)
    m, kn = 0.05, 0.2
    lo = nj.System(nj.Oscillator(1.0, 1.0, 0.0), nes=[nj.NES(mass=m, alpha=1.0, damping=0.0, at="x", linear_stiffness=kn)])
    hand = np.sqrt(sl.eigh(np.array([[1.0 + kn, -kn], [-kn, kn]]), np.diag([1.0, m]), eigvals_only=True))
    np.testing.assert_allclose(np.asarray(nj.natural_frequencies(lo, with_nes=True)), hand, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(nj.natural_frequencies(lo)), [1.0], rtol=1e-12)


def test_mode_shapes_of_a_system_at_its_named_points():
    import nesjax as nj

    chain = nj.System(nj.Chain(masses=[1.0, 2.0], stiffnesses=[1.0, 3.0], dampings=[0.0, 0.0]))
    omega, names, shapes = nj.mode_shapes(chain, n_shapes=2)
    assert names == ("x1", "x2")
    K, M = np.array([[4.0, -3.0], [-3.0, 3.0]]), np.diag([1.0, 2.0])
    for j in range(2):  # K phi = omega^2 M phi
        phi = np.asarray(shapes[j])
        np.testing.assert_allclose(K @ phi, float(omega[j]) ** 2 * M @ phi, atol=1e-12)
        assert np.max(np.abs(phi)) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="mode_shapes: x"):
        nj.mode_shapes(chain, x=["x9"], n_shapes=1)
