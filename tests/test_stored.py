"""Stored programs (``nesjax.engine.stored``): the same numbers as the plain jit, bit
for bit; a fresh process finds the artifact; what the key cannot cover is not stored."""

import json
import subprocess
import sys

import jax
import numpy as np
import pytest

import nesjax as nj
from nesjax.engine import stored
from nesjax.physics.tree import physics_dataclass


def _lo_nes(alpha=1.0, structure=None):
    return nj.System(structure=structure or nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.05),
                     nes=[nj.NES(mass=0.05, alpha=alpha, damping=0.01, at="x")],
                     loads=[nj.HalfSine(amplitude=2.0, period=0.5, at="x")])  # fmt: skip


def _leaves(sol) -> dict:
    paths = jax.tree_util.tree_flatten_with_path(sol)[0]
    return {jax.tree_util.keystr(p): np.asarray(v) for p, v in paths}


def _assert_same(a, b):
    la, lb = _leaves(a), _leaves(b)
    assert la.keys() == lb.keys()
    for k in la:
        np.testing.assert_array_equal(la[k], lb[k], err_msg=k)


@pytest.mark.parametrize("kw", [dict(), dict(estimate=False), dict(n_samples=50)], ids=["defaults", "one-run", "series"])
def test_a_stored_program_gives_the_plain_programs_numbers_bit_for_bit(kw, monkeypatch):
    """The default run (estimate, companion, refinement rounds), one run, and a run
    with a time series: every field of the Solution identical with stored programs
    and without them."""
    assert stored.directory() is not None  # the suite runs with a persistent cache
    system = _lo_nes()
    with_store = nj.simulate(system, t_end=30.0, **kw)
    monkeypatch.setenv(stored.ENV, "0")
    assert stored.directory() is None
    plain = nj.simulate(system, t_end=30.0, **kw)
    _assert_same(with_store, plain)


def test_a_lockstep_batch_through_stored_programs_matches_the_plain_one(monkeypatch):
    system = _lo_nes(alpha=np.array([0.5, 1.0, 2.0]))
    with_store = nj.simulate(system, t_end=30.0, lockstep=True)
    monkeypatch.setenv(stored.ENV, "0")
    _assert_same(with_store, nj.simulate(system, t_end=30.0, lockstep=True))


@pytest.mark.parametrize("wrt", [("nes[0].alpha", "nes[0].damping"), ("structure.stiffness", "nes[0].alpha")],
                         ids=["written-out", "jvp"])  # fmt: skip
def test_gradient_programs_are_stored_and_give_the_plain_programs_numbers(wrt, monkeypatch):
    """Both forward modes (the written-out NES tangents, jvp through the loop for any
    other leaf) run through a stored program, compiled with the same options: the
    run and every derivative identical to the plain jit's, bit for bit."""
    system = _lo_nes()
    sol, grads = nj.e_nes_and_grad(system, wrt=wrt, t_end=30.0)
    name = "written_out_gradients" if wrt[0].startswith("nes") else "jvp_gradients"
    assert list(stored.directory().glob(f"{name}-*.bin"))
    monkeypatch.setenv(stored.ENV, "0")
    plain, plain_grads = nj.e_nes_and_grad(system, wrt=wrt, t_end=30.0)
    np.testing.assert_array_equal(np.asarray(sol), np.asarray(plain))
    for leaf in wrt:
        np.testing.assert_array_equal(np.asarray(grads[leaf]), np.asarray(plain_grads[leaf]), err_msg=leaf)


_FRESH = """
import json, sys
import nesjax as nj
from nesjax.engine import stored
nj.configure(compilation_cache=sys.argv[1])
exported = []
real = stored._export
stored._export = lambda *a: exported.append(1) or real(*a)
system = nj.System(structure=nj.Oscillator(mass=1.0, stiffness=1.0, damping=0.05),
                   nes=[nj.NES(mass=0.05, alpha=1.0, damping=0.01, at="x")],
                   loads=[nj.HalfSine(amplitude=2.0, period=0.5, at="x")])
sol = nj.simulate(system, t_end=30.0, estimate=False)
print("RESULT" + json.dumps({"exported": len(exported), "e_nes": float(sol.e_nes),
                             "files": len(list(stored.directory().glob("*.bin")))}))
"""


def _fresh(cache) -> dict:
    out = subprocess.run([sys.executable, "-c", _FRESH, str(cache)], capture_output=True, text=True, check=True)
    return json.loads([ln for ln in out.stdout.splitlines() if ln.startswith("RESULT")][0][6:])


@pytest.mark.slow
def test_a_fresh_process_loads_the_program_an_earlier_one_stored(tmp_path):
    """The first process exports the program and writes it in its compilation
    cache's directory; the second loads it (no export: no trace) and gives the same number."""
    first, second = _fresh(tmp_path / "cache"), _fresh(tmp_path / "cache")
    assert (first["exported"], first["files"]) == (1, 1)
    assert (second["exported"], second["files"]) == (0, 1)
    assert second["e_nes"] == first["e_nes"]
    # a damaged artifact is made again, not trusted
    (artifact,) = (tmp_path / "cache" / "nesjax-programs").glob("*.bin")
    artifact.write_bytes(b"not a program")
    third = _fresh(tmp_path / "cache")
    assert third["exported"] == 1 and third["e_nes"] == first["e_nes"]


@physics_dataclass
class _MyOscillator(nj.Oscillator):
    """A user's own structure: its code is not nesjax's, so the key cannot cover it."""


def test_inputs_that_refer_to_code_outside_nesjax_are_not_stored():
    nesjax_only = jax.tree_util.tree_structure(_lo_nes())
    assert stored._trusted_pickle((nesjax_only, ("static", 1))) is not None
    users = jax.tree_util.tree_structure(_lo_nes(structure=_MyOscillator(mass=1.0, stiffness=1.0, damping=0.05)))
    assert stored._trusted_pickle(users) is None  # tests.test_stored is not nesjax
    sol = nj.simulate(_lo_nes(structure=_MyOscillator(mass=1.0, stiffness=1.0, damping=0.05)), t_end=30.0, estimate=False)  # runs, with the plain jit
    assert float(sol.e_nes) == float(nj.simulate(_lo_nes(), t_end=30.0, estimate=False).e_nes)
    assert stored._trusted_pickle(lambda x: x) is None


def test_the_key_changes_with_what_the_trace_depends_on():
    leaves, treedef = jax.tree_util.tree_flatten(_lo_nes())
    base = stored._key("p", leaves, treedef, ("static", 1))
    assert base == stored._key("p", leaves, treedef, ("static", 1))
    assert base != stored._key("p", leaves, treedef, ("static", 2))  # the static options
    assert base != stored._key("q", leaves, treedef, ("static", 1))  # the program
    assert base != stored._key("p", [np.zeros(3)] + leaves[1:], treedef, ("static", 1))  # a shape
    assert base != stored._key("p", [np.float32(1.0)] + leaves[1:], treedef, ("static", 1))  # a dtype
    other = jax.tree_util.tree_structure(nj.System(structure=nj.Oscillator()))
    assert base != stored._key("p", leaves, other, ("static", 1))  # the tree and its static fields


def test_the_least_recently_used_artifacts_go_beyond_the_size_limit(tmp_path, monkeypatch):
    import os

    for i, age in enumerate([30, 10, 20]):  # seconds ago
        path = tmp_path / f"p{i}.bin"
        path.write_bytes(b"x" * 100)
        os.utime(path, (path.stat().st_atime, path.stat().st_mtime - age))
    monkeypatch.setattr(stored, "MAX_BYTES", 250)
    stored._evict(tmp_path)
    assert sorted(p.name for p in tmp_path.glob("*.bin")) == ["p1.bin", "p2.bin"]  # p0, the oldest, went


def test_an_unknown_stored_programs_setting_is_named_before_any_run(monkeypatch):
    monkeypatch.setenv(stored.ENV, "maybe")
    with pytest.raises(ValueError, match="NESJAX_STORED_PROGRAMS must be unset, 1/on or 0/off, got 'maybe'"):
        nj.simulate(_lo_nes(), t_end=30.0, estimate=False)
    monkeypatch.setenv(stored.ENV, "OFF")
    assert stored.directory() is None
