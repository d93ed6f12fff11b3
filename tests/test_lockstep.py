"""Lockstep chunks (the maps' default): lanes that share one clock against independent
references: tight per-lane runs, scipy DOP853 on any System, and per-lane status."""

import numpy as np
import pytest

import nesjax as nj
from nesjax import Params, efficiency_map, simulate
from nesjax.engine import MAX_STEPS
from nesjax.engine.lockstep import structure_shared
from nesjax.physics.system import flatten_batch
from nesjax.reference import reference_solution


def test_lanes_with_their_own_pulses_and_supports_share_a_clock():
    """Designs whose pulses end at different times and whose supports differ (the
    paper's Fig. 5 rule): every lane's breaks are the chunk's step boundaries and the
    propagators are per lane; each point agrees with a tight run of its own."""
    k = np.array([20.0, 60.0, 150.0, 400.0])
    designs = nj.maps.fig5_rule(Params(k1=k, k2=k, alpha=np.array([300.0, 800.0, 1500.0, 570.0]),
                                       xs=np.array([-0.5, 0.0, 0.3, -0.2])))  # fmt: skip
    flat, _ = flatten_batch(designs.to_system())
    assert not structure_shared(flat)
    assert np.unique(designs.T1).size == 4  # four pulse ends
    ds = efficiency_map(designs, t_end=2.0, progress=False)
    assert ds.attrs["lockstep"] == 1 and np.unique(ds.n_steps).size == 1
    for i in range(4):
        one = {f: float(np.broadcast_to(v, (4,))[i]) for f, v in designs.as_dict().items()}
        tight = simulate(Params(**one), t_end=2.0, rtol=1e-5)
        assert abs(float(ds.e_nes[i]) - float(tight.e_nes)) <= max(2 * float(ds.error_estimate[i]), 1e-6)
        assert abs(float(ds.input_work[i]) - float(tight.input_work)) <= 1e-4 * float(tight.input_work)


def test_any_system_map_in_lockstep_matches_dop853():
    """The LO + NES of the targeted-energy-transfer literature over the impulse, through
    the threshold (E_NES jumps from ~0.16 to ~0.7): lockstep points against scipy
    DOP853 at rtol 1e-10 on the same System in physical coordinates."""
    system = nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.01),
                       nes=[nj.NES(mass=0.05, alpha=1.0, damping=0.002, at="x")],
                       loads=[nj.Impulse(impulse=0.5, at="x")])  # fmt: skip
    impulses = np.array([0.2, 0.6, 1.0, 1.6])
    ds = efficiency_map(system, {"loads[0].impulse": impulses}, t_end=100.0, progress=False)
    assert ds.attrs["lockstep"] == 1
    ref = [reference_solution(system.replace(**{"loads[0].impulse": float(v)}), t_end=100.0, rtol=1e-10,
                              atol=1e-13)["e_nes"] for v in impulses]  # fmt: skip
    err = np.abs(ds.e_nes.values - np.array(ref))
    assert np.all((err <= 1e-3) | (ds.status.values != 0))
    assert np.count_nonzero(err <= 1e-3) >= 3
    assert np.ptp(ref) > 0.3  # the sweep crosses the threshold


@pytest.mark.parametrize("scheme", ["yoshida4", "newmark"])
def test_every_lane_reports_a_status_when_the_chunk_runs_out_of_steps(scheme):
    ds = efficiency_map(axes={"alpha": np.array([300.0, 1500.0]), "xs": np.array([-0.5, 0.2])}, t_end=1.0,
                        max_steps=50, progress=False, estimate=False, scheme=scheme)  # fmt: skip
    assert np.all((ds.status.values & MAX_STEPS) != 0)



def test_solve_lockstep_is_the_kernel_a_map_chunk_runs():
    """``solve(batch, lockstep=32)`` is the engine entry of the maps' lockstep chunks:
    a list of four designs (one chunk, no estimate) gives the same numbers bit for bit;
    every lane shares the step count, and each agrees with a tight run of its own
    within the lockstep accuracy (every lane stepped at least as finely as it asks)."""
    from nesjax.engine import EnesController, Forward, SaveAt, solve
    from nesjax.maps.api import LOCKSTEP_BLOCK, LOCKSTEP_RTOL

    designs = Params(alpha=np.array([300.0, 570.0, 900.0, 1500.0]), xs=np.array([-0.5, -0.2, 0.1, 0.4]))
    sol = solve(designs.to_system(), t_end=3.0, controller=EnesController(rtol=LOCKSTEP_RTOL), lockstep=LOCKSTEP_BLOCK)
    ds = efficiency_map(designs, t_end=3.0, estimate=False, refine=0, progress=False)
    np.testing.assert_array_equal(np.asarray(sol.e_nes), ds.e_nes.values)
    np.testing.assert_array_equal(np.asarray(sol.n_steps), ds.n_steps.values)
    assert np.unique(np.asarray(sol.n_steps)).size == 1 and not np.any(np.asarray(sol.status))
    tight = simulate(designs, t_end=3.0, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(sol.e_nes), np.asarray(tight.e_nes), atol=1e-3)
    for bad in (dict(adjoint=Forward(("nes[0].alpha",))), dict(saveat=SaveAt(n=10)), dict(lockstep=-1)):
        with pytest.raises(ValueError, match="lockstep"):
            solve(designs.to_system(), t_end=1.0, **{"lockstep": 32, **bad})


def test_sensitive_points_run_their_second_round_beside_the_first():
    """refine_paired hands round 1 and the sensitive lanes' round 2 to ``run_many``
    together (a sensitive lane cannot settle in round 1); its decisions are those of
    the rounds run one after the other. Synthetic runs: a lane's result depends only on
    the lane and the tolerance, so both orders must give identical outcomes."""
    from nesjax.engine import make_controller
    from nesjax.engine.refine import SENSITIVE, refine_paired

    rng = np.random.default_rng(3)
    n, acc = 40, 1e-3
    truth = rng.uniform(0.2, 0.8, n)
    noise = rng.uniform(-1, 1, (n, 4)) * np.array([1e-2, 3e-4, 1e-4, 3e-5])[None]
    noise[:5, 1] = 4e-3  # five lanes whose round 1 is still off
    ctl = make_controller(rtol=3e-3)
    rtols = {float(ctl.coarse(1 / f).rtol): i for i, f in enumerate((4.0, 16.0, 64.0), start=1)}

    def run(lanes, c):
        k = rtols[float(c.rtol)]
        e = truth[lanes] + noise[lanes, k]
        return {"e_nes": e, "e_nes_companion": e + 0.3 * noise[lanes, k], "status": np.zeros(lanes.size, np.int32)}

    first = {"e_nes": truth + noise[:, 0], "e_nes_companion": truth, "status": np.zeros(n, np.int32)}
    err = np.abs(noise[:, 0])
    calls = []

    def run_many(jobs):
        calls.append([(lanes.copy(), rtols[float(c.rtol)]) for lanes, c in jobs])
        return [run(lanes, c) for lanes, c in jobs]

    ahead = refine_paired(first, err, run, ctl, acc, run_many=run_many)
    plain = refine_paired(first, err, run, ctl, acc)
    sensitive = 2 * err > SENSITIVE * acc
    assert len(calls) == 1 and [k for _, k in calls[0]] == [1, 2]
    np.testing.assert_array_equal(calls[0][1][0], np.flatnonzero(sensitive & (2 * err > acc)))
    for a, b in ((ahead.err, plain.err), (ahead.refinements, plain.refinements), (ahead.unsettled, plain.unsettled),
                 (ahead.results["e_nes"], plain.results["e_nes"])):  # fmt: skip
        np.testing.assert_array_equal(a, b)
    assert np.all(ahead.refinements[sensitive & ~ahead.unsettled] >= 2)


def test_the_run_ahead_is_waited_for_only_after_the_next_round_starts():
    """``run_many`` may return the runs after the first as futures: ``refine_paired``
    starts the rest of round 2 before it waits for the run ahead (so the two run side
    by side), and its decisions are those of plain results; ``side_by_side`` returns
    when the first job is done."""
    import threading

    from nesjax.engine import make_controller
    from nesjax.engine.refine import refine_paired, side_by_side

    n, acc = 12, 1e-3
    truth = np.linspace(0.2, 0.8, n)
    err = np.r_[np.full(4, 0.1), np.full(4, 2e-3), np.full(4, 1e-4)]  # sensitive, refined, settled
    ctl = make_controller(rtol=3e-3)
    round_of = {float(ctl.coarse(1 / f).rtol): k for k, f in enumerate((4.0, 16.0, 64.0), start=1)}
    events = []

    def run(lanes, c):
        k = round_of[float(c.rtol)]
        events.append(("run", k, lanes.size))
        off = np.where((k == 1) & np.isin(lanes, [4, 5]), 3e-3, 0.0)  # lanes 4, 5: round 1 still off
        e = truth[lanes] + off + 1e-5 * (lanes % 3 == 0)
        return {"e_nes": e, "e_nes_companion": e - 1e-6, "status": np.zeros(lanes.size, np.int32)}

    class Later:
        def __init__(self, job):
            self.job = job

        def result(self):
            events.append(("wait",))
            return run(*self.job)

    first = {"e_nes": truth, "e_nes_companion": truth + err, "status": np.zeros(n, np.int32)}
    lazy = refine_paired(first, err, run, ctl, acc, 3, run_many=lambda jobs: [run(*jobs[0]), *map(Later, jobs[1:])])
    assert events == [("run", 1, 8), ("run", 2, 2), ("wait",), ("run", 2, 4), ("run", 3, 2)]
    plain = refine_paired(first, err, run, ctl, acc, 3)
    for a, b in ((lazy.err, plain.err), (lazy.refinements, plain.refinements), (lazy.unsettled, plain.unsettled),
                 (lazy.results["e_nes"], plain.results["e_nes"])):  # fmt: skip
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(lazy.refinements, [2] * 4 + [3] * 2 + [1] * 2 + [0] * 4)
    assert not lazy.unsettled.any()

    gate = threading.Event()
    out = side_by_side(lambda x: x if x == 1 else (gate.wait(30), x)[1], [(1,), (2,)])
    assert out[0] == 1 and not out[1].done()  # the first is back while the second still runs
    gate.set()
    assert out[1].result() == 2


def test_a_refinement_rule_decides_what_is_rerun_and_at_which_tolerances():
    """``Refinement`` carries the rule: with honesty 1 a lane is rerun when its
    estimate (not twice it) exceeds the accuracy; the rounds run at rtol divided by
    the rule's ladder (paired runs) or by powers of its coarse factor (runs on their
    own clocks); a first bound above ``sensitive`` accuracies needs two rounds.
    Synthetic runs: a lane's result depends only on the lane and the tolerance."""
    from nesjax.engine import Refinement, make_controller
    from nesjax.engine.refine import refine_paired, refine_runs

    rng = np.random.default_rng(5)
    n, acc = 30, 1e-3
    truth = rng.uniform(0.2, 0.8, n)
    err0 = np.geomspace(1e-5, 2e-2, n)  # first estimates from far inside to far beyond the accuracy
    ctl = make_controller(rtol=3e-3)
    asked = []

    def run(lanes, c):
        asked.append((lanes.copy(), float(ctl.rtol / c.rtol)))
        e = truth[lanes] + 1e-6
        return {"e_nes": e, "e_nes_companion": e + 1e-6, "status": np.zeros(lanes.size, np.int32)}

    # the first runs' true errors a tenth of their estimates (as measured on the grid)
    first = {"e_nes": truth + 0.1 * err0, "e_nes_companion": truth - 0.9 * err0, "status": np.zeros(n, np.int32)}
    rule = Refinement(accuracy=acc, rounds=3, honesty=1.0, sensitive=4.0, ladder=(2.0, 8.0))
    done = refine_paired(first, err0, run, ctl, rule)
    np.testing.assert_array_equal(asked[0][0], np.flatnonzero(err0 > acc))  # honesty 1: the estimate itself
    assert [f for _, f in asked] == pytest.approx([2.0, 8.0])  # the ladder
    sensitive = err0 > 4.0 * acc
    np.testing.assert_array_equal(asked[1][0], np.flatnonzero(sensitive))  # only sensitive lanes need round 2
    assert np.all(done.refinements[sensitive] == 2) and np.all(done.refinements[(err0 > acc) & ~sensitive] == 1)
    default = refine_paired(first, err0, run, ctl, acc, rounds=3)
    assert np.count_nonzero(default.refinements) > np.count_nonzero(done.refinements)  # honesty 2 refines more
    asked.clear()
    refine_runs(first, err0, run, ctl, Refinement(accuracy=acc, rounds=2, coarse_factor=3.0))
    assert [f for _, f in asked] == pytest.approx([3.0, 9.0])
