"""companion.vehicle.sim: the plant steps on a timer of the loop (no task of its own), and stops at close."""

from __future__ import annotations

import asyncio

from companion.vehicle.sim import SimVehicle


def test_the_plant_steps_on_a_loop_timer_and_stops_at_close():
    async def main():
        v = SimVehicle(plant="ideal", T=0.05, dt=0.01)
        steps = []
        step = v._step
        v._step = lambda: (steps.append(1), step())[1]
        before = asyncio.all_tasks()
        await v.connect(1.0)
        assert asyncio.all_tasks() == before  # a timer, not a task that sleeps
        while len(steps) < 3:
            await asyncio.sleep(0.01)
        await v.close()
        n = len(steps)
        await asyncio.sleep(0.05)
        assert len(steps) == n
        await v.connect(1.0)  # connects again: steps again
        while len(steps) == n:
            await asyncio.sleep(0.01)
        await v.close()

    asyncio.run(asyncio.wait_for(main(), 10))
