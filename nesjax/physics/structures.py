"""Linear structures: what a structure IS (its mass, damping and stiffness matrices and
the influence rows of its points), no solver.

Every structure is a pytree (``physics_dataclass``): its physical parameters are
leaves (batched, mapped, differentiated), shape-setting integers are static. Each
gives

* ``matrices()``: (M, C, K), the (n, n) mass, damping and stiffness matrices;
* ``point_row(at)``: the row b with w(at) = b . q, for a point name (``"x1"``) or a
  position (a number, on beams);
* ``dampers()``: coefficients c_i and rows r_i with C = sum_i c_i r_i r_i^T, so that
  the energy each damper dissipates is booked on its own (``damper_names()``);
* ``check()`` and ``check_point(at)``: ``ValueError`` naming the bad field.

All quantities are non-dimensional; for the beams, lengths are in units of the beam's
length L, time in sqrt(m L^4 / EI), forces in EI / L^2 (paper eq. 14).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from nesjax.physics.modes import (
    cantilever_phi,
    cantilever_roots,
    free_free_roots,
    phi,
    pinned_phi,
    pinned_roots,
)
from nesjax.physics.tree import check_real, concrete, physics_dataclass, static

# The units results carry, by kind of quantity. A structure given in its own units
# (an Oscillator, a Chain, matrices) says so; the beams are in the paper's scales.
SYSTEM_UNITS = {
    "summary": "in the system's own units (those of its masses, stiffnesses, dampings and loads)",
    "time": "the system's time unit", "length": "the system's length unit",
    "velocity": "length unit / time unit", "energy": "the system's energy unit (force unit x length unit)",
}  # fmt: skip
BEAM_UNITS = {
    "summary": "non-dimensional (paper eq. 14): length L, time t0 = sqrt(m L^4 / EI), energy EI / L",
    "time": "t0 = sqrt(m L^4 / EI)", "length": "L (rotations: rad)", "velocity": "L / t0 (rotations: rad / t0)",
    "energy": "EI / L",
}  # fmt: skip


class Structure:
    """The interface of a linear structure: what the engine asks of one.

    A new kind of structure subclasses ``Structure`` as a ``physics_dataclass`` (its
    physical parameters are pytree leaves, shape-setting integers static) and gives
    ``n_dof``, ``matrices``, ``point_row``, ``undamped`` and, where it has named
    points or discrete dampers, ``point_names``, ``dampers`` and ``damper_names``.
    For a structure given as matrices, ``MatrixStructure`` needs no subclass.
    """

    name = "structure"
    domain: tuple[float, float] | None = None  # beams: the positions a number may give (x)
    units = SYSTEM_UNITS  # what the results' numbers are in, by kind (time, length, velocity, energy)
    # M is diagonal (lumped or modal masses): the engine scales by 1 / diag(M) instead
    # of solving with M. A structure says so; the engine lists no structure classes.
    diagonal_mass = False

    @property
    def n_dof(self) -> int:
        """The number of coordinates n (static)."""
        raise NotImplementedError

    @property
    def dof_names(self) -> tuple[str, ...]:
        """One name per coordinate (for saved series); ``q1, q2, ...`` by default."""
        return tuple(f"q{i + 1}" for i in range(self.n_dof))

    @property
    def point_names(self) -> tuple[str, ...]:
        """The named points loads and attachments may act at."""
        return ()

    def matrices(self):
        """The structure's linear matrices.

        Returns:
            ``(M, C, K)``: (n, n) mass, damping and stiffness (JAX arrays; M symmetric
            positive definite, C and K symmetric positive semi-definite).
        """
        raise NotImplementedError

    def point_row(self, at):
        """The influence row of a point: its deflection is w(at) = b @ q.

        Args:
            at: a point name or (beams) a position.

        Returns:
            A ``(n,)`` JAX array.
        """
        raise NotImplementedError

    def can_move(self, at):
        """Whether the point ``at`` can move (per design): its influence row is not zero
        (False at a pinned or clamped point, where a force does no work). A host-side
        check on concrete values; structures whose points always move say so without
        evaluating the row (no JAX work before the run's one compile).

        Args:
            at: a point name or (beams) a position.

        Returns:
            A NumPy bool, or an array of them over the batch.
        """
        with jax.ensure_compile_time_eval():  # concrete values, also inside a caller's jit
            row = np.asarray(self.point_row(at))
        return np.any(row != 0, axis=-1)

    def dampers(self):
        """The discrete dampers, C = sum_i c_i r_i r_i^T plus any distributed part, so
        that the energy each one dissipates is booked on its own.

        Returns:
            ``(coefficients (d,), rows (d, n))``; d may be 0.
        """
        return jnp.zeros((0,)), jnp.zeros((0, self.n_dof))

    def damper_names(self) -> tuple[str, ...]:
        """Names of the discrete dampers.

        Returns:
            One name per damper, in the order of ``Solution.damper_dissipation``.
        """
        return tuple(f"damper{i + 1}" for i in range(self.dampers()[0].shape[-1]))

    def damper_points(self) -> tuple:
        """Where each damper acts.

        Returns:
            Per damper, the point name whose row it acts along (rows are shared with
            loads and attachments at the same named point), or None.
        """
        return (None,) * len(self.damper_names())

    def check(self) -> None:
        """Validate the fields (run at construction on concrete values).

        Raises:
            ValueError: naming the structure and the field at fault.
        """

    def undamped(self) -> Structure:
        """The same structure without damping (frequency-energy plots).

        Returns:
            A copy with every damping coefficient zero.
        """
        raise NotImplementedError

    def check_point(self, at, what: str) -> None:
        """Validate a point given by a load or attachment.

        Args:
            at: a point name or (beams) a position.
            what: who asks, for the message (``"nes[0].at"``).

        Raises:
            ValueError: for an unknown name or a position off the structure.
        """
        if isinstance(at, str):
            if at not in self.point_names:
                raise ValueError(f"{what}: unknown point {at!r} on {type(self).__name__}; its points are "
                                 f"{', '.join(map(repr, self.point_names)) or '(none)'}")  # fmt: skip
            return
        raise ValueError(f"{what}: {type(self).__name__} points are named ({', '.join(map(repr, self.point_names))}),"
                         f" got {at!r}")  # fmt: skip


# -- beams: Galerkin models on x in [-1/2, 1/2] -------------------------------------


class _Beam(Structure):
    """Shared parts of the beams: modal coordinates, points by name or position."""

    _ends = {"x1": -0.5, "x2": 0.5}
    domain = (-0.5, 0.5)
    units = BEAM_UNITS
    diagonal_mass = True  # modal coordinates of orthonormal eigenfunctions

    def check_point(self, at, what: str) -> None:
        if isinstance(at, str):
            return super().check_point(at, what)
        x = concrete(at)
        if x is None:
            return
        check_real("", what, at)
        if np.any((x < -0.5) | (x > 0.5)):
            raise ValueError(f"{what} must lie on the beam, in [-0.5, 0.5], got {at!r}")

    def _position(self, at):
        return self._named[at] if isinstance(at, str) else at


@physics_dataclass
class FreeFreeBeam(_Beam):
    """The paper's beam: free-free modes on spring-dampers at both ends.

    Coordinates q = [theta, w_r, eta_1..eta_N] (rigid rotation, rigid translation,
    elastic modal amplitudes): w(x) = w_r - x theta + sum_j eta_j phi_j(x).
    Points: the ends ``"x1"`` (x = -1/2) and ``"x2"`` (x = +1/2), and any position
    x in [-1/2, 1/2] given as a number. With k1 = k2 = 0 (and no damping) the rigid-body
    motions are free; the engine integrates them exactly.

    Attributes:
        k1: support stiffness k L^3 / EI at x = -1/2.
        k2: support stiffness at x = +1/2.
        c1: support damping c L / sqrt(EI m) at x = -1/2.
        c2: support damping at x = +1/2.
        n_modes: number N of elastic modes (static).
    """

    k1: Any = 150.0
    k2: Any = 150.0
    c1: Any = 0.02
    c2: Any = 0.02
    n_modes: int = static(7)

    _named = {"x1": -0.5, "x2": 0.5, "mid": 0.0}

    def __post_init__(self):
        self.check()

    def check(self) -> None:
        if isinstance(self.n_modes, bool) or not isinstance(self.n_modes, int | np.integer) or self.n_modes < 1:
            raise ValueError(f"FreeFreeBeam.n_modes must be an integer >= 1, got {self.n_modes!r}")
        for name in ("k1", "k2", "c1", "c2"):
            check_real("FreeFreeBeam", name, getattr(self, name), nonnegative=True)

    @property
    def n_dof(self) -> int:
        return self.n_modes + 2

    @property
    def dof_names(self):
        return ("theta", "w_r") + tuple(f"eta_{j}" for j in range(1, self.n_modes + 1))

    @property
    def point_names(self):
        return tuple(self._named)

    def point_row(self, at):
        x = jnp.asarray(self._position(at), jnp.float64)
        return jnp.concatenate([jnp.stack([-x, jnp.ones_like(x)], axis=-1), phi(x, self.n_modes)], axis=-1)

    def can_move(self, at):
        return np.True_  # every row holds the rigid translation's 1

    def matrices(self):
        n = self.n_dof
        b1, b2 = self.point_row("x1"), self.point_row("x2")
        mass = jnp.concatenate([jnp.array([1.0 / 12.0, 1.0]), jnp.ones(self.n_modes)])
        modal = jnp.concatenate([jnp.zeros(2), jnp.asarray(free_free_roots(self.n_modes) ** 4)])
        K = jnp.diag(modal) + self.k1 * jnp.outer(b1, b1) + self.k2 * jnp.outer(b2, b2)
        C = self.c1 * jnp.outer(b1, b1) + self.c2 * jnp.outer(b2, b2)
        return jnp.diag(mass) + jnp.zeros((n, n)), C, K

    def dampers(self):
        return jnp.stack([jnp.asarray(self.c1, jnp.float64), jnp.asarray(self.c2, jnp.float64)]), jnp.stack(
            [self.point_row("x1"), self.point_row("x2")]
        )

    def damper_names(self) -> tuple[str, ...]:
        return ("support x1", "support x2")

    def undamped(self):
        return dataclasses.replace(self, c1=0.0, c2=0.0)

    def damper_points(self) -> tuple:
        return ("x1", "x2")


def _modal_beam_matrices(roots: np.ndarray, damping):
    b4 = jnp.asarray(roots**4)
    omega = jnp.asarray(roots**2)
    n = roots.size
    return jnp.eye(n), jnp.diag(2.0 * damping * omega), jnp.diag(b4)


@physics_dataclass
class PinnedBeam(_Beam):
    """A simply supported (pinned-pinned) beam on x in [-1/2, 1/2]: modes
    sqrt(2) sin(j pi (x + 1/2)), frequencies (j pi)^2, modal damping ratio ``damping``
    for every mode. Points: ``"mid"`` (x = 0) and any position given as a number.

    Attributes:
        damping: modal damping ratio zeta (C = diag(2 zeta omega_j)).
        n_modes: number of modes (static).
    """

    damping: Any = 0.0
    n_modes: int = static(7)

    _named = {"mid": 0.0}

    def __post_init__(self):
        self.check()

    def check(self) -> None:
        if isinstance(self.n_modes, bool) or not isinstance(self.n_modes, int | np.integer) or self.n_modes < 1:
            raise ValueError(f"PinnedBeam.n_modes must be an integer >= 1, got {self.n_modes!r}")
        check_real("PinnedBeam", "damping", self.damping, nonnegative=True)

    @property
    def n_dof(self):
        return self.n_modes

    @property
    def dof_names(self):
        return tuple(f"eta_{j}" for j in range(1, self.n_modes + 1))

    @property
    def point_names(self):
        return tuple(self._named)

    def point_row(self, at):
        return pinned_phi(jnp.asarray(self._position(at), jnp.float64), self.n_modes)

    def matrices(self):
        return _modal_beam_matrices(pinned_roots(self.n_modes), self.damping)

    def dampers(self):
        omega = jnp.asarray(pinned_roots(self.n_modes) ** 2)
        return 2.0 * self.damping * omega, jnp.eye(self.n_modes)

    def damper_names(self) -> tuple[str, ...]:
        return tuple(f"mode {j}" for j in range(1, self.n_modes + 1))

    def undamped(self):
        return dataclasses.replace(self, damping=0.0)


@physics_dataclass
class CantileverBeam(_Beam):
    """A cantilever: clamped at x = -1/2, free at x = +1/2 (roots of
    cos(b) cosh(b) = -1, frequencies b_j^2), modal damping ratio ``damping``.
    Points: ``"tip"`` (x = +1/2), ``"mid"`` and any position given as a number.

    Attributes:
        damping: modal damping ratio zeta.
        n_modes: number of modes (static).
    """

    damping: Any = 0.0
    n_modes: int = static(7)

    _named = {"tip": 0.5, "mid": 0.0}

    def __post_init__(self):
        self.check()

    def check(self) -> None:
        if isinstance(self.n_modes, bool) or not isinstance(self.n_modes, int | np.integer) or self.n_modes < 1:
            raise ValueError(f"CantileverBeam.n_modes must be an integer >= 1, got {self.n_modes!r}")
        check_real("CantileverBeam", "damping", self.damping, nonnegative=True)

    @property
    def n_dof(self):
        return self.n_modes

    @property
    def dof_names(self):
        return tuple(f"eta_{j}" for j in range(1, self.n_modes + 1))

    @property
    def point_names(self):
        return tuple(self._named)

    def point_row(self, at):
        return cantilever_phi(jnp.asarray(self._position(at), jnp.float64), self.n_modes)

    def matrices(self):
        return _modal_beam_matrices(cantilever_roots(self.n_modes), self.damping)

    def dampers(self):
        omega = jnp.asarray(cantilever_roots(self.n_modes) ** 2)
        return 2.0 * self.damping * omega, jnp.eye(self.n_modes)

    def damper_names(self) -> tuple[str, ...]:
        return tuple(f"mode {j}" for j in range(1, self.n_modes + 1))

    def undamped(self):
        return dataclasses.replace(self, damping=0.0)


# -- lumped structures ------------------------------------------------------------


@physics_dataclass
class Oscillator(Structure):
    """One mass on a spring and a damper to the ground: the linear oscillator (LO) of
    the targeted-energy-transfer literature. One point, ``"x"``.

    Attributes:
        mass: m of m x'' + c x' + k x = f.
        stiffness: k.
        damping: c.
    """

    diagonal_mass = True  # lumped masses

    mass: Any = 1.0
    stiffness: Any = 1.0
    damping: Any = 0.0

    def __post_init__(self):
        self.check()

    def check(self) -> None:
        check_real("Oscillator", "mass", self.mass, positive=True)
        check_real("Oscillator", "stiffness", self.stiffness, nonnegative=True)
        check_real("Oscillator", "damping", self.damping, nonnegative=True)

    @property
    def n_dof(self):
        return 1

    @property
    def dof_names(self):
        return ("x",)

    @property
    def point_names(self):
        return ("x",)

    def point_row(self, at):
        return jnp.ones(1)

    def can_move(self, at):
        return np.True_

    def matrices(self):
        one = lambda v: jnp.reshape(jnp.asarray(v, jnp.float64), (1, 1))  # noqa: E731
        return one(self.mass), one(self.damping), one(self.stiffness)

    def dampers(self):
        return jnp.reshape(jnp.asarray(self.damping, jnp.float64), (1,)), jnp.ones((1, 1))

    def damper_names(self) -> tuple[str, ...]:
        return ("damper",)

    def undamped(self):
        return dataclasses.replace(self, damping=0.0)

    def damper_points(self) -> tuple:
        return ("x",)


@physics_dataclass
class Chain(Structure):
    """n masses in a line joined by springs and dampers; with ``grounded`` the first
    mass is also tied to the ground (n springs), else the chain flies free (n - 1
    springs, a rigid-body translation). Points ``"x1"`` .. ``"xn"``.

    Attributes:
        masses: (n,) masses.
        stiffnesses: spring stiffnesses, (n,) grounded (ground-1, 1-2, ...) or (n-1,).
        dampings: damper coefficients in parallel with the springs, same shape (or a
            scalar for all).
        grounded: static.
    """

    diagonal_mass = True  # lumped masses

    masses: Any = (1.0, 1.0)
    stiffnesses: Any = (1.0, 1.0)
    dampings: Any = 0.0
    grounded: bool = static(True)

    _core = {"masses": 1, "stiffnesses": 1, "dampings": 1}

    def __post_init__(self):
        object.__setattr__(self, "masses", _as_array(self.masses))
        object.__setattr__(self, "stiffnesses", _as_array(self.stiffnesses))
        d = _as_array(self.dampings)
        if np.ndim(d) == 0 and not isinstance(d, jax.core.Tracer):
            d = np.full(np.shape(self.stiffnesses)[-1:], float(d))
        object.__setattr__(self, "dampings", d)
        self.check()

    def check(self) -> None:
        check_real("Chain", "masses", self.masses, positive=True, core=1)
        n = np.shape(self.masses)[-1]
        n_springs = n if self.grounded else n - 1
        if n < 1 or (not self.grounded and n < 2):
            raise ValueError(f"Chain needs at least {1 if self.grounded else 2} masses, got {n}")
        for name in ("stiffnesses", "dampings"):
            v = getattr(self, name)
            check_real("Chain", name, v, nonnegative=True, core=1)
            if np.shape(v)[-1] != n_springs:
                raise ValueError(f"Chain.{name} needs {n_springs} values ({'grounded' if self.grounded else 'free'}"
                                 f" chain of {n} masses), got {np.shape(v)[-1]}")  # fmt: skip

    @property
    def n_dof(self):
        return int(np.shape(self.masses)[-1])

    @property
    def dof_names(self):
        return tuple(f"x{i + 1}" for i in range(self.n_dof))

    @property
    def point_names(self):
        return self.dof_names

    def point_row(self, at):
        return jnp.zeros(self.n_dof).at[self.point_names.index(at)].set(1.0)

    def can_move(self, at):
        return np.True_  # a unit row

    def _spring_rows(self):
        n = self.n_dof
        eye = np.eye(n)
        rows = [eye[0]] if self.grounded else []
        rows += [eye[i] - eye[i - 1] for i in range(1, n)]
        return jnp.asarray(np.array(rows))

    def matrices(self):
        rows = self._spring_rows()
        K = jnp.einsum("s,si,sj->ij", jnp.asarray(self.stiffnesses), rows, rows)
        C = jnp.einsum("s,si,sj->ij", jnp.asarray(self.dampings), rows, rows)
        return jnp.diag(jnp.asarray(self.masses)), C, K

    def dampers(self):
        return jnp.asarray(self.dampings, jnp.float64), self._spring_rows()

    def damper_names(self) -> tuple[str, ...]:
        names = ["ground-x1"] if self.grounded else []
        return tuple(names + [f"x{i}-x{i + 1}" for i in range(1, self.n_dof)])

    def damper_points(self) -> tuple:
        return (("x1",) if self.grounded else ()) + (None,) * (self.n_dof - 1)

    def undamped(self):
        return dataclasses.replace(self, dampings=np.zeros(np.shape(self.stiffnesses)))


@physics_dataclass
class MatrixStructure(Structure):
    """A structure given by its own matrices: a user's finite-element model, reduced or
    not. ``points`` names the rows that map q to the displacement of a point along the
    direction an NES, spring or load acts.

    Attributes:
        M: (n, n) mass matrix, symmetric positive definite.
        C: (n, n) damping matrix, symmetric positive semi-definite.
        K: (n, n) stiffness matrix, symmetric positive semi-definite (singular: the
            structure has rigid-body modes).
        points: {name: (n,) influence row}.
    """

    M: Any
    C: Any
    K: Any
    rows: tuple = ()
    names: tuple = static(())

    _core = {"M": 2, "C": 2, "K": 2, "rows": 1}

    def __init__(self, M, C, K, points: dict | None = None, *, _rows=None, _names=None):
        points = {} if points is None else points
        if _rows is None:
            if not isinstance(points, dict):
                raise ValueError("MatrixStructure.points must be a dict {name: influence row}")
            _names = tuple(points)
            _rows = tuple(_as_array(r) for r in points.values())
        for name, value in (("M", M), ("C", C), ("K", K)):
            object.__setattr__(self, name, _as_array(value))
        object.__setattr__(self, "rows", tuple(_rows))
        object.__setattr__(self, "names", tuple(_names))
        self.check()

    def check(self) -> None:
        for name in ("M", "C", "K"):
            check_real("MatrixStructure", name, getattr(self, name), core=2)
        n = np.shape(self.M)[-1]
        if n < 1:
            raise ValueError(f"MatrixStructure.M must be at least 1 x 1 (one degree of freedom), got shape "
                             f"{np.shape(self.M)}")  # fmt: skip
        for name in ("M", "C", "K"):
            if np.shape(getattr(self, name))[-2:] != (n, n):
                raise ValueError(f"MatrixStructure.{name} must be ({n}, {n}) like M, got {np.shape(getattr(self, name))}")
        for name, row in zip(self.names, self.rows):
            if not isinstance(name, str):
                raise ValueError(f"MatrixStructure.points: names must be strings, got {name!r}")
            check_real("MatrixStructure", f"points[{name!r}]", row, core=1)
            if np.shape(row)[-1] != n:
                raise ValueError(f"MatrixStructure.points[{name!r}] must have {n} entries, got {np.shape(row)[-1]}")
        M, C, K = (concrete(getattr(self, name)) for name in ("M", "C", "K"))
        for name, A, definite in (("M", M, True), ("C", C, False), ("K", K, False)):
            if A is None:
                continue
            if not np.allclose(A, np.swapaxes(A, -1, -2), rtol=1e-10, atol=1e-12 * max(np.abs(A).max(), 1e-300)):
                raise ValueError(f"MatrixStructure.{name} must be symmetric")
            lam = np.linalg.eigvalsh(A)
            scale = max(np.abs(lam).max(), 1e-300)
            if definite and np.any(lam <= 1e-13 * scale):
                raise ValueError(f"MatrixStructure.M must be positive definite (smallest eigenvalue {lam.min():.3g})")
            if not definite and np.any(lam < -1e-10 * scale):
                what = "negative damping" if name == "C" else "a negative stiffness"
                raise ValueError(f"MatrixStructure.{name} must be positive semi-definite ({what}: eigenvalue "
                                 f"{lam.min():.3g})")  # fmt: skip

    @property
    def n_dof(self):
        return int(np.shape(self.M)[-1])

    @property
    def point_names(self):
        return self.names

    def point_row(self, at):
        return jnp.asarray(self.rows[self.names.index(at)], jnp.float64)

    def can_move(self, at):
        return np.any(np.asarray(self.rows[self.names.index(at)]) != 0, axis=-1)

    def matrices(self):
        return (jnp.asarray(self.M, jnp.float64), jnp.asarray(self.C, jnp.float64), jnp.asarray(self.K, jnp.float64))

    def dampers(self):
        # C = sum_i lam_i v_i v_i^T: one damper per eigenvector of C
        lam, vec = jnp.linalg.eigh(jnp.asarray(self.C, jnp.float64))
        return jnp.clip(lam, 0.0, None), vec.T

    def damper_names(self) -> tuple[str, ...]:
        return tuple(f"C mode {i + 1}" for i in range(self.n_dof))

    def undamped(self):
        return MatrixStructure(self.M, np.zeros(np.shape(self.C)), self.K, _rows=self.rows, _names=self.names)


def _as_array(v):
    if isinstance(v, jax.Array | jax.core.Tracer):
        return v
    if isinstance(v, list | tuple):
        return np.asarray(v, dtype=float)
    return v


STRUCTURES = (FreeFreeBeam, PinnedBeam, CantileverBeam, Oscillator, Chain, MatrixStructure)
