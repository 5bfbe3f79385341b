"""What waking up 20 times a second costs on this machine, before the daemon does any work.

    python benchmarks/bench_wakeup.py [--seconds 10] [--rate 20]

The floor under the daemon's CPU target (issue [5 of 5]: < 1.5 % of one core at 20 Hz). Each row runs
for --seconds and reports the CPU this process used (user + system, from time.process_time) as a share
of one core:

* ``time.sleep``: a plain thread sleeping one period at a time (one wake-up per period);
* ``asyncio.sleep``: an asyncio loop sleeping one period at a time (the loop's timer, one wake-up);
* ``Ticker``: companion.clock.Ticker, the daemon's own (the loop's timer to 2 ms before the tick, then
  time.sleep for the last 2 ms: two wake-ups, for sub-millisecond jitter);
* ``Ticker + watchdog``: the same with companion.actions.Watchdog's thread beside it, kicked each tick as
  in the daemon (it sleeps until the last kick would be its timeout, 0.2 s, old).

On a virtual machine each wake-up can cost far more than on bare metal (the hypervisor's timer and
scheduling exits are charged to the process): that is the number this measures.
"""

from __future__ import annotations

import argparse
import asyncio
import time

from companion.actions import Watchdog
from companion.clock import SwarmClock, Ticker


def _share(cpu0: float, wall0: float) -> float:
    return 100.0 * (time.process_time() - cpu0) / (time.perf_counter() - wall0)


def plain_sleep(seconds: float, period: float) -> float:
    c, w = time.process_time(), time.perf_counter()
    while time.perf_counter() - w < seconds:
        time.sleep(period)
    return _share(c, w)


def asyncio_sleep(seconds: float, period: float) -> float:
    async def main() -> float:
        c, w = time.process_time(), time.perf_counter()
        while time.perf_counter() - w < seconds:
            await asyncio.sleep(period)
        return _share(c, w)
    return asyncio.run(main())


class _Vehicle:
    def safe_setpoint_threadsafe(self) -> None:  # never called: the loop keeps kicking
        pass


def ticker(seconds: float, period: float, watchdog: bool = False) -> float:
    async def main() -> float:
        t = Ticker(SwarmClock(period, 0.0, time.time))
        wd = Watchdog(_Vehicle(), 0.2) if watchdog else None
        if wd is not None:
            wd.start()
        try:
            c, w = time.process_time(), time.perf_counter()
            while time.perf_counter() - w < seconds:
                await t.next()
                if wd is not None:
                    wd.kick(streaming=True)
            return _share(c, w)
        finally:
            if wd is not None:
                wd.stop()
    return asyncio.run(main())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=20.0, help="wake-ups a second (the daemon's 1/T)")
    args = ap.parse_args(argv)
    period = 1.0 / args.rate
    rows = [("time.sleep", plain_sleep(args.seconds, period)),
            ("asyncio.sleep", asyncio_sleep(args.seconds, period)),
            ("Ticker", ticker(args.seconds, period)),
            ("Ticker + watchdog", ticker(args.seconds, period, watchdog=True))]
    print(f"{args.rate:g} Hz for {args.seconds:g} s each: CPU as % of one core")
    for name, share in rows:
        print(f"  {name:<18} {share:5.2f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
