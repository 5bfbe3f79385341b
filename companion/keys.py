"""Zenoh key expressions used by companion (see docs/keys.md).

    <prefix>/agent/<id>/state    STATE, published by agent <id> every tick
    <prefix>/agent/<id>/health   HEALTH, published by agent <id> at 1 Hz
    <prefix>/agent/<id>/time     queryable: TIMESYNC request -> response (clock offsets)
    <prefix>/mocap/<id>          MOCAP poses of rigid body / agent <id> (ground station or mocap bridge)
    <prefix>/cmd                 CMD from the ground station (target 0 = every agent)
    <prefix>/ground/health       the ground heartbeat: HEALTH with sender 0, 1 Hz, from every long-running
                                 ground process (ctl monitor, mocap-bridge, sim-harness swarm)
    <prefix>/sim/<id>/fault      simulator only: a fault to inject (mocap_off, pilot_takeover, ...)

<prefix> is ``transport.key_prefix`` or else the swarm name.
"""

from __future__ import annotations

import re

_ID = re.compile(r"^(?P<prefix>.+)/(?:agent|mocap)/(?P<id>[0-9]{1,5})(?:/(?P<leaf>state|health|time))?$")


def state(prefix: str, agent: int) -> str:
    return f"{prefix}/agent/{agent}/state"


def health(prefix: str, agent: int) -> str:
    return f"{prefix}/agent/{agent}/health"


def time(prefix: str, agent: int) -> str:
    return f"{prefix}/agent/{agent}/time"


def mocap(prefix: str, agent: int) -> str:
    return f"{prefix}/mocap/{agent}"


def cmd(prefix: str) -> str:
    return f"{prefix}/cmd"


def ground(prefix: str) -> str:
    """The ground heartbeat's key (HEALTH, sender 0): the daemons hold, then land, when it goes silent."""
    return f"{prefix}/ground/health"


def sim_fault(prefix: str, agent: int) -> str:
    return f"{prefix}/sim/{agent}/fault"


def all_states(prefix: str) -> str:
    return f"{prefix}/agent/*/state"


def all_health(prefix: str) -> str:
    return f"{prefix}/agent/*/health"


def agent_id(key: str) -> int | None:
    """The agent id a key carries (``.../agent/3/state`` -> 3), or None."""
    m = _ID.match(str(key))
    return int(m.group("id")) if m else None
