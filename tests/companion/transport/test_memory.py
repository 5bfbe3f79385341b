"""MemoryTransport / MemoryBus: the in-process mock transport for daemon unit tests."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from companion import keys
from companion.transport.base import TransportError
from companion.transport.memory import Link, MemoryBus, MemoryTransport

P = "mem"


def run(coro, timeout: float = 10.0):
    async def bounded():
        return await asyncio.wait_for(coro, timeout)

    return asyncio.run(bounded())


async def started(bus: MemoryBus, *names: str) -> list[MemoryTransport]:
    ts = [bus.transport(n) for n in names]
    for t in ts:
        await t.start()
    return ts


async def settle(dt: float = 0.01) -> None:
    await asyncio.sleep(dt)


def test_wildcard_matching_and_self_delivery():
    async def main():
        bus = MemoryBus()
        a, b, c = await started(bus, "a", "b", "c")
        star, dstar, exact, other = [], [], [], []
        b.subscribe(keys.all_states(P), lambda k, p, t: star.append(k))
        b.subscribe(f"{P}/**", lambda k, p, t: dstar.append(k))
        c.subscribe(keys.state(P, 1), lambda k, p, t: exact.append(k))
        c.subscribe(f"{P}/agent/*", lambda k, p, t: other.append(k))  # one chunk: matches no state key
        a.subscribe(keys.all_states(P), lambda k, p, t: exact.append(("self", k)))

        a.publish(keys.state(P, 1), b"s")
        a.publish(keys.health(P, 1), b"h")
        a.publish(keys.cmd(P), b"c")
        a.publish(keys.state(P, 2), b"s2")
        assert star == [] and dstar == []  # never delivered inside publish()
        await settle()
        assert star == [keys.state(P, 1), keys.state(P, 2)]
        assert dstar == [keys.state(P, 1), keys.health(P, 1), keys.cmd(P), keys.state(P, 2)]
        assert exact == [("self", keys.state(P, 1)), keys.state(P, 1), ("self", keys.state(P, 2))]
        assert other == []
        assert b.stats["received"] == 4 and a.stats["published"] == 4

    run(main())


def test_handlers_run_in_the_loop_thread_with_receive_time():
    async def main():
        bus = MemoryBus()
        a, b = await started(bus, "a", "b")
        got = []
        b.subscribe("x/y", lambda k, p, t: got.append((p, t, threading.get_ident())))
        t0 = time.time()
        a.publish("x/y", b"payload")
        await settle()
        (p, t, tid), = got
        assert p == b"payload" and tid == threading.get_ident() and t0 <= t <= time.time()

    run(main())


def test_injected_delay_is_measured():
    async def main():
        bus = MemoryBus()
        a, b = await started(bus, "a", "b")
        bus.set_link("a", "b", delay=0.05)
        lat_ab, lat_ba = {}, {}
        sent = {}
        b.subscribe("d/ab/*", lambda k, p, t: lat_ab.__setitem__(k, t - sent[k]))
        a.subscribe("d/ba/*", lambda k, p, t: lat_ba.__setitem__(k, t - sent[k]))
        for i in range(10):
            for key, src in ((f"d/ab/{i}", a), (f"d/ba/{i}", b)):
                sent[key] = time.time()
                src.publish(key, b"x")
            await asyncio.sleep(0)  # one pass of the loop, no time for any timer
            assert f"d/ba/{i}" in lat_ba  # the reverse direction was not impaired: delivered at once
            assert f"d/ab/{i}" not in lat_ab  # the impaired one waits for its delay
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.1)
        assert len(lat_ab) == 10 and len(lat_ba) == 10
        assert all(d >= 0.05 - 1e-3 for d in lat_ab.values()), lat_ab  # the receive time is after the delay

    run(main())


def test_symmetric_link_and_bus_default():
    bus = MemoryBus(delay=0.02, drop=0.1)
    assert bus.link("a", "b") == Link(0.02, 0.1)
    assert bus.link("a", "a") == Link(0.0, 0.0)  # hearing oneself is unimpaired
    bus.set_link("a", "b", drop=0.5, symmetric=True)
    assert bus.link("a", "b") == Link(0.02, 0.5) and bus.link("b", "a") == Link(0.02, 0.5)
    with pytest.raises(ValueError):
        bus.set_link("a", "b", drop=1.5)
    with pytest.raises(ValueError):
        bus.set_link("a", "b", delay=-1)


def _drop_run(seed: int, n: int = 2000, drop: float = 0.3) -> int:
    async def main():
        bus = MemoryBus(seed=seed)
        a, b = await started(bus, "a", "b")
        bus.set_link("a", "b", drop=drop)
        got = []
        b.subscribe("p/*", lambda k, p, t: got.append(p))
        for i in range(n):
            a.publish(f"p/{i % 7}", b"x")
        await settle(0.05)
        assert b.stats["dropped"] == n - len(got)
        return len(got)

    return run(main())


def test_drop_probability_is_seeded_and_about_right():
    n = 2000
    got = _drop_run(seed=7, n=n)
    assert abs(got / n - 0.7) < 0.05
    assert _drop_run(seed=7, n=n) == got  # reproducible
    assert _drop_run(seed=0, n=200, drop=1.0) == 0
    assert _drop_run(seed=0, n=200, drop=0.0) == 200


def test_close_stops_delivery_and_is_idempotent():
    async def main():
        bus = MemoryBus()
        a, b = await started(bus, "a", "b")
        bus.set_link("a", "b", delay=0.03)
        got = []
        b.subscribe("c/**", lambda k, p, t: got.append(p))
        a.publish("c/1", b"in flight")
        await b.close()
        await b.close()
        await asyncio.sleep(0.06)
        assert got == []  # the in-flight message is not delivered to a closed transport
        assert b not in bus.members
        a.publish("c/1", b"x")  # nobody left: fine
        await a.close()
        a.publish("c/1", b"x")  # closed: counted, not raised
        assert a.stats["publish_errors"] == 1
        with pytest.raises(TransportError, match="not open"):
            a.subscribe("c/**", lambda *x: None)
        with pytest.raises(TransportError, match="not open"):
            await a.query("c/q", b"", 0.1)
        await MemoryBus().transport().close()  # never started

    run(main())


def test_bad_keys_and_handler_errors():
    async def main():
        bus = MemoryBus()
        (a,) = await started(bus, "a")
        with pytest.raises(TransportError, match="valid key"):
            a.subscribe("bad//key", lambda *x: None)
        a.publish("bad//key", b"x")
        assert a.stats["publish_errors"] == 1
        ok = []
        a.subscribe("e/1", lambda k, p, t: 1 / 0)
        a.subscribe("e/1", lambda k, p, t: ok.append(p))
        a.publish("e/1", b"x")
        await settle()
        assert ok == [b"x"] and a.stats["callback_errors"] == 1

    run(main())


def test_query_and_queryables():
    async def main():
        bus = MemoryBus()
        a, b, c = await started(bus, "a", "b", "c")
        asked_b = []
        b.declare_queryable(keys.time(P, 2), lambda k, p: (asked_b.append(p), b"b:" + p)[1])
        c.declare_queryable(keys.time(P, 3), lambda k, p: b"c:" + p)
        c.declare_queryable(keys.time(P, 4), lambda k, p: None)
        c.declare_queryable(keys.time(P, 5), lambda k, p: 1 / 0)
        assert await a.query(keys.time(P, 2), b"q", 0.5) == [(keys.time(P, 2), b"b:q")]
        assert await a.query(f"{P}/agent/*/time", b"q", 0.5) == [(keys.time(P, 2), b"b:q"),
                                                                  (keys.time(P, 3), b"c:q")]
        assert await a.query(keys.time(P, 4), b"q", 0.5) == []
        assert await a.query(keys.time(P, 5), b"q", 0.5) == []
        assert c.stats["callback_errors"] == 2  # the wildcard query reached it too
        assert await a.query(keys.time(P, 9), b"q", 0.5) == []

        bus.set_link("a", "b", delay=0.02, symmetric=True)
        t0 = time.monotonic()
        assert await a.query(keys.time(P, 2), b"q", 0.5) == [(keys.time(P, 2), b"b:q")]
        assert time.monotonic() - t0 >= 0.04 - 1e-3  # request + reply delay
        bus.set_link("a", "b", delay=0.3)
        asked = len(asked_b)
        t0 = time.monotonic()
        assert await a.query(keys.time(P, 2), b"q", 0.1) == []  # slower than the timeout
        assert time.monotonic() - t0 >= 0.1 - 1e-3  # it waited its timeout
        assert len(asked_b) == asked  # ... and no longer: given up before the request even reached b
        bus.set_link("a", "b", delay=0.0, drop=1.0)
        assert await a.query(keys.time(P, 2), b"q", 0.1) == []
        assert a.stats["dropped"] == 1

    run(main())


def test_subscribe_others_on_a_transport_that_cannot_tell_delivers_its_own_too():
    """The base Transport's subscribe_others is subscribe (the receiver drops its own STATE itself)."""
    async def main():
        bus = MemoryBus()
        (a,) = await started(bus, "a")
        got = []
        a.subscribe_others(keys.all_states("m"), lambda k, p, t: got.append(p))
        a.publish(keys.state("m", 1), b"own")
        await settle()
        assert got == [b"own"]
        await a.close()

    run(main())
