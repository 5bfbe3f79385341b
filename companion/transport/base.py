"""The transport interface: one small class per link, as every driver sees it.

A transport moves opaque byte payloads under key expressions. Handlers run
in the asyncio loop's thread (the driver bridges from its own threads with
``loop.call_soon_threadsafe``; ``subscribe_direct`` is the one exception),
receive ``(key, payload, receive_time)`` with
receive_time on the swarm clock (``time.time()``), and must not block.
``close()`` undeclares everything and must always be called (a zenoh
subscriber with a Python callback left declared hangs the process at exit).
"""

from __future__ import annotations

import abc
from typing import Callable

Handler = Callable[[str, bytes, float], None]
QueryHandler = Callable[[str, bytes], bytes | None]


class Transport(abc.ABC):
    @abc.abstractmethod
    async def start(self) -> None:
        """Open the session; raise TransportError with a clear message on failure."""

    @abc.abstractmethod
    async def close(self) -> None:
        """Undeclare every subscriber/queryable and close the session. Idempotent."""

    @abc.abstractmethod
    def publish(self, key: str, payload: bytes) -> None:
        """Send without blocking; never raises on network trouble (counted, logged)."""

    @abc.abstractmethod
    def subscribe(self, key_expr: str, handler: Handler, latest: bool = False) -> None:
        """Call handler(key, payload, receive_time) in the loop thread for each sample.

        ``latest``: every sample while the loop keeps up; once a backlog builds (a flood), only the newest
        per key waits for the loop, so a flood costs the loop one call per key per turn, not one per sample."""

    def subscribe_others(self, key_expr: str, handler: Handler, latest: bool = False) -> None:
        """As :meth:`subscribe`, without the samples this transport publishes itself (a daemon's own STATE
        under the all-states wildcard, which it would only drop). A transport that cannot tell them apart
        delivers them too: this default."""
        self.subscribe(key_expr, handler, latest=latest)

    def subscribe_direct(self, key_expr: str, handler: Handler) -> None:
        """As :meth:`subscribe`, but ``handler`` may run in a transport thread as each sample arrives, with no
        hop to the loop (mocap poses on their way to the autopilot: behind a busy tick they waited for the
        loop). It must be fast, thread-safe, and must not raise. A transport without threads of its own
        delivers in the loop thread: this default."""
        self.subscribe(key_expr, handler)

    @abc.abstractmethod
    def declare_queryable(self, key: str, handler: QueryHandler) -> None:
        """Answer queries on key with handler(key, payload) -> reply payload (or None: no reply).
        The handler may run in a transport thread: keep it fast and thread-safe."""

    @abc.abstractmethod
    async def query(self, key_expr: str, payload: bytes, timeout: float) -> list[tuple[str, bytes]]:
        """Send a query and collect (key, reply payload) pairs until timeout or all replies are in."""

    async def __aenter__(self):
        await self.start()
        return self

    async def __aexit__(self, *exc):
        await self.close()


class TransportError(RuntimeError):
    """The transport could not be opened or used; the message says why."""
