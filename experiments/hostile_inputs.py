"""Hostile inputs to nesjax's newer surface, one per fresh process, classified.

Each case is a snippet and what a demanding user expects of it: a clear error whose
message names what to change (``("error", needle)``), or a run whose result passes an
independent check (``("run", check)``; ``check`` sees the snippet's ``out``). An
outcome is one of

- clear: the expected kind of error, its message naming ``needle``;
- right: the run passed its check;
- flagged: the run returned a status that says it cannot vouch (checked as the case asks);
- deep: an error that names nothing the user wrote (another type, or no needle);
- silent: a run whose check failed with no flag;
- hang: no answer within the time limit.

    python experiments/hostile_inputs.py [--jobs 2] [--timeout 180] [--only SUBSTRING]

Prints a table of outcomes and writes ``experiments-out/hostile_inputs.json``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import re
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor

PRELUDE = """
import json, math, os, pathlib, sys, tempfile
import numpy as np
import jax
import nesjax as nj
from nesjax import frc, fep
from nesjax.engine import solve, FixedStep, EnesController, SaveAt, INACCURATE, FAILED, MAX_STEPS
from nesjax.physics.serialize import load_system, save_system
from nesjax.reference import reference_solution
from nesjax.cli import main as cli
TMP = pathlib.Path(tempfile.mkdtemp())
def duffing(force=0.05, damping=0.05):
    return nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=damping),
                     springs=[nj.CubicSpring(alpha=1.0, at="x")],
                     loads=[nj.Harmonic(amplitude=force, omega=1.0, at="x")])
def lo_nes(loads=None, nes=None):
    return nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.05),
                     nes=nes or [nj.NES(mass=0.05, alpha=1.0, damping=0.01, at="x")],
                     loads=loads or [nj.Impulse(impulse=1.0, at="x")])
def write(system, name="s.json"):
    return str(save_system(system, TMP / name))
def close(a, b, tol):
    return abs(float(a) - float(b)) <= tol
out = None
"""

E = "error"
R = "run"
F = "flagged"  # a run that must come back flagged (INACCURATE or a failure bit)

CASES: list[tuple[str, str, tuple]] = [
    # -- frc: arguments --------------------------------------------------------------------
    ("frc.response_curve omega reversed", "frc.response_curve(duffing(), omega=(2.0, 0.5))", (E, "omega")),
    ("frc.response_curve omega negative", "frc.response_curve(duffing(), omega=(-1.0, 2.0))", (E, "omega")),
    ("frc.response_curve omega nan", "frc.response_curve(duffing(), omega=(float('nan'), 2.0))", (E, "omega")),
    ("frc.response_curve omega str", "frc.response_curve(duffing(), omega='0.5:2')", (E, "omega")),
    ("frc.response_curve omega 3-tuple", "frc.response_curve(duffing(), omega=(0.5, 1.0, 2.0))", (E, "omega")),
    ("frc.response_curve n_points 1", "frc.response_curve(duffing(), omega=(0.5, 2.0), n_points=1)", (E, "n_points")),
    ("frc.response_curve n_points float", "frc.response_curve(duffing(), omega=(0.5, 2.0), n_points=10.5)",
     (E, "n_points")),
    ("frc.response_curve n_points huge", "frc.response_curve(duffing(), omega=(0.5, 2.0), n_points=10**12)",
     (E, "n_points")),
    ("frc.response_curve max_points 0", "frc.response_curve(duffing(), omega=(0.5, 2.0), max_points=0)",
     (E, "max_points")),
    ("frc.response_curve steps 3", "frc.response_curve(duffing(), omega=(0.5, 2.0), steps_per_period=3)",
     (E, "steps_per_period")),
    ("frc.response_curve n_tol 0", "frc.response_curve(duffing(), omega=(0.5, 2.0), n_tol=0.0)", (E, "n_tol")),
    ("frc.response_curve n_tol 2", "frc.response_curve(duffing(), omega=(0.5, 2.0), n_tol=2.0)", (E, "n_tol")),
    ("frc.response_curve progress str", "frc.response_curve(duffing(), omega=(0.5, 2.0), progress='no')",
     (E, "progress")),
    ("frc.response_curve of Params", "frc.response_curve(nj.Params(), omega=(5, 10))", (E, "System")),
    ("frc.response_curve of None", "frc.response_curve(None, omega=(5, 10))", (E, "System")),
    ("frc.response_curve no load", "frc.response_curve(duffing(force=0.0).__class__(structure=duffing().structure), "
     "omega=(0.5, 2))", (E, "Harmonic")),
    ("frc.response_curve impulse load", "frc.response_curve(lo_nes(), omega=(0.5, 2))", (E, "Harmonic")),
    ("frc.response_curve harmonic with duration",
     "frc.response_curve(nj.System(structure=duffing().structure, springs=duffing().springs, "
     "loads=[nj.Harmonic(0.05, 1.0, 'x', duration=5.0)]), omega=(0.5, 2))", (E, "duration")),
    ("frc.response_curve batch", "frc.response_curve(duffing().replace(**{'structure.damping': np.array([0.05, 0.1])}), omega=(0.5, 2))",
     (E, "one design")),
    ("frc.response_curve zero stiffness",
     "frc.response_curve(nj.System(structure=nj.Oscillator(stiffness=0.0, damping=0.1), nes=[nj.NES(at='x')], "
     "loads=[nj.Harmonic(0.1, 1.0, 'x')]), omega=(0.5, 2))", (E, "stiffness")),
    ("frc.response_curve undamped at resonance",
     "frc.response_curve(nj.System(structure=nj.Oscillator(damping=0.0), loads=[nj.Harmonic(0.1, 1.0, 'x')]), "
     "omega=(1.0, 2.0))", (E, "resonance")),
    ("frc linear LO closed form",
     "s = nj.System(structure=nj.Oscillator(damping=0.1), loads=[nj.Harmonic(0.1, 1.0, 'x')])\n"
     "out = frc.response_curve(s, omega=(0.5, 1.5), n_points=10)",
     (R, "all(abs(a - 0.1 / abs(1 - w**2 + 0.1j * w)) < 1e-7 for a, w in zip(out['amplitude'].values[:, 0], "
         "out['omega'].values)) and abs(out['omega'].values[-1] - 1.5) < 1e-12")),
    ("frc.sweep threshold -1", "frc.sweep(duffing(), [0.9, 1.0], modulation_threshold=-1)",
     (E, "modulation_threshold")),
    ("frc.sweep threshold nan", "frc.sweep(duffing(), [0.9, 1.0], modulation_threshold=float('nan'))",
     (E, "modulation_threshold")),
    ("frc.sweep threshold 5", "frc.sweep(duffing(), [0.9, 1.0], modulation_threshold=5)",
     (E, "modulation_threshold")),
    ("frc.sweep omegas str", "frc.sweep(duffing(), ['a', 'b'])", (E, "omega")),
    ("frc.sweep omegas decreasing", "frc.sweep(duffing(), [1.0, 0.9])", (E, "omega")),
    ("frc.sweep omegas 2-D", "frc.sweep(duffing(), [[1.0, 0.9]])", (E, "omega")),
    ("frc.sweep direction sideways", "frc.sweep(duffing(), [0.9, 1.0], direction='sideways')", (E, "direction")),
    ("frc.sweep n_measure 1", "frc.sweep(duffing(), [0.9, 1.0], n_measure=1)", (E, "n_measure")),
    ("frc.sweep n_transient -5", "frc.sweep(duffing(), [0.9, 1.0], n_transient=-5)", (E, "n_transient")),
    ("frc.amplitude negative omega", "frc.amplitude(duffing(), -1.0)", (E, "omega")),
    ("frc.amplitude omega str", "frc.amplitude(duffing(), 'fast')", (E, "omega")),
    ("frc.amplitude bad output", "frc.amplitude(duffing(), 1.0, output='nowhere')", (E, "output")),
    ("frc.amplitude bad x0 shape", "frc.amplitude(duffing(), 1.0, x0=[1.0, 2.0, 3.0])", (E, "x0")),
    ("frc.amplitude x0 nan", "frc.amplitude(duffing(), 1.0, x0=[float('nan'), 0.0])", (E, "x0")),
    ("frc.events None", "frc.events(None)", (E, "curve")),
    ("frc.events dict", "frc.events({'event_kind': []})", (E, "curve")),
    ("frc.events of a sweep", "frc.events(frc.sweep(duffing(), [0.9, 1.0], n_transient=2, n_measure=8))",
     (E, "curve")),
    ("frc.events empty Dataset", "import xarray as xr\nfrc.events(xr.Dataset())", (E, "curve")),
    ("frc.peak of a backbone",
     "b = fep.backbone(lo_nes(), mode=1, energy=(1e-3, 1e-1), n_points=8)\nfrc.peak(duffing(), b)", (E, "curve")),
    ("frc.peak_amplitude of None", "frc.peak_amplitude(duffing(), None)", (E, "curve")),
    ("frc.save_curve of a dict", "frc.save_curve({}, TMP / 'c.nc')", (E, "curve")),
    # -- fep ----------------------------------------------------------------------------------
    ("fep.backbone max_points 0", "fep.backbone(lo_nes(), mode=1, energy=(1e-3, 1.0), max_points=0)",
     (E, "max_points")),
    ("fep.backbone mode 0", "fep.backbone(lo_nes(), mode=0, energy=(1e-3, 1.0))", (E, "mode")),
    ("fep.backbone mode 7", "fep.backbone(lo_nes(), mode=7, energy=(1e-3, 1.0))", (E, "mode")),
    ("fep.backbone energy reversed", "fep.backbone(lo_nes(), mode=1, energy=(1.0, 1e-3))", (E, "energy")),
    ("fep.backbone energy huge", "fep.backbone(lo_nes(), mode=1, energy=(1e-3, 1e300))", (E, "energy")),
    ("fep.backbone n_tol -1", "fep.backbone(lo_nes(), mode=1, energy=(1e-3, 1.0), n_tol=-1)", (E, "n_tol")),
    ("fep.backbone no element", "fep.backbone(nj.System(structure=nj.Oscillator()), mode=1, energy=(1e-3, 1.0))",
     (E, "nonlinear")),
    # -- polynomial elements ------------------------------------------------------------------
    ("PolynomialNES k5 negative", "nj.PolynomialNES(mass=0.05, k1=0.0, k3=1.0, k5=-1.0, damping=0.01, at='x')",
     (E, "k5")),
    ("PolynomialNES unbounded", "nj.PolynomialNES(mass=0.05, k1=0.0, k3=-1.0, k5=0.0, damping=0.01, at='x')",
     (E, "unbounded")),
    ("PolynomialNES mass 0", "nj.PolynomialNES(mass=0.0, k3=1.0, at='x')", (E, "mass")),
    ("PolynomialNES damping nan", "nj.PolynomialNES(mass=0.05, k3=1.0, damping=float('nan'), at='x')",
     (E, "damping")),
    ("PolynomialNES bogus field", "nj.PolynomialNES(mass=0.05, k7=1.0, at='x')", (E, "k7")),
    ("PolynomialNES at off the structure", "nj.simulate(lo_nes(nes=[nj.PolynomialNES(mass=0.05, k3=1.0, at='y')]))",
     (E, "at")),
    ("PolynomialNES equals NES",
     "a = nj.simulate(lo_nes(nes=[nj.PolynomialNES(mass=0.05, k3=1.0, damping=0.01, at='x')]), t_end=50.0)\n"
     "b = nj.simulate(lo_nes(), t_end=50.0)\nout = (a, b)", (R, "float(out[0].e_nes) == float(out[1].e_nes)")),
    ("PolynomialNES bistable vs DOP853",
     "s = lo_nes(nes=[nj.PolynomialNES(mass=0.05, k1=-0.02, k3=1.0, k5=0.5, damping=0.01, at='x')])\n"
     "out = (nj.simulate(s, t_end=30.0), reference_solution(s, t_end=30.0, rtol=1e-11, atol=1e-14))",
     (R, "close(out[0].e_nes, out[1]['e_nes'], 1e-3) and int(out[0].status) & FAILED == 0")),
    ("bistable E_NES bound",
     "s = lo_nes(loads=[nj.Impulse(impulse=0.05, at='x')], nes=[nj.PolynomialNES(mass=0.05, k1=-0.02, k3=1.0, damping=0.05, at='x')])\n"
     "out = nj.simulate(s, t_end=200.0)",
     (R, "float(out.nes_dissipation) <= float(out.input_work) + 0.02**2 / 4 / 1.0 + 1e-9")),
    ("frc bistable NES",
     "s = nj.System(structure=nj.Oscillator(damping=0.05), nes=[nj.PolynomialNES(mass=0.05, k1=-0.02, k3=1.0, damping=0.01, at='x')], "
     "loads=[nj.Harmonic(0.1, 1.0, 'x')])\nfrc.response_curve(s, omega=(0.5, 1.5), n_points=10)", (E, "k1")),
    ("fep bistable NES",
     "s = lo_nes(nes=[nj.PolynomialNES(mass=0.05, k1=-0.02, k3=1.0, damping=0.01, at='x')])\n"
     "fep.backbone(s, mode=1, energy=(1e-4, 1.0), n_points=10)", (E, "k1")),
    # -- system files -----------------------------------------------------------------------
    ("load_system binary", "p = TMP / 'b.json'; p.write_bytes(bytes(range(256)))\nload_system(p)", (E, "b.json")),
    ("load_system nested", "p = TMP / 'n.json'; p.write_text('[' * 100000 + ']' * 100000)\nload_system(p)",
     (E, "nested")),
    ("load_system directory", "load_system(TMP)", (E, "directory")),
    ("load_system missing", "load_system(TMP / 'missing.json')", (E, "no such file")),
    ("load_system empty path", "load_system('')", (E, "empty")),
    ("load_system None", "load_system(None)", (E, "path")),
    ("load_system empty file", "p = TMP / 'e.json'; p.write_text('')\nload_system(p)", (E, "not JSON")),
    ("load_system a list", "p = TMP / 'l.json'; p.write_text('[1, 2]')\nload_system(p)", (E, "dict")),
    ("load_system wrong format",
     "p = TMP / 'f.json'; p.write_text(json.dumps({'format': 'other/9', 'structure': {}}))\nload_system(p)",
     (E, "format")),
    ("load_system unknown type",
     "p = TMP / 't.json'; p.write_text(json.dumps({'format': 'nesjax-system/1', 'structure': {'type': 'Bridge'}}))\n"
     "load_system(p)", (E, "Bridge")),
    ("load_system bad value",
     "p = TMP / 'v.json'; p.write_text(json.dumps({'format': 'nesjax-system/1', 'structure': {'type': 'Oscillator', 'mass': -1}}))\n"
     "load_system(p)", (E, "mass")),
    ("load_system NaN value",
     "p = TMP / 'nan.json'; p.write_text('{\"format\": \"nesjax-system/1\", \"structure\": {\"type\": \"Oscillator\", \"mass\": NaN}}')\n"
     "load_system(p)", (E, "mass")),
    ("save_system Params", "out = load_system(save_system(nj.Params(alpha=321.0), TMP / 'p.json'))",
     (R, "float(out.nes[0].alpha) == 321.0")),
    ("save_system under jit", "jax.jit(lambda a: save_system(nj.Params(alpha=a).to_system(), TMP / 'q.json') and 0.0)(1.0)",
     (E, "concrete")),
    ("save_system dict", "save_system({'structure': 1}, TMP / 'd.json')", (E, "save_system")),
    ("save_system .txt", "save_system(nj.Params(), TMP / 'p.txt')", (E, "format")),
    ("save_system under /proc", "save_system(nj.Params(), '/proc/x.json')", (E, "cannot write")),
    ("round trip Duffing", "out = load_system(save_system(duffing(), TMP / 'd.json'))",
     (R, "out.to_dict() == duffing().to_dict()")),
    # -- lockstep and solve -------------------------------------------------------------------
    ("solve lockstep 1e9", "solve(nj.Params().to_system(), t_end=1.0, lockstep=10**9)", (E, "lockstep")),
    ("solve lockstep 2**63", "solve(nj.Params().to_system(), t_end=1.0, lockstep=2**63)", (E, "lockstep")),
    ("solve lockstep -1", "solve(nj.Params().to_system(), t_end=1.0, lockstep=-1)", (E, "lockstep")),
    ("solve lockstep str", "solve(nj.Params().to_system(), t_end=1.0, lockstep='8')", (E, "lockstep")),
    ("solve lockstep FixedStep", "solve(nj.Params().to_system(), t_end=1.0, lockstep=8, controller=FixedStep(1e-3))",
     (E, "lockstep")),
    ("solve lockstep with saveat", "solve(nj.Params().to_system(), t_end=1.0, lockstep=8, saveat=SaveAt(n=10))",
     (E, "lockstep")),
    ("solve lockstep max_steps 10",
     "out = solve(nj.Params(alpha=np.array([300.0, 600.0])).to_system(), t_end=1.0, lockstep=512, max_steps=10)",
     (R, "np.all(np.asarray(out.status) & MAX_STEPS)")),
    ("solve max_steps 0", "solve(nj.Params().to_system(), t_end=1.0, max_steps=0)", (E, "max_steps")),
    ("solve accuracy 0", "solve(nj.Params().to_system(), t_end=1.0, estimate=True, accuracy=0.0)", (E, "accuracy")),
    ("solve refine 99", "solve(nj.Params().to_system(), t_end=1.0, estimate=True, refine=99)", (E, "refine")),
    ("solve t_end inf", "solve(nj.Params().to_system(), t_end=float('inf'))", (E, "t_end")),
    ("solve of Params", "solve(nj.Params(), t_end=1.0)", (E, "System")),
    ("EnesController rtol 0", "solve(nj.Params().to_system(), t_end=1.0, controller=EnesController(rtol=0.0))",
     (E, "rtol")),
    ("EnesController dt_min > dt_max",
     "solve(nj.Params().to_system(), t_end=1.0, controller=EnesController(dt_min=1.0, dt_max=0.1))", (E, "dt_min")),
    ("EnesController bogus", "EnesController(rtl=1e-3)", (E, "rtol")),
    ("FixedStep dt nan", "solve(nj.Params().to_system(), t_end=1.0, controller=FixedStep(float('nan')))", (E, "dt")),
    # -- maps --------------------------------------------------------------------------------
    ("map chunk_size str", "nj.efficiency_map(axes={'alpha': [100.0, 200.0]}, chunk_size='64', progress=False)",
     (E, "chunk_size")),
    ("map chunk_size None", "nj.efficiency_map(axes={'alpha': [100.0, 200.0]}, chunk_size=None, progress=False)",
     (E, "chunk_size")),
    ("map chunk_size inf", "nj.efficiency_map(axes={'alpha': [100.0, 200.0]}, chunk_size=float('inf'), progress=False)",
     (E, "chunk_size")),
    ("map chunk_size nan", "nj.efficiency_map(axes={'alpha': [100.0, 200.0]}, chunk_size=float('nan'), progress=False)",
     (E, "chunk_size")),
    ("map store under /proc", "nj.efficiency_map(axes={'alpha': [100.0, 200.0]}, store='/proc/x', progress=False)",
     (E, "store")),
    ("map store is a file", "p = TMP / 'f'; p.write_text('x')\nnj.efficiency_map(axes={'alpha': [100.0, 200.0]}, store=p, progress=False)",
     (E, "store")),
    ("map accuracy -1", "nj.efficiency_map(axes={'alpha': [100.0, 200.0]}, accuracy=-1, progress=False)",
     (E, "accuracy")),
    ("map progress str", "nj.efficiency_map(axes={'alpha': [100.0, 200.0]}, progress='no')", (E, "progress")),
    ("map timeout 0", "nj.efficiency_map(axes={'alpha': [100.0, 200.0]}, timeout=0, progress=False)", (E, "timeout")),
    ("map axis unknown", "nj.efficiency_map(axes={'alfa': [100.0, 200.0]}, progress=False)", (E, "alfa")),
    ("map axis empty", "nj.efficiency_map(axes={'alpha': []}, progress=False)", (E, "alpha")),
    ("map axis nan", "nj.efficiency_map(axes={'alpha': [100.0, float('nan')]}, progress=False)", (E, "alpha")),
    ("map axis negative mass", "nj.efficiency_map(axes={'ms': [-0.1, 0.1]}, progress=False)", (E, "ms")),
    ("map of a system file axis", "nj.efficiency_map(duffing().replace(loads=[nj.Impulse(1.0, 'x')]), "
     "axes={'springs[0].alpha': [0.5, 1.0]}, t_end=30.0, progress=False)", (E, "NES")),
    ("map vs single runs",
     "ds = nj.efficiency_map(axes={'alpha': [300.0, 900.0]}, t_end=5.0, progress=False)\n"
     "ref = [reference_solution(nj.Params(alpha=a), t_end=5.0, rtol=1e-10, atol=1e-14)['e_nes'] for a in (300.0, 900.0)]\n"
     "out = (ds, ref)",
     (R, "all(close(a, b, 1e-3) or s for a, b, s in zip(out[0].e_nes.values, out[1], out[0].status.values))")),
    # -- simulate ----------------------------------------------------------------------------
    ("simulate Sampled 1e5 samples",
     "t = np.linspace(0, 0.035, 100000); f = 70 * np.sin(2 * np.pi * t / 0.07)\n"
     "s = nj.System(structure=nj.FreeFreeBeam(), nes=[nj.NES(mass=0.04, alpha=570.0, damping=0.1, at=-0.5)], "
     "loads=[nj.Sampled(t=t, f=f, at='x1'), nj.Sampled(t=t, f=f, at='x2')])\nout = nj.simulate(s, t_end=2.0)",
     (F, "float(out.error_estimate) > 0 or int(out.status) & INACCURATE")),
    ("simulate Sampled unsorted", "nj.Sampled(t=[0.0, 0.2, 0.1], f=[0.0, 1.0, 0.0], at='x')", (E, "increasing")),
    ("simulate Sampled 1 sample", "nj.Sampled(t=[0.0], f=[1.0], at='x')", (E, "2 samples")),
    ("simulate Sampled mismatched", "nj.Sampled(t=[0.0, 1.0], f=[1.0, 2.0, 3.0], at='x')", (E, "same number")),
    ("simulate dampers-only beam",
     "p = nj.Params(k1=0.0, k2=0.0)\nout = (nj.simulate(p, t_end=5.0), reference_solution(p, t_end=5.0, rtol=1e-11, atol=1e-14))",
     (R, "close(out[0].e_nes, out[1]['e_nes'], 1e-4) and int(out[0].status) == 0")),
    ("simulate critically damped", "nj.simulate(nj.System(structure=nj.Oscillator(damping=2.0), nes=[nj.NES(at='x')], "
     "loads=[nj.Impulse(1.0, 'x')]), t_end=1.0)", (E, "critically damped")),
    ("simulate rtol 1", "nj.simulate(nj.Params(), rtol=1.0)", (E, "rtol")),
    ("simulate n_samples 1", "nj.simulate(nj.Params(), n_samples=1)", (E, "n_samples")),
    ("simulate save_every not dividing", "nj.simulate(nj.Params(), save_every=0.3, t_end=1.0)", (E, "save_every")),
    ("simulate scheme bogus", "nj.simulate(nj.Params(), scheme='rk4')", (E, "scheme")),
    ("simulate cubic bogus", "nj.simulate(nj.Params(), cubic='quartic')", (E, "cubic")),
    ("simulate estimate 1", "nj.simulate(nj.Params(), estimate=1)", (E, "estimate")),
    ("Params bogus", "nj.Params(bogus=1)", (E, "alpha")),
    ("Params negative ms", "nj.Params(ms=-0.04)", (E, "ms")),
    ("Params xs off the beam", "nj.Params(xs=0.7)", (E, "xs")),
    ("System bogus", "nj.System(structure=nj.Oscillator(), nes_list=[])", (E, "nes")),
    ("NES at NaN", "nj.NES(at=float('nan'))", (E, "at")),
    # -- the command line --------------------------------------------------------------------
    ("cli simulate --system ''", "out = cli(['simulate', '--system', ''])", (R, "out == 2")),
    ("cli simulate --system missing", "out = cli(['simulate', '--system', '/nonexistent.json'])", (R, "out == 2")),
    ("cli simulate --save .xlsx", "out = cli(['simulate', '--save', str(TMP / 'x.xlsx'), '--t-end', '0.1'])",
     (R, "out == 2")),
    ("cli simulate --save .csv", "out = cli(['simulate', '--save', str(TMP / 'x.csv'), '--t-end', '0.1', "
     "'--n-samples', '11'])\nimport pandas as pd\nrows = pd.read_csv(TMP / 'x.csv', comment='#')",
     (R, "out == 0 and len(rows) == 11 and abs(rows['t'].iloc[-1] - 0.1) < 1e-12")),
    ("cli simulate --plot .txt", "out = cli(['simulate', '--plot', str(TMP / 'x.txt'), '--t-end', '0.1'])",
     (R, "out == 2")),
    ("cli map --mat .txt", "out = cli(['map', '--axis', 'alpha=100:200:2', '--mat', str(TMP / 'x.txt')])",
     (R, "out == 2")),
    ("cli frc two harmonics",
     "two = nj.System(structure=duffing().structure, springs=duffing().springs, "
     "loads=[nj.Harmonic(0.05, 1.0, 'x'), nj.Harmonic(0.02, 1.0, 'x')])\n"
     "out = cli(['frc', '--system', write(two), '--omega', '0.8:1.2'])", (R, "out == 2")),
    ("cli frc --output bogus", "out = cli(['frc', '--system', write(duffing()), '--omega', '0.8:1.2', '--output', 'bogus'])",
     (R, "out == 2")),
    ("cli frc --omega reversed", "out = cli(['frc', '--system', write(duffing()), '--omega', '1.2:0.8'])",
     (R, "out == 2")),
    ("cli frc --omega junk", "out = cli(['frc', '--system', write(duffing()), '--omega', 'fast'])", (R, "out == 2")),
    ("cli fep --modes junk", "out = cli(['fep', '--modes', 'one'])", (R, "out == 2")),
    ("cli optimize --design foo", "out = cli(['optimize', '--design', 'foo,alpha'])", (R, "out == 2")),
    ("cli map --chunk-size 0", "out = cli(['map', '--axis', 'alpha=100:200:2', '--chunk-size', '0'])",
     (R, "out == 2")),
    ("cli simulate --system dir", "out = cli(['simulate', '--system', str(TMP)])", (R, "out == 2")),
    ("cli simulate --system binary", "p = TMP / 'b.json'; p.write_bytes(bytes(range(256)))\n"
     "out = cli(['simulate', '--system', str(p)])", (R, "out == 2")),
]


def run_case(case, timeout: float) -> dict:
    name, code, expect = case
    kind, what = expect
    body = PRELUDE + "\n" + code + "\n"
    if kind in (R, F):
        body += f"\nprint('CHECK', bool({what}))\n"
        body += "print('STATUS', int(np.max(np.asarray(getattr(out, 'status', 0)))) if out is not None and hasattr(out, 'status') else 0)\n"
    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as fh:
        fh.write(body)
    t0 = time.perf_counter()
    try:
        p = subprocess.run([sys.executable, fh.name], capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return dict(name=name, outcome="hang", seconds=timeout, detail="")
    seconds = time.perf_counter() - t0
    err = p.stderr.strip().splitlines()
    # the exception's own line (JAX may append a note after it)
    pattern = re.compile(r"^[A-Za-z_][\w.]*(Error|Exception|Warning)\b:?")
    last = next((line for line in reversed(err) if pattern.match(line)), err[-1] if err else "")
    if kind == E:
        if p.returncode == 0:
            return dict(name=name, outcome="silent", seconds=seconds, detail="no error")
        clear_types = ("ValueError", "TypeError", "FileNotFoundError", "IsADirectoryError", "NotADirectoryError",
                       "PermissionError", "RuntimeError")
        typ = last.split(":", 1)[0].split(".")[-1]
        ok = typ in clear_types and what.lower() in last.lower()
        return dict(name=name, outcome="clear" if ok else "deep", seconds=seconds, detail=last[:200])
    if p.returncode != 0:
        return dict(name=name, outcome="deep", seconds=seconds, detail=last[:200])
    check = "CHECK True" in p.stdout
    status = next((int(line.split()[1]) for line in p.stdout.splitlines() if line.startswith("STATUS")), 0)
    if kind == F:
        return dict(name=name, outcome="flagged" if check else "silent", seconds=seconds, detail=p.stdout[-200:])
    if check:
        return dict(name=name, outcome="right", seconds=seconds, detail="")
    return dict(name=name, outcome="flagged" if status else "silent", seconds=seconds, detail=p.stdout[-200:])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--timeout", type=float, default=300.0)
    ap.add_argument("--only", default=None)
    args = ap.parse_args()
    cases = [c for c in CASES if args.only is None or args.only in c[0]]
    with ThreadPoolExecutor(args.jobs) as pool:
        results = list(pool.map(lambda c: run_case(c, args.timeout), cases))
    counts: dict[str, int] = {}
    for r in results:
        counts[r["outcome"]] = counts.get(r["outcome"], 0) + 1
        flag = "" if r["outcome"] in ("clear", "right", "flagged") else "   <--"
        print(f"{r['outcome']:8s} {r['seconds']:6.1f} s  {r['name']}{flag}  {r['detail'] if flag else ''}")
    print(f"\n{len(results)} inputs: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    out = pathlib.Path("experiments-out")
    out.mkdir(exist_ok=True)
    (out / "hostile_inputs.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
