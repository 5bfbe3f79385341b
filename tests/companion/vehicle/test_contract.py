"""The Vehicle contract: every method the daemon calls is on the ABC, abstract or with a documented default."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from companion.models.multirotor import MultirotorParams
from companion.vehicle.base import AutopilotMode, Vehicle, VehicleState
from companion.vehicle.mavsdk_driver import MavsdkVehicle
from companion.vehicle.sim import SimVehicle

ABSTRACT = {"connect", "close", "state", "arm", "takeoff", "set_setpoint", "start_offboard", "stop_offboard",
            "hold", "land", "kill", "safe_setpoint_threadsafe"}


class Minimal(Vehicle):
    """Only the abstract methods: a driver with none of the optional capabilities."""

    async def connect(self, timeout): ...
    async def close(self): ...
    def state(self): return VehicleState()
    async def arm(self): ...
    async def takeoff(self, altitude): ...
    def set_setpoint(self, velocity, acceleration, yaw_deg): ...
    async def start_offboard(self): ...
    async def stop_offboard(self): ...
    async def hold(self): ...
    async def land(self): ...
    async def kill(self): ...
    def safe_setpoint_threadsafe(self): ...


def test_every_driver_must_send_the_watchdogs_safe_setpoint():
    assert Vehicle.__abstractmethods__ == ABSTRACT
    body = {name: getattr(Minimal, name) for name in ABSTRACT - {"safe_setpoint_threadsafe"}}
    with pytest.raises(TypeError, match="safe_setpoint_threadsafe"):
        type("NoWatchdog", (Vehicle,), body)()


def test_both_drivers_implement_the_whole_contract():
    assert not SimVehicle.__abstractmethods__ and not MavsdkVehicle.__abstractmethods__
    assert MavsdkVehicle.preflight is not Vehicle.preflight and MavsdkVehicle.forward_mocap is not Vehicle.forward_mocap
    assert SimVehicle.measure is not Vehicle.measure and SimVehicle.simulates_mocap
    assert not MavsdkVehicle.simulates_mocap


def test_a_driver_without_optional_capabilities_has_the_documented_defaults():
    v = Minimal()
    assert asyncio.run(v.preflight()) == []
    assert v.forward_mocap(object()) is False
    assert not v.simulates_mocap and v.measure_latency == 0.0
    with pytest.raises(NotImplementedError, match="no simulated motion capture"):
        v.measure()
    assert dict(v.faults) == {}


def test_the_sim_vehicle_injects_its_faults_by_name():
    v = SimVehicle(plant="ideal")
    assert set(v.faults) == {"pilot_takeover", "link_loss", "link_restore"}

    async def go():
        await v.connect(1.0)
        try:
            v.faults["link_loss"]()
            assert not v.state().connected
            v.faults["link_restore"]()
            assert v.state().connected
            v.faults["pilot_takeover"]()
            assert v.state().mode is AutopilotMode.MANUAL
        finally:
            await v.close()
    asyncio.run(go())


def test_the_sim_vehicle_states_its_mocap_latency():
    assert SimVehicle(plant="ideal").measure_latency == 0.0
    assert SimVehicle(plant="realistic", params=MultirotorParams(mocap_latency=0.012)).measure_latency == 0.012
    t, p, v = SimVehicle(plant="ideal", home=(1.0, 2.0, 0.0)).measure()
    assert np.allclose(p, [1.0, 2.0, 0.0]) and np.allclose(v, 0.0)


def test_the_sim_vehicle_has_no_preflight_checks_and_nothing_to_forward_mocap_to():
    v = SimVehicle(plant="ideal")
    assert asyncio.run(v.preflight()) == [] and v.forward_mocap(object()) is False
