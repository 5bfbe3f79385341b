"""Network input: what reaches a daemon from the swarm, checked before anything acts on it.

Every message is rate limited per sender before it costs a decode, decoded
with ``wire.safe_decode_detail`` (never raises), and, for commands, checked
for the ground's signature (``security.enabled``) and sender. What is
dropped is counted per reason (``wire.DropCounter``, in HEALTH and the
record) and logged once per reason, then summed up once a second
(``logsetup.DropLog``): a flood costs neither the loop nor the log.
"""

from __future__ import annotations

import logging

from . import keys, security, wire
from .logsetup import DropLog
from .neighbours import NeighbourTable
from .ratelimit import for_period as input_rate_limiter

log = logging.getLogger("companion")

GROUND_ID = 0  # the ground station's sender id
DROP_LOG_S = 1.0  # s: dropped input is logged once per reason, then summed up once per kind, in this time
_REFUSED = {  # security.CommandVerifier's reasons, for the log
    "unsigned": "not signed",
    "bad_signature": "the signature is not the ground's",
    "replayed": "an old command replayed (its counter is not above the last obeyed)",
    "stale": "its signature time is too far from this agent's clock",
}


_CMD_TARGET_AT = wire.HEADER.size + 1  # CMD: command u8, then target u16 (docs/wire_format.md)


def _for_someone_else(payload: bytes, agent_id: int) -> bool:
    """A CMD frame (signed or not: the trailer follows the frame) whose target is another agent. Read from the
    bytes before anything else: at N = 32 a ground retrying START for one agent had every other daemon verify
    each copy's signature and spend its command rate bucket on it."""
    if len(payload) < _CMD_TARGET_AT + 2 or payload[:2] != wire.MAGIC or payload[3] != wire.Kind.CMD:
        return False
    target = int.from_bytes(payload[_CMD_TARGET_AT:_CMD_TARGET_AT + 2], "little")
    return target not in (0, agent_id)


class NetworkInput:
    """Agent ``agent_id``'s gate for STATE, the ground heartbeat and CMD."""

    def __init__(self, n: int, agent_id: int, T: float, neighbours: NeighbourTable, k_of, event,
                 verifier: security.CommandVerifier | None = None, command_max_age: float = 2.0):
        self.n, self.id, self.neighbours, self.k_of, self.event = n, agent_id, neighbours, k_of, event
        self.verifier, self.command_max_age = verifier, command_max_age
        self.drops = wire.DropCounter()
        # per sender (STATE) / claimed ground or not (CMD): 3/T samples a second, a burst of 0.5 s, before decoding
        self.limit = input_rate_limiter(T)
        self.drop_log = DropLog(DROP_LOG_S)
        self.ground_heard: float | None = None  # receive time of the last ground heartbeat (None: never)
        self.decoded = 0  # STATE messages decoded (the cost that transport.subscribe: neighbours bounds)
        self.not_for_us = 0  # CMD frames addressed to another agent, ignored unread

    def state(self, key: str, payload: bytes, recv_time: float) -> bool:
        """A neighbour's STATE into the table; True when it was taken."""
        sender = keys.agent_id(key)
        if sender == self.id:  # our own STATE, back from a wildcard subscription: not worth a decode
            return False
        # one bucket per agent of the swarm, one for every other key: a flood is cut before it costs a decode
        if not self.limit.allow(("state", sender if sender is not None and 1 <= sender <= self.n else None),
                                recv_time):
            self._state_dropped("rate_limited", recv_time, f"from {key}")
            return False
        msg, reason, detail = wire.safe_decode_detail(wire.Kind.STATE, payload, expected_id=sender, now=recv_time,
                                                      drops=self.drops)
        self.decoded += 1
        if msg is None:
            self.drop_log.drop(log, "STATE", reason, recv_time, "STATE dropped: %s (%s)", detail, key)
            return False
        if not 1 <= msg.sender <= self.n:
            self._state_dropped("unknown_agent", recv_time, f"agent {msg.sender}")
            return False
        link = self.neighbours.links.get(msg.sender)
        switches = 0 if link is None else link.track_switches
        why = self.neighbours.accept(msg, recv_time, self.k_of(recv_time))
        if why is None and self.neighbours.links[msg.sender].track_switches > switches:
            self.event("neighbour_new_track", f"agent {msg.sender}: {self.neighbours.recover_after} consistent "
                                              "states in a row implausible against its last: they are its track now")
        if why is None:
            return True
        if why != "own":
            detail = f"agent {msg.sender}, k={msg.k}"
            jump = self.neighbours.links[msg.sender].last_jump if why == "implausible_jump" else None
            if jump is not None:
                detail += f": {jump[0]:.2f} m from its last state in {jump[1]:.3f} s (at most {jump[2]:.2f} m)"
            self._state_dropped(why, recv_time, detail)
        return False

    def _state_dropped(self, reason: str, now: float, detail: str) -> None:
        self.drops.record(reason)
        self.drop_log.drop(log, "STATE", reason, now, "STATE dropped: %s: %s", reason, detail)

    def ground(self, key: str, payload: bytes, recv_time: float) -> None:
        """The ground heartbeat (HEALTH from sender 0, docs/keys.md): only its arrival time matters."""
        if not self.limit.allow(("ground",), recv_time):  # a flood of them costs no decode
            self.drops.record("rate_limited")
            return
        msg, _ = wire.safe_decode(wire.Kind.HEALTH, payload, expected_id=GROUND_ID, now=recv_time, drops=self.drops)
        if msg is not None:
            self.ground_heard = recv_time

    def command(self, payload: bytes, recv_time: float) -> wire.Cmd | None:
        """The ground's command addressed to this agent, or None (dropped, counted, logged)."""
        # before the signature check and the decode: one bucket for what claims to be the ground, one for the rest
        # (only someone who could forge any command can use up the ground's)
        ground = (len(payload) >= wire.HEADER.size and payload[:2] == wire.MAGIC
                  and int.from_bytes(payload[4:6], "little") == GROUND_ID)
        if _for_someone_else(payload, self.id):
            self.not_for_us += 1  # ignoring it is what a verified copy would come to: no bucket, no signature check
            return None
        if not self.limit.allow(("cmd", ground), recv_time):
            self.drops.record("rate_limited")
            self.drop_log.drop(log, "CMD", "rate_limited", recv_time, "command dropped: rate_limited: more than "
                               "%.0f a second%s", self.limit.rate, " claiming the ground" if ground else "")
            return None
        if self.verifier is not None:
            body, why = self.verifier.verify(payload, recv_time)
            if body is None:
                if why != "repeat":  # the ground sends each command a few times: the repeats are not news
                    self.drops.record(f"cmd_{why}")
                    self.drop_log.drop(log, "CMD", f"cmd_{why}", recv_time, "command refused: %s (only commands "
                                       "signed by the ground's key, newer than the last, within %.1f s are obeyed)",
                                       _REFUSED[why], self.command_max_age)
                return None
            payload = body
        # say what was wrong, e.g. a START whose assign= is not a permutation
        msg, reason, detail = wire.safe_decode_detail(wire.Kind.CMD, payload, now=recv_time, drops=self.drops)
        if msg is None:  # a flood of them costs a line per reason and a summary per DROP_LOG_S; the counters keep each
            self.drop_log.drop(log, "CMD", reason, recv_time, "command dropped: %s", detail)
            return None
        if msg.sender != GROUND_ID:
            self.drops.record("cmd_not_from_ground")
            self.drop_log.drop(log, "CMD", "cmd_not_from_ground", recv_time,
                               "command from sender %d ignored: only the ground station (id 0) commands", msg.sender)
            return None
        return msg if msg.addressed_to(self.id) else None
