"""The periodic-orbit commands: ``fep`` (frequency-energy plots) and ``frc``
(frequency-response curves)."""

from __future__ import annotations

import sys

import numpy as np

from nesjax.cli.common import (
    add_force_flags,
    add_modes_flag,
    add_output_choice,
    add_output_flags,
    add_param_flags,
    add_system_flag,
    describe,
    forced_system,
    harmonics_flag,
    model_from,
    parse_range,
    print_json,
)
from nesjax.params import Params, as_system


def _parse_energy(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(":"))
    except ValueError:
        raise ValueError(f"--energy {text!r}: expected LO:HI, e.g. 1e-6:1e2") from None
    return lo, hi


def cmd_fep(args) -> int:
    from nesjax import fep

    try:
        modes = [int(m) for m in args.modes.split(",") if m.strip()]
    except ValueError:
        raise ValueError(f"--modes {args.modes!r}: expected comma-separated integers, e.g. 1,2,3,4") from None
    if not modes:
        raise ValueError("--modes: give at least one mode")
    energy = _parse_energy(args.energy)
    params = model_from(args)
    system = as_system(params, args.n_modes)
    fep.check_energy_range(energy)
    branches = []
    for m in modes:
        if not args.quiet:
            print(f"mode {m}: continuing ...", file=sys.stderr, flush=True)
        branches.append(fep.backbone(system, mode=m, energy=energy, n_points=args.n_points))
    overlay = fep.response_ridge(system, t_end=args.t_end)[:3] if args.overlay else None
    if args.plot:
        from nesjax.plots import plot_fep

        plot_fep(branches, args.plot, overlay=overlay, linear=fep.frequencies(system)[: max(modes) + 1],
                 title="Frequency-energy plot" + (" with the damped response's WT ridge" if overlay else ""))  # fmt: skip
    if args.out:
        import xarray as xr

        from nesjax.maps import save_map

        ds = xr.concat([b.assign_coords(mode=b.attrs["mode"]).expand_dims("mode") for b in branches], dim="mode",
                       join="outer", combine_attrs="drop")  # fmt: skip
        save_map(ds.assign(stable=ds["stable"].astype(float)), args.out)
    summary = {"branches": [{
        "mode": b.attrs["mode"], "linear_frequency": b.attrs["linear_frequency"], "points": int(b.point.size),
        "reached": bool(b.attrs["reached"]), "stop_reason": b.attrs["stop_reason"],
        "energy": b["energy"].values.tolist(), "frequency": b["frequency"].values.tolist(),
        "stable": b["stable"].values.tolist()} for b in branches],
        "params" if isinstance(params, Params) else "system": describe(params),
        "out": args.out, "plot": args.plot}  # fmt: skip
    if args.json:
        print_json(summary)
    else:
        for b in summary["branches"]:
            print(f"mode {b['mode']}: {b['points']} points from omega {b['frequency'][0]:.4f} (linear "
                  f"{b['linear_frequency']:.4f}) to {b['frequency'][-1]:.4f} at E = {b['energy'][-1]:.3g}; "
                  f"{sum(not s for s in b['stable'])} unstable; {b['stop_reason']}")
        for what in ("out", "plot"):
            if summary[what]:
                print(f"wrote {summary[what]}")
    return 0


def cmd_frc(args) -> int:
    from nesjax import frc
    from nesjax.physics import check_range

    omega = parse_range("--omega", args.omega)
    check_range("omega", omega)
    if args.sweep is not None and args.sweep < 2:
        raise ValueError(f"--sweep must be >= 2 frequencies, got {args.sweep}")
    system = forced_system(args, omega[0])
    frc.check_forced(system)
    names = frc.output_names(system)
    if args.output is not None and args.output not in names:
        raise ValueError(f"--output must be one of {', '.join(names)}; got {args.output!r}")
    harmonics = harmonics_flag(args.harmonics)
    if args.method != "hb" and args.harmonics != "auto":
        raise ValueError("--harmonics is for --method hb (harmonic balance)")
    curve = frc.response_curve(system, omega, n_points=args.n_points, progress=not args.quiet, method=args.method,
                               harmonics=harmonics if args.method == "hb" else None)  # fmt: skip
    sweeps = []
    if args.sweep:
        grid = np.linspace(omega[0], omega[1], args.sweep)
        sweeps = [frc.sweep(system, grid, direction=d) for d in ("up", "down")]
    if args.plot:
        from nesjax.plots import plot_frc

        plot_frc(curve, args.plot, output=args.output, sweeps=sweeps,
                 title=f"Frequency-response curve, force {float(system.loads[0].amplitude):g} at "
                       f"{system.loads[0].at}")  # fmt: skip
    if args.out:
        frc.save_curve(curve, args.out)
    ev = frc.events(curve)
    name = args.output or str(curve["output"].values[0])
    peak = frc.peak(system, curve, name)
    summary = {
        "points": int(curve.point.size), "stop_reason": curve.attrs["stop_reason"],
        "peak_amplitude": peak.amplitude, "peak_omega": peak.omega, "peak_found": peak.how,
        "n_unstable": int(curve.attrs["n_unstable"]),
        "events": [{"kind": str(k), "omega": float(o)} for k, o in zip(ev["kind"].values, ev["omega"].values)],
        "sweeps": [{"direction": sw.attrs["direction"], "modulated": int(np.sum(sw["regime"].values == "modulated"))}
                   for sw in sweeps],
        "output": name, "out": args.out, "plot": args.plot, "method": args.method,
        "harmonics": int(curve.attrs["harmonics"]) if args.method == "hb" else None,
    }  # fmt: skip
    if args.json:
        print_json(summary)
    else:
        how = f" (harmonic balance, up to H = {summary['harmonics']})" if args.method == "hb" else ""
        print(f"{summary['points']} points{how}, {summary['stop_reason']}; peak amplitude at {name} "
              f"{summary['peak_amplitude']:.5g} at omega {summary['peak_omega']:.5g}; {summary['n_unstable']} unstable")
        for e in summary["events"]:
            print(f"  {e['kind']} at omega {e['omega']:.6g}")
        for sw in summary["sweeps"]:
            print(f"  sweep {sw['direction']}: {sw['modulated']} modulated responses")
        for what in ("out", "plot"):
            if summary[what]:
                print(f"wrote {summary[what]}")
    return 0


def fep_parser(sub) -> None:
    """The ``fep`` command's flags."""
    p = sub.add_parser("fep", help="frequency-energy plot: nonlinear normal modes by shooting and continuation",
                       description="Backbones of the conservative system (dampers and loads removed): periodic "
                                   "orbits continued from each linear mode, with their Floquet stability; "
                                   "--overlay draws the wavelet ridge of the damped shock response on top. "
                                   "Example: nesjax fep --modes 1,2,3,4 --energy 1e-6:1e2 --plot fep.png")
    add_param_flags(p)
    add_system_flag(p)
    p.add_argument("--modes", default="1,2,3,4", help="linear modes to continue (default 1,2,3,4)")
    p.add_argument("--energy", default="1e-6:1e2", metavar="LO:HI", help="energy range (default 1e-6:1e2)")
    p.add_argument("--n-points", type=int, default=60, help="about how many points per branch (default 60)")
    add_modes_flag(p)
    p.add_argument("--overlay", action="store_true", help="draw the WT ridge of the damped response on the plot")
    p.add_argument("--t-end", type=float, default=20.0, help="duration of the damped run of --overlay (default 20)")
    add_output_flags(p, out="the branches (.nc, or .csv: a row per point)", plot="the frequency-energy plot "
                     "(PNG/PDF/SVG)", json="print the branches as JSON",
                     quiet="no progress lines (results are still printed)")  # fmt: skip
    p.set_defaults(func=cmd_fep)


def frc_parser(sub) -> None:
    """The ``frc`` command's flags."""
    p = sub.add_parser("frc", help="frequency-response curve: periodic orbits under a harmonic force, with "
                                   "stability, folds and Neimark-Sacker points",
                       description="The paper's beam with its NES (or the model the flags give) under a harmonic "
                                   "force at --at: periodic orbits by shooting (or --method hb: harmonic balance), "
                                   "continued in omega through folds, "
                                   "with Floquet stability and events; --sweep adds up and down sweeps. "
                                   "Example: nesjax frc --omega 5:12 --amplitude 1 --plot frc.png --out frc.nc")
    add_param_flags(p)
    add_system_flag(p)
    p.add_argument("--omega", required=True, metavar="LO:HI", help="forcing frequency range (angular)")
    add_force_flags(p)
    p.add_argument("--n-points", type=int, default=100, help="about how many points (default 100)")
    p.add_argument("--method", choices=("shooting", "hb"), default="shooting",
                   help="periodic orbits by shooting (default) or harmonic balance")
    p.add_argument("--harmonics", default="auto", metavar="H",
                   help="harmonic balance: the number of harmonics, or auto (default: raised until the amplitude "
                        "changes by less than 1e-6)")
    add_modes_flag(p)
    add_output_choice(p)
    p.add_argument("--sweep", type=int, default=None, metavar="N", help="also sweep N frequencies up and down")
    add_output_flags(p, out="the curve (.nc, or .csv: a row per point)", plot="the FRC plot (PNG/PDF/SVG)",
                     json="print the summary as JSON", quiet="no progress lines")  # fmt: skip
    p.set_defaults(func=cmd_frc)
