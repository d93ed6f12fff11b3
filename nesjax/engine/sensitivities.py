"""Derivatives of E_NES with respect to any leaf of a system: forward and reverse.

``Forward(wrt)``: the sensitivities d state / d theta ride along in the loop. For the
design of a single NES (its mass, alpha, damping and position) they are the step's
derivative written out (the Newton solve by the implicit-function rule) and computed
in the step's own kernels; for any other leaf (a support stiffness, a load amplitude,
a second NES's alpha) it is ``jax.jvp`` through the loop, one vmapped tangent per
leaf. Both give the same derivative (tested).

``Reverse()``: the run records the start state and step of every accepted step (a
tape), and a second loop walks it backwards with the step's vjp.

The step-size controller is outside the derivative (dt is a ``stop_gradient``), so
either is the exact derivative of the discrete scheme along its own step sequence:
with tight settings the derivative of E_NES, at default settings that of the
integrator's E_NES (which differs from the exact one by about the integration error).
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
from nesjax.engine.modal import ModalSystem, modal_lanes
from nesjax.engine.programs import compiler_options, jit
from nesjax.engine.schemes import compose_embedded, pair_pieces
from nesjax.engine.solve import (
    Loop,
    Options,
    Run,
    Static,
    finish,
    make_drive,
    prepare_run,
    run_loops,
    solve_lanes,
)
from nesjax.engine.stepper import (
    StepState,
    StepSystem,
    block_form,
    materialize,
    msum,
    re_dot,
    substep,
    swap,
)
from nesjax.physics.system import System
from nesjax.physics.tree import path_name


@checks.keywords
@dataclasses.dataclass(frozen=True)
class Forward(Adjoint):
    """Forward-mode sensitivities of E_NES (the ``adjoint`` of ``solve``).

    Args:
        wrt: leaf paths of the system (``"nes[0].alpha"``, ``"structure.k1"``).
        group_size: tangents stacked per group in the written-out mode of one NES's
            design (0: the default, pairs).
    """

    wrt: tuple[str, ...] = ()
    group_size: int = 0

    name = "forward"

    def gradients(self, wrt, flat, controller, opts, static, numeric_at):
        return gradients(dataclasses.replace(self, wrt=tuple(wrt)), flat, controller, opts, static, numeric_at)


@checks.keywords
@dataclasses.dataclass(frozen=True)
class Reverse(Adjoint):
    """Reverse-mode sensitivities: a tape of the accepted steps walked backwards. On
    CPU it costs several times the forward mode's; worth it for many leaves. Forward
    mode runs instead under a JAX transformation or when the tape would exceed
    ``max_tape_bytes``.

    Args:
        wrt: leaf paths of the system.
        max_tape_bytes: the largest tape allowed.
    """

    wrt: tuple[str, ...] = ()
    max_tape_bytes: float = 1.5 * 2**30

    name = "reverse"

    def gradients(self, wrt, flat, controller, opts, static, numeric_at):
        return gradients(dataclasses.replace(self, wrt=tuple(wrt)), flat, controller, opts, static, numeric_at)


def gradients(adjoint: Forward | Reverse, flat: System, controller, opts: Options, static: Static,
              numeric_at: bool):  # fmt: skip
    """(Solution, {leaf path: dE_NES / d leaf per lane}) of a flat run.

    Args:
        adjoint: ``Forward(wrt)`` or ``Reverse(wrt)``.
        flat: the lanes-first system.
        controller: the run's controller.
        opts: its ``Options``.
        static: its ``Static`` (made with ``keep=adjoint.wrt``).
        numeric_at: the single NES's position is a number (the written-out tangents
            can then follow it).

    Returns:
        The solution and the derivatives, lanes first.
    """
    wrt = tuple(adjoint.wrt)
    traced = any(isinstance(v, jax.core.Tracer) for v in jax.tree_util.tree_leaves(flat))
    out = None
    if isinstance(adjoint, Reverse) and not traced:
        out = reverse(flat, wrt, controller, opts, static, adjoint.max_tape_bytes)
    if out is None:  # forward mode (or reverse under jit/vmap, or a tape that would not fit)
        group = adjoint.group_size if isinstance(adjoint, Forward) else 0
        # from the host through a stored program (``nesjax.engine.stored``): a fresh
        # process skips the trace, which for jvp through the loop takes seconds
        args, options = (flat, controller, opts), compiler_options()
        if fast_path_applies(static.layout, wrt, numeric_at):
            order = tuple(p for p in FAST if p in wrt)  # the written-out tangents' own order
            fun = lambda f, c, o: written_out_gradients(f, order, c, o, static, int(group))  # noqa: E731
            out = stored.call("written_out_gradients", fun, args, (order, static, int(group)), options)
        else:
            fun = lambda f, c, o: jvp_gradients(f, wrt, c, o, static)  # noqa: E731
            out = stored.call("jvp_gradients", fun, args, (wrt, static), options)
    return out


# -- leaves by path ---------------------------------------------------------------


def leaf_index(flat: System) -> dict[str, int]:
    return {path_name(p): i for i, (p, _) in enumerate(jax.tree_util.tree_flatten_with_path(flat)[0])}


def with_leaf_values(flat: System, values: dict[str, Any]) -> System:
    leaves, treedef = jax.tree_util.tree_flatten(flat)
    index = leaf_index(flat)
    for name, v in values.items():
        leaves[index[name]] = v
    return jax.tree_util.tree_unflatten(treedef, leaves)


# -- generic forward mode: jvp through the loop -------------------------------------


@functools.partial(jit, static_argnames=("wrt", "static"))
def jvp_gradients(flat: System, wrt: tuple[str, ...], controller, opts: Options, static: Static):
    """Solution and dE_NES/d(leaf) for every path in ``wrt`` (lanes are independent,
    so one all-ones tangent per leaf gives every lane's derivative)."""
    index = leaf_index(flat)
    leaves = jax.tree_util.tree_leaves(flat)
    x = {n: leaves[index[n]] for n in wrt}

    def run(x):
        sol = solve_lanes(with_leaf_values(flat, x), controller, opts, static)
        return sol.e_nes, sol

    def push(tangent):
        _, de, sol = jax.jvp(run, (x,), (tangent,), has_aux=True)
        return de, sol

    eye = jnp.eye(len(wrt))
    tangents = {n: eye[i].reshape((len(wrt),) + (1,) * x[n].ndim) * jnp.ones((len(wrt),) + x[n].shape)
                for i, n in enumerate(wrt)}  # fmt: skip
    de, sol = jax.vmap(push, out_axes=(0, None))(tangents)
    return sol, {n: de[i] for i, n in enumerate(wrt)}


# -- written-out forward tangents for a single NES ----------------------------------

FAST = ("nes[0].mass", "nes[0].alpha", "nes[0].damping", "nes[0].at")
_SEED = {"nes[0].alpha": "alpha", "nes[0].damping": "cs", "nes[0].mass": "ms"}

# Tangents stacked per group. XLA:CPU runs the kernels of a loop body inline only while
# every buffer is <= 512 bytes; beyond that it schedules them on its thread pool, which
# costs several times more for kernels this small. A pair of 29-row tangents of one
# run is 464 bytes. Measured, 4 parameters: pairs 2.5x a forward run, singles 2.9x,
# all four 6.1x (1 design); at 4-16 designs pairs were the fastest too.
TANGENT_GROUP = 2


def fast_path_applies(system_layout, wrt: tuple[str, ...], numeric_at: bool) -> bool:
    """The written-out tangents cover one ``NES`` (no other element, no springs, no rigid
    modes, no initial conditions), its mass, alpha, damping and numeric position."""
    lay = system_layout
    ok = lay.element_kinds == ("NES",) and not lay.n_rigid and not lay.n_initial
    return ok and set(wrt) <= set(FAST) and ("nes[0].at" not in wrt or numeric_at)


class NesWeights(NamedTuple):
    """The NES-weighted modal coordinates the load-free tangents use (block form, made
    once per run): zeta_k = U_s,k z_k, so that the NES-point deflection is
    Re(U_s z) = sum_k Re(zeta_k), a plain sum, and the NES force enters zeta through
    Q = U_s * P_s (per mode), a rank-one term like that of z."""

    qb: Any
    qbs: Any
    ur: Any
    ui: Any


def nes_weights(modal: ModalSystem, row: int) -> NesWeights:
    u, q = modal.U[row], modal.U[row] * modal.P[row]
    qb = jnp.concatenate([jnp.real(q), jnp.imag(q)])
    twice = lambda a: jnp.concatenate([a, a])  # noqa: E731
    return NesWeights(qb=qb, qbs=swap(qb), ur=twice(jnp.real(u)), ui=twice(jnp.imag(u)))


class Tangent(NamedTuple):
    """Forward sensitivities along K design parameters, stacked on a trailing axis:
    ``y`` (rows, lanes, K) is d state / d theta (rows as ``StepState.y``). Stacked, so
    that one set of kernels serves the K (a run is bound by kernels per step).

    ``drive``: d(alpha, cs, ms)/d theta, three tuples of K Python floats (unit seeds:
    a term that is zero for all K is never built; XLA does not fold 0 * x).
    ``system``: None, or the derivative along each theta of the NES rows of the step
    system (Pb, iPb, chi_of_z at the NES row, each (2nz, lanes, K)): the design leaves the
    eigenvalues and the load rows unchanged (the NES is folded into the rank-one
    force); only its position moves the NES rows. ``nes``: the run's
    ``NesWeights``; ``d_nes``: their derivative (stacked like ``system``) or None."""

    y: Any
    drive: tuple
    system: tuple | None = None
    nes: NesWeights | None = None
    d_nes: NesWeights | None = None


def _trailing(a):
    """A primal value with a trailing size-1 axis, against the tangents' K."""
    return a if a is None or not jnp.ndim(a) else a[..., None]


def _seed(values: tuple):
    """A per-tangent constant: None where zero for all K, else a float or (K,) array."""
    if not any(values):
        return None
    return values[0] if len(set(values)) == 1 else np.asarray(values, np.float64)


def _newton_partials(k, drive, layout, form: str):
    """At the root: the unit cubic term's average P = d fbar / d alpha and dP/d(delta0),
    dP/d(delta1); the partials G_d1 > 0, G_d0 of the scalar NES equation
    G(delta1; delta0, ...) = 0; and the element's d fbar / d(delta1), d(delta0)
    (``Element.mean_force``)."""
    nes = drive.elements[0]
    units = {n: u for n, _, *u in nes.unit_means(k.d0, k.d1, form)}
    p, p1, p0 = units[3]  # the cubic term's: d fbar / d alpha and its derivatives
    _, f1, f0 = nes.mean_force(k.d0, k.d1, form)
    g_d1 = 1.0 + k.c * (f1 + nes.damping / k.h)
    g_d0 = k.c * (f0 - nes.damping / k.h)
    return p, p0, p1, g_d1, g_d0, f1, f0


def _linear_tangent(tan: Tangent, s: StepSystem, k, nes, ds, nz: int, nr: int, forced: bool):
    """The linear part of a substep's tangent: (dz_lin, dchi_lin, the NES force's
    columns chi_n and dz_n, the NES row i_n in them, and where the attachment point is
    a design leaf dchi_n and ddz_n, else None)."""
    dz = tan.y[: 2 * nz]
    dz_lin = k.Rr * dz + k.Ri * swap(dz)
    dchi_n = ddz_n = None
    if forced:
        chi_n, dz_n, i_n = k.chi_n, k.dz_n, nr
        dchi_lin = re_dot(s.chi_of_z, dz_lin)
        if ds is not None:  # the attachment point moves the NES rows of the system
            d_pb, d_ipb, d_chi_of_z = ds
            ddz_n = -(k.Dr * d_pb + k.Di * d_ipb)
            dchi_lin = dchi_lin.at[nr].add(msum(d_chi_of_z * k.z_lin))
            dchi_n = re_dot(s.chi_of_z, ddz_n).at[nr].add(msum(d_chi_of_z * k.dz_n))
    else:  # dz holds d zeta (``to_nes_coordinates``): the NES row is a plain sum
        chi_n, dz_n, i_n = k.chi_n[nr : nr + 1], -(k.Dr * nes.qb + k.Di * nes.qbs), 0
        dchi_lin = msum(dz_lin[:nz])[None]
        if tan.d_nes is not None:
            ddz_n = -(k.Dr * tan.d_nes.qb + k.Di * tan.d_nes.qbs)
            dchi_n = msum(ddz_n[:nz])[None]
    return dz_lin, dchi_lin, chi_n, dz_n, i_n, dchi_n, ddz_n


def _force_tangent(k, partials, dd0, da, dchi_nn, seeds, cs, ms):
    """d n_bar, the derivative of the step's mean NES force, from the implicit
    function theorem on the Newton equation: G(delta1; delta0, a, c, alpha, cs) = 0
    => d delta1 = -(d G along theta) / G_d1. ``dchi_nn``: how the attachment point
    moves the NES row's own force column (or None); ``seeds``: (d alpha, d cs, d ms)
    or None each."""
    h, d0, d1, c, n_bar = k.h, k.d0, k.d1, k.c, k.n_bar
    p, p0, p1, g_d1, g_d0, f1, f0 = partials
    d_alpha, d_cs, d_ms = seeds
    g_theta = g_d0 * dd0 - da
    if dchi_nn is not None:
        g_theta = g_theta - n_bar * dchi_nn
    if d_ms is not None:
        g_theta = g_theta - d_ms * (n_bar * 0.5 * h**2 / ms**2)
    if d_alpha is not None:
        g_theta = g_theta + d_alpha * (c * p)
    if d_cs is not None:
        g_theta = g_theta + d_cs * (c * (d1 - d0) / h)
    dd1 = -g_theta / g_d1
    dn_bar = (f0 * dd0 + f1 * dd1) + cs * (dd1 - dd0) / h
    if d_alpha is not None:
        dn_bar = dn_bar + d_alpha * p
    if d_cs is not None:
        dn_bar = dn_bar + d_cs * ((d1 - d0) / h)
    return dn_bar


def tangent_step(tan: Tangent, s: StepSystem, drive, layout, fbar, k, partials, rows):
    """A substep's derivative along a group of stacked tangents (see ``substep``).

    Only what dE_NES needs is advanced, since most steps are load-free: the point rows
    of the loads only while a load acts (they feed the input work), the dampers' rows
    and dissipation not at all, and in the load-free phase the modal rows hold d zeta
    (``to_nes_coordinates``), whose NES-point deflection is a plain sum."""
    s, fbar, k, partials = jax.tree_util.tree_map(_trailing, (s, fbar, k, partials))
    nes_el = jax.tree_util.tree_map(_trailing, drive.elements[0])
    cs, ms = nes_el.damping, _trailing(drive.ms[0])
    one = drive.one
    nes = jax.tree_util.tree_map(_trailing, tan.nes)
    ds, dy = tan.system, StepState(y=tan.y, rows=rows)
    d_alpha, d_cs, d_ms = (_seed(v) for v in tan.drive)
    h, n_bar = k.h, k.n_bar
    nz = rows.nz
    nr = layout.nes_rows[0]
    forced = fbar is not None
    dz_lin, dchi_lin, chi_n, dz_n, i_n, dchi_n, ddz_n = _linear_tangent(tan, s, k, nes, ds, nz, nr, forced)
    dd0 = dy.chi[nr] - dy.ws[0]
    da = dchi_lin[i_n] - dy.ws[0] - h * dy.vs[0]
    dn_bar = _force_tangent(k, partials, dd0, da, None if dchi_n is None else dchi_n[i_n], (d_alpha, d_cs, d_ms),
                            cs, ms)  # fmt: skip
    dn_bar = materialize(dn_bar, one)  # stored once, not recomputed by each row using it
    dz1 = dz_lin + dn_bar * dz_n
    dchi1 = dchi_lin + dn_bar * chi_n
    if dchi_n is not None:
        dz1 = dz1 + n_bar * ddz_n
        dchi1 = dchi1 + n_bar * dchi_n
    dvs1 = dy.vs[0] + h * dn_bar / ms
    if d_ms is not None:
        dvs1 = dvs1 - d_ms * (h * n_bar / ms**2)
    dws1 = dy.ws[0] + 0.5 * h * (dy.vs[0] + dvs1)
    dd_delta = (dchi1[i_n] - dws1) - dd0
    dworks = dy.works
    if forced:
        if layout.n_loads:
            dworks = dworks + jnp.stack([fbar[i] * (dchi1[row] - dy.chi[row]) for i, row in enumerate(layout.load_rows)])
    else:
        dchi1 = jnp.concatenate([dy.chi[:nr], dchi1, dy.chi[nr + 1 :]])
    de_d = dy.e_ds[0] + 2.0 * cs * k.d_delta * dd_delta / h
    if d_cs is not None:
        de_d = de_d + d_cs * (k.d_delta**2 / h)
    parts = [dz1, dws1[None], dvs1[None], dchi1, dworks, de_d[None], jnp.zeros((rows.n_dampers + 1, *dws1.shape))]
    return tan._replace(y=jnp.concatenate(parts))


def to_nes_coordinates(tan: Tangent, state: StepState) -> Tangent:
    """The tangent's modal rows dz -> d zeta = U_s dz + (dU_s) z (see ``NesWeights``),
    at the start of the load-free phase, where only the NES-point deflection of the
    structure still matters for E_NES."""
    nz2 = 2 * state.rows.nz
    w = jax.tree_util.tree_map(_trailing, tan.nes)
    dz = tan.y[:nz2]
    d_zeta = w.ur * dz + w.ui * swap(dz)
    if tan.d_nes is not None:
        z = state.y[:nz2, ..., None]
        d_zeta = d_zeta + tan.d_nes.ur * z + tan.d_nes.ui * swap(z)
    return tan._replace(y=tan.y.at[:nz2].set(d_zeta))


def _substep_with_tangents(system, drive, layout, pieces, state, h, form, tans, pair: bool = False):
    """A substep and its tangents; with ``pair`` the state has a pair axis and the
    tangents follow its first entry (the composition's substep)."""
    new, ok, inter = substep(system, drive, layout, pieces, state, h, form, keep=True)
    fbar = inter.fbar
    s, dr = system, drive
    if pair:
        take = lambda x: x if x is None or not jnp.ndim(x) else x[..., 0, :]  # noqa: E731
        s, dr, fbar, inter = jax.tree_util.tree_map(take, (s, dr, fbar, inter))
    partials = _newton_partials(inter, dr, layout, form)  # shared by all tangents
    return new, ok, tuple(tangent_step(t, s, dr, layout, fbar, inter, partials, state.rows) for t in tans)


class TangentHooks:
    """The loop extension that carries written-out tangents (``step_body`` hooks)."""

    def __init__(self, sens: tuple[Tangent, ...], static: Static):
        self.sens, self.static = sens, static

    def _tans(self, c: Loop):
        return tuple(t._replace(y=y) for t, y in zip(self.sens, c.tangents))

    def init(self, init: Loop, run: Run) -> Loop:
        shape = init.state.y.shape
        return init._replace(tangents=tuple(jnp.zeros((*shape, len(t.drive[0]))) for t in self.sens))

    def step(self, c: Loop, run: Run, pieces, s0: StepState, h, forced: bool):
        static, layout = self.static, self.static.layout
        scheme, form = static.scheme, static.scheme.form
        tans = self._tans(c)
        if static.adaptive:  # the scheme's own composition, each substep with its tangents
            def one(carry, hh):
                st, tn = carry
                new, ok, tn = _substep_with_tangents(run.system, run.drive, layout, pieces, st, hh, form, tn)
                return (new, tn), ok

            def pair(carry, h_first, hh):
                st, tn = carry
                h2, pieces2 = jnp.stack([h_first, hh]), pair_pieces(pieces)
                y2 = jnp.broadcast_to(st.y[:, None], (st.y.shape[0], 2, *st.y.shape[1:]))
                both, ok2, tn = _substep_with_tangents(run.system_pair, run.drive_pair, layout, pieces2,
                                                       StepState(y=y2, rows=st.rows), h2, form, tn, True)  # fmt: skip
                first, low = (StepState(y=both.y[:, i], rows=st.rows) for i in (0, 1))
                return (first, tn), low, ok2[0] & ok2[1]

            def plain(carry, hh):
                return substep(run.system, run.drive, layout, pieces, carry[0], hh, form)

            (high, tans), low, ok = compose_embedded(scheme, one, pair, plain, (s0, tans), h)
            return high, low, ok, tans
        high, ok = s0, jnp.array(True)
        for f in scheme.fractions:
            high, conv, tans = _substep_with_tangents(run.system, run.drive, layout, pieces, high, f * h, form, tans)
            ok = ok & conv
        return high, None, ok, tans

    def after(self, out: Loop, c: Loop, accept, s0, h, tans_high) -> Loop:
        new = tuple(jnp.where(accept[:, None], th.y, y) for th, y in zip(tans_high, c.tangents))
        return out._replace(tangents=new)

    def free_phase(self, out: Loop, run: Run) -> Loop:
        """Load-free from here on: the tangents switch to NES-weighted coordinates."""
        tans = tuple(to_nes_coordinates(t._replace(y=y), out.state).y for t, y in zip(self.sens, out.tangents))
        return out._replace(tangents=tans)


@functools.partial(jit, static_argnames=("wrt", "static", "group_size"))
def written_out_gradients(flat: System, wrt: tuple[str, ...], controller, opts: Options, static: Static,
                          group_size: int = 0):  # fmt: skip
    """Forward mode for a single NES's design, written out (see the module docstring).
    The inputs' tangents (NES rows of the step system, ``NesWeights``) come from jvp
    once per run; the tangents are stacked in groups of ``group_size`` (default
    ``TANGENT_GROUP``). Same derivative as ``jvp_gradients`` (tested, every group
    size), at a fraction of its cost."""
    layout = static.layout
    nr = layout.nes_rows[0]

    def inputs(f):
        modal = modal_lanes(f, layout, opts.t_end)
        return block_form(modal), nes_weights(modal, nr), modal

    d_rows = d_nes = None
    if "nes[0].at" in wrt:
        index = leaf_index(flat)
        leaves = jax.tree_util.tree_leaves(flat)
        zeros = [jnp.zeros_like(a) for a in leaves]
        zeros[index["nes[0].at"]] = jnp.ones_like(leaves[index["nes[0].at"]])
        tangent = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(flat), zeros)
        (_, nes, modal), (d_sys, d_nes, _) = jax.jvp(inputs, (flat,), (tangent,))
        d_rows = (d_sys.Pb[nr], d_sys.iPb[nr], d_sys.chi_of_z[nr])
    else:
        _, nes, modal = inputs(flat)
    size = group_size or TANGENT_GROUP
    sens = []
    for i in range(0, len(wrt), size):
        names = wrt[i : i + size]
        seeds = tuple(tuple(float(_SEED.get(n) == f) for n in names) for f in ("alpha", "cs", "ms"))
        stack = lambda a, names=names: jnp.stack([a if n == "nes[0].at" else jnp.zeros_like(a) for n in names], -1)  # noqa: E731
        with_xs = "nes[0].at" in names
        sens.append(Tangent(
            y=None, drive=seeds, nes=nes,
            system=jax.tree_util.tree_map(stack, d_rows) if with_xs else None,
            d_nes=jax.tree_util.tree_map(stack, d_nes) if with_xs else None,
        ))  # fmt: skip
    run = prepare_run(flat, controller, opts, static, modal)
    hooks = TangentHooks(tuple(sens), static)
    out, run = run_loops(flat, controller, opts, static, hooks=hooks, run=run)
    sol = finish(out, run, flat, static)
    d = StepState(y=jnp.concatenate(out.tangents, axis=-1), rows=out.state.rows)  # (rows, lanes, all K)
    work = out.state.work + run.drive.e0
    work_safe = jnp.where(work != 0, work, jnp.nan)
    de = (d.e_d - sol.e_nes[:, None] * d.work) / work_safe[:, None]
    return sol, {n: de[:, i] for i, n in enumerate(wrt)}


# -- reverse mode: the tape, walked backwards ---------------------------------------


def pack_state(state: StepState, h):
    """One real (n_fields, lanes) array of a state and its step (for the tape)."""
    return jnp.concatenate([state.y, h[None]])


def unpack_state(rows_arr, rows) -> tuple[StepState, Any]:
    """Inverse of ``pack_state``: (StepState, h)."""
    return StepState(y=rows_arr[:-1], rows=rows), rows_arr[-1]


class TapeHooks:
    """The loop extension that records the tape (``step_body`` hooks)."""

    def __init__(self, n_tape: int, static: Static):
        self.n_tape, self.static = n_tape, static

    def init(self, init: Loop, run: Run) -> Loop:
        n_fields = init.state.y.shape[0] + 1
        return init._replace(tape=jnp.zeros((self.n_tape, n_fields, init.state.y.shape[1])))

    def step(self, c, run, pieces, s0, h, forced):
        static = self.static
        if static.adaptive:
            high, low, ok = static.scheme.step_and_embedded(run.system, run.drive, run.system_pair, run.drive_pair,
                                                            static.layout, pieces, s0, h)  # fmt: skip
        else:
            (high, ok), low = static.scheme.step(run.system, run.drive, static.layout, pieces, s0, h), None
        return high, low, ok, None

    def after(self, out, c, accept, s0, h, tans_high):
        lanes = jnp.arange(s0.y.shape[1])
        idx = jnp.where(accept, c.n_steps, self.n_tape)  # rejected or done lanes: dropped
        tape = c.tape.at[idx, :, lanes].set(pack_state(s0, h).T, mode="drop")
        return out._replace(tape=tape)

    def free_phase(self, out, run):
        return out


def _advance(static: Static, system, drive, pieces, st, h):
    return static.scheme.advance(system, drive, static.layout, pieces, st, h, static.adaptive)


def _walk_back(tape, rows, t_forced, static: Static, modal, drive, sub0: dict, lam0, n):
    """The tape walked backwards with each step's vjp, every lane from its own last
    step: free vibration first (the last steps, without load terms), then the loaded
    phase. (cotangent of the start state, of the modal fields ``sub0``, of the drive)."""
    lanes = jnp.arange(lam0.shape[1])

    def walk(c, forced: bool):
        """Step every lane whose next tape entry belongs to this phase one step back."""
        j, lam, g_sub, g_drv = c
        st, h = unpack_state(tape[jnp.maximum(j, 0), :, lanes].T, rows)
        active = (j >= 0) if forced else (j >= 0) & (st.t >= t_forced)

        def f(y_, sub, dr):
            s_ = StepState(y=y_, rows=rows)
            pieces = tuple(ld.piece(s_.t + 0.5 * h) for ld in dr.loads) if forced else None
            return _advance(static, block_form(dataclasses.replace(modal, **sub)), dr, pieces, s_, h).y

        _, vjp = jax.vjp(f, st.y, sub0, drive)
        l_y, l_sub, l_drv = vjp(lam)
        lam = jnp.where(active, l_y, lam)
        g_sub = jax.tree_util.tree_map(lambda g, d: g + jnp.where(active, d, 0), g_sub, l_sub)
        # scalar leaves (the run-time 1.0, a zero initial energy) are constants, not
        # parameters: left as they are
        g_drv = jax.tree_util.tree_map(lambda g, d: g if jnp.ndim(g) == 0 else g + jnp.where(active, d, 0),
                                       g_drv, l_drv)  # fmt: skip
        return j - active, lam, g_sub, g_drv

    def pending(c, forced: bool):
        j = c[0]
        if forced:
            return jnp.any(j >= 0)
        t = tape[jnp.maximum(j, 0), rows.t, lanes]
        return jnp.any((j >= 0) & (t >= t_forced))

    zeros_like = lambda tree: jax.tree_util.tree_map(jnp.zeros_like, tree)  # noqa: E731
    c = (n - 1, lam0, zeros_like(sub0), zeros_like(drive))
    c = jax.lax.while_loop(lambda c: pending(c, False), lambda c: walk(c, False), c)
    if static.layout.n_loads:
        c = jax.lax.while_loop(lambda c: pending(c, True), lambda c: walk(c, True), c)
    return c[1:]


@functools.partial(jit, static_argnames=("wrt", "static", "n_tape"))
def reverse_gradients(flat: System, wrt: tuple[str, ...], controller, opts: Options, static: Static, n_tape: int):
    """Reverse mode: the run records the start state and dt of every accepted step;
    a second loop walks it backwards with the step's vjp, accumulating the cotangents
    of the modal system and the drive, which the vjp of their assembly maps to the
    leaves. Same derivative as forward mode (dt held constant)."""
    layout = static.layout
    hooks = TapeHooks(n_tape, static)
    out, run = run_loops(flat, controller, opts, static, hooks=hooks)
    sol = finish(out, run, flat, static)
    tape, final = out.tape, out.state
    index = leaf_index(flat)
    leaves, treedef = jax.tree_util.tree_flatten(flat)
    x = {n: leaves[index[n]] for n in wrt}
    one = run.drive.one

    def inputs(x_):
        f = with_leaf_values(flat, x_)
        modal = modal_lanes(f, layout, opts.t_end)
        return modal, make_drive(f, layout, modal, one)

    (modal, drive), vjp_inputs = jax.vjp(inputs, x)
    n = out.n_steps
    work = final.work + drive.e0
    work_safe = jnp.where(work != 0, work, jnp.nan)
    rows = final.rows
    # dE_NES / d(final state): E_NES = E_d / (sum of works + e0)
    lam0 = jnp.zeros_like(final.y)
    lam0 = lam0.at[rows.e_d : rows.e_d + rows.k].set(1.0 / work_safe)
    lam0 = lam0.at[rows.work : rows.work + rows.n_loads].set(-final.e_d / work_safe**2)
    # Only the fields the step reads get cotangents, and the eigenvalues' (the costly
    # part) only when a structure leaf is asked for: the attachments and loads leave
    # them unchanged.
    structural = any(n.startswith("structure.") for n in wrt)
    sub_keys = ["mu", "P", "U", "B", "weight"] if structural else ["P", "U", "B"]
    sub0 = {key: getattr(modal, key) for key in sub_keys}
    lam, g_sub, g_drv = _walk_back(tape, rows, run.t_forced, static, modal, drive, sub0, lam0, n)
    zeros_like = lambda tree: jax.tree_util.tree_map(jnp.zeros_like, tree)  # noqa: E731
    # The initial state depends on the leaves too (initial conditions): its cotangent
    # is lam at t = 0 pushed through initial_state, and the final work's e0.
    g_modal = dataclasses.replace(zeros_like(modal), **g_sub)
    g_modal = _add_initial_cotangent(g_modal, modal, lam, layout)
    if layout.n_initial:
        g_drv = g_drv._replace(e0=g_drv.e0 + (-final.e_d / work_safe**2))
    (g_x,) = vjp_inputs((g_modal, g_drv))
    return sol, g_x, jnp.max(n)


def _add_initial_cotangent(g_modal, modal, lam, layout):
    """Push the cotangent of the state at t = 0 back to the modal system's initial
    fields (z0, a0, va0, ws0, vs0) through ``initial_state``."""
    from nesjax.engine.stepper import initial_state

    if not layout.n_initial:
        return g_modal
    keys = ("z0", "a0", "va0", "ws0", "vs0", "U", "B")

    def init_y(sub):
        return initial_state(dataclasses.replace(modal, **sub), layout).y

    sub = {k: getattr(modal, k) for k in keys}
    _, vjp = jax.vjp(init_y, sub)
    (g,) = vjp(lam)
    return dataclasses.replace(g_modal, **{k: getattr(g_modal, k) + g[k] for k in keys})


_tape_sizes: dict = {}  # last tape length that sufficed, per (static, t_end, controller)


def _initial_tape(guess: float) -> int:
    """A first tape length: the next power of two above a guess of the step count."""
    return 1 << max(10, math.ceil(math.log2(max(guess, 1))))


def reverse(flat: System, wrt, controller, opts: Options, static: Static, max_bytes: float):
    """Reverse-mode gradients with a tape long enough for every lane (grown and rerun
    if a lane needed more steps); None when the tape would not fit in memory."""
    n_lanes = int(jax.tree_util.tree_leaves(flat)[0].shape[0])
    key = (static, float(opts.t_end), repr(jax.tree_util.tree_leaves(controller)))
    if static.adaptive:
        # Steps crowd where the energy is high, early in a run: at the default rtol the
        # paper's beam took up to 3600, 6800, 12 500, 16 300, 18 000 steps to t_end 1, 2,
        # 5, 10, 20 over designs from alpha 50 to 2000 and A 20 to 200; this guess's
        # power of two holds each, so the reverse program is compiled once.
        guess = 4000 * float(opts.t_end) ** 0.55 * (1.1e-3 / float(controller.rtol)) ** 0.4
    else:
        guess = float(opts.max_steps)
    n_tape = _tape_sizes.get(key) or _initial_tape(guess)
    lay = static.layout
    nz = (lay.n_s - lay.n_rigid) * (1 if lay.pairs else 2)
    n_fields = 2 * nz + 2 * lay.n_rigid + 3 * lay.n_nes + lay.n_rows + lay.n_loads + lay.n_dampers + 2
    while True:
        if n_tape * n_fields * n_lanes * 8 > max_bytes:
            return None
        sol, grads, n_max = reverse_gradients(flat, wrt, controller, opts, static, n_tape)
        n_max = int(n_max)
        if n_max <= n_tape:
            _tape_sizes[key] = n_tape
            return sol, grads
        n_tape = 1 << math.ceil(math.log2(n_max))

