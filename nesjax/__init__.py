"""nesjax: simulate, analyse and design nonlinear energy sinks on flexible structures.

Everything in nesjax is float64: importing the package switches JAX's x64 mode on,
so users never have to remember ``jax.config.update("jax_enable_x64", True)``. That is
the only process-wide setting an import makes; ``nesjax.configure()`` opts in to the
others (a persistent compilation cache, in-process CPU devices for maps).
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from nesjax.config import configure  # noqa: E402
from nesjax.linear import mode_shapes, natural_frequencies  # noqa: E402
from nesjax.maps import efficiency_map, fig5_rule, save_map, save_mat  # noqa: E402
from nesjax.model import Model, assemble  # noqa: E402
from nesjax.modes import ddphi, dphi, free_free_roots, phi  # noqa: E402
from nesjax.params import PARAM_NAMES, Params  # noqa: E402
from nesjax.simulate import Samples, Solution, describe_status, simulate  # noqa: E402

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
    "describe_status",
    "efficiency_map",
    "fig5_rule",
    "save_map",
    "save_mat",
    "e_nes_and_grad",
    "solve_and_grad",
    "optimize",
]

__version__ = "0.1.0"

# Imported on first use: the optimiser stack (optax) is not needed to simulate.
_LAZY = {"e_nes_and_grad": "nesjax.design", "optimize": "nesjax.design", "solve_and_grad": "nesjax.design"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'nesjax' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
