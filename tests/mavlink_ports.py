"""SITL instance numbers for stand-in tests (tests only): instance i is MAVLink UDP port 14540 + i.

Each pytest-xdist worker takes its own block of instance numbers, so files that bind these ports run in any
worker at once without meeting each other's stand-ins; within a block the numbers are handed out in turn,
so a test never gets the port a finished one has just let go. All are high numbers, away from a real SITL's
instances 0..n-1.
"""

from __future__ import annotations

import os
import socket

FIRST, LAST = 60, 253  # MAV_SYS_ID = i + 1 must stay <= 254


def _block() -> range:
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    count = max(1, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
    w = int(worker[2:]) if worker[2:].isdigit() else 0
    size = (LAST + 1 - FIRST) // count
    start = FIRST + (w % count) * size
    return range(start, start + size)


_next = 0


def _free(i: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("0.0.0.0", 14540 + i))
        return True
    except OSError:
        return False
    finally:
        s.close()


def free_instances(n: int = 1) -> list[int]:
    """``n`` consecutive instance numbers of this worker's block whose ports 14540 + i are free."""
    global _next
    block = _block()
    for _ in range(len(block)):
        start = block[0] + _next % len(block)
        _next += 1
        run = list(range(start, start + n))
        if run[-1] in block and all(_free(i) for i in run):
            _next += n - 1
            return run
    raise RuntimeError(f"no {n} consecutive free MAVLink ports 14540 + i for i in {block.start}..{block.stop - 1}")


def free_instance() -> int:
    return free_instances(1)[0]
