"""The daemon's delay accounting and input hygiene over REAL zenoh sessions on loopback.

Four daemons in this process, each with its own zenoh client session to a
router session; delays are injected on the receive side of real zenoh
traffic (sim_harness.faults.ImpairedTransport)."""

import asyncio
import socket
import time

import numpy as np
import pytest

from companion import keys
from companion.config import TransportConfig
from companion.transport.zenoh_transport import ZenohTransport
from sim_harness.faults import ImpairedTransport
from tests.companion.daemon_harness import Fleet, make_config
from tests.companion.test_daemon import _bad_states


def _port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 90))


async def _fleet(cfg, ids=(1, 2, 3, 4)):
    port = _port()
    # a listening peer session plays the ground router's part for the client sessions
    router = ZenohTransport(TransportConfig(mode="peer", listen=[f"tcp/127.0.0.1:{port}"]))
    await router.start()
    client = TransportConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"])
    transports = {i: ImpairedTransport(ZenohTransport(client)) for i in ids}
    ground = ZenohTransport(client)
    return router, Fleet(cfg, ids=list(ids), transports=transports, ground=ground)


def test_measured_tau_matches_an_injected_delay_over_zenoh():
    async def go():
        router, f = await _fleet(make_config())
        try:
            f.daemons[1].transport.delay[2] = 0.1
            async with f:
                await f.formation()
                await asyncio.sleep(2.0)
                link = f.daemons[1].neighbours.links[2]
                # the injected 100 ms plus loopback zenoh: a few ms, 12 ms on a loaded CI run
                assert np.median(np.array(link.delays)[-20:]) == pytest.approx(0.1, abs=0.02)
                k = f.daemons[1].clock.k_now()
                assert k - link.newest_at(k).k in (2, 3)
                fast = f.daemons[1].neighbours.links[4]
                assert np.median(np.array(fast.delays)[-20:]) < 0.01
                assert k - fast.newest_at(k).k in (0, 1)
        finally:
            await router.close()
    run(go())


def test_edge_drops_above_tau_max_and_comes_back_over_zenoh():
    async def go():
        router, f = await _fleet(make_config())
        try:
            async with f:
                await f.formation()
                d2 = f.daemons[2]

                def edge():
                    return d2.neighbours.edges(d2.clock.k_now(), {1: 1.0}, time.time())[0]
                await f.until(lambda: edge().used, 3, "edge in use")
                d2.transport.delay[1] = 0.25
                await f.until(lambda: edge().why == "tau > tau_max", 3, "edge dropped")
                d2.transport.delay[1] = 0.0
                await f.until(lambda: edge().used, 3, "edge back")
                assert set(f.phases().values()) == {"FORMATION"}
        finally:
            await router.close()
    run(go())


def test_malformed_messages_over_zenoh_are_counted_while_the_loop_keeps_its_rate():
    async def go():
        router, f = await _fleet(make_config(), ids=(1,))
        try:
            async with f:
                d = f.daemons[1]
                await asyncio.sleep(0.5)
                bad = _bad_states()
                t0, ticks0 = time.time(), d.stats.ticks
                for _ in range(40):
                    for payload in bad.values():
                        f.ground.publish(keys.state(f.prefix, 2), payload)
                    await asyncio.sleep(0.025)
                await asyncio.sleep(0.3)
                rate = (d.stats.ticks - ticks0) / (time.time() - t0)
                counts = d.drops.as_dict()
                for reason in ("short", "nonfinite", "version", "id_mismatch", "future", "magic"):
                    assert counts.get(reason, 0) >= 1, (reason, counts)
                # 40 x 7 a second on one key: most of it is rate-limited before decode and counted (on a loaded
                # machine the transport coalesces part of a backlog to the newest per key first: 231 of 280 seen)
                assert counts.get("rate_limited", 0) >= 1
                assert sum(counts.values()) >= 0.5 * 40 * len(bad), counts
                assert 18 <= rate <= 21
        finally:
            await router.close()
    run(go())
