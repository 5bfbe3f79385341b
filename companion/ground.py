"""The ground heartbeat: a HEALTH with sender 0 on ``<prefix>/ground/health`` (docs/keys.md).

Every long-running ground process publishes it once a second: ``companion ctl
monitor``, ``companion mocap-bridge`` and the ground of ``sim-harness swarm``.
A daemon that has heard it at least once holds when it has been silent for
``safety.ground_timeout`` in the air, and lands ``safety.ground_land_after``
later unless it comes back (docs/daemon.md). A daemon that never heard it
never misses it, so a bench test without a ground station is not grounded.

The short-lived tools (``ctl status``, ``start``, ``takeoff``, ...) do not
publish it: one that came and went would arm the daemons' check and then
look like a lost ground a few seconds later.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import AsyncIterator, Callable

from . import keys, wire

log = logging.getLogger("companion.ground")

PERIOD = 1.0  # s between heartbeats
SENDER = 0  # the ground station's sender id


def heartbeat_message(seq: int, now: float) -> bytes:
    """One heartbeat: a HEALTH from sender 0 with nothing in it but its time."""
    return wire.Health(sender=SENDER, seq=seq, send_time=now, mode=wire.FlightMode.UNKNOWN).encode()


class GroundHeartbeat:
    """Publishes the heartbeat on ``transport`` (already started): :meth:`beat` now, :meth:`tick` when due,
    :meth:`run` forever in an asyncio task."""

    def __init__(self, transport, prefix: str, period: float = PERIOD, clock: Callable[[], float] = time.time):
        self.transport, self.key, self.period, self.clock = transport, keys.ground(prefix), period, clock
        self.seq = 0
        self.last = -float("inf")
        self._lock = threading.Lock()  # tick() may be called from several threads (the mocap bridge's)

    def beat(self) -> None:
        with self._lock:
            now = self.clock()
            self.transport.publish(self.key, heartbeat_message(self.seq, now))
            self.seq = (self.seq + 1) & 0xFFFFFFFF
            self.last = now

    def tick(self) -> bool:
        """Publish if a period has passed since the last one; True if it did. Thread-safe."""
        if self.clock() - self.last >= self.period:
            self.beat()
            return True
        return False

    async def run(self) -> None:
        while True:
            self.beat()
            await asyncio.sleep(self.period)


@contextlib.asynccontextmanager
async def heartbeat(transport, prefix: str, enabled: bool = True, period: float = PERIOD) -> AsyncIterator[None]:
    """``async with heartbeat(tr, prefix):`` publishes the heartbeat for as long as the block runs."""
    if not enabled:
        yield
        return
    task = asyncio.ensure_future(GroundHeartbeat(transport, prefix, period).run())
    try:
        yield
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


class HeartbeatThread(threading.Thread):
    """The heartbeat from a thread with its own transport, for a ground process that does not run one
    asyncio loop for its whole life (the ``sim-harness swarm`` ground). ``stop()`` ends it and closes
    the transport; a transport that cannot open is kept in ``error``."""

    def __init__(self, transport, prefix: str, period: float = PERIOD):
        super().__init__(name="ground-heartbeat", daemon=True)
        self.transport, self.prefix, self.period = transport, prefix, period
        self.error: BaseException | None = None
        self.ready = threading.Event()
        self._halt = threading.Event()

    def run(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        try:
            await self.transport.start()
        except Exception as exc:  # noqa: BLE001 - reported through .error
            self.error = exc
            log.error("ground heartbeat: cannot open the transport: %s", exc)
            self.ready.set()
            await self.transport.close()
            return
        self.ready.set()
        hb = GroundHeartbeat(self.transport, self.prefix, self.period)
        try:
            hb.beat()
            while not self._halt.wait(self.period):  # nothing else runs in this loop
                hb.beat()
        finally:
            await self.transport.close()

    def stop(self, timeout: float = 10.0) -> None:
        self._halt.set()
        if self.is_alive():
            self.join(timeout)
