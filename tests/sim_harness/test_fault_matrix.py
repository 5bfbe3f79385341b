"""`sim-harness faults`: real processes over real zenoh with TLS on (the cheap cases; the full matrix is
in the README)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from companion.config import load_config
from sim_harness import fault_matrix



@pytest.mark.slow
def test_the_faults_command_writes_a_passing_row_and_a_figure_per_case(tmp_path):
    out = tmp_path / "faults"
    p = subprocess.run([sys.executable, "-m", "sim_harness.cli", "faults", "--out", str(out),
                        "--case", "forged_command"], capture_output=True, text=True, timeout=240)
    rows = json.loads((out / "faults.json").read_text())
    assert [r["case"] for r in rows] == ["forged_command"]
    assert all(r["ok"] for r in rows), p.stdout + p.stderr
    assert p.returncode == 0
    assert (out / "forged_command.png").stat().st_size > 0
    assert "| forged_command |" in (out / "faults.md").read_text()


def test_an_unknown_case_is_named_with_the_known_ones(tmp_path):
    with pytest.raises(ValueError, match="unknown case.*no_such.*router_killed"):
        fault_matrix.run(load_config(fault_matrix.SCENARIO), tmp_path, ["no_such"])


def test_every_case_has_a_distinct_name_and_an_expected_behaviour():
    names = [c.name for c in fault_matrix.CASES]
    assert len(names) == len(set(names))
    assert all(c.expected and c.fault for c in fault_matrix.CASES)
