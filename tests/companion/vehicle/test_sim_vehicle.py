"""companion.vehicle.sim: the sim vehicle flies the emulated PX4 autopilot (companion.models.autopilot), on
the virtual clock of tests/companion/virtual_time.py."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from companion.vehicle.base import AutopilotMode
from companion.vehicle.sim import SimVehicle
from tests.companion.virtual_time import VirtualClock


def _fly(script, **kw):
    """Run ``script(vehicle, clock)`` against a connected ideal sim vehicle on virtual time."""
    vc = VirtualClock()

    async def main():
        loop = asyncio.get_running_loop()
        v = SimVehicle(plant=kw.pop("plant", "ideal"), T=0.05, dt=0.01, clock=loop.vclock.time, **kw)
        await v.connect(1.0)
        try:
            return await script(v, loop.vclock.time)
        finally:
            await v.close()

    return vc.run(asyncio.wait_for(main(), 600))


async def _until(cond, timeout: float, clock) -> float:
    t0 = clock()
    while not cond():
        assert clock() - t0 < timeout, "timed out"
        await asyncio.sleep(0.01)
    return clock() - t0


async def _climb_rate(v, clock) -> float:
    """The vertical speed 2 s into a take-off to 5 m."""
    await v.arm()
    await v.takeoff(5.0)
    await asyncio.sleep(2.0)
    return v.state().velocity[2]


async def _airborne(v, height: float) -> None:
    """Armed, taken off to ``height`` and settled there (5 s)."""
    await v.arm()
    await v.takeoff(height)
    await asyncio.sleep(5.0)


def test_the_sim_vehicle_climbs_at_px4s_takeoff_speed():
    assert _fly(_climb_rate) == pytest.approx(1.5, abs=0.02)  # MPC_TKO_SPEED


def test_the_sim_vehicle_reports_hold_within_nav_mc_alt_rad_and_climbs_on_to_the_height():
    async def script(v, clock):
        await v.arm()
        await v.takeoff(2.0)
        await _until(lambda: v.state().mode == AutopilotMode.HOLD, 10, clock)
        z_hold = v.state().position[2]
        await asyncio.sleep(8.0)
        return z_hold, v.state().position[2]

    z_hold, z_end = _fly(script)
    assert 1.2 <= z_hold < 1.35  # 2.0 - 0.8 (NAV_MC_ALT_RAD), plus one step of the climb
    assert z_end == pytest.approx(2.0, abs=0.02)


def test_the_sim_vehicle_lands_and_disarms_com_disarm_land_after_touchdown():
    async def script(v, clock):
        await _airborne(v, 1.0)
        await v.land()
        await _until(lambda: v.state().position[2] < 0.001, 10, clock)
        touchdown = clock()
        await _until(lambda: not v.state().armed, 10, clock)
        return clock() - touchdown, v.state()

    after, st = _fly(script)
    assert after == pytest.approx(3.0, abs=0.1)  # LNDMC_TRIG_TIME 1 s, then COM_DISARM_LAND 2 s
    assert not st.in_air and st.mode == AutopilotMode.HOLD


def test_the_sim_vehicle_disarms_itself_when_armed_too_long_on_the_ground():
    async def script(v, clock):
        await v.arm()
        return await _until(lambda: not v.state().armed, 20, clock)

    assert _fly(script) == pytest.approx(10.0, abs=0.05)  # COM_DISARM_PRFLT


def test_the_sim_vehicle_takes_autopilot_parameters():
    assert _fly(_climb_rate, autopilot={"MPC_TKO_SPEED": 0.8}) == pytest.approx(0.8, abs=0.02)


def test_the_sim_vehicle_refuses_an_unknown_autopilot_parameter_by_name():
    with pytest.raises(ValueError, match="MPC_TKO_SPEEED"):
        SimVehicle(plant="ideal", autopilot={"MPC_TKO_SPEEED": 1.0})


def test_a_killed_sim_vehicle_falls_to_the_ground_and_stays_disarmed():
    async def script(v, clock):
        await _airborne(v, 2.0)
        await v.kill()
        await asyncio.sleep(1.0)
        return v.state()

    st = _fly(script)
    assert st.position[2] == 0.0 and not st.armed and not st.in_air


def test_hover_at_puts_the_vehicle_armed_in_the_air_in_hold():
    async def script(v, clock):
        v.hover_at(np.array([1.0, 2.0, 1.5]))
        await asyncio.sleep(2.0)
        return v.state()

    st = _fly(script)
    assert st.armed and st.in_air and st.mode == AutopilotMode.HOLD
    assert st.position == pytest.approx([1.0, 2.0, 1.5], abs=1e-6)
