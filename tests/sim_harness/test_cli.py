"""sim-harness as a user runs it: real process, real output files."""

import csv
import json
import subprocess
import sys

from tests.conftest import EXAMPLES


def run(*args):
    return subprocess.run([sys.executable, "-m", "sim_harness.cli", *args], capture_output=True, text=True,
                          timeout=300)


def test_run_on_the_embedded_default_writes_summary_csv_and_figures(tmp_path):
    r = run("run", "--out", str(tmp_path), "--duration", "5")
    assert r.returncode == 0, r.stderr
    s = json.loads((tmp_path / "summary.json").read_text())
    for key in ("agents", "T", "steps", "formation_error_initial", "formation_error_final",
                "formation_error_max_last_10s", "feasibility_defect_max", "velocity_amplitude_agent1",
                "input_amplitude_agent1", "delays", "topology"):
        assert key in s
    assert s["steps"] == 100 and s["agents"] == 4
    for fig in ("fig5_positions", "fig6_velocity_agent1", "fig7_input_agent1", "fig8_formation_error"):
        assert (tmp_path / f"{fig}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = list(csv.reader((tmp_path / "trajectory.csv").open()))
    assert rows[0] == ["k", "t", "agent", "px", "py", "vx", "vy", "ux", "uy", "hpx", "hpy", "hvx", "hvy"]
    assert len(rows) == 1 + 100 * 4
    assert rows[1][:3] == ["0", "0.0000", "1"] and float(rows[1][3]) == 0.8


def test_run_3d_config_has_z_columns(tmp_path):
    r = run("run", "--config", str(EXAMPLES / "swarm12_polygon.yaml"), "--out", str(tmp_path), "--duration", "1",
            "--no-figures")
    assert r.returncode == 0, r.stderr
    header = (tmp_path / "trajectory.csv").open().readline().strip().split(",")
    assert header[3:6] == ["px", "py", "pz"] and header[-1] == "hvz"


def test_bad_config_exits_2_with_one_clear_line(tmp_path):
    bad = tmp_path / "swarm.yaml"
    bad.write_text((EXAMPLES / "paper_section4.yaml").read_text().replace("radius: 1.0", "radius: -1"))
    r = run("run", "--config", str(bad), "--out", str(tmp_path / "o"))
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "formation.radius" in r.stderr and "Traceback" not in r.stderr


def test_nonpositive_duration_is_refused(tmp_path):
    r = run("run", "--out", str(tmp_path), "--duration", "0")
    assert r.returncode == 2 and "--duration" in r.stderr


def test_paper_command_meets_every_target(tmp_path):
    r = run("paper", "--out", str(tmp_path))
    assert r.returncode == 0, r.stdout + r.stderr
    report = (tmp_path / "report.md").read_text()
    assert "all targets met" in report and "| NO |" not in report
    for d in ("exact", "literal", "realistic"):
        assert (tmp_path / d / "summary.json").exists()


def test_swarm_failsafes_are_read_from_the_daemon_logs(tmp_path):
    from sim_harness.swarm import daemon_log_facts, failsafes_of

    log = tmp_path / "agent2.log"
    log.write_text("x INFO companion[2]: transition: TAKEOFF -> HOVER: ReachedAltitude in TAKEOFF\n"
                   "x INFO companion[2]: transition: FORMATION -> HOLD: SeparationViolation in FORMATION\n")
    facts = {1: [], 2: daemon_log_facts(log)["transitions"]}
    assert failsafes_of(facts) == {2: ["FORMATION -> HOLD: SeparationViolation in FORMATION"]}


def test_a_peer_hold_after_the_land_command_is_the_end_of_the_mission_not_a_failsafe(tmp_path):
    from datetime import UTC, datetime

    from sim_harness.swarm import daemon_log_facts, failsafes_of

    log = tmp_path / "agent3.log"
    log.write_text(
        "2026-12-21T02:00:00.000Z INFO companion[3]: transition: FORMATION -> HOVER: PeerHold in FORMATION\n"
        "2026-12-21T02:00:10.050Z INFO companion[3]: transition: FORMATION -> HOVER: PeerHold in FORMATION\n"
        "2026-12-21T02:00:10.200Z INFO companion[3]: transition: HOVER -> LANDING: CmdLand in HOVER\n"
        "2026-12-21T02:00:12.000Z INFO companion[3]: transition: LANDING -> HOLD: GeofenceBreach in LANDING\n")
    f = daemon_log_facts(log)
    land_at = datetime(2026, 12, 21, 2, 0, 10, tzinfo=UTC).timestamp()
    got = failsafes_of({3: f["transitions"]}, times={3: f["times"]}, land_at=land_at)
    # the hold before the land counts, the one after it does not, a real failsafe after it does
    assert got == {3: ["FORMATION -> HOVER: PeerHold in FORMATION", "LANDING -> HOLD: GeofenceBreach in LANDING"]}


def test_sigterm_to_the_swarm_harness_stops_every_process_it_started(tmp_path):
    import os
    import signal
    import time

    p = subprocess.Popen([sys.executable, "-m", "sim_harness.cli", "swarm", "--out", str(tmp_path), "--duration",
                          "60", "--no-figures", "--no-tls"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)

    def children() -> set[int]:
        out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(p.pid)], capture_output=True, text=True).stdout
        return {int(x) for x in out.split()}

    try:
        end = time.monotonic() + 60
        while len(children()) < 5 and time.monotonic() < end:  # the router and four daemons
            time.sleep(0.2)
        started = children()
        assert len(started) >= 5
        p.send_signal(signal.SIGTERM)
        p.wait(60)
        alive = set()
        for pid in started:
            try:
                os.kill(pid, 0)
                alive.add(pid)
            except ProcessLookupError:
                pass
        assert alive == set()
    finally:
        if p.poll() is None:
            p.kill()
