"""Check points for accuracy studies: the paper's point and a spread over the design
space and support stiffness (A = 0.5 k, T = 0.1 * 2 pi / omega_1(k) for the k points)."""

from __future__ import annotations

import numpy as np

import nesjax


def fig5_rule(params: nesjax.Params, k: float) -> nesjax.Params:
    """The paper's Fig. 5 scaling: k1 = k2 = k, A = 0.5 k, T = 0.1 * 2 pi / omega_1(k)."""
    p = params.replace(k=k)
    w1 = float(nesjax.natural_frequencies(p)[0])
    return p.replace(A=0.5 * k, T=0.1 * 2 * np.pi / w1)


def check_points() -> list[tuple[str, nesjax.Params]]:
    base = nesjax.Params()
    pts = [("paper (alpha 570, xs -0.5)", base)]
    for alpha, xs in [(100, -0.5), (2000, -0.5), (1000, -0.5), (300, -0.25), (1500, 0.0),
                      (800, 0.25), (2000, 0.25), (150, 0.5), (570, -0.1)]:
        pts.append((f"alpha {alpha}, xs {xs}", base.replace(alpha=alpha, xs=xs)))
    for k, alpha in [(20, 570), (60, 1000), (300, 570), (120, 200)]:
        pts.append((f"fig5 k {k}, alpha {alpha}", fig5_rule(base.replace(alpha=alpha), k)))
    pts.append(("ms 0.08, cs 0.2", base.replace(ms=0.08, cs=0.2)))
    pts.append(("ms 0.02, cs 0.05, alpha 1000", base.replace(ms=0.02, cs=0.05, alpha=1000)))
    return pts


def map_points(n_design: int = 32, n_fig5: int = 16, seed: int = 2026) -> list[tuple[str, nesjax.Params]]:
    """Random points over the two map planes (Fig. 4: alpha x xs; Fig. 5: alpha x k),
    for checking the per-point error estimates of ``efficiency_map``."""
    rng = np.random.default_rng(seed)
    base = nesjax.Params()
    pts = []
    for _ in range(n_design):
        alpha, xs = float(np.exp(rng.uniform(np.log(50), np.log(2000)))), float(rng.uniform(-0.5, 0.5))
        pts.append((f"map alpha {alpha:.1f}, xs {xs:.3f}", base.replace(alpha=alpha, xs=xs)))
    for _ in range(n_fig5):
        alpha, k = float(np.exp(rng.uniform(np.log(50), np.log(2000)))), float(np.exp(rng.uniform(np.log(20), np.log(300))))
        pts.append((f"map fig5 alpha {alpha:.1f}, k {k:.1f}", fig5_rule(base.replace(alpha=alpha), k)))
    return pts


def support_points() -> list[tuple[str, nesjax.Params]]:
    """Stiff and soft supports at the paper's other parameters (t_end 5): the cases
    where an error scale taken from a rigid beam was wrong by up to 1e6."""
    base = nesjax.Params()
    return [(f"supports k {k:g}", base.replace(k=k)) for k in (1e4, 1e6, 0.1, 1.0, 2.0)]


def machine() -> str:
    """The machine a result was measured on: CPU model, architecture, cores."""
    import os
    import platform

    model = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as fh:
            model = next((ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")), model)
    except OSError:
        pass
    return f"{model or 'CPU'} ({platform.machine()}), {os.cpu_count()} cores"
