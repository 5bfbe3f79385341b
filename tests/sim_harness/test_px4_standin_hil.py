"""The stand-in's ground truth stream (HIL_STATE_QUATERNION) and its GCS link, over loopback UDP with pymavlink."""

from __future__ import annotations

import math
import os
import socket
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from sim_harness.px4_standin import PX4StandIn  # noqa: E402


HIL = mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
HOME = (47.397742, 8.545594, 488.0)


class Peer:
    """A UDP socket speaking pymavlink as sysid 255: a ground station or the stand-in's MAVSDK side."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.src: tuple[str, int] | None = None

    def send(self, msg, addr) -> None:
        self.sock.sendto(msg.pack(self.mav), addr)

    def _gather(self, mtype: str, timeout: float, pred) -> tuple[list, bool]:
        out, end = [], time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                data, addr = self.sock.recvfrom(4096)
            except (TimeoutError, socket.timeout):
                continue
            for m in self.parser.parse_buffer(data) or []:
                if m.get_type() == mtype:
                    self.src = addr
                    out.append(m)
                    if pred(m):
                        return out, True
        return out, False

    def recv(self, mtype: str, timeout: float = 3.0, pred=lambda m: True) -> list:
        """Messages of ``mtype`` until one matches ``pred`` (all of them, oldest first), or [] on timeout."""
        out, matched = self._gather(mtype, timeout, pred)
        return out if matched else []

    def collect(self, mtype: str, seconds: float) -> list:
        return self._gather(mtype, seconds, lambda m: False)[0]

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def rig():
    made = []

    def make(**kw):
        mavsdk_side, gcs = Peer(), Peer()
        px4 = PX4StandIn(0, plant="ideal", local_port=0, gcs_port=mavsdk_side.port,
                         gcs_link=("127.0.0.1", gcs.port), home=HOME, **kw).start()
        made.append((px4, mavsdk_side, gcs))
        return px4, mavsdk_side, gcs

    yield make
    for px4, a, b in made:
        px4.stop()
        a.close()
        b.close()


def _ask(gcs: Peer, px4: PX4StandIn, interval_us: float) -> None:
    gcs.send(gcs.mav.command_long_encode(px4.system_id, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, HIL,
                                         interval_us, 0, 0, 0, 0, 0), ("127.0.0.1", px4.local_port))


def test_gcs_link_receives_heartbeats_from_the_stand_in(rig):
    px4, _, gcs = rig()
    hb = gcs.recv("HEARTBEAT")
    assert hb and hb[-1].get_srcSystem() == px4.system_id
    assert gcs.src == ("127.0.0.1", px4.local_port)


def test_hil_state_quaternion_is_not_streamed_unasked(rig):
    px4, mavsdk_side, gcs = rig()
    assert gcs.recv("HEARTBEAT")
    assert gcs.recv("HIL_STATE_QUATERNION", timeout=0.5) == []
    assert mavsdk_side.recv("HIL_STATE_QUATERNION", timeout=0.3) == []


def test_requested_hil_state_quaternion_goes_to_the_requester_only(rig):
    px4, mavsdk_side, gcs = rig()
    _ask(gcs, px4, 20_000)
    acks = gcs.recv("COMMAND_ACK", pred=lambda m: m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL)
    assert acks and acks[-1].result == mavlink.MAV_RESULT_ACCEPTED
    assert gcs.recv("HIL_STATE_QUATERNION")
    assert mavsdk_side.recv("HIL_STATE_QUATERNION", timeout=0.3) == []


def test_hil_state_quaternion_rate_follows_the_requested_interval(rig):
    px4, _, gcs = rig()
    _ask(gcs, px4, 20_000)  # 50 Hz
    assert gcs.recv("HIL_STATE_QUATERNION")
    msgs = gcs.collect("HIL_STATE_QUATERNION", 1.0)
    assert 20 <= len(msgs) <= 55  # one second of a 50 Hz stream from a 100 Hz loop (a loaded machine drops some)


def test_hil_state_quaternion_carries_the_plant_truth_as_global_position(rig):
    px4, _, gcs = rig(start_ned=(3.0, 4.0, 0.0))
    _ask(gcs, px4, 20_000)
    m = gcs.recv("HIL_STATE_QUATERNION")[-1]
    lat0, lon0, alt0 = HOME
    r = 6371000.0  # the stand-in's lib/geo radius
    assert m.lat == round((lat0 + math.degrees(3.0 / r)) * 1e7)
    assert m.lon == round((lon0 + math.degrees(4.0 / (r * math.cos(math.radians(lat0))))) * 1e7)
    assert m.alt == round(alt0 * 1000)
    assert np.allclose(m.attitude_quaternion, [1.0, 0.0, 0.0, 0.0], atol=1e-6)  # level, nose north (FRD -> NED)
    assert (m.vx, m.vy, m.vz) == (0, 0, 0)
    assert m.get_srcSystem() == px4.system_id


def test_interval_minus_one_stops_the_requested_stream(rig):
    px4, _, gcs = rig()
    _ask(gcs, px4, 20_000)
    assert gcs.recv("HIL_STATE_QUATERNION")
    _ask(gcs, px4, -1)
    gcs.recv("COMMAND_ACK", pred=lambda m: m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL)
    time.sleep(0.1)
    assert gcs.recv("HIL_STATE_QUATERNION", timeout=0.4) == []


def test_gcs_link_traffic_does_not_move_the_mavsdk_stream(rig):
    px4, mavsdk_side, gcs = rig()
    _ask(gcs, px4, 20_000)
    assert gcs.recv("HIL_STATE_QUATERNION")
    assert px4.gcs_address == ("127.0.0.1", mavsdk_side.port)
    assert mavsdk_side.recv("HEARTBEAT")
