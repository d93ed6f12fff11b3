"""Matplotlib figures in the style of the paper (saved to PNG/PDF, never shown)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def plot_mode_shapes(omega, x, shapes, path) -> None:
    """Paper Fig. 3: the first linear mode shapes of the beam on its springs."""
    omega, x, shapes = np.asarray(omega), np.asarray(x), np.asarray(shapes)
    n = shapes.shape[0]
    cols = 3 if n > 3 else n
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.3 * cols, 2.4 * rows), sharex=True, squeeze=False)
    for j, ax in enumerate(axes.flat):
        if j >= n:
            ax.axis("off")
            continue
        ax.plot(x, shapes[j], color="C0", lw=1.8)
        ax.axhline(0.0, color="0.6", lw=0.6)
        ax.plot([-0.5, 0.5], [0, 0], "k^", ms=7)  # the springs
        ax.set_title(f"mode {j + 1}: $\\bar\\omega$ = {omega[j]:.2f}", fontsize=10)
        ax.set_ylim(-1.15, 1.15)
        ax.set_xlim(-0.5, 0.5)
        if j % cols == 0:
            ax.set_ylabel("deflection (normalised)")
        if j >= n - cols:
            ax.set_xlabel("x / L")
    fig.suptitle("Linear modes of the beam on spring supports (no NES)")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def plot_response(samples, samples_bare, path, *, title: str | None = None) -> None:
    """Paper Fig. 6: (a) deflection at the attachment point with and without the NES,
    (b) D(t), the share of the stored energy held by the NES, in percent."""
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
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
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
