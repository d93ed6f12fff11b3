"""Non-dimensional parameters of the beam-NES system (docs/model.md, paper eq. 14).

Scales: length L, time t0 = sqrt(m L^4 / EI), force EI / L^2, so that in
non-dimensional form the beam has unit mass per length, unit rigidity and unit length.

==========  =================================================  ========
field       meaning (non-dimensional)                          default
==========  =================================================  ========
k1, k2      support stiffnesses   k_i L^3 / EI                 150
c1, c2      support dampings      c_i L / sqrt(EI m)           0.02
cs          NES damping           c_s L / sqrt(EI m)           0.1
alpha       NES cubic stiffness   alpha L^5 / EI               570
ms          NES mass              M_s / (m L)                  0.04
xs          attachment point      x_s / L, in [-0.5, 0.5]      -0.5
A1, A2      shock amplitudes      A_i L^2 / EI                 70
T1, T2      shock periods         T_i / t0 (pulse lasts T/2)   0.07
==========  =================================================  ========
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import numpy as np

from nesjax import checks
from nesjax.physics.system import register_aliases
from nesjax.physics.tree import check_real, named_leaves

# The one table of the paper's names: each ``Params`` field as its path in
# ``Params.to_system()``, and the shorthands that set both edges; registered as aliases
# (``nesjax.physics.ALIASES``), so map axes, design variables and gradients take them on
# any system with those leaves.
PAPER_PATHS: dict[str, str] = {
    "k1": "structure.k1", "k2": "structure.k2", "c1": "structure.c1", "c2": "structure.c2",
    "cs": "nes[0].damping", "alpha": "nes[0].alpha", "ms": "nes[0].mass", "xs": "nes[0].at",
    "A1": "loads[0].amplitude", "A2": "loads[1].amplitude", "T1": "loads[0].period", "T2": "loads[1].period",
}  # fmt: skip
SHORTHANDS: dict[str, tuple[str, str]] = {"k": ("k1", "k2"), "c": ("c1", "c2"), "A": ("A1", "A2"), "T": ("T1", "T2")}
register_aliases({**{name: (path,) for name, path in PAPER_PATHS.items()},
                  **{s: tuple(PAPER_PATHS[f] for f in fields) for s, fields in SHORTHANDS.items()}})  # fmt: skip


def paper_labels(system) -> dict[str, str]:
    """How results name a leaf the paper has a name for.

    Args:
        system: any ``System``.

    Returns:
        ``{leaf path: the paper's name}`` for the paths of ``PAPER_PATHS`` it has.
    """
    leaves = named_leaves(system)
    return {path: name for name, path in PAPER_PATHS.items() if path in leaves}


def paper_values(system) -> dict[str, float] | None:
    """The paper's parameters of a design, the attributes results carry.

    Args:
        system: any ``System``.

    Returns:
        ``{name: float}`` (as ``Params.to_floats``) for a single design that has every
        path of ``PAPER_PATHS``, else None.
    """
    leaves = named_leaves(system)
    if not all(p in leaves and np.ndim(leaves[p]) == 0 for p in PAPER_PATHS.values()):
        return None
    return {name: float(np.asarray(leaves[path])) for name, path in PAPER_PATHS.items()}


PARAM_NAMES: tuple[str, ...] = (
    "k1", "k2", "c1", "c2", "cs", "alpha", "ms", "xs", "A1", "A2", "T1", "T2",
)  # fmt: skip

# One line per field, for help texts (the CLI's flags) and reports.
PARAM_HELP: dict[str, str] = {
    "k1": "support stiffness at x = -1/2 (k L^3 / EI)",
    "k2": "support stiffness at x = +1/2 (k L^3 / EI)",
    "c1": "support damping at x = -1/2 (c L / sqrt(EI m))",
    "c2": "support damping at x = +1/2 (c L / sqrt(EI m))",
    "cs": "NES damping (c_s L / sqrt(EI m))",
    "alpha": "NES cubic stiffness (alpha L^5 / EI)",
    "ms": "NES mass / beam mass",
    "xs": "NES attachment point x_s / L, in [-0.5, 0.5]",
    "A1": "shock amplitude at x = -1/2 (A L^2 / EI)",
    "A2": "shock amplitude at x = +1/2 (A L^2 / EI)",
    "T1": "shock period at x = -1/2 (the half-sine lasts T/2; in t0 = sqrt(m L^4 / EI))",
    "T2": "shock period at x = +1/2 (the half-sine lasts T/2)",
}

# Physical values of the paper (eq. 15), SI units.
PAPER_PHYSICAL = {"E": 70e9, "I": 3.34e-8, "m": 2.7, "L": 1.0}

_NONNEGATIVE = ("k1", "k2", "c1", "c2", "cs", "alpha")
_POSITIVE = ("ms", "T1", "T2")


def check_params(values: dict[str, Any]) -> None:
    """Raise ``ValueError`` naming the first invalid parameter; tracers are skipped.

    Arrays (a batch of designs) are checked element by element, and their shapes
    must broadcast together.
    """
    shapes = {}
    for name, value in values.items():
        if isinstance(value, jax.core.Tracer):
            shapes[name] = np.shape(value)
            continue
        check_real("", f"parameter {name!r}", value, positive=name in _POSITIVE, nonnegative=name in _NONNEGATIVE)
        arr = np.asarray(value, float)
        shapes[name] = arr.shape
        if name == "xs" and np.any((arr < -0.5) | (arr > 0.5)):
            raise ValueError(
                f"parameter 'xs' (attachment point) must lie on the beam, in [-0.5, 0.5], got {value!r}"
            )
    try:
        np.broadcast_shapes(*shapes.values())
    except ValueError:
        batched = {n: s for n, s in shapes.items() if s}
        raise ValueError(f"the batch shapes of the parameters do not broadcast together: {batched}") from None
    loads = [values.get(n) for n in ("A1", "A2")]
    if all(v is not None and not isinstance(v, jax.core.Tracer) for v in loads):
        both = (np.asarray(loads[0], float) == 0) & (np.asarray(loads[1], float) == 0)
        if np.any(both):
            where = "" if both.ndim == 0 else f" at {int(np.count_nonzero(both))} of {both.size} design(s)"
            raise ValueError(f"parameters 'A1' and 'A2' are both 0{where}: no load, no input energy, so "
                             "E_NES = E_d / W_in is undefined; give at least one non-zero shock amplitude")  # fmt: skip


@jax.tree_util.register_pytree_node_class
@checks.keywords
@dataclasses.dataclass(frozen=True)
class Params:
    """The paper's non-dimensional parameters; an immutable JAX pytree.

    Every field is a leaf, so ``Params`` flows through ``jit``, ``vmap`` (a field may
    hold a batch), ``grad`` and ``jvp``. Values are validated when built from concrete
    numbers; inside a transformation (tracers) the check is skipped. Scales: length L,
    time t0 = sqrt(m L^4 / EI), force EI / L^2.

    Attributes:
        k1: support stiffness at x = -1/2 (k L^3 / EI).
        k2: support stiffness at x = +1/2.
        c1: support damping at x = -1/2 (c L / sqrt(EI m)).
        c2: support damping at x = +1/2.
        cs: NES damping (c_s L / sqrt(EI m)).
        alpha: NES cubic stiffness (alpha L^5 / EI).
        ms: NES mass (M_s / (m L)).
        xs: attachment point x_s / L, in [-1/2, 1/2].
        A1: shock amplitude at x = -1/2 (A L^2 / EI).
        A2: shock amplitude at x = +1/2.
        T1: shock period at x = -1/2 (T / t0; the pulse lasts T/2).
        T2: shock period at x = +1/2.

    Raises:
        ValueError: naming the field, for NaN, negative masses, stiffnesses or dampings,
            non-positive periods or xs off the beam.
    """

    k1: Any = 150.0
    k2: Any = 150.0
    c1: Any = 0.02
    c2: Any = 0.02
    cs: Any = 0.1
    alpha: Any = 570.0
    ms: Any = 0.04
    xs: Any = -0.5
    A1: Any = 70.0
    A2: Any = 70.0
    T1: Any = 0.07
    T2: Any = 0.07

    def __post_init__(self) -> None:
        check_params(self.as_dict())

    # -- pytree protocol: unflattening bypasses __init__ (leaves may be placeholders)
    def tree_flatten(self):
        """JAX pytree protocol: every field is a leaf (batchable, differentiable).

        Returns:
            (the field values in ``PARAM_NAMES`` order, None).
        """
        return tuple(getattr(self, n) for n in PARAM_NAMES), None

    @classmethod
    def tree_unflatten(cls, aux, children):
        """JAX pytree protocol (no validation: leaves may be tracers).

        Args:
            aux: unused (None).
            children: the field values in ``PARAM_NAMES`` order.

        Returns:
            A ``Params``.
        """
        obj = object.__new__(cls)
        for n, v in zip(PARAM_NAMES, children):
            object.__setattr__(obj, n, v)
        return obj

    # -- conveniences
    def as_dict(self) -> dict[str, Any]:
        """The fields by name.

        Returns:
            ``{name: value}`` in ``PARAM_NAMES`` order (values as stored: floats or arrays).
        """
        return {n: getattr(self, n) for n in PARAM_NAMES}

    def replace(self, **changes: Any) -> Params:
        """A copy with some fields changed.

        Args:
            **changes: new values by field name; the shorthands ``k``, ``c``, ``A``,
                ``T`` set both edges (k1 and k2, ...).

        Returns:
            A new ``Params`` (validated).
        """
        return Params(**{**self.as_dict(), **expand_shorthands(changes)})

    def to_system(self, n_modes: int = 7):
        """The same model as a ``nesjax.System``: a ``FreeFreeBeam`` (k1, k2, c1, c2),
        one ``NES`` (ms, alpha, cs at xs) and two ``HalfSine`` shocks at the ends
        (A1, T1 at ``"x1"``; A2, T2 at ``"x2"``). ``simulate`` of either gives the same
        result; the paper's names stay aliases of its leaves (``nesjax.physics.ALIASES``).

        Args:
            n_modes: number of elastic free-free modes N.

        Returns:
            A ``System`` (batched where the fields are).
        """
        from nesjax.physics import NES, FreeFreeBeam, HalfSine, System

        return System(
            structure=FreeFreeBeam(k1=self.k1, k2=self.k2, c1=self.c1, c2=self.c2, n_modes=n_modes),
            nes=[NES(mass=self.ms, alpha=self.alpha, damping=self.cs, at=self.xs)],
            loads=[HalfSine(amplitude=self.A1, period=self.T1, at="x1"),
                   HalfSine(amplitude=self.A2, period=self.T2, at="x2")],
        )  # fmt: skip

    @classmethod
    def from_system(cls, system) -> Params:
        """The ``Params`` of a system of the preset's form (what ``to_system`` makes),
        read through ``PAPER_PATHS``; the inverse of ``to_system`` (leaves as they are,
        batched or not).

        Args:
            system: a ``System`` (``Params.to_system()``'s form: a ``FreeFreeBeam``, one
                ``NES`` at a numeric point, two ``HalfSine`` loads at x1 and x2).

        Returns:
            The ``Params`` (validated).

        Raises:
            ValueError: the system is not of that form (other structure, elements or loads).
        """
        from nesjax.physics.tree import named_leaves

        leaves = named_leaves(system)
        missing = [p for p in PAPER_PATHS.values() if p not in leaves]
        if missing:
            raise ValueError(f"not a system of the paper's form: it has no {', '.join(missing)}")
        params = cls(**{name: leaves[path] for name, path in PAPER_PATHS.items()})
        n_modes = getattr(system.structure, "n_modes", None)
        template = params.to_system(n_modes=n_modes)
        if jax.tree_util.tree_structure(template) != jax.tree_util.tree_structure(system):
            raise ValueError("not a system of the paper's form: it has other structure, elements or loads than "
                             "Params.to_system() makes")  # fmt: skip
        return params

    def to_floats(self) -> dict[str, float]:
        """Host-side plain floats (for JSON, attributes, reports).

        Returns:
            ``{name: float}``; fields must be scalars.
        """
        return {n: float(np.asarray(v)) for n, v in self.as_dict().items()}

    @staticmethod
    def time_scale(E: float, I: float, m: float, L: float) -> float:
        """One non-dimensional time unit, t0 = sqrt(m L^4 / (E I)).

        Args:
            E: Young's modulus (Pa).
            I: second moment of area (m^4).
            m: mass per length (kg/m).
            L: beam length (m).

        Returns:
            t0 in seconds.
        """
        return math.sqrt(m * L**4 / (E * I))

    @classmethod
    def from_physical(
        cls,
        *,
        E: float = PAPER_PHYSICAL["E"],
        I: float = PAPER_PHYSICAL["I"],  # noqa: E741
        m: float = PAPER_PHYSICAL["m"],
        L: float = PAPER_PHYSICAL["L"],
        k1: float | None = None,
        k2: float | None = None,
        c1: float | None = None,
        c2: float | None = None,
        cs: float | None = None,
        alpha: float | None = None,
        Ms: float | None = None,
        ms: float | None = None,
        xs: float | None = None,
        A1: float | None = None,
        A2: float | None = None,
        T1: float | None = None,
        T2: float | None = None,
        k: float | None = None,
        c: float | None = None,
        A: float | None = None,
        T: float | None = None,
    ) -> Params:
        """Build from SI quantities by the paper's eq. 14.

        Every quantity left out takes the paper's non-dimensional value (the
        ``Params()`` default) on the given beam: with the paper's E, I, m, L (the
        defaults) that is the paper's SI value (eq. 15).

        Args:
            E: Young's modulus [Pa].
            I: second moment of area [m^4].
            m: mass per unit length [kg/m].
            L: length [m].
            k1: support stiffness at x = -L/2 [N/m].
            k2: support stiffness at x = +L/2 [N/m].
            c1: support damping at x = -L/2 [N s/m].
            c2: support damping at x = +L/2 [N s/m].
            cs: NES damping [N s/m].
            alpha: NES cubic stiffness [N/m^3].
            Ms: NES mass [kg].
            ms: the same as ``Ms`` (kilograms here), for convenience.
            xs: attachment point [m] from the beam's centre.
            A1: shock amplitude at x = -L/2 [N].
            A2: shock amplitude at x = +L/2 [N].
            T1: shock period at x = -L/2 [s] (a pulse lasts T/2).
            T2: shock period at x = +L/2 [s].
            k: both support stiffnesses [N/m].
            c: both support dampings [N s/m].
            A: both shock amplitudes [N].
            T: both shock periods [s].

        Returns:
            The non-dimensional ``Params``.

        Raises:
            ValueError: a non-positive or non-finite beam property, a quantity given
                twice (``k`` and ``k1``; ``Ms`` and ``ms``), or an invalid value.
        """
        for name, val in {"E": E, "I": I, "m": m, "L": L}.items():
            if not (isinstance(val, int | float) and math.isfinite(val) and val > 0):
                raise ValueError(f"parameter {name!r} must be finite and > 0, got {val!r}")
        if Ms is not None and ms is not None:
            raise ValueError("give the NES mass as Ms or ms (both mean kilograms here), not both")
        Ms = ms if Ms is None else Ms
        EI = E * I
        t0 = cls.time_scale(E, I, m, L)
        kf = L**3 / EI
        cf = L / math.sqrt(EI * m)
        nd = {"k1": _both("k", k, k1, k2), "c1": _both("c", c, c1, c2), "A1": _both("A", A, A1, A2),
              "T1": _both("T", T, T1, T2)}  # fmt: skip
        d = cls()  # the paper's design: the non-dimensional default of everything left out
        out = {}
        for short, factor in (("k", kf), ("c", cf), ("A", L**2 / EI), ("T", 1.0 / t0)):
            first, second = nd[short + "1"]
            out[short + "1"] = getattr(d, short + "1") if first is None else first * factor
            out[short + "2"] = getattr(d, short + "2") if second is None else second * factor
        out["cs"] = d.cs if cs is None else cs * cf
        out["alpha"] = d.alpha if alpha is None else alpha * L**5 / EI
        out["ms"] = d.ms if Ms is None else Ms / (m * L)
        out["xs"] = d.xs if xs is None else xs / L
        return cls(**out)

    def to_physical(
        self,
        *,
        E: float = PAPER_PHYSICAL["E"],
        I: float = PAPER_PHYSICAL["I"],  # noqa: E741
        m: float = PAPER_PHYSICAL["m"],
        L: float = PAPER_PHYSICAL["L"],
    ) -> dict[str, float]:
        """SI values of these parameters for a beam of given E, I, m, L.

        Args:
            E: Young's modulus (Pa).
            I: second moment of area (m^4).
            m: mass per length (kg/m).
            L: beam length (m).

        Returns:
            ``{name: float}`` with the names ``from_physical`` takes (N/m, N s/m, kg, m,
            N, s).
        """
        p = self.to_floats()
        EI = E * I
        t0 = self.time_scale(E, I, m, L)
        kf = EI / L**3
        cf = math.sqrt(EI * m) / L
        return {
            "E": E, "I": I, "m": m, "L": L,
            "k1": p["k1"] * kf, "k2": p["k2"] * kf,
            "c1": p["c1"] * cf, "c2": p["c2"] * cf, "cs": p["cs"] * cf,
            "alpha": p["alpha"] * EI / L**5, "Ms": p["ms"] * m * L, "xs": p["xs"] * L,
            "A1": p["A1"] * EI / L**2, "A2": p["A2"] * EI / L**2,
            "T1": p["T1"] * t0, "T2": p["T2"] * t0,
        }  # fmt: skip


def _both(name, both, first, second):
    """(first, second) from the shorthand ``both`` or the two edge values (None: unset)."""
    if both is not None:
        if first is not None or second is not None:
            raise ValueError(f"give either {name!r} (both edges) or {name}1/{name}2, not both")
        return both, both
    return first, second


def expand_shorthands(changes: dict[str, Any]) -> dict[str, Any]:
    """``k, c, A, T`` -> both edges; unknown names are a ``ValueError``."""
    out: dict[str, Any] = {}
    for key, val in changes.items():
        if key in SHORTHANDS:
            out |= dict.fromkeys(SHORTHANDS[key], val)
        elif key in PARAM_NAMES:
            out[key] = val
        else:
            raise ValueError(
                f"unknown parameter {key!r}; known: {', '.join(PARAM_NAMES)} (and k, c, A, T)"
            )
    return out


def as_system(model, n_modes: int = 7):
    """What a face was given, as the ``System`` that everything below the faces works on:
    the paper's preset ``Params`` (validated; ``to_system(n_modes)``), a ``System`` as
    it is, None for ``Params()``. The one place that tells the two apart.

    Args:
        model: a ``Params``, a ``System`` or None.
        n_modes: the elastic modes of the preset's beam (a ``System`` carries its own).

    Returns:
        The ``System``.

    Raises:
        TypeError: neither. ValueError: a bad parameter or ``n_modes``, named.
    """
    from nesjax.physics import System

    if model is None:
        model = Params()
    if isinstance(model, Params):
        check_params(model.as_dict())
        if isinstance(n_modes, bool) or not isinstance(n_modes, int | np.integer) or n_modes < 1:
            raise ValueError(f"n_modes must be an integer >= 1, got {n_modes!r}")
        return model.to_system(n_modes=int(n_modes))
    if isinstance(model, System):
        return model
    raise TypeError(f"expected a nesjax.Params or nesjax.System, got {type(model).__name__}")


def system_function(fn, model, n_modes: int = 7):
    """A function of designs written in the form a face was given (``Params -> Params``
    when ``model`` is a ``Params``), as a function ``System -> System``.

    Args:
        fn: the user's function (a map's ``rule``), a rule's name, or None.
        model: what the face was given.
        n_modes: the preset's elastic modes (for the ``System`` of its answer).

    Returns:
        A function of systems; names, None and functions given with a ``System``
        pass through.
    """
    if not callable(fn) or not isinstance(model, Params):
        return fn

    def on_systems(system):
        out = fn(Params.from_system(system))
        if not isinstance(out, Params):
            raise TypeError("a rule must return a nesjax.Params")
        return as_system(out, n_modes)

    return on_systems


def in_form_of(model, system):
    """``system`` in the form a face was given.

    Args:
        model: what the face was given (``Params`` or ``System``).
        system: a system of the preset's form when ``model`` is a ``Params``.

    Returns:
        A ``Params`` again when ``model`` was one (``Params.from_system``, which
        validates it in the paper's terms), else ``system`` itself.
    """
    return Params.from_system(system) if isinstance(model, Params) else system
