"""The companion command as a user runs it: real processes, real files, exit codes."""

import json
import subprocess
import sys

import pytest

from tests.conftest import EXAMPLES

PAPER = str(EXAMPLES / "paper_section4.yaml")


def run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "companion.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=120)


def write(tmp_path, text, name="swarm.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def test_config_schema_prints_json_schema():
    r = run("config", "schema")
    assert r.returncode == 0
    assert json.loads(r.stdout)["title"] == "SwarmConfig"


def test_config_check_accepts_the_paper_config():
    r = run("config", "check", PAPER)
    assert r.returncode == 0 and "4 agents" in r.stdout


def test_config_check_lists_every_problem_and_exits_2(tmp_path, paper_yaml):
    bad = write(tmp_path, paper_yaml.replace("k21: 0.2", "k21: x").replace("T: 0.05", "T: -1"))
    r = run("config", "check", bad)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert "gains.k21" in r.stderr and "T:" in r.stderr


def test_check_on_the_paper_says_theorem_does_not_apply_but_stable():
    r = run("check", "--config", PAPER)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "[FAIL] k11 = 0: k11 = -5" in r.stdout
    assert "Theorem 1 does not apply" in r.stdout
    assert "=> stable" in r.stdout
    assert "d_max" in r.stdout and "= 2" in r.stdout


def test_check_with_k11_zero_says_theorem_holds(tmp_path, paper_yaml):
    r = run("check", "--config", write(tmp_path, paper_yaml.replace("k11: -5.0", "k11: 0.0")))
    assert r.returncode == 0
    assert "Theorem 1 holds" in r.stdout and "PASS: Theorem 1 holds" in r.stdout


def test_check_json_reports_numbers(tmp_path):
    r = run("check", "--config", PAPER, "--json")
    data = json.loads(r.stdout)
    assert data["passed"] is True and data["theorem1"]["holds"] is False
    assert 0 < data["numeric"]["rho_period"] < 1
    assert data["suggestion"]["k11"] == 0.0


def test_check_fails_a_schedule_without_spanning_tree(tmp_path, paper_yaml):
    text = paper_yaml
    for g in ("G1", "G2", "G3"):
        text = text.replace(f"- {{graph: {g}, duration: 2.5}}", "- {graph: G4, duration: 2.5}")
    r = run("check", "--config", write(tmp_path, text))
    assert r.returncode == 1
    assert "FAIL: the union of the graphs over a schedule period has no spanning tree" in r.stdout


def test_check_fails_unstable_gains_with_reason(tmp_path, paper_yaml):
    r = run("check", "--config", write(tmp_path, paper_yaml.replace("k12: -1.0", "k12: 1.0")))
    assert r.returncode == 1
    assert "FAIL: the closed loop is unstable" in r.stdout
    assert "Algorithm 1 suggests" in r.stdout


def test_check_fails_the_literal_circle_on_feasibility(tmp_path, paper_yaml):
    r = run("check", "--config", write(tmp_path, paper_yaml.replace("sampling: exact", "sampling: literal")))
    assert r.returncode == 1
    assert "does not meet the feasibility condition (10)" in r.stdout


@pytest.mark.parametrize("args", [("check", "--config", "missing.yaml"), ("config", "check", "missing.yaml")])
def test_missing_config_exits_2_without_traceback(tmp_path, args):
    r = run(*args, cwd=tmp_path)
    assert r.returncode == 2 and "no such file" in r.stderr and "Traceback" not in r.stderr


def test_bad_config_prints_one_error_line(tmp_path, paper_yaml):
    bad = write(tmp_path, paper_yaml.replace("k21: 0.2", "k21: x").replace("k22: 0.4", "k22: y"))
    r = run("check", "--config", bad)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "and 1 more problem" in r.stderr


def test_no_command_prints_help_and_exits_2():
    r = run()
    assert r.returncode == 2 and "usage" in r.stderr


@pytest.mark.parametrize("command", [("check", "--config"), ("config", "check")])
def test_k11_zero_warns_that_the_formation_centre_is_free_to_drift(tmp_path, paper_yaml, command):
    r = run(*command, write(tmp_path, paper_yaml.replace("k11: -5.0", "k11: 0.0")))
    assert r.returncode == 0, r.stdout + r.stderr  # a warning, not a failure
    (line,) = [ln for ln in r.stdout.splitlines() if ln.startswith("WARNING: ")]
    assert "k11 = 0" in line and "free to drift" in line and "common offset h_R" in line
    assert "k12 = -1 < 0 alone only anchors the velocity" in line
    assert "To anchor it, give k11 a small negative value, e.g. k11 = -0.25" in line and "stable" in line


@pytest.mark.parametrize("command", [("check", "--config"), ("config", "check")])
def test_no_drift_warning_when_k11_anchors_the_centre(command):
    r = run(*command, PAPER)
    assert r.returncode == 0 and "WARNING" not in r.stdout


def test_check_json_lists_the_drift_warning(tmp_path, paper_yaml):
    r = run("check", "--config", write(tmp_path, paper_yaml.replace("k11: -5.0", "k11: 0.0")), "--json")
    (w,) = json.loads(r.stdout)["warnings"]
    assert "free to drift" in w
