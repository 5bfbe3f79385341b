"""The live view (companion.liveview): wire messages published into zenoh come out of its Foxglove
WebSocket server (real router, real view process, a WebSocket client on loopback)."""

from __future__ import annotations

import json
import signal
import struct
import sys
import time

import numpy as np
import pytest

from companion import keys, wire
from companion.liveview import LiveModel, flag_names
from sim_harness.swarm import free_port
from tests.companion.daemon_harness import make_config
from tests.companion.foxglove_ws import FoxgloveClient
from tests.companion.ground_procs import Proc, Publisher, Router, health, state, write_config

pytest.importorskip("foxglove", reason="the live view needs foxglove-sdk (pip install 'companion[view]')")

PREFIX = "paper4"


@pytest.fixture
def router():
    r = Router()
    yield r
    r.close()


@pytest.fixture
def view(tmp_path, router):
    """The view process of a config whose router is ``router``; (proc, websocket port)."""
    port = free_port()
    p = Proc([sys.executable, "-m", "companion.liveview", "--config", str(write_config(tmp_path, router.port)),
              "--port", str(port), "--rate", "20"])
    try:
        p.wait_for(r"live view of swarm 'paper4' \(4 agents\) on ws://localhost:\d+")
        yield p, port
    finally:
        p.close()


def collect(port: int, topics: list[str], until, timeout: float = 10.0) -> dict[str, list[bytes]]:
    """Subscribe to ``topics`` and collect their messages until ``until(got)`` or ``timeout``."""
    got: dict[str, list[bytes]] = {t: [] for t in topics}
    end = time.monotonic() + timeout
    with FoxgloveClient("127.0.0.1", port) as c:
        c.subscribe(topics)
        while time.monotonic() < end and not until(got):
            for topic, _t, data in c.messages(min(0.5, max(0.05, end - time.monotonic()))):
                got[topic].append(data)
                if until(got):
                    break
    return got


def test_a_state_published_into_zenoh_reaches_foxglove_with_its_position(router, view):
    proc, port = view
    pub = Publisher(router.endpoint, lambda: [(keys.state(PREFIX, 1), state(1, (0.5, -0.25, 0.0), (0.1, 0.0, 0.0),
                                                                            k=42))], period=0.05)
    pub.start()
    try:
        got = collect(port, ["/agent/1/state", "/swarm/scene"],
                      until=lambda g: g["/agent/1/state"] and any(b"agent-1" in m for m in g["/swarm/scene"]))
    finally:
        pub.stop()
    assert pub.error is None
    msg = json.loads(got["/agent/1/state"][0])
    assert msg["position"] == {"x": 0.5, "y": -0.25, "z": 0.0} and msg["velocity"]["x"] == pytest.approx(0.1)
    assert msg["mode"] == "hover" and msg["k"] == 42 and msg["name"] == "uav1"
    assert msg["target"] is None  # no START heard: h_i is not known
    scene = next(m for m in got["/swarm/scene"] if b"agent-1" in m)  # foxglove.SceneUpdate, protobuf
    assert struct.pack("<d", 0.5) in scene and struct.pack("<d", -0.25) in scene and b"world" in scene
    assert proc.p.poll() is None


def test_bad_bytes_on_the_state_key_do_not_crash_the_view(router, view):
    proc, port = view
    bad = [b"", b"\x00", b"garbage" * 10, health(1),  # a HEALTH where a STATE belongs
           state(2, (1.0, 1.0, 0.0)),  # agent 2's STATE on agent 1's key
           state(1)[:-3], bytes(range(256))]
    pub = Publisher(router.endpoint, lambda: [(keys.state(PREFIX, 1), b) for b in bad] + [
        (f"{PREFIX}/mocap/1", b"\xff" * 80), (keys.health(PREFIX, 1), b"junk"),
        (keys.state(PREFIX, 3), state(3, (-1.5, 0.75, 0.0)))], period=0.05)
    pub.start()
    try:
        got = collect(port, ["/agent/3/state", "/swarm/df", "/agent/1/state"],
                      until=lambda g: g["/agent/3/state"] and g["/swarm/df"]
                      and sum(json.loads(g["/swarm/df"][-1])["drops"].values()) >= 10)
    finally:
        pub.stop()
    assert json.loads(got["/agent/3/state"][-1])["position"] == {"x": -1.5, "y": 0.75, "z": 0.0}
    assert got["/agent/1/state"] == []  # nothing of it decoded
    drops = json.loads(got["/swarm/df"][-1])["drops"]
    assert sum(drops.values()) >= 10 and len(drops) >= 2, drops  # counted by reason
    assert proc.p.poll() is None and "Traceback" not in proc.stderr


def test_health_is_published_with_its_flags_as_names_and_the_clock_offset_checked(router, view):
    _proc, port = view
    flags = wire.HealthFlag.MOCAP_STALE | wire.HealthFlag.CLOCK_UNSYNCED
    pub = Publisher(router.endpoint, lambda: [(keys.health(PREFIX, 2), health(2, clock_offset_s=0.04, flags=flags))],
                    period=0.1)
    pub.start()
    try:
        got = collect(port, ["/agent/2/health"], until=lambda g: g["/agent/2/health"])
    finally:
        pub.stop()
    msg = json.loads(got["/agent/2/health"][0])
    assert msg["flags"] == ["MOCAP_STALE", "CLOCK_UNSYNCED"] and msg["loop_rate_hz"] == pytest.approx(20.0)
    assert msg["clock_offset_s"] == pytest.approx(0.04) and msg["clock_offset_over_max"] is True
    assert msg["jitter_p99_ms"] == pytest.approx(1.5) and msg["edges"] == []


def test_sigterm_closes_the_view_with_exit_0(router, view):
    proc, port = view
    with FoxgloveClient("127.0.0.1", port) as c:
        c.subscribe(["/swarm/scene"])  # a client connected, zenoh subscribers live
        proc.p.send_signal(signal.SIGTERM)
        assert proc.wait(15) == 0
    assert "live view stopped" in proc.stdout and "Traceback" not in proc.stderr


def test_without_a_router_the_view_is_one_error_line_and_exit_1(tmp_path):
    p = Proc([sys.executable, "-m", "companion.liveview", "--config", str(write_config(tmp_path, free_port())),
              "--port", str(free_port())])
    assert p.wait(20) == 1
    assert len(p.err) == 1 and "could not connect" in p.err[0] and "Traceback" not in p.stderr


# ------------------------------------------------------------------ the model: h_i and Df (in process)

def _started_model():
    from companion.ctl import start_epoch

    cfg = make_config()
    model = LiveModel(cfg)
    epoch = start_epoch(cfg.T, 0.0, time.time() - 1.0)
    cmd = wire.Cmd(sender=0, seq=0, send_time=time.time(), command=wire.Command.START, epoch=epoch,
                   payload="assign=2,1,4,3")
    model.on_cmd(keys.cmd(PREFIX), cmd.encode(), time.time())
    return cfg, model


def test_after_a_start_each_agent_in_formation_gets_its_target_and_df_is_zero_on_the_slots():
    from companion.core.formation import sample

    cfg, model = _started_model()
    k = model.view.k0 + 7
    h = sample(model.view.formation, [7], cfg.T, exact=model.view.sc.exact)
    for agent, slot in zip((1, 2, 3, 4), model.view.sigma):
        payload = state(agent, (*h.hp[0, slot], 0.0), (*h.hv[0, slot], 0.0), k=k, mode=wire.FlightMode.FORMATION)
        assert model.on_state(keys.state(PREFIX, agent), payload, time.time()) == agent
    s = model.state_json(1)
    assert s["target"]["x"] == pytest.approx(h.hp[0, 1, 0]) and s["error"]["x"] == pytest.approx(0.0, abs=1e-6)
    df = model.df_json(time.time())
    assert df["df"] == pytest.approx(0.0, abs=1e-5) and df["df_rel"] == pytest.approx(0.0, abs=1e-5)
    assert df["reason"] is None and df["epoch_known"] and df["in_formation"] == 4


def test_df_rel_takes_out_the_common_offset_that_df_counts():
    from companion.core.formation import sample

    cfg, model = _started_model()
    h = sample(model.view.formation, [3], cfg.T, exact=model.view.sc.exact)
    shift = np.array([0.3, -0.4])  # every agent 0.5 m off its slot the same way
    for agent, slot in zip((1, 2, 3, 4), model.view.sigma):
        model.on_state(keys.state(PREFIX, agent), state(agent, (*(h.hp[0, slot] + shift), 0.0),
                                                        (*h.hv[0, slot], 0.0), k=model.view.k0 + 3,
                                                        mode=wire.FlightMode.FORMATION), time.time())
    df = model.df_json(time.time())
    assert df["df"] == pytest.approx(1.0, abs=1e-5)  # sqrt(4 * 0.5^2)
    assert df["df_rel"] == pytest.approx(0.0, abs=1e-5)


def test_without_a_start_there_is_no_target_and_df_says_why():
    cfg = make_config()
    model = LiveModel(cfg)
    for agent in (1, 2, 3, 4):
        model.on_state(keys.state(PREFIX, agent), state(agent, mode=wire.FlightMode.FORMATION), time.time())
    assert model.state_json(1)["target"] is None
    df = model.df_json(time.time())
    assert df["df"] is None and "no START heard" in df["reason"]


def test_a_mocap_pose_is_converted_to_enu():
    model = LiveModel(make_config())
    msg = wire.Mocap(sender=2, seq=0, send_time=time.time(), frame=wire.Frame.NED, meas_time=time.time(),
                     position=(1.0, 2.0, -3.0), quaternion=(1.0, 0.0, 0.0, 0.0))
    assert model.on_mocap(f"{PREFIX}/mocap/2", msg.encode(), time.time()) == 2
    assert model.mocap_json(2, time.time())["position"] == {"x": 2.0, "y": 1.0, "z": 3.0}
    assert model.on_mocap(f"{PREFIX}/mocap/3", msg.encode(), time.time()) is None  # id not the key's


def test_flags_are_named():
    assert flag_names(wire.HealthFlag.GROUND_LOST | wire.HealthFlag.NEIGHBOUR_LOST) == ["NEIGHBOUR_LOST",
                                                                                         "GROUND_LOST"]
    assert flag_names(0) == []


def test_the_scene_entity_has_the_agent_its_target_and_its_mocap_marker():
    import foxglove

    from companion.core.formation import sample
    from companion.liveview import FoxglovePublisher

    cfg, model = _started_model()
    h = sample(model.view.formation, [5], cfg.T, exact=model.view.sc.exact)
    slot = model.view.sigma[0]
    model.on_state(keys.state(PREFIX, 1), state(1, (0.125, 0.375, 0.0), k=model.view.k0 + 5,
                                                mode=wire.FlightMode.FORMATION), time.time())
    pose = wire.Mocap(sender=1, seq=0, send_time=time.time(), frame=wire.Frame.ENU, meas_time=time.time(),
                      position=(0.625, 0.875, 1.25), quaternion=(1.0, 0.0, 0.0, 0.0))
    model.on_mocap(f"{PREFIX}/mocap/1", pose.encode(), time.time())
    [item] = model.scene(time.time())
    assert item["label"] == "1 uav1: formation" and item["colour"] == (0.15, 0.8, 0.3)
    assert list(item["target"][:2]) == pytest.approx(list(h.hp[0, slot]))
    data = FoxglovePublisher(cfg, foxglove.Context()).entity(item).encode()
    for x in (0.125, 0.375, 0.625, 0.875, 1.25, float(h.hp[0, slot, 0])):
        assert struct.pack("<d", x) in data
    assert b"agent-1" in data and b"1 uav1: formation" in data


def test_mode_changes_flags_and_commands_reach_the_event_log():
    model = LiveModel(make_config())
    now = time.time()
    model.on_state(keys.state(PREFIX, 2), state(2, k=1, mode=wire.FlightMode.HOVER), now)
    model.on_state(keys.state(PREFIX, 2), state(2, k=2, mode=wire.FlightMode.HOVER), now)  # no change: no entry
    model.on_state(keys.state(PREFIX, 2), state(2, k=3, mode=wire.FlightMode.HOLD), now)
    model.on_health(keys.health(PREFIX, 2), health(2, flags=wire.HealthFlag.GEOFENCE_BREACH), now)
    model.on_health(keys.health(PREFIX, 2), health(2), now)
    cmd = wire.Cmd(sender=0, seq=0, send_time=now, command=wire.Command.LAND, target=2)
    model.on_cmd(keys.cmd(PREFIX), cmd.encode(), now)
    got = [(e["level"], e["name"], e["message"]) for e in model.logs]
    assert got == [("info", "agent 2 uav2", "mode hover"), ("warning", "agent 2 uav2", "mode hover -> hold (failsafe)"),
                   ("warning", "agent 2 uav2", "raised GEOFENCE_BREACH"),
                   ("info", "agent 2 uav2", "cleared GEOFENCE_BREACH"), ("info", "ground", "LAND to agent 2")]


def test_an_agent_gone_silent_is_logged_once_and_again_when_heard():
    model = LiveModel(make_config())
    t0 = time.time()
    model.on_state(keys.state(PREFIX, 1), state(1), t0)
    model.logs.clear()
    model.check_stale(t0 + 2.0)
    model.check_stale(t0 + 3.0)
    model.on_state(keys.state(PREFIX, 1), state(1, k=2), t0 + 3.5)
    assert [e["message"] for e in model.logs] == ["no STATE for 1 s", "heard again"]


def test_bad_bytes_on_the_command_key_log_nothing():
    model = LiveModel(make_config())
    model.on_cmd(keys.cmd(PREFIX), b"\x00garbage", time.time())
    assert not model.logs


def test_the_event_log_reaches_foxglove_as_log_messages(router, view):
    _proc, port = view
    pub = Publisher(router.endpoint, lambda: [(keys.state(PREFIX, 3), state(3, mode=wire.FlightMode.FORMATION))],
                    period=0.05)
    pub.start()
    try:
        got = collect(port, ["/swarm/log"], until=lambda g: any(b"mode formation" in m for m in g["/swarm/log"]))
    finally:
        pub.stop()
    assert any(b"mode formation" in m and b"agent 3" in m for m in got["/swarm/log"])  # foxglove.Log, protobuf


def test_the_shipped_layout_is_the_one_the_view_makes_for_the_papers_swarm():
    from companion.liveview import layout
    from tests.conftest import EXAMPLES

    from companion.config import load_config

    shipped = (EXAMPLES.parent / "deploy" / "foxglove-layout.json").read_text()
    cfg = load_config(EXAMPLES / "paper_section4.yaml")
    assert shipped == layout([a.id for a in cfg.agents]) + "\n"


def test_the_layout_names_only_channels_the_view_publishes_or_a_record_holds():
    import re

    import foxglove

    from companion import record
    from companion.liveview import FoxglovePublisher, layout

    cfg = make_config()
    text = layout([a.id for a in cfg.agents])
    named = {re.match(r"/[A-Za-z0-9_/]+", v).group(0).rstrip("/")
             for v in re.findall(r'"(/[^"]*)"', text)}
    pub = FoxglovePublisher(cfg, foxglove.Context())
    live = {"/swarm/scene", "/swarm/df", "/swarm/log"} | {ch.topic() for d in (pub.state, pub.health, pub.mocap)
                                                          for ch in d.values()}
    assert named and named <= live | set(record.CHANNELS), named - live - set(record.CHANNELS)
    assert {"/swarm/scene", "/swarm/log", "/companion/tick", "/companion/event"} <= named


def test_write_layout_writes_the_file_and_a_bad_path_is_one_error_line(tmp_path):
    import subprocess

    from tests.conftest import EXAMPLES

    out = tmp_path / "layout.json"
    cfgfile = str(EXAMPLES / "paper_section4.yaml")
    p = subprocess.run([sys.executable, "-m", "companion.liveview", "--config", cfgfile, "--write-layout", str(out)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and json.loads(out.read_text())["version"] == 1
    p = subprocess.run([sys.executable, "-m", "companion.liveview", "--config", cfgfile, "--write-layout",
                        str(tmp_path / "no" / "such" / "dir.json")], capture_output=True, text=True, timeout=60)
    assert p.returncode == 1 and p.stderr.startswith("companion: error: liveview: cannot write the layout")
    assert "Traceback" not in p.stderr
