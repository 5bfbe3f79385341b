"""The bridge's ``px4-sitl`` source: the ground truth of PX4 SITL instances, as a mocap system.

PX4 SITL instance i (0-based) is MAVLink system id i + 1. Its GCS link
(PX4 v1.16 ``ROMFS/px4fmu_common/init.d-posix/px4-rc.mavlink``:
``mavlink start -x -u 18570+i -r 4000000 -f``, normal mode, no ``-o``, so to
the default remote port 14550 on localhost) sends from UDP 18570 + i to
14550, and PX4 answers the first address that talks to it there. The
offboard link (14580 + i -> 14540 + i) belongs to the daemons' MAVSDK; this
source does not touch it.

So the source listens on one UDP socket (``mocap.bridge.connection``,
default ``udpin:0.0.0.0:14550``), tells the instances apart by the sender's
system id and keeps each one's address. To every configured system id that
is heard but does not stream HIL_STATE_QUATERNION (msg 115) it sends
MAV_CMD_SET_MESSAGE_INTERVAL (511, param1 = 115, param2 = 1e6 / rate_hz us)
to that instance's own address, once a second until the stream flows (and
again if it stops, e.g. after a PX4 restart). PX4 fills the message from its
ground-truth topics (``vehicle_*_groundtruth``, published by SIH and Gazebo).

Each message becomes a pose in one ENU frame shared by all instances:

* position: lat/lon/alt (degE7, degE7, mm AMSL) relative to
  ``mocap.bridge.origin`` on the WGS-84 local tangent plane at the origin
  (:func:`geodetic_to_enu`);
* attitude: body FRD -> NED (w, x, y, z) turned into body FLU -> ENU
  (:func:`companion.vehicle.mavsdk_driver.ned_quaternion_to_enu`);
* time: the swarm clock when the datagram arrived (PX4's ``time_usec`` is its
  boot clock; on one machine the arrival is well under a millisecond later).

The position comes in steps: 1e-7 deg is 1.1 cm of latitude. A mocap system
resolves a tenth of a millimetre, and those steps, differentiated, were 0.1 m/s
of velocity noise in the daemon's estimator and in EKF2's vision fusion. So
each instance's position is de-quantized with the message's own ground-truth
velocity (vx, vy, vz, 1 cm/s steps): a complementary filter that integrates
the velocity over the message's time and pulls towards the measured position
with time constant :data:`SMOOTH_TAU` (:class:`TruthSmoother`). It adds no
lag (the velocity is the truth's) and is reset on a gap or a jump. The time
is PX4's ``time_usec`` where it is set; stock PX4 v1.16 leaves it 0 in this
message (``streams/HIL_STATE_QUATERNION.hpp`` never fills it), and then it is
the arrival time (monotonic) of the datagram.

MAVLink is pymavlink's: its parser (one per sender address) and its encoder;
only the socket is ours, because one socket serves every instance.
"""

from __future__ import annotations

import logging
import math
import os
import re
import socket
import threading
import time

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from ..config import SwarmConfig  # noqa: E402
from ..vehicle.mavsdk_driver import ned_quaternion_to_enu  # noqa: E402
from .bridge import Body, BridgeError, Sink, Source, check_unique  # noqa: E402

log = logging.getLogger("companion.mocap.px4_sitl")

HIL_STATE_QUATERNION = mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION  # 115
#: the messages the source reads (HEARTBEAT finds an instance's address, COMMAND_ACK answers the stream request);
#: PX4's GCS link sends some 40 more kinds, and pymavlink's pure-Python decoding of them was a quarter of the bridge
WANTED = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT, HIL_STATE_QUATERNION, mavlink.MAVLINK_MSG_ID_COMMAND_ACK})
REQUEST_EVERY = 1.0  # s between SET_MESSAGE_INTERVAL requests to an instance that does not stream
STREAM_STALE = 1.0  # s without HIL_STATE_QUATERNION: the stream stopped; ask again
GCS_SYSID, GCS_COMPID = 255, mavlink.MAV_COMP_ID_MISSIONPLANNER  # who the bridge is on the link

SMOOTH_TAU = 0.3  # s, TruthSmoother: how fast the integrated velocity is pulled to the 1 cm position steps
SMOOTH_RESET_M = 0.1  # a measured position this far from the prediction is a jump: start again from it
SMOOTH_MAX_GAP_S = 0.5  # a gap this long between messages: start again

# WGS-84
_A = 6378137.0
_F = 1.0 / 298.257223563
_E2 = _F * (2.0 - _F)


def geodetic_to_enu(lat: float, lon: float, alt: float, origin) -> np.ndarray:
    """(lat deg, lon deg, alt m) -> ENU metres from ``origin`` = (lat0, lon0, alt0), on the
    WGS-84 tangent plane at the origin: east = dlon (N + h0) cos lat0, north = dlat (M + h0),
    up = alt - alt0, with N and M the prime-vertical and meridian radii of curvature at lat0.
    Within 100 m of the origin it is off by less than 1 mm (the Earth's curvature drops
    the plane by d^2 / 2R: 0.8 mm at 100 m, 8 cm at 1 km)."""
    lat0, lon0, alt0 = (float(x) for x in origin)
    s = math.sin(math.radians(lat0))
    w = math.sqrt(1.0 - _E2 * s * s)
    n_radius = _A / w
    m_radius = _A * (1.0 - _E2) / (w * w * w)
    dlon = (float(lon) - lon0 + 180.0) % 360.0 - 180.0
    return np.array([math.radians(dlon) * (n_radius + alt0) * math.cos(math.radians(lat0)),
                     math.radians(float(lat) - lat0) * (m_radius + alt0),
                     float(alt) - alt0])


def hil_state_to_enu(msg, origin) -> tuple[np.ndarray, np.ndarray]:
    """HIL_STATE_QUATERNION -> (ENU position from ``origin``, body FLU -> ENU quaternion)."""
    p = geodetic_to_enu(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3, origin)
    return p, ned_quaternion_to_enu(msg.attitude_quaternion)


def hil_velocity_enu(msg) -> np.ndarray:
    """HIL_STATE_QUATERNION's ground-truth velocity (vx north, vy east, vz down; cm/s) in ENU m/s."""
    return np.array([msg.vy * 0.01, msg.vx * 0.01, -msg.vz * 0.01])


class TruthSmoother:
    """One body's position steps (1.1 cm) smoothed with its true velocity, without lag: on each sample at
    PX4 time ``t`` the last estimate is carried forward by the mean of the last and this velocity
    (trapezoid), then pulled towards the measured position by dt / ``tau``. A gap longer than
    ``max_gap``, time going back, or a measurement ``reset`` metres or more from the prediction starts
    again from the measurement."""

    def __init__(self, tau: float = SMOOTH_TAU, reset: float = SMOOTH_RESET_M, max_gap: float = SMOOTH_MAX_GAP_S):
        self.tau, self.reset_m, self.max_gap = tau, reset, max_gap
        self.t: float | None = None
        self.p = np.zeros(3)
        self.v = np.zeros(3)
        self.resets = 0

    def update(self, t: float, p_meas: np.ndarray, v: np.ndarray) -> np.ndarray:
        dt = None if self.t is None else t - self.t
        if dt is not None and 0.0 < dt <= self.max_gap:
            pred = self.p + 0.5 * (self.v + v) * dt
            if float(np.max(np.abs(p_meas - pred))) < self.reset_m:
                self.t, self.v = t, v
                self.p = pred + min(1.0, dt / self.tau) * (p_meas - pred)
                return self.p.copy()
        self.resets += self.t is not None
        self.t, self.p, self.v = t, np.array(p_meas, dtype=float), v
        return self.p.copy()


def wanted_frames(data: bytes, wanted=WANTED) -> bytes:
    """The MAVLink frames of ``data`` (one datagram: PX4 packs several frames in each) whose message id is in
    ``wanted``, for pymavlink to decode; the others are skipped on their headers alone. MAVLink v2: magic 0xFD,
    payload length, incompat flags (bit 0: 13 signature bytes follow), ..., 24-bit message id at bytes 7-9,
    then the payload and a 2-byte checksum; v1: magic 0xFE, 8-bit id at byte 5. A byte that starts no frame
    is skipped (pymavlink's robust parsing does the same); a frame cut off by the datagram's end is dropped."""
    out = []
    i, n = 0, len(data)
    while i < n:
        magic = data[i]
        if magic == 0xFD and i + 10 <= n:
            size = 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
            msgid = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
        elif magic == 0xFE and i + 6 <= n:
            size, msgid = 8 + data[i + 1], data[i + 5]
        else:
            nxt = [j for j in (data.find(b"\xfd", i + 1), data.find(b"\xfe", i + 1)) if j >= 0]
            if not nxt:
                break
            i = min(nxt)
            continue
        if i + size > n:
            break
        if msgid in wanted:
            out.append(data[i:i + size])
        i += size
    return b"".join(out)


def parse_udpin(url: str) -> tuple[str, int]:
    m = re.fullmatch(r"udpin:([^:]+):(\d{1,5})", url)
    if m is None:
        raise BridgeError(f"mocap.bridge.connection: expected udpin:HOST:PORT, got {url!r}")
    return m.group(1), int(m.group(2))


class _Instance:
    """What the source knows of one configured system id."""

    def __init__(self, body: Body):
        self.body = body
        self.sysid = int(body.ref)
        self.addr: tuple[str, int] | None = None
        self.last_rx = -math.inf  # monotonic time of the newest HIL_STATE_QUATERNION
        self.last_request = -math.inf
        self.requests = 0
        self.acks: dict[int, int] = {}  # MAV_RESULT -> count
        self.warned = False
        self.invalid = 0
        self.smoother = TruthSmoother()


class Px4SitlSource(Source):
    """PX4 SITL ground truth over the instances' GCS links; see the module docstring."""

    def __init__(self, cfg: SwarmConfig, bodies: list[Body], **kw):
        super().__init__(cfg, bodies, **kw)
        self.nominal_rate = float(self.bcfg.rate_hz)
        self.host, self.port = parse_udpin(self.bcfg.connection)
        self._instances = {int(b.ref): _Instance(b) for b in bodies}
        self._sock: socket.socket | None = None
        self._mav = mavlink.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        self._parsers: dict[tuple[str, int], mavlink.MAVLink] = {}
        self._others: set[int] = set()
        self._lock = threading.Lock()
        self.origin = None if self.bcfg.origin is None else tuple(self.bcfg.origin)

    @classmethod
    def resolve(cls, cfg: SwarmConfig) -> list[Body]:
        out = []
        for m, a in enumerate(cfg.agents):
            rb = a.mocap.rigid_body
            if isinstance(rb, str):
                raise BridgeError(f"agents[{m}].mocap.rigid_body: the px4-sitl source needs the instance's MAVLink "
                                  f"system id (1..255), got {rb!r}")
            sysid = rb if rb is not None else (a.vehicle.system_id or a.id)
            if not 1 <= sysid <= 255:
                raise BridgeError(f"agents[{m}]: MAVLink system id {sysid} is not in 1..255 (set "
                                  f"agents[{m}].mocap.rigid_body to the PX4 instance's system id)")
            out.append(Body(a.id, sysid, f"sysid {sysid}"))
        return check_unique(out, "the px4-sitl source matches system ids")

    def describe(self) -> str:
        return f"px4-sitl on {self.bcfg.connection}"

    def diagnose(self) -> str:
        with self._lock:
            heard = sorted(i.sysid for i in self._instances.values() if i.addr is not None)
            others = sorted(self._others)
            asked = {i.sysid: (i.requests, dict(i.acks)) for i in self._instances.values() if i.requests}
        parts = [f"heard sysid {', '.join(map(str, heard))}" if heard else
                 f"heard no configured system id on UDP {self.port} (is PX4 SITL running? its GCS links send to 14550)"]
        if others:
            parts.append(f"also heard sysid {', '.join(map(str, others))} (not in the config)")
        for sysid, (n, acks) in asked.items():
            parts.append(f"sysid {sysid}: {n} requests, acks {acks or 'none'}")
        return "; ".join(parts)

    def open(self) -> None:
        if self.origin is None:
            raise BridgeError("mocap.bridge.origin: required for the px4-sitl source: [lat, lon, alt] of the swarm "
                              "frame's origin (e.g. PX4_HOME_LAT, PX4_HOME_LON, PX4_HOME_ALT of the first instance)")
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.host, self.port))
        except OSError as exc:
            sock.close()
            raise BridgeError(f"cannot listen on {self.bcfg.connection}: {exc.strerror or exc} (another bridge or a "
                              f"ground station such as QGroundControl on that port?)") from None
        sock.settimeout(0.05)
        self._sock = sock

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    # -------------------------------------------------------------- the source thread

    def _send(self, msg, addr: tuple[str, int]) -> None:
        sock = self._sock
        if sock is None:
            return
        buf = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        try:
            sock.sendto(buf, addr)
        except OSError as exc:
            log.debug("sendto %s failed: %s", addr, exc)

    def _request_streams(self, now: float) -> None:
        interval_us = 1e6 / self.nominal_rate
        for inst in self._instances.values():
            if inst.addr is None or now - inst.last_rx < STREAM_STALE or now - inst.last_request < REQUEST_EVERY:
                continue
            inst.last_request = now
            inst.requests += 1
            self._send(self._mav.command_long_encode(inst.sysid, mavlink.MAV_COMP_ID_AUTOPILOT1,
                                                     mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, min(inst.requests - 1, 255),
                                                     HIL_STATE_QUATERNION, interval_us, 0, 0, 0, 0, 0), inst.addr)
            if inst.requests == 1:
                log.info("sysid %d at %s:%d: asked for HIL_STATE_QUATERNION at %g Hz", inst.sysid, *inst.addr,
                         self.nominal_rate)
            elif inst.requests == 4 and not inst.warned:
                inst.warned = True
                log.warning("sysid %d: no HIL_STATE_QUATERNION after %d requests (acks %s); does this simulator "
                            "publish ground truth?", inst.sysid, inst.requests - 1, inst.acks or "none")

    def run(self, sink: Sink, stop: threading.Event) -> None:
        clock, origin = self.clock, self.origin
        next_check = 0.0
        while not stop.is_set():
            sock = self._sock
            if sock is None:
                return
            mono = time.monotonic()
            if mono >= next_check:
                next_check = mono + 0.05
                self._request_streams(mono)
            try:
                data, addr = sock.recvfrom(4096)
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                if stop.is_set() or self._sock is None:
                    return
                continue
            t = clock()
            parser = self._parsers.get(addr)
            if parser is None:
                parser = self._parsers[addr] = mavlink.MAVLink(None)
                parser.robust_parsing = True
            data = wanted_frames(data)
            if not data:
                continue
            try:
                msgs = parser.parse_buffer(data) or []
            except Exception as exc:  # noqa: BLE001 - a bad datagram must not end the source
                log.debug("bad datagram from %s: %s", addr, exc)
                continue
            for msg in msgs:
                self._handle(msg, addr, t, time.monotonic(), sink, origin)

    def _handle(self, msg, addr, t: float, mono: float, sink: Sink, origin) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA" or msg.get_srcComponent() != mavlink.MAV_COMP_ID_AUTOPILOT1:
            return
        sysid = msg.get_srcSystem()
        inst = self._instances.get(sysid)
        if inst is None:
            if sysid not in self._others:
                with self._lock:
                    self._others.add(sysid)
                log.info("sysid %d at %s:%d is not in the config; ignored", sysid, *addr)
            return
        if inst.addr != addr:
            if inst.addr is not None:
                log.info("sysid %d moved from %s:%d to %s:%d", sysid, *inst.addr, *addr)
            with self._lock:
                inst.addr = addr
        if mtype == "HIL_STATE_QUATERNION":
            if inst.last_rx == -math.inf:
                log.info("sysid %d streams HIL_STATE_QUATERNION", sysid)
            inst.last_rx = mono
            try:
                p, q = hil_state_to_enu(msg, origin)
            except ValueError:  # an all-zero quaternion before PX4 has ground truth
                inst.invalid += 1
                return
            # stock PX4 v1.16 leaves time_usec 0 here (streams/HIL_STATE_QUATERNION.hpp never sets it): then the
            # smoother runs on the arrival time; with 0 it saw no time pass and passed the 1 cm steps through
            stamp = msg.time_usec * 1e-6 if msg.time_usec > 0 else mono
            p = inst.smoother.update(stamp, p, hil_velocity_enu(msg))
            sink.on_pose(inst.body.agent, t, p, q)
        elif mtype == "COMMAND_ACK" and msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            with self._lock:
                inst.acks[msg.result] = inst.acks.get(msg.result, 0) + 1
            if msg.result != mavlink.MAV_RESULT_ACCEPTED:
                log.warning("sysid %d refused SET_MESSAGE_INTERVAL(HIL_STATE_QUATERNION): result %d", sysid,
                            msg.result)
