"""companion.events: sensor readings and link timings to state-machine events, without asyncio or IO."""

from __future__ import annotations

import numpy as np

import companion.statemachine as S
from companion import events
from companion.config import SafetyConfig
from companion.mocap.base import Pose
from companion.safety import Geofence, MocapWatch
from companion.statemachine import FlightStateMachine, Phase
from companion.vehicle.base import AutopilotMode, VehicleState

T0 = 1000.0
UP = [S.VehicleConnected(), S.CmdTakeoff(1.2), S.ReachedAltitude()]


def machine(*path, now=T0) -> FlightStateMachine:
    sm = FlightStateMachine.from_config(SafetyConfig())
    for ev in path:
        assert sm.handle(ev, now) is not None, ev
    return sm


def pose(p, t=T0) -> Pose:
    return Pose(meas_time=t, recv_time=t, position=np.array(p, dtype=float), quaternion=np.array([1.0, 0, 0, 0]))


def vehicle(**kw) -> VehicleState:
    base = dict(connected=True, armed=False, in_air=False, mode=AutopilotMode.HOLD, position=np.zeros(3),
                velocity=np.zeros(3))
    return VehicleState(**{**base, **kw})


def checks() -> events.SensorChecks:
    return events.SensorChecks(MocapWatch(0.3, 1.0), Geofence([-5, -5, 0], [5, 5, 3]))


def fire_all(sm, evs, now=T0):
    """Fire each event as it is yielded, as the daemon does; the types fired."""
    out = []
    for ev, _ in evs:
        sm.handle(ev, now)
        out.append(type(ev))
    return out


def test_edge_reports_each_change_once():
    e = events.Edge()
    assert [e.update(c) for c in (False, True, True, False, False)] == [None, True, None, False, None]


def test_a_daemon_started_under_a_flying_vehicle_connects_then_takes_it_over_in_the_same_tick():
    sm = machine()
    got = fire_all(sm, checks().derive(sm, T0, pose([0, 0, 1]), vehicle(armed=True, in_air=True), 0.0))
    assert got == [S.MocapRecovered, S.VehicleConnected, S.ConnectedInAir]  # the first pose: mocap is OK
    assert sm.phase == Phase.HOLD


def test_a_lost_vehicle_link_is_an_event():
    sm = machine(*UP)
    assert S.LinkLost in fire_all(sm, checks().derive(sm, T0, pose([0, 0, 1]), vehicle(connected=False), 0.0))


def test_an_unknown_autopilot_mode_counts_as_a_takeover_only_on_the_second_tick():
    sm = machine(*UP)
    c = checks()
    vs = vehicle(armed=True, in_air=True, mode=AutopilotMode.MANUAL)
    first = [type(e) for e, _ in c.derive(sm, T0 + 5.0, pose([0, 0, 1], T0 + 5.0), vs, 0.0)]
    second = [type(e) for e, _ in c.derive(sm, T0 + 5.05, pose([0, 0, 1], T0 + 5.05), vs, 0.0)]
    assert S.PilotTakeover not in first and S.PilotTakeover in second


def test_the_geofence_floor_is_off_during_the_autopilots_take_off_and_on_in_hover():
    c = checks()
    low = pose([0, 0, -0.5])
    taking_off = machine(S.VehicleConnected(), S.CmdTakeoff(1.2))
    assert S.GeofenceBreach not in [type(e) for e, _ in c.derive(taking_off, T0, low, vehicle(in_air=True), 0.0)]
    hovering = machine(*UP)
    assert S.GeofenceBreach in [type(e) for e, _ in c.derive(hovering, T0, low, vehicle(armed=True, in_air=True), 0.0)]


def test_the_geofence_is_measured_from_the_take_off_ground():
    hovering = machine(*UP)
    # z = -0.5 is 0.3 m above a ground measured at -0.8 m (PX4's GNSS height on the ground)
    evs = checks().derive(hovering, T0, pose([0, 0, -0.5]), vehicle(armed=True, in_air=True), -0.8)
    assert S.GeofenceBreach not in [type(e) for e, _ in evs]


def test_mocap_silent_past_its_timeout_is_lost():
    sm = machine(*UP)
    c = checks()
    list(c.derive(sm, T0, pose([0, 0, 1]), vehicle(armed=True, in_air=True), 0.0))
    assert S.MocapLost in [type(e) for e, _ in c.derive(sm, T0 + 0.5, None, vehicle(armed=True, in_air=True), 0.0)]


def test_the_network_is_lost_once_and_recovered_once():
    lc = events.LinkChecks(0.5, 3.0, 10.0)
    seq = [[type(e) for e, _ in lc.derive(silent, None, T0)] for silent in (False, True, True, False, False)]
    assert seq == [[], [S.NetworkLost], [], [S.NetworkRecovered], []]


def test_a_ground_never_heard_is_never_missed():
    lc = events.LinkChecks(0.5, 3.0, 10.0)
    assert list(lc.derive(False, None, T0 + 1e6)) == []


def test_the_ground_heartbeat_silent_past_its_timeout_is_lost_then_back():
    lc = events.LinkChecks(0.5, 3.0, 10.0)
    assert list(lc.derive(False, T0, T0 + 2.9)) == []
    assert [type(e) for e, _ in lc.derive(False, T0, T0 + 3.1)] == [S.GroundLost]
    assert [type(e) for e, _ in lc.derive(False, T0 + 3.2, T0 + 3.3)] == [S.GroundRecovered]


def test_peer_hold_waits_out_the_start_grace_then_holds_for_an_agent_out_of_formation():
    sm = machine(*UP, S.CmdStart(T0 + 1.0))
    held = {3: "in the air in HOVER"}
    early = list(events.peer_hold(sm, True, T0 + 1.0, False, lambda: held, 0.5))
    late = list(events.peer_hold(sm, True, T0 + events.PEER_START_GRACE + 0.1, False, lambda: held, 0.5))
    assert early == [] and [type(e) for e, _ in late] == [S.PeerHold]
    assert "agent 3" in late[0][1]


def test_peer_hold_does_not_ask_for_the_peers_outside_formation_or_with_the_network_down():
    asked = []

    def out():
        asked.append(1)
        return {2: "silent"}

    hovering = machine(*UP)
    assert list(events.peer_hold(hovering, True, T0 + 10, False, out, 0.5)) == []
    flying = machine(*UP, S.CmdStart(T0 + 1.0))
    assert list(events.peer_hold(flying, True, T0 + 10, True, out, 0.5)) == []
    assert asked == []


def test_separation_counts_a_pair_only_once_it_has_been_apart():
    sep = events.SeparationCheck(0.3)
    own = np.array([0.0, 0.0])
    assert list(sep.derive(own, {2: np.array([0.1, 0.0])})) == []  # spawned together: not yet a pair
    assert list(sep.derive(own, {2: np.array([1.0, 0.0])})) == []
    got = list(sep.derive(own, {2: np.array([0.2, 0.0])}))
    assert [type(e) for e, _ in got] == [S.SeparationViolation] and "agent 2 at 0.20 m" in got[0][1]


class _Edge:
    def __init__(self, j, why, used):
        self.j, self.why, self.used = j, why, used


def test_a_lost_neighbour_is_reported_once_and_its_return_once():
    seen = []
    loss = events.NeighbourLoss(0.5, lambda kind, detail, quiet=False: seen.append((kind, detail)))
    loss.update([_Edge(4, "stale", False)])
    loss.update([_Edge(4, "stale", False)])
    assert loss.lost == {4} and seen == [("neighbour_lost", "agent 4")]
    loss.update([_Edge(4, None, True)])
    assert loss.lost == set() and seen[-1] == ("neighbour_back", "agent 4")
