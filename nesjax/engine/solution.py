"""What a run returns: ``Solution``, ``Samples``, and the status bits.

Failures live in the data: every run (lane) has a status word, the OR of the bits
below (0: ok), checked on the host afterwards (``Solution.raise_if_failed``); nothing
inside a batched loop raises.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import numpy as np

OK = 0
MAX_STEPS = 1
DT_MIN = 2
NEWTON_FAILED = 4
NONFINITE = 8
INACCURATE = 16  # E_NES not vouched for: 2 x its error estimate above the accuracy, or unsettled
NO_INPUT = 32  # the loads put no energy in: E_NES = E_d / W_in is undefined (NaN)
BAD_BASIS = 64  # the structure's modal basis is ill-conditioned (undetected rigid-body modes)
STATUS_NAMES = {
    MAX_STEPS: "max_steps reached",
    DT_MIN: "dt below dt_min",
    NEWTON_FAILED: "Newton not converged",
    NONFINITE: "non-finite state",
    INACCURATE: "error bound (2 x estimate) above requested accuracy, or refinement unsettled",
    NO_INPUT: "no input energy (E_NES undefined)",
    BAD_BASIS: "ill-conditioned modal basis",
}
# Bits that mean the numbers are not to be used at all (INACCURATE: use with care).
FAILED = MAX_STEPS | DT_MIN | NEWTON_FAILED | NONFINITE | NO_INPUT | BAD_BASIS


def describe_status(status: int) -> str:
    """The names of the bits set in a status word.

    Args:
        status: a run's ``status`` (an integer).

    Returns:
        ``"ok"`` for 0, else the descriptions of the bits set (``STATUS_NAMES``),
        joined by commas (``"max_steps reached, dt below dt_min"``).
    """
    status = int(status)
    if status == OK:
        return "ok"
    return ", ".join(name for bit, name in STATUS_NAMES.items() if status & bit)


def _static(default=None):
    return dataclasses.field(default=default, metadata=dict(static=True))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Samples:
    """Uniformly sampled time series of a run (cubic Hermite interpolation inside the
    steps). Every field has the sample axis first (after any batch axes); all values
    are non-dimensional. Per-NES series have a trailing NES axis when the system has
    several NES.

    Attributes:
        t: sample times, 0 to t_end.
        q, v: generalised coordinates (``System.dof_names``; for the paper's beam
            [theta, w_r, eta_1..eta_N, w_s]) and their velocities.
        w_attach: structure deflection at each NES's point (paper: at x_s).
        w_s: NES displacement. delta: NES stretch w(at) - w_s.
        points: deflections at the system's point rows (``point_names``);
            ``at(name)`` picks one (``w_left``/``w_right``: the beam's ends).
        input_work, nes_dissipation, support_dissipation: running energies W_in(t),
            E_d(t) (all NES) and the structure's own dampers (the supports of the
            paper's beam).
        stored_energy: kinetic + elastic + attachment spring energy.
        nes_energy: kinetic and spring energy of the NES.
        D: nes_energy / stored_energy, a fraction in [0, 1] (paper eq. 13; the
            plots show it in percent).
    """

    t: Any
    q: Any
    v: Any
    w_attach: Any
    w_s: Any
    delta: Any
    points: Any
    input_work: Any
    nes_dissipation: Any
    support_dissipation: Any
    stored_energy: Any
    nes_energy: Any
    D: Any
    point_names: tuple = _static(())
    dof_names: tuple = _static(())

    def at(self, name: str):
        """The deflection series at a named point of the structure.

        Args:
            name: a point name of the run's structure (``"x1"``, ``"tip"``, ...).

        Returns:
            The series, shape ``(..., n_samples)``.

        Raises:
            ValueError: no row of this run is at that point.
        """
        if name not in self.point_names:
            raise ValueError(f"no series at point {name!r}; this run has {[n for n in self.point_names if n]}")
        return self.points[..., self.point_names.index(name)]

    @property
    def w_left(self):
        """Deflection at x = -1/2 (the paper's beam: ``at("x1")``)."""
        return self.at("x1")

    @property
    def w_right(self):
        """Deflection at x = +1/2 (``at("x2")``)."""
        return self.at("x2")

    def __repr__(self) -> str:
        t = np.asarray(self.t)
        return (f"Samples({t.shape[-1]} samples, t in [{t.min():.4g}, {t.max():.4g}], batch {t.shape[:-1]}; "
                f"fields: t, q, v, w_attach, w_s, delta, points, energies, D)")


# Long names of the sampled series and the kind of their units (for files and plots):
# a structure's ``units`` says what a kind is in (the beams: the paper's scales).
SAMPLE_META = {
    "t": ("time", "time"),
    "q": ("generalised coordinates", "length"),
    "v": ("generalised velocities", "velocity"),
    "w_attach": ("structure deflection at the NES attachment point", "length"),
    "w_s": ("NES displacement", "length"),
    "delta": ("NES stretch w(at) - w_s", "length"),
    "points": ("deflections at the system's points", "length"),
    "input_work": ("input work W_in(t)", "energy"),
    "nes_dissipation": ("energy dissipated by the NES dampers E_d(t)", "energy"),
    "support_dissipation": ("energy dissipated by the structure's dampers (the supports)", "energy"),
    "stored_energy": ("kinetic + elastic + attachment spring energy", "energy"),
    "nes_energy": ("kinetic + spring energy of the NES", "energy"),
    "D": ("share of the stored energy held by the NES (paper eq. 13)", "1"),
}


def unit_of(kind: str, units: dict) -> str:
    """The unit of a quantity of ``kind`` (a ``SAMPLE_META`` kind: time, length, velocity,
    energy, or "1") in a structure's ``units`` table."""
    return units.get(kind, "1 (fraction)" if kind == "1" else kind)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Solution:
    """Result of a run (a pytree: for a batch every field gains its batch axes).

    Attributes:
        e_nes: E_d(t_end) / W_in(t_end), the NES efficiency (paper eq. 12), all NES.
        e_nes_upper: (E_d + stored) / W_in. The limit E_NES(infinity) lies in
            [e_nes, e_nes_upper]: the energy still stored is eventually dissipated by
            the NES or by the structure.
        input_work, nes_dissipation, support_dissipation, stored_energy: energies at
            t_end (initial-condition energy counts as input; support_dissipation is
            the structure's own dampers).
        energy_residual: W_in - stored - E_d - E_support, the discrete energy balance
            (round-off with the default discrete-gradient cubic).
        error_estimate: estimated error of ``e_nes``, in E_NES units:
            |E_NES - E_NES of a coarser companion run| (``estimate=True``); NaN when
            not estimated.
        local_error_sum: the step-size controller's accumulated local error measure
            (per unit input energy): a conservative figure of the controller, not an
            estimate of the E_NES error; 0 in fixed-step mode.
        status: OR of the status bits (0 = ok; ``describe_status``).
        n_steps, n_rejected: accepted and rejected steps. t_final: time reached.
        e_nes_each, nes_dissipation_each: per NES (trailing axis).
        input_work_each: per load (trailing axis; the initial conditions' energy, if
            any, is the last entry).
        damper_dissipation: per structure damper (trailing axis).
        samples: ``Samples`` or None.
        n_wanted: lockstep runs (maps): the steps this lane's own error would have
            asked for (its cost had it run alone); None otherwise.
        refinements: with an estimate, the refinement rounds each run took (rtol / 4
            each; 0: none needed; ``nesjax.engine.refine``); None without.
        e_nes_companion: lockstep runs with a companion: E_NES of the same run at
            twice the step (the same clock and control), whose difference from
            ``e_nes`` gives the estimate; None otherwise.
        gradients: with an ``adjoint`` (``Forward`` / ``Reverse``), {leaf path:
            dE_NES / d leaf} with the batch shape; None without.
    """

    e_nes: Any
    e_nes_upper: Any
    input_work: Any
    nes_dissipation: Any
    support_dissipation: Any
    stored_energy: Any
    energy_residual: Any
    error_estimate: Any
    local_error_sum: Any
    status: Any
    n_steps: Any
    n_rejected: Any
    t_final: Any
    e_nes_each: Any = None
    nes_dissipation_each: Any = None
    input_work_each: Any = None
    damper_dissipation: Any = None
    samples: Samples | None = None
    n_wanted: Any = None
    refinements: Any = None
    e_nes_companion: Any = None
    e_nes_companions: Any = None
    gradients: Any = None

    @property
    def ok(self):
        """True (per lane) where no status bit is set."""
        return self.status == OK

    def raise_if_failed(self) -> Solution:
        """Raise on the host if any run (lane) failed.

        INACCURATE alone (an error estimate above the requested accuracy) is not a
        failure: the numbers are usable with their estimate.

        Returns:
            The solution itself, so that calls chain.

        Raises:
            RuntimeError: naming how many lanes failed and why the first one did.
        """
        status = np.atleast_1d(np.asarray(self.status))
        bad = np.flatnonzero(status & FAILED)
        if bad.size:
            first = int(bad[0])
            raise RuntimeError(
                f"{bad.size} of {status.size} run(s) failed; first (index {first}): "
                f"{describe_status(status[first])}"
            )
        return self

    def summary(self) -> dict[str, Any]:
        """Host-side dict of the results (for JSON), with ``status_text``.

        Returns:
            ``{field: float, int or list}`` for every field but the samples, plus
            ``status_text`` (``describe_status`` of each status).
        """
        out = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "samples" or value is None:
                continue
            if isinstance(value, dict):
                out[f.name] = {k: np.asarray(v).tolist() for k, v in value.items()}
                continue
            out[f.name] = np.asarray(value).tolist()
        out["status_text"] = describe_status(out["status"]) if np.ndim(out["status"]) == 0 else None
        return out

    def __repr__(self) -> str:
        shape = np.shape(self.e_nes)
        if shape:
            e = np.asarray(self.e_nes)
            bad = int(np.count_nonzero(np.asarray(self.status) & FAILED))
            return (f"Solution(batch {shape}, e_nes in [{np.nanmin(e):.4g}, {np.nanmax(e):.4g}], "
                    f"{bad} failed, samples={'yes' if self.samples is not None else 'no'})")
        est = float(self.error_estimate)
        est_txt = "not estimated" if math.isnan(est) else f"{est:.1e}"
        return (f"Solution(e_nes={float(self.e_nes):.6g}, e_nes_upper={float(self.e_nes_upper):.6g}, "
                f"error_estimate={est_txt}, input_work={float(self.input_work):.4g}, "
                f"status={int(self.status)} ({describe_status(self.status)}), n_steps={int(self.n_steps)}, "
                f"samples={'yes' if self.samples is not None else 'no'})")
