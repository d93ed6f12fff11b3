"""The map commands: ``map`` (E_NES over a grid) and ``peak-map`` (the forced
response's peak over a grid)."""

from __future__ import annotations

import numpy as np

from nesjax import checks
from nesjax.cli.common import (
    add_cluster_flags,
    add_force_flags,
    add_modes_flag,
    add_output_choice,
    add_output_flags,
    add_param_flags,
    add_run_flags,
    add_store_flag,
    add_system_flag,
    axes_from,
    cluster_options,
    forced_system,
    model_from,
    parse_range,
    print_json,
)


def cmd_map(args) -> int:
    from nesjax.maps import efficiency_map, points_per_second, save_map, save_mat

    axes = axes_from(args)
    params = model_from(args)
    opts = dict(t_end=args.t_end, n_modes=args.n_modes)
    if args.rtol is not None:
        opts["rtol"] = args.rtol
    ds = efficiency_map(params, axes, rule=args.rule, chunk_size=args.chunk_size, store=args.store,
                        progress=not args.quiet, accuracy=args.accuracy, **cluster_options(args), **opts)
    if args.out:
        save_map(ds, args.out)
    if args.mat:
        save_mat(ds, args.mat)
    if args.plot:
        from nesjax.plots import plot_map

        title = "Fig. 5: E_NES over alpha and support stiffness" if args.rule == "fig5" else None
        plot_map(ds, args.plot, title=title)
    e = ds["e_nes"].values
    summary = {
        "n_points": int(e.size), "n_flagged": int(ds.attrs["n_flagged"]),
        "e_nes_min": float(np.nanmin(e)), "e_nes_max": float(np.nanmax(e)),
        "best": {name: float(ds[name].values[np.unravel_index(np.nanargmax(e), e.shape)[i]])
                 for i, name in enumerate(ds["e_nes"].dims)},
        "max_error_estimate": float(np.nanmax(ds["error_estimate"].values)),
        "points_per_second": points_per_second(ds), "n_devices": int(ds.attrs["n_devices"]),
        "n_processes": int(ds.attrs["n_processes"]), "lane_efficiency": float(ds.attrs["lane_efficiency"]), "out": args.out, "mat": args.mat, "plot": args.plot,
    }  # fmt: skip
    if args.json:
        print_json(summary)
    else:
        print(f"{summary['n_points']} points, E_NES in [{summary['e_nes_min']:.4f}, {summary['e_nes_max']:.4f}], "
              f"best at " + ", ".join(f"{k} = {v:.4g}" for k, v in summary["best"].items()))
        print(f"{summary['n_flagged']} flagged (error estimate > {args.accuracy:g} or failed); "
              f"{summary['points_per_second']:.1f} points/s on {summary['n_devices']} device(s)")
        for what in ("out", "mat", "plot"):
            if summary[what]:
                print(f"wrote {summary[what]}")
    return 0


def map_parser(sub) -> None:
    """The ``map`` command's flags."""
    p = sub.add_parser("map", help="E_NES over a parameter grid (Fig. 4, 5), vectorised and resumable",
                       description="Efficiency map: E_NES on the grid of the --axis values (any "
                                   "parameter name, or k, c, A, T), every point with an error "
                                   "estimate; flagged points are marked in the plot. Example (Fig. 4): "
                                   "nesjax map --axis alpha=50:2000:64:log --axis xs=-0.5:0.5:41 "
                                   "--plot fig4.png")
    add_param_flags(p)
    add_system_flag(p)
    p.add_argument("--axis", action="append", metavar="NAME=LO:HI:N[:log]",
                   help="a grid axis (repeat for a 2-D map); or NAME=V1,V2,...")
    p.add_argument("--rule", choices=["fig5"], default=None,
                   help="fig5: k1 = k2 = k, A = 0.5 k, T = 0.1 2 pi / omega_1(k) per point")
    add_run_flags(p)
    p.add_argument("--accuracy", type=float, default=1e-3,
                   help="flag points whose E_NES error estimate exceeds this (default 1e-3)")
    from nesjax.maps.api import DEFAULT_CHUNK

    p.add_argument("--chunk-size", type=int, default=DEFAULT_CHUNK,
                   help=f"points per device per compiled call: one lockstep group (default {DEFAULT_CHUNK}, as "
                        "nesjax.efficiency_map)")  # fmt: skip
    add_store_flag(p)
    add_cluster_flags(p, "the map's chunks")
    p.add_argument("--mat", metavar="FILE", help="MATLAB export (.mat)")
    add_output_flags(p, out="write the map (.nc NetCDF, .zarr, or .csv: a row per point)",
                     plot="contour plot (paper Fig. 4/5 style)", json="print a summary as JSON",
                     quiet="no progress bar (results are still printed)")  # fmt: skip
    p.set_defaults(func=cmd_map)


def peak_map_parser(sub) -> None:
    """The ``peak-map`` command's flags."""
    p = sub.add_parser("peak-map", help="peak forced-response amplitude over a band, on a parameter grid "
                                        "(harmonic balance, vectorised, resumable)",
                       description="For every point of the --axis grid, the largest amplitude along the "
                                   "periodic branch over --omega (harmonic balance with --harmonics, through "
                                   "folds) and its frequency. Example: nesjax peak-map --system nltva.json "
                                   "--omega 0.8:1.4 --axis nes[0].alpha=0.001:0.02:32:log "
                                   "--axis nes[0].damping=0.004:0.04:32:log --plot peak.png")  # fmt: skip
    add_param_flags(p)
    add_system_flag(p)
    p.add_argument("--omega", required=True, metavar="LO:HI", help="forcing frequency band (angular)")
    p.add_argument("--axis", action="append", metavar="NAME=LO:HI:N[:log]",
                   help="a grid axis: a leaf path or paper name, LO:HI:N (add :log for geometric) or V1,V2,...")
    add_force_flags(p)
    p.add_argument("--harmonics", type=int, default=5, metavar="H", help="harmonics of every point (default 5)")
    p.add_argument("--n-points", type=int, default=100, help="resolution along each branch (default 100)")
    p.add_argument("--n-tol", type=float, default=1e-4,
                   help="truncation estimate above which a point is flagged (default 1e-4)")
    add_modes_flag(p)
    add_output_choice(p)
    add_store_flag(p)
    add_output_flags(p, out="the map (.nc, or .csv: a row per point and output)", plot="the map (PNG/PDF/SVG)",
                     json="print the summary as JSON", quiet="no progress bar")  # fmt: skip
    p.set_defaults(func=cmd_peak_map)


def cmd_peak_map(args) -> int:
    from nesjax import frc
    from nesjax.physics import check_range

    omega = check_range("omega", parse_range("--omega", args.omega))
    axes = axes_from(args)
    system = forced_system(args, omega[0])
    names = frc.output_names(system)
    if args.output is not None and args.output not in names:
        raise ValueError(f"--output must be one of {', '.join(names)}; got {args.output!r}")
    ds = frc.peak_map(system, axes, omega=omega, harmonics=checks.count("--harmonics", args.harmonics, 1, 64),
                      n_points=checks.count("--n-points", args.n_points, 2), n_tol=args.n_tol, store=args.store,
                      progress=not args.quiet)  # fmt: skip
    if args.out:
        if args.out.endswith(".csv"):
            from nesjax.io import atomic_write_text

            atomic_write_text(args.out, ds.to_dataframe().to_csv())
        else:
            from nesjax.io import save_dataset

            save_dataset(ds, args.out)
    name = args.output or names[0]
    if args.plot:
        from nesjax.plots import plot_map

        plot_map(ds, args.plot, output=name)
    amp = ds["peak_amplitude"].sel(output=name).values
    k = np.unravel_index(np.nanargmin(amp), amp.shape)
    summary = {
        "n_points": int(amp.size), "n_flagged": int(ds.attrs["n_flagged"]), "output": name,
        "peak_min": float(np.nanmin(amp)), "peak_max": float(np.nanmax(amp)),
        "best": {d: float(ds[d].values[k[i]]) for i, d in enumerate(ds["status"].dims)},
        "harmonics": int(ds.attrs["harmonics"]), "out": args.out, "plot": args.plot,
    }  # fmt: skip
    if args.json:
        print_json(summary)
    else:
        print(f"{summary['n_points']} points, peak amplitude at {name} in [{summary['peak_min']:.5g}, "
              f"{summary['peak_max']:.5g}], lowest at " + ", ".join(f"{d} = {v:.4g}" for d, v in summary["best"].items()))
        print(f"{summary['n_flagged']} flagged (see status)")
        for what in ("out", "plot"):
            if summary[what]:
                print(f"wrote {summary[what]}")
    return 0
