"""nesjax: simulate, analyse and design nonlinear energy sinks on flexible structures.

Everything in nesjax is float64: importing the package switches JAX's x64 mode on,
so users never have to remember ``jax.config.update("jax_enable_x64", True)``.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from nesjax.linear import mode_shapes, natural_frequencies  # noqa: E402
from nesjax.model import Model, assemble  # noqa: E402
from nesjax.modes import ddphi, dphi, free_free_roots, phi  # noqa: E402
from nesjax.params import PARAM_NAMES, Params  # noqa: E402
from nesjax.simulate import Samples, Solution, describe_status, simulate  # noqa: E402

__all__ = [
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
]

__version__ = "0.1.0"
