"""Virtual time for asyncio tests (tests only): an event loop whose clock moves only when the loop would wait.

Every ``asyncio.sleep``, ``call_later``, ``wait_for`` and ``asyncio.wait(timeout=...)`` in the loop then takes
no real time and lands exactly where it was scheduled, however loaded the machine is::

    vt = VirtualClock()
    sync = ClockSync(transport, prefix, 2, clock=vt.time)   # code that takes a clock gets the same time
    vt.run(main())

``wake_late`` makes every wait of the loop end that much past its deadline, as a loaded machine's wake-ups do,
so a test can show that lateness does not add up. Only waits of the loop move the clock: a blocking
``time.sleep`` or real I/O takes real time and leaves the virtual clock where it is.
"""

from __future__ import annotations

import asyncio
import selectors


class VirtualClock:
    """The virtual clock: ``time()`` (and ``monotonic()``, the same) in seconds, starting at ``start``."""

    def __init__(self, start: float = 1000.0, *, wake_late: float = 0.0) -> None:
        # a small start keeps float steps exact enough for asyncio's 1 ns clock resolution
        self.now = float(start)
        self.wake_late = float(wake_late)

    def time(self) -> float:
        return self.now

    monotonic = time

    def sleep(self, seconds: float) -> None:
        """A blocking sleep on this clock (the Ticker's last 2 ms): the clock moves, no real time passes."""
        self.now += max(0.0, float(seconds))

    def new_loop(self) -> asyncio.AbstractEventLoop:
        return _VirtualLoop(self)

    def run(self, coro):
        """``asyncio.run(coro)`` on a loop of this clock."""
        with asyncio.Runner(loop_factory=self.new_loop) as runner:
            return runner.run(coro)


class _Selector(selectors.DefaultSelector):
    def __init__(self, clock: VirtualClock) -> None:
        super().__init__()
        self._clock = clock

    def select(self, timeout=None):
        if timeout is None:  # nothing scheduled: only another thread (call_soon_threadsafe) can wake the loop
            return super().select(None)
        ready = super().select(0)
        if not ready and timeout > 0:  # the loop would sleep until its next timer: be there at once
            self._clock.now += timeout + self._clock.wake_late
        return ready


class _VirtualLoop(asyncio.SelectorEventLoop):
    def __init__(self, clock: VirtualClock) -> None:
        self.vclock = clock  # code in the loop finds its clock here (daemon_harness.Fleet)
        super().__init__(selector=_Selector(clock))

    def time(self) -> float:
        return self.vclock.now
