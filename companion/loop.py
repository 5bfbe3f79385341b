"""The daemon's loop: one tick per sample of the swarm clock, whatever a tick or the scheduler does.

``TickLoop.run`` calls ``tick(k, late)`` at t_k = epoch + k T (late: how far
past t_k it woke). An exception in a tick, or in the scheduler itself, is
logged with its traceback (to the journal, never to a user's terminal) and
handed to ``on_error``, which makes the state machine land; the loop ticks
on (on a plain sleep of T while the scheduler fails). It pings systemd's
watchdog (companion.sdnotify) at WatchdogSec/2, and at least once a second.
"""

from __future__ import annotations

import asyncio
import logging
import time

from .clock import SwarmClock, Ticker

log = logging.getLogger("companion")


class TickLoop:
    def __init__(self, clock: SwarmClock, now, notifier=None, sleep=time.sleep):
        self.clock, self.now, self.notifier, self.sleep = clock, now, notifier, sleep
        self.missed = 0
        self._ping_period = 1.0
        self._last_ping = 0.0

    def ready(self, what: str) -> None:
        if self.notifier is not None:
            self.notifier.ready(what)
            # WatchdogSec/2 as systemd recommends; 1 s when the unit sets no watchdog
            self._ping_period = min(self.notifier.watchdog_interval() or 1.0, 1.0)

    async def run(self, tick, on_error, after, stop) -> None:
        """Until ``stop()``: ``await tick(k, late)``, then ``after()``; ``on_error(exc, detail)`` on a failure."""
        ticker = Ticker(self.clock, self.sleep)
        failed = False
        while not stop():
            try:
                k, late = await ticker.next()
                failed = False
            except Exception as exc:  # the scheduler too: log, land, and tick on a plain sleep of T
                if not failed:
                    log.exception("tick scheduling failed after tick %d", ticker.k)
                failed = True
                on_error(exc, "tick scheduling failed")
                await asyncio.sleep(self.clock.T)
                k, late = ticker.k + 1, 0.0  # the lateness is unknown
                ticker.k = k
            self.missed = ticker.missed
            try:
                await tick(k, late)
            except Exception as exc:  # never crash in the air: log, land
                log.exception("tick %d failed", k)
                on_error(exc, "tick failed")
            after()
            if self.notifier is not None and self.now() - self._last_ping >= self._ping_period:
                self._last_ping = self.now()
                self.notifier.watchdog()
