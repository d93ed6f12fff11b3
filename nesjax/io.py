"""Writing results: time series to NetCDF (xarray, scipy engine) or .npz, atomically."""

from __future__ import annotations

import dataclasses
import os
import pathlib
import tempfile

import numpy as np


def atomic_path(path: str | os.PathLike) -> tuple[pathlib.Path, pathlib.Path]:
    """A temporary sibling of ``path`` to write first and ``commit`` after (the file
    appears whole or not at all, even if the process is killed mid-write)."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    return path, pathlib.Path(tmp)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def commit(tmp: str | os.PathLike, path: str | os.PathLike) -> pathlib.Path:
    """Give ``tmp`` the permissions of a newly created file (0666 less the user's
    umask: ``mkstemp`` makes 0600 files) and move it onto ``path`` atomically."""
    tmp, path = pathlib.Path(tmp), pathlib.Path(path)
    mode = 0o777 if tmp.is_dir() else 0o666
    os.chmod(tmp, mode & ~_umask())
    os.replace(tmp, path)
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> pathlib.Path:
    """Write ``data`` to ``path`` atomically (temporary sibling, fsync, rename)."""
    path, tmp = atomic_path(path)
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        return commit(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_text(path: str | os.PathLike, text: str) -> pathlib.Path:
    """``atomic_write_bytes`` of UTF-8 text."""
    return atomic_write_bytes(path, text.encode())


def save_dataset(ds, path) -> pathlib.Path:
    """Write an ``xarray.Dataset`` atomically: ``.nc`` (NetCDF3 through scipy) or ``.zarr``
    (a directory). Maps (``save_map``), curves and histories are written by it.

    Args:
        ds: the Dataset.
        path: the file (``.nc``) or directory (``.zarr``) to write.

    Returns:
        The path written.

    Raises:
        ValueError: the suffix is neither ``.nc`` nor ``.zarr``.
    """
    import shutil

    path = pathlib.Path(path)
    if path.suffix not in (".nc", ".zarr"):
        raise ValueError(f"output must end in .nc or .zarr, got {str(path)!r}")
    path, tmp = atomic_path(path)
    try:
        if path.suffix == ".nc":
            ds.to_netcdf(tmp, engine="scipy", format="NETCDF3_64BIT")
            commit(tmp, path)
        else:
            tmp.unlink()
            ds.to_zarr(tmp, mode="w", zarr_format=2)  # v2: readable by every zarr reader
            if path.exists():
                shutil.rmtree(path)
            commit(tmp, path)
    finally:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
    return path


def samples_dataset(solution, model=None):
    """The sampled time series as an ``xarray.Dataset`` (dims ``t``, ``dof``, and
    ``point`` / ``nes`` where there are such axes), with long names and units.

    Args:
        solution: a ``Solution`` with samples (one run).
        model: the ``Params`` (written as ``param_*`` attributes) or ``System`` run.

    Returns:
        An ``xarray.Dataset``.

    Raises:
        ValueError: the solution has no time series.
    """
    import xarray as xr

    from nesjax.engine import SAMPLE_META
    from nesjax.params import as_system
    from nesjax.physics.system import paper_values

    s = solution.samples
    if s is None:
        raise ValueError("the solution has no time series: simulate(..., n_samples=...)")
    dims = {"q": ("t", "dof"), "v": ("t", "dof"), "points": ("t", "point")}
    data = {}
    for f in dataclasses.fields(s):
        if f.name in ("t", "point_names", "dof_names"):
            continue
        val = np.asarray(getattr(s, f.name))
        data[f.name] = (dims.get(f.name, ("t", "nes") if val.ndim == 2 else ("t",)), val)
    attrs = {f"param_{k}": v for k, v in (paper_values(as_system(model)) or {}).items()}
    summary = solution.summary()
    attrs.update({k: float(np.asarray(v)) for k, v in summary.items() if k != "status_text" and np.ndim(v) == 0})
    attrs["status_text"] = summary["status_text"] or ""
    attrs["units"] = "non-dimensional (paper eq. 14): length L, time t0 = sqrt(m L^4 / EI), energy EI / L"
    coords = {"t": np.asarray(s.t), "dof": list(s.dof_names), "point": list(s.point_names)}
    ds = xr.Dataset(data, coords=coords, attrs=attrs)
    for name, (long_name, units) in SAMPLE_META.items():
        if name in ds.variables:
            ds[name].attrs.update(long_name=long_name, units=units)
    ds["dof"].attrs.update(long_name="generalised coordinate")
    ds["point"].attrs.update(long_name="point of the structure")
    return ds


def save_samples(solution, model, path) -> pathlib.Path:
    """Write the time series to ``.nc`` (NetCDF3 via scipy) or ``.npz``, atomically.

    Args:
        solution: a ``Solution`` with samples. model: the ``Params`` or ``System``.
        path: a ``.nc`` or ``.npz`` file.

    Returns:
        The path written.

    Raises:
        ValueError: no time series, or an unknown suffix.
    """
    ds = samples_dataset(solution, model)
    path, tmp = atomic_path(path)
    try:
        if path.suffix == ".npz":
            with open(tmp, "wb") as fh:
                np.savez(fh, t=ds["t"].values, **{k: v.values for k, v in ds.data_vars.items()})
        elif path.suffix in (".nc",):
            ds.to_netcdf(tmp, engine="scipy")  # NetCDF3 through scipy: no HDF5 needed
        else:
            raise ValueError(f"--save: unknown format {path.suffix!r} (use .nc or .npz)")
        commit(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
