"""Efficiency maps: E_NES over a grid of parameters, batched, sharded, resumable.

The package: ``axes`` (the grid and the rules), ``store`` (chunk files, manifest,
resume), ``sweep`` (chunks over the devices or a Dask cluster, refinement rounds),
``dataset`` (the ``xarray`` result and its files) and ``api``
(``efficiency_map``).

``efficiency_map(params, {"alpha": ..., "xs": ...})`` flattens the grid, runs it in
fixed-size chunks through the lanes-last solver (one compiled program for every
chunk), each chunk split over all local devices with ``shard_map`` (every device runs
its own ``while_loop`` on its lanes: no per-step synchronisation), and returns an
``xarray.Dataset`` with one dimension per axis.

Per-point error estimate: in lockstep (the default) every lane carries a companion,
the same run at twice the step in the same loop, and the estimate is |E_NES -
E_NES(companion)| (with per-lane clocks, a coarse pass at ``COARSE_FACTOR`` times the
rtol). Points whose error bound (twice the estimate, ``HONESTY``) exceeds
``accuracy`` are refined (``nesjax.engine.refine_paired``), and flagged INACCURATE if
refinement does not settle them.

Lockstep groups are ``chunk_size`` consecutive points per device, the same on any
number of devices; ``lane_efficiency`` in the attributes is useful lane-steps /
lane-steps paid.

With ``store=DIR`` every finished chunk is written atomically (``os.replace``) as a
small ``.npz`` next to a manifest that fingerprints every point's parameters and the
options; a rerun skips finished chunks, and a store made for another map is refused.
With ``client=`` (a Dask cluster, ``nesjax.cluster``) every chunk of every pass is a
task, handed to the workers as they free up and rerun elsewhere when a worker dies;
the caller writes each finished chunk to the store, so a stopped map resumes there.
"""

from nesjax.maps.api import (
    DEFAULT_CHUNK,
    LOCKSTEP_BLOCK,
    LOCKSTEP_RTOL,
    RESULT_FIELDS,
    efficiency_map,
)
from nesjax.maps.axes import AXIS_ALIASES, RULES, expand_axes, fig5_rule, grid_points
from nesjax.maps.dataset import points_per_second, save_map, save_mat
from nesjax.maps.store import CHUNK_FORMAT, StoreWarning

__all__ = [
    "efficiency_map", "fig5_rule", "grid_points", "expand_axes", "save_map", "save_mat", "points_per_second",
    "StoreWarning", "DEFAULT_CHUNK", "LOCKSTEP_BLOCK", "LOCKSTEP_RTOL", "RESULT_FIELDS",
    "AXIS_ALIASES", "RULES", "CHUNK_FORMAT",
]  # fmt: skip
