"""The commands that run one design: ``modes``, ``simulate``, ``analyze``, ``reproduce``."""

from __future__ import annotations

import pathlib
import sys

import numpy as np

from nesjax.cli.common import (
    add_cluster_flags,
    add_modes_flag,
    add_output_flags,
    add_param_flags,
    add_run_flags,
    add_system_flag,
    cluster_options,
    describe,
    model_from,
    print_json,
    without_nes,
)
from nesjax.params import Params


def cmd_modes(args) -> int:
    from nesjax.linear import mode_shapes, natural_frequencies

    params = model_from(args)
    paper = isinstance(params, Params)
    omega = np.asarray(natural_frequencies(params, n_modes=args.n_modes, with_nes=args.with_nes))
    if args.plot:
        from nesjax.plots import plot_mode_shapes

        n_dof = args.n_modes + 2 if paper else params.structure.n_dof
        w, x, shapes = mode_shapes(params, n_modes=args.n_modes, n_shapes=min(6, n_dof))
        plot_mode_shapes(w, x, shapes, args.plot)
    if args.json:
        print_json({"omega": omega.tolist(), "params" if paper else "system": describe(params),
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


def cmd_simulate(args) -> int:
    from nesjax.simulate import simulate

    params = model_from(args)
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
    summary["params" if isinstance(params, Params) else "system"] = describe(params)
    if args.plot:
        from nesjax.plots import plot_response

        bare = simulate(without_nes(params), estimate=False, **opts)
        label = (f"alpha {params.to_floats()['alpha']:g}, xs {params.to_floats()['xs']:g}, "
                 if isinstance(params, Params) else f"{type(params.structure).__name__}, ")  # fmt: skip
        plot_response(sol.samples, bare.samples, args.plot, title=f"{label}E_NES = {float(sol.e_nes):.3f}")
    if args.save:
        from nesjax.io import save_samples

        save_samples(sol, params, args.save)
    summary |= {"plot": args.plot, "save": args.save}
    if args.json:
        print_json(summary)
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


def cmd_analyze(args) -> int:
    from nesjax import analysis
    from nesjax.linear import natural_frequencies
    from nesjax.simulate import simulate

    params = model_from(args)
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
        "params" if paper else "system": describe(params),
    }
    if args.json:
        print_json(summary)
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


def cmd_reproduce(args) -> int:
    from nesjax.reproduce import run

    only = None if args.only is None else [n.strip() for n in args.only.split(",") if n.strip()]
    done = run(args.out, quick=not args.full, only=only, progress=not args.quiet, **cluster_options(args))
    if True:  # results are printed even with --quiet (it silences progress only)
        print(f"{len(done)} artefacts in {sum(a.seconds for a in done):.0f} s; report: "
              f"{pathlib.Path(args.out) / 'report.md'}")
    return 0


def modes_parser(sub) -> None:
    """The ``modes`` command's flags."""
    p = sub.add_parser("modes", help="natural frequencies and mode shapes (paper Table 1, 2, Fig. 3)",
                       description="Natural frequencies of the beam on its springs (Table 1), or with "
                                   "the linearised NES (--with-nes, Table 2); --plot draws Fig. 3.")
    add_param_flags(p)
    add_system_flag(p)
    add_modes_flag(p)
    p.add_argument("--with-nes", action="store_true", help="damped frequencies with the linearised NES")
    add_output_flags(p, plot="draw the first six mode shapes to a PNG/PDF", json='print {"omega": [...], "params": {...}}')
    p.set_defaults(func=cmd_modes)


def simulate_parser(sub) -> None:
    """The ``simulate`` command's flags."""
    p = sub.add_parser("simulate", help="one shock response: E_NES, energies, D(t) (Fig. 6)",
                       description="Integrate the beam-NES system under the half-sine shocks, or any system "
                                   "(--system FILE) under its loads.")
    add_param_flags(p)
    add_system_flag(p)
    add_run_flags(p)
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
    add_output_flags(p, save="write the time series (.nc NetCDF, .npz, or .csv: a row per sample)",
                     plot="draw paper Fig. 6 (response with/without NES, D(t))", json="print the results as JSON")
    p.set_defaults(func=cmd_simulate)


def analyze_parser(sub) -> None:
    """The ``analyze`` command's flags."""
    p = sub.add_parser("analyze", help="wavelet, masked EMD and Hilbert analysis (Fig. 7-9)",
                       description="Time-frequency analysis of a shock response: band-split Morlet "
                                   "WT, masked EMD (paper Table 3 masks by default) and instantaneous "
                                   "frequencies. Defaults: the paper's Fig. 6 case.")
    add_system_flag(p)
    add_param_flags(p)
    p.add_argument("--t-end", type=float, default=20.0, help="final time (default 20)")
    p.add_argument("--n-samples", type=int, default=20001, help="uniform samples (default 20001)")
    p.add_argument("--signal", choices=["relative", "edge", "nes"], default="relative",
                   help="signal for the WT of Fig. 7 (default: w(xs) - w_s; edge: the beam at x = -1/2, or a "
                        "system's first point)")  # fmt: skip
    p.add_argument("--masks", default=None, metavar="X:V,...",
                   help="masking signals x_m:v_m per IMF for both EMDs, or 'auto' (default: Table 3)")
    p.add_argument("--plot-dir", metavar="DIR", help="write Fig. 7, 8, 9 as PNG files here")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.set_defaults(func=cmd_analyze)


def reproduce_parser(sub) -> None:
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
    add_cluster_flags(p, "the maps and the optimisations' starts")
    p.add_argument("--quiet", action="store_true", help="no progress display (the summary is still printed)")
    p.set_defaults(func=cmd_reproduce)
