"""How nesjax's programs are compiled: ``jit``, ``jax.jit`` with compiler options of
nesjax's own (per program, never the process's ``XLA_FLAGS``: a user's own JAX
programs are left as they are).

On CPU, XLA's newer fusion emitters compile nesjax's long loop bodies about twice as
slowly as its classic emitters, so the gradient programs (the adjoints) ask for the
classic ones (``xla_cpu_use_fusion_emitters=False``): there they ran as fast (the
E_NES gradient of the paper's point: 74 ms either way) and the first gradient's cold
call halved (15.7 s -> 8.4 s); so do the harmonic-balance programs (``nesjax.hb``: the
absorber's first curve compiled in 8.7 s instead of 10.6 s, no slower after compile).
The shooting programs (FRC, FEP) keep XLA's defaults:
the FRC benchmark's tuned-absorber curve took 11.9 s with the classic emitters, 8.3 s
without. The integrator's own
program (``solve_lanes``: ``simulate``, maps, batches) keeps XLA's defaults: its runtime
is the product, and the classic emitters ran the default ``simulate`` 40 % slower and a
map's chunks 8-12 % slower. An XLA that no longer knows the option compiles with its
defaults, and ``NESJAX_COMPILER_OPTIONS=none`` in the environment asks for XLA's
defaults everywhere.
"""

from __future__ import annotations

import functools
import os
from typing import Any

import jax

CPU_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


@functools.cache
def compiler_options() -> dict[str, Any] | None:
    """The options nesjax's programs are compiled with on this backend (None: XLA's
    defaults). Decided at the first compile (the backend must not start at import:
    ``nesjax.configure`` comes first)."""
    choice = os.environ.get("NESJAX_COMPILER_OPTIONS", "").strip().lower()
    if choice not in ("", "none"):
        raise ValueError(f"NESJAX_COMPILER_OPTIONS must be unset or 'none', got {choice!r}")
    if jax.default_backend() != "cpu" or choice == "none":
        return None
    try:
        jax.jit(lambda x: x + 1.0, compiler_options=CPU_OPTIONS).lower(1.0).compile()
    except Exception:  # an XLA without the option: its defaults
        return None
    return dict(CPU_OPTIONS)


def top_level(args) -> bool:
    """Whether a call is outside any JAX transformation (only a top-level ``jax.jit``
    takes compiler options; nested, it is part of its caller's program)."""
    try:
        from jax._src.core import trace_state_clean

        return trace_state_clean()
    except ImportError:  # a JAX without it: a call under a transformation sees tracers
        return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(args))


class _Program:
    """A function ``jax.jit``-ed at its first use with ``compiler_options()`` (called
    inside another transformation: a plain ``jax.jit``, part of that program)."""

    def __init__(self, fun, kwargs: dict):
        functools.update_wrapper(self, fun)
        self._fun, self._kwargs, self._jitted, self._nested = fun, kwargs, None, None

    def _get(self):
        if self._jitted is None:
            self._jitted = jax.jit(self._fun, compiler_options=compiler_options(), **self._kwargs)
        return self._jitted

    def __call__(self, *args, **kwargs):
        if top_level((args, kwargs)):
            return self._get()(*args, **kwargs)
        if self._nested is None:
            self._nested = jax.jit(self._fun, **self._kwargs)
        return self._nested(*args, **kwargs)

    def lower(self, *args, **kwargs):
        return self._get().lower(*args, **kwargs)

    def trace(self, *args, **kwargs):
        return self._get().trace(*args, **kwargs)


def jit(fun=None, **kwargs):
    """``jax.jit`` (same arguments) with nesjax's ``compiler_options()``; usable as
    ``@jit`` and ``@functools.partial(jit, static_argnames=...)``."""
    if fun is None:
        return functools.partial(jit, **kwargs)
    return _Program(fun, kwargs)
