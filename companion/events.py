"""Sensor readings to state-machine events: the pure part of each tick's checks.

Each check reads what the sensors and the network say (the mocap pose, the
vehicle's state, when peers and the ground were last heard) together with
the state machine's phase, and yields the events (``statemachine`` event,
detail) the daemon fires. Nothing here does IO, sleeps or changes the state
machine: the daemon fires each event as it is yielded, so that a check later
in the same tick sees the phase the earlier one led to (BOOT ->
VehicleConnected -> ConnectedInAir).
"""

from __future__ import annotations

import logging
from typing import Callable, Iterator

import numpy as np

from . import statemachine as S
from .safety import Geofence, MocapStatus, MocapWatch, SeparationMonitor
from .vehicle.base import AutopilotMode

log = logging.getLogger("companion")

TAKEOVER_SETTLE = 2.0  # s after a mode command before a different autopilot mode counts as a takeover
PEER_START_GRACE = 2.0  # s after entering FORMATION before a peer still out of it makes this agent hover (PeerHold)

Events = Iterator[tuple[object, str]]
_LANDING = (S.Phase.LANDING, S.Phase.FAILSAFE_LAND, S.Phase.STANDDOWN, S.Phase.KILLED)
_FLOORED = (S.Phase.HOVER, S.Phase.FORMATION, S.Phase.HOLD)


class Edge:
    """A condition's edges: ``update(cond)`` is True when it becomes true, False when it clears, else None."""

    def __init__(self) -> None:
        self.on = False

    def update(self, cond: bool) -> bool | None:
        if cond == self.on:
            return None
        self.on = cond
        return cond


class SensorChecks:
    """Mocap freshness, the vehicle's link and mode (pilot takeover), landing, the geofence."""

    def __init__(self, mocap_watch: MocapWatch, geofence: Geofence):
        self.mocap_watch, self.geofence = mocap_watch, geofence
        self._takeover_ticks = 0

    def derive(self, sm: S.FlightStateMachine, now: float, pose, vs, ground_z: float) -> Events:
        """``pose``: the fresh mocap pose (None when stale); ``vs``: the vehicle's state."""
        st = self.mocap_watch.update(now, None if pose is None else pose.meas_time)
        if st is not None:
            ev = {MocapStatus.LOST: S.MocapLost(), MocapStatus.LOST_LONG: S.MocapLostLong(),
                  MocapStatus.OK: S.MocapRecovered()}[st]
            yield ev, f"mocap {st.name.lower()}"
        if not vs.connected:
            yield S.LinkLost(), "no link to the vehicle"
        elif sm.phase == S.Phase.BOOT:
            yield S.VehicleConnected(), ""
            if vs.armed and vs.in_air:
                # (re)started with the vehicle flying, e.g. systemd restarted us: take it over in a hold,
                # from which the ground can land it
                yield S.ConnectedInAir(), "the vehicle is already in the air"
        elif sm.link_lost:
            yield S.LinkRecovered(vs.mode.value), ""
        if vs.connected:
            if sm.phase in _LANDING and not vs.armed and not vs.in_air:
                yield S.Landed(), ""
            if sm.phase == S.Phase.LANDED and not vs.armed:
                yield S.Disarmed(), ""
            if sm.phase == S.Phase.TAKEOFF and vs.in_air and vs.mode == AutopilotMode.HOLD:
                yield S.ReachedAltitude(), ""
            # A mode we did not command, seen on two ticks in a row and at least TAKEOVER_SETTLE after our own
            # command (PX4 reports its mode in the 1 Hz heartbeat): a pilot or PX4 took over.
            sm.note_mode(vs.mode)
            if vs.armed and sm.takeover_suspected(vs.mode, now, settle=TAKEOVER_SETTLE):
                self._takeover_ticks += 1
                if self._takeover_ticks >= 2:
                    yield S.PilotTakeover(vs.mode.value), f"autopilot mode is {vs.mode.value}"
            else:
                self._takeover_ticks = 0
        if pose is not None and sm.is_airborne:
            # z from the take-off ground; no floor while PX4's own take-off climbs from it or a landing ends on it
            why = self.geofence.breach(pose.position, ground_z=ground_z, floor=sm.phase in _FLOORED)
            if why:
                yield S.GeofenceBreach(why), why


class LinkChecks:
    """The swarm's network and the ground station: lost when silent, recovered when heard again."""

    def __init__(self, neighbour_timeout: float, ground_timeout: float, ground_land_after: float):
        self.neighbour_timeout, self.ground_timeout, self.ground_land_after = (
            neighbour_timeout, ground_timeout, ground_land_after)
        self.network = Edge()  # every peer heard so far is silent past the neighbour timeout
        self.ground = Edge()  # the ground heartbeat, heard before, silent past safety.ground_timeout

    def derive(self, all_peers_silent: bool, ground_heard: float | None, now: float) -> Events:
        """NetworkLost when every peer heard so far has gone silent (the router or the network is down; one
        lost agent leaves the others heard). GroundLost when the ground heartbeat, heard at least once, is
        silent past safety.ground_timeout (a daemon that never heard the ground, e.g. on a bench, never
        misses it). Each *Recovered when heard again."""
        edge = self.network.update(all_peers_silent)
        if edge:
            log.warning("no peer heard for %.2f s: the network or the router is down", self.neighbour_timeout)
            yield S.NetworkLost("no peer heard"), "no peer heard"
        elif edge is False:
            log.info("peers heard again")
            yield S.NetworkRecovered(), "peers heard again"
        if ground_heard is None:
            return
        edge = self.ground.update(now - ground_heard > self.ground_timeout)
        if edge:
            log.warning("no ground heartbeat for %.1f s (ctl monitor, mocap-bridge): the ground station is lost; "
                        "in the air: hold, land after %.0f s", self.ground_timeout, self.ground_land_after)
            yield S.GroundLost("no ground heartbeat"), "no ground heartbeat"
        elif edge is False:
            log.info("ground heartbeat back")
            yield S.GroundRecovered(), "ground heartbeat back"


def peer_hold(sm: S.FlightStateMachine, started: bool, now: float, network_down: bool,
              out_of_formation: Callable[[], dict], neighbour_timeout: float) -> Events:
    """PeerHold while the formation is under way (``started``: past the epoch) and any agent (not only a
    graph neighbour: a collision is with anyone) is in the air out of formation, or went silent after it was
    last heard in the air (``out_of_formation()``: {agent: why}): the moving shape would carry this agent into it. Not
    within PEER_START_GRACE of the START (the peers' FORMATION state is on its way: on a loaded machine a
    peer took the same START more than the 0.5 s neighbour timeout later, and both hovered), nor with the
    network down (NetworkLost holds and lands)."""
    if (sm.phase != S.Phase.FORMATION or not started or network_down
            or now - sm.since < max(neighbour_timeout, PEER_START_GRACE)):
        return
    held = out_of_formation()
    if not held:
        return
    j, why = next(iter(held.items()))
    detail = ", ".join(f"agent {m}: {w}" for m, w in held.items())
    log.warning("out of formation in the air: %s; hovering here until the ground starts again", detail)
    yield S.PeerHold(j, why), detail


class SeparationCheck:
    """SeparationViolation when another agent is closer than safety.min_separation. A pair counts once it
    has been apart (simulated PX4s may share a spawn point)."""

    def __init__(self, min_separation: float):
        self.monitor = SeparationMonitor(min_separation)
        self._armed: set[int] = set()

    def derive(self, own: np.ndarray, positions: dict[int, np.ndarray]) -> Events:
        for j, q in positions.items():
            if np.linalg.norm(q - own) > self.monitor.min_separation:
                self._armed.add(j)
        close = [(j, dist) for j, dist in self.monitor.check(own, positions) if j in self._armed]
        if close:
            yield S.SeparationViolation(), ", ".join(f"agent {j} at {dist:.2f} m" for j, dist in close)


class NeighbourLoss:
    """In-neighbours whose edge went stale (heard before, silent past the timeout): logged once when one is
    lost and when it comes back; NEIGHBOUR_LOST is set while ``lost`` is not empty."""

    def __init__(self, timeout: float, event):
        self.timeout, self.event = timeout, event  # event(kind, detail): the record
        self.lost: set[int] = set()

    def update(self, edges) -> None:
        lost, back = {e.j for e in edges if e.why == "stale"}, {e.j for e in edges if e.used}
        for j in sorted(lost - self.lost):
            log.warning("neighbour %d lost: nothing heard for %.2f s; its edge is dropped", j, self.timeout)
            self.event("neighbour_lost", f"agent {j}", quiet=True)  # logged above, as a warning
        for j in sorted(self.lost & back):
            self.event("neighbour_back", f"agent {j}")
        self.lost = (self.lost | lost) - back
