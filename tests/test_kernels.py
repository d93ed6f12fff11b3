"""The XLA:CPU workarounds in the stepper compute what they replace: the polynomial sine
against NumPy's, the chains of adds against reductions, the run-time division by one
against the value itself (under jit, where a constant would be folded)."""

import jax
import jax.numpy as jnp
import numpy as np

import nesjax as nj
from nesjax.engine.stepper import fast_sin, materialize, msum, re_dot


def test_fast_sin_matches_numpy_to_rounding():
    rng = np.random.default_rng(0)
    small = np.concatenate([np.linspace(-7.0, 7.0, 20001), np.pi * np.arange(-8, 9) / 2])
    large = rng.uniform(-2e3, 2e3, 20000)  # omega t of a long harmonic run
    for x in (small, large):
        err = np.abs(np.asarray(jax.jit(fast_sin)(jnp.asarray(x))) - np.sin(x))
        # the reduction by a rounded 2 pi costs |x| * 1.2e-16; the polynomial ~1 ulp
        assert np.all(err <= 4e-16 + 4e-16 * np.abs(x)), float(np.max(err))


def test_loads_with_fast_sin_equal_loads_with_jnp_sin():
    t = jnp.linspace(0.0, 30.0, 3001)
    for load, omega in ((nj.HalfSine(amplitude=3.0, period=0.2, at="x"), 2 * np.pi / 0.2),
                        (nj.Harmonic(amplitude=1.5, omega=37.0, phase=0.3, at="x"), 37.0)):  # fmt: skip
        a = load.force(t, 1.0, fast_sin)
        b = load.force(t, 1.0, jnp.sin)
        bound = load.amplitude * 4e-16 * (2.0 + omega * float(t[-1]))  # as above
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=bound)


def test_chains_of_adds_equal_reductions():
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(9, 5)))
    np.testing.assert_allclose(np.asarray(jax.jit(msum)(x)), np.asarray(x.sum(axis=0)), rtol=1e-14)
    chi_of_z = jnp.asarray(rng.normal(size=(4, 9, 5)))
    np.testing.assert_allclose(np.asarray(jax.jit(re_dot)(chi_of_z, x)),
                               np.einsum("rkl,kl->rl", np.asarray(chi_of_z), np.asarray(x)), rtol=1e-13)  # fmt: skip


def test_materialize_is_the_identity_and_keeps_gradients():
    x = jnp.asarray(np.random.default_rng(2).normal(size=(3, 7)))
    np.testing.assert_array_equal(np.asarray(jax.jit(materialize)(x, 1.0)), np.asarray(x))
    g = jax.grad(lambda v: jnp.sum(materialize(v**2, 1.0)))(x)
    np.testing.assert_allclose(np.asarray(g), 2 * np.asarray(x), rtol=1e-15)
