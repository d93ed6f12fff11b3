"""Test-session setup: x64 (as nesjax's import does) and one persistent compilation
cache for the whole run, shared with the subprocesses the tests start (CLI runs,
worker processes, notebook kernels): a program compiled once is loaded after that."""

import os
import pathlib

import jax

jax.config.update("jax_enable_x64", True)

_CACHE = pathlib.Path(__file__).resolve().parents[1] / ".pytest_cache" / "nesjax-jax"
os.environ.setdefault("NESJAX_CACHE_DIR", str(_CACHE))

import nesjax  # noqa: E402

nesjax.configure()


def pytest_xdist_auto_num_workers(config):
    """-n auto: one worker per core, at most 4 (each holds its own JAX runtime)."""
    return max(1, min(os.cpu_count() or 1, 4))
