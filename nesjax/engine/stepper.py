"""One trapezoidal (Newmark average-acceleration) step of a linear structure with
nonlinear attachments, and the Newton solve for their forces.

Each nonlinear element j (an NES or a cubic spring) acts along one point row. Once
the linear (diagonal, ``nesjax.engine.modal``) part of the step is known, the step
reduces to k equations for the elements' new stretches delta1 (k = number of
elements):

    G(delta1) = delta1 - a + C Nbar(delta0, delta1) = 0,
    Nbar_j = alpha_j P(d0_j, d1_j) + k_j (d0_j + d1_j) / 2 + c_j (d1_j - d0_j) / h,

with a the stretches the step would give without element forces and C the (k x k,
positive definite) compliance of the stretches to those forces. One element (the
usual single NES) is a scalar equation: G is strictly increasing, Newton converges
to its unique root; several are a small k x k Newton solve, unrolled.

Two forms of the cubic average P (``form``, the elements' mean-force form; the faces'
``cubic=`` keyword):

* ``"discrete_gradient"`` (default): P = (d0^3 + d0^2 d1 + d0 d1^2 + d1^3) / 4, the
  discrete gradient of delta^4 / 4: the step satisfies the energy identity exactly
  (stored(t1) - stored(t0) = input work - dissipation, to round-off, any step size).
* ``"textbook"``: P = (d0^3 + d1^3) / 2, plain Newmark; its balance closes to O(dt^2).

XLA:CPU workarounds live here and only here: the packed state (one array, one fused
kernel per step), sums over modes as chains of adds (``msum``), ``materialize`` (a
per-lane value computed once instead of in every per-mode kernel), ``fast_sin`` and,
in ``nesjax.engine.sensitivities``, the tangent pairs. Each has a test that it does
not change results.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import operator
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from nesjax.engine.layout import Layout
from nesjax.engine.modal import ModalSystem

N_NEWTON = 3


# -- the packed state --------------------------------------------------------------


class Rows(NamedTuple):
    """Offsets of the packed state's row blocks (static)."""

    nz: int
    r: int  # rigid modes
    k: int  # NES (own masses)
    n_rows: int
    n_loads: int
    n_dampers: int

    @property
    def rigid(self):
        return 2 * self.nz

    @property
    def ws(self):
        return 2 * self.nz + 2 * self.r

    @property
    def chi(self):
        return self.ws + 2 * self.k

    @property
    def work(self):
        return self.chi + self.n_rows

    @property
    def e_d(self):
        return self.work + self.n_loads

    @property
    def e_damp(self):
        return self.e_d + self.k

    @property
    def t(self):
        return self.e_damp + self.n_dampers

    @property
    def size(self):
        return self.t + 1


def rows_of(layout: Layout, nz: int) -> Rows:
    return Rows(nz=nz, r=layout.n_rigid, k=layout.n_nes, n_rows=layout.n_rows, n_loads=layout.n_loads,
                n_dampers=layout.n_dampers)  # fmt: skip


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StepState:
    """Evolving values packed in one real array ``y`` of shape (rows.size, lanes...):

    [Re z (nz), Im z (nz), a (r), va (r), ws (k), vs (k), chi (n_rows), work (per
    force load), e_d (per NES), e_damp (per structure damper), t]: the modal state,
    the rigid-body coordinates, the NES displacements and velocities, the deflections
    at the point rows, the running energies and the time.

    One array, not a pytree of many: a step then writes its state in one fused kernel
    and accepting or rejecting it is one select (on XLA:CPU a run is bound by the
    number of kernels per step, not by arithmetic).
    """

    y: Any
    rows: Rows = dataclasses.field(metadata=dict(static=True))

    def _block(self, start, size):
        return self.y[start : start + size]

    zr = property(lambda self: self.y[: self.rows.nz])
    zi = property(lambda self: self.y[self.rows.nz : 2 * self.rows.nz])
    zb = property(lambda self: self.y[: 2 * self.rows.nz])
    a = property(lambda self: self._block(self.rows.rigid, self.rows.r))
    va = property(lambda self: self._block(self.rows.rigid + self.rows.r, self.rows.r))
    ws = property(lambda self: self._block(self.rows.ws, self.rows.k))
    vs = property(lambda self: self._block(self.rows.ws + self.rows.k, self.rows.k))
    chi = property(lambda self: self._block(self.rows.chi, self.rows.n_rows))
    works = property(lambda self: self._block(self.rows.work, self.rows.n_loads))
    e_ds = property(lambda self: self._block(self.rows.e_d, self.rows.k))
    e_damps = property(lambda self: self._block(self.rows.e_damp, self.rows.n_dampers))
    t = property(lambda self: self.y[self.rows.t])

    @property
    def work(self):
        return _total(self.works, self.y[self.rows.t])

    @property
    def e_d(self):
        return _total(self.e_ds, self.y[self.rows.t])

    @property
    def e_damp(self):
        return _total(self.e_damps, self.y[self.rows.t])

    def with_t(self, t) -> StepState:
        return StepState(y=self.y.at[self.rows.t].set(t), rows=self.rows)


def _total(block, like):
    return functools.reduce(operator.add, [block[i] for i in range(block.shape[0])]) if block.shape[0] else 0.0 * like


# -- what a step needs of the system, in the packed state's real block form ----------


class StepSystem(NamedTuple):
    """The complex ``ModalSystem`` fields a step needs, in real block form (rows
    [Re; Im], 2 nz of them), lanes last, made once per run outside the loop.
    For a complex w = a + ib acting on z: w z = a [zr; zi] + b [-zi; zr] (``swap``).
    """

    mr: Any  # (2nz, lanes) Re mu, twice
    mi: Any  # (2nz, lanes) Im mu, twice
    Pb: Any  # (n_force_rows, 2nz, lanes) [Re P; Im P]
    iPb: Any  # (n_force_rows, 2nz, lanes) [-Im P; Re P]: i P in block form
    chi_of_z: Any  # (n_rows, 2nz, lanes) [Re U, -Im U]: the rows' coordinates chi = Re(U z) = re_dot(chi_of_z, z)
    B: Any  # (n_rows, r, lanes) rigid rows
    weight: Any  # (2nz, lanes) energy weights, twice


def block_form(system: ModalSystem) -> StepSystem:
    """The ``StepSystem`` of a complex ``ModalSystem`` (real block form, made once per run)."""
    re, im = jnp.real, jnp.imag
    twice = lambda a: jnp.concatenate([a, a], axis=0)  # noqa: E731
    rows = lambda a: jnp.concatenate([re(a), im(a)], axis=1)  # noqa: E731
    return StepSystem(
        mr=twice(re(system.mu)), mi=twice(im(system.mu)), Pb=rows(system.P),
        iPb=jnp.concatenate([-im(system.P), re(system.P)], axis=1),
        chi_of_z=jnp.concatenate([re(system.U), -im(system.U)], axis=1), B=system.B, weight=twice(system.weight),
    )  # fmt: skip


class StepInputs(NamedTuple):
    """What the step needs of the attachments, loads and dampers (lanes last).

    elements: the nonlinear elements (NES first, then springs), ``Element`` pytrees
    with (lanes,) leaves and the optional terms that are zero in every run left out
    (``Layout.absent_terms``); the step asks them for their law only through the
    ``Element`` interface. ms: per NES, its mass. loads: the force loads (pytrees,
    lanes last). c: per structure damper, its coefficient. one: a run-time 1.0 for
    ``materialize`` (a constant would be folded away).
    """

    elements: tuple
    ms: Any  # (k_nes, lanes)
    loads: tuple
    c: Any  # (n_dampers, lanes)
    e0: Any = 0.0  # (lanes,) energy of the initial conditions (input at t = 0)
    one: Any = 1.0


def swap(z):
    """[-Im; Re] of a block [Re; Im] (i z)."""
    n = z.shape[0] // 2
    return jnp.concatenate([-z[n:], z[:n]], axis=0)


def msum(x):
    """Sum over the leading (mode) axis as a chain of adds: elementwise, so XLA fuses
    it into its producers and consumers (a reduce would be a kernel of its own)."""
    if x.shape[0] == 0:  # no elastic modes (an all-rigid structure)
        return jnp.zeros(x.shape[1:], x.dtype)
    return functools.reduce(operator.add, [x[k] for k in range(x.shape[0])])


def re_dot(rows, z):
    """Re(U z) for block rows (rows, 2nz, lanes) and z (2nz, lanes)."""
    if z.shape[0] == 0:
        return jnp.zeros((rows.shape[0],) + z.shape[1:], z.dtype)
    return functools.reduce(operator.add, [rows[:, k] * z[k] for k in range(z.shape[0])])


def materialize(x, one):
    """x, computed once per lane and stored, not recomputed by every consumer.

    XLA fuses cheap per-lane arithmetic into each kernel that uses it, recomputing
    it once per mode (and per consumer); a division by a run-time 1.0 counts as
    expensive, so XLA keeps it, and what feeds it, in a kernel of its own.
    """
    return x / one


_SIN_COEFFS = tuple((-1.0) ** k / math.factorial(2 * k + 1) for k in range(12))


def fast_sin(x):
    """sin(x) to ~1 ulp from a Taylor polynomial after reduction to [-pi/2, pi/2].

    A dozen fused multiply-adds; XLA's CPU sine is several times dearer, and it is
    evaluated once per mode and lane (XLA fuses it into the per-mode kernels).
    """
    r = x - 2.0 * math.pi * jnp.round(x / (2.0 * math.pi))  # [-pi, pi]
    r = jnp.where(r > 0.5 * math.pi, math.pi - r, jnp.where(r < -0.5 * math.pi, -math.pi - r, r))
    r2 = r * r
    acc = jnp.full_like(r, _SIN_COEFFS[-1])
    for c in _SIN_COEFFS[-2::-1]:
        acc = acc * r2 + c
    return r * acc


def initial_state(system: ModalSystem, layout: Layout) -> StepState:
    """The state at t = 0 (rest, or the initial conditions), lanes last."""
    nz = system.mu.shape[0]
    rows = rows_of(layout, nz)
    lanes = system.mu.shape[1:]
    z0 = system.z0
    chi = jnp.real(jnp.einsum("rk...,k...->r...", system.U, z0)) + jnp.einsum("rj...,j...->r...", system.B, system.a0)
    parts = [jnp.real(z0), jnp.imag(z0), system.a0, system.va0, system.ws0, system.vs0, chi,
             jnp.zeros((layout.n_loads, *lanes)), jnp.zeros((layout.n_nes, *lanes)),
             jnp.zeros((layout.n_dampers, *lanes)), jnp.zeros((1, *lanes))]  # fmt: skip
    return StepState(y=jnp.concatenate([jnp.asarray(p, jnp.float64) for p in parts]), rows=rows)


class Intermediates(NamedTuple):
    """What the written-out tangent of a substep needs of the primal substep
    (single-element systems)."""

    Rr: Any
    Ri: Any
    Dr: Any
    Di: Any
    z_lin: Any
    dz_n: Any
    chi_n: Any
    chi: Any
    d0: Any
    d1: Any
    c: Any
    h: Any
    n_bar: Any
    d_delta: Any
    dchi: Any
    fbar: Any


def _solve_small(J, g):
    """x with J x = g for a static k x k system per lane (J: list of lists, g: list
    of (lanes,) arrays), by unrolled Gauss-Jordan elimination (no LAPACK inside the
    loop). J = I + C D is well conditioned (C positive definite, D >= 0 diagonal): no
    pivoting needed."""
    k = len(g)
    A = [list(row) for row in J]
    b = list(g)
    for p in range(k):
        inv = 1.0 / A[p][p]
        A[p] = [a * inv for a in A[p]]
        b[p] = b[p] * inv
        for i in range(k):
            if i != p:
                f = A[i][p]
                A[i] = [a - f * ap for a, ap in zip(A[i], A[p])]
                b[i] = b[i] - f * b[p]
    return b


class Propagator(NamedTuple):
    """What a trapezoidal substep of size h needs that depends on h and the system
    only, not on the state: R(h), D(h) per mode and, per element, the change of z
    and of every point row per unit element force, and the compliance matrix.

    The per-lane loop makes it inside every substep (XLA fuses it into the step's
    kernels); a lockstep block makes it once per step size and applies it to many
    substeps (``nesjax.engine.lockstep``)."""

    h: Any
    Rr: Any
    Ri: Any
    Dr: Any
    Di: Any
    dz_n: Any  # per element: (2nz, lanes) change of z per unit force, -D P_j
    chi_n: Any  # per element: (n_rows, lanes) change of every point row per unit force
    Cm: Any  # (k x k) lists: compliance of the stretches to the element forces


def propagator(system: StepSystem, drive: StepInputs, layout: Layout, h, store: bool = False) -> Propagator:
    """The ``Propagator`` of substeps of size h (``store``: each array computed once
    and kept, not re-fused into every consumer: for data shared by many substeps or
    many lanes)."""
    s = system
    keep = (lambda x: materialize(x, drive.one)) if store else (lambda x: x)  # noqa: E731
    # R = (1 + h mu / 2) / (1 - h mu / 2) = 2 / (1 - h mu / 2) - 1, D = h / (1 - h mu / 2)
    ar, ai = 1.0 - 0.5 * h * s.mr, -0.5 * h * s.mi
    inv = 1.0 / (ar * ar + ai * ai)
    Rr, Ri, Dr, Di = (keep(x) for x in (2.0 * ar * inv - 1.0, -2.0 * ai * inv, h * ar * inv, -h * ai * inv))
    el_rows = layout.element_rows
    # change of z (and of every point row) per unit force of each element: -D P_j
    dz_n = [keep(-(Dr * s.Pb[row] + Di * s.iPb[row])) for row in el_rows]
    chi_n = [re_dot(s.chi_of_z, d) for d in dz_n]
    if layout.n_rigid:
        chi_n = [c - 0.5 * h**2 * re_dot(s.B, s.B[row]) for c, row in zip(chi_n, el_rows)]
    chi_n = [keep(c) for c in chi_n]
    k_el, k_nes = layout.n_elements, layout.n_nes
    Cm = [[-chi_n[m][row] for m in range(k_el)] for row in el_rows]
    for j in range(k_nes):
        Cm[j][j] = Cm[j][j] + 0.5 * h**2 / drive.ms[j]
    if store:
        Cm = [[keep(c) for c in row] for row in Cm]
    return Propagator(h, Rr, Ri, Dr, Di, dz_n, chi_n, Cm)


def substep(system: StepSystem, drive: StepInputs, layout: Layout, pieces, state: StepState, h, form: str,
            keep: bool = False, prop: Propagator | None = None):  # fmt: skip
    """One trapezoidal step of size h (may be negative inside a composition).

    Layout: modes first, lanes (independent runs) last; every per-run quantity (h,
    the drive, the state's scalars) has the lane shape, so one call advances a whole
    batch with vectorised elementwise kernels. The complex modal arithmetic is written
    out in real and imaginary parts and mode sums as chains of adds, so that the whole
    step fuses into a few elementwise kernels.

    ``pieces``: per force load, the smooth piece of its force used for the whole step
    (``Load.piece`` at the step's midpoint), so that the substeps of a composition,
    which reach outside [t, t + h], see a smooth force; None in the free phase after
    every load has ended (no load terms are built at all). ``prop``: the step size's
    ``Propagator`` when the caller has it (made here otherwise).

    Returns (new state, Newton converged) and, with ``keep``, the ``Intermediates``
    the written-out tangents need (single-element systems).
    """
    if prop is None:
        prop = propagator(system, drive, layout, h, store=jnp.shape(system.mr)[-1] < state.y.shape[-1])
    lin = _linear_step(system, drive, layout, pieces, state, prop)
    h = prop.h
    el = _element_step(system, drive, layout, prop, state, lin, form)
    new, d_delta, dchi = _new_state(drive, layout, state, lin, el, h)
    if not keep:
        return new, el.converged
    inter = Intermediates(prop.Rr, prop.Ri, prop.Dr, prop.Di, lin.z, prop.dz_n[0], prop.chi_n[0], state.chi, el.d0[0],
                          el.d1[0], prop.Cm[0][0], h, el.n_bar[0], d_delta[0], dchi, lin.fbar)  # fmt: skip
    return new, el.converged, inter


class LinearStep(NamedTuple):
    """The substep without element forces: modal state z, point rows chi, rigid-body
    coordinates a, va (None without rigid modes), and the loads' mean forces fbar
    (None in the free phase)."""

    z: Any
    chi: Any
    a: Any
    va: Any
    fbar: Any


def _linear_step(s: StepSystem, drive: StepInputs, layout: Layout, pieces, state: StepState, prop: Propagator) -> LinearStep:
    """z R(h) plus the loads' trapezoidal forcing; rigid modes exactly."""
    h, t0 = prop.h, state.t
    t1 = t0 + h
    z = state.zb
    z_lin = prop.Rr * z + prop.Ri * swap(z)
    r = state.rows.r
    a_lin = va_lin = None
    if r:
        a_lin, va_lin = state.a + h * state.va, state.va
    fbar = None
    if pieces is not None:
        f0 = [ld.force(t0, pc, fast_sin) for ld, pc in zip(drive.loads, pieces)]
        f1 = [ld.force(t1, pc, fast_sin) for ld, pc in zip(drive.loads, pieces)]
        fbar = materialize(0.5 * (jnp.stack(f0) + jnp.stack(f1)), drive.one)  # (n_loads, lanes)
        g = gs = 0.0
        for i, row in enumerate(layout.load_rows):
            g = g + fbar[i] * s.Pb[row]
            gs = gs + fbar[i] * s.iPb[row]
        z_lin = z_lin + prop.Dr * g + prop.Di * gs
        if r:  # a'' = sum_l fbar_l B_l: exact for the trapezoidal rule
            acc = sum(fbar[i] * s.B[row] for i, row in enumerate(layout.load_rows))
            a_lin, va_lin = a_lin + 0.5 * h**2 * acc, va_lin + h * acc
    chi_lin = re_dot(s.chi_of_z, z_lin)
    if r:
        chi_lin = chi_lin + re_dot(s.B, a_lin)
    return LinearStep(z_lin, chi_lin, a_lin, va_lin, fbar)


class ElementStep(NamedTuple):
    """The substep with the element forces: per element its stretches d0, d1 and mean
    force n_bar (lists; None without elements), the new z, chi, a, va, and whether
    every Newton solve converged."""

    d0: list
    d1: list | None
    n_bar: list | None
    z: Any
    chi: Any
    a: Any
    va: Any
    converged: Any


def _element_step(s: StepSystem, drive: StepInputs, layout: Layout, prop: Propagator, state: StepState, lin: LinearStep,
                  form: str) -> ElementStep:  # fmt: skip
    """The elements' forces by Newton (``_newton``), added to the linear step along
    their unit-force responses."""
    h = prop.h
    k_el, k_nes = layout.n_elements, layout.n_nes
    el_rows = layout.element_rows
    chi, ws, vs = state.chi, state.ws, state.vs
    # per element, (lanes,) arrays in Python lists: no stacking inside the step
    d0 = [chi[row] - (ws[j] if j < k_nes else 0.0) for j, row in enumerate(el_rows)]
    if not k_el:
        return ElementStep(d0, None, None, lin.z, lin.chi, lin.a, lin.va, jnp.ones(h.shape, bool))
    a = [lin.chi[row] - ((ws[j] + h * vs[j]) if j < k_nes else 0.0) for j, row in enumerate(el_rows)]
    n_bar, d1, step_size = _newton(d0, a, prop.Cm, drive, layout, h, form)
    n_bar = [materialize(nb, drive.one) for nb in n_bar]
    converged = functools.reduce(operator.and_, [
        jnp.abs(st) <= 1e-10 * (jnp.abs(x1) + jnp.abs(x0) + jnp.abs(aa) + 1e-300)
        for st, x1, x0, aa in zip(step_size, d1, d0, a)])  # fmt: skip
    z1 = lin.z + sum(n_bar[j] * prop.dz_n[j] for j in range(k_el))
    chi1 = lin.chi + sum(n_bar[j] * prop.chi_n[j] for j in range(k_el))
    a_lin, va_lin = lin.a, lin.va
    if state.rows.r:
        acc = -sum(n_bar[j] * s.B[row] for j, row in enumerate(el_rows))
        a_lin, va_lin = a_lin + 0.5 * h**2 * acc, va_lin + h * acc
    return ElementStep(d0, d1, n_bar, z1, chi1, a_lin, va_lin, converged)


def _new_state(drive: StepInputs, layout: Layout, state: StepState, lin: LinearStep, el: ElementStep, h):
    """The packed new state: the NES masses' own step, the load work and the dampers'
    dissipation booked. Returns (state, per-NES change of stretch, change of chi)."""
    rows, k_nes = state.rows, layout.n_nes
    ws, vs = state.ws, state.vs
    # NES masses: ms (vs1 - vs0) / h = Nbar, ws1 = ws0 + h (vs0 + vs1) / 2
    d_delta = []
    if k_nes:
        vs1 = [vs[j] + h * el.n_bar[j] / drive.ms[j] for j in range(k_nes)]
        ws1 = [ws[j] + 0.5 * h * (vs[j] + vs1[j]) for j in range(k_nes)]
    dchi = el.chi - state.chi
    if k_nes:
        d_delta = [(el.chi[row] - ws1[j]) - el.d0[j] for j, row in enumerate(layout.nes_rows)]
    works = state.works
    if lin.fbar is not None and layout.n_loads:
        works = works + jnp.stack([lin.fbar[i] * dchi[row] for i, row in enumerate(layout.load_rows)])
    parts = [el.z]
    if rows.r:
        parts += [el.a, el.va]
    if k_nes:
        parts += [jnp.stack(ws1), jnp.stack(vs1)]
    parts += [el.chi, works]
    if k_nes:
        parts.append(jnp.stack([state.e_ds[j] + drive.elements[j].viscous * d_delta[j] ** 2 / h for j in range(k_nes)]))
    if layout.n_dampers:
        parts.append(state.e_damps + jnp.stack([drive.c[d] * dchi[row] ** 2 for d, row in
                                                enumerate(layout.damper_rows)]) / h)  # fmt: skip
    parts.append((state.t + h)[None])
    return StepState(y=jnp.concatenate(parts), rows=rows), d_delta, dchi


def _newton(d0, a, Cm, drive: StepInputs, layout: Layout, h, form: str):
    """Newton on G(d1) = d1 - a + C Nbar(d0, d1) = 0 for the elements' stretches
    (lists of per-element (lanes,) arrays; C a list of lists).

    Starts from the step linearised about delta0, then a fixed number of iterations
    (unrolled). Derivatives (jvp) need only the last iteration: with the earlier
    iterates held constant, its tangent is the implicit-function derivative
    -G_p / G' (exact once converged), at a third of the cost of differentiating every
    iteration. Returns (Nbar at the root, the root, the last Newton step)."""
    k = len(d0)
    elements = drive.elements

    def force(j, d1):
        n_bar, dn, _ = elements[j].mean_force(d0[j], d1, form)
        cs = elements[j].viscous
        if cs is not None:
            n_bar, dn = n_bar + cs * (d1 - d0[j]) / h, dn + cs / h
        return n_bar, dn

    def linear_start(j):
        n0, slope = elements[j].force(d0[j]), 0.5 * elements[j].stiffness(d0[j])
        cs = elements[j].viscous
        if cs is not None:
            slope = slope + cs / h
        return n0, slope

    if k == 1:  # the scalar path of one element
        c = Cm[0][0]
        n0, slope = linear_start(0)
        d1 = d0[0] + (a[0] - d0[0] - c * n0) / (1.0 + c * slope)
        d1 = jax.lax.stop_gradient(d1)
        step = jnp.zeros(())
        for i in range(N_NEWTON):
            n_bar, dn = force(0, d1)
            step = (d1 - a[0] + c * n_bar) / (1.0 + c * dn)
            d1 = d1 - step
            if i < N_NEWTON - 2:
                d1 = jax.lax.stop_gradient(d1)
        n_bar, _ = force(0, d1)
        return [n_bar], [d1], [step]
    # k elements: J = I + C diag(dNbar/dd1), solved per lane by unrolled elimination
    starts = [linear_start(j) for j in range(k)]
    J0 = [[(1.0 if i == j else 0.0) + Cm[i][j] * starts[j][1] for j in range(k)] for i in range(k)]
    rhs = [a[i] - d0[i] - sum(Cm[i][j] * starts[j][0] for j in range(k)) for i in range(k)]
    d1 = [jax.lax.stop_gradient(x0 + dx) for x0, dx in zip(d0, _solve_small(J0, rhs))]
    step = [jnp.zeros(())] * k
    for it in range(N_NEWTON):
        forces = [force(j, d1[j]) for j in range(k)]
        g = [d1[i] - a[i] + sum(Cm[i][j] * forces[j][0] for j in range(k)) for i in range(k)]
        J = [[(1.0 if i == j else 0.0) + Cm[i][j] * forces[j][1] for j in range(k)] for i in range(k)]
        step = _solve_small(J, g)
        d1 = [x - dx for x, dx in zip(d1, step)]
        if it < N_NEWTON - 2:
            d1 = [jax.lax.stop_gradient(x) for x in d1]
    n_bar = [force(j, d1[j])[0] for j in range(k)]
    return n_bar, d1, step
