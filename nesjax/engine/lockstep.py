"""Lockstep integration: one step-size sequence shared by every lane of a chunk.

The per-lane loop (``nesjax.engine.solve.run_loops``) gives every lane its own t and
dt: the propagators R(h), D(h) of the modal step are then computed per mode *and per
lane* in every substep, each lane is accepted or rejected on its own (masked
updates), and the loop runs until the slowest lane is done. In lockstep the lanes of
a chunk share t and h:

* the controller takes the worst lane's error ratio (the E_NES-tied measure of
  ``EnesController.error_ratio``), so every lane is integrated at least as finely as
  it would have been alone;
* the propagators of a step size (``stepper.Propagator``) are made once per controller
  decision and serve every substep of a block of ``Static.block`` steps; when the
  lanes share the linear structure (``Static.shared_structure``: maps over NES
  parameters, placement, load amplitudes), R(h) and D(h) are once per mode for all
  lanes, otherwise (maps over the supports) per mode and lane;
* the controller's work and the embedded step are paid once per block;
* the loop's bookkeeping (t, h, break times, acceptance) is scalar.

What sharing costs: a lane is stepped where the chunk's worst lane needs it. Each lane
records ``n_wanted``, the steps its own error would have asked for (the sum over steps
of h / the lane's own next step); ``efficiency_map`` sorts points by it so that the
lanes of a chunk want similar steps.

Every lane's load break times (pulse starts and ends) are step boundaries of the whole
chunk, so lanes whose loads differ in timing share a clock too. Lockstep runs keep no
time series and carry no sensitivities (maps need neither). A point's E_NES depends
(within its error estimate) on the other points of its chunk: results are
reproducible for the same chunks, not bit-identical across chunkings.

Faults stay per lane: a lane whose step fails at the floor dt_min (non-finite,
Newton) is retired with its status bit, and the chunk goes on without it.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nesjax.engine.solution import DT_MIN, MAX_STEPS, NEWTON_FAILED, NONFINITE, OK
from nesjax.engine.stepper import StepState, initial_state, propagator, substep
from nesjax.physics.loads import DENSE_SEARCH, next_break

MAX_BLOCK = 4096  # most steps per controller decision (a block is one unrolled scan of that length)
REFINE_BLOCK = 128  # lockstep refinement rounds: few lanes and many steps, so a decision costs several steps


class LockLoop(NamedTuple):
    """The lockstep loop state: the lanes' packed state, the shared clock (shape (1,)),
    and per-lane statistics."""

    state: StepState
    t: Any  # (1,) the chunk's time
    h: Any  # (1,) the proposed next step
    trips: Any  # () steps attempted by the chunk (a block counts its steps)
    n_steps: Any  # (lanes,)
    n_rejected: Any  # (lanes,)
    status: Any  # (lanes,)
    err_sum: Any  # (lanes,)
    n_wanted: Any  # (lanes,) steps the lane alone would have asked for
    comp: Any = ()  # the companions' states (``Static.companion``): the same run at 2, 4, ... times the step


def structure_shared(flat) -> bool:
    """Whether every lane of a flat (lanes-first, concrete) system has the same
    structure (then its modal propagators are computed once per mode)."""
    leaves = jax.tree_util.tree_leaves(flat.structure)
    return all(np.all(np.asarray(a) == np.asarray(a)[:1]) for a in leaves)


def run_lockstep(flat, controller, opts, static, run):
    """Both loops (forced, free) of a flat system in lockstep; returns the final
    ``LockLoop`` (``run``: the per-run data of ``solve.prepare_run``)."""
    layout = static.layout
    state0 = initial_state(run.modal, layout)
    lanes = state0.t.shape
    zi, zf = jnp.zeros(lanes, jnp.int32), jnp.zeros(lanes)
    one = jnp.ones((1,))
    init = LockLoop(state=state0, t=0.0 * one, h=controller.dt0 * one, trips=jnp.zeros((), jnp.int32),
                    n_steps=zi, n_rejected=zi, status=zi, err_sum=zf, n_wanted=zf,
                    comp=tuple(state0 for _ in static.companion))  # fmt: skip
    t_end = jnp.asarray(opts.t_end, jnp.float64) * one
    # Every lane's load breaks are step boundaries of the chunk (lanes whose loads
    # differ in timing, e.g. the pulse durations of the paper's Fig. 5 rule, only add
    # a few boundaries); the forced phase lasts until the last lane's loads end.
    breaks = jnp.reshape(run.breaks, (-1, 1))
    if breaks.shape[0] > DENSE_SEARCH:
        breaks = jnp.sort(breaks, axis=0)
    t_forced = jnp.max(run.t_forced, keepdims=True)

    def live(c, t_stop):
        return (c.t[0] < t_stop[0]) & jnp.any(c.status == OK)

    out = init
    if layout.n_loads:
        out = jax.lax.while_loop(lambda c: live(c, t_forced),
                                 lambda c: _body(c, run, controller, opts, static, breaks, t_forced, True), out)
    return jax.lax.while_loop(lambda c: live(c, t_end),
                              lambda c: _body(c, run, controller, opts, static, None, t_end, False), out)


def _factor(f) -> tuple[int, int]:
    """A companion's step as a fraction (p, q) of the run's: an integer m, or (p, q)."""
    return (int(f), 1) if isinstance(f, int) else (int(f[0]), int(f[1]))


def _props(run, layout, h, fractions):
    """One stored ``Propagator`` per distinct substep size of a step of size h."""
    return {f: propagator(run.system, run.drive, layout, f * h, store=True) for f in dict.fromkeys(fractions)}


def _step(run, layout, scheme, pieces, state, props, fractions):
    """One step made of substeps with ``fractions`` of h, from stored propagators."""
    ok = jnp.ones(state.t.shape, bool)
    for f in fractions:
        state, conv = substep(run.system, run.drive, layout, pieces, state, None, scheme.form, prop=props[f])
        ok = ok & conv
    return state, ok


def _block_step(c: LockLoop, block: int, breaks, t_stop, forced: bool):
    """(the shared h, whether the block lands on the next break, its end time): the
    block never overshoots a break of the loads, and shrinks (or halves, so the next
    one is not tiny) to land on it."""
    t0 = c.t
    if forced:
        tb = next_break(t0, breaks)
    else:
        tb = t_stop
    gap = tb - t0
    span = block * c.h
    hits = span >= gap
    h = jnp.where(hits, gap, jnp.where(span > 0.5 * gap, 0.5 * gap, span)) / block
    return h, hits, jnp.where(hits, tb, t0 + block * h)


def _rest_of_block(run, layout, scheme, state, props, fractions, n: int, pieces=None):
    """``n`` more steps of the probe's size, without estimate or control: (state,
    whether every Newton solve converged)."""
    if n == 0:
        return state, jnp.ones(state.t.shape, bool)

    def one(carry, _):
        st, ok = carry
        st, conv = _step(run, layout, scheme, pieces, st, props, fractions)
        return (st, ok & conv), None

    # a loop, not unrolled: a small program compiles in seconds, and XLA:CPU runs the
    # loop's body at the same speed
    return jax.lax.scan(one, (state, jnp.ones(state.t.shape, bool)), None, length=n)[0]


def _block_size(static, forced: bool) -> int:
    """Steps per decision: ``static.block`` in the free phase, 1 in the forced phase; a
    multiple of p where a companion at (p / q) h takes q steps per p of the block's."""
    block = 1 if forced else max(int(static.block), 1)
    if static.companion:
        p = math.lcm(*(_factor(f)[0] for f in static.companion))
        block = p if forced else p * max(block // p, 1)
    return block


def _rest_if_accepted(accept, run, static, high, comp, props, h, block: int, pieces):
    """The block's other ``block - 1`` steps after an accepted probe, and each
    companion's steps from its own state (``lax.cond``: a rejected probe costs none).
    Returns (high, comp, ok): ok False where a Newton solve failed or a companion
    went non-finite."""
    layout, scheme, fractions = static.layout, static.scheme, static.scheme.adaptive_fractions

    def rest(states):
        fine, companions = states
        fine, ok = _rest_of_block(run, layout, scheme, fine, props, fractions, block - 1, pieces)
        out = []
        for f, companion in zip(static.companion, companions):  # p/q times the step, from its own state
            p_f, q_f = _factor(f)
            props_m = _props(run, layout, (p_f / q_f) * h, fractions)
            companion, ok_m = _rest_of_block(run, layout, scheme, companion, props_m, fractions,
                                             block * q_f // p_f, pieces)  # fmt: skip
            ok = ok & ok_m & jnp.all(jnp.isfinite(companion.y), axis=0)
            out.append(companion)
        return (fine, tuple(out)), ok

    (high, comp), ok = jax.lax.cond(accept, rest, lambda st: (st, jnp.ones(st[0].t.shape, bool)), (high, comp))
    return high, comp, ok


def _body(c: LockLoop, run, controller, opts, static, breaks, t_stop, forced: bool) -> LockLoop:
    """One controller decision of the chunk: a probe step with its embedded estimate
    (shared h, per-lane errors, the worst lane decides) and, in the free phase once
    the probe is accepted, ``static.block - 1`` more steps of the same size without
    estimate or control. The propagators of the step size are made once and serve
    every substep of the block and every lane (the anchor of this design: a fixed
    schedule whose segments share them); the error changes slowly in the free phase,
    so one decision per block saves the embedded substep and the control work."""
    layout, scheme = static.layout, static.scheme
    block = _block_size(static, forced)
    fractions = scheme.adaptive_fractions
    t0 = c.t
    h, hits, t_new = _block_step(c, block, breaks, t_stop, forced)
    pieces = tuple(ld.piece(t0 + 0.5 * h) for ld in run.drive.loads) if forced else None
    s0 = c.state
    props = _props(run, layout, h, fractions + (1.0,))
    high, newton_ok = _step(run, layout, scheme, pieces, s0, props, fractions)
    low, low_ok = _step(run, layout, scheme, pieces, s0, props, (1.0,))
    newton_ok = newton_ok & low_ok
    finite = jnp.all(jnp.isfinite(high.y), axis=0)
    faults = jnp.where(finite, 0, NONFINITE) | jnp.where(newton_ok, 0, NEWTON_FAILED)
    w_ref = jnp.maximum(jnp.abs(s0.work + run.drive.e0), run.modal.w_scale)
    ratio, local = controller.error_ratio(run.system, run.drive, layout, high, low, h, w_ref)
    ratio = jnp.where(faults == 0, ratio, jnp.inf)
    live = c.status == OK
    worst = jnp.max(jnp.where(live, ratio, 0.0))
    at_floor = h[0] <= controller.dt_min * (1 + 1e-12)
    # At the floor the chunk steps on; the lanes that still fail there retire.
    accept = (worst <= 1.0) | at_floor
    retire = live & at_floor & (ratio > 1.0)
    late = jnp.zeros(live.shape, bool)
    comp = c.comp
    if block > 1:
        high, comp, rest_ok = _rest_if_accepted(accept, run, static, high, comp, props, h, block, pieces)
        # A Newton failure after the probe rejects the block (the probe said nothing of
        # it); at the floor the failing lanes are flagged instead.
        late = live & ~rest_ok & ~retire
        again = jnp.any(late) & ~at_floor
        accept = accept & ~again
    high = high.with_t(jnp.broadcast_to(t_new, s0.t.shape))
    take = live & accept & ~retire
    h_next = controller.next_step(worst, accept, h)
    h_next = jnp.where(accept, jnp.maximum(h_next, jnp.where(hits, c.h, 0.0)), h_next)
    if block > 1:
        h_next = jnp.where(again, jnp.maximum(0.5 * h, controller.dt_min), h_next)
    own = controller.next_step(ratio, True, h)  # the step this lane alone would take next
    trips = c.trips + jnp.where(accept, block, 1)  # steps attempted: max_steps counts steps, not decisions
    status = c.status | jnp.where(retire, DT_MIN | faults, OK) | jnp.where(late & accept, NEWTON_FAILED, OK)
    over = (trips >= opts.max_steps) & (t_new[0] < opts.t_end)
    status = status | jnp.where(live & over, MAX_STEPS, OK)
    comp = tuple(StepState(y=jnp.where(take, new.with_t(jnp.broadcast_to(t_new, s0.t.shape)).y, old.y), rows=s0.rows)
                 for new, old in zip(comp, c.comp))  # fmt: skip
    return LockLoop(
        state=StepState(y=jnp.where(take, high.y, s0.y), rows=s0.rows), t=jnp.where(accept, t_new, t0),
        h=h_next, trips=trips, n_steps=c.n_steps + block * take, n_rejected=c.n_rejected + (live & ~accept),
        status=status, err_sum=c.err_sum + jnp.where(take, block * local, 0.0),
        n_wanted=c.n_wanted + jnp.where(take, block * h / own, 0.0), comp=comp,
    )  # fmt: skip
