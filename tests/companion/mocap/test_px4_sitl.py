"""The bridge's px4-sitl source: the geodetic and attitude conversions against hand-computed cases, and
the source against PX4 stand-ins over real UDP (in process, and as the CLI process over zenoh)."""

from __future__ import annotations

import asyncio
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion import keys, wire  # noqa: E402
from companion.mocap.bridge import Bridge  # noqa: E402
from companion.mocap.px4_sitl import (  # noqa: E402
    HIL_STATE_QUATERNION,
    Px4SitlSource,
    TruthSmoother,
    geodetic_to_enu,
    hil_state_to_enu,
    hil_velocity_enu,
    wanted_frames,
)
from sim_harness.px4_standin import PX4StandIn  # noqa: E402

from .helpers import ROOT, RecordingTransport, config, free_port, swarm_dict, write_config  # noqa: E402


S = math.sqrt(0.5)
HOME = (47.397742, 8.545594, 488.0)


# ------------------------------------------------------------------ conversions, by hand


def test_the_origin_is_zero():
    assert np.allclose(geodetic_to_enu(*HOME, HOME), 0.0)


def test_north_on_the_equator_uses_the_meridian_radius():
    # M(0) = a (1 - e^2) = 6378137 * (1 - 0.00669437999014) = 6335439.327 m; 1e-5 deg of it = 1.105743 m
    assert np.allclose(geodetic_to_enu(1e-5, 0.0, 0.0, (0.0, 0.0, 0.0)), [0.0, 1.105743, 0.0], atol=1e-6)


def test_east_on_the_equator_uses_the_equatorial_radius():
    # N(0) = a = 6378137 m; 1e-5 deg = 1.113195 m
    assert np.allclose(geodetic_to_enu(0.0, 1e-5, 0.0, (0.0, 0.0, 0.0)), [1.113195, 0.0, 0.0], atol=1e-6)


def test_east_at_60_degrees_shrinks_with_the_cosine_and_grows_with_height():
    # N(60) = a / sqrt(1 - e^2 sin^2 60) = 6394209.17 m; (N + 1000) cos 60 * 1e-5 deg = 0.5580811 m
    assert np.allclose(geodetic_to_enu(60.0, 1e-5, 1000.0, (60.0, 0.0, 1000.0)), [0.5580811, 0.0, 0.0], atol=1e-6)


def test_up_is_the_altitude_difference():
    assert np.allclose(geodetic_to_enu(HOME[0], HOME[1], HOME[2] + 1.25, HOME), [0.0, 0.0, 1.25])


def test_longitude_differences_wrap_at_the_antimeridian():
    e = geodetic_to_enu(0.0, -179.99999, 0.0, (0.0, 179.99999, 0.0))[0]
    assert e == pytest.approx(2 * 1.113195, abs=1e-5)


def _hil(q, lat=HOME[0], lon=HOME[1], alt=HOME[2]):
    return mavlink.MAVLink_hil_state_quaternion_message(0, list(q), 0, 0, 0, round(lat * 1e7), round(lon * 1e7),
                                                       round(alt * 1000), 0, 0, 0, 0, 0, 0, 0, 0)


def test_level_nose_north_is_a_quarter_turn_in_enu():
    _, q = hil_state_to_enu(_hil((1.0, 0.0, 0.0, 0.0)), HOME)
    assert np.allclose(q, (S, 0.0, 0.0, S))


def test_level_nose_east_is_the_identity_in_enu():
    _, q = hil_state_to_enu(_hil((S, 0.0, 0.0, S)), HOME)  # FRD -> NED: yaw +90 deg (clockwise from north)
    assert np.allclose(q, (1.0, 0.0, 0.0, 0.0))


def test_right_wing_down_is_left_wing_up_in_flu():
    c, s = math.cos(math.radians(15)), math.sin(math.radians(15))
    _, q = hil_state_to_enu(_hil((c, s, 0.0, 0.0)), HOME)  # FRD roll +30 deg, nose north
    # ENU: yaw +90 deg, then roll +30 deg about the FLU forward axis: (S, 0, 0, S) x (c, s, 0, 0)
    assert np.allclose(q, (S * c, S * s, S * s, S * c))


def test_position_comes_from_degE7_and_millimetres():
    dn = 1e-5  # deg north: 1.1132 m at HOME
    p, _ = hil_state_to_enu(_hil((1, 0, 0, 0), lat=HOME[0] + dn, alt=HOME[2] + 2.0), HOME)
    assert p[0] == pytest.approx(0.0, abs=1e-9)
    assert p[1] == pytest.approx(geodetic_to_enu(HOME[0] + dn, HOME[1], HOME[2], HOME)[1], abs=1e-6)
    assert p[2] == pytest.approx(2.0)


def test_the_truth_velocity_is_north_east_down_centimetres_turned_to_enu_metres():
    m = mavlink.MAVLink_hil_state_quaternion_message(0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, 150, -20, 5, 0, 0, 0, 0, 0)
    assert np.allclose(hil_velocity_enu(m), (-0.20, 1.50, -0.05))


def _circle(rate_hz=50.0, seconds=20.0, w=1.0, r=1.0):
    """True ENU positions and velocities of a 1 m circle, and what HIL_STATE_QUATERNION makes of them:
    positions in degE7 / mm steps, velocities in cm/s steps."""
    t = np.arange(0.0, seconds, 1.0 / rate_hz)
    p = np.stack([r * np.cos(w * t), r * np.sin(w * t), 1.2 + 0.0 * t], axis=1)
    v = np.stack([-r * w * np.sin(w * t), r * w * np.cos(w * t), 0.0 * t], axis=1)
    north_per_deg = geodetic_to_enu(HOME[0] + 1.0, HOME[1], HOME[2], HOME)[1]
    east_per_deg = geodetic_to_enu(HOME[0], HOME[1] + 1.0, HOME[2], HOME)[0]
    meas = []
    for q in p:  # ENU -> degE7 / mm -> ENU, as the bridge sees it
        lat, lon = HOME[0] + q[1] / north_per_deg, HOME[1] + q[0] / east_per_deg
        meas.append(geodetic_to_enu(round(lat * 1e7) * 1e-7, round(lon * 1e7) * 1e-7,
                                    round((HOME[2] + q[2]) * 1000) * 1e-3, HOME))
    return t, p, v, np.array(meas), np.round(v * 100) / 100


def test_the_smoother_takes_the_centimetre_steps_out_of_the_truth_without_lag():
    t, p, v, meas, vq = _circle()
    s = TruthSmoother()
    out = np.array([s.update(ti, mi, vi) for ti, mi, vi in zip(t, meas, vq)])
    settled = t > 2.0
    raw = np.sqrt(np.mean(np.sum((meas - p)[settled] ** 2, axis=1)))
    smooth = np.sqrt(np.mean(np.sum((out - p)[settled] ** 2, axis=1)))
    assert raw > 0.002  # the steps: about 3 mm rms
    assert smooth < raw / 3
    # and as velocity (what the daemon's estimator and EKF2 see): differences of the raw steps are noise
    dv_raw = np.diff(meas[settled], axis=0) * 50.0 - v[settled][1:]
    dv_smooth = np.diff(out[settled], axis=0) * 50.0 - v[settled][1:]
    assert np.sqrt(np.mean(dv_smooth ** 2)) < np.sqrt(np.mean(dv_raw ** 2)) / 5
    assert s.resets == 0


def test_the_source_smooths_stock_px4_truth_whose_time_usec_is_zero():
    # PX4 v1.16's HIL_STATE_QUATERNION stream never sets time_usec: the smoother must run on the arrival time
    t, p, v, meas, vq = _circle()
    cfg = config({"source": "px4-sitl", "origin": list(HOME), "connection": "udpin:127.0.0.1:14550"},
                 agents=[{"id": 1}])
    src = Px4SitlSource(cfg, Px4SitlSource.resolve(cfg))
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=mavlink.MAV_COMP_ID_AUTOPILOT1)
    poses = []

    class Sink:
        def on_pose(self, agent, when, pos, quat):
            poses.append(np.array(pos))

    north_per_deg = geodetic_to_enu(HOME[0] + 1.0, HOME[1], HOME[2], HOME)[1]
    east_per_deg = geodetic_to_enu(HOME[0], HOME[1] + 1.0, HOME[2], HOME)[0]
    for ti, q, vi in zip(t, p, vq):
        lat, lon = HOME[0] + q[1] / north_per_deg, HOME[1] + q[0] / east_per_deg
        m = enc.hil_state_quaternion_encode(0, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, round(lat * 1e7), round(lon * 1e7),
                                            round((HOME[2] + q[2]) * 1000), round(vi[1] * 100), round(vi[0] * 100),
                                            round(-vi[2] * 100), 0, 0, 0, 0, 0)
        msg = mavlink.MAVLink(None).parse_buffer(m.pack(enc))[0]
        src._handle(msg, ("127.0.0.1", 18570), 1000.0 + ti, 1000.0 + ti, Sink(), HOME)
    out = np.array(poses)
    settled = t > 2.0
    raw = np.sqrt(np.mean(np.sum((meas - p)[settled] ** 2, axis=1)))
    smooth = np.sqrt(np.mean(np.sum((out - p)[settled] ** 2, axis=1)))
    assert smooth < raw / 3  # with time_usec taken as given (0: no time passes) it was the raw steps


# ------------------------------------------------------------------ the frame filter


def _frames(v1=False, sign=False):
    """A PX4-like datagram: pymavlink's encodings of ATTITUDE, HIL_STATE_QUATERNION, SYS_STATUS, COMMAND_ACK."""
    if v1:
        from pymavlink.dialects.v10 import common as dialect
    else:
        dialect = mavlink
    mav = dialect.MAVLink(None, srcSystem=2, srcComponent=1)
    if sign:
        mav.signing.secret_key, mav.signing.sign_outgoing, mav.signing.link_id = bytes(range(32)), True, 1
    msgs = [mav.attitude_encode(1, 0.1, 0.2, 0.3, 0, 0, 0),
            dialect.MAVLink_hil_state_quaternion_message(0, [1.0, 0, 0, 0], *[0] * 14),
            mav.sys_status_encode(*[0] * 13), mav.command_ack_encode(511, 0)]
    return [m.pack(mav) for m in msgs]


def _decoded(data: bytes) -> list[str]:
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    return [m.get_type() for m in parser.parse_buffer(data) or []]


def test_the_frame_filter_keeps_only_the_wanted_messages_of_a_datagram():
    f = _frames()
    assert wanted_frames(b"".join(f)) == f[1] + f[3]
    assert _decoded(wanted_frames(b"".join(f))) == ["HIL_STATE_QUATERNION", "COMMAND_ACK"]


def test_the_frame_filter_steps_over_signed_frames():
    f = _frames(sign=True)
    assert len(f[0]) == 12 + f[0][1] + 13  # header, payload, checksum and the signature
    assert wanted_frames(b"".join(f)) == f[1] + f[3]


def test_the_frame_filter_reads_mavlink_1_frames():
    f = _frames(v1=True)
    assert f[0][0] == 0xFE
    assert wanted_frames(b"".join(f)) == f[1] + f[3]


def test_the_frame_filter_skips_garbage_and_drops_a_cut_off_frame():
    f = _frames()
    assert wanted_frames(b"\x00\x01junk" + f[1] + b"\x07" + f[3] + f[1][:-3]) == f[1] + f[3]


def test_the_smoother_starts_again_on_a_jump_a_gap_or_time_going_back():
    s = TruthSmoother()
    z = np.zeros(3)
    s.update(0.0, z, z)
    s.update(0.02, z, z)
    jump = np.array([1.0, 0.0, 0.0])
    assert np.array_equal(s.update(0.04, jump, z), jump)  # teleported (a PX4 restart): not pulled in slowly
    assert np.array_equal(s.update(2.0, z, z), z)  # 2 s without a message
    assert np.array_equal(s.update(1.0, jump, z), jump)  # PX4's clock went back
    assert s.resets == 3


# ------------------------------------------------------------------ against stand-ins on UDP


class Instances:
    """PX4 stand-ins 0..n-1 sending their GCS link to ``port``; their MAVSDK streams go to a socket here."""

    def __init__(self, port: int, starts) -> None:
        self.port, self.sinks, self.px4 = port, [], []
        for i, start in enumerate(starts):
            self.start(i, start)

    def start(self, i: int, start=(0.0, 0.0, 0.0)) -> PX4StandIn:
        sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sink.bind(("127.0.0.1", 0))
        self.sinks.append(sink)
        px4 = PX4StandIn(i, plant="ideal", local_port=0, gcs_port=sink.getsockname()[1],
                         gcs_link=("127.0.0.1", self.port), home=HOME, start_ned=start).start()
        if i < len(self.px4):
            self.px4[i] = px4
        else:
            self.px4.append(px4)
        return px4

    def close(self) -> None:
        for p in self.px4:
            p.stop()
        for s in self.sinks:
            s.close()


@pytest.fixture
def sitl():
    made = []

    def make(starts, **bridge):
        port = free_port(socket.SOCK_DGRAM)
        bridge = {"source": "px4-sitl", "origin": list(HOME), "connection": f"udpin:127.0.0.1:{port}",
                  "rate_hz": 50, **bridge}
        cfg = config(bridge, agents=[{"id": i + 1} for i in range(len(starts))])
        inst = Instances(port, starts)
        made.append(inst)
        return cfg, inst

    yield make
    for inst in made:
        inst.close()


def _run(cfg, duration: float, during=None):
    tr = RecordingTransport()
    bridge = Bridge(cfg, Px4SitlSource(cfg, Px4SitlSource.resolve(cfg)), tr)
    th = None
    if during is not None:
        th = threading.Thread(target=during, daemon=True)
        th.start()
    rc = asyncio.run(bridge.run(duration))
    if th is not None:
        th.join(10)
    msgs = [wire.decode(wire.Kind.MOCAP, d, expected_id=keys.agent_id(k)) for _, k, d in tr.published]
    return bridge, msgs, rc


def test_each_instance_is_asked_for_ground_truth_at_its_own_address(sitl):
    cfg, inst = sitl([(0.0, 0.0, 0.0), (3.0, 4.0, 0.0)])
    _, msgs, rc = _run(cfg, 1.0)
    assert rc == 0
    for px4 in inst.px4:
        asks = [c for c in px4.commands if c.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL]
        assert asks and asks[0].params[:2] == (HIL_STATE_QUATERNION, 20000.0)
        assert asks[0].result == mavlink.MAV_RESULT_ACCEPTED
    assert {m.sender for m in msgs} == {1, 2}


def test_stand_in_truth_arrives_as_enu_poses_in_one_frame(sitl):
    cfg, _ = sitl([(0.0, 0.0, 0.0), (3.0, 4.0, 0.0)])  # NED start points: instance 1 3 m north, 4 m east
    _, msgs, _ = _run(cfg, 1.0)
    last = {m.sender: m for m in msgs}
    assert all(m.frame == wire.Frame.ENU for m in msgs)
    # the stand-in's spherical lib/geo and the bridge's WGS-84 plane differ by 0.3 %; degE7 is 1.1 cm
    assert np.allclose(last[1].position, (0.0, 0.0, 0.0), atol=0.02)
    assert np.allclose(last[2].position, (4.0, 3.0, 0.0), atol=0.03)
    for m in last.values():
        assert np.allclose(m.quaternion, (S, 0.0, 0.0, S), atol=1e-6)  # level, nose north


def test_poses_keep_the_requested_rate_and_are_counted(sitl):
    cfg, _ = sitl([(0.0, 0.0, 0.0)])
    bridge, msgs, _ = _run(cfg, 2.0)
    b = bridge.report()["bodies"][0]
    assert b["received"] == b["published"] == len(msgs) > 0
    assert b["expected"] >= b["received"] * 0.5  # a 50 Hz nominal rate, of which a loaded machine may drop some


def test_an_instance_restarted_on_a_new_port_is_asked_again(sitl):
    cfg, inst = sitl([(0.0, 0.0, 0.0)])

    def restart():
        time.sleep(1.0)
        inst.px4[0].stop()
        time.sleep(0.5)
        inst.start(0, (1.0, 0.0, 0.0))  # a new process: another local port, streams nothing until asked

    _, msgs, _ = _run(cfg, 3.5, during=restart)
    assert np.allclose(msgs[-1].position, (0.0, 1.0, 0.0), atol=0.02)  # the new one, 1 m north
    assert any(c.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL for c in inst.px4[0].commands)


def test_a_system_id_not_in_the_config_is_ignored(sitl):
    cfg, inst = sitl([(0.0, 0.0, 0.0)])
    stray = inst.start(1)  # sysid 2, no agent maps to it
    _, msgs, _ = _run(cfg, 1.0)
    assert {m.sender for m in msgs} == {1}
    assert not any(c.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL for c in stray.commands)


def test_bridge_process_relays_stand_in_truth_over_zenoh(tmp_path, sitl):
    udp = free_port(socket.SOCK_DGRAM)
    zport = free_port()
    data = swarm_dict({"source": "px4-sitl", "origin": list(HOME), "connection": f"udpin:127.0.0.1:{udp}"},
                      agents=[{"id": 1}, {"id": 2}], listen_port=zport)
    inst = Instances(udp, [(0.0, 0.0, 0.0), (0.0, 2.0, 0.0)])
    proc = subprocess.Popen([sys.executable, "-m", "companion.cli", "mocap-bridge", "--config",
                             str(write_config(tmp_path, data))], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        from .test_bridge import _listen

        got = asyncio.run(_listen(zport, "mb/mocap/*", 60))
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
        inst.close()
    assert proc.returncode == 0, err
    last = {}
    for key, payload, t_recv in got:
        m = wire.decode(wire.Kind.MOCAP, payload, expected_id=keys.agent_id(key), now=t_recv)
        assert m.meas_time <= t_recv
        last[m.sender] = m
    assert set(last) == {1, 2}
    assert np.allclose(last[2].position, (2.0, 0.0, 0.0), atol=0.02)
    assert "agent 2 (sysid 2): expected" in out
