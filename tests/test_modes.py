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
