"""A pymavlink program that behaves like PX4 v1.16 towards MAVSDK.

One :class:`PX4StandIn` is one PX4 SITL instance as MAVSDK sees it: the
same port scheme (instance ``i`` is system id ``1 + i``, sends to UDP
``127.0.0.1:14540 + i`` and binds ``18570 + i`` or an ephemeral port), the
same connection handshake (AUTOPILOT_VERSION, REQUEST_MESSAGE,
SET_MESSAGE_INTERVAL, parameters, PING, TIMESYNC), the same HEARTBEAT
mode encoding (``px4_custom_mode.h``), the same telemetry MAVSDK's health
and position plugins read, and the same command semantics for arming,
takeoff, land, mode switches, flight termination and OFFBOARD (including
the offboard-loss failsafe). Behind it a plant from
:mod:`sim_harness.plants` is stepped in real time at 100 Hz.

Use it in-process::

    with PX4StandIn(instance=0) as px4:     # start() / stop()
        ...                                  # MAVSDK: udpin://0.0.0.0:14540
        px4.pilot_mode_switch("POSCTL")
        px4.setpoints[-1].velocity

or as a program: ``python -m sim_harness.px4_standin --instance 0
[--plant realistic|ideal]`` (exits 0 on SIGTERM / SIGINT).

docs/px4_standin.md lists which PX4 source each behaviour mirrors and what
is left out.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import socket
import threading
import time
from collections import Counter, deque
from collections.abc import Callable

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from .commander import Commander  # noqa: E402
from companion.models.autopilot import Body, LandDetector  # noqa: E402

from .control import Controllers  # noqa: E402
from .link import (  # noqa: E402
    TIMESYNC_CONVERGENCE,
    _DEFAULT_HOME,
    _STREAM_DEFAULT_HZ,
    Link,  # noqa: E402
    _Writer,
)
from .modes import custom_mode_of  # noqa: E402
from .params import (
    PARAM_DEFAULTS,  # noqa: E402
    Parameters,  # noqa: E402
)
from .records import CommandRecord, Setpoint, _EvSample  # noqa: E402

_log = logging.getLogger("sim_harness.px4_standin")

class PX4StandIn(Link, Commander, Controllers, Parameters):
    """A PX4 v1.16 stand-in on UDP, for MAVSDK (see module docstring).

    Parameters
    ----------
    instance: SITL instance ``i``: system id ``1 + i``, GCS port ``14540 + i``.
    plant: ``"realistic"`` or ``"ideal"``: the body of :class:`companion.models.autopilot.Body`.
    gcs_host, gcs_port: where to send before any packet arrived (then: the sender).
    local_port: port to bind; None = ``18570 + i`` like SITL, 0 = ephemeral.
    home: (lat deg, lon deg, alt m AMSL) of home and of the local NED origin.
    start_ned: initial position (NED, m) relative to the origin, on the ground (z is forced to 0).
    armable: answer health "armable" and accept arming.
    rc: an RC receiver is present (SYS_STATUS RC bit; arming in manual modes allowed).
    params: overrides of :data:`PARAM_DEFAULTS`.
    rate_hz: physics / control rate (PX4 runs the position controller at the estimator rate).
    max_setpoints: length of the :attr:`setpoints` record.
    ground_z: the ENU height the local estimate reads on the ground without vision height (PX4 v1.16
        SIH with its GNSS-based EKF2 read -0.27 and -0.80 m); the estimate keeps that bias in flight.
    gcs_link: (host, port) of a ground station, as SITL's GCS link sends to UDP 14550: HEARTBEAT at 1 Hz
        goes there (from this stand-in's one socket); what it sends back is answered, but never moves the
        MAVSDK stream. Streams asked for with SET_MESSAGE_INTERVAL that PX4 does not stream by default
        (HIL_STATE_QUATERNION: the plant's ground truth) go to whoever asked, as PX4 sets streams per link.
    """

    def __init__(
        self,
        instance: int = 0,
        *,
        plant: str = "realistic",
        gcs_host: str = "127.0.0.1",
        gcs_port: int | None = None,
        local_port: int | None = None,
        home: tuple[float, float, float] = _DEFAULT_HOME,
        start_ned: tuple[float, float, float] = (0.0, 0.0, 0.0),
        armable: bool = True,
        rc: bool = False,
        params: dict[str, float] | None = None,
        rate_hz: float = 100.0,
        max_setpoints: int = 100_000,
        ground_z: float = 0.0,
        gcs_link: tuple[str, int] | None = None,
    ) -> None:
        if not 0 <= instance <= 253:
            raise ValueError(f"instance must be in 0..253, got {instance}")
        self.instance = int(instance)
        self.system_id = 1 + self.instance
        self.component_id = mavlink.MAV_COMP_ID_AUTOPILOT1
        self.gcs_address: tuple[str, int] = (gcs_host, 14540 + self.instance if gcs_port is None else int(gcs_port))
        self._bind_port = 18570 + self.instance if local_port is None else int(local_port)
        self.rate_hz = float(rate_hz)
        self.T = 1.0 / self.rate_hz

        self._lock = threading.RLock()
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._sock: socket.socket | None = None
        self._t0 = time.monotonic()

        # parameters
        self._param_types = {k: v[0] for k, v in PARAM_DEFAULTS.items()}
        self._params = {k: float(v[1]) for k, v in PARAM_DEFAULTS.items()}
        self._params["MAV_SYS_ID"] = float(self.system_id)
        for k, v in (params or {}).items():
            if k not in self._params:
                raise KeyError(f"unknown parameter {k!r}")
            self._params[k] = float(v)
        self._param_names = sorted(self._params)

        # vehicle
        self._plant = Body(plant, self.T, self._plant_params())
        self._plant.reset(np.array([start_ned[0], start_ned[1], 0.0]), np.zeros(3))
        self.plant_kind = plant
        self._origin = (float(home[0]), float(home[1]), float(home[2]))
        self._home = self._origin
        self._home_ned = np.array([start_ned[0], start_ned[1], 0.0])
        self._yaw = 0.0
        self.ground_z = float(ground_z)
        self._yaw_rate = 0.0
        self._armable = bool(armable)
        self._rc = bool(rc)
        self._armed = False
        self._motors_off = False  # flight termination / kill in air
        self._user_mode = "AUTO_LOITER"  # Commander: Hold once position is valid and no mode was chosen
        self._nav_state = "AUTO_LOITER"
        self._nav_state_after_disarming = "AUTO_LOITER"
        self._failsafe: str | None = None
        self._ld = LandDetector()  # self._landed
        self._target = self._plant.p  # position target (NED) of AUTO / POSCTL modes
        self._takeoff_alt = 0.0
        self._takeoff_ground = 0.0  # NED z of the estimate's ground the last take-off started from (home)
        self._rtl_phase = ""
        self._rtl_alt = 0.0
        self._battery = 1.0
        self._flight_uuid = 0
        self._arming_time_utc = 0
        self._takeoff_time_utc = 0

        # offboard
        self._last_ocm = -math.inf  # time of the last valid offboard setpoint (offboard_control_mode)
        self._trajectory: Setpoint | None = None
        self._last_valid_sp: Setpoint | None = None
        self._setpoints: deque[Setpoint] = deque(maxlen=max_setpoints)
        self.setpoint_count = 0

        # MAVLink timesync (answers to our TIMESYNC requests)
        self.timesync_samples = 0
        self.timesync_convergence = TIMESYNC_CONVERGENCE
        self._timesync_offset_us = 0.0

        # external vision
        self._ev: _EvSample | None = None
        self.odometry_count = 0
        self.vision_position_count = 0

        # link
        self._link_down_until = 0.0
        self._link_down = False
        self._refuse: dict[int, list[int]] = {}
        self._gcs_seen: tuple[int, int] | None = None
        self._last_gcs_heartbeat = -math.inf

        # bookkeeping
        self.received: Counter[str] = Counter()
        self.sent: Counter[str] = Counter()
        self.commands: deque[CommandRecord] = deque(maxlen=10_000)
        self.statustexts: deque[tuple[float, int, str]] = deque(maxlen=1000)
        self.mode_changes: deque[tuple[float, str]] = deque(maxlen=10_000)
        self._intervals: dict[int, float] = {k: 1.0 / v for k, v in _STREAM_DEFAULT_HZ.items()}
        self._next_due: dict[int, float] = {}
        self._param_queue: deque[tuple[int, tuple[str, int] | None]] = deque()
        self._dest: tuple[str, int] | None = None
        self._reply_addr: tuple[str, int] | None = None
        self._gcs_locked = False
        self.gcs_link = None if gcs_link is None else (str(gcs_link[0]), int(gcs_link[1]))
        self._requested: dict[tuple[int, tuple[str, int]], float] = {}  # (msg id, requester) -> interval
        self._requested_due: dict[tuple[int, tuple[str, int]], float] = {}
        self._gcs_link_due = 0.0

        self._mav = mavlink.MAVLink(_Writer(self), srcSystem=self.system_id, srcComponent=self.component_id)
        self._mav.robust_parsing = True
        self._rx_mav = mavlink.MAVLink(None, srcSystem=self.system_id, srcComponent=self.component_id)
        self._rx_mav.robust_parsing = True

    # ------------------------------------------------------------------
    # lifecycle
    # ------------------------------------------------------------------

    def start(self) -> PX4StandIn:
        """Bind, then run the receive and the 100 Hz vehicle threads. Returns self."""
        if self._threads:
            raise RuntimeError("already started")
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("0.0.0.0", self._bind_port))
        sock.settimeout(0.05)
        self._sock = sock
        self._t0 = time.monotonic()
        self._stop.clear()
        for name, fn in (("rx", self._rx_loop), ("vehicle", self._vehicle_loop)):
            t = threading.Thread(target=fn, name=f"px4-standin-{self.instance}-{name}", daemon=True)
            self._threads.append(t)
            t.start()
        _log.info("PX4 stand-in %d (sysid %d) on UDP %d -> %s:%d", self.instance, self.system_id,
                  self.local_port, *self.gcs_address)
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the threads and close the socket (idempotent)."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout)
        self._threads = []
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> PX4StandIn:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def local_port(self) -> int:
        """The bound UDP port (after start())."""
        if self._sock is None:
            return self._bind_port
        return self._sock.getsockname()[1]

    # ------------------------------------------------------------------
    # state for tests
    # ------------------------------------------------------------------

    @property
    def mode(self) -> str:
        """Current nav_state name (what HEARTBEAT reports), e.g. 'AUTO_LOITER', 'OFFBOARD', 'POSCTL'."""
        with self._lock:
            return self._nav_state

    @property
    def user_mode(self) -> str:
        """The user-intended mode (differs from :attr:`mode` while a failsafe holds)."""
        with self._lock:
            return self._user_mode

    @property
    def custom_mode(self) -> int:
        return custom_mode_of(self.mode)

    @property
    def failsafe(self) -> str | None:
        with self._lock:
            return self._failsafe

    @property
    def armed(self) -> bool:
        with self._lock:
            return self._armed

    @property
    def landed(self) -> bool:
        with self._lock:
            return self._landed

    @property
    def position_ned(self) -> np.ndarray:
        """True position (m, NED) relative to the local origin."""
        with self._lock:
            return self._plant.p

    @property
    def velocity_ned(self) -> np.ndarray:
        with self._lock:
            return self._plant.v

    @property
    def estimated_position_ned(self) -> np.ndarray:
        """What LOCAL_POSITION_NED reports: external vision where EKF2_EV_CTRL fuses it, else the truth."""
        with self._lock:
            return self._est()[0]

    @property
    def yaw(self) -> float:
        with self._lock:
            return self._yaw

    @property
    def setpoints(self) -> list[Setpoint]:
        """Every SET_POSITION_TARGET_LOCAL_NED received so far (a copy)."""
        with self._lock:
            return list(self._setpoints)

    def setpoints_since(self, t: float) -> list[Setpoint]:
        with self._lock:
            return [s for s in self._setpoints if s.t >= t]

    @property
    def last_ev(self) -> _EvSample | None:
        """Latest external-vision sample (ODOMETRY or VISION_POSITION_ESTIMATE), NED."""
        with self._lock:
            return self._ev

    @property
    def home(self) -> tuple[float, float, float]:
        with self._lock:
            return self._home

    @property
    def link_up(self) -> bool:
        with self._lock:
            return not self._link_is_down(time.monotonic())

    def get_param(self, name: str) -> float:
        with self._lock:
            return self._params[name]

    def wait_for(self, predicate: Callable[[PX4StandIn], bool], timeout: float, poll: float = 0.01) -> bool:
        """Poll ``predicate(self)`` until true or ``timeout`` s pass; returns the last value."""
        end = time.monotonic() + timeout
        while True:
            if predicate(self):
                return True
            if time.monotonic() >= end:
                return False
            time.sleep(poll)

    # ------------------------------------------------------------------
    # test hooks
    # ------------------------------------------------------------------

    def pilot_mode_switch(self, mode: str = "POSCTL") -> bool:
        """As if the RC pilot flipped the mode switch (Commander: user mode intention from RC). True if taken."""
        name = self._mode_name(mode)
        with self._lock:
            ok, why = self._change_user_mode(name, source="rc")
            if not ok:
                self._statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Switching to {name} is currently not available ({why})")
            return ok

    def drop_link(self, seconds: float | None = None) -> None:
        """Stop sending and ignore everything received for ``seconds`` (None: until :meth:`restore_link`)."""
        with self._lock:
            self._link_down = True
            self._link_down_until = math.inf if seconds is None else time.monotonic() + float(seconds)

    def restore_link(self) -> None:
        with self._lock:
            self._link_down = False
            self._link_down_until = 0.0

    def refuse_next(self, command_id: int, result: int = mavlink.MAV_RESULT_TEMPORARILY_REJECTED) -> None:
        """NACK the next COMMAND_LONG/INT with this id with ``result`` (queued per id)."""
        with self._lock:
            self._refuse.setdefault(int(command_id), []).append(int(result))

    def set_home(self, lat: float, lon: float, alt: float) -> None:
        """Set the home position (as MAV_CMD_DO_SET_HOME: the local origin stays)."""
        with self._lock:
            self._home = (float(lat), float(lon), float(alt))
            self._home_ned = self._global_to_ned(lat, lon, alt)
            self._send_home_position()

    def set_armable(self, armable: bool) -> None:
        """Make the pre-arm checks pass / fail (SYS_STATUS MAV_SYS_STATUS_PREARM_CHECK health)."""
        with self._lock:
            self._armable = bool(armable)

    def set_param(self, name: str, value: float) -> None:
        with self._lock:
            self._set_param(name, float(value))

    def set_mode(self, mode: str) -> bool:
        """Change the mode as a GCS command would (same checks as DO_SET_MODE)."""
        with self._lock:
            return self._change_user_mode(self._mode_name(mode), source="gcs")[0]


# --------------------------------------------------------------------------
# program
# --------------------------------------------------------------------------


def _parse_address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError("expected HOST:PORT")
    return host, int(port)


def _parse_home(text: str) -> tuple[float, float, float]:
    parts = [float(x) for x in text.split(",")]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError("home must be LAT,LON,ALT")
    return parts[0], parts[1], parts[2]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim_harness.px4_standin",
                                 description="A PX4 v1.16 stand-in for MAVSDK on UDP (one SITL instance).")
    ap.add_argument("--instance", type=int, default=0, help="SITL instance i: sysid 1+i, GCS port 14540+i")
    ap.add_argument("--plant", choices=("realistic", "ideal"), default="realistic")
    ap.add_argument("--local-port", type=int, default=None, help="UDP port to bind (default 18570+i, 0 = ephemeral)")
    ap.add_argument("--gcs-host", default="127.0.0.1")
    ap.add_argument("--gcs-port", type=int, default=None, help="default 14540+i")
    ap.add_argument("--home", type=_parse_home, default=_DEFAULT_HOME, help="LAT,LON,ALT of home / local origin")
    ap.add_argument("--start-ned", type=_parse_home, default=(0.0, 0.0, 0.0), help="N,E,D start position (m)")
    ap.add_argument("--ground-z", type=float, default=0.0, metavar="M",
                    help="ENU height the local estimate reads on the ground (SIH's GNSS EKF2: -0.3 to -0.8)")
    ap.add_argument("--gcs-link", type=_parse_address, default=None, metavar="HOST:PORT",
                    help="a ground station like SITL's GCS link (127.0.0.1:14550): heartbeats, requested streams")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE", help="parameter override")
    ap.add_argument("--log-level", default="INFO")
    args = ap.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    overrides: dict[str, float] = {}
    for kv in args.param:
        name, _, value = kv.partition("=")
        overrides[name.strip()] = float(value)
    stand_in = PX4StandIn(args.instance, plant=args.plant, local_port=args.local_port, gcs_host=args.gcs_host,
                          gcs_port=args.gcs_port, home=args.home, start_ned=args.start_ned, params=overrides,
                          ground_z=args.ground_z, gcs_link=args.gcs_link)
    done = threading.Event()

    def _on_signal(signum, frame):  # noqa: ARG001
        done.set()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    stand_in.start()
    print(f"px4_standin instance {args.instance} sysid {stand_in.system_id} udp {stand_in.local_port} -> "
          f"{stand_in.gcs_address[0]}:{stand_in.gcs_address[1]}", flush=True)
    try:
        while not done.wait(0.5):
            pass
    finally:
        stand_in.stop()
    return 0

