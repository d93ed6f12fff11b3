"""How a ``System`` is integrated: the modal basis, the step, the schemes, the
controller, the saving and the driver. Knows nothing of grids or designs."""

from nesjax.engine.controller import DEFAULT_RTOL, EnesController, FixedStep
from nesjax.engine.flow import FlowMap, flow_map
from nesjax.engine.refine import (
    COARSE_FACTOR,
    DEFAULT_ACCURACY,
    HONESTY,
    MAX_REFINE,
    final_status,
    refine_runs,
)
from nesjax.engine.saving import SaveAt
from nesjax.engine.schemes import Newmark, Scheme, Yoshida4, make_scheme
from nesjax.engine.sensitivities import Forward, Reverse
from nesjax.engine.solution import (
    BAD_BASIS,
    DT_MIN,
    FAILED,
    INACCURATE,
    MAX_STEPS,
    NEWTON_FAILED,
    NO_INPUT,
    NONFINITE,
    OK,
    STATUS_NAMES,
    Samples,
    Solution,
    describe_status,
)
from nesjax.engine.solve import plan, solve

__all__ = [
    "DEFAULT_RTOL", "EnesController", "FixedStep", "SaveAt", "Newmark", "Scheme", "Yoshida4", "BAD_BASIS",
    "DT_MIN", "FAILED", "INACCURATE", "MAX_STEPS", "NEWTON_FAILED", "NO_INPUT", "NONFINITE", "OK",
    "STATUS_NAMES", "Samples", "Solution", "describe_status", "COARSE_FACTOR", "DEFAULT_ACCURACY", "HONESTY",
    "MAX_REFINE", "final_status", "refine_runs", "solve", "FlowMap", "flow_map", "Forward", "Reverse", "make_scheme", "plan",
]  # fmt: skip
