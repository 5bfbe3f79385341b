"""The real-PX4 tier's harness: its pure parts here, the flight itself when PX4_SITL is set."""

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from companion.config import ConfigError, load_config
from sim_harness import sitl
from sim_harness.cli import main as harness_main


ROOT = Path(__file__).resolve().parents[2]
SITL_EXAMPLE = ROOT / "examples" / "sitl4_mocap.yaml"


def test_px4_build_says_how_to_point_at_one(monkeypatch):
    monkeypatch.delenv("PX4_SITL", raising=False)
    with pytest.raises(sitl.SitlError, match="set PX4_SITL"):
        sitl.px4_build(None)


def test_px4_build_names_what_is_missing(tmp_path):
    (tmp_path / "bin").mkdir()
    with pytest.raises(sitl.SitlError, match="bin/px4 is missing"):
        sitl.px4_build(tmp_path)


def test_sitl_command_without_px4_is_one_clear_error(monkeypatch, capsys):
    monkeypatch.delenv("PX4_SITL", raising=False)
    assert harness_main(["sitl", "--config", str(SITL_EXAMPLE), "--out", "unused"]) == 2
    err = capsys.readouterr().err
    assert "PX4_SITL" in err and "Traceback" not in err


def test_enu_to_geodetic_is_a_local_tangent_plane():
    origin = (47.397742, 8.545594, 489.4)
    lat, lon, alt = sitl.enu_to_geodetic([10.0, 20.0, 1.5], origin)
    # 20 m north = 20 / R rad of latitude; 10 m east, scaled by cos(lat0)
    assert lat - origin[0] == pytest.approx(math.degrees(20.0 / sitl.EARTH_RADIUS))
    assert (lon - origin[1]) * math.cos(math.radians(origin[0])) == pytest.approx(
        math.degrees(10.0 / sitl.EARTH_RADIUS))
    assert alt == pytest.approx(490.9)


def test_spawn_points_take_the_configs_initial_positions():
    cfg = load_config(SITL_EXAMPLE)
    pts = sitl.spawn_points(cfg)
    assert pts.shape == (4, 3)
    assert pts[:, :2].tolist() == [[-2.25, -2.5], [-0.75, -2.5], [0.75, -2.5], [2.25, -2.5]]
    assert np.all(pts[:, 2] == 0.0)


def test_the_ekf_origin_is_at_altitude_zero_and_the_bridge_keeps_sihs_home(tmp_path):
    # with SIH's 489 m as the EKF origin's altitude, a mocap outage reset EKF2's z by +489 m and PX4's Hold
    # climbed to 5-7 m (README); the bridge's ENU frame still needs SIH's home altitude
    cfg = load_config(SITL_EXAMPLE)
    home = (47.397742, 8.545594, 489.4)
    data = sitl.derive_sitl_config(cfg, tmp_path, 7447, home, tls=False)
    assert data["vehicle"]["ekf_origin"]["altitude"] == 0.0
    assert data["vehicle"]["ekf_origin"]["latitude"] == home[0]
    assert data["mocap"]["bridge"]["origin"][2] == home[2]


def test_the_daemons_forward_vision_positions_unless_the_config_asks_for_vision_odometry(tmp_path):
    cfg = load_config(SITL_EXAMPLE)
    home = (47.397742, 8.545594, 489.4)
    assert sitl.derive_sitl_config(cfg, tmp_path, 7447, home, tls=False)["vehicle"]["mocap_forward"] == \
        "vision_position"
    odo = cfg.model_copy(update={"vehicle": cfg.vehicle.model_copy(update={"mocap_forward": "vision_odometry"})})
    assert sitl.derive_sitl_config(odo, tmp_path, 7447, home, tls=False)["vehicle"]["mocap_forward"] == \
        "vision_odometry"
    none = cfg.model_copy(update={"vehicle": cfg.vehicle.model_copy(update={"mocap_forward": "none"})})
    assert sitl.derive_sitl_config(none, tmp_path, 7447, home, tls=False)["vehicle"]["mocap_forward"] == \
        "vision_position"  # SITL's EKF2 has no other position source


def test_a_bridge_that_exits_ends_the_wait_at_once_with_its_error(tmp_path):
    # a second run beside a first: its bridge cannot bind 14550 and exits; the harness had waited 90 s for
    # the agents and then said only "timed out"
    import asyncio
    import subprocess
    import sys

    cfg = load_config(SITL_EXAMPLE)
    swarm = sitl.SitlSwarm(cfg, tmp_path / "out", tmp_path, (47.397742, 8.545594, 489.4),
                           sitl.spawn_points(cfg), tls=False)
    error = "companion: error: mocap-bridge: cannot listen on udpin:0.0.0.0:14550: Address already in use"
    with open(tmp_path / "out" / "bridge.log", "w") as log:
        swarm.bridge = subprocess.Popen([sys.executable, "-c", f"print({error!r}); raise SystemExit(1)"],
                                        stdout=log)
    swarm.bridge.wait(30)
    try:  # SitlError, not the TimeoutError that the whole wait would end in
        with pytest.raises(sitl.SitlError, match=r"mocap bridge \(exit 1: .*Address already in use\)"):
            asyncio.run(swarm.wait_for(lambda view: False, 60.0))
    finally:
        swarm.close()


def test_hover_wander_is_the_rms_distance_from_the_mean():
    t = np.linspace(0, 10, 1001)
    p = np.zeros((t.size, 3))
    p[:, 0] = 0.1 * np.sin(2 * np.pi * t)  # rms 0.1 / sqrt 2
    assert sitl.hover_wander(t, p, 0.0, 10.0) == pytest.approx(0.1 / math.sqrt(2), rel=1e-2)
    assert math.isnan(sitl.hover_wander(t, p, 20.0, 30.0))


def _hovering_truth(cfg, t0, seconds, wobble):
    """Each agent still at its own point; agent 1 wobbles along x by ``wobble`` m at 0.5 Hz."""
    truth = sitl.Truth(cfg)
    t = t0 + np.arange(0.0, seconds, 0.02)
    for m, a in enumerate(cfg.agents):
        x = 2.0 * m + (wobble * np.sin(np.pi * (t - t0)) if m == 0 else 0.0)
        truth.samples[a.id].extend(zip(t, x + 0 * t, 0 * t - 1.0, 0 * t + 1.2))
    return truth


def test_the_hover_floor_of_still_agents_is_zero():
    cfg = load_config(SITL_EXAMPLE)
    floor = sitl.hover_floor(cfg, _hovering_truth(cfg, 500.0, 8.0, 0.0), 500.0, 508.0)
    assert floor["max"] < 1e-9


def test_the_hover_floor_sums_position_about_the_mean_and_velocity_of_a_wobbling_agent():
    cfg = load_config(SITL_EXAMPLE)
    a, w = 0.05, np.pi  # x = a sin(w t): position rms a / sqrt 2, velocity a w cos(w t)
    floor = sitl.hover_floor(cfg, _hovering_truth(cfg, 500.0, 8.0, a), 500.0, 508.0)
    # sqrt(a^2 sin^2 + a^2 w^2 cos^2) peaks at a w (velocity by central differences: ~0.4 % low)
    assert floor["max"] == pytest.approx(a * w, rel=0.02)
    t = np.arange(0.0, 8.0, cfg.T)
    expected_mean = np.mean(np.sqrt((a * np.sin(w * t)) ** 2 + (a * w * np.cos(w * t)) ** 2))
    assert floor["mean"] == pytest.approx(expected_mean, rel=0.03)


def test_the_hover_floor_without_truth_is_nan():
    cfg = load_config(SITL_EXAMPLE)
    floor = sitl.hover_floor(cfg, sitl.Truth(cfg), 500.0, 508.0)
    assert math.isnan(floor["mean"]) and math.isnan(floor["max"])


def test_formation_errors_of_a_truth_that_flies_h_exactly_are_zero():
    cfg = load_config(SITL_EXAMPLE)
    truth = sitl.Truth(cfg)
    from companion.core.formation import sample
    from companion.scenario import build

    sc = build(cfg)
    epoch = 1000.0
    kappa = np.arange(0, 400)
    h = sample(sc.formation, kappa, cfg.T, exact=False)
    for m, a in enumerate(cfg.agents):
        for n, kk in enumerate(kappa):
            truth.samples[a.id].append((epoch + kk * cfg.T, *h.hp[n, m], 1.2))
    tk, df, dfr, P, hp = sitl.formation_errors(cfg, truth, epoch, epoch + 19.0, list(range(cfg.n)))
    inner = (tk > 1.0) & (tk < 18.0)
    assert np.nanmax(df[inner]) < 0.02  # velocity by differences of the truth: small, not 0
    assert np.nanmax(dfr[inner]) < 0.02
    # the same truth scored against permuted slots is far off
    _, df2, _, _, _ = sitl.formation_errors(cfg, truth, epoch, epoch + 19.0, [1, 0, 2, 3])
    assert np.nanmin(df2[inner]) > 1.0


SIH_OVERLAY = ROOT / "examples" / "overlays" / "sih.yaml"
PAPER_EXPERIMENT1 = ROOT / "examples" / "paper_experiment1.yaml"


def test_an_overlay_goes_into_the_sections_it_names_and_leaves_the_rest(tmp_path):
    cfg = load_config(PAPER_EXPERIMENT1)
    over = tmp_path / "o.yaml"
    over.write_text("control: {drag: 0.7}\nmocap: {bridge: {rate_hz: 40}}\n")
    out = sitl.apply_overlay(cfg, over)
    assert out.control.drag == 0.7
    assert out.control.mode == cfg.control.mode and out.control.kp == cfg.control.kp  # the rest of control kept
    assert out.mocap.bridge.rate_hz == 40 and out.mocap.rate_hz == cfg.mocap.rate_hz
    assert out.gains == cfg.gains and out.agents == cfg.agents


def test_the_sih_overlay_is_the_sitl_examples_own_settings():
    """examples/overlays/sih.yaml must not drift from examples/sitl4_mocap.yaml, where its numbers come from."""
    cfg = load_config(SITL_EXAMPLE)
    assert sitl.apply_overlay(cfg, SIH_OVERLAY).model_dump() == cfg.model_dump()
    paper = sitl.apply_overlay(load_config(PAPER_EXPERIMENT1), SIH_OVERLAY)
    assert (paper.control, paper.mocap.velocity_fit) == (cfg.control, cfg.mocap.velocity_fit)


@pytest.mark.parametrize("text, message", [
    ("control: {drag: -1}\n", r"o\.yaml over the config: control\.drag"),
    ("control: {dragg: 1}\n", r"control\.dragg"),
    ("- control\n", r"o\.yaml: an overlay is a mapping of config sections, got list"),
    ("control: [\n", r"o\.yaml:\d+: not valid YAML"),
])
def test_a_bad_overlay_is_an_error_naming_the_file_and_the_key(tmp_path, text, message):
    over = tmp_path / "o.yaml"
    over.write_text(text)
    with pytest.raises(ConfigError, match=message):
        sitl.apply_overlay(load_config(PAPER_EXPERIMENT1), over)


def test_sitl_refuses_a_missing_overlay_before_it_looks_for_px4(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("PX4_SITL", raising=False)
    assert harness_main(["sitl", "--config", str(PAPER_EXPERIMENT1), "--overlay", str(tmp_path / "none.yaml"),
                         "--out", str(tmp_path / "o")]) == 2
    assert "none.yaml: no such file" in capsys.readouterr().err


def test_record_numbers_without_a_formation_in_the_records_is_an_error_entry(tmp_path):
    (tmp_path / "broken.mcap").write_bytes(b"not an mcap file")
    out = sitl.record_numbers(tmp_path, load_config(SITL_EXAMPLE))
    assert set(out) == {"error"} and out["error"]


def test_daemon_log_facts_reads_transitions_and_the_exit_line(tmp_path):
    log = tmp_path / "agent1.log"
    log.write_text("2026 INFO companion[1]: transition: BOOT -> CONNECTED: VehicleConnected in BOOT\n"
                   'x INFO companion[1]: exit: {"ticks": 10, "compute_ms": {"p50": 0.4, "p99": 2.5}}\n')
    facts = sitl.daemon_log_facts(log)
    assert facts["transitions"] == ["BOOT -> CONNECTED: VehicleConnected in BOOT"]
    assert facts["exit"]["compute_ms"]["p99"] == 2.5


@pytest.mark.sitl
@pytest.mark.skipif(not os.environ.get("PX4_SITL"), reason="PX4_SITL is not set: no PX4 SITL build to fly")
def test_four_sih_instances_fly_the_mocap_path_mission(tmp_path):
    """Take-off, 40 s of the paper's switching topology on a 1 m circle at 0.5 rad/s, land: every
    drone, with EKF2 fusing the bridge's ground-truth poses, scored from PX4's ground truth."""
    from sim_harness.swarm import check_realtime

    cfg = load_config(SITL_EXAMPLE)
    try:  # as companion@.service runs them (and the README's --rt): four SIH on two cores starve the rest
        check_realtime(10)
        rt = 10
    except ValueError:
        rt = None
    s = sitl.run(cfg, tmp_path / "sitl", 40.0, make_figures=False, rt_priority=rt)
    assert s["ok"], json.dumps({k: s.get(k) for k in ("error", "failsafes", "exit_codes")})
    # what stock SIH gave in 5 runs (README, 2026-12-21): hover 0.029-0.045 m rms, Df mean 0.225-0.266, max
    # 0.35-0.61; the bounds leave room for a machine whose hypervisor takes a third of it (README: Df 0.6-0.7)
    assert all(w < 0.10 for w in s["hover_wander_rms_m"].values()), s["hover_wander_rms_m"]
    assert math.isfinite(s["Df_hover"]["mean"]) and s["Df_hover"]["max"] >= s["Df_hover"]["mean"], s["Df_hover"]
    assert s["flight"]["Df_mean"] < 0.5 and s["flight"]["velocity_amplitude_agent1"] > 0.3, s["flight"]
    assert np.median(list(s["hover_wander_rms_m"].values())) < 0.06, s["hover_wander_rms_m"]
    assert s["Df"]["mean"] < 0.8 and s["Df"]["max"] < 2.5, s["Df"]
    # the truth kept coming at the bridge's rate through take-off, hover, 40 s of formation and landing (> 60 s)
    rate = cfg.mocap.bridge.rate_hz
    assert all(n > rate * 60 * 0.8 for n in s["samples"].values()), (rate, s["samples"])


def test_the_truth_is_decoded_when_read_and_bad_or_foreign_poses_are_left_out():
    import time

    from companion import keys, wire

    cfg = load_config(SITL_EXAMPLE)
    truth = sitl.Truth(cfg)
    pose = wire.Mocap(sender=2, seq=0, send_time=time.time(), frame=wire.Frame.ENU, meas_time=5.0,
                      position=(1.0, 2.0, 3.0), quaternion=(1.0, 0.0, 0.0, 0.0))
    ned = wire.Mocap(sender=2, seq=1, send_time=time.time(), frame=wire.Frame.NED, meas_time=6.0,
                     position=(1.0, 2.0, 3.0), quaternion=(1.0, 0.0, 0.0, 0.0))
    truth.on_mocap(keys.mocap("sitl4", 2), pose.encode(), time.time())
    truth.on_mocap(keys.mocap("sitl4", 2), ned.encode(), time.time())  # not the shared ENU frame
    truth.on_mocap(keys.mocap("sitl4", 3), pose.encode(), time.time())  # sender is not the key's agent
    truth.on_mocap(keys.mocap("sitl4", 2), b"\x00garbage", time.time())
    assert truth.samples[2] == [(5.0, 1.0, 2.0, 3.0)] and truth.samples[3] == []
    t, p = truth.arrays(2)
    assert list(t) == [5.0] and list(p[0]) == [1.0, 2.0, 3.0]
