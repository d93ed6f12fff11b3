"""Regenerate every table and figure of the paper, plus the optimised NES designs.

Each artefact is a function ``(ctx) -> Artefact`` that writes its figures (PNG) and
data (CSV, NetCDF, JSON) to ``ctx.out`` and returns rows comparing the paper's
numbers (or statements) with ours, every one of ours computed by the run. ``run``
executes a selection, and writes ``report.md`` (rewritten after each artefact, so an
interrupted run keeps what it finished). The scripts in ``experiments/`` call one
artefact each; ``nesjax reproduce`` calls them all.

``quick`` lowers the map resolutions, the optimiser's budget and the FEP's points so
that everything runs in a few minutes on two cores; ``full`` uses the paper's
resolution.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import pathlib
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from nesjax.atomic import atomic_write_text
from nesjax.cluster import client_for
from nesjax.engine import DEFAULT_RTOL
from nesjax.params import Params

# The paper's values (Tables 1 and 2), to compare with.
PAPER_TABLE1 = [8.74, 25.20, 42.12, 72.01, 126.16, 202.98]
PAPER_TABLE2 = {-0.5: [8.73, 25.20, 42.15, 71.99, 126.17], -0.3: [8.71, 25.20, 42.17, 72.01, 126.18],
                0.0: [8.67, 25.20, 42.18, 72.01, 126.18]}  # fmt: skip


@dataclasses.dataclass
class Context:
    """Where and how to run: output folder, resolution, results shared between artefacts."""

    out: pathlib.Path
    quick: bool = True
    client: Any = None  # a Dask client for the maps and the optimisations' starts (nesjax.cluster)
    progress: bool = False
    shared: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class Artefact:
    """One table or figure: files written, comparison rows (quantity, paper, ours,
    comment) and notes."""

    name: str
    title: str
    files: list[str]
    rows: list[tuple[str, str, str, str]]
    notes: list[str] = dataclasses.field(default_factory=list)
    seconds: float = 0.0


def _write_csv(path: pathlib.Path, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(header)
    w.writerows(rows)
    atomic_write_text(path, buf.getvalue())


def _write_json(path: pathlib.Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2))


def _verdict(ok: bool) -> str:
    return "reproduced" if ok else "NOT reproduced"


def _agree(paper: float, ours: float, decimals: int = 2) -> str:
    d = round(ours, decimals) - paper
    return "agrees (2 decimals)" if abs(d) < 0.5 * 10**-decimals else f"differs by {d:+.2f}"


# -- Tables 1, 2 and Fig. 3 -----------------------------------------------------------


def table1(ctx: Context) -> Artefact:
    from nesjax.linear import natural_frequencies

    w7 = np.asarray(natural_frequencies(Params(), n_modes=7))[:6]
    w28 = np.asarray(natural_frequencies(Params(), n_modes=28))[:6]
    _write_csv(ctx.out / "table1.csv", ["mode", "paper", "nesjax_N7", "nesjax_N28"],
               [[j + 1, PAPER_TABLE1[j], w7[j], w28[j]] for j in range(6)])  # fmt: skip
    rows = []
    for j in range(6):
        comment = _agree(PAPER_TABLE1[j], w7[j])
        if "differs" in comment:
            comment += f" (N = 7 gives {w7[j]:.4f}, at the rounding edge; converged N = 28: {w28[j]:.4f})"
        rows.append((f"omega_{j + 1}", f"{PAPER_TABLE1[j]:.2f}", f"{w7[j]:.2f}", comment))
    return Artefact("table1", "Table 1: natural frequencies without NES (N = 7)", ["table1.csv"], rows)


def table2(ctx: Context) -> Artefact:
    from nesjax.linear import natural_frequencies

    rows, data = [], []
    w1 = np.asarray(natural_frequencies(Params(), n_modes=7))
    for xs, paper in PAPER_TABLE2.items():
        w = np.asarray(natural_frequencies(Params().replace(xs=xs), n_modes=7, with_nes=True))[:5]
        data += [[xs, j + 1, paper[j], w[j]] for j in range(5)]
        for j in range(5):
            comment = _agree(paper[j], w[j])
            if "differs" in comment:  # where: in the shift the NES causes from Table 1
                comment += f"; shift from Table 1: paper {paper[j] - PAPER_TABLE1[j]:+.2f}, ours {w[j] - w1[j]:+.3f}"
            rows.append((f"xs = {xs:g}, mode {j + 1}", f"{paper[j]:.2f}", f"{w[j]:.2f}", comment))
    _write_csv(ctx.out / "table2.csv", ["xs", "mode", "paper", "nesjax"], data)
    shift = {xs: float(PAPER_TABLE1[0] - np.asarray(natural_frequencies(Params().replace(xs=xs), with_nes=True))[0])
             for xs in PAPER_TABLE2}  # fmt: skip
    notes = ["First-mode shift from Table 1 by the NES: " + ", ".join(f"xs {k:g}: {v:.3f}" for k, v in shift.items())
             + " (paper: largest at the midpoint)."]  # fmt: skip
    at = max(shift, key=shift.get)
    rows.append(("largest first-mode shift at", "x_s = 0", f"x_s = {at:g}", _verdict(at == 0.0)))
    return Artefact("table2", "Table 2: damped natural frequencies with the NES (cs 0.1, ms 0.04)", ["table2.csv"],
                    rows, notes)  # fmt: skip


def fig3(ctx: Context) -> Artefact:
    from nesjax.linear import mode_shapes
    from nesjax.plots import plot_mode_shapes

    w, x, shapes = mode_shapes(Params(), n_modes=7, n_shapes=6)
    w, x, shapes = np.asarray(w), np.asarray(x), np.asarray(shapes)
    plot_mode_shapes(w, x, shapes, ctx.out / "fig3_modes.png")
    _write_csv(ctx.out / "fig3_modes.csv", ["x"] + [f"mode{j + 1}" for j in range(6)],
               np.column_stack([x, shapes.T]).tolist())  # fmt: skip
    # "the first and third modes have similar shapes except that the first includes the
    # translational rigid-body motion": compare them with their means removed.
    m1, m3 = shapes[0] - shapes[0].mean(), shapes[2] - shapes[2].mean()
    corr = abs(float(m1 @ m3 / np.linalg.norm(m1) / np.linalg.norm(m3)))  # its absolute value
    mean_ratio = abs(shapes[0].mean()) / np.max(np.abs(shapes[0]))
    rows = [("modes 1 and 3 alike but for translation", "similar shapes", f"correlation {corr:.3f} (absolute value) after removing "
             f"the mean; mode 1 mean / max {mean_ratio:.2f}", "")]  # fmt: skip
    return Artefact("fig3", "Fig. 3: first six linear mode shapes", ["fig3_modes.png", "fig3_modes.csv"], rows)


# -- Fig. 4 and Fig. 5: efficiency maps ------------------------------------------------


def _map(ctx: Context, name: str, axes: dict, rule=None):
    from nesjax.maps import efficiency_map, save_map

    rtol = DEFAULT_RTOL if ctx.quick else 3e-4
    ds = efficiency_map(Params(), axes, rule=rule, rtol=rtol, client=ctx.client, progress=ctx.progress,
                        store=ctx.out / f".{name}_store")  # fmt: skip
    save_map(ds, ctx.out / f"{name}_map.nc")
    return ds


def fig4(ctx: Context) -> Artefact:
    from nesjax.plots import plot_map

    na, nx = (24, 17) if ctx.quick else (64, 41)
    axes = {"alpha": np.geomspace(50, 2000, na), "xs": np.linspace(-0.5, 0.5, nx)}
    ds = _map(ctx, "fig4", axes)
    ctx.shared["fig4_ds"] = ds  # the background of the design artefact's paths
    plot_map(ds, ctx.out / "fig4_map.png", title=f"Fig. 4: E_NES over alpha and x_s ({na} x {nx})")
    e = ds["e_nes"].values
    alpha, xs = axes["alpha"], axes["xs"]
    mid = np.argmin(np.abs(xs))
    edges = np.abs(xs) >= 0.45
    between = (np.abs(xs) >= 0.2) & (np.abs(xs) <= 0.3)
    hi_alpha = alpha >= 500
    ia, ix = np.unravel_index(np.nanargmax(e), e.shape)
    spread = lambda sel: float(np.ptp(e[:, sel].reshape(e.shape[0], -1).mean(axis=1)))  # noqa: E731
    rows = [
        ("E_NES at the midpoint, alpha >= 500", "> 0.60", f"{e[hi_alpha, mid].min():.3f} to {e[hi_alpha, mid].max():.3f}",
         _verdict(e[hi_alpha, mid].min() > 0.6)),
        ("efficiency high near midpoint and edges", "yes", f"mean {e[:, edges].mean():.3f} at abs(x_s) >= 0.45, "
         f"{e[:, mid].mean():.3f} at x_s = 0, {e[:, between].mean():.3f} at 0.2 <= abs(x_s) <= 0.3",
         _verdict(min(e[:, edges].mean(), e[:, mid].mean()) > e[:, between].mean())),
        ("sensitivity to alpha lower at the edges", "yes", f"range over alpha {spread(edges):.3f} at the edges, "
         f"{spread(mid):.3f} at the midpoint", _verdict(spread(edges) < spread(mid))),
        ("best point", "(not given)", f"E_NES {e[ia, ix]:.3f} at alpha {alpha[ia]:.0f}, x_s {xs[ix]:.2f}", ""),
    ]  # fmt: skip
    notes = [f"{e.size} points, rtol {ds.attrs['rtol']:g}, {int(ds.attrs['n_flagged'])} flagged (error estimate "
             f"> 1e-3), {ds.attrs['wall_seconds']:.0f} s."]  # fmt: skip
    return Artefact("fig4", "Fig. 4: E_NES over alpha and the attachment point", ["fig4_map.png", "fig4_map.nc"],
                    rows, notes)  # fmt: skip


def fig5(ctx: Context) -> Artefact:
    from nesjax.plots import plot_map

    na, nk = (20, 15) if ctx.quick else (64, 41)
    # k from 1: the paper gives no range, and its trend lives below k ~ 20
    axes = {"alpha": np.geomspace(50, 2000, na), "k": np.geomspace(1, 300, nk)}
    ds = _map(ctx, "fig5", axes, rule="fig5")
    plot_map(ds, ctx.out / "fig5_map.png", title=f"Fig. 5: E_NES over alpha and support stiffness ({na} x {nk})")
    e = ds["e_nes"].values
    k = axes["k"]
    third = nk // 3
    low_k, high_k = e[:, :third], e[:, -third:]
    low_a, high_a = slice(0, na // 3), slice(na - na // 3, na)
    gap_low_a = float(high_k[low_a].mean() - low_k[low_a].mean())
    gap_high_a = float(high_k[high_a].mean() - low_k[high_a].mean())
    rough = float(np.mean(np.abs(np.diff(e, axis=0))))
    mean_k = e.mean(axis=0)
    plateau = float(np.median(mean_k[k >= 30]))
    # the stiffness below which the alpha-mean falls more than 0.05 under its plateau
    below = np.flatnonzero(mean_k < plateau - 0.05)
    k_onset = float(k[below.max()]) if below.size else float("nan")
    rows = [
        ("lower efficiency at low support stiffness", "yes", f"mean {low_k.mean():.3f} (lowest third of k, "
         f"{k[0]:g}-{k[third - 1]:.2g}) vs {high_k.mean():.3f} (highest third, {k[-third]:.0f}-{k[-1]:.0f})",
         _verdict(low_k.mean() < high_k.mean() - 0.02)),
        ("where the drop appears", "(no k range given)", f"below k ~ {k_onset:.0f}: the alpha-mean falls from a "
         f"plateau {plateau:.3f} (k >= 30) to {mean_k[0]:.3f} at k = {k[0]:g}", ""),
        ("more pronounced at low alpha", "yes", f"drop {gap_low_a:.3f} at low alpha vs {gap_high_a:.3f} at high alpha",
         _verdict(gap_low_a > max(gap_high_a, 0.0))),
        ("non-smooth variation", "yes", f"mean |Delta E_NES| between neighbouring alpha {rough:.3f}", ""),
    ]  # fmt: skip
    notes = [f"{e.size} points, rtol {ds.attrs['rtol']:g}, {int(ds.attrs['n_flagged'])} flagged, "
             f"{ds.attrs['wall_seconds']:.0f} s. Rule per point: k1 = k2 = k, A = 0.5 k, T = 0.1 2 pi / omega_1(k). "
             "Over the paper's stiffer range alone (k 20-300) the alpha-means are flat: the trend is a soft-support "
             "effect."]  # fmt: skip
    return Artefact("fig5", "Fig. 5: E_NES over alpha and the support stiffness", ["fig5_map.png", "fig5_map.nc"],
                    rows, notes)  # fmt: skip


# -- Fig. 6-9: the response and its time-frequency analysis ---------------------------


def _response(ctx: Context):
    if "response" not in ctx.shared:
        from nesjax.simulate import simulate

        p = Params()
        sol = simulate(p, n_samples=20001).raise_if_failed()
        bare = simulate(p.replace(alpha=0.0, cs=0.0), n_samples=20001).raise_if_failed()
        ctx.shared["response"] = (sol, bare)
    return ctx.shared["response"]


def fig6(ctx: Context) -> Artefact:
    from nesjax.io import save_samples
    from nesjax.plots import plot_response

    sol, bare = _response(ctx)
    s = sol.samples
    plot_response(s, bare.samples, ctx.out / "fig6_response.png",
                  title=f"alpha 570, x_s -0.5, A 70: E_NES = {float(sol.e_nes):.3f}")  # fmt: skip
    save_samples(sol, Params(), ctx.out / "fig6_response.nc")
    t, D = np.asarray(s.t), np.asarray(s.D)
    w, wb = np.asarray(s.w_attach), np.asarray(bare.samples.w_attach)
    first, around2, second = t < 1.5, (t > 1.5) & (t < 2.5), t > 2.5
    late = t > 5
    rms = lambda v: float(np.sqrt(np.mean(v**2)))  # noqa: E731
    rows = [
        ("early, almost irreversible transfer to the NES", "large D(t) before t = 2", f"max D {100 * D[first].max():.0f} % "
         f"for t < 1.5", _verdict(D[first].max() > 0.5)),
        ("NES energy dissipated or returned near t = 2", "D(t) -> 0", f"min D {100 * D[around2].min():.1f} % for "
         "1.5 < t < 2.5", _verdict(D[around2].min() < 0.05)),
        ("second regime, lower share in the NES", "lower than the first", f"max D {100 * D[second].max():.0f} % for "
         "t > 2.5", _verdict(D[second].max() < D[first].max())),
        ("response mitigated by the NES", "yes (Fig. 6a)", f"rms w(x_s), t > 5: {rms(w[late]):.4f} with NES, "
         f"{rms(wb[late]):.4f} without", _verdict(rms(w[late]) < rms(wb[late]))),
        ("E_NES(t = 20)", "(not given)", f"{float(sol.e_nes):.4f} (limit in [{float(sol.e_nes):.4f}, "
         f"{float(sol.e_nes_upper):.4f}])", ""),
    ]  # fmt: skip
    return Artefact("fig6", "Fig. 6: beam response and the NES's share of the energy D(t)",
                    ["fig6_response.png", "fig6_response.nc"], rows)  # fmt: skip


def _analysis(ctx: Context):
    if "analysis" not in ctx.shared:
        from nesjax import analysis
        from nesjax.linear import natural_frequencies

        sol, _ = _response(ctx)
        omega = np.asarray(natural_frequencies(Params()))
        ctx.shared["analysis"] = analysis.analyze_response(sol.samples, omega)
    return ctx.shared["analysis"]


def fig7(ctx: Context) -> Artefact:
    from nesjax.plots import plot_fig7

    rep = _analysis(ctx)
    plot_fig7(rep, ctx.out / "fig7_wavelet.png")
    wt = rep["wt"]
    ridge = wt.ridge()
    early, late = (wt.t > 0.2) & (wt.t < 2.0), (wt.t > 8) & (wt.t < 16)
    w = PAPER_TABLE1
    r1, r2 = float(np.median(ridge[early])), float(np.median(ridge[late]))
    _write_csv(ctx.out / "fig7_ridge.csv", ["t", "ridge_omega"], np.column_stack([wt.t, ridge]).tolist())
    rows = [
        ("first regime (t < 2): TRC between linear modes 2 and 4", f"{w[1]:.1f} < omega < {w[3]:.1f}",
         f"ridge median {r1:.1f}", "inside" if w[1] < r1 < w[3] else "outside"),
        ("second regime: capture near linear mode 1", f"omega ~ {w[0]:.2f}", f"ridge median {r2:.2f} (8 < t < 16)",
         f"{100 * (r2 / w[0] - 1):+.1f} %"),
    ]  # fmt: skip
    return Artefact("fig7", "Fig. 7: wavelet transform of w(-0.5) - w_s", ["fig7_wavelet.png", "fig7_ridge.csv"], rows)


def fig8(ctx: Context) -> Artefact:
    from nesjax.analysis import TABLE3_BEAM, TABLE3_NES
    from nesjax.plots import plot_fig8

    rep = _analysis(ctx)
    sol, _ = _response(ctx)
    plot_fig8(rep, np.asarray(sol.samples.t), ctx.out / "fig8_imfs.png")
    io = rep["orthogonality_index"]
    hb, hn = rep["hilbert_beam"], rep["hilbert_nes"]
    _write_json(ctx.out / "fig8_imfs.json", {
        "masks_beam": TABLE3_BEAM, "masks_nes": TABLE3_NES, "orthogonality_index": io,
        "residual_energy": rep["residual_energy"],
        "mean_frequency_beam": np.asarray(hb.mean_frequency).tolist(),
        "mean_frequency_nes": np.asarray(hn.mean_frequency).tolist()})  # fmt: skip
    rows = [
        ("masking signals", "Table 3", "Table 3 (same x_m, v_m)", ""),
        ("IMFs sufficiently orthogonal", "yes (IO not given)", f"IO beam {io['beam']:.3f}, NES {io['nes']:.3f}", ""),
        ("signal energy left in the residual", "-", f"beam {rep['residual_energy']['beam']:.1e}, "
         f"NES {rep['residual_energy']['nes']:.1e}", ""),
        ("IMF mean frequencies, beam edge", "-", ", ".join(f"{v:.1f}" for v in np.asarray(hb.mean_frequency)), ""),
        ("IMF mean frequencies, NES", "-", ", ".join(f"{v:.1f}" for v in np.asarray(hn.mean_frequency)), ""),
    ]  # fmt: skip
    return Artefact("fig8", "Fig. 8: IMFs of the beam edge and the NES (masked EMD)",
                    ["fig8_imfs.png", "fig8_imfs.json"], rows)  # fmt: skip


def fig9(ctx: Context) -> Artefact:
    from nesjax.plots import plot_fig9

    rep = _analysis(ctx)
    sol, _ = _response(ctx)
    plot_fig9(rep, sol.samples, ctx.out / "fig9_instantaneous_frequency.png")
    hn = rep["hilbert_nes"]
    f1 = np.asarray(hn.mean_frequency)[0]
    rows = [("NES IMF 1 in the first regime", "between linear modes 2 and 4", f"mean frequency {f1:.1f}",
             "inside" if PAPER_TABLE1[1] < f1 < PAPER_TABLE1[3] else "outside")]  # fmt: skip
    return Artefact("fig9", "Fig. 9: instantaneous frequencies of the IMFs over their WTs",
                    ["fig9_instantaneous_frequency.png"], rows)  # fmt: skip


# -- the optimised designs ----------------------------------------------------------------


def optimised_designs(ctx: Context) -> Artefact:

    from nesjax.design import make_box, optimize, start_points
    from nesjax.maps import efficiency_map, save_map
    from nesjax.plots import plot_off_design, plot_optimization
    from nesjax.reference import reference_solution
    from nesjax.simulate import simulate

    steps, starts = (16, 6) if ctx.quick else (24, 8)
    bounds = {"alpha": (50.0, 2000.0)}
    paper = Params().to_floats()
    # The paper's design is one of the starts: an optimum never falls below it.
    box2 = make_box(("alpha", "xs"), bounds)
    x_nom = np.vstack([start_points(box2, starts), [[paper["alpha"], paper["xs"]]]])
    nom = optimize(Params(), design=("alpha", "xs"), bounds=bounds, steps=steps, starts=x_nom,
                   progress=ctx.progress, client=ctx.client)  # fmt: skip
    save_map(nom.history, ctx.out / "design_nominal_history.nc")
    box4 = make_box()
    x_full = np.vstack([start_points(box4, starts), [[paper[n] for n in box4.names]]])
    full = optimize(Params(), steps=steps, starts=x_full, progress=ctx.progress, client=ctx.client)
    save_map(full.history, ctx.out / "design_full_history.nc")
    amps = np.linspace(20.0, 120.0, 4 if ctx.quick else 6)
    best = nom.params.to_floats()
    x0 = np.vstack([start_points(box2, starts, seed=1), [[best["alpha"], best["xs"]]], [[paper["alpha"], paper["xs"]]]])
    rob = optimize(Params(), design=("alpha", "xs"), bounds=bounds, objective="robust", amplitudes=amps,
                   starts=x0, steps=steps, progress=ctx.progress, client=ctx.client)  # fmt: skip
    save_map(rob.history, ctx.out / "design_robust_history.nc")
    # background map for the paths (coarse), and the off-design check
    bg = ctx.shared.get("fig4_ds")
    if bg is None:
        axes = {"alpha": np.geomspace(50, 2000, 24), "xs": np.linspace(-0.5, 0.5, 17)}
        bg = efficiency_map(Params(), axes, client=ctx.client, progress=ctx.progress, estimate=False)
    plot_optimization(nom, ctx.out / "design_paths.png", map_ds=bg)
    check = np.linspace(10.0, 140.0, 27)
    e_nom = np.asarray(simulate(nom.params.replace(A=check)).e_nes)
    e_rob = np.asarray(simulate(rob.params.replace(A=check)).e_nes)
    rb = rob.params.to_floats()
    plot_off_design(check, e_nom, e_rob, best, rb, amps, ctx.out / "design_robust.png")
    ref_full = reference_solution(full.params, rtol=1e-10, atol=1e-12)
    ref_paper = reference_solution(Params(), rtol=1e-10, atol=1e-12)
    inside = (check >= amps[0]) & (check <= amps[-1])
    summary = {"nominal": nom.summary(), "full": full.summary(), "robust": rob.summary(),
               "scipy_check": {"full": ref_full["e_nes"], "paper": ref_paper["e_nes"]},
               "off_design": {"A": check.tolist(), "nominal": e_nom.tolist(), "robust": e_rob.tolist()}}  # fmt: skip
    _write_json(ctx.out / "design.json", summary)
    rows = _design_rows(nom, full, rob, ref_paper["e_nes"], ref_full["e_nes"], e_nom[inside], e_rob[inside], steps)
    files = ["design_paths.png", "design_robust.png", "design.json", "design_nominal_history.nc",
             "design_full_history.nc", "design_robust_history.nc"]  # fmt: skip
    return Artefact("design", "Optimised NES designs (nesjax; not in the paper)", files, rows)


def _design_rows(nom, full, rob, e_paper: float, e_full: float, e_nom, e_rob, steps: int) -> list[tuple]:
    """The design artefact's table: the paper's design, the nominal, full and robust
    optima (E_NES of the paper's and the full design by scipy; E_NES of the nominal
    and robust optima over the robust range of amplitudes)."""
    best, fb, rb = nom.params.to_floats(), full.params.to_floats(), rob.params.to_floats()

    def moved(res) -> str:  # say so when the optimiser never improved on its starts
        if res.best_iteration == 0:
            return "; NOT converged: the best design is a start point (iteration 0), give more steps/starts"
        return f"; best at iteration {res.best_iteration} of {steps}"

    same = np.allclose([rb["alpha"], rb["xs"]], [best["alpha"], best["xs"]], rtol=1e-6)
    return [
        ("paper's design (alpha 570, ms 0.04, cs 0.1, x_s -0.5)", "(no optimisation in the paper)",
         f"E_NES {e_paper:.4f} (scipy, rtol 1e-10)", ""),
        ("optimum over (alpha, x_s), alpha in [50, 2000]", "-", f"E_NES {nom.e_nes:.4f} at alpha {best['alpha']:.0f}, "
         f"x_s {best['xs']:.2f}", f"{nom.n_simulations} simulations (the paper's design among the starts)" + moved(nom)),
        ("optimum over (ms, alpha, cs, x_s)", "-", f"E_NES {full.e_nes:.4f} at ms {fb['ms']:.3f}, alpha "
         f"{fb['alpha']:.0f}, cs {fb['cs']:.3f}, x_s {fb['xs']:.2f}",
         f"scipy: {e_full:.4f}; gain over the paper's design {e_full - e_paper:+.4f}"
         + moved(full)),
        ("robust optimum over A in [20, 120]", "-", f"alpha {rb['alpha']:.0f}, x_s {rb['xs']:.2f}: mean E_NES "
         f"{e_rob.mean():.4f}, worst {e_rob.min():.4f}",
         f"nominal optimum: mean {e_nom.mean():.4f}, worst {e_nom.min():.4f}" + moved(rob)
         + ("; the robust optimum IS the nominal one" if same else "")),
    ]  # fmt: skip


def fep_artefact(ctx: Context) -> Artefact:
    """The frequency-energy plot of the paper's beam with its NES (not a figure of the
    paper; its introduction names it as the tool that explains TET), with the WT ridge
    of the Fig. 6 response on top."""
    from nesjax import fep
    from nesjax.plots import plot_fep

    system = Params().to_system()
    n_points, max_points = (25, 60) if ctx.quick else (120, 400)
    branches = [fep.backbone(system, mode=m, energy=(1e-6, 1e2), n_points=n_points, max_points=max_points)
                for m in (1, 2, 3, 4)]  # fmt: skip
    t, ridge, energy, _ = fep.response_ridge(system)
    lin = fep.frequencies(system)
    plot_fep(branches, ctx.out / "fep.png", overlay=(t, ridge, energy), linear=lin[:5],
             title="FEP of the paper's beam with its NES; WT ridge of the Fig. 6 response")  # fmt: skip
    import xarray as xr

    ds = xr.concat([b.assign_coords(mode=b.attrs["mode"]).expand_dims("mode") for b in branches], dim="mode",
                   join="outer", combine_attrs="drop")  # fmt: skip
    from nesjax.maps import save_map

    save_map(ds.assign(stable=ds["stable"].astype(float)), ctx.out / "fep.nc")
    early = (t > 0.2) & (t < 2.0)
    late = (t > 8) & (t < 16)
    rows = [(f"mode {b.attrs['mode']} backbone", "(FEP not drawn in the paper)",
             f"from omega {b['frequency'].values[0]:.3f} (linear {lin[b.attrs['mode'] - 1]:.3f}) to "
             f"{b['frequency'].values[-1]:.2f} at E {b['energy'].values[-1]:.3g}; "
             f"{int(np.count_nonzero(~b['stable'].values))} of {b.point.size} points unstable",
             b.attrs["stop_reason"]) for b in branches]  # fmt: skip
    rows += [
        ("WT ridge, first regime (t < 2)", "TRC between modes 2 and 4",
         f"omega {np.median(ridge[early]):.1f} at energies {np.min(energy[early]):.2g}-{np.max(energy[early]):.2g}", ""),
        ("WT ridge, second regime (8 < t < 16)", "near mode 1",
         f"omega {np.median(ridge[late]):.2f} at energies {np.min(energy[late]):.2g}-{np.max(energy[late]):.2g}", ""),
    ]  # fmt: skip
    notes = ["Backbones: periodic orbits of the undamped, unforced system by shooting (jax.jacfwd through the "
             "Yoshida-composed trapezoidal step) and pseudo-arclength continuation in energy (nesjax.fep)."]
    return Artefact("fep", "Frequency-energy plot of the beam with its NES (nesjax; not in the paper)",
                    ["fep.png", "fep.nc"], rows, notes)  # fmt: skip


ARTEFACTS: dict[str, Callable[[Context], Artefact]] = {
    "table1": table1, "table2": table2, "fig3": fig3, "fig4": fig4, "fig5": fig5, "fig6": fig6,
    "fig7": fig7, "fig8": fig8, "fig9": fig9, "design": optimised_designs, "fep": fep_artefact,
}  # fmt: skip


def _report(ctx: Context, done: list[Artefact], total_seconds: float) -> str:
    mode = "--quick (reduced map resolution and optimiser budget)" if ctx.quick else "--full (the paper's resolution)"
    out = [
        "# nesjax reproduction report",
        "",
        f"Made by `nesjax reproduce {'--quick' if ctx.quick else '--full'}`: {mode}. Every number in the "
        "'nesjax' column was computed by this run; the 'paper' column quotes the paper (a statement where it "
        "gives no number).",
        "",
        f"Total run time: {total_seconds:.0f} s.",
        "",
        "| artefact | run time | files |",
        "|---|---|---|",
    ]
    out += [f"| {a.title} | {a.seconds:.1f} s | " + ", ".join(f"`{f}`" for f in a.files) + " |" for a in done]
    for a in done:
        out += ["", f"## {a.title}", "", f"Run time {a.seconds:.1f} s.", ""]
        out += [f"![{a.name}]({f})" for f in a.files if f.endswith(".png")]
        out += ["", "| quantity | paper | nesjax | comment |", "|---|---|---|---|"]
        cell = lambda v: str(v).replace("|", "\\|")  # noqa: E731
        out += ["| " + " | ".join(cell(v) for v in row) + " |" for row in a.rows]
        out += [""] + a.notes if a.notes else []
    return "\n".join(out) + "\n"


def run(out="nesjax-reproduce", *, quick: bool = True, only: Sequence[str] | None = None, workers: int | None = None,
        client=None, progress: bool = True) -> list[Artefact]:  # fmt: skip
    """Run the artefacts (all, or ``only``) into folder ``out`` and write ``report.md``;
    the maps and the optimisations' starts on a Dask cluster: ``client`` (a client or
    a scheduler address), or ``workers`` > 1 worker processes here."""

    names = list(ARTEFACTS) if only is None else list(only)
    unknown = [n for n in names if n not in ARTEFACTS]
    if unknown:
        raise ValueError(f"unknown artefact(s) {unknown}; known: {', '.join(ARTEFACTS)}")
    out = pathlib.Path(out)
    workers = 1 if workers is None else workers
    with client_for(client, workers) as cluster:  # checks workers and client before the folder is made
        out.mkdir(parents=True, exist_ok=True)
        return _run(Context(out=out, quick=quick, client=cluster, progress=False), names, progress)


def _run(ctx: Context, names: list[str], progress: bool) -> list[Artefact]:
    from tqdm.auto import tqdm

    out = ctx.out
    done: list[Artefact] = []
    t_all = time.perf_counter()
    bar = tqdm(names, desc="reproduce", unit="artefact", disable=not progress)
    for name in bar:
        bar.set_postfix_str(name)
        t = time.perf_counter()
        art = ARTEFACTS[name](ctx)
        art.seconds = time.perf_counter() - t
        done.append(art)
        if progress:
            bar.write(f"{art.title}: {art.seconds:.1f} s")
        report = out / "report.md"
        atomic_write_text(report, _report(ctx, done, time.perf_counter() - t_all))
    return done
