"""companion mocap-bridge: the bridge core with a scripted source, the motioncapture source with
libmotioncapture's mock backend, the CLI process over a real zenoh session on loopback, and its errors."""

from __future__ import annotations

import asyncio
import json
import logging
import math
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from companion import cli, keys, wire
from companion.config import ConfigError
from companion.mocap.bridge import Bridge, BridgeError
from companion.mocap.motioncapture_source import MotionCaptureSource
from companion.mocap.px4_sitl import Px4SitlSource
from companion.transport.zenoh_transport import ZenohTransport

from .helpers import ROOT, RecordingTransport, ScriptedSource, config, free_port, swarm_dict, write_config


IDENTITY = (1.0, 0.0, 0.0, 0.0)


def run_bridge(cfg, script, duration: float, **kw) -> tuple[Bridge, RecordingTransport, int]:
    tr = RecordingTransport()
    bridge = Bridge(cfg, ScriptedSource(cfg, script, **kw), tr)
    rc = asyncio.run(bridge.run(duration))
    return bridge, tr, rc


def decoded(tr: RecordingTransport):
    out = []
    for t, key, data in tr.published:
        out.append((t, key, wire.decode(wire.Kind.MOCAP, data, expected_id=keys.agent_id(key))))
    return out


def both(k):
    return {1: ((1.0, 2.0, 3.0), IDENTITY), 2: ((-1.0, 0.5, 1.5), (0.0, 0.0, 0.0, 1.0))}


# ------------------------------------------------------------------ the bridge core


def test_each_pose_is_published_on_its_agents_key_as_mocap():
    bridge, tr, rc = run_bridge(config({"source": "motioncapture", "type": "mock"}), both, 0.3)
    assert rc == 0
    msgs = decoded(tr)
    assert {key for _, key, _ in msgs} == {"mb/mocap/1", "mb/mocap/2"}
    for _, key, m in msgs:
        p, q = both(0)[m.sender]
        assert m.sender == keys.agent_id(key)
        assert m.frame == wire.Frame.ENU
        assert m.position == p and m.quaternion == q


def test_the_bridge_publishes_the_ground_heartbeat_while_poses_flow():
    _, tr, _ = run_bridge(config({"source": "motioncapture", "type": "mock"}), both, 2.5)
    beats = [(key, wire.decode(wire.Kind.HEALTH, data, expected_id=0)) for _, key, data in tr.heartbeats]
    assert len(beats) >= 2  # once a second
    assert {key for key, _ in beats} == {keys.ground("mb")}
    assert [m.seq for _, m in beats] == list(range(len(beats)))


def test_meas_time_is_the_capture_time_and_seq_counts_per_agent():
    captured = []

    def capture_clock():  # the source's clock: each frame's capture time, as the source took it
        captured.append(time.time())
        return captured[-1]

    _, tr, _ = run_bridge(config({"source": "motioncapture", "type": "mock"}), both, 0.3, clock=capture_clock)
    msgs = decoded(tr)
    for agent in (1, 2):
        mine = [m for _, _, m in msgs if m.sender == agent]
        assert [m.seq for m in mine] == list(range(len(mine)))
        assert all(b.meas_time > a.meas_time for a, b in zip(mine, mine[1:]))
    for t_pub, _, m in msgs:
        assert m.meas_time <= m.send_time <= t_pub
        assert m.meas_time in captured  # the frame's capture time itself, not a time taken later


def test_frames_and_poses_are_counted_per_body():
    def script(k):  # agent 2 is in every other frame
        return {1: both(k)[1]} | ({2: both(k)[2]} if k % 2 == 0 else {})

    bridge, tr, _ = run_bridge(config({"source": "motioncapture", "type": "mock"}), script, 10.0, frames=40)
    r = bridge.report()
    b1, b2 = r["bodies"]
    assert r["frames"] == 40
    assert (b1["expected"], b1["received"], b1["published"], b1["lost"]) == (40, 40, 40, 0)
    assert (b2["expected"], b2["received"], b2["published"], b2["lost"]) == (40, 20, 20, 20)


def test_a_missing_body_is_logged_once_and_its_return_logged(caplog):
    def script(k):  # agent 2 gone for frames 20..59 (0.4 s at 100 Hz), agent 1 always there
        return {1: both(k)[1]} | ({} if 20 <= k < 60 else {2: both(k)[2]})

    cfg = config({"source": "motioncapture", "type": "mock", "missing_after": 0.15})
    with caplog.at_level(logging.INFO, logger="companion.mocap.bridge"):
        bridge, _, _ = run_bridge(cfg, script, 10.0, frames=100)
    missing = [r.getMessage() for r in caplog.records if "missing" in r.getMessage()]
    back = [r.getMessage() for r in caplog.records if "back after" in r.getMessage()]
    assert len(missing) == 1 and missing[0].startswith("agent 2 ")
    assert len(back) == 1 and back[0].startswith("agent 2 ")
    b1, b2 = bridge.report()["bodies"]
    assert b2["missing_episodes"] == 1 and b1["missing_episodes"] == 0
    assert b2["longest_gap_s"] >= 0.35
    assert float(back[0].split("back after ")[1].split(" s")[0]) >= 0.35


def test_missing_logs_are_rate_limited_per_body(caplog):
    def script(k):  # agent 2 flickers: 0.25 s away, 0.1 s back, over and over
        return {1: both(k)[1]} | ({2: both(k)[2]} if k % 35 >= 25 else {})

    cfg = config({"source": "motioncapture", "type": "mock", "missing_after": 0.1})
    with caplog.at_level(logging.INFO, logger="companion.mocap.bridge"):
        bridge, _, _ = run_bridge(cfg, script, 5.0, frames=140)
    # agent 2's only: a host stall longer than missing_after (wall time) rightly logs agent 1 as well
    missing = [r for r in caplog.records if "missing" in r.getMessage() and r.getMessage().startswith("agent 2 ")]
    assert len(missing) == 1
    assert bridge.report()["bodies"][1]["missing_episodes"] >= 3


def test_latency_delays_publication_but_keeps_the_capture_time():
    cfg = config({"source": "motioncapture", "type": "mock", "latency": 0.2})
    bridge, tr, _ = run_bridge(cfg, both, 0.6)
    msgs = decoded(tr)
    assert len(msgs) >= 10
    assert all(t_pub - m.meas_time >= 0.2 for t_pub, _, m in msgs)
    r = bridge.report()
    assert sum(b["published"] for b in r["bodies"]) + r["dropped_at_exit"] == sum(b["received"] for b in r["bodies"])


def test_noise_has_the_configured_standard_deviation():
    cfg = config({"source": "motioncapture", "type": "mock", "noise": 0.01})
    _, tr, _ = run_bridge(cfg, both, 10.0, period=0.0, frames=2000)
    p = np.array([m.position for _, _, m in decoded(tr) if m.sender == 1])
    assert len(p) == 2000
    assert np.allclose(p.mean(axis=0), [1.0, 2.0, 3.0], atol=0.002)
    assert np.allclose(p.std(axis=0), 0.01, rtol=0.15)


def test_quaternions_are_published_normalised():
    _, tr, _ = run_bridge(config({"source": "motioncapture", "type": "mock"}),
                          lambda k: {1: ((0, 0, 0), (2.0, 0.0, 0.0, 0.0))}, 10.0, frames=3)
    assert [m.quaternion for _, _, m in decoded(tr)] == [IDENTITY] * 3


def test_a_pose_the_wire_format_cannot_carry_is_counted_not_published():
    def script(k):
        return {1: ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0)), 2: ((2e4, 0.0, 0.0), IDENTITY)}

    bridge, tr, _ = run_bridge(config({"source": "motioncapture", "type": "mock"}), script, 10.0, frames=5)
    assert tr.published == []
    assert [b["invalid"] for b in bridge.report()["bodies"]] == [5, 5]


# ------------------------------------------------------------------ which body is which agent


def test_motioncapture_bodies_are_rigid_body_then_name_then_id():
    cfg = config({"type": "mock"}, agents=[{"id": 1, "name": "uav1", "mocap": {"rigid_body": "cf7"}},
                                           {"id": 2, "name": "uav2"}, {"id": 3},
                                           {"id": 4, "name": "uav4", "mocap": {"rigid_body": 12}}])
    assert [b.ref for b in MotionCaptureSource.resolve(cfg)] == ["cf7", "uav2", "3", "12"]


def test_px4_sitl_bodies_are_rigid_body_then_system_id_then_agent_id():
    cfg = config({"source": "px4-sitl"}, agents=[{"id": 1, "mocap": {"rigid_body": 5}},
                                                 {"id": 2, "vehicle": {"system_id": 7}}, {"id": 3}])
    assert [b.ref for b in Px4SitlSource.resolve(cfg)] == [5, 7, 3]


def test_two_agents_on_one_body_is_an_error():
    cfg = config({"type": "mock"}, agents=[{"id": 1, "name": "a"}, {"id": 2, "mocap": {"rigid_body": "a"}}])
    with pytest.raises(BridgeError, match="agents 1 and 2 both map to rigid body 'a'"):
        MotionCaptureSource.resolve(cfg)


def test_px4_sitl_refuses_a_rigid_body_name():
    cfg = config({"source": "px4-sitl"}, agents=[{"id": 1, "mocap": {"rigid_body": "uav1"}}])
    with pytest.raises(BridgeError, match=r"agents\[0\].mocap.rigid_body: the px4-sitl source needs"):
        Px4SitlSource.resolve(cfg)


# ------------------------------------------------------------------ the mock backend


MOCK_BODIES = "uav1(1,2,0.5,1,0,0,0);uav2(-1.5,0.25,2,0.7071068,0.7071068,0,0);other(9,9,9,1,0,0,0)"


def test_mock_backend_poses_reach_the_bridge_in_the_configured_frame():
    cfg = config({"source": "motioncapture", "type": "mock",
                  "options": {"rigid_bodies": MOCK_BODIES, "frequency": 100}}, frame="optitrack_yup")
    tr = RecordingTransport()
    bridge = Bridge(cfg, MotionCaptureSource(cfg, MotionCaptureSource.resolve(cfg)), tr)
    assert asyncio.run(bridge.run(0.3)) == 0
    msgs = decoded(tr)
    by_agent = {m.sender: m for _, _, m in msgs}
    assert by_agent[1].frame == by_agent[2].frame == wire.Frame.OPTITRACK_YUP
    assert np.allclose(by_agent[1].position, (1, 2, 0.5)) and np.allclose(by_agent[1].quaternion, IDENTITY)
    assert np.allclose(by_agent[2].position, (-1.5, 0.25, 2))
    assert np.allclose(by_agent[2].quaternion, (math.sqrt(0.5), math.sqrt(0.5), 0, 0), atol=1e-6)
    assert bridge.report()["frames"] >= 10


# ------------------------------------------------------------------ the CLI process over real zenoh


def _subscriber(port: int):
    from companion.config import TransportConfig

    return ZenohTransport(TransportConfig(mode="peer", connect=[f"tcp/127.0.0.1:{port}"]))


def _bridge_process(path, *extra):
    return subprocess.Popen([sys.executable, "-m", "companion.cli", "mocap-bridge", "--config", str(path), *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


async def _listen(port: int, key: str, want: int, timeout: float = 10.0) -> list:
    got = []
    tr = _subscriber(port)
    async with tr:
        tr.subscribe(key, lambda k, data, t: got.append((k, data, t)))
        end = time.monotonic() + timeout
        while len(got) < want and time.monotonic() < end:
            await asyncio.sleep(0.02)
    return got


def test_bridge_process_publishes_mock_poses_over_zenoh(tmp_path):
    port = free_port()
    data = swarm_dict({"source": "motioncapture", "type": "mock",
                       "options": {"rigid_bodies": MOCK_BODIES, "frequency": 100}}, frame="ned", listen_port=port)
    proc = _bridge_process(write_config(tmp_path, data), "--duration", "6", "--stats", str(tmp_path / "s.json"))
    try:
        got = asyncio.run(_listen(port, "mb/mocap/*", 40))
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert len(got) >= 40
    for key, payload, t_recv in got:
        m = wire.decode(wire.Kind.MOCAP, payload, expected_id=keys.agent_id(key), now=t_recv)
        assert m.frame == wire.Frame.NED
        assert m.meas_time <= t_recv
        assert np.allclose(m.position, {1: (1, 2, 0.5), 2: (-1.5, 0.25, 2)}[m.sender])
    assert {keys.agent_id(k) for k, _, _ in got} == {1, 2}
    stats = json.loads((tmp_path / "s.json").read_text())
    assert [b["agent"] for b in stats["bodies"]] == [1, 2]
    assert all(b["published"] == b["received"] > 0 for b in stats["bodies"])
    assert "agent 1 (rigid body 'uav1'): expected" in out


def test_sigterm_ends_the_bridge_with_exit_0_and_its_statistics(tmp_path):
    data = swarm_dict({"source": "motioncapture", "type": "mock",
                       "options": {"rigid_bodies": MOCK_BODIES, "frequency": 50}})
    proc = _bridge_process(write_config(tmp_path, data))
    try:
        end = time.monotonic() + 15
        line = ""
        while "first pose" not in line and time.monotonic() < end:
            line = proc.stderr.readline()
        assert "first pose" in line
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert out.startswith("mocap-bridge: ")
    assert "Traceback" not in err


# ------------------------------------------------------------------ errors: one line, exit 2


def _main(tmp_path, capsys, data, *extra) -> tuple[int, str]:
    rc = cli.main(["mocap-bridge", "--config", str(write_config(tmp_path, data)), *extra])
    err = capsys.readouterr().err
    return rc, [ln for ln in err.splitlines() if "error" in ln.lower()]


def test_motioncapture_without_a_type_is_exit_2(tmp_path, capsys):
    rc, errors = _main(tmp_path, capsys, swarm_dict({"source": "motioncapture"}))
    assert rc == 2
    assert errors == ["companion: error: mocap-bridge: mocap.bridge.type: required for the motioncapture source: "
                      "the mocap system, one of mock, vicon, optitrack, qualisys, vrpn ('mock' serves fixed poses, "
                      "for tests)"]


def test_a_backend_the_wheel_lacks_is_exit_2(tmp_path, capsys):
    rc, errors = _main(tmp_path, capsys, swarm_dict({"type": "nokov", "connect_timeout": 5}))
    assert rc == 2
    assert len(errors) == 1 and "'nokov' is not built into the installed motioncapture package" in errors[0]


def test_an_unreachable_mocap_server_is_exit_2_without_hanging(tmp_path, capsys):
    t0 = time.monotonic()
    rc, errors = _main(tmp_path, capsys, swarm_dict({"type": "vicon", "hostname": "127.0.0.1",
                                                     "connect_timeout": 1.0}))
    assert rc == 2
    # only the child process that tries the connection, killed after connect_timeout, gives this error
    assert len(errors) == 1 and "motioncapture vicon at 127.0.0.1: no answer within 1 s" in errors[0]
    assert time.monotonic() - t0 >= 1.0  # it gave the server its connect_timeout


def test_a_refused_mocap_connection_is_exit_2(tmp_path, capsys):
    rc, errors = _main(tmp_path, capsys, swarm_dict({"type": "qualisys", "hostname": "127.0.0.1",
                                                     "options": {"port": free_port()}}))
    assert rc == 2
    assert len(errors) == 1 and "motioncapture qualisys at 127.0.0.1: Error connecting QTM" in errors[0]


def test_px4_sitl_without_origin_is_exit_2(tmp_path, capsys):
    rc, errors = _main(tmp_path, capsys, swarm_dict({"source": "px4-sitl"}))
    assert rc == 2
    assert len(errors) == 1 and "mocap.bridge.origin: required for the px4-sitl source" in errors[0]


def test_source_override_on_the_command_line(tmp_path, capsys):
    rc, errors = _main(tmp_path, capsys, swarm_dict({"type": "mock"}), "--source", "px4-sitl")
    assert rc == 2 and "mocap.bridge.origin: required for the px4-sitl source" in errors[0]


def test_a_daemon_port_as_connection_is_a_config_error(tmp_path, capsys):
    rc, errors = _main(tmp_path, capsys, swarm_dict({"source": "px4-sitl", "connection": "udpin:0.0.0.0:14541",
                                                     "origin": [47.0, 8.0, 400.0]}))
    assert rc == 2
    assert len(errors) == 1 and "mocap.bridge.connection: port 14541 is a PX4 SITL offboard port" in errors[0]


@pytest.mark.parametrize("bridge, message", [
    ({"connection": "udp:127.0.0.1:14550"}, "mocap.bridge.connection: expected udpin:HOST:PORT"),
    ({"origin": [47.0, 8.0]}, "mocap.bridge.origin: expected [lat, lon, alt]"),
    ({"origin": [147.0, 8.0, 0.0]}, "mocap.bridge.origin: latitude must be in [-90, 90]"),
    ({"type": "kinect"}, "mocap.bridge.type: input should be 'vicon'"),
    ({"rate_hz": 0}, "mocap.bridge.rate_hz: input should be greater than 0"),
    ({"latency": -0.1}, "mocap.bridge.latency: input should be greater than or equal to 0"),
    ({"frame_rate": 100}, "mocap.bridge.frame_rate: unknown key 'frame_rate'"),
])
def test_bad_bridge_keys_are_config_errors(bridge, message):
    from companion.config import parse_config_text
    import yaml

    with pytest.raises(ConfigError) as exc:
        parse_config_text(yaml.safe_dump(swarm_dict(bridge)), "s.yaml")
    assert message in exc.value.lines[0]


def test_a_taken_udp_port_is_exit_2(tmp_path, capsys):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        rc, errors = _main(tmp_path, capsys, swarm_dict({"source": "px4-sitl", "origin": [47.0, 8.0, 400.0],
                                                         "connection": f"udpin:127.0.0.1:{port}"}))
    assert rc == 2
    assert len(errors) == 1 and f"cannot listen on udpin:127.0.0.1:{port}" in errors[0]


def test_no_pose_within_connect_timeout_is_exit_2(tmp_path, capsys):
    port = free_port(socket.SOCK_DGRAM)
    rc, errors = _main(tmp_path, capsys, swarm_dict({"source": "px4-sitl", "origin": [47.0, 8.0, 400.0],
                                                     "connection": f"udpin:127.0.0.1:{port}",
                                                     "connect_timeout": 0.5}))
    assert rc == 2
    assert len(errors) == 1
    assert "no pose of any agent's body within 0.5 s" in errors[0] and "heard no configured system id" in errors[0]


@pytest.mark.parametrize("q", [IDENTITY, (0.5, 0.5, -0.5, 0.5), (2.0, 0.0, 0.0, 0.0), (0.1, 0.2, 0.3, 0.4)])
def test_the_bridges_encoder_gives_the_bytes_of_wire_encode(q):
    from companion.mocap.bridge import encode_mocap

    n = math.sqrt(sum(c * c for c in q))
    ref = wire.Mocap(sender=7, seq=42, send_time=1.8e9, frame=wire.Frame.OPTITRACK_YUP, meas_time=1.8e9 - 0.01,
                     position=(1.5, -2.25, 0.75), quaternion=tuple(c / n for c in q)).encode()
    assert encode_mocap(7, 42, 1.8e9, wire.Frame.OPTITRACK_YUP, 1.8e9 - 0.01, (1.5, -2.25, 0.75), q) == ref


@pytest.mark.parametrize("p, q", [((float("nan"), 0, 0), IDENTITY), ((1e4 + 1, 0, 0), IDENTITY),
                                  ((0, 0, 0), (0.0, 0.0, 0.0, 0.0)), ((0, 0, 0), (float("inf"), 0, 0, 0))])
def test_the_bridges_encoder_refuses_what_wire_refuses(p, q):
    from companion.mocap.bridge import encode_mocap

    with pytest.raises(wire.WireError):
        encode_mocap(1, 0, 1.8e9, wire.Frame.ENU, 1.8e9, p, q)
