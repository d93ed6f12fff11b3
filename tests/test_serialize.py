"""System files: every structure, attachment and load round-trips through
``to_dict`` / JSON / ``from_dict`` to the same system (same E_NES), bad files are
errors naming what is wrong, and the command line runs a system file."""

import json
import subprocess
import sys

import numpy as np
import pytest

import nesjax as nj

SYSTEMS = {
    "paper beam": nj.Params().to_system(n_modes=3),
    "oscillator + NES + impulse": nj.System(structure=nj.Oscillator(1.0, 1.0, 0.002),
                                            nes=[nj.NES(mass=0.05, alpha=1.0, damping=0.01, at="x")],
                                            loads=[nj.Impulse(impulse=2.0, at="x")]),
    "chain, two NES, spring, pulses": nj.System(
        structure=nj.Chain(masses=[1.0, 2.0], stiffnesses=[1.0, 3.0], dampings=[0.01, 0.02]),
        nes=[nj.NES(mass=0.05, alpha=2.0, damping=0.02, at="x1"), nj.NES(mass=0.02, at="x2", linear_stiffness=0.1)],
        springs=[nj.CubicSpring(alpha=0.5, at="x2")],
        loads=[nj.HalfSine(1.0, 0.5, "x1"), nj.Rectangular(0.3, 1.0, "x2", start=0.5),
               nj.Sampled(t=[0.0, 1.0, 2.0], f=[0.0, 1.0, 0.0], at="x1")]),
    "pinned and cantilever": nj.System(structure=nj.PinnedBeam(damping=0.01, n_modes=3), nes=[nj.NES(at=0.2)],
                                       loads=[nj.Harmonic(amplitude=1.0, omega=5.0, at=0.1, duration=2.0)]),
    "cantilever, initial conditions": nj.System(structure=nj.CantileverBeam(damping=0.01, n_modes=2),
                                                nes=[nj.NES(at="tip")],
                                                loads=[nj.InitialConditions(velocity=[1.0, 0.0, 0.0])]),
    "matrices": nj.System(structure=nj.MatrixStructure(np.eye(2), 0.01 * np.eye(2), np.array([[2.0, -1], [-1, 2]]),
                                                       points={"a": [1.0, 0.0], "b": [0.0, 1.0]}),
                          nes=[nj.NES(mass=0.05, alpha=1.0, damping=0.01, at="b")],
                          loads=[nj.Impulse(impulse=1.0, at="a")]),
}  # fmt: skip


@pytest.mark.parametrize("name", list(SYSTEMS))
@pytest.mark.slow
def test_round_trip_through_json_gives_the_same_system(name, tmp_path):
    system = SYSTEMS[name]
    data = system.to_dict()
    assert data["format"] == "nesjax-system/1"
    back = nj.System.from_dict(json.loads(json.dumps(data)))
    assert back.to_dict() == data
    path = nj.save_system(system, tmp_path / "s.json")
    again = nj.load_system(path)
    assert again.to_dict() == data
    a = nj.simulate(system, t_end=3.0, estimate=False)
    b = nj.simulate(again, t_end=3.0, estimate=False)
    assert float(a.e_nes) == float(b.e_nes)


@pytest.mark.parametrize("change, needle", [
    (lambda d: d.update(format="nesjax-system/9"), "format"),
    (lambda d: d["structure"].update(type="Bridge"), "unknown type 'Bridge'"),
    (lambda d: d["nes"][0].update(colour="red"), r"nes\[0\]: unknown field"),
    (lambda d: d["loads"][0].update(impulse="x"), r"loads\[0\]"),
    (lambda d: d.pop("structure"), "no 'structure'"),
    (lambda d: d.update(extra=1), "unknown key"),
], ids=["format", "type", "field", "value", "structure", "key"])  # fmt: skip
def test_bad_descriptions_are_named(change, needle):
    data = SYSTEMS["oscillator + NES + impulse"].to_dict()
    change(data)
    with pytest.raises(ValueError, match=needle):
        nj.System.from_dict(data)


def test_bad_files_are_named(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="is not JSON"):
        nj.load_system(bad)
    with pytest.raises(ValueError, match=r"\.json"):
        nj.save_system(SYSTEMS["matrices"], tmp_path / "s.txt")


@pytest.mark.slow
def test_cli_simulate_runs_a_system_file(tmp_path):
    system = SYSTEMS["oscillator + NES + impulse"]
    path = nj.save_system(system, tmp_path / "lo.json")
    r = subprocess.run([sys.executable, "-m", "nesjax.cli", "simulate", "--system", str(path), "--t-end", "50",
                        "--json"], capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["system"] == system.to_dict()
    assert out["e_nes"] == pytest.approx(float(nj.simulate(system, t_end=50.0).e_nes), abs=1e-12)
    r = subprocess.run([sys.executable, "-m", "nesjax.cli", "simulate", "--system", str(path), "--alpha", "3"],
                       capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 2 and "drop --alpha" in r.stderr


def _cli_json(capsys, *argv):
    from nesjax.cli import main

    assert main(list(argv)) == 0
    return json.loads(capsys.readouterr().out)


def test_cli_modes_map_optimize_fep_take_a_system_file(tmp_path, capsys):
    """Every command that studies a model takes ``--system FILE``; each result equals
    the library call on the loaded system."""
    system = SYSTEMS["oscillator + NES + impulse"]
    path = str(nj.save_system(system, tmp_path / "lo.json"))
    out = _cli_json(capsys, "modes", "--system", path, "--with-nes", "--json")
    np.testing.assert_allclose(out["omega"], np.asarray(nj.natural_frequencies(system, with_nes=True)), rtol=1e-12)
    assert out["system"] == system.to_dict()
    out = _cli_json(capsys, "map", "--system", path, "--axis", "nes[0].alpha=0.5:2:3", "--t-end", "30", "--json",
                    "--quiet")  # fmt: skip
    ds = nj.efficiency_map(system, {"nes[0].alpha": np.linspace(0.5, 2.0, 3)}, t_end=30.0, progress=False)
    assert out["n_points"] == 3 and out["e_nes_max"] == pytest.approx(float(ds.e_nes.max()), abs=1e-12)
    out = _cli_json(capsys, "optimize", "--system", path, "--steps", "1", "--starts", "2", "--t-end", "10",
                    "--json", "--quiet")  # fmt: skip
    assert set(out["design"]) == {"nes[0].mass", "nes[0].alpha", "nes[0].damping"}  # a named point: no position
    out = _cli_json(capsys, "fep", "--system", path, "--modes", "1", "--energy", "1e-4:1e-1", "--n-points", "10",
                    "--json", "--quiet")  # fmt: skip
    assert out["branches"][0]["linear_frequency"] == pytest.approx(1.0, rel=1e-9)  # the oscillator's sqrt(k/m)


def test_cli_optimize_asks_for_a_design_beyond_an_nes(tmp_path, capsys):
    from nesjax.cli import main

    system = nj.System(nj.Oscillator(), nes=[nj.PolynomialNES(mass=0.05, k1=-0.02, k3=1.0, at="x")],
                       loads=[nj.Impulse(impulse=1.0, at="x")])  # fmt: skip
    path = str(nj.save_system(system, tmp_path / "bistable.json"))
    assert main(["optimize", "--system", path, "--quiet"]) == 2
    assert "name the leaves to optimise" in capsys.readouterr().err
