"""The flight state machine of one vehicle.

The module is pure: no IO, no clocks, no asyncio. The daemon turns what it
sees into :class:`Event` objects and passes each one to
:meth:`FlightStateMachine.handle` together with the current time. It gets
back a :class:`Transition`, or ``None`` when the event means nothing in the
current phase (the caller logs ``machine.last_ignored``). The daemon then
runs ``transition.actions`` in order. From then on it commands
``phase.command`` (an :class:`Output`) continuously. ``machine.output`` is
the same, except that it is ``STOP`` while the MAVLink link is down in the
air.

Outputs (continuous, per phase)
-------------------------------
``NOTHING``            stream nothing (on the ground)
``STREAM_HOLD``        stream zero-velocity / position-hold setpoints
``STREAM_FORMATION``   stream the formation setpoints
``AUTOPILOT_*``        stream nothing: the autopilot takes off, holds or lands
``STOP``               stream nothing and command nothing
``KILL``               the motors are stopped

Streaming is harmless while PX4 is not in OFFBOARD. HOVER streams hold
setpoints whether PX4 is in OFFBOARD (entered through CmdHold) or in its own
Hold (after takeoff, mocap recovery or an offboard refusal). The stream is
what lets START_OFFBOARD succeed.

Actions (one-shot, per transition, run in order)
------------------------------------------------
``ARM``                ``vehicle.arm()``
``AUTOPILOT_TAKEOFF``  ``vehicle.takeoff(altitude)``
``START_OFFBOARD``     ``vehicle.start_offboard()``. On refusal, send
                       ``OffboardRefused``.
``AUTOPILOT_HOLD``     ``vehicle.hold()``
``AUTOPILOT_LAND``     ``vehicle.land()``
``STOP_OFFBOARD``      ``vehicle.stop_offboard()``. This
                       stops the stream and must not change the autopilot
                       mode. MAVSDK's ``Offboard.stop()`` switches PX4 to
                       Hold, which in STANDDOWN would fight the pilot.
``KILL``               ``vehicle.kill()``

Transition table
----------------
The machine looks up ``(phase, type(event))``. The first row whose guard
passes wins. ``(stay)`` keeps the phase: the event is honoured and recorded
in ``history``. A stay with no actions is reported once per phase. An
identical repeat returns ``None`` as "already noted", and so does a repeat
of the event that entered the phase; examples are a breach reported every
tick, or LinkLost while the link stays down. A pair with no row is ignored:
the call returns ``None``.
Phase groups: GROUND = BOOT, CONNECTED, ARMED, LANDED; NOMINAL = TAKEOFF,
HOVER, FORMATION; CONTROLLED = NOMINAL + HOLD; LANDINGS = LANDING,
FAILSAFE_LAND; FLYING = CONTROLLED + LANDINGS; WINDING_DOWN = LANDINGS +
STANDDOWN; AIRBORNE = FLYING + STANDDOWN; ALL. The table is the output of
:func:`describe_table` from ``TABLE``, and a test checks that the two agree::

    from                           event                          guard             to            actions
    BOOT                           VehicleConnected                              -> CONNECTED     -
    CONNECTED                      Armed                                         -> ARMED         -
    CONNECTED                      CmdTakeoff                     [takeoff_ok]   -> TAKEOFF       ARM AUTOPILOT_TAKEOFF
    ARMED                          CmdTakeoff                     [takeoff_ok]   -> TAKEOFF       AUTOPILOT_TAKEOFF
    ARMED                          Disarmed                                      -> CONNECTED     -
    CONNECTED                      ConnectedInAir                                -> HOLD          AUTOPILOT_HOLD
    TAKEOFF                        ReachedAltitude                [hover_offboard] -> HOVER         START_OFFBOARD
    TAKEOFF                        ReachedAltitude                               -> HOVER         -
    HOVER                          CmdStart                       [start_ok]     -> FORMATION     START_OFFBOARD
    FORMATION                      CmdHold                                       -> HOVER         -
    FORMATION                      PeerHold                                      -> HOVER         -
    CONTROLLED                     CmdLand                                       -> LANDING       AUTOPILOT_LAND
    WINDING_DOWN                   Landed                                        -> LANDED        -
    LANDED                         Disarmed                                      -> CONNECTED     -
    FLYING                         Disarmed                                      -> CONNECTED     STOP_OFFBOARD
    STANDDOWN                      Disarmed                                      -> CONNECTED     -
    HOVER                          OffboardRefused                               -> (stay)        AUTOPILOT_HOLD
    FORMATION                      OffboardRefused                               -> HOVER         AUTOPILOT_HOLD
    CONNECTED,ARMED,LANDED         VehicleLost                                   -> BOOT          -
    TAKEOFF                        MocapLost                                     -> HOLD          -
    HOVER,FORMATION                MocapLost                                     -> HOLD          AUTOPILOT_HOLD
    HOLD                           MocapLost                                     -> (stay)        -
    WINDING_DOWN                   MocapLost                                     -> (stay)        -
    HOLD                           MocapRecovered                 [mocap_only]   -> HOVER         -
    HOLD                           MocapRecovered                 [mocap_hold]   -> (stay)        -
    CONTROLLED                     MocapLostLong                                 -> FAILSAFE_LAND AUTOPILOT_LAND
    WINDING_DOWN                   MocapLostLong                                 -> (stay)        -
    TAKEOFF                        GeofenceBreach                                -> HOLD          -
    TAKEOFF                        SeparationViolation                           -> HOLD          -
    TAKEOFF                        LoopStalled                                   -> HOLD          -
    HOVER,FORMATION                GeofenceBreach                                -> HOLD          AUTOPILOT_HOLD
    HOVER,FORMATION                SeparationViolation                           -> HOLD          AUTOPILOT_HOLD
    HOVER,FORMATION                LoopStalled                                   -> HOLD          AUTOPILOT_HOLD
    HOLD                           GeofenceBreach                                -> (stay)        -
    HOLD                           SeparationViolation                           -> (stay)        -
    HOLD                           LoopStalled                                   -> (stay)        -
    WINDING_DOWN                   GeofenceBreach                                -> (stay)        -
    WINDING_DOWN                   SeparationViolation                           -> (stay)        -
    WINDING_DOWN                   LoopStalled                                   -> (stay)        -
    TAKEOFF,HOVER                  NetworkLost                                   -> (stay)        -
    FORMATION                      NetworkLost                                   -> HOLD          AUTOPILOT_HOLD
    HOLD                           NetworkLost                                   -> (stay)        -
    WINDING_DOWN                   NetworkLost                                   -> (stay)        -
    HOLD                           NetworkRecovered               [network_only] -> HOVER         -
    HOLD                           NetworkRecovered               [network_hold] -> (stay)        -
    TAKEOFF                        GroundLost                                    -> HOLD          -
    HOVER,FORMATION                GroundLost                                    -> HOLD          AUTOPILOT_HOLD
    HOLD                           GroundLost                                    -> (stay)        -
    WINDING_DOWN                   GroundLost                                    -> (stay)        -
    HOLD                           GroundRecovered                [ground_only]  -> HOVER         -
    HOLD                           GroundRecovered                [ground_hold]  -> (stay)        -
    HOLD                           HoldTimeout                                   -> FAILSAFE_LAND AUTOPILOT_LAND
    FLYING                         PilotTakeover                                 -> STANDDOWN     STOP_OFFBOARD
    STANDDOWN                      PilotTakeover                                 -> (stay)        -
    FAILSAFE_LAND                  LinkLost|VehicleLost           [link_lost]    -> (stay)        -
    FLYING                         LinkLost|VehicleLost                          -> FAILSAFE_LAND STOP_OFFBOARD
    STANDDOWN                      LinkLost|VehicleLost                          -> (stay)        -
    FAILSAFE_LAND                  LinkRecovered|VehicleConnected [pilot_flying] -> STANDDOWN     -
    FAILSAFE_LAND                  LinkRecovered|VehicleConnected [link_lost]    -> (stay)        AUTOPILOT_LAND
    STANDDOWN                      LinkRecovered|VehicleConnected [link_lost]    -> (stay)        -
    CONTROLLED,LANDING             Error                                         -> FAILSAFE_LAND AUTOPILOT_LAND
    GROUND,FAILSAFE_LAND,STANDDOWN Error                                         -> (stay)        -
    CONTROLLED                     Shutdown                                      -> LANDING       AUTOPILOT_LAND
    GROUND,WINDING_DOWN,KILLED     Shutdown                                      -> (stay)        -
    ALL                            CmdKill                                       -> KILLED        KILL

Guards:

* ``hover_offboard``: the machine was made with ``hover_offboard`` (config
  ``vehicle.hover: offboard``): the daemon hovers the vehicle in OFFBOARD on
  its own mocap-fed hold setpoints, instead of leaving it in PX4's Hold.
* ``takeoff_ok``: the altitude is finite and > 0; the link, mocap and the
  ground are not known to be lost; no Shutdown has been received.
* ``start_ok``: the epoch is finite; mocap is not known to be lost; no
  Shutdown has been received.
* ``mocap_only``: MocapLost is the hold's only remaining cause.
* ``mocap_hold``: MocapLost is one cause among others. The vehicle stays in
  HOLD for the others.
* ``network_only``: NetworkLost is the hold's only remaining cause.
* ``network_hold``: NetworkLost is one cause among others.
* ``ground_only``: GroundLost is the hold's only remaining cause.
* ``ground_hold``: GroundLost is one cause among others.
* ``link_lost``: the link was lost.
* ``pilot_flying``: the link was lost, and the recovery event reports
  ``mode=MANUAL``.

Design choices
--------------
* **Failsafes are honoured everywhere in the air.** Every event in
  :data:`FAILSAFE_EVENTS` has a row for every AIRBORNE phase. No failsafe
  moves the vehicle to a less safe phase, in the order NOMINAL < HOLD <
  LANDINGS < STANDDOWN < KILLED. A "(stay)" row means the phase is already
  at least that safe.
* **HOLD is the autopilot's own hold** (``vehicle.hold()``). The autopilot
  has its own estimate, so this is right when mocap is the problem. HOLD
  records its causes. MocapRecovered returns to HOVER only when MocapLost
  was the only cause, and never straight back to FORMATION: the ground must
  START again. HoldTimeout lands whatever the cause. Given
  ``hold_before_land``, :meth:`FlightStateMachine.tick` raises HoldTimeout
  itself. Its clock starts at the first cause other than MocapLost
  (geofence, separation, loop stall, network). GroundLost has its own delay,
  ``ground_land_after``; the earliest deadline of the causes wins. A
  mocap-only hold escalates through MocapLostLong instead.
* **A network that goes silent holds, then lands.** NetworkLost means no
  peer at all was heard within the neighbour timeout: the router or the
  network is down, the neighbours' terms are gone and the ground cannot
  reach the swarm. In FORMATION it holds; HoldTimeout then lands, unless
  NetworkRecovered comes first (back to HOVER; the ground must START
  again). One lost agent leaves the others heard, so it never cascades into
  this.
* **A silent ground holds, then lands.** GroundLost means the ground
  heartbeat (``<prefix>/ground/health``), heard at least once, has been
  silent for ``ground_timeout``: nobody can command the swarm any more. The
  daemon raises it only after it has heard the ground once, so a bench test
  without a ground station is never grounded. From every NOMINAL phase it
  holds (TAKEOFF without a hold command, as for the other holds): a hover
  that nobody can land would go on until the battery fails. HoldTimeout
  lands ``ground_land_after`` later, unless GroundRecovered comes first
  (back to HOVER, never to FORMATION: the operator STARTs again). While the
  ground is known to be lost, CmdTakeoff is refused.
* **A peer out of formation stops the formation** (issue 8). PeerHold means
  that some agent (any agent, not only a graph neighbour: a collision is with
  anyone) is in the air but not in FORMATION, or went silent after it was
  last heard in the air. It holds, hovers, lands or is flown by a pilot, and
  the moving shape would carry the others into it. FORMATION goes to HOVER
  in place, with no action (the hold setpoints are streamed in OFFBOARD, as
  after CmdHold), and waits there for the ground. HOVER has no timer and no
  row for PeerHold, so a peer's fault never lands anyone else: the swarm
  hovers, it does not cascade. The held agent's own phase follows its own
  table. A peer that is held only briefly (a 1 s stall) is no reason to
  resume: the swarm stays in HOVER until the ground sends START again. A
  peer on the ground (IDLE, LANDED, KILLED) is in nobody's way.
* **Link lost in the air** goes to FAILSAFE_LAND with ``STOP_OFFBOARD``, and
  ``output`` is ``STOP`` for as long as the link is down. Nothing the daemon
  sends can arrive, so PX4's own failsafes (offboard loss, datalink loss)
  act. The phase records the intent to land. On LinkRecovered (or
  VehicleConnected) the machine issues LAND again, unless the event reports
  ``mode=MANUAL``: a pilot took over meanwhile, and the machine stands down.
* **STANDDOWN** (a pilot or PX4 took over) issues no action except KILL and
  never fights. Only Landed (to LANDED), Disarmed (to CONNECTED) or CmdKill
  end it. ``wants_exit`` stays False while the vehicle flies, because the
  daemon may be what forwards mocap to PX4.
* **Error in the air** lands once (FAILSAFE_LAND, AUTOPILOT_LAND). An Error
  in FAILSAFE_LAND issues nothing new, so a failing ``land()`` cannot cause
  a retry loop. On the ground an Error is recorded and nothing changes.
* **Shutdown** lands from the CONTROLLED phases and waits in WINDING_DOWN.
  ``wants_exit`` becomes True once the phase is not airborne (KILLED counts
  as not airborne). After a Shutdown, CmdTakeoff and CmdStart are refused.
* **Additions to the brief:**
  - ARMED -Disarmed-> CONNECTED, because PX4 auto-disarms.
  - Disarmed in the air -> CONNECTED.
  - CmdLand is also honoured in TAKEOFF and HOLD.
  - VehicleLost on the ground -> BOOT.
  - ConnectedInAir: the daemon (re)started with the vehicle already armed
    and in the air (e.g. systemd restarted it in flight). Right after
    VehicleConnected it takes the vehicle over in the autopilot's hold, with
    no hold cause and so no timer: the ground lands it.
  - OffboardRefused is also honoured in FORMATION: the daemon may change the
    phase before ``start_offboard`` answers.
  - GeofenceBreach, SeparationViolation and LoopStalled hold from every
    NOMINAL phase. In TAKEOFF they (and MocapLost) enter HOLD without a
    hold command: PX4's own take-off ends in its own hold, and a hold
    command sent while it climbs would race it.
* **Event derivation** is the caller's job. Landed and Disarmed are safe to
  send from state levels in WINDING_DOWN and LANDED. Use edges elsewhere:
  right after ARM the telemetry may still read disarmed.
  :meth:`FlightStateMachine.takeover_suspected` compares the autopilot mode
  with the last one commanded.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Final

from companion.vehicle.base import AutopilotMode
from companion.wire import FlightMode, HealthFlag

__all__ = [
    "AIRBORNE",
    "ALL",
    "ALL_EVENTS",
    "Action",
    "Armed",
    "CONTROLLED",
    "CmdHold",
    "CmdKill",
    "CmdLand",
    "CmdStart",
    "CmdTakeoff",
    "ConnectedInAir",
    "Disarmed",
    "Error",
    "Event",
    "FAILSAFE_EVENTS",
    "FLYING",
    "FlightStateMachine",
    "GROUND",
    "GUARDS",
    "GeofenceBreach",
    "GroundLost",
    "GroundRecovered",
    "HoldTimeout",
    "Landed",
    "LinkLost",
    "LinkRecovered",
    "LANDINGS",
    "LoopStalled",
    "MocapLost",
    "MocapLostLong",
    "MocapRecovered",
    "NOMINAL",
    "NetworkLost",
    "NetworkRecovered",
    "OffboardRefused",
    "Output",
    "PeerHold",
    "Phase",
    "PilotTakeover",
    "ReachedAltitude",
    "Rule",
    "SeparationViolation",
    "Shutdown",
    "TABLE",
    "Transition",
    "VehicleConnected",
    "VehicleLost",
    "WINDING_DOWN",
    "describe_table",
]


# --------------------------------------------------------------------------
# Phases, outputs, actions
# --------------------------------------------------------------------------


class Output(enum.Enum):
    """What the daemon commands for as long as a phase lasts."""

    NOTHING = "nothing"  # no setpoints (on the ground)
    STREAM_HOLD = "stream_hold"  # stream zero-velocity (position-hold) setpoints
    STREAM_FORMATION = "stream_formation"  # stream the formation setpoints
    AUTOPILOT_TAKEOFF = "autopilot_takeoff"
    AUTOPILOT_LAND = "autopilot_land"
    AUTOPILOT_HOLD = "autopilot_hold"
    STOP = "stop"  # stop streaming; command nothing
    KILL = "kill"

    @property
    def streams(self) -> bool:
        return self in (Output.STREAM_HOLD, Output.STREAM_FORMATION)


class Action(enum.Enum):
    """One-shot vehicle commands carried by a transition (run in order).

    """

    ARM = "arm"  # vehicle.arm()
    AUTOPILOT_TAKEOFF = "takeoff"  # vehicle.takeoff(altitude)
    START_OFFBOARD = "start_offboard"  # vehicle.start_offboard(); refusal -> OffboardRefused
    AUTOPILOT_HOLD = "hold"  # vehicle.hold()
    AUTOPILOT_LAND = "land"  # vehicle.land()
    STOP_OFFBOARD = "stop_offboard"  # vehicle.stop_offboard(): stop streaming, change no mode
    KILL = "kill"  # vehicle.kill()


class Phase(enum.Enum):
    BOOT = "boot"
    CONNECTED = "connected"
    ARMED = "armed"
    TAKEOFF = "takeoff"
    HOVER = "hover"
    FORMATION = "formation"
    LANDING = "landing"
    LANDED = "landed"
    HOLD = "hold"  # failsafe: the autopilot holds in place
    FAILSAFE_LAND = "failsafe_land"
    STANDDOWN = "standdown"  # a pilot or PX4 took over: command nothing
    KILLED = "killed"

    @property
    def flight_mode(self) -> FlightMode:
        return _FLIGHT_MODE[self]

    @property
    def command(self) -> Output:
        return _COMMAND[self]

    @property
    def is_airborne(self) -> bool:
        """The vehicle may be off the ground and under some control (KILLED is not)."""
        return self in AIRBORNE

    @property
    def is_terminal(self) -> bool:
        return self is Phase.KILLED


P = Phase

_FLIGHT_MODE: Final[dict[Phase, FlightMode]] = {
    P.BOOT: FlightMode.UNKNOWN,
    P.CONNECTED: FlightMode.IDLE,
    P.ARMED: FlightMode.IDLE,  # still on the ground
    P.TAKEOFF: FlightMode.TAKING_OFF,
    P.HOVER: FlightMode.HOVER,
    P.FORMATION: FlightMode.FORMATION,
    P.LANDING: FlightMode.LANDING,
    P.LANDED: FlightMode.LANDED,
    P.HOLD: FlightMode.HOLD,
    P.FAILSAFE_LAND: FlightMode.FAILSAFE_LAND,
    P.STANDDOWN: FlightMode.STANDDOWN,
    P.KILLED: FlightMode.KILLED,
}

_COMMAND: Final[dict[Phase, Output]] = {
    P.BOOT: Output.NOTHING,
    P.CONNECTED: Output.NOTHING,
    P.ARMED: Output.NOTHING,
    P.TAKEOFF: Output.AUTOPILOT_TAKEOFF,
    P.HOVER: Output.STREAM_HOLD,
    P.FORMATION: Output.STREAM_FORMATION,
    P.LANDING: Output.AUTOPILOT_LAND,
    P.LANDED: Output.NOTHING,
    P.HOLD: Output.AUTOPILOT_HOLD,
    P.FAILSAFE_LAND: Output.AUTOPILOT_LAND,
    P.STANDDOWN: Output.STOP,
    P.KILLED: Output.KILL,
}

ALL: Final = frozenset(Phase)
GROUND: Final = frozenset({P.BOOT, P.CONNECTED, P.ARMED, P.LANDED})
NOMINAL: Final = frozenset({P.TAKEOFF, P.HOVER, P.FORMATION})
CONTROLLED: Final = NOMINAL | {P.HOLD}
LANDINGS: Final = frozenset({P.LANDING, P.FAILSAFE_LAND})
FLYING: Final = CONTROLLED | LANDINGS
AIRBORNE: Final = FLYING | {P.STANDDOWN}
#: Landing, or handed to a pilot / PX4: hold-level failsafes change nothing here.
WINDING_DOWN: Final = LANDINGS | {P.STANDDOWN}

_GROUP_NAMES: Final = {
    ALL: "ALL",
    AIRBORNE: "AIRBORNE",
    FLYING: "FLYING",
    CONTROLLED: "CONTROLLED",
    GROUND: "GROUND",
    NOMINAL: "NOMINAL",
    LANDINGS: "LANDINGS",
    WINDING_DOWN: "WINDING_DOWN",
}


# --------------------------------------------------------------------------
# Events
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class Event:
    """Base class of every event; subclasses carry their payload."""

    def describe(self) -> str:
        fields = ", ".join(f"{k}={v!r}" for k, v in vars(self).items() if v not in (None, ""))
        return f"{type(self).__name__}({fields})" if fields else type(self).__name__


@dataclass(frozen=True)
class VehicleConnected(Event):
    mode: AutopilotMode | None = None  # the autopilot mode on (re)connection, if known


@dataclass(frozen=True)
class ConnectedInAir(Event):
    """Right after VehicleConnected, the vehicle is already armed and in the air (the daemon restarted in
    flight): take it over in the autopilot's hold."""


@dataclass(frozen=True)
class VehicleLost(Event):
    pass


@dataclass(frozen=True)
class Armed(Event):
    pass


@dataclass(frozen=True)
class Disarmed(Event):
    pass


@dataclass(frozen=True)
class CmdTakeoff(Event):
    altitude: float


@dataclass(frozen=True)
class ReachedAltitude(Event):
    pass


@dataclass(frozen=True)
class CmdStart(Event):
    epoch: float  # swarm-clock time the formation's t = 0 refers to


@dataclass(frozen=True)
class CmdLand(Event):
    pass


@dataclass(frozen=True)
class CmdKill(Event):
    pass


@dataclass(frozen=True)
class CmdHold(Event):
    pass


@dataclass(frozen=True)
class Landed(Event):
    pass


@dataclass(frozen=True)
class MocapLost(Event):
    """No pose for ``mocap_timeout``."""


@dataclass(frozen=True)
class MocapRecovered(Event):
    pass


@dataclass(frozen=True)
class MocapLostLong(Event):
    """No pose for ``mocap_land_after``."""


@dataclass(frozen=True)
class GeofenceBreach(Event):
    detail: str = ""


@dataclass(frozen=True)
class HoldTimeout(Event):
    """``hold_before_land`` elapsed in HOLD."""


@dataclass(frozen=True)
class PilotTakeover(Event):
    mode: AutopilotMode | None = None  # the mode seen instead of the commanded one


@dataclass(frozen=True)
class LinkLost(Event):
    """The MAVLink link to the autopilot is down."""


@dataclass(frozen=True)
class LinkRecovered(Event):
    mode: AutopilotMode | None = None  # the autopilot mode seen on recovery, if known


@dataclass(frozen=True)
class LoopStalled(Event):
    pass


@dataclass(frozen=True)
class Shutdown(Event):
    """SIGTERM / SIGINT."""


@dataclass(frozen=True)
class Error(Event):
    """An unexpected exception in the control path."""

    text: str = ""


@dataclass(frozen=True)
class OffboardRefused(Event):
    text: str = ""


@dataclass(frozen=True)
class SeparationViolation(Event):
    detail: str = ""


@dataclass(frozen=True)
class NetworkLost(Event):
    """No peer heard within the neighbour timeout (the router or the network is down)."""

    detail: str = ""


@dataclass(frozen=True)
class NetworkRecovered(Event):
    pass


@dataclass(frozen=True)
class GroundLost(Event):
    """The ground heartbeat, heard before, silent for ``safety.ground_timeout``: nobody can command us."""

    detail: str = ""


@dataclass(frozen=True)
class GroundRecovered(Event):
    pass


@dataclass(frozen=True)
class PeerHold(Event):
    """Another agent is in the air but out of formation (it reports HOLD, HOVER, a landing, ...), or fell
    silent after it was last heard in the air: it stands in the way of the moving formation."""

    agent: int = 0
    detail: str = ""  # its mode, or how long it has been silent


ALL_EVENTS: Final[tuple[type[Event], ...]] = (
    VehicleConnected, VehicleLost, Armed, Disarmed, CmdTakeoff, ReachedAltitude, CmdStart, CmdLand,
    CmdKill, CmdHold, Landed, MocapLost, MocapRecovered, MocapLostLong, GeofenceBreach, HoldTimeout,
    PilotTakeover, LinkLost, LinkRecovered, LoopStalled, Shutdown, Error, OffboardRefused,
    SeparationViolation, NetworkLost, NetworkRecovered, PeerHold,
    GroundLost, GroundRecovered, ConnectedInAir,
)

#: Honoured (never ignored) in every airborne phase.
FAILSAFE_EVENTS: Final[tuple[type[Event], ...]] = (
    MocapLost, MocapLostLong, GeofenceBreach, SeparationViolation, PilotTakeover, LinkLost, VehicleLost,
    LoopStalled, Error, Shutdown, CmdKill, NetworkLost, GroundLost,
)

#: The hold cause each recovery event clears.
_RECOVERED_CAUSE: Final = {MocapRecovered: "MocapLost", NetworkRecovered: "NetworkLost",
                           GroundRecovered: "GroundLost"}

#: Events that put the vehicle into HOLD; their class name is recorded as a hold cause.
_HOLD_CAUSES: Final = (MocapLost, GeofenceBreach, SeparationViolation, LoopStalled, NetworkLost, GroundLost)


# --------------------------------------------------------------------------
# The table
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class Rule:
    src: frozenset[Phase]
    events: tuple[type[Event], ...]
    dst: Phase | None  # None: stay in the current phase
    actions: tuple[Action, ...] = ()
    guard: str | None = None  # a key of GUARDS


def _rule(src: Iterable[Phase] | Phase, events, dst: Phase | None, *actions: Action,
          guard: str | None = None) -> Rule:
    src = frozenset([src]) if isinstance(src, Phase) else frozenset(src)
    events = events if isinstance(events, tuple) else (events,)
    return Rule(src, events, dst, tuple(actions), guard)


A = Action
_HOLD_TRIGGERS = (GeofenceBreach, SeparationViolation, LoopStalled)
_LOSSES = (LinkLost, VehicleLost)
_RECOVERIES = (LinkRecovered, VehicleConnected)

TABLE: Final[tuple[Rule, ...]] = (
    # ---- normal flight
    _rule(P.BOOT, VehicleConnected, P.CONNECTED),
    _rule(P.CONNECTED, Armed, P.ARMED),
    _rule(P.CONNECTED, CmdTakeoff, P.TAKEOFF, A.ARM, A.AUTOPILOT_TAKEOFF, guard="takeoff_ok"),
    _rule(P.ARMED, CmdTakeoff, P.TAKEOFF, A.AUTOPILOT_TAKEOFF, guard="takeoff_ok"),
    _rule(P.ARMED, Disarmed, P.CONNECTED),
    # (re)started with the vehicle flying: hold, from which the ground can land it
    _rule(P.CONNECTED, ConnectedInAir, P.HOLD, A.AUTOPILOT_HOLD),
    _rule(P.TAKEOFF, ReachedAltitude, P.HOVER, A.START_OFFBOARD, guard="hover_offboard"),
    _rule(P.TAKEOFF, ReachedAltitude, P.HOVER),
    _rule(P.HOVER, CmdStart, P.FORMATION, A.START_OFFBOARD, guard="start_ok"),
    _rule(P.FORMATION, CmdHold, P.HOVER),
    # another agent in the air out of formation: the moving shape would carry us into it (issue 8)
    _rule(P.FORMATION, PeerHold, P.HOVER),
    _rule(CONTROLLED, CmdLand, P.LANDING, A.AUTOPILOT_LAND),
    _rule(WINDING_DOWN, Landed, P.LANDED),
    _rule(P.LANDED, Disarmed, P.CONNECTED),
    _rule(FLYING, Disarmed, P.CONNECTED, A.STOP_OFFBOARD),
    _rule(P.STANDDOWN, Disarmed, P.CONNECTED),
    _rule(P.HOVER, OffboardRefused, None, A.AUTOPILOT_HOLD),
    _rule(P.FORMATION, OffboardRefused, P.HOVER, A.AUTOPILOT_HOLD),
    _rule({P.CONNECTED, P.ARMED, P.LANDED}, VehicleLost, P.BOOT),
    # ---- failsafes
    # during PX4's own take-off a hold command would race it: PX4 ends its take-off in its own hold
    _rule(P.TAKEOFF, MocapLost, P.HOLD),
    _rule({P.HOVER, P.FORMATION}, MocapLost, P.HOLD, A.AUTOPILOT_HOLD),
    _rule(P.HOLD, MocapLost, None),
    _rule(WINDING_DOWN, MocapLost, None),
    _rule(P.HOLD, MocapRecovered, P.HOVER, guard="mocap_only"),
    _rule(P.HOLD, MocapRecovered, None, guard="mocap_hold"),
    _rule(CONTROLLED, MocapLostLong, P.FAILSAFE_LAND, A.AUTOPILOT_LAND),
    _rule(WINDING_DOWN, MocapLostLong, None),
    *(_rule(P.TAKEOFF, ev, P.HOLD) for ev in _HOLD_TRIGGERS),
    *(_rule({P.HOVER, P.FORMATION}, ev, P.HOLD, A.AUTOPILOT_HOLD) for ev in _HOLD_TRIGGERS),
    *(_rule(P.HOLD, ev, None) for ev in _HOLD_TRIGGERS),
    *(_rule(WINDING_DOWN, ev, None) for ev in _HOLD_TRIGGERS),
    # the network down in FORMATION: the neighbours' terms are gone and the ground cannot reach us
    _rule({P.TAKEOFF, P.HOVER}, NetworkLost, None),
    _rule(P.FORMATION, NetworkLost, P.HOLD, A.AUTOPILOT_HOLD),
    _rule(P.HOLD, NetworkLost, None),
    _rule(WINDING_DOWN, NetworkLost, None),
    _rule(P.HOLD, NetworkRecovered, P.HOVER, guard="network_only"),
    _rule(P.HOLD, NetworkRecovered, None, guard="network_hold"),
    # the ground heartbeat silent: nobody can command us; hold from every nominal phase, land after ground_land_after
    _rule(P.TAKEOFF, GroundLost, P.HOLD),
    _rule({P.HOVER, P.FORMATION}, GroundLost, P.HOLD, A.AUTOPILOT_HOLD),
    _rule(P.HOLD, GroundLost, None),
    _rule(WINDING_DOWN, GroundLost, None),
    _rule(P.HOLD, GroundRecovered, P.HOVER, guard="ground_only"),
    _rule(P.HOLD, GroundRecovered, None, guard="ground_hold"),
    _rule(P.HOLD, HoldTimeout, P.FAILSAFE_LAND, A.AUTOPILOT_LAND),
    _rule(FLYING, PilotTakeover, P.STANDDOWN, A.STOP_OFFBOARD),
    _rule(P.STANDDOWN, PilotTakeover, None),
    _rule(P.FAILSAFE_LAND, _LOSSES, None, guard="link_lost"),
    _rule(FLYING, _LOSSES, P.FAILSAFE_LAND, A.STOP_OFFBOARD),
    _rule(P.STANDDOWN, _LOSSES, None),
    _rule(P.FAILSAFE_LAND, _RECOVERIES, P.STANDDOWN, guard="pilot_flying"),
    _rule(P.FAILSAFE_LAND, _RECOVERIES, None, A.AUTOPILOT_LAND, guard="link_lost"),
    _rule(P.STANDDOWN, _RECOVERIES, None, guard="link_lost"),
    _rule(CONTROLLED | {P.LANDING}, Error, P.FAILSAFE_LAND, A.AUTOPILOT_LAND),
    _rule(GROUND | {P.FAILSAFE_LAND, P.STANDDOWN}, Error, None),
    _rule(CONTROLLED, Shutdown, P.LANDING, A.AUTOPILOT_LAND),
    _rule(GROUND | WINDING_DOWN | {P.KILLED}, Shutdown, None),
    _rule(ALL, CmdKill, P.KILLED, A.KILL),
)


def _index(table: Iterable[Rule]) -> dict[tuple[Phase, type[Event]], tuple[Rule, ...]]:
    out: dict[tuple[Phase, type[Event]], list[Rule]] = {}
    for rule in table:
        for phase in rule.src:
            for ev in rule.events:
                out.setdefault((phase, ev), []).append(rule)
    return {k: tuple(v) for k, v in out.items()}


_INDEX: Final = _index(TABLE)


def _phases_name(phases: frozenset[Phase]) -> str:
    if phases in _GROUP_NAMES:
        return _GROUP_NAMES[phases]
    parts, rest = [], set(phases)
    for group, name in sorted(_GROUP_NAMES.items(), key=lambda kv: -len(kv[0])):
        if group <= rest and len(group) > 1:
            parts.append(name)
            rest -= group
    parts += [p.name for p in Phase if p in rest]
    return ",".join(parts)


def describe_table(table: Iterable[Rule] = TABLE) -> list[str]:
    """One line per rule: from, event(s), [guard], -> to, actions (as in the module docstring)."""
    lines = []
    for r in table:
        events = "|".join(e.__name__ for e in r.events)
        guard = f"[{r.guard}]" if r.guard else ""
        dst = r.dst.name if r.dst else "(stay)"
        actions = " ".join(a.name for a in r.actions) or "-"
        lines.append(f"{_phases_name(r.src):<30} {events:<30} {guard:<14} -> {dst:<13} {actions}")
    return lines


# --------------------------------------------------------------------------
# Transitions and the machine
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class Transition:
    source: Phase
    target: Phase
    reason: str
    actions: list[Action] = field(default_factory=list)
    event: Event | None = None
    time: float = math.nan

    @property
    def changed(self) -> bool:
        return self.source is not self.target


# Guards: (machine, event) -> None when the rule applies, else why not.
Guard = Callable[["FlightStateMachine", Event], "str | None"]


def _takeoff_ok(sm: FlightStateMachine, ev: Event) -> str | None:
    alt = getattr(ev, "altitude", math.nan)
    if sm.exit_requested:
        return "shutting down"
    if isinstance(alt, bool) or not isinstance(alt, (int, float)) or not (math.isfinite(alt) and alt > 0):
        return f"takeoff altitude must be finite and > 0, got {alt!r}"
    if sm.link_ok is False:
        return "the MAVLink link is down"
    if sm.mocap_ok is False:
        return "mocap is lost"
    if sm.ground_ok is False:
        return "the ground station is lost (no ground heartbeat)"
    return None


def _start_ok(sm: FlightStateMachine, ev: Event) -> str | None:
    epoch = getattr(ev, "epoch", math.nan)
    if sm.exit_requested:
        return "shutting down"
    if isinstance(epoch, bool) or not isinstance(epoch, (int, float)) or not math.isfinite(epoch):
        return f"formation epoch must be finite, got {epoch!r}"
    if sm.mocap_ok is False:
        return "mocap is lost"
    return None


def _hover_offboard(sm: FlightStateMachine, ev: Event) -> str | None:
    return None if sm.hover_offboard else "the autopilot hovers on its own (vehicle.hover: autopilot)"


def _only_cause(cause: str) -> Guard:
    """Guard: ``cause`` is the hold's only remaining cause (its recovery may leave the hold)."""
    def guard(sm: FlightStateMachine, ev: Event) -> str | None:
        return None if sm.hold_causes == {cause} else f"holding for {sorted(sm.hold_causes)}"
    return guard


def _one_cause(cause: str, what: str) -> Guard:
    """Guard: ``cause`` is one of the hold's causes (its recovery drops it, the others keep the hold)."""
    def guard(sm: FlightStateMachine, ev: Event) -> str | None:
        return None if cause in sm.hold_causes else f"the hold was not entered for {what}"
    return guard


def _link_lost(sm: FlightStateMachine, ev: Event) -> str | None:
    return None if sm.link_ok is False else "the link was not lost"


def _pilot_flying(sm: FlightStateMachine, ev: Event) -> str | None:
    if sm.link_ok is not False:
        return "the link was not lost"
    return None if getattr(ev, "mode", None) == AutopilotMode.MANUAL else "no pilot mode reported"


GUARDS: Final[dict[str, Guard]] = {
    "takeoff_ok": _takeoff_ok,
    "start_ok": _start_ok,
    "hover_offboard": _hover_offboard,
    "mocap_only": _only_cause("MocapLost"),
    "mocap_hold": _one_cause("MocapLost", "mocap"),
    "network_only": _only_cause("NetworkLost"),
    "network_hold": _one_cause("NetworkLost", "the network"),
    "ground_only": _only_cause("GroundLost"),
    "ground_hold": _one_cause("GroundLost", "the ground"),
    "link_lost": _link_lost,
    "pilot_flying": _pilot_flying,
}

#: The autopilot modes acceptable after each commanded action (UNKNOWN is always accepted).
_EXPECTED_MODES: Final[dict[AutopilotMode, frozenset[AutopilotMode]]] = {
    AutopilotMode.TAKEOFF: frozenset({AutopilotMode.TAKEOFF, AutopilotMode.HOLD}),  # PX4 holds when done
    AutopilotMode.OFFBOARD: frozenset({AutopilotMode.OFFBOARD}),
    AutopilotMode.HOLD: frozenset({AutopilotMode.HOLD}),
    AutopilotMode.LAND: frozenset({AutopilotMode.LAND}),
}

_COMMANDED_BY: Final[dict[Action, AutopilotMode | None]] = {
    A.AUTOPILOT_TAKEOFF: AutopilotMode.TAKEOFF,
    A.START_OFFBOARD: AutopilotMode.OFFBOARD,
    A.AUTOPILOT_HOLD: AutopilotMode.HOLD,
    A.AUTOPILOT_LAND: AutopilotMode.LAND,
    A.STOP_OFFBOARD: None,
    A.KILL: None,
}


#: s after a mode command during which the mode of an earlier command of ours is still no takeover,
#: until the autopilot shows the new mode (PX4 heartbeats at 1 Hz; a take-off may still be climbing).
SUPERSEDED_GRACE: Final = 8.0


class FlightStateMachine:
    """One vehicle's flight phase. See the module docstring for the table.

    ``hold_before_land``: when given, :meth:`tick` raises HoldTimeout that
    many seconds after a HOLD gains its first cause other than MocapLost.
    ``history_limit`` bounds ``history`` (the oldest transitions are dropped).
    ``ground_land_after``: the delay of a hold for GroundLost (default ``hold_before_land``).
    """

    def __init__(self, hold_before_land: float | None = None, history_limit: int = 1000,
                 hover_offboard: bool = False, ground_land_after: float | None = None) -> None:
        if hold_before_land is not None and not (math.isfinite(hold_before_land) and hold_before_land > 0):
            raise ValueError(f"hold_before_land must be finite and > 0, got {hold_before_land!r}")
        if ground_land_after is not None and not (math.isfinite(ground_land_after) and ground_land_after > 0):
            raise ValueError(f"ground_land_after must be finite and > 0, got {ground_land_after!r}")
        self.hold_before_land = hold_before_land
        self.ground_land_after = ground_land_after
        self.hover_offboard = bool(hover_offboard)  # HOVER in OFFBOARD on the daemon's own hold setpoints
        self.history_limit = max(1, int(history_limit))
        self.phase: Phase = Phase.BOOT
        self.history: list[Transition] = []
        self.since: float = math.nan  # time of the last phase change
        # facts, updated by every event of their kind (None: not known yet)
        self.link_ok: bool | None = None
        self.mocap_ok: bool | None = None
        self.ground_ok: bool | None = None  # the ground heartbeat (None: never heard, or not checked)
        self.exit_requested = False
        self.last_error: str | None = None
        self.offboard_refusal: str | None = None
        self.last_ignored: str | None = None
        # flight context
        self.takeoff_altitude: float | None = None
        self.epoch: float | None = None  # of the formation in progress (None outside FORMATION)
        self.hold_causes: set[str] = set()
        self.hold_since: float | None = None
        self.hold_deadline: float | None = None
        self.commanded: AutopilotMode | None = None  # the last autopilot mode we asked for
        self.commanded_at: float = math.nan
        # modes of earlier commands, still acceptable until the newest command is seen to take effect
        # (a HOLD asked for while PX4 is still in its take-off is no takeover while PX4 shows TAKEOFF)
        self.superseded: frozenset[AutopilotMode] = frozenset()
        self.commanded_seen = False
        # (event type, hold causes) already reported in this phase: a no-op repeat returns None
        self._noted: set[tuple[type[Event], frozenset[str]]] = set()

    @classmethod
    def from_config(cls, safety: Any, **kwargs: Any) -> FlightStateMachine:
        """From a ``SafetyConfig`` (uses ``hold_before_land`` and ``ground_land_after``)."""
        return cls(hold_before_land=safety.hold_before_land, ground_land_after=safety.ground_land_after, **kwargs)

    # ---------------------------------------------------------------- queries

    @property
    def is_airborne(self) -> bool:
        return self.phase.is_airborne

    @property
    def is_terminal(self) -> bool:
        return self.phase.is_terminal

    @property
    def after_takeoff(self) -> bool:
        """HOVER straight after TAKEOFF: PX4 reports its Hold once within NAV_MC_ALT_RAD (0.8 m) of the take-off
        height and climbs on, so this hover still has the climb to finish."""
        return self.phase == Phase.HOVER and bool(self.history) and self.history[-1].source == Phase.TAKEOFF

    @property
    def wants_exit(self) -> bool:
        """A Shutdown was received and the vehicle is not (or no longer) airborne."""
        return self.exit_requested and not self.phase.is_airborne

    @property
    def link_lost(self) -> bool:
        """The MAVLink link is known to be down."""
        return self.link_ok is False

    @property
    def flight_mode(self) -> FlightMode:
        return self.phase.flight_mode

    @property
    def output(self) -> Output:
        """What to command now: the phase's command, or STOP while the link is down in the air."""
        if self.phase.is_airborne and self.link_ok is False:
            return Output.STOP
        return self.phase.command

    @property
    def health_flags(self) -> HealthFlag:
        flags = HealthFlag.NONE
        if self.mocap_ok is False:
            flags |= HealthFlag.MOCAP_STALE
        if self.link_ok is False:
            flags |= HealthFlag.PX4_LINK_LOST
        if self.phase is Phase.HOLD and "GeofenceBreach" in self.hold_causes:
            flags |= HealthFlag.GEOFENCE_BREACH
        if self.ground_ok is False:
            flags |= HealthFlag.GROUND_LOST
        return flags

    @property
    def expected_modes(self) -> frozenset[AutopilotMode] | None:
        """Autopilot modes consistent with what we commanded; None: nothing to check."""
        if not self.phase.is_airborne or self.phase is Phase.STANDDOWN or self.link_ok is False:
            return None
        if self.commanded is None:
            return None
        return _EXPECTED_MODES[self.commanded]

    def takeover_suspected(self, mode: AutopilotMode | str, now: float, settle: float = 1.0) -> bool:
        """True when ``mode`` contradicts what we commanded at least ``settle`` s ago.

        UNKNOWN (or an unparseable mode) never counts. The caller debounces
        this and then sends ``PilotTakeover(mode)``.
        """
        expected = self.expected_modes
        try:
            mode = AutopilotMode(mode)
        except ValueError:
            return False
        if expected is None or mode is AutopilotMode.UNKNOWN or mode in expected:
            return False
        if not self.commanded_seen and mode in self.superseded and now - self.commanded_at < SUPERSEDED_GRACE:
            return False  # our earlier command still in force: the newer one has not taken effect yet
        return not (now - self.commanded_at < settle)

    def note_mode(self, mode: AutopilotMode | str) -> None:
        """The autopilot reports ``mode``: once it is one the newest command asked for, the
        modes of earlier commands stop being acceptable."""
        try:
            mode = AutopilotMode(mode)
        except ValueError:
            return
        if self.commanded is not None and mode in _EXPECTED_MODES[self.commanded]:
            self.commanded_seen, self.superseded = True, frozenset()

    def command_accepted(self, now: float) -> None:
        """The vehicle accepted the mode command of the last transition: the takeover check's
        settle time counts from here, not from when it was asked."""
        self.commanded_at = now

    # ---------------------------------------------------------------- events

    def handle(self, event: Event, now: float) -> Transition | None:
        """Apply ``event`` at time ``now``. Returns the transition, or None if ignored."""
        if not isinstance(event, Event):
            raise TypeError(f"expected an Event, got {type(event).__name__}")
        src = self.phase
        rule, why_not = None, []
        for candidate in _INDEX.get((src, type(event)), ()):
            refusal = GUARDS[candidate.guard](self, event) if candidate.guard else None
            if refusal is None:
                rule = candidate
                break
            why_not.append(f"{candidate.guard}: {refusal}")
        self._record_facts(event)
        if rule is None:
            why = "; ".join(why_not) or "not valid in this phase"
            self.last_ignored = f"{event.describe()} ignored in {src.name}: {why}"
            return None
        dst = rule.dst or src
        if rule.dst is None and not rule.actions:
            key = (type(event), frozenset(self.hold_causes))
            if key in self._noted:
                self.last_ignored = f"{event.describe()} in {src.name}: already noted, nothing to do"
                return None
            self._noted.add(key)
        self._update_context(event, src, dst, now)
        actions = list(rule.actions)
        for act in actions:
            if act in _COMMANDED_BY:
                new_mode = _COMMANDED_BY[act]
                if new_mode is not None and new_mode != self.commanded:
                    older = self.superseded if not self.commanded_seen else frozenset()
                    if self.commanded is not None:
                        older |= _EXPECTED_MODES[self.commanded]
                    self.superseded, self.commanded_seen = older, False
                self.commanded = new_mode
                self.commanded_at = now
        if dst in GROUND or dst is Phase.KILLED:
            self.commanded, self.superseded, self.commanded_seen = None, frozenset(), False
        reason = f"{event.describe()} in {src.name}"
        if rule.guard:
            reason += f" [{rule.guard}]"
        if dst is Phase.HOLD:
            reason += f"; holding for {', '.join(sorted(self.hold_causes)) or 'nothing'}"
        transition = Transition(src, dst, reason, actions, event, now)
        if dst is not src:
            self.since = now
            # the event that brought us here, repeated, is nothing new
            self._noted = {(type(event), frozenset(self.hold_causes))}
        self.phase = dst
        self.history.append(transition)
        if len(self.history) > self.history_limit:
            del self.history[: len(self.history) - self.history_limit]
        return transition

    def tick(self, now: float) -> Transition | None:
        """Time-driven events: HoldTimeout once the hold deadline has passed."""
        if self.phase is Phase.HOLD and self.hold_deadline is not None and now >= self.hold_deadline:
            return self.handle(HoldTimeout(), now)
        return None

    # ---------------------------------------------------------------- internals

    def _record_facts(self, event: Event) -> None:
        if isinstance(event, (MocapLost, MocapLostLong)):
            self.mocap_ok = False
        elif isinstance(event, MocapRecovered):
            self.mocap_ok = True
        elif isinstance(event, (GroundLost, GroundRecovered)):
            self.ground_ok = isinstance(event, GroundRecovered)
        elif isinstance(event, (LinkLost, VehicleLost)):
            self.link_ok = False
        elif isinstance(event, (LinkRecovered, VehicleConnected)):
            self.link_ok = True
        elif isinstance(event, Shutdown):
            self.exit_requested = True
        elif isinstance(event, Error):
            self.last_error = event.text or "error"
        elif isinstance(event, OffboardRefused):
            self.offboard_refusal = event.text or "refused"

    def _update_context(self, event: Event, src: Phase, dst: Phase, now: float) -> None:
        if isinstance(event, CmdTakeoff):
            self.takeoff_altitude = float(event.altitude)
        elif isinstance(event, CmdStart):
            self.epoch = float(event.epoch)
            self.offboard_refusal = None
        if dst is Phase.HOLD:
            if src is not Phase.HOLD:
                self.hold_causes, self.hold_since, self.hold_deadline = set(), now, None
            if isinstance(event, _HOLD_CAUSES):
                cause = type(event).__name__
                self.hold_causes.add(cause)
                delay = self._land_after(cause)
                if delay is not None and (self.hold_deadline is None or now + delay < self.hold_deadline):
                    self.hold_deadline = now + delay
            elif type(event) in _RECOVERED_CAUSE:
                self.hold_causes.discard(_RECOVERED_CAUSE[type(event)])
        elif src is Phase.HOLD:
            self.hold_causes, self.hold_since, self.hold_deadline = set(), None, None
        if dst is not Phase.FORMATION and src is Phase.FORMATION:
            self.epoch = None

    def _land_after(self, cause: str) -> float | None:
        """How long a hold for ``cause`` lasts before HoldTimeout (None: no timer; MocapLost escalates
        through MocapLostLong instead)."""
        if cause == "MocapLost":
            return None
        if cause == "GroundLost" and self.ground_land_after is not None:
            return self.ground_land_after
        return self.hold_before_land
