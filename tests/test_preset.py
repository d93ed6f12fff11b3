"""The paper's preset: ``Params`` turns into its ``System`` at the faces and back, and
a face answers in the form it was given."""

import numpy as np
import pytest

import nesjax as nj
from nesjax.params import Params, as_system, in_form_of, system_function


def test_from_system_inverts_to_system_also_for_batches():
    p = Params(alpha=np.array([300.0, 900.0]), xs=0.1, A1=35.0, T2=0.05)
    back = Params.from_system(p.to_system(n_modes=4))
    for name, value in p.as_dict().items():
        np.testing.assert_array_equal(np.asarray(getattr(back, name)), np.asarray(value))


def test_from_system_refuses_systems_of_another_form():
    extra = Params().to_system().replace()
    extra = nj.System(structure=extra.structure, nes=extra.nes, loads=[*extra.loads, nj.Impulse(impulse=1.0, at="x1")])
    with pytest.raises(ValueError, match="other structure, elements or loads"):
        Params.from_system(extra)
    chain = nj.System(structure=nj.Oscillator(1.0, 1.0, 0.0), nes=[nj.NES(mass=0.05, alpha=1.0, damping=0.1, at="x")],
                      loads=[nj.Impulse(impulse=1.0, at="x")])  # fmt: skip
    with pytest.raises(ValueError, match="structure.k1"):
        Params.from_system(chain)


def test_as_system_is_the_one_conversion():
    system = Params(alpha=900.0).to_system(n_modes=5)
    assert as_system(system) is system
    assert as_system(Params(alpha=900.0), n_modes=5) == system
    assert as_system(None) == Params().to_system()
    with pytest.raises(TypeError, match="expected a nesjax.Params or nesjax.System, got dict"):
        as_system({"alpha": 1.0})
    with pytest.raises(ValueError, match="n_modes"):
        as_system(Params(), n_modes=0)


def test_in_form_of_and_system_function_answer_in_the_users_terms():
    system = Params(ms=0.05).to_system()
    assert in_form_of(Params(), system) == Params(ms=0.05)
    assert in_form_of(system, system) is system

    def rule(p):
        return p.replace(cs=2 * p.ms)

    on_systems = system_function(rule, Params())
    assert float(on_systems(system).nes[0].damping) == pytest.approx(0.1)
    assert system_function(rule, system) is rule and system_function("fig5", Params()) == "fig5"
    with pytest.raises(TypeError, match="must return a nesjax.Params"):
        system_function(lambda p: p.to_system(), Params())(system)


def test_a_map_of_params_equals_the_map_of_its_system():
    """The same grid, given as Params or as its System (with the paper's names as
    aliases): the same numbers, the same names for what a rule changed."""
    axes = {"alpha": [300.0, 900.0], "k": [40.0, 200.0]}
    a = nj.efficiency_map(Params(), axes, rule="fig5", t_end=1.0, progress=False)
    b = nj.efficiency_map(Params().to_system(), axes, rule="fig5", t_end=1.0, progress=False)
    np.testing.assert_array_equal(a.e_nes.values, b.e_nes.values)
    for name in ("A1", "A2", "T1", "T2"):
        np.testing.assert_array_equal(a[name].values, b[name].values)
    np.testing.assert_allclose(a["A1"].values[:, 1], 100.0)
    assert a.attrs["param_alpha"] == b.attrs["param_alpha"] == 570.0
    assert a.attrs["n_modes"] == b.attrs["n_modes"] == 7


def test_fig5_rule_of_a_system_equals_the_rule_of_its_params():
    k = np.array([40.0, 200.0])
    p = Params(alpha=np.array([300.0, 300.0]), k1=k, k2=k)
    via_params = nj.fig5_rule(p)
    via_system = Params.from_system(nj.fig5_rule(p.to_system()))
    assert isinstance(via_params, Params)
    for name, value in via_params.as_dict().items():
        np.testing.assert_array_equal(np.asarray(getattr(via_system, name)), np.asarray(value))
    with pytest.raises(ValueError, match="fig5"):
        nj.fig5_rule(nj.System(structure=nj.Oscillator(1.0, 1.0, 0.0), loads=[nj.Impulse(impulse=1.0, at="x")]))


def test_optimize_gives_params_back_for_params_and_a_system_for_a_system():
    opts = dict(design=("alpha",), steps=1, starts=1, t_end=0.5, dt=2e-3, progress=False)
    a = nj.optimize(Params(), **opts)
    b = nj.optimize(Params().to_system(), **opts)
    assert isinstance(a.params, Params) and isinstance(b.params, nj.System)
    assert float(a.params.alpha) == float(b.params.get("alpha"))
    assert a.e_nes == b.e_nes
    assert a.summary()["design"] == b.summary()["design"] == {"alpha": float(a.params.alpha)}
