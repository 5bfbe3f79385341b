"""The swarm clock and the tick scheduler.

Every agent ticks on the same grid: sample k starts at t_k = epoch + k T on
the swarm clock (UNIX time, kept in step by NTP/chrony on every computer;
``companion.timesync`` measures what is left). k = floor((t - epoch) / T), so
ticks never drift. The formation itself starts at a common sample k0 set by
the ground's START command; the formation's own sample index is kappa = k - k0.
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass, field
from typing import Callable

SPIN = 0.002  # the last 2 ms before a tick are slept with time.sleep (µs precision), not the event loop (ms)


@dataclass
class SwarmClock:
    T: float
    epoch: float = 0.0
    now: Callable[[], float] = field(default=time.time)

    def k_of(self, t: float) -> int:
        return math.floor((t - self.epoch) / self.T + 1e-9)

    def t_of(self, k: int) -> float:
        return self.epoch + k * self.T

    def k_now(self) -> int:
        return self.k_of(self.now())


class Ticker:
    """Sleeps until each tick of a SwarmClock; reports lateness and missed ticks."""

    def __init__(self, clock: SwarmClock, sleep: Callable[[float], None] = time.sleep):
        """sleep: the blocking sleep of the last SPIN before a tick (a virtual clock's own, in tests)."""
        self.clock = clock
        self.sleep = sleep
        self.k = clock.k_now()
        self.missed = 0

    async def next(self) -> tuple[int, float]:
        """Wait for the next tick; return (k, wake lateness in s). Ticks that
        have already passed are counted in ``missed`` and skipped."""
        k = self.k + 1
        now = self.clock.now()
        current = self.clock.k_of(now)
        if current >= k:  # we are late: skip to the tick in progress
            self.missed += current - k
            k = current
            self.k = k
            return k, now - self.clock.t_of(k)
        target = self.clock.t_of(k)
        delay = target - now
        if delay > SPIN:
            await asyncio.sleep(delay - SPIN)
        remaining = target - self.clock.now()
        if remaining > 0:
            self.sleep(remaining)
        self.k = k
        return k, self.clock.now() - target
