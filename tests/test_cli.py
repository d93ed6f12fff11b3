import json
import subprocess
import sys

import pytest

from nesjax.cli import main


def test_modes_json_prints_table1(capsys):
    assert main(["modes", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [round(w, 2) for w in out["omega"][:6]][2:] == [42.12, 72.01, 126.16, 202.98]
    assert out["params"]["k1"] == 150.0


def test_modes_flags_and_plot(tmp_path, capsys):
    png = tmp_path / "fig3.png"
    assert main(["modes", "--k", "20", "--n-modes", "5", "--with-nes", "--xs", "0", "--json", "--plot", str(png)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["params"]["k1"] == out["params"]["k2"] == 20.0 and len(out["omega"]) == 7
    assert png.stat().st_size > 10_000


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["modes", "--ms", "-1"], "'ms'"),
        (["modes", "--xs", "2"], "'xs'"),
        (["modes", "--bogus"], "unrecognized"),
        (["modes", "--k", "3", "--k1", "4"], "--k"),
        (["modes", "--alpha", "abc"], "invalid float"),
    ],
)
@pytest.mark.slow
def test_bad_flags_one_line_exit_2(argv, needle):
    r = subprocess.run([sys.executable, "-m", "nesjax.cli", *argv], capture_output=True, text=True)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr


@pytest.mark.slow
def test_help_everywhere():
    for argv in (["--help"], ["modes", "--help"], ["simulate", "--help"], ["map", "--help"]):
        r = subprocess.run([sys.executable, "-m", "nesjax.cli", *argv], capture_output=True, text=True)
        assert r.returncode == 0 and "usage" in r.stdout


def test_simulate_json_plot_save(tmp_path, capsys):
    png, nc = tmp_path / "fig6.png", tmp_path / "run.nc"
    argv = ["simulate", "--t-end", "2", "--json", "--plot", str(png), "--save", str(nc), "--n-samples", "401"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == 0 and 0 < out["e_nes"] <= out["e_nes_upper"] <= 1
    assert {"input_work", "nes_dissipation", "support_dissipation", "stored_energy", "n_steps", "n_rejected"} <= set(out)
    assert png.stat().st_size > 20_000 and nc.stat().st_size > 1000


def test_simulate_bad_option_exit_2(capsys):
    assert main(["simulate", "--t-end", "-1"]) == 2
    assert "t_end" in capsys.readouterr().err


@pytest.mark.slow
def test_analyze_json_and_figures(tmp_path, capsys):
    argv = ["analyze", "--t-end", "5", "--n-samples", "5001", "--json", "--plot-dir", str(tmp_path)]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    # the Table 3 masks capture most of the signal: less than a quarter is left over
    assert 0 < out["residual_energy"]["beam"] < 0.25 and 0 < out["residual_energy"]["nes"] < 0.25
    assert set(out["orthogonality_index"]) == {"beam", "nes"} and len(out["imf_mean_frequencies"]["nes"]) == 3
    for name in ("fig7_wavelet.png", "fig8_imfs.png", "fig9_instantaneous_frequency.png"):
        assert (tmp_path / name).stat().st_size > 20_000


@pytest.mark.slow
def test_analyze_bad_masks(capsys):
    assert main(["analyze", "--t-end", "1", "--n-samples", "1001", "--masks", "0.1-60"]) == 2
    assert "--masks" in capsys.readouterr().err


def test_map_json_plot_out_mat(tmp_path, capsys):
    png, nc, mat = tmp_path / "fig4.png", tmp_path / "map.nc", tmp_path / "map.mat"
    argv = ["map", "--axis", "alpha=100:1000:3:log", "--axis", "xs=-0.5,0.0,0.4", "--t-end", "1", "--json",
            "--quiet", "--plot", str(png), "--out", str(nc), "--mat", str(mat), "--workers", "1"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n_points"] == 9 and 0 < out["e_nes_min"] <= out["e_nes_max"] <= 1
    assert set(out["best"]) == {"alpha", "xs"}
    assert png.stat().st_size > 10_000 and nc.stat().st_size > 500 and mat.stat().st_size > 200


def test_map_fig5_rule_cli(tmp_path, capsys):
    argv = ["map", "--axis", "alpha=300,900", "--axis", "k=40,200", "--rule", "fig5", "--t-end", "1",
            "--json", "--quiet", "--out", str(tmp_path / "fig5.zarr")]
    assert main(argv) == 0
    assert json.loads(capsys.readouterr().out)["n_points"] == 4
    assert (tmp_path / "fig5.zarr").is_dir()


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["map"], "--axis"),
        (["map", "--axis", "alpha"], "--axis"),
        (["map", "--axis", "alpha=1:2"], "--axis"),
        (["map", "--axis", "alpha=0:2:3:log"], "log axis"),
        (["map", "--axis", "beta=1:2:3"], "unknown axis 'beta'"),
        (["map", "--axis", "alpha=1:2:0"], "--axis"),
        (["map", "--axis", "alpha=100,200", "--out", "x.xlsx"], "give one of .nc, .zarr, .csv"),
        (["map", "--axis", "alpha=100,200", "--rule", "fig9"], "invalid choice"),
    ],
)
@pytest.mark.slow
def test_map_bad_flags_one_line_exit_2(argv, needle):
    r = subprocess.run([sys.executable, "-m", "nesjax.cli", *argv], capture_output=True, text=True)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr
