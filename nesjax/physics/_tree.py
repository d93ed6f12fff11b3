"""Kept for old imports: see ``nesjax.physics.tree``."""

from nesjax.physics.tree import *  # noqa: F401,F403
from nesjax.physics.tree import (  # noqa: F401
    check_real,
    concrete,
    lists_to_arrays,
    named_leaves,
    path_name,
    physics_dataclass,
    static,
)
