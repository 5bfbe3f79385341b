"""An in-process transport for unit tests of the daemon logic.

Like httpx's ``MockTransport``: several :class:`MemoryTransport` instances on
one :class:`MemoryBus` see each other's publishes (and their own, as zenoh
does), with zenoh key-expression matching (``*``, ``**``; the matching is
zenoh's own ``KeyExpr.intersects``, which needs no session). Each directed
link can get an injected delay (seconds) and drop probability, drawn from the
bus's seeded RNG so runs are reproducible::

    bus = MemoryBus(seed=1)
    a, b = bus.transport("a"), bus.transport("b")
    bus.set_link("a", "b", delay=0.05, drop=0.1)   # a -> b only
    await a.start(); await b.start()

Delivery is always asynchronous (never inside ``publish``): handlers run in
the receiving transport's event loop with ``receive_time`` on the bus's clock (``time.time()``) at
delivery. Queryable handlers run in the querier's loop after the request
delay; the reply then takes the reverse link's delay (and may be dropped).
"""

from __future__ import annotations

import asyncio
import functools
import logging
import random
import time
from dataclasses import dataclass

import zenoh

from companion.transport.base import Handler, QueryHandler, Transport, TransportError

__all__ = ["Link", "MemoryBus", "MemoryTransport"]

_log = logging.getLogger("companion.transport.memory")


@functools.lru_cache(maxsize=4096)
def _keyexpr(expr: str) -> zenoh.KeyExpr:
    return zenoh.KeyExpr(expr)


@functools.lru_cache(maxsize=16384)
def _intersects(a: str, b: str) -> bool:
    return _keyexpr(a).intersects(_keyexpr(b))


def valid_key(expr: str) -> bool:
    try:
        _keyexpr(expr)
        return True
    except Exception:  # noqa: BLE001 - zenoh.ZError
        return False


@dataclass(frozen=True)
class Link:
    """Impairment of one directed link: ``delay`` seconds, ``drop`` probability in [0, 1]."""

    delay: float = 0.0
    drop: float = 0.0

    def __post_init__(self) -> None:
        if not (self.delay >= 0.0):
            raise ValueError(f"delay must be >= 0, got {self.delay!r}")
        if not (0.0 <= self.drop <= 1.0):
            raise ValueError(f"drop must be in [0, 1], got {self.drop!r}")


_LOCAL = Link()


class MemoryBus:
    """The shared medium. ``delay`` / ``drop``: defaults for every link between
    two different transports (a transport hears itself unimpaired unless
    ``set_link(x, x, ...)``). ``seed`` seeds the drop RNG. ``clock``: the swarm clock receive times are
    stamped with (``time.time``; a virtual one in tests)."""

    def __init__(self, *, delay: float = 0.0, drop: float = 0.0, seed: int = 0, clock=time.time) -> None:
        self.clock = clock
        self.default = Link(delay, drop)
        self.rng = random.Random(seed)
        self._links: dict[tuple[str, str], Link] = {}
        self._members: list[MemoryTransport] = []
        self._count = 0

    def transport(self, name: str | None = None, *, loop: asyncio.AbstractEventLoop | None = None
                  ) -> "MemoryTransport":
        """A new transport on this bus (not started)."""
        return MemoryTransport(self, name, loop=loop)

    def set_link(self, src: str, dst: str, *, delay: float | None = None, drop: float | None = None,
                 symmetric: bool = False) -> None:
        """Impair the link ``src -> dst`` (both directions with ``symmetric``).
        Unset arguments keep the link's current value."""
        pairs = [(src, dst)] + ([(dst, src)] if symmetric and src != dst else [])
        for p in pairs:
            cur = self.link(*p)
            self._links[p] = Link(cur.delay if delay is None else float(delay),
                                  cur.drop if drop is None else float(drop))

    def link(self, src: str, dst: str) -> Link:
        got = self._links.get((src, dst))
        if got is not None:
            return got
        return _LOCAL if src == dst else self.default

    def _next_name(self) -> str:
        self._count += 1
        return f"t{self._count}"

    def _join(self, t: "MemoryTransport") -> None:
        if t not in self._members:
            self._members.append(t)

    def _leave(self, t: "MemoryTransport") -> None:
        if t in self._members:
            self._members.remove(t)

    def _fate(self, src: str, dst: str) -> float | None:
        """The delay for one message src -> dst, or None if it is dropped."""
        link = self.link(src, dst)
        if link.drop > 0.0 and self.rng.random() < link.drop:
            return None
        return link.delay

    @property
    def members(self) -> list["MemoryTransport"]:
        return list(self._members)


class MemoryTransport(Transport):
    """One endpoint on a :class:`MemoryBus`; ``stats`` has the same counters as
    ZenohTransport plus ``dropped`` (messages lost to injected drop)."""

    def __init__(self, bus: MemoryBus, name: str | None = None, *,
                 loop: asyncio.AbstractEventLoop | None = None) -> None:
        self.bus = bus
        self.name = name if name is not None else bus._next_name()
        self._loop_arg = loop
        self._loop: asyncio.AbstractEventLoop | None = loop
        self._open = False
        self._subs: list[tuple[str, Handler]] = []
        self._queryables: list[tuple[str, QueryHandler]] = []
        self.stats: dict[str, int] = {"published": 0, "publish_errors": 0, "received": 0,
                                      "callback_errors": 0, "dropped": 0, "query_errors": 0}

    def __repr__(self) -> str:
        return f"MemoryTransport({self.name!r}, open={self._open})"

    @property
    def is_open(self) -> bool:
        return self._open

    async def start(self) -> None:
        if self._open:
            return
        self._loop = self._loop_arg or asyncio.get_running_loop()
        self._open = True
        self.bus._join(self)

    async def close(self) -> None:
        self._open = False
        self._subs.clear()
        self._queryables.clear()
        self.bus._leave(self)

    def _require_open(self, what: str) -> None:
        if not self._open:
            raise TransportError(f"{what}: the memory transport {self.name!r} is not open (call start() first)")

    # ------------------------------------------------------------ pub/sub

    def publish(self, key: str, payload: bytes) -> None:
        if not self._open or not valid_key(key):
            self.stats["publish_errors"] += 1
            return
        data = bytes(payload)
        self.stats["published"] += 1
        for dst in self.bus.members:
            if not any(_intersects(expr, key) for expr, _ in dst._subs):
                continue
            delay = self.bus._fate(self.name, dst.name)
            if delay is None:
                dst.stats["dropped"] += 1
                continue
            dst._deliver_later(key, data, delay)

    def _deliver_later(self, key: str, data: bytes, delay: float) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return

        def arm() -> None:
            if delay > 0.0:
                loop.call_later(delay, self._deliver, key, data)
            else:
                self._deliver(key, data)

        try:
            loop.call_soon_threadsafe(arm)
        except RuntimeError:  # loop closed
            pass

    def _deliver(self, key: str, data: bytes) -> None:
        if not self._open:
            return
        t = self.bus.clock()
        self.stats["received"] += 1
        for expr, handler in list(self._subs):
            if _intersects(expr, key):
                try:
                    handler(key, data, t)
                except Exception:  # noqa: BLE001
                    self.stats["callback_errors"] += 1
                    _log.exception("subscriber handler for %r raised", key)

    def subscribe(self, key_expr: str, handler: Handler, latest: bool = False) -> None:
        # in-process delivery is already one call per sample in the loop; ``latest`` changes nothing here
        self._require_open(f"subscribe {key_expr!r}")
        if not valid_key(key_expr):
            raise TransportError(f"cannot subscribe to {key_expr!r}: not a valid key expression")
        self._subs.append((key_expr, handler))

    # ------------------------------------------------------------ query

    def declare_queryable(self, key: str, handler: QueryHandler) -> None:
        self._require_open(f"declare_queryable {key!r}")
        if not valid_key(key):
            raise TransportError(f"cannot declare queryable {key!r}: not a valid key expression")
        self._queryables.append((key, handler))

    async def query(self, key_expr: str, payload: bytes, timeout: float) -> list[tuple[str, bytes]]:
        self._require_open(f"query {key_expr!r}")
        if not valid_key(key_expr):
            self.stats["query_errors"] += 1
            return []
        data = bytes(payload)
        jobs = []
        for dst in self.bus.members:
            for qkey, handler in list(dst._queryables):
                if _intersects(qkey, key_expr):
                    jobs.append(asyncio.ensure_future(self._ask(dst, qkey, key_expr, handler, data)))
        if not jobs:
            return []
        done, pending = await asyncio.wait(jobs, timeout=timeout)
        for p in pending:
            p.cancel()
        out = []
        for j in jobs:  # keep declaration order for determinism
            if j in done and not j.cancelled() and j.exception() is None and j.result() is not None:
                out.append(j.result())
        return out

    async def _ask(self, dst: "MemoryTransport", qkey: str, key_expr: str, handler: QueryHandler,
                   data: bytes) -> tuple[str, bytes] | None:
        there = self.bus._fate(self.name, dst.name)
        if there is None:
            self.stats["dropped"] += 1
            return None
        if there > 0.0:
            await asyncio.sleep(there)
        if not dst._open:
            return None
        try:
            reply = handler(key_expr, data)
        except Exception:  # noqa: BLE001
            dst.stats["callback_errors"] += 1
            _log.exception("queryable handler for %r raised", qkey)
            return None
        if reply is None:
            return None
        back = self.bus._fate(dst.name, self.name)
        if back is None:
            self.stats["dropped"] += 1
            return None
        if back > 0.0:
            await asyncio.sleep(back)
        return qkey, bytes(reply)
