"""``companion ground``: the ground station's supervisor as a user runs it (real processes, real zenoh on
loopback, free ports)."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import sys
import time
from argparse import Namespace

import pytest

from companion import keys, liveview
from companion.config import TransportConfig
from companion.groundstation import Child, Plan, Supervisor, port_open
from companion.transport.zenoh_transport import ZenohTransport
from sim_harness.swarm import free_port
from tests.companion.daemon_harness import make_config
from tests.companion.foxglove_ws import FoxgloveClient
from tests.companion.ground_procs import ROOT, Publisher, alive, companion, health, state, write_config

PREFIX = "paper4"  # make_config's swarm
needs_view = pytest.mark.skipif(not liveview.available(), reason="the live view needs foxglove-sdk "
                                                                 "(pip install 'companion[view]')")


@pytest.fixture
def procs():
    started = []
    yield started.append
    for p in started:
        p.close()


def ground(tmp_path, cfg, *args, env=None):
    return companion("ground", "--config", str(cfg), "--log-dir", str(tmp_path / "logs"), *args, cwd=tmp_path,
                     env=env)


def round_trip(endpoint: str) -> bytes | None:
    """One sample from one zenoh client session to another, through the router at ``endpoint``."""
    async def go():
        a = ZenohTransport(TransportConfig(mode="client", connect=[endpoint]))
        b = ZenohTransport(TransportConfig(mode="client", connect=[endpoint]))
        got = []
        async with a, b:
            b.subscribe("rt/probe", lambda k, p, t: got.append(p))
            for _ in range(40):
                a.publish("rt/probe", b"hello")
                await asyncio.sleep(0.05)
                if got:
                    return got[0]
        return None
    return asyncio.run(asyncio.wait_for(go(), 10))


@needs_view
def test_ground_starts_a_router_a_client_reaches_prints_the_next_steps_and_exits_0_leaving_no_child(tmp_path, procs):
    port, view_port = free_port(), free_port()
    cfg = write_config(tmp_path, port)
    g = ground(tmp_path, cfg, "--no-bridge", "--duration", "4", "--view-port", str(view_port))
    procs(g)
    g.wait_for(r"router is up: listening on port")
    assert round_trip(f"tcp/127.0.0.1:{port}") == b"hello"
    assert g.wait(25) == 0, g.stderr
    out = g.stdout
    for step in (f"companion ctl takeoff --config {cfg}", "ctl start", "ctl land", f"ws://localhost:{view_port}"):
        assert step in out
    assert "not heard: agents 1, 2, 3, 4" in out  # listed, not an error
    assert "Traceback" not in g.stderr
    pids = g.pids()
    assert {"router", "liveview"} <= set(g.child_pids()) and pids
    assert not [pid for pid in pids if alive(pid)]
    assert not port_open("127.0.0.1", port)
    assert (tmp_path / "logs" / "router.log").read_text().count("router listening on") == 1


@needs_view
def test_sigterm_stops_the_ground_and_every_child_with_exit_0(tmp_path, procs):
    port, view_port = free_port(), free_port()
    g = ground(tmp_path, write_config(tmp_path, port), "--no-bridge", "--wait", "0.5", "--view-port", str(view_port))
    procs(g)
    g.wait_for(r"^next:")
    end = time.monotonic() + 10
    while not port_open("127.0.0.1", view_port) and time.monotonic() < end:  # the view serving, its zenoh
        time.sleep(0.1)  # subscribers live: what hangs a process that does not close its session
    assert port_open("127.0.0.1", view_port)
    pids = g.pids()
    assert len(pids) == 2 and all(alive(pid) for pid in pids)
    g.p.send_signal(signal.SIGTERM)
    assert g.wait(20) == 0, g.stderr
    assert "stopped router" in g.stdout and "stopped liveview" in g.stdout
    assert not [pid for pid in pids if alive(pid)]
    assert "Traceback" not in g.stderr


def test_a_router_that_dies_is_restarted(tmp_path, procs):
    port = free_port()
    g = ground(tmp_path, write_config(tmp_path, port), "--no-bridge", "--no-view", "--wait", "0")
    procs(g)
    g.wait_for(r"^next:")
    first = g.child_pids()["router"][0]
    os.kill(first, signal.SIGKILL)
    g.wait_for(r"router exited unexpectedly with code -9; restarting it in 1 s \(restart 1 of 3\)")
    end = time.monotonic() + 10
    while len(g.child_pids().get("router", [])) < 2 and time.monotonic() < end:
        time.sleep(0.1)
    second = g.child_pids()["router"][1]
    assert second != first and alive(second)
    end = time.monotonic() + 10
    while not port_open("127.0.0.1", port) and time.monotonic() < end:
        time.sleep(0.1)
    assert round_trip(f"tcp/127.0.0.1:{port}") == b"hello"
    g.p.send_signal(signal.SIGTERM)
    assert g.wait(20) == 0
    assert not alive(second)


def test_a_child_that_keeps_dying_is_restarted_3_times_then_left_stopped(tmp_path, monkeypatch):
    import companion.groundstation as gs

    monkeypatch.setattr(gs, "BACKOFF", 0.05)  # 0.05, 0.1, 0.2 s instead of 1, 2, 4
    args = Namespace(duration=None, config="swarm.yaml")
    out, err = (tmp_path / "out.txt").open("w+"), (tmp_path / "err.txt").open("w+")
    sup = Supervisor(make_config(), args, "swarm.yaml", tmp_path, out=out, err=err)
    child = Child("crasher", [sys.executable, "-c", "import sys; print('boom'); sys.exit(3)"], tmp_path / "crasher.log")
    sup.plan = Plan([], [child], [], [])
    child.start(sup.env)
    assert sup._supervise(end=time.monotonic() + 30) == 1  # no child left
    assert child.exits == [3, 3, 3, 3] and child.gave_up
    err.seek(0)
    text = err.read()
    assert "crasher exited unexpectedly with code 3: boom; restarting it in 0.05 s (restart 1 of 3)" in text
    assert "not restarting it again (3 restarts in a row" in text
    assert (tmp_path / "crasher.log").read_text().count("\nboom\n") == 4  # every start logged, appended


def test_a_bad_config_path_is_one_error_line_and_exit_2(tmp_path, procs):
    g = ground(tmp_path, tmp_path / "missing.yaml")
    procs(g)
    assert g.wait(20) == 2
    assert g.err == [f"companion: error: {tmp_path / 'missing.yaml'}: no such file"]
    assert not g.out


def test_an_invalid_config_is_one_error_line_naming_the_key_and_exit_2(tmp_path, procs):
    cfg = write_config(tmp_path, free_port())
    cfg.write_text(cfg.read_text().replace("T: 0.05", "T: -1"))
    g = ground(tmp_path, cfg)
    procs(g)
    assert g.wait(20) == 2
    assert len(g.err) == 1 and "T" in g.err[0] and "Traceback" not in g.stderr


def test_with_security_and_no_router_json5_the_ground_refuses_naming_the_file(tmp_path, procs):
    cfg = write_config(tmp_path, free_port(), tls=True)  # keys in tmp_path/keys
    (tmp_path / "keys" / "router.json5").unlink()
    g = ground(tmp_path, cfg, "--no-view")
    procs(g)
    assert g.wait(20) == 2
    assert len(g.err) == 1 and str(tmp_path / "keys" / "router.json5") in g.err[0] and "keys init" in g.err[0]
    assert not g.pids()


def test_with_security_the_router_runs_the_tls_config_and_a_ground_client_reaches_it(tmp_path, procs):
    port = free_port()
    g = ground(tmp_path, write_config(tmp_path, port, tls=True), "--no-view", "--wait", "0.5", "--duration", "3")
    procs(g)
    g.wait_for(r"started router \(pid \d+\): .*--listen tls/127\.0\.0\.1:\d+ --zenoh-config \S+router\.json5")
    g.wait_for(r"^next:")
    assert g.wait(20) == 0, g.stderr
    assert "not heard: agents 1, 2, 3, 4" in g.stdout  # the clock check's TLS session (as the ground) opened
    assert "Traceback" not in g.stderr and "cannot listen" not in g.stderr


def test_a_port_already_taken_is_one_error_line_suggesting_no_router(tmp_path, procs):
    port = free_port()
    first = ground(tmp_path, write_config(tmp_path, port), "--no-view", "--wait", "0")
    procs(first)
    first.wait_for(r"^next:")
    second = companion("ground", "--config", str(tmp_path / "swarm.yaml"), "--no-view", "--log-dir",
                       str(tmp_path / "logs2"), cwd=tmp_path)
    procs(second)
    assert second.wait(20) == 1
    assert len(second.err) == 1 and f"port {port} is already in use" in second.err[0] and "--no-router" in second.err[0]


def test_the_time_check_reports_the_agents_heard_and_names_one_whose_clock_is_off(tmp_path, procs):
    port = free_port()
    g = ground(tmp_path, write_config(tmp_path, port), "--no-bridge", "--no-view", "--wait", "3")
    procs(g)
    g.wait_for(r"router is up: listening on port")
    pub = Publisher(f"tcp/127.0.0.1:{port}", lambda: [
        (keys.state(PREFIX, 2), state(2, (1.0, 2.0, 0.0))), (keys.health(PREFIX, 2), health(2, clock_offset_s=0.2)),
        (keys.state(PREFIX, 3), state(3, (0.0, 1.0, 0.0))), (keys.health(PREFIX, 3), health(3, clock_offset_s=0.002)),
    ], period=0.2)
    pub.start()
    try:
        g.wait_for(r"^next:")
    finally:
        pub.stop()
    assert pub.error is None
    out = g.stdout
    assert "agent 2 (uav2): hover, clock offset +200.0 ms  <- beyond safety.clock_offset_max = 25 ms" in out
    assert "agent 3 (uav3): hover, clock offset +2.0 ms" in out and "agent 3 (uav3): hover, clock offset +2.0 ms  <-" \
        not in out
    assert "not heard: agents 1, 4" in out
    assert any(line.startswith("companion: warning: agent 2: clock off") for line in g.err), g.stderr
    g.p.send_signal(signal.SIGTERM)
    assert g.wait(20) == 0


def test_without_foxglove_sdk_the_ground_says_pip_install_and_runs_without_the_view(tmp_path, procs):
    shim = tmp_path / "no-foxglove"
    shim.mkdir()
    (shim / "sitecustomize.py").write_text("import sys\nsys.modules['foxglove'] = None  # as if not installed\n")
    env = {"PYTHONPATH": os.pathsep.join([str(shim), str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    g = ground(tmp_path, write_config(tmp_path, free_port()), "--no-bridge", "--wait", "0", "--duration", "1",
               env=env)
    procs(g)
    assert g.wait(20) == 0, g.stderr
    hint = [line for line in g.err if "pip install 'companion[view]'" in line]
    assert len(hint) == 1 and "Traceback" not in g.stderr
    assert set(g.child_pids()) == {"router"} and "live view:" not in g.stdout


@needs_view
def test_with_mocap_from_the_ground_it_starts_the_bridge_and_the_poses_reach_the_live_view(tmp_path, procs):
    pytest.importorskip("motioncapture")
    port, view_port = free_port(), free_port()
    bodies = ";".join(f"uav{i}({i * 0.5},0.25,1.0,1,0,0,0)" for i in range(1, 5))  # libmotioncapture's mock
    cfg = write_config(tmp_path, port, mocap={"driver": "zenoh", "bridge": {
        "source": "motioncapture", "type": "mock", "options": {"rigid_bodies": bodies, "frequency": 50}}})
    g = ground(tmp_path, cfg, "--wait", "0", "--view-port", str(view_port))
    procs(g)
    g.wait_for(r"^next:")
    assert set(g.child_pids()) == {"router", "mocap-bridge", "liveview"}
    end, pose = time.monotonic() + 10, None
    while pose is None and time.monotonic() < end:
        try:
            with FoxgloveClient("127.0.0.1", view_port) as c:
                c.subscribe(["/agent/2/mocap"])
                pose = next((json.loads(d) for _t, _l, d in c.messages(2.0)), None)
        except (ConnectionError, OSError):
            time.sleep(0.2)
    assert pose is not None and pose["position"] == {"x": 1.0, "y": 0.25, "z": 1.0} and pose["frame"] == "ENU"
    g.p.send_signal(signal.SIGTERM)
    assert g.wait(20) == 0
    assert "stopped mocap-bridge" in g.stdout
