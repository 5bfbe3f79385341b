"""The ground's commands (CMD, already checked by companion.intake) into state-machine events.

TAKEOFF notes the take-off height and the ground level; START is refused
when this agent's clock is off (its peers' estimates, or its own time sync),
and its slot assignment and way in are checked before the state machine
hears of it; SET_FORMATION is built and checked, and a bad one never
touches the running formation. Refusals are logged with the reason and
counted in the drop counters (HEALTH, the record).
"""

from __future__ import annotations

import logging
import math

from . import statemachine as S
from . import wire
from .controller import BadAssignment, FormationController

log = logging.getLogger("companion")

GROUND_Z_MAX = 1.5  # m: a ground level measured beyond this before take-off is not trusted
_SIMPLE = {wire.Command.LAND: S.CmdLand, wire.Command.HOLD: S.CmdHold, wire.Command.KILL: S.CmdKill}


def ground_level(pose) -> float:
    """The height measured on the ground before take-off (0 if unknown or implausible, beyond
    GROUND_Z_MAX): the geofence's and the hover height's z are relative to it."""
    z = float(pose.position[2]) if pose is not None else 0.0
    if not math.isfinite(z) or abs(z) > GROUND_Z_MAX:
        log.warning("ground level z = %.3f m before take-off is implausible: using 0", z)
        return 0.0
    return z


class Commands:
    def __init__(self, cfg, ctrl: FormationController, clock, clocks, time_quality, drops, post, event):
        self.cfg, self.ctrl, self.clock, self.clocks, self.time_quality = cfg, ctrl, clock, clocks, time_quality
        self.drops, self.post, self.event = drops, post, event

    def handle(self, msg: wire.Cmd, airborne: bool, pose) -> bool:
        """Act on one command; ``pose``: the latest mocap pose (the ground level at TAKEOFF). Returns True
        for a STATUS_REQUEST (the daemon then sends HEALTH at once)."""
        C, ctrl = wire.Command, self.ctrl
        if msg.command == C.TAKEOFF:
            ctrl.altitude = msg.arg if msg.arg > 0 else self.cfg.vehicle.takeoff_altitude
            if not airborne:
                ctrl.ground_z = ground_level(pose)
            self.post(S.CmdTakeoff(ctrl.altitude), "ground: takeoff")
        elif msg.command == C.START:
            self._start(msg)
        elif msg.command == C.SET_FORMATION:
            start = (self.clock.k_of(msg.epoch) if msg.epoch is not None
                     else self.clock.k_now() + int(round(1 / self.cfg.T)))
            try:
                ctrl.set_formation(msg.payload, start)
                self.event("set_formation", f"new formation from sample {start}")
            except ValueError as exc:  # a bad formation from the ground must not touch the running one
                self.event("set_formation_rejected", str(exc))
        elif msg.command == C.STATUS_REQUEST:
            return True
        elif msg.command in _SIMPLE:
            self.post(_SIMPLE[msg.command](), f"ground: {msg.command.name.lower()}")
        return False

    def _start(self, msg: wire.Cmd) -> None:
        skew = self.clocks.own_skew()
        if skew is not None:
            log.warning("START refused: this agent's clock is %+.3f s off the swarm's (median over its peers; "
                        "safety.clock_offset_max %.3f s): fix its time sync (chrony) first", skew,
                        self.cfg.safety.clock_offset_max)
            self.drops.record("clock_skew")
            return
        bad = self.time_quality.bad()
        if bad is not None:
            log.warning("START refused: this agent's time sync is bad: %s (safety.clock_sync_check)", bad)
            self.drops.record("clock_unsynced")
            return
        try:
            self.ctrl.prepare_start(msg.assignment, msg.hover_positions)
        except BadAssignment as exc:
            log.warning("START rejected: %s %s", msg.payload, exc)
            self.drops.record("bad_assignment")
            return
        except ValueError as exc:
            log.warning("START rejected: %s", exc)
            self.drops.record("bad_entry")
            return
        self.post(S.CmdStart(msg.epoch), f"ground: start at {msg.epoch:.3f}"
                  + (f", slot {self.ctrl.next_slot + 1} ({msg.payload})" if msg.assignment else ""))
