"""The swarm clock and the ticker."""

import asyncio
import time

import pytest

from companion.clock import SPIN, SwarmClock, Ticker
from tests.companion.virtual_time import VirtualClock


def test_k_is_the_floor_of_time_over_T():
    c = SwarmClock(T=0.05, epoch=100.0)
    assert c.k_of(100.0) == 0 and c.k_of(100.0499) == 0 and c.k_of(100.05) == 1 and c.k_of(99.99) == -1
    assert c.t_of(20) == 101.0


def test_ticks_land_on_the_grid_without_drift():
    # virtual time: every wake-up of the loop 1 ms past the spin window, as on a loaded machine, every time
    vt = VirtualClock(wake_late=SPIN + 0.001)
    c = SwarmClock(T=0.02, now=vt.time)

    async def go():
        t = Ticker(c)
        out = []
        for _ in range(25):
            k, late = await t.next()
            out.append((k, late, vt.time() - c.t_of(k)))
        return out, t.missed
    out, missed = vt.run(go())
    ks = [k for k, _, _ in out]
    assert ks == list(range(ks[0], ks[0] + 25))
    assert missed == 0
    # each tick is its grid time plus that one wake-up's lateness: the lateness never adds up from tick to tick
    for _, late, behind_grid in out:
        assert late == pytest.approx(0.001, abs=1e-9) and behind_grid == pytest.approx(0.001, abs=1e-9)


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
