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
