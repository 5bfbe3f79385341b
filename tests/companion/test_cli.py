"""The companion command as a user runs it: real files, exit codes, its output.

``run`` calls the command's ``main`` in this process (the same argv, exit code, stdout and stderr, without
a Python start-up per case); what only a real process shows (no traceback from ``python -m companion.cli``,
a closed pipe, signals, a profile at exit) has its own tests with ``run_process``."""

import contextlib
import io
import json
import os
import subprocess
import sys

import pytest

from tests.conftest import EXAMPLES

PAPER = str(EXAMPLES / "paper_section4.yaml")


def run(*args, cwd=None):
    """``companion ARGS`` in this process: a CompletedProcess with its exit code, stdout and stderr."""
    from companion.cli import main

    out, err, here = io.StringIO(), io.StringIO(), os.getcwd()
    try:
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(list(args))
            except SystemExit as exc:  # argparse: a usage error (2) or --help (0)
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        os.chdir(here)
    return subprocess.CompletedProcess(["companion", *args], code, out.getvalue(), err.getvalue())


def run_process(*args, cwd=None):
    """``python -m companion.cli ARGS`` as a real process."""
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
    r = run_process(*args, cwd=tmp_path)
    assert r.returncode == 2 and "no such file" in r.stderr and "Traceback" not in r.stderr


def test_bad_config_prints_one_error_line(tmp_path, paper_yaml):
    bad = write(tmp_path, paper_yaml.replace("k21: 0.2", "k21: x").replace("k22: 0.4", "k22: y"))
    r = run("check", "--config", bad)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "and 1 more problem" in r.stderr


def test_no_command_prints_help_and_exits_2():
    r = run_process()
    assert r.returncode == 2 and "usage" in r.stderr


@pytest.mark.parametrize("command", [("check", "--config"), ("config", "check")])
def test_k11_zero_warns_that_the_formation_centre_is_free_to_drift(tmp_path, paper_yaml, command):
    r = run(*command, write(tmp_path, paper_yaml.replace("k11: -5.0", "k11: 0.0")))
    assert r.returncode == 0, r.stdout + r.stderr  # a warning, not a failure
    (line,) = [ln for ln in r.stdout.splitlines() if ln.startswith("WARNING: k11")]  # (and the margin warnings)
    assert "k11 = 0" in line and "free to drift" in line and "common offset h_R" in line
    assert "k12 = -1 < 0 alone only anchors the velocity" in line
    assert "To anchor it, give k11 a small negative value, e.g. k11 = -0.25" in line and "stable" in line


@pytest.mark.parametrize("command", [("check", "--config"), ("config", "check")])
def test_no_drift_warning_when_k11_anchors_the_centre(command):
    r = run(*command, PAPER)
    assert r.returncode == 0 and "WARNING: k11" not in r.stdout and "free to drift" not in r.stdout


def test_check_json_lists_the_drift_warning(tmp_path, paper_yaml):
    r = run("check", "--config", write(tmp_path, paper_yaml.replace("k11: -5.0", "k11: 0.0")), "--json")
    (w,) = [w for w in json.loads(r.stdout)["warnings"] if w.startswith("k11")]
    assert "free to drift" in w


# ------------------------------------------------------------------ physical feasibility


def test_check_fails_a_formation_that_needs_more_tilt_than_the_vehicle_allows(tmp_path, paper_yaml):
    r = run("check", "--config", write(tmp_path, paper_yaml.replace("max_tilt_deg: 50.0", "max_tilt_deg: 45.0")))
    assert r.returncode == 1, r.stdout + r.stderr
    assert "FAIL: formation: circle needs 9.84 m/s^2 (tilt 45.1 deg) but safety.max_tilt_deg is 45.0" in r.stdout
    assert "[FAIL] formation: circle, t = 0-40 s: peak velocity 3.14 m/s (limit 3.5), acceleration 9.84 m/s^2 " \
           "(limit 10.5), tilt 45.1 deg (limit 45)" in r.stdout


def test_check_fails_a_formation_faster_than_max_velocity(tmp_path, paper_yaml):
    r = run("check", "--config", write(tmp_path, paper_yaml.replace("max_velocity: 3.5", "max_velocity: 3.0")))
    assert r.returncode == 1
    assert "FAIL: formation: circle needs 3.14 m/s but safety.max_velocity is 3 m/s" in r.stdout


def test_check_passes_a_formation_the_vehicle_can_fly(tmp_path, paper_yaml):
    r = run("check", "--config", write(tmp_path, paper_yaml.replace("omega: 3.14", "omega: 0.5")))
    assert r.returncode == 0, r.stdout
    assert "[ok] formation: circle, t = 0-40 s: peak velocity 0.50 m/s (limit 3.5), acceleration 0.25 m/s^2 " \
           "(limit 10.5), tilt 1.5 deg (limit 50)" in r.stdout
    assert "WARNING" not in r.stdout


def test_check_warns_when_a_peak_is_within_ten_percent_of_its_limit():
    r = run("check", "--config", PAPER)
    assert r.returncode == 0  # a warning, not a failure
    warned = [ln for ln in r.stdout.splitlines() if ln.startswith("WARNING: formation: circle")]
    assert warned == [
        "WARNING: formation: circle: 9.84 m/s^2 is within 10% of safety.max_acceleration = 10.5 m/s^2 (94% of it): "
        "little left for the feedback",
        "WARNING: formation: circle: 45.1 deg is within 10% of safety.max_tilt_deg = 50 deg (90% of it): "
        "little left for the feedback"]


def test_check_json_reports_the_peaks_and_limits():
    data = json.loads(run("check", "--config", PAPER, "--json").stdout)
    ph = data["physical"]
    (f,) = ph["formations"]
    assert f["name"] == "formation: circle" and f["feasible"] is True and ph["feasible"] is True
    assert f["peak_velocity"] == pytest.approx(3.14, abs=0.01)
    assert f["peak_acceleration"] == pytest.approx(9.84, abs=0.01)
    assert f["peak_tilt_deg"] == pytest.approx(45.08, abs=0.01)
    assert [n["quantity"] for n in f["near"]] == ["acceleration", "tilt_deg"]
    assert ph["limits"] == {"max_velocity": 3.5, "max_acceleration": 10.5, "max_tilt_deg": 50.0,
                            "max_vertical_velocity": None}


def test_check_names_the_sequence_transition_that_cannot_be_flown(tmp_path):
    text = (EXAMPLES / "formation_change.yaml").read_text()
    assert "transition: 4.0" in text
    r = run("check", "--config", write(tmp_path, text.replace("transition: 4.0", "transition: 0.5")))
    assert r.returncode == 1
    assert "FAIL: formation.steps[0] -> [1]: polygon -> line needs" in r.stdout
    assert "[ok] formation.steps[0]: polygon, t = 0-15 s: peak velocity 0.00 m/s" in r.stdout


# -- the check and the gain search with the vehicle model (--plant, tune) ----------------------------------------


def slow_stable(paper_yaml):
    """The paper's swarm with gains that suit the stock vehicle in direct mode, on a 0.5 rad/s circle."""
    return paper_yaml.replace("k11: -5.0, k12: -1.0", "k11: -1.0, k12: -1.5").replace("omega: 3.14", "omega: 0.5")


def test_check_plant_realistic_fails_the_paper_gains_with_the_spectral_radius_and_the_mode():
    r = run("check", "--config", PAPER, "--plant", "realistic")
    assert r.returncode == 1, r.stdout
    fail = [ln for ln in r.stdout.splitlines() if ln.startswith("FAIL: the closed loop with the vehicle")]
    assert len(fail) == 1, r.stdout
    assert "control.mode direct" in fail[0] and "spectral radius over one schedule period = 1.7" in fail[0]
    assert "margin 1 - rho = -0.0027" in fail[0]
    assert "the agents moving together" in fail[0] and "K1 = [-5, -1]" in fail[0]


def test_check_plant_realistic_passes_a_slow_stable_config(tmp_path, paper_yaml):
    r = run("check", "--config", write(tmp_path, slow_stable(paper_yaml)), "--plant", "realistic")
    assert r.returncode == 0, r.stdout
    assert "and so does the check with the vehicle model (margin 1 - rho = 0.000917)" in r.stdout
    assert "predicted on the linear model from the initial states (40 s): Df max over the last 10 s = 0.07" in r.stdout


def test_check_without_plant_leaves_the_vehicle_out():
    r = run("check", "--config", PAPER)
    assert r.returncode == 0 and "Vehicle model check" not in r.stdout


def test_check_plant_file_takes_its_parameters(tmp_path):
    # a vehicle much faster than PX4's stock loop: the paper's gains hold on it
    fast = write(tmp_path, "# fitted\nattitude_time_constant: 0.02\nvel_p_acc: 6.0\nvel_d_acc: 0.0\n", "fast.yaml")
    r = run("check", "--config", PAPER, "--plant", fast)
    assert r.returncode == 0, r.stdout
    assert "attitude_time_constant = 0.02, vel_p_acc = 6, vel_d_acc = 0; the rest stock" in r.stdout


def test_check_plant_rejects_an_unknown_parameter_with_exit_2(tmp_path):
    r = run("check", "--config", PAPER, "--plant", write(tmp_path, "MPC_XY_VEL_P_ACC: 1.8\n", "bad.yaml"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "MPC_XY_VEL_P_ACC: Extra inputs are not permitted" in r.stderr


def test_check_json_reports_the_vehicle_verdict():
    data = json.loads(run("check", "--config", PAPER, "--plant", "realistic", "--json").stdout)
    v = data["vehicle"]
    assert v["stable"] is False and v["mode"] == "direct"
    assert v["margin"] == pytest.approx(-0.0027, abs=1e-4)
    assert v["axes"]["horizontal"]["dominant"]["common_fraction"] > 0.9


def test_check_plant_runs_without_the_simulator_installed(tmp_path):
    blocker = tmp_path / "sim_harness"
    blocker.mkdir()
    (blocker / "__init__.py").write_text("raise ImportError('the drone install has no sim_harness')\n")
    env = {**__import__("os").environ, "PYTHONPATH": str(tmp_path)}
    r = subprocess.run([sys.executable, "-m", "companion.cli", "check", "--config", PAPER, "--plant", "realistic"],
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert "FAIL: the closed loop with the vehicle" in r.stdout


def test_tune_suggests_gains_that_pass_the_check(tmp_path, paper_yaml):
    r = run("tune", "--config", PAPER, "--samples", "40", "--rounds", "1")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "config's gains k11 = -5, k12 = -1, k21 = 0.2, k22 = 0.4: UNSTABLE on the vehicle model" in r.stdout
    assert "predicted margin 1 - rho = " in r.stdout and "predicted Df (max over the last 10 s) = " in r.stdout
    line = next(ln for ln in r.stdout.splitlines() if ln.strip().startswith("swarm.yaml: gains:"))
    gains = line.split("gains:", 1)[1].strip()
    tuned = paper_yaml.replace("gains: {k11: -5.0, k12: -1.0, k21: 0.2, k22: 0.4}", f"gains: {gains}")
    c = run("check", "--config", write(tmp_path, tuned), "--plant", "realistic")
    assert "and so does the check with the vehicle model" in c.stdout, c.stdout


def test_tune_with_an_unknown_plant_exits_2():
    r = run("tune", "--config", PAPER, "--plant", "nosuch.yaml")
    assert r.returncode == 2 and "no such file" in r.stderr


def test_check_fails_a_tau_above_tau_max_naming_the_lost_edges_and_by_how_much(tmp_path, paper_yaml):
    r = run("check", "--config", write(tmp_path, paper_yaml.replace("    - [1, 2, 1]", "    - [1, 2, 5]")))
    assert r.returncode == 1, r.stdout
    assert ("FAIL: delays: 2 edges of the topology have tau_ij > delays.tau_max = 3 samples: 1 hears 2 with "
            "tau_12 = 5 (2 over), 2 hears 1 with tau_21 = 5 (2 over); such a link is lost (Remark 4") in r.stdout


def test_check_ignores_a_tau_above_tau_max_between_agents_that_never_hear_each_other(tmp_path, paper_yaml):
    r = run("check", "--config", write(tmp_path, paper_yaml.replace("    - [2, 4, 3]", "    - [2, 4, 9]")))
    assert r.returncode == 0, r.stdout


# --------------------------------------------------- the daemon's start-up check


def _daemon(path, *extra):
    r = run("--id", "1", "--config", path, *extra)
    assert "Traceback" not in r.stdout + r.stderr
    return r.returncode, r.stderr


@pytest.fixture
def no_flight(monkeypatch):
    """run_daemon replaced: what the daemon would have been started with, nothing flown."""
    started = []

    def fake(cfg, agent_id, **kw):
        started.append((cfg, agent_id, kw))
        return 0

    monkeypatch.setattr("companion.daemon.run_daemon", fake)
    return started


_REFUSED = {
    "literal sampling": (("sampling: exact", "sampling: literal"),
                         "refusing to fly: the formation does not meet the feasibility condition (10)"),
    "no spanning tree": (("- {graph: G1,", "- {graph: G4,"), ("- {graph: G2,", "- {graph: G4,"),
                         ("- {graph: G3,", "- {graph: G4,"),
                         "refusing to fly: the union of the graphs over a schedule period has no spanning tree"),
    "unstable gains": (("k12: -1.0", "k12: 1.0"), "refusing to fly: the closed loop is unstable: spectral radius"),
    "more tilt than allowed": (("max_tilt_deg: 50.0", "max_tilt_deg: 45.0"),
                               "refusing to fly: formation: circle needs 9.84 m/s^2 (tilt 45.1 deg) but "
                               "safety.max_tilt_deg is 45.0"),
    "formation larger than the geofence": (
        ("  max_velocity: 3.5", "  geofence: {min: [-0.8, -5.0, 0.0], max: [5.0, 5.0, 3.0]}\n  max_velocity: 3.5"),
        "refusing to fly: formation: circle does not fit in safety.geofence (x -0.8..5 m, y -5..5 m): h spans "
        "x -1.00..1.00 m, y -1.00..1.00 m; agent 3's slot at x = -1.00 m, t = 0 s, 0.20 m beyond "
        "safety.geofence.min[0] = -0.8"),
    "tau above tau_max": (("    - [1, 2, 1]", "    - [1, 2, 5]"),
                          "refusing to fly: delays: 2 edges of the topology have tau_ij > delays.tau_max = 3 samples"),
}


@pytest.mark.parametrize("case", list(_REFUSED), ids=list(_REFUSED))
def test_the_daemon_refuses_a_config_that_fails_the_check_with_the_reason_and_exit_2(tmp_path, paper_yaml,
                                                                                    no_flight, case):
    *edits, expected = _REFUSED[case]
    text = paper_yaml
    for old, new in edits:
        assert old in text
        text = text.replace(old, new)
    path = write(tmp_path, text)
    rc, err = _daemon(path)
    assert rc == 2 and not no_flight
    assert f"companion: error: {path}: {expected}" in err
    assert "--force flies it anyway" in err


@pytest.mark.parametrize("edit, expected", [
    (("  max_velocity: 3.5", "  geofence: {min: [5.0, -5.0, 0.0], max: [-5.0, 5.0, 3.0]}\n  max_velocity: 3.5"),
     ":47: safety.geofence.min: must be below safety.geofence.max on every axis, got x: 5 >= -5"),
    (("  max_velocity: 3.5", "  mocap_land_after: 0.2\n  max_velocity: 3.5"),
     ":47: safety.mocap_land_after: 0.2 s must be longer than safety.mocap_timeout = 0.3 s"),
], ids=["geofence min above max", "mocap_land_after below mocap_timeout"])
def test_the_daemon_refuses_a_cross_field_config_error_with_its_line_and_exit_2(tmp_path, paper_yaml,
                                                                                no_flight, edit, expected):
    rc, err = _daemon(write(tmp_path, paper_yaml.replace(*edit)))
    assert rc == 2 and not no_flight
    (line,) = err.splitlines()
    assert line.startswith(f"companion: error: swarm.yaml{expected}")


def test_the_real_daemon_process_refuses_a_failing_config_without_a_traceback(tmp_path, paper_yaml):
    r = run_process("--id", "2", "--config", write(tmp_path, paper_yaml.replace("k12: -1.0", "k12: 1.0")))
    assert r.returncode == 2, r.stderr
    assert "refusing to fly: the closed loop is unstable" in r.stderr and "Traceback" not in r.stderr
    assert r.stdout == ""


def test_the_daemon_with_force_flies_a_failing_config_and_is_told_every_reason(tmp_path, paper_yaml,
                                                                              no_flight):
    rc, err = _daemon(write(tmp_path, paper_yaml.replace("k12: -1.0", "k12: 1.0")), "--force")
    assert rc == 0 and "refusing" not in err
    ((cfg, agent_id, kw),) = no_flight
    assert agent_id == 1 and len(kw["forced"]) == 1 and kw["forced"][0].startswith("the closed loop is unstable")


def test_forced_reasons_are_logged_as_errors_when_the_daemon_starts(monkeypatch, paper_yaml, capsys):
    import logging

    from companion import daemon as D
    from companion.config import parse_config_text
    from companion.logsetup import _HANDLER_MARK

    async def no_run(self):
        return 0

    monkeypatch.setattr(D.Daemon, "run", no_run)
    cfg = parse_config_text(paper_yaml)
    cfg = cfg.model_copy(update={"logging": cfg.logging.model_copy(update={"record": False})})
    try:  # logging.record: false with the config text given (cmd_daemon gives it) must not break the start
        assert D.run_daemon(cfg, 1, config_text=paper_yaml, forced=["the closed loop is unstable: rho 1.2"]) == 0
        err = capsys.readouterr().err
    finally:  # the handler run_daemon installed writes to this test's captured stderr
        root = logging.getLogger()
        for h in [h for h in root.handlers if getattr(h, _HANDLER_MARK, False)]:
            root.removeHandler(h)
    assert "--force: flying a config that fails the start-up check: the closed loop is unstable: rho 1.2" in err


@pytest.mark.parametrize("path", sorted(EXAMPLES.glob("*.yaml")) + [EXAMPLES.parent / "deploy" / "swarm.yaml"],
                         ids=lambda p: p.name)
def test_every_example_config_passes_the_start_up_check_and_starts(path, no_flight):
    rc, err = _daemon(str(path))
    assert rc == 0, err
    ((_cfg, _id, kw),) = no_flight
    assert kw["forced"] == []


def test_output_piped_into_a_reader_that_stops_ends_without_a_traceback():
    import subprocess
    import sys

    p = subprocess.run(f"{sys.executable} -m companion.cli config schema | head -c 10", shell=True,
                       capture_output=True, text=True, timeout=60)
    assert p.stdout == '{\n  "$defs'[:10] and "Traceback" not in p.stderr


def test_the_daemon_with_profile_writes_a_profile_of_its_ticks_at_exit(tmp_path, paper_yaml):
    import pstats
    import signal
    import subprocess
    import time

    cfg = tmp_path / "swarm.yaml"
    cfg.write_text(paper_yaml)  # its records go to tmp_path (the working directory)
    prof = tmp_path / "agent1.prof"
    import threading

    p = subprocess.Popen([sys.executable, "-m", "companion.cli", "--id", "1", "--config", str(cfg), "--profile",
                          str(prof)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    lines, up = [], threading.Event()

    def read() -> None:
        for line in p.stderr:
            lines.append(line)
            if "BOOT -> CONNECTED" in line:  # its loop runs, and SIGTERM is its own to handle
                up.set()
    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    assert up.wait(60), "".join(lines)
    time.sleep(1.0)  # a few dozen ticks on the sim vehicle (no router: nobody else is heard)
    p.send_signal(signal.SIGTERM)
    time.sleep(0.5)
    p.send_signal(signal.SIGTERM)  # on the ground a second one exits at once
    p.wait(timeout=30)
    reader.join(10)
    err = "".join(lines)
    assert p.returncode == 0, err
    assert "Traceback" not in err and f"profile of agent 1 written to {prof}" in err
    calls = {fn: st[1] for (path, _, fn), st in pstats.Stats(str(prof)).stats.items() if path.endswith("daemon.py")}
    assert calls.get("tick", 0) > 0  # its ticks


@pytest.mark.parametrize("edit,ok", [(None, True), (("k11: -5.0", "k11: 0.0"), True),
                                     (("k12: -1.0", "k12: 1.0"), False),
                                     (("sampling: exact", "sampling: literal"), False)],
                         ids=["passing", "k11_zero_warned", "unstable", "infeasible"])
def test_the_daemons_brief_start_up_check_decides_as_the_full_check(paper_yaml, edit, ok):
    from companion.cli import check_report
    from companion.config import parse_config_text

    cfg = parse_config_text(paper_yaml if edit is None else paper_yaml.replace(*edit))
    full, _, passed = check_report(cfg)
    brief, _, brief_passed = check_report(cfg, brief=True)
    assert brief_passed == passed == ok
    assert brief["reasons"] == full["reasons"]


# ------------------------------------------------------------------ the airframe's drag


def test_check_warns_when_control_drag_does_not_pay_the_plants_drag():
    sitl = str(EXAMPLES / "sitl4_mocap.yaml")  # control.drag 1.0
    r = run("check", "--config", sitl, "--plant", "realistic", "--json")  # the stock plant: no drag
    (w,) = [w for w in json.loads(r.stdout)["warnings"] if w.startswith("the plant's drag")]
    assert "drag is 0 1/s and control.drag pays 1 1/s" in w and "run ahead of its reference" in w


def test_check_is_quiet_when_control_drag_pays_the_fitted_plants_drag():
    sitl = str(EXAMPLES / "sitl4_mocap.yaml")
    r = run("check", "--config", sitl, "--plant", str(EXAMPLES / "plants" / "px4_v1.16_sih.yaml"))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "airframe drag 0.9902 1/s; control.drag pays 1 1/s" in r.stdout and "WARNING: the plant's drag" not in r.stdout
