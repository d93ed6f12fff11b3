"""The ``optimize`` command."""

from __future__ import annotations

import numpy as np

from nesjax.cli.common import (
    add_output_flags,
    add_param_flags,
    add_run_flags,
    add_system_flag,
    model_from,
    print_json,
)
from nesjax.params import PARAM_NAMES, Params, as_system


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


def cmd_optimize(args) -> int:
    from nesjax.design import optimize, system_design

    params = model_from(args)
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
        print_json(summary)
    else:
        design_txt = ", ".join(f"{k} = {v:.4g}" for k, v in summary["design"].items())
        print(f"best: {design_txt}; E_NES = {res.e_nes:.4f}"
              + ("" if amps is None else f", robust objective = {res.objective:.4f}"))
        print(f"{res.n_simulations} simulations (with gradients) in {res.wall_seconds:.1f} s")
        for what in ("out", "plot"):
            if summary[what]:
                print(f"wrote {summary[what]}")
    return 0


def optimize_parser(sub) -> None:
    """The ``optimize`` command's flags."""
    p = sub.add_parser("optimize", help="gradient-based NES design (optax, multi-start, bounds)",
                       description="Maximise E_NES over the NES design from several starts with exact "
                                   "forward-mode gradients. Example: nesjax optimize --design alpha,xs "
                                   "--bounds alpha=50:2000 --plot opt.png")
    add_param_flags(p)
    add_system_flag(p)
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
    add_run_flags(p)
    p.add_argument("--checkpoint", metavar="FILE", help="save after every iteration (.npz); rerun to resume")
    p.add_argument("--map-grid", default="24:17", metavar="NA:NX",
                   help="resolution of the background map of --plot (default 24:17)")
    add_output_flags(p, out="write the history (.nc, or .csv: a row per iteration and start)",
                     plot="paths over the (alpha, xs) map and E_NES per iteration",
                     json="print the optimum and the history as JSON",
                     quiet="no progress bar (results are still printed)")  # fmt: skip
    p.set_defaults(func=cmd_optimize)
