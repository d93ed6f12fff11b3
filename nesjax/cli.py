"""nesjax: simulate, analyse and design nonlinear energy sinks on a beam.

Every ``Params`` field is a flag of the same name (``--k1``, ``--alpha``, ...), and
``--k``, ``--c``, ``--A``, ``--T`` set both edges at once. Errors in the flags or the
values print one line and exit with code 2 (no traceback). The command line calls
``nesjax.configure`` (persistent compilation cache, one CPU device per core).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
from typing import Any

import numpy as np

from nesjax import checks
from nesjax.params import PARAM_HELP, PARAM_NAMES, Params, as_system, expand_shorthands
from nesjax.physics.system import SHORTHANDS


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def _configure() -> None:
    """Persistent compilation cache (a second process skips compiling) and one
    in-process CPU device per core (maps shard over them); see nesjax.configure."""
    import jax

    from nesjax.config import configure

    devices = None
    if not os.environ.get("JAX_PLATFORMS") or "cpu" in os.environ.get("JAX_PLATFORMS", ""):
        devices = int(os.environ.get("NESJAX_CPU_DEVICES", "0")) or os.cpu_count() or 1
    try:
        configure(cpu_devices=devices if jax.config.jax_num_cpu_devices in (-1, None, 1) else None)
    except RuntimeError:  # the backend is already up (the CLI called from Python): keep it
        configure()


def _add_system_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--system", metavar="FILE", default=None,
                   help="a system file (.json, nesjax.save_system / System.to_dict) instead of the paper's model "
                        "and its flags")  # fmt: skip


def _add_param_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("model parameters (non-dimensional; defaults: the paper's design)")
    defaults = Params()
    for name in PARAM_NAMES:
        g.add_argument(f"--{name}", type=float, default=None, metavar="X",
                       help=f"{PARAM_HELP[name]}; default {getattr(defaults, name):g}")
    for short, what in (("k", "support stiffness"), ("c", "support damping"), ("A", "shock amplitude"),
                        ("T", "shock period")):  # fmt: skip
        g.add_argument(f"--{short}", type=float, default=None, metavar="X",
                       help=f"{what} at both edges ({short}1 = {short}2)")


def _add_run_flags(p: argparse.ArgumentParser) -> None:
    """Integration flags shared by ``simulate`` and ``map``."""
    p.add_argument("--t-end", type=float, default=20.0, help="final time (default 20)")
    p.add_argument("--rtol", type=float, default=None, help="controller tolerance (default: nesjax's)")
    p.add_argument("--n-modes", type=int, default=7, help="number of elastic modes N (default 7)")


def _params_from(args: argparse.Namespace) -> Params:
    changes: dict[str, Any] = {}
    for short in SHORTHANDS:
        val = getattr(args, short, None)
        if val is not None:
            if getattr(args, short + "1") is not None or getattr(args, short + "2") is not None:
                raise ValueError(f"give --{short} or --{short}1/--{short}2, not both")
            changes[short] = val
    for name in PARAM_NAMES:
        val = getattr(args, name, None)
        if val is not None:
            changes[name] = val
    return Params().replace(**expand_shorthands(changes))


def _model_from(args: argparse.Namespace):
    """The ``System`` of ``--system FILE``, else the paper's ``Params`` from the flags
    (giving both is an error)."""
    path = getattr(args, "system", None)
    if path is None:
        return _params_from(args)
    given = [n for n in (*PARAM_NAMES, *SHORTHANDS) if getattr(args, n, None) is not None]
    if given:
        raise ValueError(f"--system {path!r} describes the whole model: drop --{given[0]} (edit the file instead)")
    from nesjax.physics.serialize import load_system

    checks.input_path("--system", path)
    return load_system(path)


def _without_nes(model):
    """The model with every NES's cubic spring and damper removed (the bare structure's response)."""
    if isinstance(model, Params):
        return model.replace(alpha=0.0, cs=0.0)
    changes = {f"nes[{j}].{f}": 0.0 for j in range(len(model.nes)) for f in ("alpha", "damping")}
    return model.replace(**changes) if changes else model


def _describe(model):
    return model.to_floats() if isinstance(model, Params) else model.to_dict()


def _print_json(obj: Any) -> None:
    print(json.dumps(obj, indent=2, default=lambda o: np.asarray(o).tolist()))


def _cmd_modes(args) -> int:
    from nesjax.linear import mode_shapes, natural_frequencies

    params = _model_from(args)
    paper = isinstance(params, Params)
    omega = np.asarray(natural_frequencies(params, n_modes=args.n_modes, with_nes=args.with_nes))
    if args.plot:
        from nesjax.plots import plot_mode_shapes

        n_dof = args.n_modes + 2 if paper else params.structure.n_dof
        w, x, shapes = mode_shapes(params, n_modes=args.n_modes, n_shapes=min(6, n_dof))
        plot_mode_shapes(w, x, shapes, args.plot)
    if args.json:
        _print_json({"omega": omega.tolist(), "params" if paper else "system": _describe(params),
                     "n_modes": args.n_modes if paper else None, "with_nes": args.with_nes})
    else:
        kind = "damped, with the linearised NES" if args.with_nes else "no NES"
        what = (f"2 rigid-body-dominated modes on the supports + {args.n_modes} elastic modes" if paper
                else f"{type(params.structure).__name__} from {args.system}")  # fmt: skip
        print(f"{omega.size} natural frequencies ({kind}; {what}):")
        for j, w in enumerate(omega, 1):
            print(f"  mode {j:2d}: {w:10.4f}")
    if args.plot:
        print(f"wrote {args.plot}", file=sys.stderr if args.json else sys.stdout)
    return 0


def _cmd_simulate(args) -> int:
    from nesjax.simulate import simulate

    params = _model_from(args)
    opts = dict(t_end=args.t_end, n_modes=args.n_modes, scheme=args.scheme, cubic=args.cubic)
    if args.dt is not None:
        opts["dt"] = args.dt
    if args.rtol is not None:
        opts["rtol"] = args.rtol
    want_series = bool(args.plot or args.save)
    if want_series:
        opts["n_samples"] = args.n_samples
    sol = simulate(params, estimate=args.estimate, accuracy=args.accuracy, **opts)
    summary = sol.summary()
    summary["params" if isinstance(params, Params) else "system"] = _describe(params)
    if args.plot:
        from nesjax.plots import plot_response

        bare = simulate(_without_nes(params), estimate=False, **opts)
        label = (f"alpha {params.to_floats()['alpha']:g}, xs {params.to_floats()['xs']:g}, "
                 if isinstance(params, Params) else f"{type(params.structure).__name__}, ")  # fmt: skip
        plot_response(sol.samples, bare.samples, args.plot, title=f"{label}E_NES = {float(sol.e_nes):.3f}")
    if args.save:
        from nesjax.io import save_samples

        save_samples(sol, params, args.save)
    summary |= {"plot": args.plot, "save": args.save}
    if args.json:
        _print_json(summary)
    else:
        est = summary["error_estimate"]
        est_txt = f" +- {est:.1e} (estimate)" if np.isfinite(est) else " (error not estimated)"
        print(f"E_NES(t_end={args.t_end:g}) = {summary['e_nes']:.6f}{est_txt}; "
              f"E_NES(infinity) in [{summary['e_nes']:.6f}, {summary['e_nes_upper']:.6f}]")
        print(f"input work {summary['input_work']:.6g}, NES dissipation {summary['nes_dissipation']:.6g}, "
              f"support dissipation {summary['support_dissipation']:.6g}, stored {summary['stored_energy']:.3g}")
        print(f"energy residual {summary['energy_residual']:.3g}; steps {summary['n_steps']} "
              f"(+{summary['n_rejected']} rejected); status: {summary['status_text']}")
        for what in ("plot", "save"):
            if summary[what]:
                print(f"wrote {summary[what]}")
    return 0 if summary["status"] == 0 else 1


def _parse_masks(text: str | None):
    if text is None:
        return None
    if text == "auto":
        return "auto"
    masks = []
    for item in text.split(","):
        try:
            amp, omega = item.split(":")
            masks.append((float(amp), float(omega)))
        except ValueError:
            raise ValueError(f"--masks: expected X_M:V_M[,X_M:V_M...] or 'auto', got {item!r}") from None
    return masks


def _cmd_analyze(args) -> int:
    from nesjax import analysis
    from nesjax.linear import natural_frequencies
    from nesjax.simulate import simulate

    params = _model_from(args)
    paper = isinstance(params, Params)
    if args.n_samples < 256:
        raise ValueError("--n-samples must be >= 256 for a time-frequency analysis")
    if not paper and len(params.nes) != 1:
        raise ValueError(f"--system: the analysis follows one NES; {args.system!r} has {len(params.nes)}")
    masks = _parse_masks(args.masks)
    if masks is None and not paper:  # the paper's Table 3 masks fit the paper's beam only
        masks = "auto"
    sol = simulate(params, t_end=args.t_end, n_samples=args.n_samples)
    sol.raise_if_failed()
    beam_masks = analysis.TABLE3_BEAM if masks is None else (None if masks == "auto" else masks)
    nes_masks = analysis.TABLE3_NES if masks is None else (None if masks == "auto" else masks)
    omega_lin = np.asarray(natural_frequencies(params))
    report = analysis.analyze_response(sol.samples, omega_lin, signal=args.signal,
                                       masks_beam=beam_masks, masks_nes=nes_masks)
    if args.plot_dir:
        from nesjax import plots

        out = pathlib.Path(args.plot_dir)
        out.mkdir(parents=True, exist_ok=True)
        plots.plot_fig7(report, out / "fig7_wavelet.png")
        plots.plot_fig8(report, np.asarray(sol.samples.t), out / "fig8_imfs.png")
        plots.plot_fig9(report, sol.samples, out / "fig9_instantaneous_frequency.png")
    summary = {
        "signal": args.signal,
        "dominant_frequencies": report["dominant_frequencies"].tolist(),
        "linear_frequencies": omega_lin.tolist(),
        "orthogonality_index": report["orthogonality_index"],
        "residual_energy": report["residual_energy"],
        "imf_mean_frequencies": {"beam": report["hilbert_beam"].mean_frequency.tolist(),
                                 "nes": report["hilbert_nes"].mean_frequency.tolist()},
        "mask_omegas": {"beam": report["emd_beam"].mask_omegas.tolist(),
                        "nes": report["emd_nes"].mask_omegas.tolist()},
        "e_nes": float(sol.e_nes),
        "params" if paper else "system": _describe(params),
    }
    if args.json:
        _print_json(summary)
    else:
        print(f"dominant frequencies of the {args.signal} signal: "
              + ", ".join(f"{w:.2f}" for w in summary["dominant_frequencies"]))
        print("IMF mean frequencies, beam edge: " + ", ".join(f"{w:.1f}" for w in summary["imf_mean_frequencies"]["beam"]))
        print("IMF mean frequencies, NES: " + ", ".join(f"{w:.1f}" for w in summary["imf_mean_frequencies"]["nes"]))
        print(f"orthogonality index: beam {summary['orthogonality_index']['beam']:.3f}, "
              f"NES {summary['orthogonality_index']['nes']:.3f}; energy left in the residual: beam "
              f"{summary['residual_energy']['beam']:.1e}, NES {summary['residual_energy']['nes']:.1e}")
        if args.plot_dir:
            print(f"figures 7-9 written to {args.plot_dir}")
    return 0


def parse_axis(text: str) -> tuple[str, np.ndarray]:
    """``name=lo:hi:n[:log]`` (linspace or geomspace) or ``name=v1,v2,...``."""
    if "=" not in text:
        raise ValueError(f"--axis: expected NAME=LO:HI:N[:log] or NAME=V1,V2,..., got {text!r}")
    name, spec = text.split("=", 1)
    try:
        if ":" in spec:
            parts = spec.split(":")
            if len(parts) not in (3, 4) or (len(parts) == 4 and parts[3] not in ("log", "lin")):
                raise ValueError
            lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
            if n < 1:
                raise ValueError
            if len(parts) == 4 and parts[3] == "log":
                if lo <= 0 or hi <= 0:
                    raise ValueError(f"--axis {name}: a log axis needs positive bounds")
                return name, np.geomspace(lo, hi, n)
            return name, np.linspace(lo, hi, n)
        return name, np.array([float(v) for v in spec.split(",")])
    except ValueError as exc:
        if str(exc).startswith("--axis"):
            raise
        raise ValueError(f"--axis: expected NAME=LO:HI:N[:log] or NAME=V1,V2,..., got {text!r}") from None


def _axes_from(args) -> dict[str, np.ndarray]:
    """The grid of the --axis flags (at least one, each name once)."""
    if not args.axis:
        raise ValueError("give at least one --axis NAME=LO:HI:N[:log]")
    axes = dict(parse_axis(a) for a in args.axis)
    if len(axes) != len(args.axis):
        raise ValueError("the same --axis name was given twice")
    return axes


def _add_force_flags(p) -> None:
    """--amplitude and --at: the harmonic force of ``frc`` and ``peak-map``."""
    p.add_argument("--amplitude", type=float, default=None,
                   help="force amplitude (default 1, or the --system file's Harmonic load)")
    p.add_argument("--at", default=None,
                   help="where the force acts: a point name or a position (default x1, or the file's load)")


def _cluster_options(args) -> dict:
    """``client=`` / ``workers=`` from --scheduler and --dask-workers (--workers: the same)."""
    workers = args.dask_workers if args.dask_workers is not None else args.workers
    if args.scheduler is not None and workers is not None:
        raise ValueError("give either --scheduler (an existing cluster) or --dask-workers (a local one), not both")
    if workers is not None:
        checks.count("--dask-workers", workers, 1, 1024)
    if args.scheduler is not None:
        if not args.scheduler.strip():
            raise ValueError("--scheduler: expected a Dask scheduler address such as tcp://host:8786")
        return {"client": args.scheduler}
    return {"workers": 1 if workers is None else workers}  # 1: in-process devices share the cores


def _add_cluster_flags(p, what: str) -> None:
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help=f"run {what} on an existing Dask cluster (tcp://host:8786); needs nesjax[dask]")
    p.add_argument("--dask-workers", type=int, default=None, metavar="N",
                   help=f"run {what} on a local Dask cluster of N worker processes (default: none, the "
                        "in-process devices; on one CPU machine they cost less)")  # fmt: skip
    p.add_argument("--workers", type=int, default=None, help=argparse.SUPPRESS)  # the old name of --dask-workers


def _cmd_map(args) -> int:
    from nesjax.maps import efficiency_map, points_per_second, save_map, save_mat

    axes = _axes_from(args)
    params = _model_from(args)
    opts = dict(t_end=args.t_end, n_modes=args.n_modes)
    if args.rtol is not None:
        opts["rtol"] = args.rtol
    ds = efficiency_map(params, axes, rule=args.rule, chunk_size=args.chunk_size, store=args.store,
                        progress=not args.quiet, accuracy=args.accuracy, **_cluster_options(args), **opts)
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
        _print_json(summary)
    else:
        print(f"{summary['n_points']} points, E_NES in [{summary['e_nes_min']:.4f}, {summary['e_nes_max']:.4f}], "
              f"best at " + ", ".join(f"{k} = {v:.4g}" for k, v in summary["best"].items()))
        print(f"{summary['n_flagged']} flagged (error estimate > {args.accuracy:g} or failed); "
              f"{summary['points_per_second']:.1f} points/s on {summary['n_devices']} device(s)")
        for what in ("out", "mat", "plot"):
            if summary[what]:
                print(f"wrote {summary[what]}")
    return 0


def parse_bounds(texts: list[str] | None) -> dict[str, tuple[float, float]]:
    """``NAME=LO:HI`` (repeatable, or comma-separated) -> {name: (lo, hi)}."""
    out: dict[str, tuple[float, float]] = {}
    for text in texts or []:
        for item in text.split(","):
            name, sep, rng = item.partition("=")
            parts = rng.split(":")
            if not sep or len(parts) != 2:
                raise ValueError(f"--bounds {item!r}: expected NAME=LO:HI, e.g. alpha=50:2000")
            try:
                out[name.strip()] = (float(parts[0]), float(parts[1]))
            except ValueError:
                raise ValueError(f"--bounds {item!r}: LO and HI must be numbers") from None
    return out


def _parse_robust(text: str) -> np.ndarray:
    parts = text.split(":")
    try:
        lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
    except (ValueError, IndexError):
        raise ValueError(f"--robust {text!r}: expected A_MIN:A_MAX:N, e.g. 35:105:5") from None
    if len(parts) != 3 or n < 1 or not lo <= hi:
        raise ValueError(f"--robust {text!r}: expected A_MIN <= A_MAX and N >= 1")
    return np.linspace(lo, hi, n)


def _cmd_optimize(args) -> int:
    from nesjax.design import optimize, system_design

    params = _model_from(args)
    if args.design is None:
        design = system_design(as_system(params, args.n_modes))
    else:
        design = tuple(n.strip() for n in args.design.split(",") if n.strip())
        known = set(as_system(params, args.n_modes).leaf_names()) | (set(PARAM_NAMES) if isinstance(params, Params)
                                                                     else set())  # fmt: skip
        unknown = [n for n in design if n not in known]
        if unknown or not design:
            raise ValueError(f"--design: unknown name {unknown[0]!r}; give parameter names (" +
                             (", ".join(PARAM_NAMES) if isinstance(params, Params) else "leaf paths, e.g. "
                              "nes[0].alpha") + ")" if unknown else "--design: give at least one name")  # fmt: skip
    bounds = parse_bounds(args.bounds)
    opts = dict(t_end=args.t_end, n_modes=args.n_modes)
    if args.rtol is not None:
        opts["rtol"] = args.rtol
    amps = None if args.robust is None else _parse_robust(args.robust)
    res = optimize(params, design, bounds, objective="e_nes" if amps is None else "robust", amplitudes=amps,
                   softmin=args.softmin, steps=args.steps, starts=args.starts, seed=args.seed,
                   progress=not args.quiet, checkpoint=args.checkpoint, **opts)
    if args.out:
        from nesjax.maps import save_map

        save_map(res.history, args.out)
    if args.plot:
        from nesjax.plots import plot_optimization

        map_ds = None
        if {"alpha", "xs"} <= set(design) and isinstance(params, Params):
            from nesjax.maps import efficiency_map

            na, nx = (int(v) for v in args.map_grid.split(":"))
            lo = dict(zip(res.box.names, res.box.lower))
            hi = dict(zip(res.box.names, res.box.upper))
            axes = {"alpha": np.geomspace(lo["alpha"], hi["alpha"], na), "xs": np.linspace(lo["xs"], hi["xs"], nx)}
            map_ds = efficiency_map(res.params, axes, progress=not args.quiet, estimate=False, **opts)
        plot_optimization(res, args.plot, map_ds=map_ds)
    summary = res.summary()
    h = res.history
    summary["history"] = {
        "dims": ["iteration", "start"],
        **{name: np.asarray(h[name].values).tolist() for name in (*design, "objective", "status")},
        "e_nes": np.asarray(h["e_nes"].values).tolist(),
    }
    if amps is not None:
        summary["amplitudes"] = amps.tolist()
    summary |= {"out": args.out, "plot": args.plot}
    if args.json:
        _print_json(summary)
    else:
        design_txt = ", ".join(f"{k} = {v:.4g}" for k, v in summary["design"].items())
        print(f"best: {design_txt}; E_NES = {res.e_nes:.4f}"
              + ("" if amps is None else f", robust objective = {res.objective:.4f}"))
        print(f"{res.n_simulations} simulations (with gradients) in {res.wall_seconds:.1f} s")
        for what in ("out", "plot"):
            if summary[what]:
                print(f"wrote {summary[what]}")
    return 0


def _parse_energy(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(":"))
    except ValueError:
        raise ValueError(f"--energy {text!r}: expected LO:HI, e.g. 1e-6:1e2") from None
    return lo, hi


def _cmd_fep(args) -> int:
    from nesjax import fep

    try:
        modes = [int(m) for m in args.modes.split(",") if m.strip()]
    except ValueError:
        raise ValueError(f"--modes {args.modes!r}: expected comma-separated integers, e.g. 1,2,3,4") from None
    if not modes:
        raise ValueError("--modes: give at least one mode")
    energy = _parse_energy(args.energy)
    params = _model_from(args)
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
        "params" if isinstance(params, Params) else "system": _describe(params),
        "out": args.out, "plot": args.plot}  # fmt: skip
    if args.json:
        _print_json(summary)
    else:
        for b in summary["branches"]:
            print(f"mode {b['mode']}: {b['points']} points from omega {b['frequency'][0]:.4f} (linear "
                  f"{b['linear_frequency']:.4f}) to {b['frequency'][-1]:.4f} at E = {b['energy'][-1]:.3g}; "
                  f"{sum(not s for s in b['stable'])} unstable; {b['stop_reason']}")
        for what in ("out", "plot"):
            if summary[what]:
                print(f"wrote {summary[what]}")
    return 0


def _parse_range(flag: str, text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(":"))
    except ValueError:
        raise ValueError(f"{flag} {text!r}: expected LO:HI, e.g. 5:30") from None
    return lo, hi


def _forced_system(args, omega0: float):
    """The system ``frc`` follows: a ``--system`` file with its own harmonic load as it
    is; otherwise its structure and absorbers (or the paper's beam and NES) with one
    ``Harmonic`` of ``--amplitude`` at ``--at`` (defaults: the file's load, else 1 at
    the structure's first point)."""
    from nesjax import frc
    from nesjax.physics import Harmonic, System

    base = as_system(_model_from(args), args.n_modes)
    own = [ld for ld in base.loads if isinstance(ld, Harmonic)]  # the paper's shocks are not
    if len(own) > 1:
        frc.check_forced(base)  # the library's message: exactly one Harmonic load
    if len(own) == 1 and args.amplitude is None and args.at is None:
        return base  # the file's own harmonic load
    at = args.at if args.at is not None else (own[0].at if own else base.structure.point_names[0])
    try:
        at = float(at)
    except (TypeError, ValueError):
        pass
    base.structure.check_point(at, "--at")
    amplitude = args.amplitude if args.amplitude is not None else (float(own[0].amplitude) if own else 1.0)
    return System(structure=base.structure, nes=base.nes, springs=base.springs,
                  loads=[Harmonic(amplitude=amplitude, omega=omega0, at=at)])  # fmt: skip


def _harmonics_flag(text: str):
    """``--harmonics``: "auto" or a count (checked by the library)."""
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"--harmonics must be a count or 'auto', got {text!r}") from None


def _cmd_frc(args) -> int:
    from nesjax import frc
    from nesjax.physics import check_range

    omega = _parse_range("--omega", args.omega)
    check_range("omega", omega)
    if args.sweep is not None and args.sweep < 2:
        raise ValueError(f"--sweep must be >= 2 frequencies, got {args.sweep}")
    system = _forced_system(args, omega[0])
    frc.check_forced(system)
    names = frc.output_names(system)
    if args.output is not None and args.output not in names:
        raise ValueError(f"--output must be one of {', '.join(names)}; got {args.output!r}")
    harmonics = _harmonics_flag(args.harmonics)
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
        _print_json(summary)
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


def _cmd_reproduce(args) -> int:
    from nesjax.reproduce import run

    only = None if args.only is None else [n.strip() for n in args.only.split(",") if n.strip()]
    done = run(args.out, quick=not args.full, only=only, progress=not args.quiet, **_cluster_options(args))
    if True:  # results are printed even with --quiet (it silences progress only)
        print(f"{len(done)} artefacts in {sum(a.seconds for a in done):.0f} s; report: "
              f"{pathlib.Path(args.out) / 'report.md'}")
    return 0


def _modes_parser(sub) -> None:
    """The ``modes`` command's flags."""
    p = sub.add_parser("modes", help="natural frequencies and mode shapes (paper Table 1, 2, Fig. 3)",
                       description="Natural frequencies of the beam on its springs (Table 1), or with "
                                   "the linearised NES (--with-nes, Table 2); --plot draws Fig. 3.")
    _add_param_flags(p)
    _add_system_flag(p)
    p.add_argument("--n-modes", type=int, default=7, help="number of elastic modes N (default 7)")
    p.add_argument("--with-nes", action="store_true", help="damped frequencies with the linearised NES")
    p.add_argument("--json", action="store_true", help='print {"omega": [...], "params": {...}}')
    p.add_argument("--plot", metavar="FILE", help="draw the first six mode shapes to a PNG/PDF")
    p.set_defaults(func=_cmd_modes)


def _simulate_parser(sub) -> None:
    """The ``simulate`` command's flags."""
    p = sub.add_parser("simulate", help="one shock response: E_NES, energies, D(t) (Fig. 6)",
                       description="Integrate the beam-NES system under the half-sine shocks, or any system "
                                   "(--system FILE) under its loads.")
    _add_param_flags(p)
    _add_system_flag(p)
    _add_run_flags(p)
    p.add_argument("--dt", type=float, default=None, help="fixed step instead of adaptive")
    p.add_argument("--scheme", choices=["yoshida4", "newmark"], default="yoshida4",
                   help="yoshida4: 4th-order composition of trapezoidal steps (default); newmark: plain "
                        "average-acceleration (trapezoidal) steps, 2nd order")
    p.add_argument("--cubic", choices=["discrete_gradient", "textbook"], default="discrete_gradient",
                   help="discrete_gradient: the cubic force averaged so that the energy balance closes to "
                        "round-off (default); textbook: the force at the step's ends, balance O(dt^2)")
    p.add_argument("--no-estimate", dest="estimate", action="store_false",
                   help="one run: no error estimate (a coarser companion, ~60%% of a run) and no refinement")
    p.add_argument("--accuracy", type=float, default=1e-3,
                   help="refine, then flag the result (status 16, exit 1), when twice its error estimate exceeds this "
                        "(default 1e-3)")
    p.add_argument("--n-samples", type=int, default=20001, help="time-series samples for --plot/--save")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--plot", metavar="FILE", help="draw paper Fig. 6 (response with/without NES, D(t))")
    p.add_argument("--save", metavar="FILE", help="write the time series (.nc NetCDF, .npz, or .csv: a row per sample)")
    p.set_defaults(func=_cmd_simulate)


def _analyze_parser(sub) -> None:
    """The ``analyze`` command's flags."""
    p = sub.add_parser("analyze", help="wavelet, masked EMD and Hilbert analysis (Fig. 7-9)",
                       description="Time-frequency analysis of a shock response: band-split Morlet "
                                   "WT, masked EMD (paper Table 3 masks by default) and instantaneous "
                                   "frequencies. Defaults: the paper's Fig. 6 case.")
    _add_system_flag(p)
    _add_param_flags(p)
    p.add_argument("--t-end", type=float, default=20.0, help="final time (default 20)")
    p.add_argument("--n-samples", type=int, default=20001, help="uniform samples (default 20001)")
    p.add_argument("--signal", choices=["relative", "edge", "nes"], default="relative",
                   help="signal for the WT of Fig. 7 (default: w(xs) - w_s; edge: the beam at x = -1/2, or a "
                        "system's first point)")  # fmt: skip
    p.add_argument("--masks", default=None, metavar="X:V,...",
                   help="masking signals x_m:v_m per IMF for both EMDs, or 'auto' (default: Table 3)")
    p.add_argument("--plot-dir", metavar="DIR", help="write Fig. 7, 8, 9 as PNG files here")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.set_defaults(func=_cmd_analyze)


def _map_parser(sub) -> None:
    """The ``map`` command's flags."""
    p = sub.add_parser("map", help="E_NES over a parameter grid (Fig. 4, 5), vectorised and resumable",
                       description="Efficiency map: E_NES on the grid of the --axis values (any "
                                   "parameter name, or k, c, A, T), every point with an error "
                                   "estimate; flagged points are marked in the plot. Example (Fig. 4): "
                                   "nesjax map --axis alpha=50:2000:64:log --axis xs=-0.5:0.5:41 "
                                   "--plot fig4.png")
    _add_param_flags(p)
    _add_system_flag(p)
    p.add_argument("--axis", action="append", metavar="NAME=LO:HI:N[:log]",
                   help="a grid axis (repeat for a 2-D map); or NAME=V1,V2,...")
    p.add_argument("--rule", choices=["fig5"], default=None,
                   help="fig5: k1 = k2 = k, A = 0.5 k, T = 0.1 2 pi / omega_1(k) per point")
    _add_run_flags(p)
    p.add_argument("--accuracy", type=float, default=1e-3,
                   help="flag points whose E_NES error estimate exceeds this (default 1e-3)")
    from nesjax.maps.api import DEFAULT_CHUNK

    p.add_argument("--chunk-size", type=int, default=DEFAULT_CHUNK,
                   help=f"points per device per compiled call: one lockstep group (default {DEFAULT_CHUNK}, as "
                        "nesjax.efficiency_map)")  # fmt: skip
    p.add_argument("--store", metavar="DIR", help="keep finished chunks here; rerun to resume")
    _add_cluster_flags(p, "the map's chunks")
    p.add_argument("--out", metavar="FILE", help="write the map (.nc NetCDF, .zarr, or .csv: a row per point)")
    p.add_argument("--plot", metavar="FILE", help="contour plot (paper Fig. 4/5 style)")
    p.add_argument("--mat", metavar="FILE", help="MATLAB export (.mat)")
    p.add_argument("--json", action="store_true", help="print a summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar (results are still printed)")
    p.set_defaults(func=_cmd_map)


def _optimize_parser(sub) -> None:
    """The ``optimize`` command's flags."""
    p = sub.add_parser("optimize", help="gradient-based NES design (optax, multi-start, bounds)",
                       description="Maximise E_NES over the NES design from several starts with exact "
                                   "forward-mode gradients. Example: nesjax optimize --design alpha,xs "
                                   "--bounds alpha=50:2000 --plot opt.png")
    _add_param_flags(p)
    _add_system_flag(p)
    p.add_argument("--design", default=None,
                   help="names to optimise (default ms,alpha,cs,xs; with --system: nes[0].mass, nes[0].alpha, "
                        "nes[0].damping and, for a numeric position, nes[0].at)")
    p.add_argument("--bounds", action="append", metavar="NAME=LO:HI",
                   help="bounds (repeat or comma-separate); defaults ms 0.01:0.1, alpha 10:1e4, cs 0.01:1, xs -0.5:0.5")
    p.add_argument("--starts", type=int, default=8, help="quasi-random starts, run together (default 8)")
    p.add_argument("--steps", type=int, default=24, help="gradient steps per start (default 24)")
    p.add_argument("--seed", type=int, default=0, help="seed of the start points (default 0)")
    p.add_argument("--robust", metavar="A_MIN:A_MAX:N", help="maximise the mean E_NES over N shock amplitudes")
    p.add_argument("--softmin", type=float, default=None, metavar="TAU",
                   help="with --robust: a soft minimum over the amplitudes instead of the mean")
    _add_run_flags(p)
    p.add_argument("--out", metavar="FILE", help="write the history (.nc, or .csv: a row per iteration and start)")
    p.add_argument("--checkpoint", metavar="FILE", help="save after every iteration (.npz); rerun to resume")
    p.add_argument("--plot", metavar="FILE", help="paths over the (alpha, xs) map and E_NES per iteration")
    p.add_argument("--map-grid", default="24:17", metavar="NA:NX",
                   help="resolution of the background map of --plot (default 24:17)")
    p.add_argument("--json", action="store_true", help="print the optimum and the history as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar (results are still printed)")
    p.set_defaults(func=_cmd_optimize)


def _fep_parser(sub) -> None:
    """The ``fep`` command's flags."""
    p = sub.add_parser("fep", help="frequency-energy plot: nonlinear normal modes by shooting and continuation",
                       description="Backbones of the conservative system (dampers and loads removed): periodic "
                                   "orbits continued from each linear mode, with their Floquet stability; "
                                   "--overlay draws the wavelet ridge of the damped shock response on top. "
                                   "Example: nesjax fep --modes 1,2,3,4 --energy 1e-6:1e2 --plot fep.png")
    _add_param_flags(p)
    _add_system_flag(p)
    p.add_argument("--modes", default="1,2,3,4", help="linear modes to continue (default 1,2,3,4)")
    p.add_argument("--energy", default="1e-6:1e2", metavar="LO:HI", help="energy range (default 1e-6:1e2)")
    p.add_argument("--n-points", type=int, default=60, help="about how many points per branch (default 60)")
    p.add_argument("--n-modes", type=int, default=7, help="number of elastic modes N (default 7)")
    p.add_argument("--overlay", action="store_true", help="draw the WT ridge of the damped response on the plot")
    p.add_argument("--t-end", type=float, default=20.0, help="duration of the damped run of --overlay (default 20)")
    p.add_argument("--plot", metavar="FILE", help="the frequency-energy plot (PNG/PDF/SVG)")
    p.add_argument("--out", metavar="FILE", help="the branches (.nc, or .csv: a row per point)")
    p.add_argument("--json", action="store_true", help="print the branches as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress lines (results are still printed)")
    p.set_defaults(func=_cmd_fep)


def _frc_parser(sub) -> None:
    """The ``frc`` command's flags."""
    p = sub.add_parser("frc", help="frequency-response curve: periodic orbits under a harmonic force, with "
                                   "stability, folds and Neimark-Sacker points",
                       description="The paper's beam with its NES (or the model the flags give) under a harmonic "
                                   "force at --at: periodic orbits by shooting (or --method hb: harmonic balance), "
                                   "continued in omega through folds, "
                                   "with Floquet stability and events; --sweep adds up and down sweeps. "
                                   "Example: nesjax frc --omega 5:12 --amplitude 1 --plot frc.png --out frc.nc")
    _add_param_flags(p)
    _add_system_flag(p)
    p.add_argument("--omega", required=True, metavar="LO:HI", help="forcing frequency range (angular)")
    _add_force_flags(p)
    p.add_argument("--n-points", type=int, default=100, help="about how many points (default 100)")
    p.add_argument("--method", choices=("shooting", "hb"), default="shooting",
                   help="periodic orbits by shooting (default) or harmonic balance")
    p.add_argument("--harmonics", default="auto", metavar="H",
                   help="harmonic balance: the number of harmonics, or auto (default: raised until the amplitude "
                        "changes by less than 1e-6)")
    p.add_argument("--n-modes", type=int, default=7, help="number of elastic modes N (default 7)")
    p.add_argument("--output", default=None, help="the output plotted and summarised (default: the first point)")
    p.add_argument("--sweep", type=int, default=None, metavar="N", help="also sweep N frequencies up and down")
    p.add_argument("--plot", metavar="FILE", help="the FRC plot (PNG/PDF/SVG)")
    p.add_argument("--out", metavar="FILE", help="the curve (.nc, or .csv: a row per point)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=_cmd_frc)


def _peak_map_parser(sub) -> None:
    """The ``peak-map`` command's flags."""
    p = sub.add_parser("peak-map", help="peak forced-response amplitude over a band, on a parameter grid "
                                        "(harmonic balance, vectorised, resumable)",
                       description="For every point of the --axis grid, the largest amplitude along the "
                                   "periodic branch over --omega (harmonic balance with --harmonics, through "
                                   "folds) and its frequency. Example: nesjax peak-map --system nltva.json "
                                   "--omega 0.8:1.4 --axis nes[0].alpha=0.001:0.02:32:log "
                                   "--axis nes[0].damping=0.004:0.04:32:log --plot peak.png")  # fmt: skip
    _add_param_flags(p)
    _add_system_flag(p)
    p.add_argument("--omega", required=True, metavar="LO:HI", help="forcing frequency band (angular)")
    p.add_argument("--axis", action="append", metavar="NAME=LO:HI:N[:log]",
                   help="a grid axis: a leaf path or paper name, LO:HI:N (add :log for geometric) or V1,V2,...")
    _add_force_flags(p)
    p.add_argument("--harmonics", type=int, default=5, metavar="H", help="harmonics of every point (default 5)")
    p.add_argument("--n-points", type=int, default=100, help="resolution along each branch (default 100)")
    p.add_argument("--n-tol", type=float, default=1e-4,
                   help="truncation estimate above which a point is flagged (default 1e-4)")
    p.add_argument("--n-modes", type=int, default=7, help="number of elastic modes N (default 7)")
    p.add_argument("--output", default=None, help="the output plotted and summarised (default: the first point)")
    p.add_argument("--store", metavar="DIR", help="keep finished chunks here; rerun to resume")
    p.add_argument("--plot", metavar="FILE", help="the map (PNG/PDF/SVG)")
    p.add_argument("--out", metavar="FILE", help="the map (.nc, or .csv: a row per point and output)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_peak_map)


def _cmd_peak_map(args) -> int:
    from nesjax import frc
    from nesjax.physics import check_range

    omega = check_range("omega", _parse_range("--omega", args.omega))
    axes = _axes_from(args)
    system = _forced_system(args, omega[0])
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
        _print_json(summary)
    else:
        print(f"{summary['n_points']} points, peak amplitude at {name} in [{summary['peak_min']:.5g}, "
              f"{summary['peak_max']:.5g}], lowest at " + ", ".join(f"{d} = {v:.4g}" for d, v in summary["best"].items()))
        print(f"{summary['n_flagged']} flagged (see status)")
        for what in ("out", "plot"):
            if summary[what]:
                print(f"wrote {summary[what]}")
    return 0


def _reproduce_parser(sub) -> None:
    """The ``reproduce`` command's flags."""
    p = sub.add_parser("reproduce", help="regenerate the paper's tables and figures, and our designs, with a report",
                       description="Run every artefact (Tables 1-2, Fig. 3-9, optimised designs) into --out "
                                   "and write report.md comparing the paper's numbers with ours.")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="reduced map resolution (default; a few minutes)")
    mode.add_argument("--full", action="store_true", help="the paper's resolution (64 x 41 maps)")
    p.add_argument("--out", default="nesjax-reproduce", help="output folder (default nesjax-reproduce)")
    from nesjax.reproduce import ARTEFACTS

    p.add_argument("--only", metavar="NAMES", help=f"comma-separated subset of: {','.join(ARTEFACTS)}")
    _add_cluster_flags(p, "the maps and the optimisations' starts")
    p.add_argument("--quiet", action="store_true", help="no progress display (the summary is still printed)")
    p.set_defaults(func=_cmd_reproduce)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="nesjax", description=__doc__.split("\n")[0])
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser, metavar="COMMAND")

    _modes_parser(sub)
    _simulate_parser(sub)
    _analyze_parser(sub)
    _map_parser(sub)
    _optimize_parser(sub)
    _fep_parser(sub)
    _frc_parser(sub)
    _peak_map_parser(sub)
    _reproduce_parser(sub)
    return parser


def _version() -> str:
    from nesjax.version import __version__

    return f"nesjax {__version__}"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _configure()
    import warnings

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"nesjax {args.command}: warning: {message}", file=sys.stderr)

    try:
        _prepare_outputs(args)
        with warnings.catch_warnings():
            warnings.showwarning = show
            return args.func(args)
    except (ValueError, TypeError, OSError, TimeoutError) as exc:  # bad input, a file, a cluster that fails
        print(f"nesjax {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except ImportError as exc:
        if "nesjax[dask]" not in str(exc):
            raise
        print(f"nesjax {args.command}: error: {exc}", file=sys.stderr)
        return 2


PLOT_FORMATS = (".png", ".pdf", ".svg", ".eps", ".jpg", ".jpeg")
# Per command, its output options and the formats each takes (None: a directory).
OUTPUTS: dict[str, dict[str, tuple[str, ...] | None]] = {
    "modes": {"plot": PLOT_FORMATS},
    "simulate": {"plot": PLOT_FORMATS, "save": (".nc", ".npz", ".csv")},
    "analyze": {"plot_dir": None},
    "map": {"plot": PLOT_FORMATS, "out": (".nc", ".zarr", ".csv"), "mat": (".mat",), "store": None},
    "optimize": {"plot": PLOT_FORMATS, "out": (".nc", ".csv"), "checkpoint": (".npz",)},
    "fep": {"plot": PLOT_FORMATS, "out": (".nc", ".csv")},
    "frc": {"plot": PLOT_FORMATS, "out": (".nc", ".csv")},
    "peak-map": {"plot": PLOT_FORMATS, "out": (".nc", ".csv"), "store": None},
    "reproduce": {"out": None},
}


def _prepare_outputs(args) -> None:
    """Every output path is checked (format, writable place) before any work, and its
    folder made: a bad path is an error now, not after the computation."""
    for name, formats in OUTPUTS.get(args.command, {}).items():
        path = getattr(args, name, None)
        if path is None:
            continue
        flag = "--" + name.replace("_", "-")
        path = checks.output_path(flag, path, formats, directory=formats is None)
        folder = path if formats is None else path.parent
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise PermissionError(f"{flag}: cannot make the folder {str(folder)!r} ({e.strerror})") from None


if __name__ == "__main__":
    sys.exit(main())
