import math

import numpy as np
import pytest

from nesjax import ddphi, dphi, free_free_roots, phi


def test_roots_known_values():
    b = free_free_roots(5)
    np.testing.assert_allclose(b[:3], [4.730040744862704, 7.853204624095838, 10.995607838001671], rtol=1e-14)
    assert np.all(np.abs(np.cos(b) * np.cosh(b) - 1) <= 1e-9 * np.cosh(b))
    # asymptotics: b_j -> (j + 1/2) pi
    big = free_free_roots(30)
    assert abs(big[-1] - 30.5 * math.pi) < 1e-12


def _gauss(n=800):
    x, w = np.polynomial.legendre.leggauss(n)
    return 0.5 * x, 0.5 * w  # on [-1/2, 1/2]


@pytest.mark.parametrize("n", [7, 20, 30])
def test_orthonormality(n):
    x, w = _gauss()
    P = np.asarray(phi(x, n))
    gram = (P * w[:, None]).T @ P
    np.testing.assert_allclose(gram, np.eye(n), atol=1e-10)
    b4 = free_free_roots(n) ** 4
    D2 = np.asarray(ddphi(x, n))
    stiff = (D2 * w[:, None]).T @ D2
    np.testing.assert_allclose(stiff / np.sqrt(np.outer(b4, b4)), np.eye(n), atol=1e-8)
    # orthogonal to the rigid-body modes 1 and x
    assert np.max(np.abs(w @ P)) < 1e-10 and np.max(np.abs((w * x) @ P)) < 1e-10


def test_free_ends_and_derivatives():
    n = 30
    # free-free: zero moment and shear at both ends -> phi'' = 0 there
    ends = np.array([-0.5, 0.5])
    b2 = free_free_roots(n) ** 2
    assert np.max(np.abs(np.asarray(ddphi(ends, n))) / b2) < 1e-9
    # derivatives agree with finite differences
    x = np.linspace(-0.45, 0.45, 7)
    h = 1e-6
    fd = (np.asarray(phi(x + h, n)) - np.asarray(phi(x - h, n))) / (2 * h)
    np.testing.assert_allclose(np.asarray(dphi(x, n)), fd, rtol=1e-6, atol=1e-5)
    fd2 = (np.asarray(dphi(x + h, n)) - np.asarray(dphi(x - h, n))) / (2 * h)
    np.testing.assert_allclose(np.asarray(ddphi(x, n)), fd2, rtol=1e-6, atol=1e-3)
    # |phi| = 2 at the free ends
    np.testing.assert_allclose(np.abs(np.asarray(phi(ends, n))), 2.0, atol=1e-9)


# -- the other beams against their closed forms ---------------------------------------------


def _quad(f, x):
    return np.trapezoid(f, x, axis=0)


@pytest.mark.parametrize("kind", ["pinned", "cantilever"])
def test_pinned_and_cantilever_beams_against_their_closed_forms(kind):
    """The beams' mode shapes (sampled, differentiated by finite differences) are
    orthonormal, meet their boundary conditions and give the structure's modal
    stiffness int phi_i'' phi_j'' = b_j^4 delta_ij; b_j is j pi (pinned) or the j-th
    root of 1 + cos b cosh b = 0 (cantilever, found here by scipy's brentq)."""
    from scipy.optimize import brentq

    import nesjax as nj

    n = 5
    if kind == "pinned":
        beam = nj.PinnedBeam(n_modes=n)
        b = np.pi * np.arange(1, n + 1)
    else:
        beam = nj.CantileverBeam(n_modes=n)
        f = lambda z: 1.0 + np.cos(z) * np.cosh(z)  # noqa: E731
        b = np.array([brentq(f, (j - 0.5) * np.pi - 0.5, (j - 0.5) * np.pi + 0.5) for j in range(1, n + 1)])
    M, C, K = (np.asarray(a) for a in beam.matrices())
    np.testing.assert_allclose(np.diag(K), b**4, rtol=1e-10)
    np.testing.assert_allclose(M, np.eye(n), atol=1e-12)
    x = np.linspace(-0.5, 0.5, 40001)
    h = x[1] - x[0]
    rows = np.array([np.asarray(beam.point_row(float(xi))) for xi in x[::400]])  # the engine's own rows
    phi = np.asarray(nj.modes.pinned_phi(x, n) if kind == "pinned" else nj.modes.cantilever_phi(x, n))
    np.testing.assert_allclose(rows, phi[::400], atol=1e-12)
    np.testing.assert_allclose(_quad(phi[:, :, None] * phi[:, None, :], x), np.eye(n), atol=1e-6)
    d2 = np.gradient(np.gradient(phi, h, axis=0), h, axis=0)
    stiff = _quad(d2[5:-5, :, None] * d2[5:-5, None, :], x[5:-5])
    np.testing.assert_allclose(stiff, np.diag(b**4), rtol=2e-3, atol=2e-3 * b[-1] ** 4)
    if kind == "pinned":  # w = w'' = 0 at both ends
        np.testing.assert_allclose(phi[[0, -1]], 0.0, atol=1e-12)
        np.testing.assert_allclose(d2[[2, -3]] / b**2, 0.0, atol=1e-2)
    else:  # clamped at -1/2 (w = w' = 0), free at +1/2 (w'' = w''' = 0)
        d1 = np.gradient(phi, h, axis=0)
        d3 = np.gradient(d2, h, axis=0)
        np.testing.assert_allclose(phi[0], 0.0, atol=1e-12)
        np.testing.assert_allclose(d1[1] / b, 0.0, atol=1e-3)
        np.testing.assert_allclose(d2[-3] / b**2, 0.0, atol=1e-2)
        np.testing.assert_allclose(d3[-4] / b**3, 0.0, atol=1e-2)
