"""The flight state machine: every row of the table, the key paths by hand, failsafes from every
airborne phase, and random event sequences that must never leave a flying vehicle without an output."""

from __future__ import annotations

import math
import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import companion.statemachine as S
from companion.config import SafetyConfig
from companion.statemachine import (
    AIRBORNE, ALL_EVENTS, FAILSAFE_EVENTS, GROUND, GUARDS, TABLE, Action, Armed, CmdHold, CmdKill, CmdLand,
    CmdStart, CmdTakeoff, ConnectedInAir, Disarmed, Error, FlightStateMachine, GeofenceBreach, GroundLost, GroundRecovered,
    HoldTimeout, Landed, LinkLost,
    LinkRecovered, LoopStalled, MocapLost, MocapLostLong, MocapRecovered, OffboardRefused, Output, Phase,
    NetworkLost, NetworkRecovered, PeerHold, PilotTakeover, ReachedAltitude, SeparationViolation, Shutdown,
    VehicleConnected, VehicleLost,
)
from companion.vehicle.base import AutopilotMode
from companion.wire import FlightMode, HealthFlag

T0 = 1000.0
P = Phase

# ------------------------------------------------------------------ helpers

_UP = [VehicleConnected(), CmdTakeoff(1.2), ReachedAltitude()]
PATHS: dict[Phase, list] = {
    P.BOOT: [],
    P.CONNECTED: [VehicleConnected()],
    P.ARMED: [VehicleConnected(), Armed()],
    P.TAKEOFF: [VehicleConnected(), CmdTakeoff(1.2)],
    P.HOVER: _UP,
    P.FORMATION: _UP + [CmdStart(T0 + 5.0)],
    P.HOLD: _UP + [GeofenceBreach("x above max")],
    P.LANDING: _UP + [CmdLand()],
    P.FAILSAFE_LAND: _UP + [Error("boom")],
    P.LANDED: _UP + [CmdLand(), Landed()],
    P.STANDDOWN: _UP + [PilotTakeover(AutopilotMode.MANUAL)],
    P.KILLED: [CmdKill()],
}

#: How to reach a phase so that a guarded row applies.
GUARD_SETUPS: dict[tuple[str, Phase], list] = {
    ("mocap_only", P.HOLD): _UP + [MocapLost()],
    ("mocap_hold", P.HOLD): _UP + [MocapLost(), GeofenceBreach("x")],
    ("network_only", P.HOLD): _UP + [CmdStart(T0 + 5.0), NetworkLost("no peer heard")],
    ("network_hold", P.HOLD): _UP + [CmdStart(T0 + 5.0), NetworkLost("no peer heard"), GeofenceBreach("x")],
    ("ground_only", P.HOLD): _UP + [GroundLost("no ground heartbeat")],
    ("ground_hold", P.HOLD): _UP + [GroundLost("no ground heartbeat"), GeofenceBreach("x")],
    ("link_lost", P.FAILSAFE_LAND): _UP + [LinkLost()],
    ("link_lost", P.STANDDOWN): _UP + [PilotTakeover(AutopilotMode.MANUAL), LinkLost()],
    ("pilot_flying", P.FAILSAFE_LAND): _UP + [LinkLost()],
}

#: Where a no-op stay row's event is the one that entered the phase (a repeat is "already noted"): enter otherwise.
ALT_SETUPS: dict[tuple[str | None, Phase], list] = {
    (None, P.HOLD): _UP + [SeparationViolation()],
    (None, P.FAILSAFE_LAND): _UP + [MocapLostLong()],
    (None, P.STANDDOWN): _UP + [LinkLost(), LinkRecovered(AutopilotMode.MANUAL)],
    ("link_lost", P.FAILSAFE_LAND): _UP + [Error("boom"), LinkLost()],
}

SAMPLE = {
    CmdTakeoff: CmdTakeoff(1.5),
    CmdStart: CmdStart(T0 + 50.0),
    Error: Error("boom"),
    OffboardRefused: OffboardRefused("offboard denied"),
    GeofenceBreach: GeofenceBreach("x above max (5.2 > 5.0 m)"),
    SeparationViolation: SeparationViolation("agent 2 at 0.10 m"),
    PilotTakeover: PilotTakeover(AutopilotMode.MANUAL),
    PeerHold: PeerHold(2, "HOLD"),
}


def sample(ev_type, guard: str | None = None):
    if guard == "pilot_flying":
        return ev_type(mode=AutopilotMode.MANUAL)
    return SAMPLE.get(ev_type) or ev_type()


def drive(events, sm: FlightStateMachine | None = None, t: float = T0) -> FlightStateMachine:
    sm = sm or FlightStateMachine(hold_before_land=3.0)
    for n, ev in enumerate(events):
        tr = sm.handle(ev, t + 0.01 * n)
        assert tr is not None, sm.last_ignored
    return sm


def machine_in(phase: Phase, setup: list | None = None) -> FlightStateMachine:
    sm = drive(PATHS[phase] if setup is None else setup)
    assert sm.phase is phase
    return sm


def now_of(sm: FlightStateMachine) -> float:
    return (sm.history[-1].time if sm.history else T0) + 0.1


def fire(sm: FlightStateMachine, ev, dt: float = 0.1):
    return sm.handle(ev, now_of(sm) + dt - 0.1)


def _rank(phase: Phase) -> int:
    """Safety order of airborne phases (a failsafe never lowers it)."""
    return {P.TAKEOFF: 0, P.HOVER: 0, P.FORMATION: 0, P.HOLD: 1, P.LANDING: 2, P.FAILSAFE_LAND: 2,
            P.STANDDOWN: 3, P.KILLED: 4, P.CONNECTED: 5, P.LANDED: 5}[phase]


# ------------------------------------------------------- the table itself

TABLE_CASES = [
    pytest.param(rule, phase, ev, id=f"{n:02d}-{phase.name}-{ev.__name__}" + (f"-{rule.guard}" if rule.guard else ""))
    for n, rule in enumerate(TABLE) for phase in sorted(rule.src, key=lambda p: list(Phase).index(p))
    for ev in rule.events
]


def _first_rule(phase, ev_type):
    return [r for r in TABLE if phase in r.src and ev_type in r.events]


@pytest.mark.parametrize("rule, phase, ev_type", TABLE_CASES)
def test_every_row_of_the_table(rule, phase, ev_type):
    setup = GUARD_SETUPS.get((rule.guard, phase), PATHS[phase])
    if rule.dst is None and not rule.actions and setup and type(setup[-1]) is ev_type:
        setup = ALT_SETUPS[(rule.guard, phase)]
    sm = machine_in(phase, setup)
    sm.hover_offboard = rule.guard == "hover_offboard"  # the one guard set by construction, not by events
    rules = _first_rule(phase, ev_type)
    if rule.guard is None and rules[0] is not rule:
        # an unguarded row behind guarded ones: reached when their guards fail (the default setup)
        assert all(r.guard for r in rules[: rules.index(rule)])
    tr = fire(sm, sample(ev_type, rule.guard))
    assert tr is not None, sm.last_ignored
    assert (tr.source, tr.target) == (phase, rule.dst or phase)
    assert tr.actions == list(rule.actions)
    assert sm.phase is tr.target and sm.history[-1] is tr
    assert tr.reason.startswith(ev_type.__name__)


COMPLEMENT = [
    pytest.param(phase, ev, id=f"{phase.name}-{ev.__name__}")
    for phase in Phase for ev in ALL_EVENTS if not _first_rule(phase, ev)
]


@pytest.mark.parametrize("phase, ev_type", COMPLEMENT)
def test_events_without_a_row_are_ignored(phase, ev_type):
    sm = machine_in(phase)
    n = len(sm.history)
    assert fire(sm, sample(ev_type)) is None
    assert sm.phase is phase and len(sm.history) == n
    assert sm.last_ignored.startswith(sample(ev_type).describe()) and "ignored in " + phase.name in sm.last_ignored


def test_table_is_well_formed():
    for rule in TABLE:
        assert rule.guard is None or rule.guard in GUARDS
        assert all(isinstance(a, Action) for a in rule.actions)
        assert rule.src and rule.events
    # no row is unreachable: nothing follows an unguarded row for the same (phase, event)
    for phase in Phase:
        for ev in ALL_EVENTS:
            rules = _first_rule(phase, ev)
            assert all(r.guard for r in rules[:-1]), (phase, ev)
    assert set(FAILSAFE_EVENTS) <= set(ALL_EVENTS) and len(set(ALL_EVENTS)) == len(ALL_EVENTS)


def test_module_docstring_shows_the_table():
    def norm(line):
        return " ".join(line.split())
    doc = {norm(line) for line in S.__doc__.splitlines()}
    for line in S.describe_table():
        assert norm(line) in doc, line
    rows = [line for line in S.__doc__.splitlines() if re.match(r"^\s{4}\S.* -> ", line)]
    assert len(rows) == len(TABLE)


def test_every_phase_has_a_wire_mode_and_a_command():
    for phase in Phase:
        assert isinstance(phase.flight_mode, FlightMode)
        assert isinstance(phase.command, Output)
    assert P.FORMATION.flight_mode is FlightMode.FORMATION and P.KILLED.flight_mode is FlightMode.KILLED
    assert P.HOLD.flight_mode is FlightMode.HOLD and P.STANDDOWN.flight_mode is FlightMode.STANDDOWN
    assert P.HOVER.flight_mode is FlightMode.HOVER and P.FAILSAFE_LAND.flight_mode is FlightMode.FAILSAFE_LAND
    airborne = [p for p in Phase if p.is_airborne]  # each one its own wire value: the ground tells them apart
    assert len({p.flight_mode for p in airborne}) == len(airborne)
    assert P.CONNECTED.flight_mode is FlightMode.IDLE and P.TAKEOFF.flight_mode is FlightMode.TAKING_OFF
    assert [p for p in Phase if p.is_airborne] == [P.TAKEOFF, P.HOVER, P.FORMATION, P.LANDING, P.HOLD,
                                                   P.FAILSAFE_LAND, P.STANDDOWN]
    assert [p for p in Phase if p.is_terminal] == [P.KILLED]


# ------------------------------------------------------------ key paths


def test_nominal_flight_by_hand():
    sm = FlightStateMachine()
    assert (sm.phase, sm.output, sm.is_airborne) == (P.BOOT, Output.NOTHING, False)
    steps = [
        (VehicleConnected(), P.CONNECTED, [], Output.NOTHING),
        (CmdTakeoff(1.2), P.TAKEOFF, [Action.ARM, Action.AUTOPILOT_TAKEOFF], Output.AUTOPILOT_TAKEOFF),
        (ReachedAltitude(), P.HOVER, [], Output.STREAM_HOLD),
        (CmdStart(T0 + 3.0), P.FORMATION, [Action.START_OFFBOARD], Output.STREAM_FORMATION),
        (CmdHold(), P.HOVER, [], Output.STREAM_HOLD),
        (CmdStart(T0 + 9.0), P.FORMATION, [Action.START_OFFBOARD], Output.STREAM_FORMATION),
        (CmdLand(), P.LANDING, [Action.AUTOPILOT_LAND], Output.AUTOPILOT_LAND),
        (Landed(), P.LANDED, [], Output.NOTHING),
        (Disarmed(), P.CONNECTED, [], Output.NOTHING),
    ]
    for n, (ev, phase, actions, output) in enumerate(steps):
        tr = sm.handle(ev, T0 + n)
        assert (tr.source, tr.target, tr.actions, sm.output) == (steps[n - 1][1] if n else P.BOOT, phase, actions, output)
        assert tr.time == T0 + n and tr.event is ev and tr.changed
        if isinstance(ev, CmdTakeoff):
            assert sm.takeoff_altitude == 1.2
        if isinstance(ev, CmdStart):
            assert sm.epoch == ev.epoch
    assert [t.target for t in sm.history] == [s[1] for s in steps]
    assert sm.since == T0 + len(steps) - 1 and not sm.wants_exit


def test_takeoff_from_armed_does_not_arm_again():
    sm = machine_in(P.ARMED)
    assert fire(sm, CmdTakeoff(2.0)).actions == [Action.AUTOPILOT_TAKEOFF]
    assert fire(machine_in(P.ARMED), Disarmed()).target is P.CONNECTED


def test_the_api_has_no_aliases():
    assert [a.name for a in Action] == ["ARM", "AUTOPILOT_TAKEOFF", "START_OFFBOARD", "AUTOPILOT_HOLD",
                                        "AUTOPILOT_LAND", "STOP_OFFBOARD", "KILL"]
    assert len(Action.__members__) == len(Action)  # no member is another's alias
    assert not hasattr(Phase.HOVER, "output")
    tr = fire(machine_in(P.CONNECTED), CmdTakeoff(1.0))
    assert not hasattr(tr, "from_") and not hasattr(tr, "to")


def test_connected_in_the_air_holds_through_the_table():
    sm = machine_in(P.CONNECTED)
    t = now_of(sm)
    tr = sm.handle(ConnectedInAir(), t)
    assert (tr.source, tr.target, tr.actions) == (P.CONNECTED, P.HOLD, [Action.AUTOPILOT_HOLD])
    assert sm.phase is P.HOLD and sm.history[-1] is tr and sm.since == t and sm.output is Output.AUTOPILOT_HOLD
    assert sm.hold_causes == set() and sm.hold_deadline is None  # no timer: the ground lands it
    assert sm.tick(t + 100.0) is None
    assert sm.expected_modes == {AutopilotMode.HOLD}  # the takeover check covers this hold too
    assert fire(sm, CmdLand()).target is P.LANDING


@pytest.mark.parametrize("alt", [math.nan, math.inf, -1.0, 0.0, True, "1.2"])
def test_takeoff_refused_for_a_bad_altitude(alt):
    sm = machine_in(P.CONNECTED)
    assert fire(sm, CmdTakeoff(alt)) is None
    assert sm.phase is P.CONNECTED and "takeoff_ok" in sm.last_ignored and "altitude" in sm.last_ignored


def test_takeoff_refused_while_mocap_or_link_is_lost():
    sm = machine_in(P.CONNECTED)
    assert fire(sm, MocapLostLong()) is None  # nothing to do on the ground, but remembered
    assert fire(sm, CmdTakeoff(1.2)) is None and "mocap is lost" in sm.last_ignored
    assert fire(sm, MocapRecovered()) is None
    assert fire(sm, LinkLost()) is None and sm.link_lost
    assert fire(sm, CmdTakeoff(1.2)) is None and "link" in sm.last_ignored
    fire(sm, LinkRecovered())
    assert fire(sm, CmdTakeoff(1.2)).target is P.TAKEOFF


def test_start_refused_for_a_bad_epoch():
    sm = machine_in(P.HOVER)
    assert fire(sm, CmdStart(math.nan)) is None and "epoch" in sm.last_ignored
    assert sm.phase is P.HOVER and sm.epoch is None


def test_mocap_loss_holds_and_recovery_returns_to_hover_not_formation():
    sm = machine_in(P.FORMATION)
    tr = fire(sm, MocapLost())
    assert (tr.target, tr.actions, sm.output) == (P.HOLD, [Action.AUTOPILOT_HOLD], Output.AUTOPILOT_HOLD)
    assert sm.hold_causes == {"MocapLost"} and sm.hold_deadline is None  # mocap escalates by itself
    assert sm.health_flags & HealthFlag.MOCAP_STALE
    assert fire(sm, CmdStart(T0 + 99)) is None  # no formation from HOLD
    tr = fire(sm, MocapRecovered())
    assert (tr.target, tr.actions, sm.output) == (P.HOVER, [], Output.STREAM_HOLD)
    assert sm.epoch is None and sm.hold_causes == set()
    assert fire(sm, CmdStart(T0 + 100)).target is P.FORMATION  # the ground starts again


def test_mocap_lost_long_lands():
    sm = machine_in(P.HOVER)
    fire(sm, MocapLost())
    tr = fire(sm, MocapLostLong())
    assert (tr.target, tr.actions) == (P.FAILSAFE_LAND, [Action.AUTOPILOT_LAND])
    assert fire(sm, MocapRecovered()) is None and sm.phase is P.FAILSAFE_LAND  # no way back up
    # straight from formation too (no MocapLost seen first)
    assert fire(machine_in(P.FORMATION), MocapLostLong()).target is P.FAILSAFE_LAND


def test_geofence_breach_holds_then_lands_after_hold_before_land():
    sm = FlightStateMachine.from_config(SafetyConfig())
    drive(PATHS[P.FORMATION], sm)
    t = now_of(sm)
    tr = sm.handle(GeofenceBreach("x above max (5.2 > 5.0 m)"), t)
    assert (tr.target, tr.actions) == (P.HOLD, [Action.AUTOPILOT_HOLD])
    assert "x above max" in tr.reason and sm.health_flags & HealthFlag.GEOFENCE_BREACH
    assert sm.hold_deadline == pytest.approx(t + 3.0)
    assert sm.tick(t + 2.99) is None and sm.phase is P.HOLD
    assert sm.handle(GeofenceBreach("again"), t + 0.05) is None  # reported every tick: nothing new
    assert fire(sm, MocapRecovered()) is None  # not a mocap hold
    tr = sm.tick(t + 3.0)
    assert (tr.source, tr.target, tr.actions) == (P.HOLD, P.FAILSAFE_LAND, [Action.AUTOPILOT_LAND])
    assert isinstance(tr.event, HoldTimeout) and sm.tick(t + 10) is None


def test_hold_for_mocap_and_geofence_needs_both_cleared():
    sm = machine_in(P.HOVER)
    t = now_of(sm)
    sm.handle(MocapLost(), t)
    tr = sm.handle(GeofenceBreach("z above max"), t + 1.0)
    assert (tr.source, tr.target, tr.actions) == (P.HOLD, P.HOLD, [])
    assert sm.hold_causes == {"MocapLost", "GeofenceBreach"} and sm.hold_deadline == pytest.approx(t + 4.0)
    tr = sm.handle(MocapRecovered(), t + 1.5)
    assert tr.target is P.HOLD and sm.hold_causes == {"GeofenceBreach"}
    assert sm.handle(MocapLost(), t + 1.6).target is P.HOLD and "MocapLost" in sm.hold_causes  # re-noted
    assert sm.tick(t + 4.0).target is P.FAILSAFE_LAND


def test_hold_timeout_event_lands_any_hold_and_is_stale_elsewhere():
    sm = machine_in(P.HOVER)
    assert fire(sm, HoldTimeout()) is None and "ignored in HOVER" in sm.last_ignored
    fire(sm, MocapLost())
    assert fire(sm, HoldTimeout()).target is P.FAILSAFE_LAND
    # without hold_before_land the machine never raises it itself
    sm = drive(PATHS[P.HOLD], FlightStateMachine())
    assert sm.hold_deadline is None and sm.tick(T0 + 1e6) is None


@pytest.mark.parametrize("phase", [P.TAKEOFF, P.HOVER, P.FORMATION])
@pytest.mark.parametrize("event", [SeparationViolation("agent 3 at 0.2 m"), LoopStalled(), GeofenceBreach("y")])
def test_hold_triggers_hold_from_every_nominal_phase(phase, event):
    sm = machine_in(phase)
    tr = fire(sm, event)
    # in TAKEOFF no hold command: PX4's own take-off ends in its own hold (a command would race it)
    expected = [] if phase is P.TAKEOFF else [Action.AUTOPILOT_HOLD]
    assert (tr.target, tr.actions) == (P.HOLD, expected)
    assert sm.hold_causes == {type(event).__name__} and sm.hold_deadline is not None


def test_mocap_loss_during_take_off_holds_without_racing_the_take_off():
    sm = machine_in(P.TAKEOFF)
    tr = fire(sm, MocapLost())
    assert (tr.target, tr.actions) == (P.HOLD, [])
    assert sm.expected_modes == {AutopilotMode.TAKEOFF, AutopilotMode.HOLD}


def test_a_hold_commanded_during_take_off_is_no_takeover_while_px4_still_takes_off():
    sm = machine_in(P.HOVER)  # PX4's take-off, then its own hold
    t = now_of(sm)
    sm.handle(LoopStalled(), t)  # HOLD: a hold command while PX4 may still show TAKEOFF
    assert sm.expected_modes == {AutopilotMode.HOLD}
    assert not sm.takeover_suspected(AutopilotMode.TAKEOFF, t + 5.0)
    sm.note_mode(AutopilotMode.HOLD)  # the hold took effect: a later TAKEOFF is not ours any more
    assert sm.takeover_suspected(AutopilotMode.TAKEOFF, t + 5.0)


def test_a_pilot_mode_is_a_takeover_even_while_a_command_is_pending():
    sm = machine_in(P.HOVER)
    t = now_of(sm)
    sm.handle(LoopStalled(), t)
    assert sm.takeover_suspected(AutopilotMode.MANUAL, t + 5.0)


def test_command_accepted_restarts_the_takeover_settle_time():
    sm = machine_in(P.HOVER)
    t = now_of(sm)
    sm.handle(LoopStalled(), t)
    sm.note_mode(AutopilotMode.HOLD)
    sm.command_accepted(t + 4.0)
    assert not sm.takeover_suspected(AutopilotMode.MANUAL, t + 5.0, settle=2.0)
    assert sm.takeover_suspected(AutopilotMode.MANUAL, t + 6.5, settle=2.0)


@pytest.mark.parametrize("phase", sorted(S.FLYING, key=lambda p: p.value))
def test_pilot_takeover_stands_down_and_never_fights(phase):
    sm = machine_in(phase)
    tr = fire(sm, PilotTakeover(AutopilotMode.MANUAL))
    assert (tr.target, tr.actions, sm.output) == (P.STANDDOWN, [Action.STOP_OFFBOARD], Output.STOP)
    assert sm.expected_modes is None and not sm.takeover_suspected(AutopilotMode.MANUAL, now_of(sm) + 9)
    for ev_type in ALL_EVENTS:
        if ev_type in (Landed, Disarmed, CmdKill):
            continue
        tr = fire(sm, sample(ev_type))
        assert sm.phase is P.STANDDOWN, ev_type
        assert tr is None or tr.actions == []
        assert not sm.output.streams
    assert not sm.wants_exit  # a Shutdown was among them: wait for the ground
    tr = fire(sm, Landed())
    assert (tr.target, tr.actions) == (P.LANDED, []) and sm.wants_exit


def test_standdown_ends_on_disarm():
    sm = machine_in(P.STANDDOWN)
    assert fire(sm, Disarmed()).target is P.CONNECTED and sm.output is Output.NOTHING


def test_link_lost_in_the_air_outputs_stop_then_lands_on_recovery():
    sm = machine_in(P.FORMATION)
    tr = fire(sm, LinkLost())
    assert (tr.target, tr.actions, sm.output) == (P.FAILSAFE_LAND, [Action.STOP_OFFBOARD], Output.STOP)
    assert sm.phase.command is Output.AUTOPILOT_LAND  # the intent
    assert sm.health_flags & HealthFlag.PX4_LINK_LOST and sm.expected_modes is None
    assert fire(sm, LinkLost()) is None  # the daemon reports it every tick: nothing new to do
    assert fire(sm, MocapLost()).actions == []
    tr = fire(sm, LinkRecovered(AutopilotMode.LAND))
    assert (tr.target, tr.actions, sm.output) == (P.FAILSAFE_LAND, [Action.AUTOPILOT_LAND], Output.AUTOPILOT_LAND)
    assert not sm.link_lost and fire(sm, LinkRecovered()) is None
    assert fire(sm, Landed()).target is P.LANDED


def test_link_recovered_with_a_pilot_flying_stands_down():
    sm = machine_in(P.HOVER)
    fire(sm, VehicleLost())
    tr = fire(sm, VehicleConnected(mode=AutopilotMode.MANUAL))
    assert (tr.target, tr.actions) == (P.STANDDOWN, [])
    # the daemon passes the mode's string value
    sm = machine_in(P.HOVER)
    fire(sm, LinkLost())
    assert fire(sm, LinkRecovered("manual")).target is P.STANDDOWN


def test_link_lost_in_standdown_and_on_the_ground():
    sm = machine_in(P.STANDDOWN)
    assert fire(sm, LinkLost()).target is P.STANDDOWN and sm.output is Output.STOP
    assert fire(sm, LinkRecovered()).actions == []
    sm = machine_in(P.ARMED)
    assert fire(sm, LinkLost()) is None and sm.phase is P.ARMED and sm.output is Output.NOTHING
    assert fire(sm, VehicleLost()).target is P.BOOT


@pytest.mark.parametrize("phase", [P.TAKEOFF, P.HOVER, P.FORMATION, P.HOLD, P.LANDING])
def test_error_in_the_air_lands_once(phase):
    sm = machine_in(phase)
    tr = fire(sm, Error("ZeroDivisionError: boom"))
    assert (tr.target, tr.actions) == (P.FAILSAFE_LAND, [Action.AUTOPILOT_LAND])
    assert sm.last_error == "ZeroDivisionError: boom"
    assert fire(sm, Error("land refused")) is None  # no retry loop
    assert sm.phase is P.FAILSAFE_LAND and sm.last_error == "land refused"


def test_error_while_failsafe_landing_for_another_reason_issues_nothing():
    sm = machine_in(P.FAILSAFE_LAND, _UP + [MocapLostLong()])
    tr = fire(sm, Error("land() timed out"))
    assert (tr.target, tr.actions) == (P.FAILSAFE_LAND, []) and sm.last_error == "land() timed out"


@pytest.mark.parametrize("phase", sorted(GROUND, key=lambda p: p.value))
def test_error_on_the_ground_is_recorded_and_changes_nothing(phase):
    sm = machine_in(phase)
    tr = fire(sm, Error("bad"))
    assert (tr.target, tr.actions) == (phase, []) and sm.last_error == "bad"


def test_offboard_refused_keeps_hovering_under_the_autopilot():
    sm = machine_in(P.HOVER)
    tr = fire(sm, OffboardRefused("COMMAND_DENIED"))
    assert (tr.target, tr.actions, sm.output) == (P.HOVER, [Action.AUTOPILOT_HOLD], Output.STREAM_HOLD)
    assert sm.offboard_refusal == "COMMAND_DENIED" and sm.expected_modes == {AutopilotMode.HOLD}
    sm = machine_in(P.FORMATION)
    tr = fire(sm, OffboardRefused("timeout"))
    assert (tr.target, tr.actions) == (P.HOVER, [Action.AUTOPILOT_HOLD]) and sm.epoch is None
    assert fire(sm, CmdStart(T0 + 60)).target is P.FORMATION and sm.offboard_refusal is None


@pytest.mark.parametrize("phase", [P.TAKEOFF, P.HOVER, P.FORMATION, P.HOLD])
def test_shutdown_in_the_air_lands_then_exits(phase):
    sm = machine_in(phase)
    tr = fire(sm, Shutdown())
    assert (tr.target, tr.actions) == (P.LANDING, [Action.AUTOPILOT_LAND])
    assert sm.exit_requested and not sm.wants_exit
    fire(sm, Shutdown())
    assert not sm.wants_exit
    fire(sm, Landed())
    assert sm.phase is P.LANDED and sm.wants_exit


@pytest.mark.parametrize("phase", [P.BOOT, P.CONNECTED, P.ARMED, P.LANDED, P.KILLED])
def test_shutdown_on_the_ground_exits_now(phase):
    sm = machine_in(phase)
    tr = fire(sm, Shutdown())
    assert (tr.target, tr.actions) == (phase, []) and sm.wants_exit


@pytest.mark.parametrize("phase", [P.LANDING, P.FAILSAFE_LAND, P.STANDDOWN])
def test_shutdown_while_winding_down_waits(phase):
    sm = machine_in(phase)
    assert fire(sm, Shutdown()).target is phase and not sm.wants_exit


def test_no_takeoff_or_start_after_shutdown():
    sm = machine_in(P.CONNECTED)
    fire(sm, Shutdown())
    assert fire(sm, CmdTakeoff(1.2)) is None and "shutting down" in sm.last_ignored
    sm = machine_in(P.HOVER)
    fire(sm, Shutdown())
    assert sm.phase is P.LANDING and fire(sm, CmdStart(T0)) is None


@pytest.mark.parametrize("phase", list(Phase))
def test_kill_from_every_phase_is_terminal(phase):
    sm = machine_in(phase)
    tr = fire(sm, CmdKill())
    assert (tr.target, tr.actions, sm.output) == (P.KILLED, [Action.KILL], Output.KILL)
    assert sm.is_terminal and not sm.is_airborne
    for ev_type in ALL_EVENTS:
        fire(sm, sample(ev_type))
        assert sm.phase is P.KILLED


def test_invalid_events_are_ignored_and_logged():
    sm = FlightStateMachine()
    for ev in (ReachedAltitude(), CmdStart(T0), CmdLand(), Landed(), CmdHold(), MocapRecovered(), HoldTimeout()):
        assert sm.handle(ev, T0) is None and sm.phase is P.BOOT
    assert sm.history == [] and "ignored in BOOT" in sm.last_ignored
    sm = machine_in(P.FORMATION)
    for ev in (CmdTakeoff(1.0), ReachedAltitude(), Armed(), Landed(), CmdStart(T0)):
        assert fire(sm, ev) is None and sm.phase is P.FORMATION
    with pytest.raises(TypeError):
        sm.handle("land", T0)


@pytest.mark.parametrize("phase", sorted(AIRBORNE, key=lambda p: p.value))
@pytest.mark.parametrize("ev_type", FAILSAFE_EVENTS, ids=lambda e: e.__name__)
def test_every_failsafe_is_honoured_from_every_airborne_phase(phase, ev_type):
    sm = machine_in(phase)
    tr = fire(sm, sample(ev_type))
    if tr is None:  # only a repeat of the event that brought the vehicle here
        assert type(PATHS[phase][-1]) is ev_type and "already noted" in sm.last_ignored
        return
    assert _rank(tr.target) >= _rank(phase), "a failsafe never makes the vehicle less safe"
    if phase is P.STANDDOWN:
        assert set(tr.actions) <= {Action.KILL}
    if sm.is_airborne:
        assert sm.output in AIR_OUTPUTS


def test_expected_modes_and_takeover_suspicion():
    sm = machine_in(P.TAKEOFF)
    t = now_of(sm)
    assert sm.expected_modes == {AutopilotMode.TAKEOFF, AutopilotMode.HOLD}
    fire(sm, ReachedAltitude())
    assert sm.expected_modes == {AutopilotMode.TAKEOFF, AutopilotMode.HOLD}  # still the autopilot's hold
    tr = sm.handle(CmdStart(t + 5), t + 1.0)
    assert sm.expected_modes == {AutopilotMode.OFFBOARD}
    assert not sm.takeover_suspected(AutopilotMode.HOLD, t + 1.5)  # offboard switch still settling
    assert not sm.takeover_suspected(AutopilotMode.HOLD, t + 2.5)  # PX4's hold (ours) until OFFBOARD shows
    assert sm.takeover_suspected(AutopilotMode.HOLD, t + 1.0 + S.SUPERSEDED_GRACE + 0.1)  # ... but not forever
    sm.note_mode(AutopilotMode.OFFBOARD)
    assert sm.takeover_suspected(AutopilotMode.HOLD, t + 2.5)
    assert sm.takeover_suspected("manual", t + 2.5)
    assert not sm.takeover_suspected(AutopilotMode.OFFBOARD, t + 2.5)
    assert not sm.takeover_suspected(AutopilotMode.UNKNOWN, t + 2.5)
    assert not sm.takeover_suspected("bogus", t + 2.5)
    assert tr.target is P.FORMATION
    fire(sm, CmdHold())
    assert sm.expected_modes == {AutopilotMode.OFFBOARD}  # hover in offboard
    fire(sm, CmdLand())
    assert sm.expected_modes == {AutopilotMode.LAND}
    assert machine_in(P.CONNECTED).expected_modes is None


def test_history_is_bounded():
    sm = FlightStateMachine(history_limit=5)
    drive(PATHS[P.LANDED], sm)
    assert len(sm.history) == 5 and sm.history[-1].target is P.LANDED


def test_constructor_validates():
    with pytest.raises(ValueError):
        FlightStateMachine(hold_before_land=0.0)
    with pytest.raises(ValueError):
        FlightStateMachine(hold_before_land=math.nan)


# ------------------------------------------------------------ properties

AIR_OUTPUTS = {Output.STREAM_HOLD, Output.STREAM_FORMATION, Output.AUTOPILOT_TAKEOFF, Output.AUTOPILOT_HOLD,
               Output.AUTOPILOT_LAND, Output.STOP, Output.KILL}

_EVENTS = st.one_of(
    st.sampled_from([cls() for cls in ALL_EVENTS if cls not in (CmdTakeoff, CmdStart)]),
    st.builds(CmdTakeoff, st.sampled_from([1.2, 0.5, math.nan, -1.0])),
    st.builds(CmdStart, st.sampled_from([T0, T0 + 10.0, math.inf])),
    st.builds(LinkRecovered, st.sampled_from([None, AutopilotMode.MANUAL, AutopilotMode.HOLD])),
    st.builds(VehicleConnected, st.sampled_from([None, AutopilotMode.MANUAL])),
    st.builds(PilotTakeover, st.sampled_from([AutopilotMode.MANUAL, AutopilotMode.RTL])),
    st.just("tick"),
)


@settings(max_examples=400, deadline=None)
@given(start=st.sampled_from(list(Phase)),
       steps=st.lists(st.tuples(_EVENTS, st.floats(0.0, 2.0)), max_size=60))
def test_random_event_sequences_never_leave_a_flying_vehicle_without_an_output(start, steps):
    sm = machine_in(start)
    t = now_of(sm)
    for ev, dt in steps:
        t += dt
        before, exit_before, n = sm.phase, sm.exit_requested, len(sm.history)
        tr = sm.tick(t) if ev == "tick" else sm.handle(ev, t)
        assert isinstance(sm.phase.command, Output) and isinstance(sm.output, Output)
        if tr is None:
            assert sm.phase is before and len(sm.history) == n
            if ev != "tick" and type(ev) in FAILSAFE_EVENTS and before.is_airborne:
                assert "already noted" in sm.last_ignored  # honoured the first time
        else:
            assert tr.source is before and tr.target is sm.phase and sm.history[-1] is tr
            assert all(isinstance(a, Action) for a in tr.actions)
        if sm.is_airborne:
            out = sm.output
            assert out in AIR_OUTPUTS and out is not Output.KILL
            if out is Output.STOP:
                assert sm.phase is P.STANDDOWN or sm.link_lost
            if out.streams:
                assert sm.phase in (P.HOVER, P.FORMATION) and not sm.link_lost
        if before is P.STANDDOWN:
            assert sm.phase in (P.STANDDOWN, P.LANDED, P.CONNECTED, P.KILLED)
            assert tr is None or set(tr.actions) <= {Action.KILL}
            assert not sm.output.streams
        if before is P.KILLED:
            assert sm.phase is P.KILLED
        if exit_before and sm.phase is not before:
            assert sm.phase not in (P.TAKEOFF, P.FORMATION, P.HOVER)
        if sm.wants_exit:
            assert not sm.is_airborne
        if sm.phase is P.FORMATION:
            assert sm.epoch is not None and math.isfinite(sm.epoch)


def test_with_hover_offboard_the_vehicle_hovers_in_offboard_after_take_off():
    sm = machine_in(P.TAKEOFF)
    sm.hover_offboard = True
    tr = fire(sm, ReachedAltitude())
    assert (tr.target, tr.actions) == (P.HOVER, [Action.START_OFFBOARD])
    assert sm.expected_modes == {AutopilotMode.OFFBOARD}
    assert not sm.takeover_suspected(AutopilotMode.HOLD, now_of(sm) + 5.0)  # PX4's hold until OFFBOARD shows
    assert fire(sm, OffboardRefused("denied")).actions == [Action.AUTOPILOT_HOLD]  # refused: PX4 holds


def test_by_default_the_autopilot_hovers_after_take_off():
    sm = machine_in(P.TAKEOFF)
    assert fire(sm, ReachedAltitude()).actions == []



def test_a_silent_network_in_formation_holds_then_lands_on_the_hold_timeout():
    sm = machine_in(P.FORMATION)
    tr = fire(sm, NetworkLost("no peer heard"))
    assert tr.target is P.HOLD and Action.AUTOPILOT_HOLD in tr.actions
    assert sm.hold_deadline is not None  # the network does not come back on its own: land after the hold
    tr = sm.tick(sm.hold_deadline + 0.01)
    assert tr.target is P.FAILSAFE_LAND


def test_the_network_back_returns_a_network_hold_to_hover_not_formation():
    sm = machine_in(P.FORMATION)
    fire(sm, NetworkLost("no peer heard"))
    assert fire(sm, NetworkRecovered()).target is P.HOVER


def test_a_peer_out_of_formation_makes_the_formation_hover_in_place_with_no_action():
    sm = machine_in(P.FORMATION)
    tr = fire(sm, PeerHold(2, "HOLD"))
    assert (tr.source, tr.target, tr.actions) == (P.FORMATION, P.HOVER, [])
    assert sm.output is Output.STREAM_HOLD and sm.epoch is None
    assert tr.reason.startswith("PeerHold(agent=2, detail='HOLD')")


def test_a_peer_hold_never_lands_the_hovering_agent():
    sm = machine_in(P.FORMATION)
    fire(sm, PeerHold(2, "HOLD"))
    assert sm.hold_deadline is None and sm.tick(now_of(sm) + 3600.0) is None  # HOVER has no timer
    assert fire(sm, PeerHold(3, "FAILSAFE_LAND")) is None and sm.phase is P.HOVER


def test_after_a_peer_hold_only_a_new_start_resumes_the_formation():
    sm = machine_in(P.FORMATION)
    fire(sm, PeerHold(2, "HOLD"))
    assert sm.phase is P.HOVER
    assert fire(sm, CmdStart(T0 + 60.0)).target is P.FORMATION


def test_a_peer_hold_changes_nothing_for_an_agent_in_its_own_hold():
    sm = machine_in(P.HOLD)
    causes = set(sm.hold_causes)
    assert fire(sm, PeerHold(2, "HOLD")) is None
    assert sm.phase is P.HOLD and sm.hold_causes == causes


# ------------------------------------------------------------ the ground heartbeat lost


@pytest.mark.parametrize("phase, actions", [(P.TAKEOFF, []), (P.HOVER, [Action.AUTOPILOT_HOLD]),
                                            (P.FORMATION, [Action.AUTOPILOT_HOLD])], ids=lambda p: getattr(p, "name", ""))
def test_a_silent_ground_holds_from_every_nominal_phase(phase, actions):
    sm = machine_in(phase)
    tr = fire(sm, GroundLost("no ground heartbeat"))
    assert (tr.target, tr.actions) == (P.HOLD, actions)
    assert sm.hold_causes == {"GroundLost"}


def test_a_ground_hold_lands_after_ground_land_after_not_hold_before_land():
    sm = drive(PATHS[P.FORMATION], FlightStateMachine(hold_before_land=3.0, ground_land_after=10.0))
    t = now_of(sm)
    sm.handle(GroundLost(), t)
    assert sm.hold_deadline == pytest.approx(t + 10.0)
    assert sm.tick(t + 9.9) is None and sm.phase is P.HOLD
    tr = sm.tick(t + 10.0)
    assert (tr.target, tr.actions) == (P.FAILSAFE_LAND, [Action.AUTOPILOT_LAND])


def test_ground_land_after_comes_from_the_safety_config():
    sm = FlightStateMachine.from_config(SafetyConfig(ground_land_after=7.0))
    assert sm.ground_land_after == 7.0


def test_a_ground_hold_with_a_geofence_breach_lands_at_the_earlier_deadline():
    sm = drive(PATHS[P.FORMATION], FlightStateMachine(hold_before_land=3.0, ground_land_after=10.0))
    t = now_of(sm)
    sm.handle(GroundLost(), t)
    sm.handle(GeofenceBreach("x above max"), t + 1.0)
    assert sm.hold_deadline == pytest.approx(t + 4.0)


def test_the_ground_back_returns_a_ground_hold_to_hover_not_formation():
    sm = machine_in(P.FORMATION)
    fire(sm, GroundLost())
    tr = fire(sm, GroundRecovered())
    assert (tr.target, tr.actions) == (P.HOVER, [])
    assert sm.hold_deadline is None and sm.epoch is None


def test_the_ground_back_keeps_a_hold_that_has_another_cause():
    sm = machine_in(P.FORMATION)
    fire(sm, GroundLost())
    fire(sm, GeofenceBreach("x above max"))
    assert fire(sm, GroundRecovered()).target is P.HOLD
    assert sm.hold_causes == {"GeofenceBreach"}


def test_takeoff_refused_while_the_ground_is_lost():
    sm = machine_in(P.CONNECTED)
    assert fire(sm, GroundLost()) is None  # nothing to do on the ground, but the fact is kept
    assert fire(sm, CmdTakeoff(1.2)) is None and "ground station is lost" in sm.last_ignored
    fire(sm, GroundRecovered())
    assert fire(sm, CmdTakeoff(1.2)).target is P.TAKEOFF


def test_the_ground_lost_sets_the_ground_lost_flag_until_it_is_back():
    sm = machine_in(P.FORMATION)
    assert not sm.health_flags & HealthFlag.GROUND_LOST
    fire(sm, GroundLost())
    assert sm.health_flags & HealthFlag.GROUND_LOST
    fire(sm, GroundRecovered())
    assert not sm.health_flags & HealthFlag.GROUND_LOST


def test_constructor_validates_ground_land_after():
    with pytest.raises(ValueError):
        FlightStateMachine(ground_land_after=0.0)
    with pytest.raises(ValueError):
        FlightStateMachine(ground_land_after=math.inf)


def test_only_the_hover_straight_after_the_take_off_is_after_takeoff():
    sm = drive(_UP)
    assert sm.phase == P.HOVER and sm.after_takeoff
    assert not drive([VehicleConnected(), CmdTakeoff(1.2)]).after_takeoff  # still TAKEOFF
    after_formation = drive(_UP + [CmdStart(T0 + 5.0), CmdHold()])
    assert after_formation.phase == P.HOVER and not after_formation.after_takeoff
