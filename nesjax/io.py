"""Writing results atomically: Datasets to NetCDF (xarray, scipy engine), Zarr or CSV,
time series also to .npz."""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np

from nesjax.atomic import atomic_path, atomic_write_bytes, atomic_write_text, commit  # noqa: F401 - re-exported

DATASET_FORMATS = (".nc", ".zarr", ".csv")


def row_dims(ds) -> tuple[str, ...]:
    """The dimensions a table of ``ds`` has one row per combination of: those that at
    least half of its data variables have (a map's axes, a series' ``t``, a curve's
    ``point``, a history's ``iteration`` and ``start``)."""
    names = [n for n in ds.data_vars if ds[n].ndim]
    count = {d: sum(d in ds[n].dims for n in names) for d in ds.dims}
    return tuple(d for d in ds.dims if names and count[d] * 2 >= len(names))


def dataset_table(ds, rows: tuple[str, ...] | None = None):
    """An ``xarray.Dataset`` as one ``pandas.DataFrame``: one row per combination of the
    ``rows`` dimensions (default ``row_dims``), one column per coordinate and variable
    along them; a variable with further dimensions gets one column per label
    (``q[theta]``, ``amplitude[x]``, ``multiplier_abs[0]``). Variables without every
    row dimension are left out (``left_out`` in the frame's ``attrs``).

    Returns:
        The DataFrame (its ``attrs``: the Dataset's, ``column_units`` and ``left_out``).

    Raises:
        TypeError: ``ds`` is not a Dataset.
        ValueError: ``rows`` names a dimension ``ds`` does not have, or there are none.
    """
    import itertools

    import pandas as pd

    from nesjax import checks

    checks.dataset("ds", ds, (), "nesjax (a map, a curve, a history, a time series)")
    rows = row_dims(ds) if rows is None else tuple(rows)
    unknown = [d for d in rows if d not in ds.dims]
    if not rows or unknown:
        raise ValueError(f"rows: {'unknown dimension ' + repr(unknown[0]) if unknown else 'no dimension to make rows of'}"
                         f"; the Dataset's dimensions are {', '.join(map(str, ds.dims)) or 'none'}")  # fmt: skip
    labels = [np.asarray(ds[d].values) if d in ds.coords else np.arange(ds.sizes[d]) for d in rows]
    index = pd.MultiIndex.from_product(labels, names=rows) if len(rows) > 1 else pd.Index(labels[0], name=rows[0])
    columns, units, left_out = {}, {}, []
    for name in [*(c for c in ds.coords if c not in ds.dims), *ds.data_vars]:
        da = ds[name]
        if not set(rows) <= set(da.dims) and not (set(da.dims) <= set(rows) and da.ndim):
            left_out.append(str(name))
            continue
        extra = [d for d in da.dims if d not in rows]
        da = da.broadcast_like(ds[list(rows)]) if not extra and set(da.dims) < set(rows) else da
        values = np.asarray(da.transpose(*rows, *extra).values).reshape(len(index), -1)
        tags = itertools.product(*[[str(v) for v in (ds[d].values if d in ds.coords else range(ds.sizes[d]))]
                                   for d in extra])  # fmt: skip
        for j, tag in enumerate(tags):
            col = f"{name}[{','.join(tag)}]" if extra else str(name)
            columns[col] = values[:, j]
            if "units" in da.attrs:
                units[col] = str(da.attrs["units"])
    frame = pd.DataFrame(columns, index=index)
    frame.attrs = {**{str(k): v for k, v in ds.attrs.items()}, "column_units": units, "left_out": left_out}
    return frame


def _csv_text(ds) -> str:
    """The CSV of ``dataset_table``: ``#`` lines first (attributes, units, what is left
    out; ``pandas.read_csv(path, comment="#")`` skips them), then the table."""
    frame = dataset_table(ds)
    head = [f"# {k}: {v}" for k, v in frame.attrs.items() if k not in ("column_units", "left_out")]
    if frame.attrs["column_units"]:
        head.append("# column units: " + "; ".join(f"{c} in {u}" for c, u in frame.attrs["column_units"].items()))
    if frame.attrs["left_out"]:
        head.append("# not in this table (other dimensions; see the .nc file): " + ", ".join(frame.attrs["left_out"]))
    head = [line.replace("\n", " ") for line in head]
    return "\n".join(head) + "\n" + frame.to_csv()


def save_dataset(ds, path) -> pathlib.Path:
    """Write an ``xarray.Dataset`` atomically: ``.nc`` (NetCDF3 through scipy), ``.zarr``
    (a directory) or ``.csv`` (``dataset_table``: one row per point, sample or
    iteration). Maps (``save_map``), curves and histories are written by it.

    Args:
        ds: the Dataset.
        path: the file (``.nc``, ``.csv``) or directory (``.zarr``) to write.

    Returns:
        The path written.

    Raises:
        ValueError: the suffix is none of ``.nc``, ``.zarr``, ``.csv``.
    """
    import shutil

    path = pathlib.Path(path)
    if path.suffix not in DATASET_FORMATS:
        raise ValueError(f"output must end in .nc, .zarr or .csv, got {str(path)!r}")
    if path.suffix == ".csv":
        return atomic_write_text(path, _csv_text(ds))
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

    from nesjax.engine import SAMPLE_META, unit_of
    from nesjax.params import as_system, paper_values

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
    system = as_system(model)
    units = system.structure.units
    attrs = {f"param_{k}": v for k, v in (paper_values(system) or {}).items()}
    summary = solution.summary()
    attrs.update({k: float(np.asarray(v)) for k, v in summary.items() if k != "status_text" and np.ndim(v) == 0})
    attrs["status_text"] = summary["status_text"] or ""
    attrs["units"] = units["summary"]
    coords = {"t": np.asarray(s.t), "dof": list(s.dof_names), "point": list(s.point_names)}
    ds = xr.Dataset(data, coords=coords, attrs=attrs)
    for name, (long_name, kind) in SAMPLE_META.items():
        if name in ds.variables:
            ds[name].attrs.update(long_name=long_name, units=unit_of(kind, units))
    ds["dof"].attrs.update(long_name="generalised coordinate")
    ds["point"].attrs.update(long_name="point of the structure")
    return ds


def save_samples(solution, model, path) -> pathlib.Path:
    """Write the time series to ``.nc`` (NetCDF3 via scipy), ``.npz`` or ``.csv`` (one row
    per sample), atomically.

    Args:
        solution: a ``Solution`` with samples. model: the ``Params`` or ``System``.
        path: a ``.nc``, ``.npz`` or ``.csv`` file.

    Returns:
        The path written.

    Raises:
        ValueError: no time series, or an unknown suffix.
    """
    ds = samples_dataset(solution, model)
    if pathlib.Path(path).suffix == ".csv":
        return atomic_write_text(path, _csv_text(ds))
    path, tmp = atomic_path(path)
    try:
        if path.suffix == ".npz":
            with open(tmp, "wb") as fh:
                np.savez(fh, t=ds["t"].values, **{k: v.values for k, v in ds.data_vars.items()})
        elif path.suffix in (".nc",):
            ds.to_netcdf(tmp, engine="scipy")  # NetCDF3 through scipy: no HDF5 needed
        else:
            raise ValueError(f"--save: unknown format {path.suffix!r} (use .nc, .npz or .csv)")
        commit(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
