"""Test-session setup: x64 (as nesjax's import does) and one persistent compilation
cache, shared with the subprocesses the tests start (CLI runs, worker processes,
notebook kernels) and with every earlier run on this machine: nesjax's own user cache
(``nesjax.config.default_cache_dir()``, or ``$NESJAX_CACHE_DIR``). A program is
compiled once per machine, whichever clone or worktree runs the tests; entries are
keyed by the program and the JAX/XLA versions, so a changed program compiles anew."""

import os

import jax

jax.config.update("jax_enable_x64", True)

import nesjax  # noqa: E402
from nesjax.config import CACHE_ENV, default_cache_dir  # noqa: E402

os.environ[CACHE_ENV] = str(default_cache_dir())  # subprocesses use the same one

nesjax.configure()
# Start the backend now: one CPU device per test process, whatever a test runs first
# (the CLI's in-process main() asks for one device per core while it still can, and a
# map's lockstep lanes are grouped per device).
jax.devices()
# emd, imported plainly, reconfigures logging and closes every handler (absl's closes
# the captured stderr it was made with); nesjax imports it without that, and first.
import nesjax.analysis  # noqa: E402

nesjax.analysis._emd()


def pytest_xdist_auto_num_workers(config):
    """-n auto: one worker per core, at most 4 (each holds its own JAX runtime)."""
    return max(1, min(os.cpu_count() or 1, 4))
