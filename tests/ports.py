"""Ports for tests (tests only): each pytest-xdist worker takes its own blocks, so workers never meet.

- ``free_port()``: a TCP (or UDP) port for a listener (a zenoh router or peer, a bridge). The ports are
  below the kernel's ephemeral range (32768 and up on Linux), so no outgoing connection of another test,
  whose local port the kernel picks there, can take one between the pick and the bind.
- ``free_instances(n)``: SITL instance numbers i, MAVLink UDP port 14540 + i, for stand-in tests. All are
  high numbers, away from a real SITL's instances 0..n-1.

Within a block the numbers are handed out in turn, so a test never gets one a finished test has just let go.
"""

from __future__ import annotations

import os
import socket

FIRST, LAST = 60, 253  # SITL instances: MAV_SYS_ID = i + 1 must stay <= 254
PORTS_FIRST, PORTS_LAST = 20000, 32767  # listeners: below the ephemeral range


def _block(first: int, last: int) -> range:
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    count = max(1, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
    w = int(worker[2:]) if worker[2:].isdigit() else 0
    size = (last + 1 - first) // count
    start = first + (w % count) * size
    return range(start, start + size)


def _bindable(port: int, kind: int, host: str = "0.0.0.0") -> bool:
    s = socket.socket(socket.AF_INET, kind)
    try:
        s.bind((host, port))
        return True
    except OSError:
        return False
    finally:
        s.close()


_next = {"instances": 0, "ports": 0}


def free_instances(n: int = 1) -> list[int]:
    """``n`` consecutive instance numbers of this worker's block whose ports 14540 + i are free."""
    block = _block(FIRST, LAST)
    for _ in range(len(block)):
        start = block[0] + _next["instances"] % len(block)
        _next["instances"] += 1
        run = list(range(start, start + n))
        if run[-1] in block and all(_bindable(14540 + i, socket.SOCK_DGRAM) for i in run):
            _next["instances"] += n - 1
            return run
    raise RuntimeError(f"no {n} consecutive free MAVLink ports 14540 + i for i in {block.start}..{block.stop - 1}")


def free_instance() -> int:
    return free_instances(1)[0]


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port of this worker's block that nothing on 127.0.0.1 holds (TCP, or ``socket.SOCK_DGRAM``)."""
    block = _block(PORTS_FIRST, PORTS_LAST)
    for _ in range(len(block)):
        port = block[0] + _next["ports"] % len(block)
        _next["ports"] += 1
        if _bindable(port, kind, "127.0.0.1") and _bindable(port, kind):
            return port
    raise RuntimeError(f"no free port in {block.start}..{block.stop - 1}")
