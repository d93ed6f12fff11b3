"""Error estimates and refinement: when a run's E_NES can be vouched for.

A run's estimate is |E_NES(run) - E_NES(companion)|, the companion being coarser by
``COARSE_FACTOR`` (rtol x 4 and dt_max x 4^(1/order), so that a run pinned at dt_max
is compared with a coarser one too). Where E_NES is rough in the parameters (the
response changes branch), two runs can agree by luck, so a run is vouched for only
when ``HONESTY`` times its estimate is within the accuracy, and a run that is not
is rerun finer (rtol / 4 and dt_max / 4^(1/order) per round, all such lanes batched)
until two successive refinements agree; the first refinement only says the original
run was off, never that the refined one is right.

Host-side and callback-driven: ``simulate`` reruns lanes of a flat system, maps
rerun chunks of points through their store; both call ``refine_runs``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from nesjax import checks
from nesjax.engine.solution import FAILED, INACCURATE

COARSE_FACTOR = 4.0  # an estimate's companion run: rtol x 4 (adaptive) or dt x 2 (fixed)
DEFAULT_ACCURACY = 1e-3  # E_NES error bounds above it set INACCURATE
HONESTY = 2.0  # a run's error bound: HONESTY x its estimate (true <= 2 x estimate, measured)
MAX_REFINE = 2  # refinement rounds of a run whose bound exceeds the accuracy (deeper rounds mostly flag
# hypersensitive points at many times the cost: a round at rtol / 64 takes ~6x the steps)
PAIRED_LADDER = (4.0, 16.0, 64.0)  # refine_paired: round k runs at rtol / PAIRED_LADDER[k - 1]
SENSITIVE = 5.0  # a first error bound above this many accuracies marks a sensitive point (refine_paired)


@checks.keywords
@dataclasses.dataclass(frozen=True)
class Refinement:
    """The estimate-and-refine rule: when a run's E_NES is vouched for, and what is
    rerun when it is not. ``solve``, ``simulate`` and ``efficiency_map`` take one as
    ``refine=`` (their ``accuracy`` and integer ``refine`` keywords are its shortcut:
    ``Refinement(accuracy=a, rounds=r)``).

    Attributes:
        accuracy: the E_NES accuracy wanted.
        rounds: most refinement rounds of a run that cannot be vouched for (0: flag only).
        honesty: a run's error bound is ``honesty`` x its estimate (measured: the
            true error is within 2 x the estimate at 98 % of the 16 x 16 reference
            grid's points); the bound must be within ``accuracy``.
        sensitive: a first bound above this many accuracies marks a sensitive point,
            which needs two agreeing rounds (runs with their own companion).
        ladder: runs with their own companion: round k at rtol / ``ladder[k - 1]``
            (the last entry repeats).
        coarse_factor: runs on their own clocks: the companion at rtol x
            ``coarse_factor`` (dt x 2 for fixed steps), round k at rtol /
            ``coarse_factor**k``.
    """

    accuracy: float = DEFAULT_ACCURACY
    rounds: int = MAX_REFINE
    honesty: float = HONESTY
    sensitive: float = SENSITIVE
    ladder: tuple[float, ...] = PAIRED_LADDER
    coarse_factor: float = COARSE_FACTOR

    def __post_init__(self):
        def put(name, value):  # frozen: the checked values replace the given ones
            object.__setattr__(self, name, value)

        put("accuracy", checks.positive("Refinement.accuracy", self.accuracy))
        put("rounds", checks.count("Refinement.rounds", self.rounds, 0, 8))
        put("honesty", checks.threshold("Refinement.honesty", self.honesty, 0.0, np.inf))
        put("sensitive", checks.threshold("Refinement.sensitive", self.sensitive, 0.0, np.inf))
        put("coarse_factor", checks.threshold("Refinement.coarse_factor", self.coarse_factor, 1.0, np.inf))
        try:
            ladder = tuple(float(x) for x in self.ladder)
        except (TypeError, ValueError):
            ladder = ()
        rising = all(b > a for a, b in zip(ladder, ladder[1:]))
        if not ladder or not np.all(np.isfinite(ladder)) or ladder[0] <= 1 or not rising:
            raise ValueError(f"Refinement.ladder must be increasing finite factors > 1, got {self.ladder!r}")
        put("ladder", ladder)


def as_rule(accuracy, rounds: int | None = None) -> Refinement:
    """A ``Refinement`` from one (its rounds replaced by ``rounds`` when given), or
    from an accuracy (with ``rounds``, default ``MAX_REFINE``)."""
    if isinstance(accuracy, Refinement):
        return accuracy if rounds is None else dataclasses.replace(accuracy, rounds=rounds)
    return Refinement(accuracy=accuracy, rounds=MAX_REFINE if rounds is None else rounds)


def rule_from(refine, accuracy, default_rounds: int) -> Refinement:
    """The rule of a face's ``refine`` (rounds or a ``Refinement``) and ``accuracy``
    keywords (None: the default); a ``Refinement`` carries its own accuracy, so
    ``accuracy`` must then be left at its default or equal it."""
    accuracy = DEFAULT_ACCURACY if accuracy is None else checks.positive("accuracy", accuracy)
    if isinstance(refine, Refinement):
        if accuracy not in (DEFAULT_ACCURACY, refine.accuracy):
            raise ValueError(f"accuracy={accuracy!r} beside refine=Refinement(accuracy={refine.accuracy!r}): give the "
                             "accuracy in the Refinement")  # fmt: skip
        return refine
    return as_rule(accuracy, default_rounds if refine is None else checks.count("refine", refine, 0, 8))


def unverified(err, status, accuracy: float | Refinement, e_nes=None):
    """Where the estimate cannot vouch for E_NES within ``accuracy``: the error bound
    ``honesty * err`` (``HONESTY`` by default) above it, no finite estimate, or (with
    ``e_nes``) an estimate that is exactly zero for a nonzero E_NES (the two runs took
    the very same steps, as when every step is pinned to a load's sample times: their
    agreement vouches for nothing); failed runs say so already.

    Args:
        err: error estimates (NaN where not computed counts as unverified).
        status: the runs' status words.
        accuracy: the wanted E_NES accuracy, or a ``Refinement``.
        e_nes: the runs' E_NES, for the exact-zero rule.

    Returns:
        A boolean array of err's shape.
    """
    xp = _xp(err, status)
    rule = as_rule(accuracy)
    bad = (rule.honesty * err > rule.accuracy) | ~xp.isfinite(err)
    if e_nes is not None:
        bad = bad | ((err == 0) & (xp.asarray(e_nes) != 0))
    return bad & ((status & FAILED) == 0)


def flag(err, status, accuracy: float | Refinement, e_nes=None):
    """``status`` with INACCURATE where ``unverified``."""
    xp = _xp(err, status)
    return status | xp.where(unverified(err, status, accuracy, e_nes), INACCURATE, 0).astype(status.dtype)


def _xp(*arrays):
    import jax
    import jax.numpy as jnp

    return jnp if any(isinstance(a, jax.core.Tracer) for a in arrays) else np


class Refined(NamedTuple):
    """What refinement did.

    Attributes:
        results: the runs' results, refined lanes replaced by their finest good run.
        err: the estimates: for refined lanes the last difference between rounds.
        refinements: rounds per lane (0: none needed).
        unsettled: lanes whose successive refinements never agreed (flag them).
    """

    results: dict
    err: np.ndarray
    refinements: np.ndarray
    unsettled: np.ndarray


def refine_runs(results: dict, err: np.ndarray, run: Callable, controller, accuracy: float | Refinement,
           rounds: int | None = None) -> Refined:  # fmt: skip
    """Rerun the unverified lanes at ``controller.coarse(1 / 4**k)``, k = 1 .. rounds
    (the rule's ``coarse_factor``, 4 by default, for the 4).

    A lane is settled when two successive refinements (k >= 2) agree within
    ``accuracy / HONESTY``. A refined run that fails keeps the lane's previous result,
    unsettled. Lanes left after the last round are unsettled; they keep their finest
    run.

    Args:
        results: lanes-first arrays, at least ``e_nes`` and ``status``.
        err: the lanes' estimates.
        run: ``run(lanes, controller) -> dict`` of the same arrays for those lanes.
        controller: the original run's (adaptive) controller.
        accuracy: the wanted E_NES accuracy, or a ``Refinement`` (the rule).
        rounds: most refinement rounds (default: the rule's).

    Returns:
        A ``Refined``.
    """
    rule = as_rule(accuracy, rounds)
    results = {k: np.array(v, copy=True) for k, v in results.items()}
    err = np.array(err, float, copy=True)
    n = err.shape[0]
    refinements = np.zeros(n, np.int32)
    unsettled = np.zeros(n, bool)
    # an estimate that is exactly zero (every step pinned to a load's sample times, so
    # the companion took the very same steps): a finer tolerance pins them again, so
    # such lanes are flagged without rerunning
    pinned = (err == 0) & (np.asarray(results["e_nes"]) != 0)
    todo = np.flatnonzero(unverified(err, results["status"], rule, results["e_nes"]) & ~pinned)
    unsettled[pinned] = True
    for k in range(1, rule.rounds + 1):
        if not todo.size:
            break
        res = run(todo, controller.coarse(rule.coarse_factor**-k))
        good = (np.asarray(res["status"]) & FAILED) == 0
        unsettled[todo[~good]] = True
        keep, res = todo[good], {f: np.asarray(v)[good] for f, v in res.items()}
        diff = np.abs(res["e_nes"] - results["e_nes"][keep])
        err[keep] = diff
        for f, v in res.items():
            results[f][keep] = v
        refinements[keep] = k
        settled = (k >= 2) & (rule.honesty * diff <= rule.accuracy) & ~((diff == 0) & (res["e_nes"] != 0))
        todo = keep[~settled]
    unsettled[todo] = True
    return Refined(results, err, refinements, unsettled)


def refine_paired(results: dict, err: np.ndarray, run: Callable, controller, accuracy: float | Refinement,
                  rounds: int | None = None, run_many: Callable | None = None) -> Refined:  # fmt: skip
    """Refinement of runs that carry their own companion (lockstep runs with the same
    run at twice the step, ``e_nes_companion``): rerun the unverified lanes at
    ``controller.coarse(1 / ladder[k - 1])``, k = 1 .. rounds (the rule's ``ladder``:
    4, 16, 64 by default).

    A lane settles at round k when two independent checks vouch for it: the new run's
    own estimate (its difference from its companion) and its agreement with the
    previous run (the first pass for k = 1), each times ``HONESTY`` within
    ``accuracy``. The first says the new run is converged in its step size; the second
    that the previous pair was not two runs of one step-size sequence that are the
    same kind of wrong (on the wrong side of a sensitive point such a pair can agree),
    and at a hypersensitive point, where every affordable run lands at random within
    a band wider than the accuracy, three runs must agree, not two. A point whose first
    error bound exceeds ``SENSITIVE`` accuracies needs two rounds: at a branch point
    the runs of a whole range of step sizes can sit on the same wrong branch, and
    agree. The estimate is
    the larger difference. A refined run that fails keeps the previous result,
    unsettled; lanes left after the last round are unsettled and keep their finest run.

    A sensitive point cannot settle in round 1, so its round-2 run does not wait for
    round 1: the two are handed to ``run_many`` together (run side by side, e.g. on
    two cores); the rules are those of the rounds run one after the other (a round's
    lanes may then run in two groups, and lockstep results depend, within their
    estimates, on the group).

    Args:
        results: lanes-first arrays, at least ``e_nes``, ``e_nes_companion`` and ``status``.
        err: the lanes' estimates.
        run: ``run(lanes, controller) -> dict`` of the same arrays for those lanes.
        controller: the original run's (adaptive) controller.
        accuracy: the wanted E_NES accuracy, or a ``Refinement`` (the rule: its
            ``honesty``, ``sensitive`` and ``ladder``).
        rounds: most refinement rounds (default: the rule's).
        run_many: ``run_many([(lanes, controller), ...]) -> [dict, ...]``, the runs
            of several rounds at once (default: one after the other with ``run``);
            all but the first may be futures (``.result()``), waited for only when
            their round comes.

    Returns:
        A ``Refined``.
    """
    rule = as_rule(accuracy, rounds)
    rounds, ladder_ = rule.rounds, rule.ladder
    run_many = run_many or (lambda jobs: [run(lanes, ctl) for lanes, ctl in jobs])
    results = {k: np.array(v, copy=True) for k, v in results.items()}
    err = np.array(err, float, copy=True)
    n = err.shape[0]
    refinements = np.zeros(n, np.int32)
    unsettled = np.zeros(n, bool)
    todo = np.flatnonzero(unverified(err, results["status"], rule, results["e_nes"]))
    # A first disagreement far beyond the accuracy marks a sensitive point: one
    # agreeing refinement is not enough there (the runs of a range of step sizes can
    # all sit on the same wrong branch), two successive ones must agree.
    sensitive = rule.honesty * err > rule.sensitive * rule.accuracy

    def ladder(k: int):
        return controller.coarse(1.0 / ladder_[min(k, len(ladder_)) - 1])

    ahead = None  # (lanes, results) of the next round, run beside this one
    for k in range(1, rounds + 1):
        if not todo.size:
            break
        early = todo[sensitive[todo]] if k == 1 and rounds >= 2 else todo[:0]
        if ahead is not None:
            res = _with_ahead(todo, ahead, lambda lanes, k=k: run(lanes, ladder(k)))
            ahead = None
        elif early.size:
            res, res_next = run_many([(todo, ladder(k)), (early, ladder(k + 1))])
            ahead = (early, res_next)
        else:
            res = run(todo, ladder(k))
        good = (np.asarray(res["status"]) & FAILED) == 0
        unsettled[todo[~good]] = True
        keep, res = todo[good], {f: np.asarray(v)[good] for f, v in res.items()}
        agree = np.abs(res["e_nes"] - results["e_nes"][keep])
        own = np.abs(res["e_nes"] - res["e_nes_companion"])
        err[keep] = np.maximum(own, agree)
        degenerate = (own == 0) & (res["e_nes"] != 0)
        for f, v in res.items():
            results[f][keep] = v
        refinements[keep] = k
        vouched = (rule.honesty * err[keep] <= rule.accuracy) & ~degenerate & ((k >= 2) | ~sensitive[keep])
        todo = keep[~vouched]
    if ahead is not None:  # its lanes failed the round before: nothing waits on it, but it ends here
        resolved(ahead[1])
    unsettled[todo] = True
    return Refined(results, err, refinements, unsettled)


def side_by_side(run: Callable, jobs: list) -> list:
    """``[run(*job) for job in jobs]``, one thread per job (JAX dispatch is
    thread-safe and each thread waits on its own results): the ``run_many`` of
    ``refine_paired`` that keeps both cores of a small machine busy. Returns when
    the first job is done: the others as ``concurrent.futures.Future``s, so the
    round that waits on the first starts beside them."""
    from concurrent.futures import ThreadPoolExecutor

    pool = ThreadPoolExecutor(len(jobs))
    futures = [pool.submit(run, *job) for job in jobs]
    pool.shutdown(wait=False)
    return [futures[0].result(), *futures[1:]]


def resolved(value):
    """A run's results, waited for where they are a future (``.result()``)."""
    return value.result() if hasattr(value, "result") and callable(value.result) else value


def _with_ahead(todo: np.ndarray, ahead: tuple, run: Callable) -> dict:
    """The results of the lanes ``todo``: those run ahead taken from ``ahead`` (lanes,
    results), the others run now."""
    lanes, res_ahead = ahead
    pos = {int(lane): i for i, lane in enumerate(lanes)}
    have = np.array([int(lane) in pos for lane in todo], bool)
    rest = run(todo[~have]) if np.any(~have) else None  # beside the run ahead, if it is still going
    res_ahead = resolved(res_ahead)
    out = {}
    for f, v in res_ahead.items():
        v = np.asarray(v)
        col = np.empty((todo.size, *v.shape[1:]), v.dtype)
        col[have] = v[[pos[int(lane)] for lane in todo[have]]]
        if rest is not None:
            col[~have] = np.asarray(rest[f])
        out[f] = col
    return out


def final_status(status: np.ndarray, err: np.ndarray, unsettled: np.ndarray, accuracy: float | Refinement,
                 e_nes=None) -> np.ndarray:  # fmt: skip
    """Status words after refinement: INACCURATE where unverified or unsettled."""
    status = np.asarray(status) & ~INACCURATE
    bad = unverified(err, status, accuracy, e_nes) | (unsettled & ((status & FAILED) == 0))
    return status | np.where(bad, INACCURATE, 0).astype(status.dtype)
