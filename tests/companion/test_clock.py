"""The swarm clock and the ticker."""

import asyncio
import time

from companion.clock import SwarmClock, Ticker


def test_k_is_the_floor_of_time_over_T():
    c = SwarmClock(T=0.05, epoch=100.0)
    assert c.k_of(100.0) == 0 and c.k_of(100.0499) == 0 and c.k_of(100.05) == 1 and c.k_of(99.99) == -1
    assert c.t_of(20) == 101.0


def test_ticks_land_on_the_grid_without_drift():
    c = SwarmClock(T=0.02)

    async def go():
        t = Ticker(c)
        out = [await t.next() for _ in range(25)]
        return out, t.missed
    out, missed = asyncio.run(go())
    ks = [k for k, _ in out]
    assert ks == list(range(ks[0], ks[0] + 25))
    assert missed == 0
    assert max(late for _, late in out) < 0.02


def test_a_late_loop_skips_the_passed_ticks_and_counts_them():
    c = SwarmClock(T=0.02)

    async def go():
        t = Ticker(c)
        k0, _ = await t.next()
        time.sleep(0.1)  # five ticks pass
        k1, late = await t.next()
        return k0, k1, t.missed
    k0, k1, missed = asyncio.run(go())
    assert k1 - k0 >= 5 and missed >= 4
