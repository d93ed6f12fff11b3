"""Matplotlib figures in the style of the paper.

Every ``plot_*`` function returns its ``matplotlib.figure.Figure`` (a notebook shows it
inline) and saves it when given a ``path``; the one-panel ones draw into an ``ax`` when
given one. The figures are made with matplotlib's object API, not ``pyplot``: nothing
here picks a backend or opens a window, so importing nesjax leaves a notebook's
backend alone.
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure


def _new(nrows: int = 1, ncols: int = 1, *, figsize, ax=None, **kwargs):
    """(figure, axes): a new figure of that size, or the figure of ``ax``."""
    if ax is not None:
        return ax.figure, ax
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols, **kwargs)


def _done(fig, path, dpi: int = 130, layout: bool = True) -> Figure:
    """Lay out (a figure of our own) and save it when a path is given."""
    if layout:
        fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=dpi)
    return fig


def plot_mode_shapes(omega, x, shapes, path=None) -> Figure:
    """Paper Fig. 3: the first linear mode shapes of the beam on its springs."""
    omega, x, shapes = np.asarray(omega), np.asarray(x), np.asarray(shapes)
    n = shapes.shape[0]
    cols = 3 if n > 3 else n
    rows = int(np.ceil(n / cols))
    fig, axes = _new(rows, cols, figsize=(3.3 * cols, 2.4 * rows), sharex=True, squeeze=False)
    for j, ax in enumerate(axes.flat):
        if j >= n:
            ax.axis("off")
            continue
        ax.plot(x, shapes[j], color="C0", lw=1.8)
        ax.axhline(0.0, color="0.6", lw=0.6)
        ax.plot([-0.5, 0.5], [0, 0], "k^", ms=7, clip_on=False)  # the springs, drawn whole
        ax.set_title(f"mode {j + 1}: $\\bar\\omega$ = {omega[j]:.2f}", fontsize=10)
        ax.set_ylim(-1.15, 1.15)
        ax.set_xlim(-0.56, 0.56)
        if j % cols == 0:
            ax.set_ylabel("deflection (normalised)")
        if j >= n - cols:
            ax.set_xlabel("x / L")
    fig.suptitle("Linear modes of the beam on spring supports (no NES)")
    return _done(fig, path, 130, layout=True)


def plot_response(samples, samples_bare=None, path=None, *, title: str | None = None) -> Figure:
    """Paper Fig. 6: (a) deflection at the attachment point with and without the NES,
    (b) D(t), the share of the stored energy held by the NES, in percent."""
    fig, (ax1, ax2) = _new(2, 1, figsize=(8, 6), sharex=True)
    t = np.asarray(samples.t)
    if samples_bare is not None:
        ax1.plot(np.asarray(samples_bare.t), np.asarray(samples_bare.w_attach), color="0.6", lw=0.9, label="without NES")
    ax1.plot(t, np.asarray(samples.w_attach), color="C0", lw=0.9, label="with NES")
    ax1.set_ylabel("$\\bar w(x_s)$ (beam at attachment)")
    ax1.legend(loc="upper right")
    ax1.set_title("(a) beam response at the attachment point")
    ax2.plot(t, 100 * np.asarray(samples.D), color="C3", lw=0.9)
    ax2.set_ylabel("D(t)  [% of stored energy in NES]")
    ax2.set_xlabel("$\\bar t$ (non-dimensional time)")
    ax2.set_ylim(0, 100)
    ax2.set_title("(b) instantaneous share of the total energy in the NES")
    if title:
        fig.suptitle(title)
    return _done(fig, path, 130, layout=True)


def _wt_panel(ax, wt, omega_linear=None, *, ymax=None, cmap="viridis", band_edges: bool = True):
    from matplotlib import patheffects

    amp = np.asarray(wt.amplitude)
    mesh = ax.pcolormesh(wt.t[::4], wt.omega, amp[:, ::4], shading="auto", cmap=cmap)
    # white with a black outline: visible on the dark map and in the white legend box
    ax.plot(wt.t, wt.coi, color="w", lw=0.9, ls="--", label="cone of influence",
            path_effects=[patheffects.withStroke(linewidth=2.2, foreground="k")])
    if band_edges:  # each band has its own Morlet centre frequency: a seam, marked
        for k, (_, hi) in enumerate(wt.bands[:-1]):
            ax.axhline(hi, color="orange", lw=0.7, ls=":", label="band edge (new Morlet centre)" if k == 0 else None)
    if omega_linear is not None:
        for w in np.asarray(omega_linear):
            if w <= (ymax or wt.omega.max()):
                ax.axhline(w, color="r", lw=0.6)
    ax.set_ylim(wt.omega.min(), ymax or wt.omega.max())
    ax.set_yscale("log")
    ax.set_ylabel("$\\bar\\omega$ (rad per unit time)")
    return mesh


def plot_fig7(report, path=None, *, ax=None) -> Figure:
    """Paper Fig. 7: WT of w(xs) - w_s with the linear frequencies (red lines)."""
    wt = report["wt"]
    own = ax is None
    fig, ax = _new(figsize=(9, 4.8), ax=ax)
    m = _wt_panel(ax, wt, report.get("omega_linear"))
    ax.set_xlabel("$\\bar t$")
    ax.set_title("WT of $\\bar w(x_s) - \\bar w_s$ (red: linear frequencies, Table 1)")
    fig.colorbar(m, ax=ax, label="amplitude (sinusoid amplitude on the ridge)")
    ax.legend(loc="upper right", fontsize=8)
    return _done(fig, path, 130, layout=own)


def plot_fig8(report, t, path=None, *, n_beam: int = 5, n_nes: int = 3) -> Figure:
    """Paper Fig. 8: the dominant IMFs of (a) the beam edge and (b) the NES."""
    beam, nes = report["emd_beam"].imfs, report["emd_nes"].imfs
    hb, hn = report["hilbert_beam"], report["hilbert_nes"]
    nb, nn = min(n_beam, beam.shape[1]), min(n_nes, nes.shape[1])
    rows = max(nb, nn)
    fig, axes = _new(rows, 2, figsize=(10, 1.6 * rows + 0.8), sharex=True, squeeze=False)
    for j in range(rows):
        for col, (imfs, h, n, who) in enumerate(((beam, hb, nb, "beam"), (nes, hn, nn, "NES"))):
            ax = axes[j, col]
            if j >= n:
                ax.axis("off")
                continue
            ax.plot(t, imfs[:, j], lw=0.7)
            ax.set_ylabel(f"IMF {j + 1}", fontsize=8)
            ax.set_title(f"{who} IMF {j + 1}: mean $\\bar\\omega$ {h.mean_frequency[j]:.1f}", fontsize=8)
    axes[-1, 0].set_xlabel("$\\bar t$")
    axes[-1, 1].set_xlabel("$\\bar t$")
    fig.suptitle(f"(a) beam edge, IO {report['emd_beam'].orthogonality_index:.3f}   "
                 f"(b) NES, IO {report['emd_nes'].orthogonality_index:.3f}", fontsize=10)
    return _done(fig, path, 130, layout=True)


def plot_fig9(report, samples, path=None) -> Figure:
    """Paper Fig. 9: instantaneous frequencies of the IMFs over the WT of the beam
    edge (left) and the NES (right)."""
    from nesjax.analysis import cwt, response_signal

    dt = report["dt"]
    fig, axes = _new(1, 2, figsize=(12, 4.8))
    for ax, which, h, title in ((axes[0], "edge", report["hilbert_beam"], "beam edge"),
                                (axes[1], "nes", report["hilbert_nes"], "NES")):
        wt = cwt(response_signal(samples, which), dt, n_per_band=40)
        _wt_panel(ax, wt, report.get("omega_linear"), cmap="Greys", band_edges=False)
        t = np.asarray(samples.t)
        for j in range(h.frequency.shape[1]):
            ax.plot(t, h.frequency[:, j], lw=0.7, label=f"IMF {j + 1}")
        # every IMF in view (the beam's IMF 1 sits near 130, above the WT's top band)
        top = max(float(wt.omega.max()), 1.25 * float(np.nanpercentile(h.frequency, 99)))
        ax.set_ylim(wt.omega.min(), top)
        ax.set_ylabel("$\\bar\\omega$ (rad per unit time)")
        ax.set_title(f"{title}: IMF instantaneous frequencies over the WT")
        ax.set_xlabel("$\\bar t$")
        ax.legend(fontsize=7, loc="upper right")
    return _done(fig, path, 120, layout=True)


AXIS_LABELS = {
    "alpha": r"$\bar\alpha$ (cubic stiffness)", "xs": r"$x_s$ (attachment point)",
    "k": r"$\bar k$ (support stiffness)", "k1": r"$\bar k_1$", "k2": r"$\bar k_2$",
    "ms": r"$\bar m_s$ (NES mass)", "cs": r"$\bar c_s$ (NES damping)",
    "A": r"$\bar A$ (shock amplitude)", "A1": r"$\bar A_1$", "A2": r"$\bar A_2$",
    "T": r"$\bar T$ (shock period)", "c": r"$\bar c$ (support damping)",
}  # fmt: skip


def _is_geometric(v) -> bool:
    v = np.asarray(v, float)
    return v.size > 2 and np.all(v > 0) and np.allclose(np.diff(np.log(v)), np.log(v[1] / v[0]), rtol=1e-6)


def plot_map(ds, path=None, *, title: str | None = None, paths=None, ax=None, output: str | None = None) -> Figure:
    """Contour map of E_NES in the style of the paper's Fig. 4/5 (2-D maps) or a line
    with error bars (1-D). Points flagged in ``status`` are marked: x for an error
    estimate above the requested accuracy, red o for a failed run. A peak map
    (``frc.peak_map``) draws its peak amplitude instead, flagged points marked x.

    Args:
        ds: an ``efficiency_map`` or ``frc.peak_map`` Dataset.
        path: the image file to save it to (default: not saved).
        title: the title.
        paths: optional list of (x, y) arrays drawn on top (optimisation paths).
        ax: a matplotlib ``Axes`` to draw into (default: a new figure).
        output: a peak map's output (default: its first).

    Returns:
        The ``matplotlib.figure.Figure``.
    """
    if "peak_amplitude" in ds and "e_nes" not in ds:
        return _plot_peak_map(ds, path, title=title, ax=ax, output=output)
    dims = list(ds["e_nes"].dims)
    own = ax is None
    fig, ax = _new(figsize=(6.4, 4.0) if len(dims) == 1 else (6.8, 5.0), ax=ax)
    draw_map(fig, ax, ds, paths=paths)
    n_flag = int(np.count_nonzero(np.asarray(ds["status"].values)))
    ax.set_title(title or f"NES efficiency ({ds['e_nes'].size} points, {n_flag} flagged)", fontsize=11)
    return _done(fig, path, 130, layout=own)


def draw_map(fig, ax, ds, *, paths=None) -> None:
    """Draw a 1-D or 2-D E_NES map into ``ax`` (see ``plot_map``)."""
    dims = list(ds["e_nes"].dims)
    e = np.asarray(ds["e_nes"].values, float)
    status = np.asarray(ds["status"].values)
    inexact = (status & 16) != 0
    failed = (status & ~16) != 0
    if len(dims) == 1:
        x = np.asarray(ds[dims[0]].values)
        err = np.asarray(ds["error_estimate"].values) if "error_estimate" in ds else None
        ax.errorbar(x, e, yerr=err, fmt="-o", ms=3, lw=1.4, capsize=2, label=r"$E_{NES}$ (bars: error estimate)")
        ax.plot(x[inexact], e[inexact], "kx", ms=7, label="error estimate > accuracy")
        ax.plot(x[failed], e[failed], "ro", mfc="none", ms=8, label="failed run")
        _label_grid(ax, ds, dims)
        ax.set_ylabel(r"$E_{NES}$")
        ax.legend(fontsize=8)
    elif len(dims) == 2:
        x = np.asarray(ds[dims[0]].values)
        y = np.asarray(ds[dims[1]].values)
        X, Y = np.meshgrid(x, y, indexing="ij")
        lo, hi = np.floor(np.nanmin(e) * 20) / 20, np.ceil(np.nanmax(e) * 20) / 20
        levels = np.arange(lo, hi + 0.026, 0.025)
        cs = ax.contourf(X, Y, e, levels=levels, cmap="jet")
        ax.contour(X, Y, e, levels=levels[::2], colors="k", linewidths=0.4)
        cb = fig.colorbar(cs, ax=ax, ticks=np.arange(np.ceil(lo * 10) / 10, hi + 1e-9, 0.1))
        cb.set_label(r"$E_{NES}$ at $t_{end}$")
        if inexact.any():
            ax.plot(X[inexact], Y[inexact], "x", color="0.15", alpha=0.6, ms=2.5, mew=0.6,
                    label="error estimate > accuracy")
        if failed.any():
            ax.plot(X[failed], Y[failed], "o", mfc="none", mec="w", ms=6, label="failed run")
        for k, (px, py) in enumerate(paths or []):
            ax.plot(px, py, "-", color="w", lw=1.2)
            ax.plot(px[-1:], py[-1:], "*", color="w", mec="k", ms=11, label="last iterate" if k == 0 else None)
            ax.plot(px[:1], py[:1], "o", color="w", mec="k", ms=4, label="start" if k == 0 else None)
        _label_grid(ax, ds, dims)
        if inexact.any() or failed.any() or paths:
            ax.legend(loc="upper left", fontsize=8, framealpha=0.8)
    else:
        raise ValueError(f"plot_map draws 1-D and 2-D maps; this one has dimensions {dims}")



def _label_grid(ax, ds, dims) -> None:
    """Axis labels of a map's one or two grid axes, log scaled where the axis is geometric."""
    for d, set_label, set_scale in zip(dims, (ax.set_xlabel, ax.set_ylabel), (ax.set_xscale, ax.set_yscale)):
        set_label(AXIS_LABELS.get(d, d))
        if _is_geometric(np.asarray(ds[d].values)):
            set_scale("log")


def _plot_peak_map(ds, path, *, title, ax, output) -> Figure:
    names = [str(v) for v in ds["output"].values]
    if output is not None and output not in names:
        raise ValueError(f"output must be one of {names}, got {output!r}")
    out = output or names[0]
    amp = ds["peak_amplitude"].sel(output=out)
    dims = list(amp.dims)
    own = ax is None
    fig, ax = _new(figsize=(6.4, 4.0) if len(dims) == 1 else (6.8, 5.0), ax=ax)
    flagged = np.asarray(ds["status"].values) != 0
    a = np.asarray(amp.values, float)
    if len(dims) == 1:
        x = np.asarray(ds[dims[0]].values)
        ax.plot(x, a, "-o", ms=3, lw=1.4, label="peak amplitude")
        ax.plot(x[flagged], a[flagged], "kx", ms=7, label="flagged (status)")
        _label_grid(ax, ds, dims)
        ax.set_ylabel(f"peak amplitude at {out}")
        ax.legend(fontsize=8)
    elif len(dims) == 2:
        x, y = (np.asarray(ds[d].values) for d in dims)
        X, Y = np.meshgrid(x, y, indexing="ij")
        cs = ax.contourf(X, Y, a, levels=20, cmap="viridis")
        ax.contour(X, Y, a, levels=cs.levels[::2], colors="k", linewidths=0.4)
        fig.colorbar(cs, ax=ax).set_label(f"peak amplitude at {out}")
        if flagged.any():
            ax.plot(X[flagged], Y[flagged], "x", color="w", ms=3, mew=0.7, label="flagged (status)")
            ax.legend(loc="upper left", fontsize=8, framealpha=0.8)
        _label_grid(ax, ds, dims)
    else:
        raise ValueError(f"plot_map draws 1-D and 2-D maps; this one has dimensions {dims}")
    lo, hi = ds.attrs.get("omega_low"), ds.attrs.get("omega_high")
    band = f", omega {lo:g}-{hi:g}" if lo is not None else ""
    ax.set_title(title or f"Peak forced response{band} ({int(flagged.sum())} flagged)", fontsize=11)
    return _done(fig, path, 130, layout=own)


def plot_optimization(result, path=None, *, map_ds=None, title: str | None = None) -> Figure:
    """Optimisation paths over an (alpha, xs) E_NES map (when ``map_ds`` is given and
    both are design variables) beside the objective of every start per iteration."""
    h = result.history
    with_map = map_ds is not None and {"alpha", "xs"} <= set(result.design)
    fig, axes = _new(1, 2 if with_map else 1, figsize=(12.5, 5.0) if with_map else (6.4, 4.4))
    axes = np.atleast_1d(axes)
    if with_map:
        dims = list(map_ds["e_nes"].dims)
        px, py = (np.asarray(h[d].values).T for d in dims)  # (start, iteration)
        draw_map(fig, axes[0], map_ds, paths=list(zip(px, py)))
        best = result.params.to_floats()
        axes[0].plot([best[dims[0]]], [best[dims[1]]], "P", color="magenta", mec="k", ms=12, label="best")
        axes[0].legend(loc="upper left", fontsize=8, framealpha=0.8)
        axes[0].set_title("optimisation paths over the E_NES map", fontsize=11)
    ax = axes[-1]
    obj = np.asarray(h["objective"].values)
    it = np.asarray(h["iteration"].values)
    for s in range(obj.shape[1]):
        ax.plot(it, obj[:, s], "-", lw=1.1, alpha=0.8, label=f"start {s}")
    ax.plot(it, np.maximum.accumulate(np.nanmax(obj, axis=1)), "k--", lw=2, label="best so far")
    ax.set_xlabel("iteration")
    ax.set_ylabel(r"$E_{NES}$" if h.attrs.get("objective") == "e_nes" else r"robust objective (mean $E_{NES}$ over amplitudes)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title(title or f"{obj.shape[1]} starts, {result.n_simulations} simulations, best {result.objective:.4f}",
                 fontsize=11)
    return _done(fig, path, 130, layout=True)


def plot_off_design(amplitudes, e_nominal, e_robust, nominal: dict, robust: dict, objective_range, path=None,
                    *, a_nominal: float = 70.0, ax=None) -> Figure:  # fmt: skip
    """E_NES of the nominal and the robust optimum over shock amplitudes (designs given
    as dicts with ``alpha`` and ``xs``), with the robust objective's range shaded."""
    own = ax is None
    fig, ax = _new(figsize=(6.4, 4.2), ax=ax)
    same = np.allclose([nominal["alpha"], nominal["xs"]], [robust["alpha"], robust["xs"]], rtol=1e-6, atol=1e-9)
    for e, d, style, name in ((e_nominal, nominal, "-o", "nominal"), (e_robust, robust, "--s", "robust")):
        label = f"{name} optimum (alpha {d['alpha']:.0f}, x_s {d['xs']:.2f})"
        if same and name == "robust":
            label = "robust optimum: the same design (the curves coincide)"
        ax.plot(amplitudes, e, style, ms=3, mfc="none" if name == "robust" else None, label=label)
    ax.axvspan(objective_range[0], objective_range[-1], color="0.9", label="robust objective's range")
    ax.axvline(a_nominal, color="k", lw=0.8, ls="--", label=f"nominal shock A = {a_nominal:g}")
    ax.set_xlabel("shock amplitude A (non-dimensional)")
    ax.set_ylabel(r"$E_{NES}(t_{end} = 20)$")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Nominal and robust NES designs off-design", fontsize=11)
    return _done(fig, path, 130, layout=own)


def plot_fep(branches, path=None, *, overlay=None, title: str | None = None, linear=None, ax=None) -> Figure:
    """Frequency-energy plot: frequency against log10 energy of each branch
    (``nesjax.fep.backbone`` Datasets), stable parts solid, unstable parts dashed;
    ``overlay``: (t, ridge frequency, energy) of a damped run (``fep.response_ridge``)
    drawn on top, coloured by time; ``linear``: linear frequencies marked on the right."""
    own = ax is None
    fig, ax = _new(figsize=(7.5, 5), ax=ax)
    for k, b in enumerate(branches):
        e, w, st = np.asarray(b["energy"]), np.asarray(b["frequency"]), np.asarray(b["stable"], bool)
        _stability_lines(ax, np.log10(e), w, st, f"C{k}", (1.6, 1.0), label=f"mode {b.attrs['mode']} backbone")
    if linear is not None:
        for w in np.asarray(linear):
            ax.axhline(w, color="0.85", lw=0.6, zorder=0)
    if overlay is not None:
        t, ridge, energy = (np.asarray(a) for a in overlay)
        keep = (energy > 0) & np.isfinite(ridge)
        sc = ax.scatter(np.log10(energy[keep])[::20], ridge[keep][::20], c=t[keep][::20], s=3, cmap="viridis",
                        zorder=3, label="WT ridge of the damped response")  # fmt: skip
        fig.colorbar(sc, ax=ax, label="time of the damped response")
    return _finish_stability_plot(fig, ax, path, "log10 (conservative energy)", r"$\bar\omega$ (angular frequency)",
                                  title or "Frequency-energy plot", (1.6, 1.0), own)  # fmt: skip


def plot_frc(curve, path=None, *, output: str | None = None, sweeps=(), title: str | None = None,
             ax=None) -> Figure:
    """Frequency-response curve: amplitude against omega at one output, stable parts
    solid, unstable parts dashed, events marked (fold, PD, NS), sweeps overlaid as
    points and their modulated responses as the envelope's min-max range.

    Args:
        curve: a ``nesjax.frc.response_curve`` Dataset.
        path: the image file (PNG, PDF, SVG) to save it to (default: not saved).
        output: the output drawn (default: the curve's first).
        sweeps: ``nesjax.frc.sweep`` Datasets to overlay.
        title: the title.
        ax: a matplotlib ``Axes`` to draw into (default: a new figure).

    Returns:
        The ``matplotlib.figure.Figure``.
    """
    names = list(curve["output"].values)
    name = output or names[0]
    om = np.asarray(curve["omega"])
    amp = np.asarray(curve["amplitude"].sel(output=name))
    st = np.asarray(curve["stable"], bool)
    own = ax is None
    fig, ax = _new(figsize=(7.5, 4.8), ax=ax)
    _stability_lines(ax, om, amp, st, "C0", (1.8, 1.1))
    markers = {"fold": ("o", "C3"), "PD": ("s", "C2"), "NS": ("D", "C1")}
    kinds = np.asarray(curve["event_kind"]).astype(str)
    for kind, (m, c) in markers.items():
        sel = kinds == kind
        if np.any(sel):
            ax.plot(np.asarray(curve["event_omega"])[sel], np.asarray(curve["event_amplitude"].sel(output=name))[sel],
                    m, color=c, ms=6, label=kind, zorder=4)  # fmt: skip
    for k, sw in enumerate(sweeps):
        direction = sw.attrs.get("direction", "")
        mod = np.asarray(sw["regime"]) == "modulated"
        ax.plot(np.asarray(sw["omega"])[~mod], np.asarray(sw["amplitude"].sel(output=name))[~mod],
                "^" if direction == "up" else "v", color=f"C{4 + k}", ms=4, ls="none",
                label=f"sweep {direction}")  # fmt: skip
        if np.any(mod) and name == sw.attrs.get("envelope_of"):
            o = np.asarray(sw["omega"])[mod]
            lo, hi = np.asarray(sw["envelope_min"])[mod], np.asarray(sw["envelope_max"])[mod]
            ax.vlines(o, lo, hi, color=f"C{4 + k}", lw=2.5, alpha=0.6, label=f"sweep {direction}: modulated (envelope)")
    return _finish_stability_plot(fig, ax, path, r"forcing frequency $\omega$", f"amplitude at {name}",
                                  title or "Frequency-response curve", (1.8, 1.1), own)  # fmt: skip


def _stability_lines(ax, x, y, stable, color, widths, label=None) -> None:
    """Consecutive points of one stability as one line each: stable solid (widths[0]),
    unstable dashed (widths[1])."""
    start = 0
    for i in range(1, len(x) + 1):
        if i == len(x) or stable[i] != stable[start]:
            seg = slice(start, min(i + 1, len(x)))
            ax.plot(x[seg], y[seg], color=color, lw=widths[0] if stable[start] else widths[1],
                    ls="-" if stable[start] else "--", label=label if start == 0 else None)  # fmt: skip
            start = i


def _finish_stability_plot(fig, ax, path, xlabel, ylabel, title, widths, own: bool = True) -> Figure:
    """Legend entries for the line styles, labels, grid; save and close."""
    ax.plot([], [], "k-", lw=widths[0], label="stable")
    ax.plot([], [], "k--", lw=widths[1], label="unstable")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=11)
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    return _done(fig, path, 130, layout=own)
