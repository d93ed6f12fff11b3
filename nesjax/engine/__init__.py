"""How a ``System`` is integrated: the modal basis, the step, the schemes, the
controller, the saving and the driver. Knows nothing of grids or designs.

Two levels, both public: ``solve(system, scheme=, controller=, saveat=, adjoint=)``,
the one entry for a batch of any shape (simulate, the gradients of design); and its
lanes level for callers that shard lanes themselves (maps): ``plan`` / ``make_static``
and ``make_options`` prepare a flat batch once, ``solve_lanes(flat, controller, opts,
static)`` runs any chunk of it (``lane_bucket``: the padded chunk sizes). ``flow_map``
is the fixed-step flow of shooting methods (fep). Nothing outside the engine imports
a name this module does not export."""

from nesjax.engine.adjoint import Adjoint
from nesjax.engine.controller import (
    DEFAULT_RTOL,
    LOCKSTEP_RTOL,
    Controller,
    EnesController,
    FixedStep,
    make_controller,
)
from nesjax.engine.flow import FlowMap, flow_map
from nesjax.engine.lockstep import REFINE_BLOCK
from nesjax.engine.programs import compiler_options, jit
from nesjax.engine.refine import (
    COARSE_FACTOR,
    DEFAULT_ACCURACY,
    HONESTY,
    MAX_REFINE,
    SENSITIVE,
    Refinement,
    final_status,
    refine_paired,
    refine_runs,
    resolved,
    rule_from,
    side_by_side,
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
    SAMPLE_META,
    STATUS_NAMES,
    Samples,
    Solution,
    describe_status,
    unit_of,
)
from nesjax.engine.solve import (
    BATCH_CHUNK,
    Options,
    Static,
    lane_bucket,
    make_options,
    make_static,
    plan,
    solve,
    solve_lanes,
)
from nesjax.engine.stored import call as stored_call

__all__ = [
    "DEFAULT_RTOL", "Controller", "EnesController", "FixedStep", "make_controller", "SaveAt", "Newmark", "Scheme", "Yoshida4", "BAD_BASIS",
    "DT_MIN", "FAILED", "INACCURATE", "MAX_STEPS", "NEWTON_FAILED", "NO_INPUT", "NONFINITE", "OK",
    "STATUS_NAMES", "Samples", "Solution", "describe_status", "COARSE_FACTOR", "LOCKSTEP_RTOL", "BATCH_CHUNK", "REFINE_BLOCK", "DEFAULT_ACCURACY", "HONESTY",
    "MAX_REFINE", "SENSITIVE", "jit", "compiler_options", "final_status", "Refinement", "rule_from", "refine_paired", "refine_runs", "side_by_side", "resolved", "solve", "FlowMap", "flow_map", "Adjoint", "Forward", "Reverse", "make_scheme", "plan", "SAMPLE_META", "unit_of", "Options", "Static", "lane_bucket", "make_options",
    "make_static", "solve_lanes", "stored_call",
]  # fmt: skip
