"""The map as an ``xarray.Dataset``: attributes, throughput, NetCDF / Zarr / MATLAB files."""

from __future__ import annotations

import pathlib

import numpy as np

from nesjax.engine import (
    COARSE_FACTOR,
)
from nesjax.io import atomic_path, commit, save_dataset


def annotate(ds, units: dict | None = None) -> None:
    """Long names and units of a map's variables (``units``: the structure's table, by
    kind; the paper's scales when None)."""
    from nesjax.physics.structures import BEAM_UNITS

    energy = (units or BEAM_UNITS)["energy"]
    meta = {
        "e_nes": ("NES efficiency E_d / W_in at t_end", "1"),
        "e_nes_upper": ("(E_d + stored) / W_in at t_end: upper end of E_NES(infinity)", "1"),
        "e_nes_coarse": ("E_NES of the companion run (lockstep: the same run at twice the step; per-lane clocks: "
                         f"rtol x {COARSE_FACTOR:g})", "1"),
        "refinements": ("refinement rounds (rtol / 4 each) until the refined run was vouched for; 0: none needed", "1"),
        "n_wanted": ("steps the point alone would have taken (lockstep chunks step as their finest lane)", "1"),
        "error_estimate": ("|E_NES - E_NES(companion)| (after refinement: the larger of the refined run's own and "
                           "its difference from the run before), the E_NES error estimate", "1"),
        "status": ("status bits (0 ok; 16: error estimate above accuracy; see nesjax.describe_status)", "1"),
        "n_steps": ("accepted steps", "1"), "n_rejected": ("rejected steps", "1"),
        "input_work": ("input work W_in at t_end", energy), "stored_energy": ("energy stored at t_end", energy),
        "energy_residual": ("W_in - stored - dissipated (discrete energy balance)", energy),
    }  # fmt: skip
    for name, (long_name, unit) in meta.items():
        if name in ds:
            ds[name].attrs.update(long_name=long_name, units=unit)
    ds.attrs["units"] = (units or BEAM_UNITS)["summary"]


def points_per_second(ds) -> float:
    """Throughput of a map: points / wall-clock seconds of the whole call (both passes,
    compilation and worker start-up included)."""
    seconds = ds.attrs.get("wall_seconds", 0.0)
    return ds.attrs["n_points"] / seconds if seconds > 0 else float("nan")


def save_map(ds, path) -> pathlib.Path:
    """Write a map atomically: ``.nc`` (NetCDF3 through scipy) or ``.zarr`` (a directory).

    Args:
        ds: the ``xarray.Dataset`` of ``efficiency_map`` (or any Dataset).
        path: the file (``.nc``) or directory (``.zarr``) to write.

    Returns:
        The path written.

    Raises:
        ValueError: the suffix is neither ``.nc`` nor ``.zarr``.
    """
    return save_dataset(ds, path)


def matlab_name(name: str) -> str:
    """A valid MATLAB variable name for a nesjax name (``nes[0].alpha`` ->
    ``nes_0_alpha``): letters, digits and underscores, starting with a letter, at most
    63 characters."""
    import re

    out = re.sub(r"[^A-Za-z0-9_]+", "_", str(name)).strip("_") or "v"
    if not out[0].isalpha():
        out = "v_" + out
    return out[:63]


def save_mat(ds, path) -> pathlib.Path:
    """MATLAB export: every variable and axis as an array (axes in dimension order),
    named for MATLAB (``matlab_name``; the struct ``names`` maps them back).

    Args:
        ds: the ``xarray.Dataset`` of ``efficiency_map``.
        path: a ``.mat`` file name.

    Returns:
        The path written.

    Raises:
        ValueError: the suffix is not ``.mat``.
    """
    import scipy.io

    path = pathlib.Path(path)
    if path.suffix != ".mat":
        raise ValueError(f"--mat needs a .mat file name, got {str(path)!r}")
    out = {matlab_name(name): np.asarray(ds[name].values, dtype=float) for name in ds.data_vars}
    for name in ds.dims:
        out[matlab_name(f"axis_{name}")] = np.asarray(ds[name].values, dtype=float)
    out["axis_names"] = np.array(list(ds.dims), dtype=object)
    # the names as nesjax gives them (leaf paths such as nes[0].alpha), by MATLAB name
    out["names"] = {matlab_name(n): n for n in [*ds.data_vars, *(f"axis_{d}" for d in ds.dims)]}
    out["attrs"] = {matlab_name(k): v for k, v in ds.attrs.items()}
    path, tmp = atomic_path(path)
    try:
        scipy.io.savemat(tmp, out, do_compression=True)
        commit(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
