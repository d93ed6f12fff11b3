"""nesjax: simulate, analyse and design nonlinear energy sinks on a beam.

Every ``Params`` field is a flag of the same name (``--k1``, ``--alpha``, ...), and
``--k``, ``--c``, ``--A``, ``--T`` set both edges at once. Errors in the flags or the
values print one line and exit with code 2 (no traceback). The command line calls
``nesjax.configure`` (persistent compilation cache, one CPU device per core).
"""

from __future__ import annotations

import argparse
import sys

from nesjax import checks
from nesjax.cli import design, maps, orbits, run
from nesjax.cli.common import PLOT_FORMATS, Parser, configure_backend, parse_axis
from nesjax.cli.design import parse_bounds

__all__ = ["PLOT_FORMATS", "build_parser", "main", "parse_axis", "parse_bounds"]


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="nesjax", description=__doc__.split("\n")[0])
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser, metavar="COMMAND")

    for add in (run.modes_parser, run.simulate_parser, run.analyze_parser, maps.map_parser, design.optimize_parser,
                orbits.fep_parser, orbits.frc_parser, maps.peak_map_parser, run.reproduce_parser):
        add(sub)
    return parser


def _version() -> str:
    from nesjax.version import __version__

    return f"nesjax {__version__}"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_backend()
    import warnings

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"nesjax {args.command}: warning: {message}", file=sys.stderr)

    try:
        _prepare_outputs(args)
        with warnings.catch_warnings():
            warnings.showwarning = show
            return args.func(args)
    except (ValueError, TypeError, OSError, TimeoutError) as exc:  # bad input, a file, a cluster that fails
        print(f"nesjax {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except ImportError as exc:
        if "nesjax[dask]" not in str(exc):
            raise
        print(f"nesjax {args.command}: error: {exc}", file=sys.stderr)
        return 2


# Per command, its output options and the formats each takes (None: a directory).
OUTPUTS: dict[str, dict[str, tuple[str, ...] | None]] = {
    "modes": {"plot": PLOT_FORMATS},
    "simulate": {"plot": PLOT_FORMATS, "save": (".nc", ".npz", ".csv")},
    "analyze": {"plot_dir": None},
    "map": {"plot": PLOT_FORMATS, "out": (".nc", ".zarr", ".csv"), "mat": (".mat",), "store": None},
    "optimize": {"plot": PLOT_FORMATS, "out": (".nc", ".csv"), "checkpoint": (".npz",)},
    "fep": {"plot": PLOT_FORMATS, "out": (".nc", ".csv")},
    "frc": {"plot": PLOT_FORMATS, "out": (".nc", ".csv")},
    "peak-map": {"plot": PLOT_FORMATS, "out": (".nc", ".csv"), "store": None},
    "reproduce": {"out": None},
}


def _prepare_outputs(args) -> None:
    """Every output path is checked (format, writable place) before any work, and its
    folder made: a bad path is an error now, not after the computation."""
    for name, formats in OUTPUTS.get(args.command, {}).items():
        path = getattr(args, name, None)
        if path is None:
            continue
        flag = "--" + name.replace("_", "-")
        path = checks.output_path(flag, path, formats, directory=formats is None)
        folder = path if formats is None else path.parent
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise PermissionError(f"{flag}: cannot make the folder {str(folder)!r} ({e.strerror})") from None
