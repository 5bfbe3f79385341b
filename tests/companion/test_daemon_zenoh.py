"""The daemon's delay accounting and input hygiene over REAL zenoh sessions on loopback.

Four daemons in this process, each with its own zenoh client session to a
router session; delays are injected on the receive side of real zenoh
traffic (sim_harness.faults.ImpairedTransport)."""

import asyncio
import time

import numpy as np

from companion import keys
from companion.config import TransportConfig
from companion.transport.zenoh_transport import ZenohTransport
from sim_harness.faults import ImpairedTransport
from tests.companion.daemon_harness import Fleet, make_config
from tests.companion.test_daemon import _bad_states
from tests.ports import free_port


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 90))


async def _fleet(cfg, ids=(1, 2, 3, 4)):
    port = free_port()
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
                fast = f.daemons[1].neighbours.links[4]
                delays, fast_delays = np.array(link.delays)[-20:], np.array(fast.delays)[-20:]
                # every one the injected 100 ms at least, plus loopback zenoh and the loop's lateness (a few ms,
                # more on a loaded machine: no upper bound here)
                assert np.all(delays >= 0.0995), delays
                k = f.daemons[1].clock.k_now()
                tau, fast_tau = k - link.newest_at(k).k, k - fast.newest_at(k).k
                assert tau >= 2  # 100 ms = 2 samples
                # the undelayed link, over the same sessions and loop in the same second: the 100 ms less
                assert np.median(fast_delays) + 0.05 < np.median(delays), (fast_delays, delays)
                assert fast_tau < tau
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
                k0, ticks0 = d.clock.k_now(), d.stats.ticks
                for _ in range(40):
                    for payload in bad.values():
                        f.ground.publish(keys.state(f.prefix, 2), payload)
                    await asyncio.sleep(0.025)
                await asyncio.sleep(0.3)
                ticked, samples = d.stats.ticks - ticks0, d.clock.k_now() - k0
                counts = d.drops.as_dict()
                for reason in ("short", "nonfinite", "version", "id_mismatch", "future", "magic"):
                    assert counts.get(reason, 0) >= 1, (reason, counts)
                # 40 x 7 a second on one key: most of it is rate-limited before decode and counted (on a loaded
                # machine the transport coalesces part of a backlog to the newest per key first: 231 of 280 seen)
                assert counts.get("rate_limited", 0) >= 1
                assert sum(counts.values()) >= 0.5 * 40 * len(bad), counts
                # the loop ticked on through the flood (most of its samples: a loaded machine misses some, no
                # flood needed; the loop's own rate is benchmarks' business)
                assert samples > 10 and ticked >= samples / 2, (ticked, samples)  # samples: a second and more
        finally:
            await router.close()
    run(go())
