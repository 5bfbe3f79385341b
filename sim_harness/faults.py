"""Network impairments around a real transport (tests and the harness).

``ImpairedTransport`` wraps any Transport (a real zenoh session, say) and
delays or drops what it *receives* from chosen senders, by key: the
messages really cross zenoh, then wait ``delay`` seconds before the daemon
sees them (their receive time is taken at that moment, as it would be on a
slow link). Settings can change while it runs.
"""

from __future__ import annotations

import asyncio
import random
import time

from companion import keys
from companion.transport.base import Handler, QueryHandler, Transport


class ImpairedTransport(Transport):
    def __init__(self, inner: Transport, seed: int = 0):
        self.inner = inner
        self.delay: dict[int, float] = {}  # sender agent id -> seconds
        self.drop: dict[int, float] = {}  # sender agent id -> probability
        self.rng = random.Random(seed)

    async def start(self) -> None:
        await self.inner.start()

    async def close(self) -> None:
        await self.inner.close()

    def publish(self, key: str, payload: bytes) -> None:
        self.inner.publish(key, payload)

    def subscribe(self, key_expr: str, handler: Handler, latest: bool = False) -> None:
        loop = asyncio.get_running_loop()

        def impaired(key: str, payload: bytes, recv_time: float) -> None:
            sender = keys.agent_id(key)
            if sender is not None and self.rng.random() < self.drop.get(sender, 0.0):
                return
            d = self.delay.get(sender, 0.0) if sender is not None else 0.0
            if d <= 0:
                handler(key, payload, recv_time)
            else:
                loop.call_later(d, lambda: handler(key, payload, time.time()))
        self.inner.subscribe(key_expr, impaired, latest=latest)

    def declare_queryable(self, key: str, handler: QueryHandler) -> None:
        self.inner.declare_queryable(key, handler)

    async def query(self, key_expr: str, payload: bytes, timeout: float):
        return await self.inner.query(key_expr, payload, timeout)
