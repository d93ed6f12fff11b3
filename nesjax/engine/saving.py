"""What to save of a run: ``SaveAt`` (uniform time series), and how the samples are
filled: by cubic Hermite interpolation of the physical state inside accepted steps,
so that the output grid never constrains the step size.
"""

from __future__ import annotations

import dataclasses
import math
import os

import jax
import jax.numpy as jnp

from nesjax import checks
from nesjax.engine.layout import Layout, row_vectors
from nesjax.engine.solution import Samples
from nesjax.engine.stepper import StepState

# Output buffers larger than this share of the machine's memory are refused up front.
MEMORY_SHARE = 0.5


def physical_memory() -> float:
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):  # not POSIX: assume 8 GiB
        return 8.0 * 2**30


@checks.keywords
@dataclasses.dataclass(frozen=True)
class SaveAt:
    """Uniform samples on [0, t_end]: ``n`` of them, or one every ``every`` (which
    must divide t_end); neither: no time series.

    Args:
        n: number of samples (>= 2), or None.
        every: sampling interval, or None.

    Raises:
        ValueError: both given, n < 2, or ``every`` not dividing t_end.
    """

    n: int | None = None
    every: float | None = None

    def count(self, t_end: float) -> int:
        """The number of samples for a run to t_end.

        Args:
            t_end: the run's end time.

        Returns:
            The count (0: no time series).

        Raises:
            ValueError: both ``n`` and ``every`` given, n < 2, or ``every`` not dividing t_end.
        """
        if self.n is not None and self.every is not None:
            raise ValueError("give n_samples or save_every, not both")
        if self.every is not None:
            every = checks.positive("save_every", self.every)
            n = int(round(t_end / every)) + 1
            if not math.isclose((n - 1) * every, t_end, rel_tol=1e-9):
                raise ValueError(f"save_every ({every}) must divide t_end ({t_end})")
            return n
        if self.n is None:
            return 0
        return checks.count("n_samples", self.n, 2)

    @staticmethod
    def check_memory(n_samples: int, n_lanes: int, n_dof: int, n_rows: int) -> None:
        """Refuse a time series that would not fit in memory (before any compile).

        Args:
            n_samples: samples per run.
            n_lanes: runs in the batch.
            n_dof: coordinates per run.
            n_rows: point rows saved per run.

        Raises:
            ValueError: when the series would need more than a share of the memory.
        """
        per_sample = (2 * n_dof + n_rows + 13) * 8.0  # q, v, the point rows and the scalar series
        need = n_samples * n_lanes * per_sample * 2  # buffers plus the result copy
        limit = MEMORY_SHARE * physical_memory()
        if need > limit:
            raise ValueError(
                f"n_samples={n_samples} for {n_lanes} run(s) needs about {need / 2**30:.1f} GiB for the time "
                f"series, more than {limit / 2**30:.1f} GiB ({MEMORY_SHARE:.0%} of this machine's memory); use "
                "fewer samples, a shorter t_end or smaller batches"
            )



def physical(modal, state: StepState, layout: Layout):
    """(q, v), shape (n_dof, lanes), from the modal state: the structure's coordinates
    q_s = Q Re(V z)[:m] + N a, then the NES displacements."""
    y = jnp.real(jnp.einsum("ik...,k...->i...", modal.V, state.zr + 1j * state.zi))
    m = y.shape[0] // 2
    q_s = jnp.einsum("ij...,j...->i...", modal.Q, y[:m])
    v_s = jnp.einsum("ij...,j...->i...", modal.Q, y[m:])
    if layout.n_rigid:
        q_s = q_s + jnp.einsum("ij...,j...->i...", modal.N, state.a)
        v_s = v_s + jnp.einsum("ij...,j...->i...", modal.N, state.va)
    return jnp.concatenate([q_s, state.ws]), jnp.concatenate([v_s, state.vs])


def sample_matrices(flat, layout: Layout):
    """Per lane (lanes first): M, K over all coordinates, the NES directions, the
    springs' rows and the point rows (for the sampled series)."""

    def one(system):
        M, _, K = system.matrices()
        S = jnp.stack([system.nes_direction(j) for j in range(len(system.nes))]) if system.nes else jnp.zeros(
            (0, system.n_dof))  # fmt: skip
        springs = jnp.stack([system.point_row(sp.at) for sp in system.springs]) if system.springs else jnp.zeros(
            (0, system.n_dof))  # fmt: skip
        rows = row_vectors(system, layout)
        return dict(M=M, K=K, S=S, springs=springs, rows=rows)

    return jax.vmap(one)(flat)


def _record(mats, elements, ms, q, v, n_s: int):
    """One lane's sampled values at a state (q, v); ``elements`` (NES first, then
    springs) give the energies through their ``potential``s."""
    delta = mats["S"] @ q
    chi_s = mats["springs"] @ q
    k = delta.shape[0]
    stored = 0.5 * v @ mats["M"] @ v + 0.5 * q @ mats["K"] @ q  # K holds the laws' linear terms
    stored = stored + sum(el.nonlinear_potential(delta[j]) for j, el in enumerate(elements[:k])) \
        + sum(el.nonlinear_potential(chi_s[i]) for i, el in enumerate(elements[k:]))  # fmt: skip
    w_s = q[n_s:]
    nes_energy = sum((0.5 * ms[j] * v[n_s + j] ** 2 + el.potential(delta[j]) for j, el in enumerate(elements[:k])),
                     0.0 * stored)  # fmt: skip
    points = mats["rows"] @ q[:n_s]
    return dict(q=q, v=v, w_attach=w_s + delta, w_s=w_s, delta=delta, points=points, stored_energy=stored,
                nes_energy=nes_energy,
                D=jnp.where(stored > 0, nes_energy / jnp.where(stored > 0, stored, 1.0), 0.0))  # fmt: skip


def empty_buffers(n: int, n_lanes: int, flat, layout: Layout):
    n_dof = layout.n_s + layout.n_nes
    k = layout.n_nes
    shapes = {"q": (n, n_lanes, n_dof), "v": (n, n_lanes, n_dof), "w_attach": (n, n_lanes, k),
              "w_s": (n, n_lanes, k), "delta": (n, n_lanes, k), "points": (n, n_lanes, layout.n_rows)}  # fmt: skip
    names = [f.name for f in dataclasses.fields(Samples) if f.name not in ("t", "point_names", "dof_names")]
    return {name: jnp.zeros(shapes.get(name, (n, n_lanes))) for name in names}


def write_samples(run, layout: Layout, s0: StepState, s1: StepState, accept, k, buffers):
    """Fill every sample time in (s0.t, s1.t] of the accepting lanes by cubic Hermite
    interpolation. Buffers are (n_samples, lanes, ...); ``k`` (lanes,) the next index."""
    ts = run.ts
    modal, drive = run.modal, run.drive
    q0, v0 = physical(modal, s0, layout)
    q1, v1 = physical(modal, s1, layout)
    h = s1.t - s0.t
    h = jnp.where(h > 0, h, 1.0)  # the t = 0 sample is written with s0 = s1
    n = ts.shape[0]
    lanes = jnp.arange(k.shape[0])
    e0 = (s0.work + drive.e0, s0.e_d, s0.e_damp)
    e1 = (s1.work + drive.e0, s1.e_d, s1.e_damp)
    ms = jnp.moveaxis(drive.ms, 0, -1)
    record = jax.vmap(lambda m, els, mass, q, v: _record(m, els, mass, q, v, layout.n_s), in_axes=(0, 0, 0, 1, 1))

    def pending(k):
        return accept & (k < n) & (ts[jnp.minimum(k, n - 1)] <= s1.t)

    def body(c):
        k, buf = c
        write = pending(k)
        tk = ts[jnp.minimum(k, n - 1)]
        u = jnp.clip((tk - s0.t) / h, 0.0, 1.0)
        h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
        d00, d10, d01, d11 = (6 * u**2 - 6 * u) / h, 3 * u**2 - 4 * u + 1, (-6 * u**2 + 6 * u) / h, 3 * u**2 - 2 * u
        q = h00 * q0 + h10 * h * v0 + h01 * q1 + h11 * h * v1
        v = d00 * q0 + d10 * v0 + d01 * q1 + d11 * v1
        rec = record(run.mats, drive.elements, ms, q, v)
        lin = lambda i: (1 - u) * e0[i] + u * e1[i]  # noqa: E731  energies: linear inside the step
        rec |= dict(input_work=lin(0), nes_dissipation=lin(1), support_dissipation=lin(2))
        idx = jnp.where(write, k, n)  # out of range: dropped
        buf = {key: buf[key].at[idx, lanes].set(rec[key], mode="drop") for key in buf}
        return k + write, buf

    return jax.lax.while_loop(lambda c: jnp.any(pending(c[0])), body, (k, buffers))


def final_samples(buffers, run, static, flat) -> Samples:
    """The buffers as a ``Samples`` (lanes first)."""
    layout = static.layout
    n_lanes = buffers["q"].shape[1]
    fields = {key: jnp.moveaxis(val, 0, 1) for key, val in buffers.items()}
    names = layout.row_labels
    return Samples(t=jnp.broadcast_to(run.ts, (n_lanes, run.ts.shape[0])), **fields, point_names=names,
                   dof_names=tuple(flat.dof_names))  # fmt: skip
