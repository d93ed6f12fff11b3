"""Frequency-response curve timings, each in a fresh process with no compilation
cache: the nonlinear tuned absorber of NLvib's example 2 (4 states, about 300 points)
and the paper's beam with its NES under a harmonic force at its left edge, over its
first two modes, by shooting (compile included); then harmonic balance side by side
with shooting in one process (compile included, and after compile), with pyHarm-os on
the same curves at the same H, and a 32 x 32 peak map.

    python benchmarks/bench_frc.py [--pyharm ENV/bin/python]   # writes benchmarks/results_frc.md

pyHarm-os pins jax < 0.6, so it runs in its own environment (``python -m venv ENV &&
ENV/bin/pip install pyHarm-os``), through ``benchmarks/pyharm_curves.py``; without
``--pyharm`` (or ``PYHARM_PYTHON``) its rows are left out.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import tempfile
import textwrap

import numpy as np

from nesjax.io import atomic_write_text

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from points import machine  # noqa: E402

CODE = """
import json, sys, time
t0 = time.perf_counter()
import numpy as np, nesjax as nj
case = sys.argv[1]
if case == "nltva":
    system = nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.002),
                       nes=[nj.NES(mass=0.05, alpha=0.0042, damping=0.013, linear_stiffness=0.0453, at="x")],
                       springs=[nj.CubicSpring(alpha=1.0, at="x")],
                       loads=[nj.Harmonic(amplitude=0.11, omega=1.0, at="x")])
    kw = dict(omega=(0.8, 1.4), n_points=800)
else:
    base = nj.Params().to_system()
    system = nj.System(structure=base.structure, nes=base.nes,
                       loads=[nj.Harmonic(amplitude=0.1, omega=5.0, at="x1")])
    kw = dict(omega=(5.0, 30.0), n_points=100, max_points=600, n_tol=1e-6)
t1 = time.perf_counter()
c = nj.frc.response_curve(system, **kw)
t2 = time.perf_counter()
ev = nj.frc.events(c)
print("RESULT" + json.dumps(dict(case=case, import_s=t1 - t0, curve_s=t2 - t1, points=int(c.point.size),
      stop=c.attrs["stop_reason"], steps=sorted(set(c.steps_per_period.values.tolist())),
      iterations=float(c.newton_iterations.values.mean()),
      events=[f"{k} {o:.4f}" for k, o in zip(ev["kind"].values, ev["omega"].values)],
      omega_end=float(c["omega"].values[-1]))))
"""

HB_CODE = """
import json, sys, time
t0 = time.perf_counter()
import numpy as np, nesjax as nj
from nesjax import frc
def nltva(**kw):
    return nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.002),
                     nes=[nj.NES(mass=0.05, alpha=kw.get("alpha", 0.0042), damping=kw.get("damping", 0.013),
                                 linear_stiffness=0.0453, at="x")],
                     springs=[nj.CubicSpring(alpha=1.0, at="x")],
                     loads=[nj.Harmonic(amplitude=0.11, omega=1.0, at="x")])
duffing = nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.05),
                    springs=[nj.CubicSpring(alpha=1.0, at="x")],
                    loads=[nj.Harmonic(amplitude=0.05, omega=1.0, at="x")])
out = {}
def timed(fn, reps=3):
    ts = []
    for _ in range(reps):
        t = time.perf_counter(); r = fn(); ts.append(time.perf_counter() - t)
    return r, float(np.median(ts))
def events(c):
    return [f"{k} {o:.5f}" for k, o in zip(c["event_kind"].values, c["event_omega"].values)]
# 1. the NLTVA by HB at the automatic H, compile included (this process's first curve), then after compile
t = time.perf_counter()
c = frc.response_curve(nltva(), omega=(0.8, 1.4), n_points=800, method="hb")
out["nltva_hb_first_s"] = time.perf_counter() - t
c, out["nltva_hb_s"] = timed(lambda: frc.response_curve(nltva(), omega=(0.8, 1.4), n_points=800, method="hb"))
out["nltva_hb_points"], out["nltva_hb_H"] = int(c.point.size), int(c.attrs["harmonics"])
out["nltva_hb_events"] = events(c)
frc.response_curve(nltva(), omega=(0.8, 1.4), n_points=800)  # shooting: compile
sh, out["nltva_sh_s"] = timed(lambda: frc.response_curve(nltva(), omega=(0.8, 1.4), n_points=800), reps=1)
out["nltva_sh_points"] = int(sh.point.size)
out["nltva_sh_events"] = events(sh)
# 2. the curves pyHarm-os also computes, at its H = 3 and a comparable number of points
for name, system, om, n in (("duffing", duffing, (0.5, 2.0), 400), ("nltva3", nltva(), (0.8, 1.4), 1300)):
    frc.response_curve(system, omega=om, n_points=n, method="hb", harmonics=3)
    c, out[name + "_s"] = timed(lambda: frc.response_curve(system, omega=om, n_points=n, method="hb", harmonics=3))
    out[name + "_points"] = int(c.point.size)
    out[name + "_events"] = events(c)
# 3. the beam + NES over its first two modes, 256 points
base = nj.Params().to_system()
beam = nj.System(structure=base.structure, nes=base.nes, loads=[nj.Harmonic(amplitude=0.1, omega=5.0, at="x1")])
kw = dict(omega=(5.0, 30.0), n_points=175, max_points=600, method="hb")
t = time.perf_counter(); c = frc.response_curve(beam, **kw); out["beam_first_s"] = time.perf_counter() - t
c, out["beam_s"] = timed(lambda: frc.response_curve(beam, **kw), reps=1)
out["beam_points"], out["beam_H"] = int(c.point.size), int(c.attrs["harmonics"])
out["beam_events"] = events(c)
out["beam_resolved"] = float(c["floquet_resolved"].values.mean())
# 4. a 32 x 32 peak map of the NLTVA (alpha x damping), compile included
axes = {"nes[0].alpha": np.geomspace(0.001, 0.02, 32), "nes[0].damping": np.geomspace(0.004, 0.04, 32)}
t = time.perf_counter()
pm = frc.peak_map(nltva(), axes, omega=(0.8, 1.4), progress=False)
out["peak_map_s"] = time.perf_counter() - t
out["peak_map_flagged"] = int(pm.attrs["n_flagged"])
print("RESULT" + json.dumps(out))
"""


def run_hb() -> dict:
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NESJAX_CACHE_DIR=cache, JAX_COMPILATION_CACHE_DIR=cache)
        r = subprocess.run([sys.executable, "-c", textwrap.dedent(HB_CODE)], capture_output=True, text=True, env=env,
                           timeout=3600)  # fmt: skip
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT")]
    if not line:
        raise SystemExit(f"hb failed:\n{r.stderr[-3000:]}")
    return json.loads(line[0][6:])


def run_pyharm(python: str, case: str, nh: int, ds: float) -> dict:
    with tempfile.TemporaryDirectory() as where:  # pyHarm writes a .pyHarm folder where it runs
        r = subprocess.run([python, str(HERE / "pyharm_curves.py"), case, str(nh), str(ds), "3"], capture_output=True,
                           text=True, timeout=1800, cwd=where)  # fmt: skip
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT")]
    if not line:
        raise SystemExit(f"pyharm {case} failed:\n{r.stderr[-3000:]}")
    return json.loads(line[0][6:])


def hb_lines(pyharm: str | None) -> list[str]:
    h = run_hb()
    lines = ["", "## Harmonic balance (`method=\"hb\"`) beside shooting and pyHarm-os", "",
             "Times after compile are the median of 3 runs in one process (shooting: 1 run); pyHarm-os runs in its "
             "own environment (numba compiled by a first run), same curves, same H, a comparable number of "
             "points; it computes no stability and locates folds only to the step.", "",
             "| curve | method | points | time | points/s | events |", "|---|---|---|---|---|---|"]  # fmt: skip
    def row(curve, method, pts, secs, ev):  # noqa: E306
        lines.append(f"| {curve} | {method} | {pts} | {secs:.3f} s | {pts / secs:.0f} | {ev} |")
    row("NLTVA, omega 0.8-1.4", f"HB, H auto (up to {h['nltva_hb_H']}), compile included", h["nltva_hb_points"],
        h["nltva_hb_first_s"], "; ".join(h["nltva_hb_events"]))
    row("NLTVA, omega 0.8-1.4", f"HB, H auto (up to {h['nltva_hb_H']}), after compile", h["nltva_hb_points"],
        h["nltva_hb_s"], "")
    row("NLTVA, omega 0.8-1.4", "shooting, after compile", h["nltva_sh_points"], h["nltva_sh_s"],
        "; ".join(h["nltva_sh_events"]))
    ratios = {"hb_vs_shooting": (h["nltva_hb_points"] / h["nltva_hb_s"]) / (h["nltva_sh_points"] / h["nltva_sh_s"])}
    for name, label, case, ds in (("duffing", "Duffing, omega 0.5-2", "duffing", 0.02),
                                  ("nltva3", "NLTVA, omega 0.8-1.4", "nltva", 0.02)):  # fmt: skip
        row(label, "HB, H = 3, after compile", h[name + "_points"], h[name + "_s"], "; ".join(h[name + "_events"]))
        if pyharm:
            ph = run_pyharm(pyharm, case, 3, ds)
            secs = float(np.median(ph["times"]))
            row(label, "pyHarm-os, H = 3, after compile", ph["points"], secs,
                "turning points " + ", ".join(f"{f:.5f}" for f in ph["folds"]))
            ratios[name + "_vs_pyharm"] = (h[name + "_points"] / h[name + "_s"]) / (ph["points"] / secs)
    row("beam + NES (N = 7), omega 5-30", f"HB, H auto (up to {h['beam_H']}), compile included", h["beam_points"],
        h["beam_first_s"], "; ".join(h["beam_events"]))
    row("beam + NES (N = 7), omega 5-30", f"HB, H auto (up to {h['beam_H']}), after compile", h["beam_points"],
        h["beam_s"], f"Floquet exponents resolved at {100 * h['beam_resolved']:.0f} % of the points")
    lines += ["", "| ratio (points per second) | value |", "|---|---|"]
    lines += [f"| {k.replace('_', ' ')} | {v:.1f}x |" for k, v in ratios.items()]
    lines += ["", f"32 x 32 peak map of the NLTVA (alpha 0.001-0.02 x damping 0.004-0.04, omega 0.8-1.4, H = 5): "
              f"{h['peak_map_s']:.1f} s, compile included; {h['peak_map_flagged']} points flagged."]  # fmt: skip
    return lines


LABELS = {"nltva": "nonlinear tuned absorber (4 states), omega 0.8-1.4",
          "beam": "paper's beam + NES (N = 7, 18 states), force 0.1 at x1, omega 5-30"}


def run(case: str) -> dict:
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NESJAX_CACHE_DIR=cache, JAX_COMPILATION_CACHE_DIR=cache)
        r = subprocess.run([sys.executable, "-c", textwrap.dedent(CODE), case], capture_output=True, text=True,
                           env=env, timeout=1800)  # fmt: skip
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT")]
    if not line:
        raise SystemExit(f"{case} failed:\n{r.stderr[-3000:]}")
    return json.loads(line[0][6:])


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pyharm", default=os.environ.get("PYHARM_PYTHON"), help="pyHarm-os's python")
    ap.add_argument("--hb-only", action="store_true", help="only the harmonic-balance part")
    args = ap.parse_args()
    lines = ["# Frequency-response curves: timings", "",
             f"machine: {machine()}; command: `python benchmarks/bench_frc.py --pyharm ENV/bin/python`; each "
             "shooting curve in a fresh process with no compilation cache (compile included)", "",
             "| curve | points | time (compile included) | Newton iterations per point | steps per period | "
             "stop | events |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for case in () if args.hb_only else ("nltva", "beam"):
        r = run(case)
        lines.append(f"| {LABELS[case]} | {r['points']} | {r['curve_s']:.1f} s | {r['iterations']:.2f} | "
                     f"{', '.join(map(str, r['steps']))} | {r['stop']} (omega {r['omega_end']:.3g}) | "
                     f"{'; '.join(r['events']) or 'none'} |")  # fmt: skip
        print(lines[-1], flush=True)
    lines += hb_lines(args.pyharm)
    text = "\n".join(lines) + "\n"
    print(text)
    atomic_write_text(HERE / "results_frc.md", text)


if __name__ == "__main__":
    main()
