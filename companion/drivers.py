"""The one place a daemon's drivers are chosen: transport, vehicle and mocap, each by name from a registry.

As cflib picks a link driver by URI, a config names its drivers
(``vehicle.driver`` / an agent's own ``vehicle.driver``, ``mocap.driver``)
and this module builds them. A driver module is imported only when it is
chosen, so a drone that flies ``mavsdk`` never loads the sim vehicle, and
the other way round. Every vehicle is checked once, here, against the
``Vehicle`` contract (companion.vehicle.base): the daemon then calls only
what the contract declares.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from . import security
from .config import SwarmConfig
from .vehicle.base import Vehicle


def agent_config(cfg: SwarmConfig, agent_id: int):
    return next(a for a in cfg.agents if a.id == agent_id)


def _sim_vehicle(cfg: SwarmConfig, agent_id: int, home: np.ndarray, clock) -> Vehicle:
    from .vehicle.sim import SimVehicle

    # the ideal plant is exact under a zero-order hold, so it needs no finer step than T
    dt = cfg.T if cfg.vehicle.plant == "ideal" else 0.01
    return SimVehicle(plant=cfg.vehicle.plant, params=cfg.sim.realistic, T=cfg.T, dt=dt, home=home,
                      seed=cfg.sim.seed + agent_id, clock=clock)


def _mavsdk_vehicle(cfg: SwarmConfig, agent_id: int, home: np.ndarray, clock) -> Vehicle:
    from .vehicle.mavsdk_driver import MavsdkVehicle

    return MavsdkVehicle(cfg.vehicle, agent_id, connection=agent_config(cfg, agent_id).vehicle.connection)


#: vehicle.driver -> factory(cfg, agent id, home ENU position, swarm clock)
VEHICLES: dict[str, Callable[[SwarmConfig, int, np.ndarray, Callable[[], float]], Vehicle]] = {
    "sim": _sim_vehicle,
    "mavsdk": _mavsdk_vehicle,
}


def make_vehicle(cfg: SwarmConfig, agent_id: int, home: np.ndarray, clock: Callable[[], float] = time.time) -> Vehicle:
    """clock: the swarm clock (``time.time``; the daemon's own, which tests may make virtual)."""
    name = agent_config(cfg, agent_id).vehicle.driver or cfg.vehicle.driver
    return check_vehicle(VEHICLES[name](cfg, agent_id, home, clock))


def check_vehicle(vehicle) -> Vehicle:
    """The daemon flies only what implements the whole ``Vehicle`` contract (TypeError naming what is missing)."""
    if not isinstance(vehicle, Vehicle):
        missing = [m for m in sorted(Vehicle.__abstractmethods__) if not callable(getattr(vehicle, m, None))]
        raise TypeError(f"{type(vehicle).__name__} is not a companion Vehicle"
                        + (f": it lacks {', '.join(missing)}" if missing else ""))
    return vehicle


def make_mocap(cfg: SwarmConfig, agent_id: int, vehicle: Vehicle, transport, drops, clock, on_pose):
    """mocap.driver ``sim`` (the sim vehicle's simulated cameras; with a simulated PX4, its estimate),
    ``vehicle`` (the autopilot's own estimate) or ``zenoh`` (MOCAP from the ground's bridge; each pose goes
    to ``on_pose`` at the mocap rate)."""
    from .mocap.sources import SimMocap, VehicleMocap, ZenohMocap

    name = cfg.mocap.driver
    if name == "sim" and vehicle.simulates_mocap:
        return SimMocap(vehicle, clock=clock, latency=vehicle.measure_latency)
    if name in ("sim", "vehicle"):  # sim with a simulated PX4 (SITL, stand-in): its estimate
        return VehicleMocap(vehicle, agent_config(cfg, agent_id).vehicle.origin, clock=clock)
    prefix = cfg.transport.key_prefix or cfg.swarm
    return ZenohMocap(transport, prefix, agent_id, drops, clock=clock, on_pose=on_pose)


def make_transport(cfg: SwarmConfig, agent_id: int, clock):
    """Zenoh as drone ``agent_id`` (with security.enabled: its certificate; docs/security.md)."""
    from .transport.zenoh_transport import for_swarm

    return for_swarm(cfg, security.drone(agent_id), clock=clock)
