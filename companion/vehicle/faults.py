"""Simulated faults on request: ``<prefix>/sim/<id>/fault`` (tests, ``sim-harness faults``; docs/daemon.md).

Only a simulated vehicle or mocap offers faults (their ``faults`` maps), so a
real drone never subscribes to the key. ``stall`` blocks the thread that
delivers the request, the daemon's loop: its watchdog must act.
"""

from __future__ import annotations

import logging
import time

from .. import keys

log = logging.getLogger("companion")

STALL_S = 1.0


def attach(transport, prefix: str, agent_id: int, vehicle, mocap, event) -> bool:
    """Subscribe to this agent's fault key when its vehicle or mocap simulates any; ``event(kind, detail)``
    records each fault injected. Returns whether it subscribed."""
    if not (vehicle.faults or mocap.faults):
        return False
    hooks = {**mocap.faults, **vehicle.faults, "stall": lambda: time.sleep(STALL_S)}

    def on_fault(key: str, payload: bytes, recv_time: float) -> None:
        fault = payload.decode("utf-8", "replace").strip()
        hook = hooks.get(fault)
        if hook is None:
            log.warning("unknown sim fault %r", fault)
            return
        event("sim_fault", fault)
        hook()

    transport.subscribe(keys.sim_fault(prefix, agent_id), on_fault)
    return True
