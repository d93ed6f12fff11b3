"""The driver: one jitted ``lax.while_loop`` per load phase over a batch of designs.

``solve`` is the engine's one public entry: a ``System`` (any batch shape), a scheme,
a controller, a save specification and optionally forward or reverse sensitivities
in, a ``Solution`` out. ``simulate``, ``efficiency_map`` and ``optimize`` all call it.
The loop body is composed of named pieces: the step (``schemes``), the controller's
verdict (``controller``), the faults and status, the samples (``saving``) and, when
asked, the tape and tangents (``sensitivities``).

Lanes: a batch of designs is flattened to one lane axis, the last one of every
array, so one call advances the whole batch with vectorised kernels; every lane has
its own t, dt, status and counts and stops updating when it is done.

Two loops: while any load acts (to the end of the last force load), then free
vibration, whose step builds no load terms at all. Load breaks (pulse ends, sample
times) are step boundaries: no step straddles a kink of the load.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nesjax import checks
from nesjax.engine import stored
from nesjax.engine.adjoint import Adjoint
from nesjax.engine.controller import Controller, EnesController, check_controller
from nesjax.engine.layout import Layout, make_layout
from nesjax.engine.lockstep import MAX_BLOCK, REFINE_BLOCK, run_lockstep, structure_shared
from nesjax.engine.modal import ModalSystem, analyse_structures, modal_lanes
from nesjax.engine.programs import jit
from nesjax.engine.refine import (
    Refinement,
    final_status,
    flag,
    refine_paired,
    refine_runs,
    rule_from,
    side_by_side,
)
from nesjax.engine.saving import (
    SaveAt,
    empty_buffers,
    final_samples,
    physical,
    sample_matrices,
    write_samples,
)
from nesjax.engine.schemes import Scheme, Yoshida4, with_pair_axis
from nesjax.engine.solution import (
    BAD_BASIS,
    DT_MIN,
    MAX_STEPS,
    NEWTON_FAILED,
    NO_INPUT,
    NONFINITE,
    OK,
    Solution,
)
from nesjax.engine.stepper import StepInputs, StepState, block_form, initial_state, materialize
from nesjax.physics.loads import DENSE_SEARCH, next_break
from nesjax.physics.system import System, batch_shape, flatten_batch, lane

BAD_CONDITION = 1e12  # condition number of the eigenvector matrix flagged BAD_BASIS


class Options(NamedTuple):
    """Numeric options of a run (traced: changing them does not recompile)."""

    t_end: Any
    max_steps: Any


class Static(NamedTuple):
    """What sets shapes or code paths (hashable; a change recompiles)."""

    layout: Layout
    scheme: Scheme
    adaptive: bool
    n_samples: int = 0  # 0: no time series
    lockstep: bool = False  # one shared step-size sequence per chunk (``nesjax.engine.lockstep``)
    shared_structure: bool = False  # every lane has the same structure: propagators once per mode
    block: int = 1  # lockstep, free phase: steps per controller decision
    companion: tuple = ()  # lockstep: also the same run at these multiples of the step (``e_nes_companions``)


def _lanes_last(tree):
    return jax.tree_util.tree_map(lambda a: jnp.moveaxis(jnp.asarray(a), 0, -1), tree)


def make_drive(flat: System, layout: Layout, modal: ModalSystem, one) -> StepInputs:
    """The ``StepInputs`` of a flat (lanes-first) system, lanes last."""
    lanes = jax.tree_util.tree_leaves(flat)[0].shape[0]

    def stack(values):
        return jnp.stack([jnp.broadcast_to(jnp.asarray(v, jnp.float64), (lanes,)) for v in values]) if values \
            else jnp.zeros((0, lanes))  # fmt: skip

    def lanes_of(el, absent):
        el = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(jnp.asarray(v, jnp.float64), (lanes,)), el)
        return el.without(absent) if absent else el

    elements = tuple(lanes_of(el, absent) for el, absent in zip(flat.nes + flat.springs, layout.absent_terms))
    coeffs = jax.vmap(lambda st: st.dampers()[0])(flat.structure)  # (lanes, D)
    return StepInputs(
        elements=elements, ms=stack([n.mass for n in flat.nes]),
        loads=tuple(_lanes_last(ld) for ld in flat.force_loads),
        c=jnp.moveaxis(coeffs, 0, -1), e0=modal.e0 if layout.n_initial else 0.0, one=one,
    )  # fmt: skip


def _breaks(drive: StepInputs, t_end, lanes):
    """Break times (n, lanes) and the end of the forced phase (lanes,)."""
    t_end = jnp.asarray(t_end, jnp.float64)
    if not drive.loads:  # initial conditions only: no forced phase
        return jnp.zeros((1, *lanes)), jnp.zeros(lanes)
    ends = jnp.stack([jnp.broadcast_to(ld.end(), lanes) for ld in drive.loads])
    t_forced = jnp.minimum(jnp.max(ends, axis=0), t_end)
    br = [jnp.broadcast_to(ld.breaks(), (ld.breaks().shape[0], *lanes)) for ld in drive.loads]
    breaks = jnp.concatenate(br + [t_forced[None]])
    breaks = jnp.where(breaks < t_end, breaks, t_end)
    return (jnp.sort(breaks, axis=0) if breaks.shape[0] > DENSE_SEARCH else breaks), t_forced


class Loop(NamedTuple):
    """The loop state, grouped by role: evolving values, statistics, save buffers,
    and (for gradients) the tape and the tangents."""

    state: StepState
    h: Any  # proposed next step
    n_steps: Any
    n_rejected: Any
    status: Any
    err_sum: Any
    k_sample: Any
    buffers: Any
    tape: Any = None
    tangents: Any = None


class Run(NamedTuple):
    """Everything the loop body reads (made once per run, outside the loop)."""

    modal: ModalSystem
    system: Any  # StepSystem
    system_pair: Any  # with the pair axis
    drive: StepInputs
    drive_pair: StepInputs
    breaks: Any
    t_forced: Any
    ts: Any  # sample times
    mats: Any  # per-lane matrices for the samples (lanes first)


def prepare_run(flat: System, controller, opts: Options, static: Static, modal: ModalSystem | None = None) -> Run:
    """What the loop reads, made once per run (``modal``: when the caller has it)."""
    layout = static.layout
    one = jnp.asarray(opts.t_end, jnp.float64) / opts.t_end  # a run-time 1.0
    modal = modal_lanes(flat, layout, opts.t_end, static.shared_structure) if modal is None else modal
    sys_ = block_form(modal)
    if static.shared_structure:  # one eigenvalue set for all lanes: R(h), D(h) once per mode
        sys_ = sys_._replace(mr=sys_.mr[:, :1], mi=sys_.mi[:, :1])
    drive = make_drive(flat, layout, modal, one)
    sys2, drive_pair = with_pair_axis((sys_, drive))
    breaks, t_forced = _breaks(drive, opts.t_end, modal.mu.shape[1:])
    n = static.n_samples
    ts = jnp.asarray(opts.t_end, jnp.float64) * jnp.arange(n) / max(n - 1, 1)
    mats = sample_matrices(flat, layout) if n else None
    return Run(modal, sys_, sys2, drive, drive_pair, breaks, t_forced, ts, mats)


def _propose(c: Loop, run: Run, controller, t_end, forced: bool):
    """The step each lane attempts: (running, h, the proposed h, whether it lands on
    the next break of the loads, the step's end time). A step never overshoots a break
    and never leaves a sliver under half a step before one."""
    s0 = c.state
    t_stop = run.t_forced if forced else t_end
    running = (s0.t < t_stop) & (c.status == OK)
    tb = next_break(s0.t, run.breaks) if forced else t_end
    gap = tb - s0.t
    h_prop = jax.lax.stop_gradient(c.h)
    hits = h_prop >= gap
    h = jnp.where(hits, gap, jnp.where(h_prop > 0.5 * gap, 0.5 * gap, h_prop))
    h = jnp.where(running, h, controller.dt_max)  # finished lanes: a harmless step, discarded
    h = materialize(jax.lax.stop_gradient(h), run.drive.one)
    return running, h, h_prop, hits, jnp.where(hits, tb, s0.t + h)


def _judge(controller, run: Run, layout, s0, high, low, h, faults, hits, h_prop):
    """The adaptive controller's verdict on a step: (accept, local error, status, next
    h). It only picks dt, held constant under jvp: no tangent flows through it (nor
    through the embedded step, which then costs nothing)."""
    sg = jax.lax.stop_gradient
    # The error scale is the energy this run's loads put into this structure: its
    # linear estimate, or the input work so far where that is larger. Taken at the
    # step's start, so a wrong step cannot inflate its own scale.
    w_ref = jnp.maximum(jnp.abs(sg(s0.work + run.drive.e0)), sg(run.modal.w_scale))
    ratio, local = controller.error_ratio(sg(run.system), sg(run.drive), layout, sg(high), sg(low), h, w_ref)
    ratio = jnp.where(faults == 0, ratio, jnp.inf)
    accept = ratio <= 1.0
    h_next = controller.next_step(ratio, accept, h)
    # A step at the floor that still fails ends the run instead of looping.
    stuck = (~accept) & (h <= controller.dt_min * (1 + 1e-12))
    status = jnp.where(stuck, DT_MIN | faults, OK)
    h_next = jnp.where(accept, jnp.maximum(h_next, jnp.where(hits, h_prop, 0.0)), h_next)
    return accept, local, status, h_next


def step_body(c: Loop, run: Run, controller, opts: Options, static: Static, forced: bool, hooks=None) -> Loop:
    """One attempted step of every live lane: propose h, step, judge, accept/reject,
    record. ``hooks``: the tangent/tape extension of ``nesjax.engine.sensitivities``."""
    layout, scheme = static.layout, static.scheme
    t_end = jnp.asarray(opts.t_end, jnp.float64)
    s0 = c.state
    running, h, h_prop, hits, t_new = _propose(c, run, controller, t_end, forced)
    pieces = None
    if forced:
        t_mid = s0.t + 0.5 * h
        pieces = tuple(ld.piece(t_mid) for ld in run.drive.loads)

    if hooks is not None:
        high, low, newton_ok, tans_high = hooks.step(c, run, pieces, s0, h, forced)
    elif static.adaptive:
        high, low, newton_ok = scheme.step_and_embedded(run.system, run.drive, run.system_pair, run.drive_pair, layout,
                                                        pieces, s0, h)  # fmt: skip
    else:
        (high, newton_ok), low = scheme.step(run.system, run.drive, layout, pieces, s0, h), None
    high = high.with_t(t_new)
    finite = jnp.all(jnp.isfinite(high.y), axis=0)
    # What went wrong in this step (0: nothing), computed once per lane.
    faults = jnp.where(finite, 0, NONFINITE) | jnp.where(newton_ok, 0, NEWTON_FAILED)
    faults = materialize(faults.astype(jnp.float64), run.drive.one).astype(jnp.int32)
    if static.adaptive:
        accept, local, status, h_next = _judge(controller, run, layout, s0, high, low, h, faults, hits, h_prop)
    else:
        accept = jnp.ones(h.shape, bool)
        local = jnp.zeros(h.shape)
        status = faults
        h_next = controller.dt + 0.0 * h
    accept = materialize(jnp.where(accept & running, 1.0, 0.0), run.drive.one) > 0.5
    status = jnp.where(running, status, OK)

    new_state = StepState(y=jnp.where(accept, high.y, s0.y), rows=s0.rows)
    n_steps = c.n_steps + accept
    n_rej = c.n_rejected + (running & ~accept)
    over = (n_steps + n_rej >= opts.max_steps) & (t_new < t_end) & running
    status = status | jnp.where(over, MAX_STEPS, 0)
    k, buffers = c.k_sample, c.buffers
    if static.n_samples:
        k, buffers = write_samples(run, layout, s0, high, accept, k, buffers)
    out = Loop(
        state=new_state, h=jnp.where(running, h_next, c.h), n_steps=n_steps, n_rejected=n_rej,
        status=c.status | status, err_sum=c.err_sum + jnp.where(accept, local, 0.0), k_sample=k, buffers=buffers,
        tape=c.tape, tangents=c.tangents,
    )  # fmt: skip
    if hooks is not None:
        out = hooks.after(out, c, accept, s0, h, tans_high)
    return out


def run_loops(flat: System, controller, opts: Options, static: Static, hooks=None, run: Run | None = None):
    """Both loops over a flat system; returns (final Loop, Run)."""
    run = prepare_run(flat, controller, opts, static) if run is None else run
    layout = static.layout
    state0 = initial_state(run.modal, layout)
    lanes = state0.t.shape
    zeros_i = jnp.zeros(lanes, jnp.int32)
    k0 = zeros_i
    buffers = empty_buffers(static.n_samples, lanes[0], flat, layout) if static.n_samples else {}
    if static.n_samples:  # the sample at t = 0
        k0, buffers = write_samples(run, layout, state0, state0, k0 == 0, k0, buffers)
    h0 = controller.dt0 if static.adaptive else controller.dt
    init = Loop(state=state0, h=h0 + jnp.zeros(lanes), n_steps=zeros_i, n_rejected=zeros_i, status=zeros_i,
                err_sum=jnp.zeros(lanes), k_sample=k0, buffers=buffers)  # fmt: skip
    if hooks is not None:
        init = hooks.init(init, run)
    live = lambda c, t_stop: jnp.any((c.state.t < t_stop) & (c.status == OK))  # noqa: E731
    t_end = jnp.asarray(opts.t_end, jnp.float64)
    body = functools.partial(step_body, run=run, controller=controller, opts=opts, static=static, hooks=hooks)
    out = init
    if layout.n_loads:  # (initial conditions only: no forced phase)
        out = jax.lax.while_loop(lambda c: live(c, run.t_forced), lambda c: body(c, forced=True), out)
    if hooks is not None:
        out = hooks.free_phase(out, run)
    out = jax.lax.while_loop(lambda c: live(c, t_end), lambda c: body(c, forced=False), out)
    return out, run


def finish(out: Loop, run: Run, flat: System, static: Static) -> Solution:
    """The ``Solution`` of the final loop state (lanes first)."""
    layout = static.layout
    s = out.state
    q, v = physical(run.modal, s, layout)
    stored = stored_energy(flat, q, v)
    work = s.work + run.drive.e0
    work_safe = jnp.where(work != 0, work, jnp.nan)
    e_d, e_damp = s.e_d, s.e_damp
    e_nes = e_d / work_safe
    samples = final_samples(out.buffers, run, static, flat) if static.n_samples else None
    status = out.status | _final_bits(e_nes, run.modal, out.n_steps, work)
    works_each = s.works
    if layout.n_initial:
        works_each = jnp.concatenate([works_each, run.drive.e0[None]])
    lanes_first = lambda a: jnp.moveaxis(a, 0, -1)  # noqa: E731  (k, lanes) -> (lanes, k)
    return Solution(
        e_nes=e_nes, e_nes_upper=(e_d + stored) / work_safe, input_work=work, nes_dissipation=e_d,
        support_dissipation=e_damp, stored_energy=stored, energy_residual=work - stored - e_d - e_damp,
        error_estimate=jnp.full(e_nes.shape, jnp.nan), local_error_sum=out.err_sum, status=status,
        n_steps=out.n_steps, n_rejected=out.n_rejected, t_final=s.t,
        e_nes_each=lanes_first(s.e_ds / work_safe), nes_dissipation_each=lanes_first(s.e_ds),
        input_work_each=lanes_first(works_each), damper_dissipation=lanes_first(s.e_damps), samples=samples,
    )  # fmt: skip


def stored_energy(flat: System, q, v):
    """Kinetic + elastic + attachment energy of each lane (q, v: (n_dof, lanes))."""

    def one(system, q, v):
        M, _, _ = system.matrices()
        return 0.5 * v @ M @ v + system.potential(q)

    return jax.vmap(one, in_axes=(0, 1, 1))(flat, q, v)


def _final_bits(e_nes, modal: ModalSystem, n_steps, work):
    """NO_INPUT where the loads put no energy in (none to give, or none given within
    the run: a pulse after t_end); NONFINITE where E_NES is not finite although steps
    were taken and there was input (no step at all: DT_MIN says why); BAD_BASIS where
    the modal basis is ill-conditioned."""
    no_input = (modal.w_scale == 0) | ((work == 0) & (n_steps > 0))  # no step at all: DT_MIN says why
    bad = ~jnp.isfinite(e_nes) & ~no_input & (n_steps > 0)
    ill = ~(modal.cond < BAD_CONDITION)
    return jnp.where(no_input, NO_INPUT, 0) | jnp.where(bad, NONFINITE, 0) | jnp.where(ill, BAD_BASIS, 0)


# XLA's default emitters (a plain jax.jit), not nesjax.engine.jit's: a run's runtime is
# the product here, and the classic emitters ran the default simulate 40 % slower
# (280 ms against 200 ms) and the lockstep map chunks 8-12 % slower, for half the compile.
@functools.partial(jax.jit, static_argnames=("static",))
def solve_lanes(flat: System, controller, opts: Options, static: Static) -> Solution:
    """Integrate a flat (lanes-first) batch of designs (per-lane clocks, or one
    shared clock with ``static.lockstep``)."""
    if static.lockstep:
        run = prepare_run(flat, controller, opts, static)
        lock = run_lockstep(flat, controller, opts, static, run)
        out = Loop(state=lock.state, h=lock.h, n_steps=lock.n_steps, n_rejected=lock.n_rejected, status=lock.status,
                   err_sum=lock.err_sum, k_sample=None, buffers={})  # fmt: skip
        sol = dataclasses.replace(finish(out, run, flat, static), n_wanted=lock.n_wanted)
        if lock.comp:
            e_c = [st.e_d / jnp.where(st.work + run.drive.e0 != 0, st.work + run.drive.e0, jnp.nan) for st in lock.comp]
            sol = dataclasses.replace(sol, e_nes_companion=e_c[0], e_nes_companions=jnp.stack(e_c, axis=-1))
        return sol
    out, run = run_loops(flat, controller, opts, static)
    return finish(out, run, flat, static)


def solve_lanes_stored(flat: System, controller, opts: Options, static: Static) -> Solution:
    """``solve_lanes`` from the host, through a stored program when there is a
    persistent compilation cache (``nesjax.engine.stored``: a fresh process skips its
    trace and lowering)."""
    return stored.call("solve_lanes", functools.partial(solve_lanes, static=static), (flat, controller, opts), static)


# -- host side: validation, layout, batching ------------------------------------------



def lane_bucket(n: int) -> int:
    """Lanes a batch of n designs is run with: 1, then powers of two up to 256, then
    multiples of 256. Padding (copies of the last design) costs a little arithmetic;
    every distinct lane count is a compile of its own (seconds)."""
    if n <= 1:
        return 1
    if n <= 256:
        return 1 << (n - 1).bit_length()
    return 256 * math.ceil(n / 256)


def _traced(tree) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(tree))


def make_static(flat: System, n_lanes: int, template: System, scheme: Scheme, controller, n_samples: int = 0,
                t_end: float = 20.0, keep: tuple[str, ...] = (), lockstep_block: int = 0) -> Static:  # fmt: skip
    """The static part of a run over a flat (lanes-first) batch of designs:
    rigid-body modes and damping regime from the concrete structures, the layout
    (``keep``: the differentiated leaf paths; ``lockstep_block`` > 0: one shared
    step-size sequence per chunk, that many free-phase steps per controller decision,
    ``nesjax.engine.lockstep``)."""
    if _traced(flat.structure):
        n_rigid, pairs = 0, False  # not checkable: a defective basis is flagged BAD_BASIS
    else:
        n_rigid, pairs = analyse_structures(flat.structure, n_lanes)
    layout = make_layout(template, n_rigid=n_rigid, pairs=pairs, keep=keep)
    if n_samples:
        SaveAt.check_memory(n_samples, n_lanes, template.n_dof, layout.n_rows)
    static = Static(layout=layout, scheme=scheme, adaptive=controller.adaptive, n_samples=n_samples)
    if lockstep_block:
        static = static._replace(lockstep=True, shared_structure=structure_shared(flat), block=int(lockstep_block))
    return static


def make_options(t_end: float, controller, max_steps: int | None) -> Options:
    """Validated traced options."""
    t_end = checks.positive("t_end", t_end)
    if max_steps is None:
        max_steps = 2_000_000 if controller.adaptive else int(math.ceil(t_end / float(controller.dt))) + 8
    return Options(t_end=t_end, max_steps=checks.count("max_steps", max_steps))


def plan(system: System, *, t_end: float, scheme: Scheme, controller, saveat: SaveAt,
         max_steps: int | None, pad: bool = True, keep: tuple[str, ...] = (), lockstep_block: int = 0):  # fmt: skip
    """Validate on the host and prepare a run: (flat system, batch shape, controller,
    options, static); ``keep``: leaf paths to be differentiated; ``lockstep_block``
    as for ``make_static``. Raises ``ValueError`` naming what is wrong, before any
    compile."""
    if not isinstance(system, System):
        raise TypeError(f"expected a nesjax.System, got {type(system).__name__}")
    check_controller(controller)
    controller = controller.checked()
    opts = make_options(t_end, controller, max_steps)
    shape = batch_shape(system)
    n = int(np.prod(shape))
    n_pad = 0 if (_traced(system) or not pad) else lane_bucket(n) - n
    flat, shape = flatten_batch(system, n_pad)
    template = lane(flat, 0)  # one design: a batch of positions gives one row each
    static = make_static(flat, n + n_pad, template, scheme, controller, saveat.count(opts.t_end), opts.t_end, keep,
                         lockstep_block)  # fmt: skip
    return flat, shape, controller, opts, static



def unflatten(tree, shape: tuple[int, ...]):
    """Back from lanes to the batch shape (padding dropped). Concrete results come back
    as NumPy arrays: reshaping on the device would compile one small program per leaf
    and shape in every new process."""
    n = int(np.prod(shape))

    def back(a):
        if a is None:
            return None
        if isinstance(a, jax.core.Tracer):
            return a[:n].reshape(shape + a.shape[1:])
        return np.asarray(a)[:n].reshape(shape + np.shape(a)[1:])

    return jax.tree_util.tree_map(back, tree)


def squeeze_single(sol: Solution, layout: Layout) -> Solution:
    """One NES: per-NES sample series without their trailing NES axis (the paper's
    ``delta``, ``w_s``, ``w_attach`` are plain series)."""
    if sol.samples is None or layout.n_nes != 1:
        return sol
    s = sol.samples
    return dataclasses.replace(sol, samples=dataclasses.replace(s, w_attach=s.w_attach[..., 0], w_s=s.w_s[..., 0],
                                                                 delta=s.delta[..., 0]))  # fmt: skip


def with_estimate(fine: Solution, coarse: Solution, rule: float | Refinement) -> Solution:
    """``fine`` with its error estimate |E_NES(fine) - E_NES(coarse)| and INACCURATE
    where that cannot vouch for the rule's accuracy (``refine.unverified``)."""
    leaves = (fine.e_nes, coarse.e_nes, fine.status)
    xp = jnp if any(isinstance(a, jax.core.Tracer) for a in leaves) else np  # no eager device ops
    e_fine, e_coarse, status = (xp.asarray(a) for a in leaves)
    err = xp.abs(e_fine - e_coarse)
    return dataclasses.replace(fine, error_estimate=err, status=flag(err, status, rule, e_fine),
                               refinements=xp.zeros(err.shape, xp.int32))  # fmt: skip


def _take_lanes(tree, lanes: np.ndarray, n_pad: int):
    """Those lanes of a lanes-first tree, padded with copies of the last one."""
    idx = np.concatenate([lanes, np.full(n_pad, lanes[-1])])
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[idx], tree)


def refine_lanes(sol: Solution, flat: System, controller, opts: Options, static: Static, rule: Refinement,
                 run_lanes=None) -> Solution:  # fmt: skip
    """Refinement over the lanes of a flat run: the unverified lanes rerun together
    (padded to a ``lane_bucket``, so a few refined lanes compile a small program);
    ``refine_paired`` when the runs carry a companion (``static.companion``), else
    ``refine_runs``. ``run_lanes(lanes, controller) -> Solution`` (lanes first) runs
    a subset when the caller chunks them itself."""
    paths, treedef = jax.tree_util.tree_flatten_with_path(sol)
    names = [jax.tree_util.keystr(p) for p, _ in paths]
    plain = {".e_nes": "e_nes", ".status": "status", ".e_nes_companion": "e_nes_companion"}

    def as_dict(leaves, n=None):
        return {plain.get(k, k): np.asarray(v)[:n] if n is not None else np.asarray(v)
                for k, v in zip(names, leaves, strict=True)}  # fmt: skip

    def run(lanes, ctl):
        if run_lanes is not None:
            rerun = run_lanes(lanes, ctl)
        else:
            rerun = solve_lanes_stored(_take_lanes(flat, lanes, lane_bucket(lanes.size) - lanes.size), ctl, opts, static)
        rerun = dataclasses.replace(rerun, refinements=np.zeros(np.shape(rerun.e_nes), np.int32))
        return as_dict(jax.tree_util.tree_leaves(rerun), lanes.size)

    start, err = as_dict([v for _, v in paths]), np.asarray(sol.error_estimate)
    if static.companion:
        done = refine_paired(start, err, run, controller, rule, run_many=functools.partial(side_by_side, run))
    else:
        done = refine_runs(start, err, run, controller, rule)
    res = {k: done.results[plain.get(k, k)] for k in names}
    res[".status"] = final_status(res[".status"], done.err, done.unsettled, rule, res[".e_nes"])
    out = jax.tree_util.tree_unflatten(treedef, [res[k] for k in names])
    return dataclasses.replace(out, error_estimate=done.err, refinements=done.refinements)


BATCH_CHUNK = 64  # lockstep batches of solve/simulate: lanes per chunk (as a map's default chunk)


def _run_chunks(flat: System, lanes: np.ndarray, controller, opts: Options, static: Static, chunk: int) -> Solution:
    """``solve_lanes`` of those lanes in lockstep chunks of ``chunk`` (each padded to a
    ``lane_bucket``); the results lanes-first, as NumPy arrays."""
    pieces = []
    for i in range(0, lanes.size, chunk):
        idx = lanes[i : i + chunk]
        sol = solve_lanes_stored(_take_lanes(flat, idx, lane_bucket(idx.size) - idx.size), controller, opts, static)
        pieces.append(jax.tree_util.tree_map(lambda a, k=idx.size: np.asarray(a)[:k], sol))
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a), *pieces)


def _paired_batch(flat: System, n: int, controller, opts: Options, static: Static, rule: Refinement,
                  chunk: int = BATCH_CHUNK) -> Solution:  # fmt: skip
    """A batch in lockstep chunks, each lane with its companion at twice the step (the
    estimate) and the unverified lanes refined in chunks of similar cost: what a map
    does with a list of designs."""
    sol = _run_chunks(flat, np.arange(n), controller, opts, static, chunk)
    err = np.abs(sol.e_nes - sol.e_nes_companion)
    sol = dataclasses.replace(sol, error_estimate=err, status=flag(err, sol.status, rule, sol.e_nes),
                              refinements=np.zeros(n, np.int32))  # fmt: skip
    if not rule.rounds:
        return sol
    wanted = np.asarray(sol.n_wanted)

    fine_static = static._replace(block=REFINE_BLOCK)

    def run_lanes(lanes, ctl):
        by_cost = np.argsort(wanted[lanes], kind="stable")
        out = _run_chunks(flat, lanes[by_cost], ctl, opts, fine_static, chunk)
        back = np.argsort(by_cost)
        return jax.tree_util.tree_map(lambda a: a[back], out)

    return refine_lanes(sol, flat, controller, opts, static, rule, run_lanes)


def solve(
    system: System,
    *,
    t_end: float = 20.0,
    scheme: Scheme | None = None,
    controller: Controller | None = None,
    saveat: SaveAt | None = None,
    max_steps: int | None = None,
    estimate: bool = False,
    accuracy: float | None = None,
    refine: int | Refinement = 0,
    adjoint=None,
    lockstep: int = 0,
) -> Solution:
    """Integrate a system (any batch shape) from its initial state under its loads.

    The engine's one entry: ``simulate`` and ``e_nes_and_grad`` / ``optimize`` (with
    an ``adjoint``) call it; maps run its lanes level (``solve_lanes`` on the
    ``plan`` of a whole grid, sharded by chunks: the same compiled kernels, lockstep
    included).

    Args:
        system: a ``System``; leaves may carry batch axes (broadcast together).
        t_end: final time.
        scheme: ``Yoshida4()`` (default) or ``Newmark()``.
        controller: ``EnesController()`` (default: adaptive) or ``FixedStep(dt)``.
        saveat: ``SaveAt(n=...)`` for uniform time series (default: none).
        max_steps: limit on accepted + rejected steps.
        estimate: also run a coarser companion and report ``error_estimate``.
        accuracy: with ``estimate``, runs whose error bound (``HONESTY`` x the
            estimate) exceeds it are refined or get INACCURATE (default
            ``DEFAULT_ACCURACY``).
        refine: with ``estimate`` and an adaptive controller, at most this many
            refinement rounds for unverified lanes (``nesjax.engine.refine``), or the
            whole rule as a ``Refinement`` (its accuracy, rounds, honesty factor,
            tolerance ladder; ``accuracy`` then left out); not under a JAX
            transformation (the decision needs concrete values: such lanes keep
            INACCURATE).
        adjoint: ``Forward(wrt)`` or ``Reverse(wrt)`` (``nesjax.engine``): also the
            derivatives of E_NES along the leaf paths ``wrt``, in
            ``Solution.gradients`` (no estimate then).
        lockstep: > 0: the batch runs in chunks of ``BATCH_CHUNK`` designs, each
            chunk on one step-size sequence set by the design that needs the finest
            steps, with this many free-phase steps per controller decision
            (``nesjax.engine.lockstep``; a map's chunks run so); with ``estimate``,
            each design's estimate comes from its companion at twice the step in the
            same loop and ``refine`` rounds follow ``refine_paired``. A design's result
            then depends (within its estimate) on the others of its chunk. No time
            series, adjoint or tracing. 0 (default): every design its own steps.

    Returns:
        A ``Solution`` with the system's batch shape.

    Raises:
        TypeError, ValueError: bad input, named, before any compile.
    """
    scheme = Yoshida4() if scheme is None else scheme
    controller = EnesController() if controller is None else controller
    saveat = SaveAt() if saveat is None else saveat
    rule = rule_from(refine, accuracy, 0)
    if not isinstance(estimate, bool | np.bool_):
        raise ValueError(f"estimate must be True or False, got {estimate!r}")
    block = checks.count("lockstep", lockstep, 0, MAX_BLOCK)
    if block and (adjoint is not None or saveat.count(t_end) or _traced(system)):
        raise ValueError("solve: a lockstep run keeps no time series and carries no derivatives (adjoint, "
                         "jax.grad); give lockstep=0")  # fmt: skip
    if block and not getattr(controller, "adaptive", False):
        raise ValueError(f"solve: lockstep shares an adaptive controller's steps; with {type(controller).__name__} "
                         "every design already takes the same steps: give lockstep=0")  # fmt: skip
    if adjoint is not None:
        return _solve_with_adjoint(system, adjoint, t_end, scheme, controller, saveat, max_steps, estimate)
    flat, shape, controller, opts, static = plan(system, t_end=t_end, scheme=scheme, controller=controller,
                                                 saveat=saveat, max_steps=max_steps, lockstep_block=block,
                                                 pad=not block)  # fmt: skip
    if block:  # lockstep chunks; with an estimate each lane carries its companion at twice the step
        n = int(np.prod(shape))
        if estimate:
            sol = _paired_batch(flat, n, controller, opts, static._replace(companion=(2,)), rule)
        else:
            sol = _run_chunks(flat, np.arange(n), controller, opts, static, BATCH_CHUNK)
        return squeeze_single(unflatten(sol, shape), static.layout)
    traced = _traced(flat)
    solve_fn = differentiable_solve if traced else solve_lanes_stored
    sol = solve_fn(flat, controller, opts, static)
    if estimate:  # same static options: the compiled program is reused
        # the companion carries no tangents: under jax.grad it costs one primal run
        companion = jax.lax.stop_gradient(flat) if traced else flat
        sol = with_estimate(sol, solve_fn(companion, controller.coarse(rule.coarse_factor), opts, static), rule)
        if rule.rounds and controller.adaptive and not traced:
            sol = refine_lanes(sol, flat, controller, opts, static, rule)
    return squeeze_single(unflatten(sol, shape), static.layout)


def _solve_with_adjoint(system, adjoint, t_end, scheme, controller, saveat, max_steps, estimate) -> Solution:
    if not isinstance(adjoint, Adjoint):
        raise TypeError(f"adjoint must be Forward(wrt), Reverse(wrt) or another nesjax.engine.Adjoint, "
                        f"got {type(adjoint).__name__}")  # fmt: skip
    if estimate:
        raise ValueError("solve: an adjoint run has no error estimate; give estimate=False")
    if saveat.count(t_end):
        raise ValueError("solve: an adjoint run saves no time series; drop saveat")
    wrt = tuple(adjoint.wrt)
    if not wrt or any(not isinstance(n, str) for n in wrt):
        raise ValueError(f"adjoint.wrt must name leaf paths, got {adjoint.wrt!r}")
    known = set(system.leaf_names())
    for name in wrt:
        if name not in known:
            raise ValueError(f"adjoint.wrt: unknown leaf {name!r}; the system's leaves are {', '.join(sorted(known))}")
    flat, shape, controller, opts, static = plan(system, t_end=t_end, scheme=scheme, controller=controller,
                                                 saveat=saveat, max_steps=max_steps, keep=wrt)  # fmt: skip
    numeric_at = len(system.nes) == 1 and not isinstance(system.nes[0].at, str)
    sol, grads = adjoint.gradients(wrt, flat, controller, opts, static, numeric_at)
    sol = dataclasses.replace(sol, gradients=grads)
    return squeeze_single(unflatten(sol, shape), static.layout)


# -- jax.grad through solve: forward Jacobian, transposable J @ tangent -----------------


@functools.partial(jax.custom_jvp, nondiff_argnums=(1, 2, 3))
def differentiable_solve(flat: System, controller, opts: Options, static: Static) -> Solution:
    """``solve_lanes`` that ``jax.grad`` and ``jax.vjp`` can go through.

    Reverse mode cannot differentiate a ``while_loop``; this rule computes the
    Jacobian of every output with respect to every leaf of the system by forward mode
    (one stacked tangent per leaf through the loop, dt held fixed) and returns
    J @ tangent, which is linear in the tangent, so JAX can transpose it.
    ``e_nes_and_grad`` computes only the gradient asked for, several times faster.
    """
    return solve_lanes(flat, controller, opts, static)


@differentiable_solve.defjvp
def _differentiable_solve_jvp(controller, opts, static, primals, tangents):
    (flat,), (d_flat,) = primals, tangents
    sol, jac = _solve_jacobian(flat, controller, opts, static)
    d_leaves = [jnp.reshape(d, (d.shape[0], -1)) for d in jax.tree_util.tree_leaves(d_flat)]  # (lanes, entries)
    seeds = [d[:, e] for d in d_leaves for e in range(d.shape[1])]  # one per basis direction

    def push(out, j):
        if out is None:
            return None
        if not jnp.issubdtype(out.dtype, jnp.floating):
            return np.zeros(out.shape, jax.dtypes.float0)
        return sum(j[b] * seed.reshape(seed.shape + (1,) * (out.ndim - 1)) for b, seed in enumerate(seeds))

    return sol, jax.tree_util.tree_map(push, sol, jac)


@functools.partial(jit, static_argnames=("static",))
def _solve_jacobian(flat: System, controller, opts: Options, static: Static):
    """The solution and d(every float output)/d(every scalar entry of every leaf, per
    lane), the basis directions stacked first."""
    leaves, treedef = jax.tree_util.tree_flatten(flat)
    sizes = [int(np.prod(leaf.shape[1:])) for leaf in leaves]
    n_basis = sum(sizes)
    # basis tangents: direction b is entry e of leaf i, in every lane at once
    basis = []
    start = 0
    for leaf, size in zip(leaves, sizes):
        onehot = np.zeros((n_basis, size))
        onehot[start : start + size] = np.eye(size)
        basis.append(jnp.asarray(onehot.reshape((n_basis, 1) + leaf.shape[1:])) * jnp.ones((1,) + leaf.shape))
        start += size

    def run(leaves_):
        sol = solve_lanes(jax.tree_util.tree_unflatten(treedef, leaves_), controller, opts, static)
        floats = jax.tree_util.tree_map(lambda a: a if jnp.issubdtype(a.dtype, jnp.floating) else jnp.zeros(a.shape),
                                        sol)  # fmt: skip
        return floats, sol

    def push(tangent):
        _, d_sol, sol = jax.jvp(run, (leaves,), (tangent,), has_aux=True)
        return d_sol, sol

    jac, sol = jax.vmap(push, out_axes=(0, None))(basis)
    return sol, jac
