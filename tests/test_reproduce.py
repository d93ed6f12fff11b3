"""``nesjax reproduce``: artefacts, the report, the CLI (a cheap subset here; the whole
run is the README's first command)."""

import pathlib
import re
import subprocess
import sys

import numpy as np
import pytest

from nesjax.cli import main
from nesjax.linear import natural_frequencies
from nesjax.params import Params
from nesjax.reproduce import PAPER_TABLE1, run

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_tables_and_fig3_report(tmp_path):
    done = run(tmp_path, quick=True, only=["table1", "table2", "fig3"], progress=False)
    assert [a.name for a in done] == ["table1", "table2", "fig3"]
    report = (tmp_path / "report.md").read_text()
    # our column is computed by the run: it matches a fresh computation
    w = np.asarray(natural_frequencies(Params()))[:6]
    for j in range(6):
        assert f"| omega_{j + 1} | {PAPER_TABLE1[j]:.2f} | {w[j]:.2f} |" in report
    assert "![fig3](fig3_modes.png)" in report
    for f in ("table1.csv", "table2.csv", "fig3_modes.png", "fig3_modes.csv"):
        assert (tmp_path / f).stat().st_size > 100
    rows = (tmp_path / "table2.csv").read_text().splitlines()
    assert len(rows) == 1 + 15


@pytest.mark.slow
def test_fig6_rows_are_measured(tmp_path):
    (art,) = run(tmp_path, only=["fig6"], progress=False)
    text = " ".join(o for _, _, o, _ in art.rows)
    nums = [float(v) for v in re.findall(r"max D (\d+) %", text)]
    assert len(nums) == 2 and nums[0] > nums[1]  # the first regime holds more energy in the NES
    assert (tmp_path / "fig6_response.png").stat().st_size > 20_000


def test_unknown_artefact_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="fig10"):
        run(tmp_path, only=["fig10"], progress=False)
    assert main(["reproduce", "--only", "fig10", "--out", str(tmp_path), "--quiet"]) == 2


@pytest.mark.slow
def test_cli_and_experiment_script(tmp_path):
    assert main(["reproduce", "--only", "table1", "--out", str(tmp_path / "a"), "--quiet"]) == 0
    assert (tmp_path / "a" / "report.md").exists()
    out = subprocess.run([sys.executable, "experiments/table1.py", "--out", str(tmp_path / "b")], capture_output=True,
                         text=True, check=True, cwd=ROOT)  # fmt: skip
    assert "omega_1: paper 8.74" in out.stdout
    assert (tmp_path / "b" / "table1.csv").exists()

