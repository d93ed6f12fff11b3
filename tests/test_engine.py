"""The engine on structures other than the paper's beam: every case against scipy
DOP853 (rtol 1e-12) on the same System in physical coordinates, the energy balance,
gradients of new kinds of leaves against finite differences, and bad input."""

import numpy as np
import pytest

import nesjax as nj
from nesjax.reference import reference_solution

PAPER_LOADS = list(nj.Params().to_system().loads)


def lo_nes():
    """The classic linear oscillator + NES under an impulse."""
    return nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.002),
                     nes=[nj.NES(mass=0.05, alpha=1.0, damping=0.01, at="x")],
                     loads=[nj.Impulse(impulse=0.5, at="x")])  # fmt: skip


def fe_cantilever(n_el: int = 8):
    """A user's finite-element model: Euler-Bernoulli cantilever elements with Rayleigh
    damping (strongly damped high modes: an error scale that ignored the decay of a
    damped mode overestimated the input energy 1e19 times)."""
    h = 1.0 / n_el
    ke = np.array([[12, 6 * h, -12, 6 * h], [6 * h, 4 * h**2, -6 * h, 2 * h**2],
                   [-12, -6 * h, 12, -6 * h], [6 * h, 2 * h**2, -6 * h, 4 * h**2]]) / h**3
    me = h / 420 * np.array([[156, 22 * h, 54, -13 * h], [22 * h, 4 * h**2, 13 * h, -3 * h**2],
                             [54, 13 * h, 156, -22 * h], [-13 * h, -3 * h**2, -22 * h, 4 * h**2]])  # fmt: skip
    n = 2 * (n_el + 1)
    M, K = np.zeros((n, n)), np.zeros((n, n))
    for e in range(n_el):
        M[2 * e : 2 * e + 4, 2 * e : 2 * e + 4] += me
        K[2 * e : 2 * e + 4, 2 * e : 2 * e + 4] += ke
    M, K = M[2:, 2:], K[2:, 2:]
    row = lambda node: np.eye(n - 2)[2 * node - 2]  # noqa: E731
    fem = nj.MatrixStructure(M, 0.001 * M + 1e-5 * K, K, points={"tip": row(n_el), "mid": row(n_el // 2)})
    return nj.System(structure=fem, nes=[nj.NES(mass=0.04, alpha=570.0, damping=0.1, at="tip")],
                     loads=[nj.HalfSine(amplitude=20.0, period=0.2, at="mid")])  # fmt: skip


CASES = {
    "finite-element cantilever (MatrixStructure)": (fe_cantilever, 3.0),
    "LO + NES, impulse": (lo_nes, 300.0),
    "two NES on the paper's beam": (lambda: nj.System(
        structure=nj.FreeFreeBeam(), loads=PAPER_LOADS,
        nes=[nj.NES(mass=0.02, alpha=570.0, damping=0.1, at=-0.5), nj.NES(mass=0.02, alpha=300.0, damping=0.1, at=0.5)],
    ), 5.0),
    "LO + NES, harmonic load": (lambda: nj.System(
        structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.01),
        nes=[nj.NES(mass=0.05, alpha=4.0, damping=0.02, at="x")],
        loads=[nj.Harmonic(amplitude=0.05, omega=1.0, at="x", duration=60.0)],
    ), 100.0),
    "beam, sampled load": (lambda: nj.System(
        structure=nj.FreeFreeBeam(), nes=[nj.NES(at=-0.5)],
        loads=[nj.Sampled(t=[0.0, 0.02, 0.05, 0.08], f=[0.0, 60.0, 20.0, 0.0], at="x1")],
    ), 3.0),
    "Duffing LO + NES (two nonlinear elements)": (lambda: nj.System(
        structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.01),
        springs=[nj.CubicSpring(alpha=1.0, at="x")], nes=[nj.NES(mass=0.05, alpha=2.0, damping=0.02, at="x")],
        loads=[nj.Impulse(impulse=1.0, at="x")],
    ), 100.0),
    "free-flying chain (rigid-body mode)": (lambda: nj.System(
        structure=nj.Chain(masses=[1.0, 1.0, 1.0], stiffnesses=[1.0, 1.0], grounded=False),
        nes=[nj.NES(mass=0.05, alpha=1.0, damping=0.01, at="x3")], loads=[nj.Impulse(impulse=0.5, at="x1")],
    ), 100.0),
    "pinned beam": (lambda: nj.System(
        structure=nj.PinnedBeam(damping=0.01), nes=[nj.NES(mass=0.04, alpha=570.0, damping=0.1, at=0.2)],
        loads=[nj.HalfSine(amplitude=70.0, period=0.07, at="mid")],
    ), 5.0),
    "cantilever": (lambda: nj.System(
        structure=nj.CantileverBeam(damping=0.01), nes=[nj.NES(mass=0.04, alpha=570.0, damping=0.1, at="tip")],
        loads=[nj.HalfSine(amplitude=20.0, period=0.2, at=0.1)],
    ), 5.0),
}  # fmt: skip


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.slow
def test_against_scipy_reference_and_energy_balance(name):
    make, t_end = CASES[name]
    system = make()
    ref = reference_solution(system, t_end=t_end, rtol=1e-12, atol=1e-15)
    default = nj.simulate(system, t_end=t_end)
    tight = nj.simulate(system, t_end=t_end, rtol=1e-5)
    assert int(default.status) == 0 and int(tight.status) == 0
    assert abs(float(default.e_nes) - ref["e_nes"]) <= 1e-3
    assert abs(float(tight.e_nes) - ref["e_nes"]) <= 1e-5
    assert float(default.input_work) == pytest.approx(ref["input_work"], rel=1e-3)
    # discrete-gradient form: the balance closes to round-off per step
    bound = 4 * np.finfo(float).eps * int(default.n_steps) * float(default.input_work)
    assert abs(float(default.energy_residual)) <= max(bound, 1e-13 * float(default.input_work))
    # per-NES values add up
    np.testing.assert_allclose(np.sum(np.asarray(default.e_nes_each)), float(default.e_nes), rtol=1e-12)


@pytest.mark.slow
def test_matrix_structure_of_the_papers_beam_gives_the_same_run():
    """A MatrixStructure built from FreeFreeBeam's own M, C, K and point rows is the
    same physics through another path (dense solves, damping by eigenvectors of C)."""
    beam = nj.FreeFreeBeam()
    M, C, K = (np.asarray(a) for a in beam.matrices())
    xs = -0.3
    points = {"x1": np.asarray(beam.point_row("x1")), "x2": np.asarray(beam.point_row("x2")),
              "nes": np.asarray(beam.point_row(xs))}  # fmt: skip
    mat = nj.System(structure=nj.MatrixStructure(M, C, K, points), nes=[nj.NES(at="nes")], loads=PAPER_LOADS)
    ref = nj.Params(xs=xs).to_system()
    for options in (dict(dt=1e-3), {}):
        a = nj.simulate(ref, t_end=3.0, **options)
        b = nj.simulate(mat, t_end=3.0, **options)
        assert int(a.n_steps) == int(b.n_steps)
        assert float(b.e_nes) == pytest.approx(float(a.e_nes), rel=1e-12, abs=1e-12)
        assert float(b.support_dissipation) == pytest.approx(float(a.support_dissipation), rel=1e-9)


def test_params_and_its_system_are_the_same_run():
    p = nj.Params(alpha=1000.0)
    a, b = nj.simulate(p, t_end=5.0), nj.simulate(p.to_system(), t_end=5.0)
    assert float(a.e_nes) == float(b.e_nes) and int(a.n_steps) == int(b.n_steps)


def _fd(system, name, rel=1e-5, **kw):
    x = float(np.asarray(system.get(name)))
    h = rel * max(abs(x), 0.1)
    e = lambda v: float(nj.simulate(system.replace(**{name: v}), **kw).e_nes)  # noqa: E731
    return (e(x + h) - e(x - h)) / (2 * h)


@pytest.mark.parametrize("case, name", [
    ("LO + NES, harmonic load", "structure.stiffness"),
    ("two NES on the paper's beam", "nes[1].alpha"),
    ("LO + NES, harmonic load", "loads[0].amplitude"),
])  # fmt: skip
@pytest.mark.slow
def test_gradients_of_new_kinds_of_leaves_match_finite_differences(case, name):
    make, _ = CASES[case]
    system = make()
    kw = dict(t_end=20.0, dt=2e-3) if "LO" in case else dict(t_end=2.0, dt=1e-3)
    _, g = nj.e_nes_and_grad(system, wrt=(name,), **kw)
    fd = _fd(system, name, **kw)
    assert float(g[name]) == pytest.approx(fd, rel=1e-4), (name, float(g[name]), fd)


@pytest.mark.slow
def test_leaf_paths_and_paper_aliases_in_maps_and_gradients():
    system = nj.Params().to_system()
    ds = nj.efficiency_map(system, {"nes[0].alpha": [300.0, 900.0], "structure.k1": [100.0, 200.0]}, t_end=1.0,
                           progress=False, lockstep=False)  # fmt: skip  (per-lane clocks: equal to simulate)
    assert ds["e_nes"].dims == ("nes[0].alpha", "structure.k1")
    single = nj.simulate(nj.Params(alpha=900.0, k1=200.0), t_end=1.0)
    assert float(ds["e_nes"].sel({"nes[0].alpha": 900.0, "structure.k1": 200.0})) == pytest.approx(
        float(single.e_nes), rel=1e-12)  # fmt: skip
    _, g1 = nj.e_nes_and_grad(system, wrt=("alpha", "k"), t_end=1.0, dt=1e-3)
    _, g2 = nj.e_nes_and_grad(system, wrt=("nes[0].alpha", "structure.k1", "structure.k2"), t_end=1.0, dt=1e-3)
    assert float(g1["alpha"]) == pytest.approx(float(g2["nes[0].alpha"]), rel=1e-12)
    assert float(g1["k"]) == pytest.approx(float(g2["structure.k1"]) + float(g2["structure.k2"]), rel=1e-12)


def test_lo_nes_energy_threshold_of_targeted_energy_transfer():
    """The classic result: below an impulse threshold the NES is barely engaged and
    E_NES is that of the linear limit (alpha = 0: the damper alone); above it, E_NES
    jumps (targeted energy transfer), then falls as the NES detunes. A batch of
    impulses, one loop."""
    impulses = np.geomspace(0.01, 2.0, 12)
    system = nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.01),
                       nes=[nj.NES(mass=0.05, alpha=1.0, damping=0.002, at="x")],
                       loads=[nj.Impulse(impulse=impulses, at="x")])  # fmt: skip
    e = np.asarray(nj.simulate(system, t_end=300.0).e_nes)
    linear = float(nj.simulate(system.replace(**{"nes[0].alpha": 0.0, "loads[0].impulse": 0.01}), t_end=300.0).e_nes)
    assert abs(e[0] - linear) < 2e-3  # low energy: the linear limit
    jump = int(np.argmax(np.diff(e)))
    assert e[jump + 1] - e[jump] > 0.4  # TET sets in between two impulses
    assert e.max() > 0.7 and e[-1] < e.max() - 0.3  # and fades at high energy


BAD = [
    ("NES off the beam", lambda: nj.System(nj.FreeFreeBeam(), nes=[nj.NES(at=0.7)], loads=PAPER_LOADS), "nes\\[0\\].at"),
    ("NES at an unknown point", lambda: nj.System(nj.Oscillator(), nes=[nj.NES(at="y")], loads=[nj.Impulse()]),
     "unknown point 'y'"),
    ("load at an unknown point", lambda: nj.System(nj.Oscillator(), loads=[nj.Impulse(at="x9")]), "loads\\[0\\].at"),
    ("non-symmetric M", lambda: nj.MatrixStructure(np.array([[1.0, 0.5], [0.0, 1.0]]), np.zeros((2, 2)),
                                                   np.eye(2)), "M must be symmetric"),
    ("non-positive-definite M", lambda: nj.MatrixStructure(np.diag([1.0, -1.0]), np.zeros((2, 2)), np.eye(2)),
     "positive definite"),
    ("negative damping matrix", lambda: nj.MatrixStructure(np.eye(2), -np.eye(2), np.eye(2)), "negative damping"),
    ("negative oscillator damping", lambda: nj.Oscillator(damping=-1.0), "Oscillator.damping"),
    ("negative NES damping", lambda: nj.NES(damping=-0.1), "NES.damping"),
    ("zero NES mass", lambda: nj.NES(mass=0.0), "NES.mass"),
    ("mismatched batch shapes", lambda: nj.System(nj.FreeFreeBeam(k1=np.ones(3)), nes=[nj.NES(alpha=np.ones(4))],
                                                  loads=PAPER_LOADS), "broadcast"),
    ("no loads", lambda: nj.simulate(nj.System(nj.Oscillator(), nes=[nj.NES(at="x")])), "no energy"),
    ("zero loads", lambda: nj.simulate(nj.System(nj.Oscillator(), loads=[nj.Impulse(impulse=0.0)])), "no energy"),
    ("unknown leaf", lambda: lo_nes().replace(**{"nes[0].beta": 1.0}), "unknown leaf"),
    ("sampled times not increasing", lambda: nj.Sampled(t=[0.0, 0.2, 0.1], f=[0.0, 1.0, 0.0]), "increasing"),
    ("harmonic omega 0", lambda: nj.Harmonic(omega=0.0), "omega"),
    ("chain springs count", lambda: nj.Chain(masses=[1.0, 1.0], stiffnesses=[1.0]), "stiffnesses"),
    ("unknown map axis", lambda: nj.efficiency_map(lo_nes(), {"structure.kk": [1.0]}, progress=False), "unknown axis"),
    ("unknown gradient leaf", lambda: nj.e_nes_and_grad(lo_nes(), wrt=("nes[3].alpha",)), "unknown leaf"),
]  # fmt: skip


@pytest.mark.parametrize("what, call, needle", BAD, ids=[b[0] for b in BAD])
def test_bad_input_is_a_value_error_naming_the_field(what, call, needle):
    with pytest.raises(ValueError, match=needle):
        call()


def test_solve_with_forward_and_reverse_adjoints():
    """``solve(system, adjoint=...)``: Forward and Reverse agree to 1e-9 and match
    central differences of fixed-step runs; the written-out NES tangents (mass,
    alpha, damping) and the generic ones (a support stiffness) go through the same
    entry; bad adjoints are named."""
    import dataclasses

    from nesjax.engine import FixedStep, Forward, Reverse

    system = nj.Params(A1=70.0, A2=0.0).to_system(n_modes=3)
    wrt = ("nes[0].alpha", "nes[0].damping", "structure.k1")
    ctl = FixedStep(2e-3)
    fwd = nj.solve(system, t_end=3.0, controller=ctl, adjoint=Forward(wrt))
    rev = nj.solve(system, t_end=3.0, controller=ctl, adjoint=Reverse(wrt))
    assert set(fwd.gradients) == set(wrt)
    for name in wrt:
        assert float(rev.gradients[name]) == pytest.approx(float(fwd.gradients[name]), rel=1e-9)
        base = float(np.asarray(system.get(name)))
        h = 1e-6 * max(abs(base), 1.0)
        f = [float(nj.solve(system.replace(**{name: base + s * h}), t_end=3.0, controller=ctl).e_nes) for s in (1, -1)]
        assert float(fwd.gradients[name]) == pytest.approx((f[0] - f[1]) / (2 * h), rel=1e-5, abs=1e-9)
    assert float(fwd.e_nes) == pytest.approx(float(nj.solve(system, t_end=3.0, controller=ctl).e_nes), abs=1e-12)
    with pytest.raises(ValueError, match="unknown leaf 'nes\\[0\\].colour'"):
        nj.solve(system, adjoint=Forward(("nes[0].colour",)))
    with pytest.raises(TypeError, match="adjoint must be"):
        nj.solve(system, adjoint="forward")
    with pytest.raises(ValueError, match="no error estimate"):
        nj.solve(system, adjoint=Forward(wrt), estimate=True)
    assert dataclasses.replace(Forward(wrt), group_size=1).group_size == 1
