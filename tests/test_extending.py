"""Extending nesjax through its interfaces alone (docs/extending.md): a new load
written in one class runs in the engine and in the reference; a load that leaves
out part of the interface is an error, never skipped; the default modal response
(quadrature of ``force``) equals the built-in loads' closed forms."""

import dataclasses
from typing import Any

import jax.numpy as jnp
import numpy as np
import pytest

import nesjax as nj
from nesjax.physics.loads import Load
from nesjax.physics.structures import Structure
from nesjax.physics.tree import check_real, physics_dataclass
from nesjax.reference import reference_solution


@physics_dataclass
class Triangular(Load):
    """F rises linearly from 0 to ``amplitude`` over duration / 2, then falls back."""

    amplitude: Any = 1.0
    duration: Any = 1.0
    at: Any = "x"
    start: Any = 0.0

    _maybe_static = ("at",)

    def check(self, label: str = "Triangular") -> None:
        check_real(label, "amplitude", self.amplitude)
        check_real(label, "duration", self.duration, positive=True)
        check_real(label, "start", self.start, nonnegative=True)

    def silent(self):
        return np.asarray(self.amplitude) == 0

    def numpy_force(self):
        A, d, s = float(self.amplitude), float(self.duration), float(self.start)
        return (lambda t, on: on * A * (1 - abs(2 * (t - s) / d - 1))), [s, s + d / 2, s + d], (s, s + d)

    def breaks(self):
        s, d = jnp.asarray(self.start, jnp.float64), self.duration
        return jnp.stack([s, s + 0.5 * d, s + d])

    def end(self):
        return self.start + self.duration

    def piece(self, t):  # 1.0 rising, -1.0 falling, 0.0 outside
        rising = (t >= self.start) & (t < self.start + 0.5 * self.duration)
        falling = (t >= self.start + 0.5 * self.duration) & (t < self.start + self.duration)
        return jnp.where(rising, 1.0, jnp.where(falling, -1.0, 0.0))

    def force(self, t, piece, sin=jnp.sin):
        u = 2.0 * (t - self.start) / self.duration  # 0 .. 2
        return self.amplitude * jnp.where(piece > 0, u, jnp.where(piece < 0, 2.0 - u, 0.0))

    def end_time(self, t_end):
        return jnp.minimum(self.start + self.duration, jnp.maximum(t_end, self.start))


def test_a_new_load_runs_in_the_engine_and_matches_the_reference():
    system = nj.System(nj.Oscillator(), nes=[nj.NES(mass=0.05, alpha=1.0, damping=0.01, at="x")],
                       loads=[Triangular(amplitude=2.0, duration=3.0, at="x", start=0.5)])  # fmt: skip
    ref = reference_solution(system, t_end=40.0, rtol=1e-12)
    sol = nj.simulate(system, t_end=40.0, estimate=False, dt=1e-3)  # fixed steps of 4th order: error ~1e-9
    assert int(sol.status) == 0
    assert abs(float(sol.e_nes) - ref["e_nes"]) < 1e-8
    assert float(sol.input_work) == pytest.approx(ref["input_work"], rel=1e-10)
    default = nj.simulate(system, t_end=40.0)
    assert abs(float(default.e_nes) - ref["e_nes"]) < 1e-3


def test_a_zero_new_load_is_the_input_error():
    system = nj.System(nj.Oscillator(), nes=[nj.NES(at="x")], loads=[Triangular(amplitude=0.0)])
    with pytest.raises(ValueError, match="no energy in"):
        nj.simulate(system, t_end=5.0)


@physics_dataclass
class HalfDone(Load):
    """A load that gives the engine what it needs but not the input check nor the
    reference's NumPy twin."""

    amplitude: Any = 1.0
    at: Any = "x"

    _maybe_static = ("at",)

    def breaks(self):
        return jnp.zeros((1,))

    def end(self):
        return 1.0

    def piece(self, t):
        return (t < 1.0).astype(jnp.float64)

    def force(self, t, piece, sin=jnp.sin):
        return self.amplitude * piece

    def end_time(self, t_end):
        return jnp.minimum(1.0, t_end)


def test_a_load_without_the_interface_is_an_error_not_skipped():
    system = nj.System(nj.Oscillator(), nes=[nj.NES(at="x")], loads=[HalfDone()])
    with pytest.raises(TypeError, match=r"loads\[0\]: HalfDone does not implement Load.silent"):
        nj.simulate(system, t_end=5.0)
    with pytest.raises(TypeError, match="HalfDone does not implement Load.numpy_force"):
        reference_solution(system, t_end=5.0)


@pytest.mark.parametrize("load", [nj.HalfSine(70.0, 0.07, "x1", start=0.1), nj.Rectangular(1.0, 0.5, "x1", start=0.2)],
                         ids=["half-sine", "rectangular"])  # fmt: skip
def test_default_modal_response_equals_the_closed_forms(load):
    mu = jnp.array([-0.01 + 3j, -0.1 + 20j, -0.5 + 1j, 0j])
    closed = np.asarray(load.response(mu, 20.0))
    np.testing.assert_allclose(np.asarray(Load.response(load, mu, 20.0)), closed, rtol=1e-12)


@physics_dataclass
class TwoStorey(Structure):
    """A two-storey shear frame: floor masses m1, m2; storey springs k1 (ground to
    floor 1), k2 (floor 1 to floor 2) with dampers c1, c2 beside them."""

    m1: Any = 1.0
    m2: Any = 1.0
    k1: Any = 2.0
    k2: Any = 1.0
    c1: Any = 0.01
    c2: Any = 0.01

    def check(self) -> None:
        for name in ("m1", "m2"):
            check_real("TwoStorey", name, getattr(self, name), positive=True)
        for name in ("k1", "k2", "c1", "c2"):
            check_real("TwoStorey", name, getattr(self, name), nonnegative=True)

    @property
    def n_dof(self):
        return 2

    @property
    def point_names(self):
        return ("floor1", "floor2")

    def point_row(self, at):
        return jnp.eye(2)[self.point_names.index(at)]

    def _storeys(self):  # each storey's stretch as a row over the floor displacements
        return jnp.array([[1.0, 0.0], [-1.0, 1.0]])

    def matrices(self):
        r = self._storeys()
        M = jnp.diag(jnp.stack([jnp.asarray(self.m1, jnp.float64), jnp.asarray(self.m2, jnp.float64)]))
        K = self.k1 * jnp.outer(r[0], r[0]) + self.k2 * jnp.outer(r[1], r[1])
        C = self.c1 * jnp.outer(r[0], r[0]) + self.c2 * jnp.outer(r[1], r[1])
        return M, C, K

    def dampers(self):
        return jnp.stack([jnp.asarray(self.c1, jnp.float64), jnp.asarray(self.c2, jnp.float64)]), self._storeys()

    def damper_names(self):
        return ("c1", "c2")

    def undamped(self):
        return TwoStorey(self.m1, self.m2, self.k1, self.k2, 0.0, 0.0)


def test_a_new_structure_runs_like_the_chain_it_equals_and_matches_the_reference():
    """The frame is a grounded two-mass chain: same frequencies, same E_NES; and DOP853
    agrees."""
    nes = nj.NES(mass=0.05, alpha=1.0, damping=0.01, at="floor2")
    frame = nj.System(TwoStorey(), nes=[nes], loads=[nj.Impulse(impulse=1.0, at="floor1")])
    chain = nj.System(nj.Chain(masses=[1.0, 1.0], stiffnesses=[2.0, 1.0], dampings=[0.01, 0.01], grounded=True),
                      nes=[nj.NES(mass=0.05, alpha=1.0, damping=0.01, at="x2")],
                      loads=[nj.Impulse(impulse=1.0, at="x1")])  # fmt: skip
    np.testing.assert_allclose(np.asarray(nj.natural_frequencies(frame)), np.asarray(nj.natural_frequencies(chain)),
                               rtol=1e-12)  # fmt: skip
    a = nj.simulate(frame, t_end=40.0, estimate=False, dt=1e-3)
    b = nj.simulate(chain, t_end=40.0, estimate=False, dt=1e-3)
    assert float(a.e_nes) == pytest.approx(float(b.e_nes), abs=1e-10)
    ref = reference_solution(frame, t_end=40.0, rtol=1e-12)
    assert abs(float(a.e_nes) - ref["e_nes"]) < 1e-8


class CentralDifference(nj.engine.Adjoint):
    """An adjoint of one's own: dE_NES/d leaf by central differences of whole runs
    (two per leaf), through the engine's lanes."""

    name = "central-difference"

    def __init__(self, wrt, h=1e-6):
        self.wrt, self.h = tuple(wrt), h

    def gradients(self, wrt, flat, controller, opts, static, numeric_at):
        from nesjax.engine import solve_lanes
        from nesjax.physics.tree import named_leaves

        def e_nes(system):
            return np.asarray(solve_lanes(system, controller, opts, static).e_nes)

        leaves = named_leaves(flat)
        grads = {}
        for path in wrt:
            step = self.h * np.maximum(np.abs(np.asarray(leaves[path])), 1.0)
            up, down = (flat.replace(**{path: np.asarray(leaves[path]) + s * step}) for s in (1, -1))
            grads[path] = (e_nes(up) - e_nes(down)) / (2 * step)
        return solve_lanes(flat, controller, opts, static), grads


@pytest.mark.slow
def test_an_adjoint_of_ones_own_runs_through_solve_and_matches_forward_mode():
    system = nj.Params(alpha=700.0, xs=0.2).to_system()
    wrt = ("nes[0].alpha", "nes[0].damping", "structure.k1")
    options = dict(t_end=2.0, controller=nj.FixedStep(dt=1e-3))
    mine = nj.engine.solve(system, adjoint=CentralDifference(wrt), **options)
    theirs = nj.engine.solve(system, adjoint=nj.engine.Forward(wrt), **options)
    assert float(mine.e_nes) == pytest.approx(float(theirs.e_nes), rel=1e-13)
    for path in wrt:
        np.testing.assert_allclose(mine.gradients[path], theirs.gradients[path], rtol=1e-5, err_msg=path)
    with pytest.raises(TypeError, match="adjoint must be Forward"):
        nj.engine.solve(system, adjoint=object(), **options)
    with pytest.raises(TypeError, match="controller must be EnesController"):
        nj.engine.solve(system, t_end=1.0, controller=object())


def test_a_schemes_form_is_its_cubic_keyword_for_every_scheme_and_replace():
    """``form`` (the elements' mean-force form) and ``cubic=`` (the faces' name for it)
    are one setting: equal, hashed alike, read back either way, on a user's scheme too;
    ``dataclasses.replace`` changes it either way; both given and different, or an
    unknown form, is an error naming it. The run is the one ``cubic=`` gives."""
    import dataclasses

    a, b = nj.Yoshida4(cubic="textbook"), nj.Yoshida4(form="textbook")
    assert a == b and hash(a) == hash(b) and a.form == a.cubic == "textbook"
    assert nj.Newmark().form == nj.Newmark().cubic == "discrete_gradient"
    back = dataclasses.replace(a, form="discrete_gradient")
    assert back.form == "discrete_gradient" and back == nj.Yoshida4()

    @dataclasses.dataclass(frozen=True)
    class Mine(nj.engine.Scheme):
        name = "mine"
        fractions: tuple = (1.0,)

    assert Mine(cubic="textbook").form == "textbook" and Mine().cubic == "discrete_gradient"
    with pytest.raises(ValueError, match="form or cubic"):
        nj.Yoshida4(form="textbook", cubic="discrete_gradient")
    with pytest.raises(ValueError, match="cubic must be one of"):
        Mine(cubic="quartic")
    with pytest.raises(ValueError, match="form must be one of"):
        nj.Newmark(form="quartic")
    p = nj.Params(alpha=700.0, xs=0.2)
    run = dict(t_end=0.5, controller=nj.FixedStep(dt=1e-3), estimate=False)
    by_form = nj.simulate(p, scheme=nj.Newmark(form="textbook"), **run)
    by_cubic = nj.simulate(p, scheme="newmark", cubic="textbook", **run)
    default = nj.simulate(p, scheme="newmark", **run)
    assert float(by_form.e_nes) == float(by_cubic.e_nes) != float(default.e_nes)


@pytest.mark.slow
def test_the_faces_take_controller_and_scheme_objects_for_their_keywords():
    """``controller=`` / ``scheme=`` objects give the runs their keywords give (the
    keywords are the objects' shortcut), and the two together are refused by name."""
    p = nj.Params(alpha=700.0, xs=0.2)
    a = nj.simulate(p, t_end=2.0, dt=1e-3, cubic="textbook", estimate=False)
    b = nj.simulate(p, t_end=2.0, controller=nj.FixedStep(dt=1e-3), scheme=nj.Yoshida4(cubic="textbook"),
                    estimate=False)  # fmt: skip
    assert float(a.e_nes) == float(b.e_nes)
    c = nj.simulate(p, t_end=2.0, controller=nj.FixedStep(dt=1e-3), estimate=False)  # the default cubic form
    assert float(c.e_nes) != float(a.e_nes)
    e1, g1 = nj.e_nes_and_grad(p, ("alpha",), t_end=2.0, dt=1e-3)
    e2, g2 = nj.e_nes_and_grad(p, ("alpha",), t_end=2.0, controller=nj.FixedStep(dt=1e-3))
    assert float(e1) == float(e2) and float(g1["alpha"]) == float(g2["alpha"])
    axes = {"alpha": np.array([300.0, 900.0])}
    m1 = nj.efficiency_map(p, axes, t_end=1.0, progress=False, rtol=2e-3)
    m2 = nj.efficiency_map(p, axes, t_end=1.0, progress=False, controller=nj.EnesController(rtol=2e-3))
    np.testing.assert_array_equal(m1["e_nes"].values, m2["e_nes"].values)
    with pytest.raises(ValueError, match="either controller= or dt="):
        nj.simulate(p, controller=nj.FixedStep(dt=1e-3), dt=1e-3)
    with pytest.raises(ValueError, match="either controller= or rtol="):
        nj.efficiency_map(p, axes, controller=nj.EnesController(), rtol=1e-3)
    with pytest.raises(TypeError, match="controller must be"):
        nj.e_nes_and_grad(p, controller="adaptive")


# A scheme (docs/extending.md): Yoshida's triple jump of the 4th-order composition,
# declared by its substeps alone; the engine's runs, maps and both adjoints step it
# without knowing its class.
TRIPLE_G1 = 1.0 / (2.0 - 2.0 ** (1.0 / 5.0))
TRIPLE_G0 = 1.0 - 2.0 * TRIPLE_G1


@dataclasses.dataclass(frozen=True)
class Yoshida6(nj.engine.Scheme):
    """6th order: the 4th-order composition at TRIPLE_G1 h, TRIPLE_G0 h, TRIPLE_G1 h
    (nine trapezoidal substeps); the plain trapezoidal step over h is its embedded
    estimate, paired with the first substep (both start from the step's start)."""

    name = "yoshida6"
    fractions: tuple = tuple(g * f for g in (TRIPLE_G1, TRIPLE_G0, TRIPLE_G1) for f in nj.Yoshida4.fractions)
    pair_embedded = True


def _lo_impulse():
    return nj.System(nj.Oscillator(), nes=[nj.NES(mass=0.05, alpha=1.0, damping=0.01, at="x")],
                     loads=[nj.Impulse(impulse=1.0, at="x")])  # fmt: skip


def test_a_new_scheme_converges_at_its_order_and_both_adjoints_step_it():
    system = _lo_impulse()
    ref = reference_solution(system, t_end=10.0, rtol=1e-13)["e_nes"]

    def error(scheme, dt):
        sol = nj.simulate(system, t_end=10.0, dt=dt, scheme=scheme, estimate=False)
        return abs(float(sol.e_nes) - ref)

    # halving the fixed step divides the error by about 2^6 (2^4 for the 4th order;
    # measured 57 and 15 from dt 0.05, where the composition's substeps resolve the NES)
    six = error(Yoshida6(), 0.05) / error(Yoshida6(), 0.025)
    four = error(nj.Yoshida4(), 0.05) / error(nj.Yoshida4(), 0.025)
    assert 40 < six < 90 and 12 < four < 20, (six, four)
    # adaptive, with its error estimate: within its accuracy of the reference
    sol = nj.simulate(system, t_end=10.0, scheme=Yoshida6())
    assert int(sol.status) == 0 and abs(float(sol.e_nes) - ref) < 1e-4
    # both adjoints step the new scheme's adaptive steps (its substeps and embedded
    # step, no branch on the scheme's class): the derivatives of the same discrete
    # run agree
    wrt = ("nes[0].alpha", "nes[0].damping")
    _, fwd = nj.solve_and_grad(system, wrt, t_end=5.0, scheme=Yoshida6(), mode="forward")
    _, rev = nj.solve_and_grad(system, wrt, t_end=5.0, scheme=Yoshida6(), mode="reverse")
    for name in wrt:
        np.testing.assert_allclose(float(fwd[name]), float(rev[name]), rtol=1e-9)
        assert float(fwd[name]) != 0.0
