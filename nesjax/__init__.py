"""nesjax: simulate, analyse and design nonlinear energy sinks on flexible structures.

Everything in nesjax is float64: importing the package switches JAX's x64 mode on,
so users never have to remember ``jax.config.update("jax_enable_x64", True)``. That is
the only process-wide setting an import makes; ``nesjax.configure()`` opts in to the
others (a persistent compilation cache, in-process CPU devices for maps).
"""

import sys as _sys

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from nesjax.config import configure  # noqa: E402
from nesjax.engine import (  # noqa: E402  # noqa: E402
    EnesController,
    FixedStep,
    Newmark,
    Refinement,
    Samples,
    SaveAt,
    Solution,
    Yoshida4,
    describe_status,
    solve,
)
from nesjax.linear import mode_shapes, natural_frequencies  # noqa: E402
from nesjax.maps import efficiency_map, fig5_rule, save_map, save_mat  # noqa: E402
from nesjax.model import Model, assemble  # noqa: E402
from nesjax.params import PARAM_NAMES, Params  # noqa: E402
from nesjax.physics import (  # noqa: E402
    NES,
    CantileverBeam,
    Chain,
    CubicSpring,
    Element,
    FreeFreeBeam,
    HalfSine,
    Harmonic,
    Impulse,
    InitialConditions,
    MatrixStructure,
    Oscillator,
    PinnedBeam,
    PolynomialNES,
    Rectangular,
    Sampled,
    System,
)
from nesjax.physics import modes as modes  # noqa: E402
from nesjax.physics.modes import ddphi, dphi, free_free_roots, phi  # noqa: E402
from nesjax.physics.serialize import load_system, save_system  # noqa: E402
from nesjax.simulate import simulate  # noqa: E402

# the beams' eigenfunctions live with the beams; ``nesjax.modes`` (attribute and import path) as before
_sys.modules.setdefault("nesjax.modes", modes)

__all__ = [
    "configure",
    "Params",
    "PARAM_NAMES",
    "Model",
    "assemble",
    "free_free_roots",
    "phi",
    "dphi",
    "ddphi",
    "natural_frequencies",
    "mode_shapes",
    "Solution",
    "Samples",
    "simulate",
    "solve",
    "System",
    "load_system",
    "save_system",
    "FreeFreeBeam",
    "PinnedBeam",
    "CantileverBeam",
    "Oscillator",
    "Chain",
    "MatrixStructure",
    "NES",
    "CubicSpring",
    "PolynomialNES",
    "Element",
    "HalfSine",
    "Rectangular",
    "Harmonic",
    "Sampled",
    "Impulse",
    "InitialConditions",
    "Yoshida4",
    "Newmark",
    "EnesController",
    "FixedStep",
    "Refinement",
    "SaveAt",
    "describe_status",
    "efficiency_map",
    "fig5_rule",
    "save_map",
    "save_mat",
    "e_nes_and_grad",
    "solve_and_grad",
    "optimize",
]

from nesjax.version import __version__  # noqa: E402, F401 - the package's version

# Imported on first use: the optimiser stack (optax) is not needed to simulate.
_LAZY = {"e_nes_and_grad": "nesjax.design", "optimize": "nesjax.design", "solve_and_grad": "nesjax.design",
         # figures (matplotlib's object API: importing them picks no backend)
         **{name: "nesjax.plots" for name in ("plot_map", "plot_frc", "plot_fep", "plot_response", "plot_optimization",
                                              "plot_mode_shapes")}}  # fmt: skip


# Submodules reachable as attributes after a plain ``import nesjax as nj`` (``nj.fep``, ``nj.frc``).
_LAZY_MODULES = ("fep", "frc")


def __getattr__(name: str):
    import importlib

    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    if name in _LAZY_MODULES:
        value = importlib.import_module(f"nesjax.{name}")
        globals()[name] = value
        return value
    raise AttributeError(f"module 'nesjax' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY) | set(_LAZY_MODULES))
