"""Mocap drivers: ``sim`` (poses from the in-process sim vehicle) and
``zenoh`` (MOCAP messages on <prefix>/mocap/<id>, from the ground station's
mocap bridge)."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from .. import frames, keys, wire
from ..ratelimit import BURST_S, RateLimiter
from .base import MocapSource, Pose

log = logging.getLogger("companion.mocap")


class SimMocap(MocapSource):
    """Poses read from a vehicle that simulates motion capture (``Vehicle.measure``, e.g. a SimVehicle) at
    the moment they are asked for, with its noise; ``latency`` (s, the vehicle's ``measure_latency``) dates
    each pose that much before the reading. ``stop()`` / ``resume()`` (the faults ``mocap_off`` /
    ``mocap_on``) simulate the cameras losing the rigid body."""

    def __init__(self, vehicle, clock=time.time, latency: float = 0.0):
        self.vehicle = vehicle
        self.clock = clock
        self.latency = latency
        self.running = True

    async def start(self) -> None:
        pass

    async def close(self) -> None:
        pass

    def stop(self) -> None:
        self.running = False

    def resume(self) -> None:
        self.running = True

    @property
    def faults(self):
        return {"mocap_off": self.stop, "mocap_on": self.resume}

    def latest(self) -> Pose | None:
        if not self.running:
            return None
        t, p, v = self.vehicle.measure()
        return Pose(t - self.latency, self.clock(), np.asarray(p, float), np.array([1.0, 0.0, 0.0, 0.0]),
                    np.asarray(v, float))


class VehicleMocap(MocapSource):
    """The autopilot's own local position and velocity as the agent's state,
    shifted by ``origin`` (where that vehicle's local frame starts in the swarm frame)."""

    def __init__(self, vehicle, origin=None, clock=time.time):
        self.vehicle = vehicle
        self.origin = np.zeros(3) if origin is None else np.asarray(origin, dtype=float)
        self.clock = clock

    async def start(self) -> None:
        pass

    async def close(self) -> None:
        pass

    def latest(self) -> Pose | None:
        st = self.vehicle.state()
        if not st.connected or not np.all(np.isfinite(st.position)):
            return None
        v = st.velocity if np.all(np.isfinite(st.velocity)) else None
        return Pose(st.time, self.clock(), st.position + self.origin, np.array([1.0, 0.0, 0.0, 0.0]), v)


#: poses a second one body's key may bring before the rest are dropped undecoded (mocap systems stream at
#: most a few hundred): a flood on the key costs a bucket check per sample, not a decode and a forward.
MOCAP_RATE_MAX = 1000.0


class ZenohMocap(MocapSource):
    """MOCAP messages for this agent over the transport, converted to ENU.
    ``on_pose`` (if given) is called with each accepted pose, e.g. to forward
    it to PX4's EKF2 at the mocap rate. Poses are taken on the transport's own
    thread (``subscribe_direct``), one at a time: ``on_pose`` must be thread-safe."""

    def __init__(self, transport, prefix: str, agent_id: int, drops: wire.DropCounter, clock=time.time,
                 future_tolerance: float = 0.05, on_pose=None):
        self.transport = transport
        self.key = keys.mocap(prefix, agent_id)
        self.agent_id = agent_id
        self.drops = drops
        self.clock = clock
        self.future_tolerance = future_tolerance
        self._latest: Pose | None = None
        self._lock = threading.Lock()
        self.limit = RateLimiter(MOCAP_RATE_MAX, MOCAP_RATE_MAX * BURST_S, max_keys=1)
        self.received = 0
        self.on_pose = on_pose

    async def start(self) -> None:
        self.transport.subscribe_direct(self.key, self._on_sample)

    async def close(self) -> None:
        pass  # the transport undeclares its subscribers on close

    def _on_sample(self, key: str, payload: bytes, recv_time: float) -> None:
        with self._lock:  # a transport may deliver from more than one thread
            self._take(key, payload, recv_time)

    def _take(self, key: str, payload: bytes, recv_time: float) -> None:
        if not self.limit.allow(None, recv_time):
            self.drops.record("rate_limited")
            return
        msg, reason = wire.safe_decode(wire.Kind.MOCAP, payload, expected_id=keys.agent_id(key), now=recv_time,
                                       future_tolerance=self.future_tolerance, drops=self.drops)
        if msg is None:
            log.debug("mocap message dropped: %s", reason)
            return
        if msg.sender != self.agent_id:
            self.drops.record("id_mismatch")
            return
        if self._latest is not None and msg.meas_time <= self._latest.meas_time:
            self.drops.record("out_of_order")
            return
        frame = {wire.Frame.ENU: frames.ENU, wire.Frame.NED: frames.NED,
                 wire.Frame.OPTITRACK_YUP: frames.OPTITRACK_YUP}[wire.Frame(msg.frame)]
        self._latest = Pose(msg.meas_time, recv_time, frames.position_to_enu(msg.position, frame),
                            frames.quaternion_to_enu(msg.quaternion, frame))
        self.received += 1
        if self.on_pose is not None:
            try:
                self.on_pose(self._latest)
            except Exception:  # forwarding must never break the pose intake
                log.exception("forwarding a mocap pose failed")

    def latest(self) -> Pose | None:
        return self._latest
