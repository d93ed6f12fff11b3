"""What a system IS: structures, nonlinear attachments, loads and the ``System`` that
holds them, as pure functions and pytrees (no solver: see ``nesjax.engine``)."""

from nesjax.physics.elements import NES, CubicSpring, Element, PolynomialNES
from nesjax.physics.loads import (
    HalfSine,
    Harmonic,
    Impulse,
    InitialConditions,
    Load,
    Rectangular,
    Sampled,
)
from nesjax.physics.structures import (
    CantileverBeam,
    Chain,
    FreeFreeBeam,
    MatrixStructure,
    Oscillator,
    PinnedBeam,
    Structure,
)
from nesjax.physics.system import ALIASES, System, batch_shape, flatten_batch, resolve, with_leaves
from nesjax.physics.tree import check_range

__all__ = [
    "NES", "CubicSpring", "Element", "PolynomialNES", "HalfSine", "Harmonic", "Impulse", "InitialConditions", "Load", "Rectangular",
    "Sampled", "CantileverBeam", "Chain", "FreeFreeBeam", "MatrixStructure", "Oscillator", "PinnedBeam",
    "Structure", "ALIASES", "System", "batch_shape", "flatten_batch", "resolve", "with_leaves", "check_range",
]  # fmt: skip
