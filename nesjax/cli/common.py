"""What the commands share: the parser class, the model and run flags, axes, the
cluster and force flags, JSON output, the backend set-up."""

from __future__ import annotations

import argparse
import json
import os
from typing import Any

import numpy as np

from nesjax import checks
from nesjax.params import PARAM_HELP, PARAM_NAMES, SHORTHANDS, Params, as_system, expand_shorthands


class Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def configure_backend() -> None:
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


def add_system_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--system", metavar="FILE", default=None,
                   help="a system file (.json, nesjax.save_system / System.to_dict) instead of the paper's model "
                        "and its flags")  # fmt: skip


def add_param_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("model parameters (non-dimensional; defaults: the paper's design)")
    defaults = Params()
    for name in PARAM_NAMES:
        g.add_argument(f"--{name}", type=float, default=None, metavar="X",
                       help=f"{PARAM_HELP[name]}; default {getattr(defaults, name):g}")
    for short, what in (("k", "support stiffness"), ("c", "support damping"), ("A", "shock amplitude"),
                        ("T", "shock period")):  # fmt: skip
        g.add_argument(f"--{short}", type=float, default=None, metavar="X",
                       help=f"{what} at both edges ({short}1 = {short}2)")


def add_run_flags(p: argparse.ArgumentParser) -> None:
    """Integration flags shared by ``simulate`` and ``map``."""
    p.add_argument("--t-end", type=float, default=20.0, help="final time (default 20)")
    p.add_argument("--rtol", type=float, default=None, help="controller tolerance (default: nesjax's)")
    add_modes_flag(p)


def add_modes_flag(p: argparse.ArgumentParser) -> None:
    """``--n-modes``: the paper's beam with N elastic modes (every command on the paper's model)."""
    p.add_argument("--n-modes", type=int, default=7, help="number of elastic modes N (default 7)")


def add_output_choice(p: argparse.ArgumentParser) -> None:
    """``--output``: which output of a forced curve or peak map is plotted and summarised."""
    p.add_argument("--output", default=None, help="the output plotted and summarised (default: the first point)")


def add_store_flag(p: argparse.ArgumentParser) -> None:
    """``--store``: a map's directory of finished chunks (resumable)."""
    p.add_argument("--store", metavar="DIR", help="keep finished chunks here; rerun to resume")


def params_from(args: argparse.Namespace) -> Params:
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


def model_from(args: argparse.Namespace):
    """The ``System`` of ``--system FILE``, else the paper's ``Params`` from the flags
    (giving both is an error)."""
    path = getattr(args, "system", None)
    if path is None:
        return params_from(args)
    given = [n for n in (*PARAM_NAMES, *SHORTHANDS) if getattr(args, n, None) is not None]
    if given:
        raise ValueError(f"--system {path!r} describes the whole model: drop --{given[0]} (edit the file instead)")
    from nesjax.physics.serialize import load_system

    checks.input_path("--system", path)
    return load_system(path)


def without_nes(model):
    """The model with every NES's cubic spring and damper removed (the bare structure's response)."""
    if isinstance(model, Params):
        return model.replace(alpha=0.0, cs=0.0)
    changes = {f"nes[{j}].{f}": 0.0 for j in range(len(model.nes)) for f in ("alpha", "damping")}
    return model.replace(**changes) if changes else model


def describe(model):
    return model.to_floats() if isinstance(model, Params) else model.to_dict()


def print_json(obj: Any) -> None:
    print(json.dumps(obj, indent=2, default=lambda o: np.asarray(o).tolist()))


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


def axes_from(args) -> dict[str, np.ndarray]:
    """The grid of the --axis flags (at least one, each name once)."""
    if not args.axis:
        raise ValueError("give at least one --axis NAME=LO:HI:N[:log]")
    axes = dict(parse_axis(a) for a in args.axis)
    if len(axes) != len(args.axis):
        raise ValueError("the same --axis name was given twice")
    return axes


def add_force_flags(p) -> None:
    """--amplitude and --at: the harmonic force of ``frc`` and ``peak-map``."""
    p.add_argument("--amplitude", type=float, default=None,
                   help="force amplitude (default 1, or the --system file's Harmonic load)")
    p.add_argument("--at", default=None,
                   help="where the force acts: a point name or a position (default x1, or the file's load)")


def cluster_options(args) -> dict:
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


def add_output_flags(p: argparse.ArgumentParser, *, out: str | None = None, save: str | None = None,
                     plot: str | None = None, json: str | None = None, quiet: str | None = None) -> None:
    """The flags by which a command hands its results over, each given with its help
    (None: the command has no such flag): files (``--out``, ``--save``, ``--plot``;
    each command checks their paths and formats before any work) and the terminal
    (``--json``: the JSON is all that goes to stdout; ``--quiet``: no progress)."""
    for flag, text in (("--out", out), ("--save", save), ("--plot", plot)):
        if text is not None:
            p.add_argument(flag, metavar="FILE", help=text)
    for flag, text in (("--json", json), ("--quiet", quiet)):
        if text is not None:
            p.add_argument(flag, action="store_true", help=text)


def add_cluster_flags(p, what: str) -> None:
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help=f"run {what} on an existing Dask cluster (tcp://host:8786); needs nesjax[dask]")
    p.add_argument("--dask-workers", type=int, default=None, metavar="N",
                   help=f"run {what} on a local Dask cluster of N worker processes (default: none, the "
                        "in-process devices; on one CPU machine they cost less)")  # fmt: skip
    p.add_argument("--workers", type=int, default=None, help=argparse.SUPPRESS)  # the old name of --dask-workers


def parse_range(flag: str, text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(":"))
    except ValueError:
        raise ValueError(f"{flag} {text!r}: expected LO:HI, e.g. 5:30") from None
    return lo, hi


def forced_system(args, omega0: float):
    """The system ``frc`` follows: a ``--system`` file with its own harmonic load as it
    is; otherwise its structure and absorbers (or the paper's beam and NES) with one
    ``Harmonic`` of ``--amplitude`` at ``--at`` (defaults: the file's load, else 1 at
    the structure's first point)."""
    from nesjax import frc
    from nesjax.physics import Harmonic, System

    base = as_system(model_from(args), args.n_modes)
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


def harmonics_flag(text: str):
    """``--harmonics``: "auto" or a count (checked by the library)."""
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"--harmonics must be a count or 'auto', got {text!r}") from None


PLOT_FORMATS = (".png", ".pdf", ".svg", ".eps", ".jpg", ".jpeg")
