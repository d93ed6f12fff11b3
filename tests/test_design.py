"""Gradients of E_NES (forward mode) and the optax design optimiser."""

import json

import jax
import numpy as np
import pytest

import nesjax
from nesjax import Params, simulate
from nesjax.cli import main
from nesjax.design import DESIGN, e_nes_and_grad, make_box, optimize, solve_and_grad

# Points where E_NES is smooth in the design (checked: FD at two step sizes agree).
SMOOTH = [dict(alpha=100.0), dict(A=20.0), dict(cs=0.5), dict(xs=0.2), dict(alpha=200.0, xs=-0.3)]
FIXED = dict(dt=1e-3)  # a fixed step sequence: E_NES is a smooth function of the design


def _batch(changes):
    ps = [Params().replace(**c) for c in changes]
    return Params.tree_unflatten(None, [np.array([getattr(p, n) for p in ps]) for n in nesjax.PARAM_NAMES])


def _central_fd(batch, name, rel, **kw):
    """Central differences, second-order one-sided where xs sits on the beam's end."""
    x = np.asarray(getattr(batch, name))
    h = rel * np.maximum(np.abs(x), 0.1)
    e = lambda v: np.asarray(simulate(batch.replace(**{name: v}), **kw).e_nes)  # noqa: E731
    if name == "xs" and np.any(np.abs(x) + h > 0.5):
        inward = -np.sign(x)
        f0, f1, f2 = e(x), e(x + inward * h), e(x + 2 * inward * h)
        return inward * (-3 * f0 + 4 * f1 - f2) / (2 * h)
    return (e(x + h) - e(x - h)) / (2 * h)


@pytest.mark.slow
def test_gradient_matches_finite_differences_at_smooth_points():
    batch = _batch(SMOOTH)
    sol, grad = solve_and_grad(batch, **FIXED)
    assert np.all(np.asarray(sol.status) == 0)
    for name in DESIGN:
        fd = _central_fd(batch, name, 1e-5, **FIXED)
        g = np.asarray(grad[name])
        rel = np.abs(g - fd) / np.abs(fd)
        assert np.all(rel <= 1e-3), (name, g, fd, rel)


@pytest.mark.slow
def test_adaptive_gradient_converges_to_the_fixed_step_one():
    """The adaptive run's gradient (dt frozen) is that of its own step sequence; at a
    tight tolerance it approaches the fine fixed-step gradient."""
    p = Params().replace(alpha=100.0)
    _, g_fine = e_nes_and_grad(p, dt=2.5e-4)
    _, g_adapt = e_nes_and_grad(p, rtol=1e-3)
    for name in DESIGN:
        assert abs(float(g_adapt[name]) - float(g_fine[name])) <= 1e-2 * abs(float(g_fine[name])), name


@pytest.mark.slow
def test_batched_and_vmapped_gradients_equal_single_ones():
    changes = SMOOTH[:3]
    batch = _batch(changes)
    e_b, g_b = e_nes_and_grad(batch, t_end=5.0, **FIXED)
    e_v, g_v = jax.vmap(lambda p: e_nes_and_grad(p, t_end=5.0, **FIXED))(batch)
    for i, c in enumerate(changes):
        e_1, g_1 = e_nes_and_grad(Params().replace(**c), t_end=5.0, **FIXED)
        np.testing.assert_allclose(float(e_b[i]), float(e_1), rtol=1e-12)
        np.testing.assert_allclose(float(e_v[i]), float(e_1), rtol=1e-12)
        for name in DESIGN:
            np.testing.assert_allclose(float(g_b[name][i]), float(g_1[name]), rtol=1e-9, atol=1e-14)
            np.testing.assert_allclose(float(g_v[name][i]), float(g_1[name]), rtol=1e-9, atol=1e-14)


@pytest.mark.slow
def test_support_and_load_gradients_match_finite_differences():
    """wrt may name any parameter: supports (through the eigenbasis) and loads too."""
    p = Params().replace(alpha=100.0)
    wrt = ("k1", "c2", "A1", "T2")
    _, g = e_nes_and_grad(p, wrt, t_end=5.0, **FIXED)
    batch = _batch([dict(alpha=100.0)])
    for name in wrt:
        fd = float(_central_fd(batch, name, 1e-5, t_end=5.0, **FIXED)[0])
        assert abs(float(g[name]) - fd) <= 1e-4 * abs(fd), (name, float(g[name]), fd)


def test_bad_gradient_arguments():
    with pytest.raises(ValueError, match="'kappa'"):
        e_nes_and_grad(Params(), wrt=("kappa",))
    with pytest.raises(ValueError, match="twice"):
        e_nes_and_grad(Params(), wrt=("ms", "ms"))
    with pytest.raises(ValueError, match="t_end"):
        e_nes_and_grad(Params(), t_end=-1.0)
    with pytest.raises(ValueError, match="n_samples"):
        e_nes_and_grad(Params(), n_samples=10)


@pytest.mark.parametrize(
    "bounds, match",
    [
        ({"alpha": (100.0, 100.0)}, "min"),
        ({"alpha": (200.0, 100.0)}, "min"),
        ({"mass": (0.01, 0.1)}, "'mass'"),
        ({"cs": (0.01, float("nan"))}, "finite"),
        ({"xs": (-0.7, 0.5)}, "beam"),
        ({"ms": (0.0, 0.1)}, "> 0"),
        ({"ms": "small"}, "pair"),
    ],
)
def test_bad_bounds_are_clear_errors(bounds, match):
    with pytest.raises(ValueError, match=match):
        optimize(Params(), bounds=bounds, steps=1, starts=1, progress=False)


def test_bad_optimizer_arguments():
    with pytest.raises(ValueError, match="not in design"):
        make_box(("alpha",), {"xs": (-0.5, 0.5)})
    with pytest.raises(ValueError, match="objective"):
        optimize(Params(), objective="max", steps=1, starts=1)
    with pytest.raises(ValueError, match="steps"):
        optimize(Params(), steps=0, starts=1)
    with pytest.raises(ValueError, match="starts"):
        optimize(Params(), steps=1, starts=0)
    with pytest.raises(ValueError, match="amplitudes"):
        optimize(Params(), objective="robust", amplitudes=[-1.0], steps=1, starts=1)
    with pytest.raises(ValueError, match="t_end"):
        optimize(Params(), t_end=0.0, steps=1, starts=1)


def test_sobol_starts_of_any_count_are_the_sequence_prefix_without_a_warning():
    import warnings

    from scipy.stats import qmc

    from nesjax.design import _starts

    box = make_box(("alpha", "xs"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # scipy warns when n is not a power of two
        u = _starts(box, 3, seed=7)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        expected = qmc.Sobol(2, scramble=True, seed=7).random(3)
    np.testing.assert_array_equal(u, np.clip(expected, 0.0, 1.0))


def test_box_maps_alpha_in_log_space_and_round_trips():
    box = make_box(DESIGN)
    x = np.array([[0.05, 300.0, 0.2, 0.1]])
    np.testing.assert_allclose(box.from_unit(box.to_unit(x)), x, rtol=1e-12)
    mid = box.from_unit(np.full((1, 4), 0.5))[0]
    np.testing.assert_allclose(mid[1], np.sqrt(10.0 * 1e4), rtol=1e-12)  # geometric middle


@pytest.mark.slow
def test_optimizer_improves_a_poor_start_and_keeps_the_bounds():
    bounds = {"alpha": (20.0, 2000.0), "xs": (-0.5, 0.3)}
    res = optimize(Params(), design=("alpha", "xs"), bounds=bounds, starts=[[30.0, 0.25], [1500.0, -0.45]],
                   steps=6, t_end=5.0, progress=False)  # fmt: skip
    h = res.history
    for name, (lo, hi) in bounds.items():
        v = np.asarray(h[name].values)
        assert np.all((v >= lo) & (v <= hi)), name
    obj = np.asarray(h["objective"].values)
    assert obj[-1, 0] > obj[0, 0] + 0.05  # the poor start (E_NES about 0.1) climbs
    assert res.n_simulations == 7 * 2
    # the reported optimum is the best evaluation, and reproduces
    assert res.objective == pytest.approx(np.max(obj))
    e = float(simulate(res.params, t_end=5.0).e_nes)
    assert e == pytest.approx(res.e_nes, abs=1e-12)
    assert np.all(np.asarray(h["status"].values) == 0)


@pytest.mark.slow
def test_robust_objective_is_the_mean_over_amplitudes():
    amps = np.array([30.0, 70.0, 110.0])
    res = optimize(Params(), design=("alpha",), objective="robust", amplitudes=amps, starts=[[570.0]],
                   steps=1, t_end=3.0, progress=False)  # fmt: skip
    e = np.asarray(res.history["e_nes"].values)  # (iteration, start, amplitude)
    direct = np.asarray(simulate(Params().replace(A=amps), t_end=3.0, lockstep=False).e_nes)
    np.testing.assert_allclose(e[0, 0], direct, rtol=1e-10)
    np.testing.assert_allclose(res.history["objective"].values[0, 0], direct.mean(), rtol=1e-10)


@pytest.mark.slow
def test_cli_optimize_json_and_plot(tmp_path, capsys):
    plot = tmp_path / "opt.png"
    rc = main(["optimize", "--design", "alpha,xs", "--bounds", "alpha=100:1000", "--starts", "2", "--steps", "2",
               "--t-end", "2", "--quiet", "--json", "--plot", str(plot), "--map-grid", "4:3",
               "--out", str(tmp_path / "h.nc")])  # fmt: skip
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["design"]) == {"alpha", "xs"}
    assert 100.0 <= out["design"]["alpha"] <= 1000.0
    assert np.asarray(out["history"]["alpha"]).shape == (3, 2)
    assert out["n_simulations"] == 6
    assert plot.stat().st_size > 10_000
    assert (tmp_path / "h.nc").exists()


def test_cli_optimize_bad_flags(capsys):
    assert main(["optimize", "--bounds", "alpha=5", "--quiet"]) == 2
    assert "NAME=LO:HI" in capsys.readouterr().err
    assert main(["optimize", "--robust", "1:2", "--quiet"]) == 2
    assert "A_MIN:A_MAX:N" in capsys.readouterr().err


@pytest.mark.slow
def test_interrupted_optimisation_resumes_from_its_checkpoint(tmp_path, monkeypatch):
    import nesjax.design as design

    kw = dict(design=("alpha", "xs"), starts=2, steps=3, t_end=2.0, progress=False)
    ref = optimize(Params(), **kw)
    ckpt = tmp_path / "opt.npz"
    real, calls = design.solve_and_grad, []

    def dies_on_third(*a, **k):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(design, "solve_and_grad", dies_on_third)
    with pytest.raises(KeyboardInterrupt):
        optimize(Params(), checkpoint=ckpt, **kw)
    monkeypatch.setattr(design, "solve_and_grad", real)
    calls.clear()
    counted = lambda *a, **k: (calls.append(1), real(*a, **k))[1]  # noqa: E731
    monkeypatch.setattr(design, "solve_and_grad", counted)
    res = optimize(Params(), checkpoint=ckpt, **kw)
    assert len(calls) == 2  # iterations 2 and 3 only: 0 and 1 came from the checkpoint
    for name in ("alpha", "xs", "objective", "grad_unit"):
        np.testing.assert_array_equal(res.history[name].values, ref.history[name].values)
    with pytest.raises(ValueError, match="other settings"):
        optimize(Params(), checkpoint=ckpt, **{**kw, "steps": 4})


REVERSE_WRT = ("ms", "alpha", "cs", "xs", "k1", "A2")
REVERSE_FIXED = dict(dt=1e-3, t_end=5.0)


def _record_tapes(monkeypatch) -> list[int]:
    """The tape lengths reverse mode runs with, from here on (no remembered lengths)."""
    import nesjax.engine.sensitivities as sens

    tapes = []
    real = sens.reverse_gradients

    def spy(flat, wrt, controller, opts, static, n_tape):
        tapes.append(n_tape)
        return real(flat, wrt, controller, opts, static, n_tape)

    monkeypatch.setattr(sens, "_tape_sizes", {})
    monkeypatch.setattr(sens, "reverse_gradients", spy)
    return tapes


@pytest.mark.parametrize("options", [REVERSE_FIXED, dict(t_end=5.0)], ids=["fixed", "adaptive"])
@pytest.mark.slow
def test_reverse_mode_equals_forward_mode(options, monkeypatch):
    batch = _batch(SMOOTH[:3])
    wrt = REVERSE_WRT
    tapes = _record_tapes(monkeypatch)
    sol_f, g_f = solve_and_grad(batch, wrt, mode="forward", **options)
    sol_r, g_r = solve_and_grad(batch, wrt, mode="reverse", **options)
    assert len(tapes) == 1, tapes  # the first tape length held every step: one reverse program
    assert tapes[0] >= int(np.max(np.asarray(sol_f.n_steps)))
    np.testing.assert_allclose(np.asarray(sol_r.e_nes), np.asarray(sol_f.e_nes), rtol=1e-12)
    for name in wrt:
        np.testing.assert_allclose(np.asarray(g_r[name]), np.asarray(g_f[name]), rtol=1e-9, atol=1e-14)


@pytest.mark.slow
def test_reverse_mode_grows_a_short_tape(monkeypatch):
    """The batch, leaves and options of test_reverse_mode_equals_forward_mode[fixed]:
    the same compiled programs, bar the short tape's."""
    import nesjax.engine.sensitivities as sens

    batch = _batch(SMOOTH[:3])
    _, g_f = solve_and_grad(batch, REVERSE_WRT, mode="forward", **REVERSE_FIXED)
    sizes = _record_tapes(monkeypatch)
    monkeypatch.setattr(sens, "_initial_tape", lambda *a: 1024)  # too short for 5000 steps
    _, g_r = solve_and_grad(batch, REVERSE_WRT, mode="reverse", **REVERSE_FIXED)
    assert sizes == [1024, 8192]
    for name in REVERSE_WRT:
        np.testing.assert_allclose(np.asarray(g_r[name]), np.asarray(g_f[name]), rtol=1e-9, atol=1e-14)
    with pytest.raises(ValueError, match="mode"):
        solve_and_grad(batch, mode="sideways")


@pytest.mark.parametrize(
    "options",
    [dict(dt=1e-3, t_end=4.0), dict(t_end=4.0), dict(scheme="newmark", t_end=2.0, rtol=1e-4)],
    ids=["fixed", "adaptive", "newmark-adaptive"],
)
@pytest.mark.slow
def test_written_out_sensitivities_equal_jvp(options):
    """The default forward mode for the design parameters carries hand-written step
    sensitivities; they must equal jax.jvp through the same loop."""
    from nesjax.engine import make_controller
    from nesjax.engine.schemes import make_scheme
    from nesjax.engine.sensitivities import FAST, jvp_gradients, written_out_gradients
    from nesjax.engine.solve import SaveAt, plan

    batch = _batch(SMOOTH[:3])
    opts = dict(options)
    t_end, scheme = opts.pop("t_end"), make_scheme(opts.pop("scheme", "yoshida4"))
    flat, _, ctrl, o, static = plan(batch.to_system(), t_end=t_end, scheme=scheme, controller=make_controller(**opts),
                                    saveat=SaveAt(), max_steps=None)  # fmt: skip
    names = dict(zip(DESIGN, FAST))  # ms, alpha, cs, xs -> nes[0].mass, .alpha, .damping, .at
    sol_s, g_s = written_out_gradients(flat, FAST, ctrl, o, static)
    sol_j, g_j = jvp_gradients(flat, FAST, ctrl, o, static)
    g_s = {n: g_s[names[n]] for n in DESIGN}
    g_j = {n: g_j[names[n]] for n in DESIGN}
    np.testing.assert_allclose(np.asarray(sol_s.e_nes), np.asarray(sol_j.e_nes), rtol=1e-12)
    for name in DESIGN:
        np.testing.assert_allclose(np.asarray(g_s[name]), np.asarray(g_j[name]), rtol=1e-8, atol=1e-14)
    # a subset in another order, and other stackings of the tangents, give the same
    # columns (to round-off: other fusions of the same arithmetic)
    variants = [(("xs", "ms"), 0)]
    if options == dict(t_end=4.0):  # the default path: every stacking (compiles are slow)
        variants += [(("cs", "xs", "alpha"), 0), (DESIGN, 1), (DESIGN, 4)]
    for wrt, group in variants:
        _, g_sub = written_out_gradients(flat, tuple(names[n] for n in wrt), ctrl, o, static, group)
        for name in wrt:
            np.testing.assert_allclose(np.asarray(g_sub[names[name]]), np.asarray(g_s[name]), rtol=1e-10,
                                       err_msg=f"{wrt} {group}")  # fmt: skip
