import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nesjax
from nesjax import Params


def test_defaults_are_the_papers():
    p = Params()
    assert (p.k1, p.k2, p.c1, p.c2, p.cs, p.alpha, p.ms, p.xs) == (150, 150, 0.02, 0.02, 0.1, 570, 0.04, -0.5)
    assert (p.A1, p.A2, p.T1, p.T2) == (70, 70, 0.07, 0.07)


def test_float64_is_on():
    assert jnp.zeros(1).dtype == jnp.float64


def test_physical_round_trip():
    p = Params(k1=123.0, k2=88.0, c1=0.03, c2=0.01, cs=0.2, alpha=901.0, ms=0.05, xs=0.2,
               A1=60.0, A2=-10.0, T1=0.09, T2=0.05)
    phys = p.to_physical()
    q = Params.from_physical(**{k: v for k, v in phys.items()})
    for name in nesjax.PARAM_NAMES:
        assert getattr(q, name) == pytest.approx(getattr(p, name), rel=1e-14, abs=1e-15)


def test_from_physical_defaults_are_the_papers_design():
    """Left-out quantities take the paper's values: with the paper's beam, Params();
    ms= is the NES mass in kg like Ms=."""
    assert Params.from_physical() == Params()
    p = Params.from_physical(ms=0.108)  # 4 % of the paper's 2.7 kg beam
    assert p.ms == pytest.approx(0.04) and p.alpha == 570.0
    si = Params().to_physical()
    assert Params.from_physical(k=si["k1"] * 2).k2 == pytest.approx(300.0)


def test_from_physical_uses_eq14():
    E, I, m, L = 70e9, 3.34e-8, 2.7, 1.0
    EI = E * I
    t0 = np.sqrt(m * L**4 / EI)
    p = Params.from_physical(E=E, I=I, m=m, L=L, k=150 * EI / L**3, c=0.02 * np.sqrt(EI * m) / L,
                             cs=0.1 * np.sqrt(EI * m) / L, alpha=570 * EI / L**5, Ms=0.04 * m * L,
                             xs=-0.5 * L, A=70 * EI / L**2, T=0.07 * t0)
    ref = Params()
    for name in nesjax.PARAM_NAMES:
        assert getattr(p, name) == pytest.approx(getattr(ref, name), rel=1e-13)


@pytest.mark.parametrize(
    "changes, name",
    [
        ({"ms": 0.0}, "ms"), ({"ms": -1.0}, "ms"), ({"k1": -1.0}, "k1"), ({"k2": -5.0}, "k2"),
        ({"c1": -0.1}, "c1"), ({"cs": -0.1}, "cs"), ({"alpha": -3.0}, "alpha"),
        ({"xs": 0.51}, "xs"), ({"xs": -0.7}, "xs"), ({"T1": 0.0}, "T1"), ({"T2": -1.0}, "T2"),
        ({"A1": float("nan")}, "A1"), ({"alpha": float("inf")}, "alpha"), ({"xs": float("nan")}, "xs"),
    ],
)
def test_bad_values_rejected_naming_the_parameter(changes, name):
    with pytest.raises(ValueError, match=name):
        Params(**changes)


def test_bad_physical_values_rejected():
    with pytest.raises(ValueError, match="'E'"):
        Params.from_physical(E=-1.0, k=1.0, c=0.0, cs=1.0, alpha=1.0, Ms=0.1, xs=0.0, A=1.0, T=0.1)
    with pytest.raises(ValueError, match="'k'"):
        Params.from_physical(k=1.0, k1=2.0)
    with pytest.raises(ValueError, match="Ms or ms"):
        Params.from_physical(Ms=0.1, ms=0.1)
    with pytest.raises(ValueError, match="ms"):
        Params.from_physical(k=1.0, c=0.0, cs=1.0, alpha=1.0, Ms=-0.1, xs=0.0, A=1.0, T=0.1)


def test_unknown_field_in_replace():
    with pytest.raises(ValueError, match="unknown parameter 'beta'"):
        Params().replace(beta=1.0)


def test_replace_shorthands():
    p = Params().replace(k=20.0, A=10.0)
    assert (p.k1, p.k2, p.A1, p.A2) == (20.0, 20.0, 10.0, 10.0)


def test_pytree_jit_vmap_grad():
    p = Params()
    leaves, tree = jax.tree_util.tree_flatten(p)
    assert len(leaves) == 12
    assert jax.tree_util.tree_unflatten(tree, leaves) == p

    @jax.jit
    def f(p):
        return p.alpha * p.ms + p.xs

    assert float(f(p)) == pytest.approx(570 * 0.04 - 0.5)
    batch = jax.vmap(lambda a: f(p.replace(alpha=a)))(jnp.array([1.0, 2.0]))
    np.testing.assert_allclose(batch, [0.04 - 0.5, 0.08 - 0.5])
    g = jax.grad(lambda p: f(p))(p)
    assert float(g.alpha) == pytest.approx(0.04) and float(g.xs) == pytest.approx(1.0)


def test_frozen():
    import dataclasses

    with pytest.raises(dataclasses.FrozenInstanceError):
        Params().alpha = 3.0  # type: ignore[misc]
