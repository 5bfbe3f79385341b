"""ClockSync: NTP-style peer clock offsets, over real zenoh and over MemoryTransport."""

from __future__ import annotations

import asyncio
import logging
import re
import time

import pytest

from companion import keys, wire
from companion.config import TransportConfig
from companion.timesync import ClockSync
from companion.transport.memory import MemoryBus
from companion.transport.zenoh_transport import ZenohTransport
from tests.companion.virtual_time import VirtualClock
from tests.ports import free_port

P = "tsync"


def run(coro, timeout: float = 15.0):
    async def bounded():
        return await asyncio.wait_for(coro, timeout)

    return asyncio.run(bounded())


async def zenoh_pair():
    pa, pb = free_port(), free_port()
    a = ZenohTransport(TransportConfig(listen=[f"tcp/127.0.0.1:{pa}"]))
    b = ZenohTransport(TransportConfig(listen=[f"tcp/127.0.0.1:{pb}"], connect=[f"tcp/127.0.0.1:{pa}"]))
    await a.start()
    await b.start()
    return a, b


async def memory_pair():
    """A memory bus with two started transports: "a" (the server's) and "b" (the client's)."""
    bus = MemoryBus()
    a, b = bus.transport("a"), bus.transport("b")
    await a.start()
    await b.start()
    return bus, a, b


async def poll_until_answered(client: ClockSync, peer: int, timeout: float = 5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        r = await client.poll(peer)
        if r is not None:
            return r
        await asyncio.sleep(0.05)
    raise AssertionError(f"peer {peer} never answered: {client.stats}")


def warnings_for(caplog, peer: int) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.name == "companion.timesync" and r.levelno == logging.WARNING
            and f"agent {peer} " in r.getMessage()]


def logged_offset_ms(record: logging.LogRecord) -> float:
    m = re.search(r"off by ([+-][0-9.]+) ms", record.getMessage())
    assert m, record.getMessage()
    return float(m.group(1))


def logged_round_trip_ms(message: str) -> float:
    m = re.search(r"round trip ([0-9.]+) ms", message)
    assert m, message
    return float(m.group(1))


def vrun(vt: VirtualClock, coro, timeout: float = 15.0):
    """``run`` on the virtual clock ``vt``: the memory bus's delays and the sleeps take no real time and are
    exact, so the clocks ``vt.time`` (and shifts of it) give exact offsets and round trips."""
    async def bounded():
        return await asyncio.wait_for(coro, timeout)

    return vt.run(bounded())


# ------------------------------------------------------------------ over zenoh


def test_clock_sync_between_two_zenoh_transports(caplog):
    caplog.set_level(logging.DEBUG, logger="companion.timesync")

    async def main():
        a, b = await zenoh_pair()
        try:
            server = ClockSync()
            key = server.serve(a, P, 1)
            assert key == keys.time(P, 1)
            client = ClockSync(b, P, 2, timeout=1.0)
            await poll_until_answered(client, 1)
            replies, no_reply = client.stats["replies"], client.stats["no_reply"]
            for _ in range(8):  # each answered (a loaded machine's round trip over 50 ms is rejected, not lost)
                await client.poll(1)
            assert (client.stats["replies"] - replies, client.stats["no_reply"] - no_reply) == (8, 0)
            offset, delay, age = client.offsets()[1]
            # one clock at both ends: the measured offset is within the sample's own uncertainty, delay / 2
            assert 0.0 < delay <= client.max_round_trip
            assert abs(offset) <= delay / 2 + 1e-6
            assert age >= 0.0
            assert server.stats["served"] >= 9
            assert client.stats["malformed"] == 0
            assert warnings_for(caplog, 1) == []

            # a malformed reply on a real zenoh queryable: counted, ignored, not raised
            a.declare_queryable(keys.time(P, 3), lambda k, p: b"not a timesync reply")
            deadline = time.monotonic() + 3
            while client.stats["malformed"] == 0 and time.monotonic() < deadline:
                assert await client.poll(3) is None
            assert client.stats["malformed"] >= 1
            assert 3 not in client.offsets()
        finally:
            await a.close()
            await b.close()

    run(main())


def test_shifted_server_clock_is_measured_and_warned(caplog):
    caplog.set_level(logging.INFO, logger="companion.timesync")

    async def main():
        a, b = await zenoh_pair()
        try:
            ClockSync(clock=lambda: time.time() + 0.2).serve(a, P, 1)
            client = ClockSync(b, P, 2, warn_offset=0.01, timeout=1.0)
            await poll_until_answered(client, 1)
            for _ in range(4):
                await client.poll(1)
            offset, delay, _age = client.offsets()[1]
            assert delay > 0
            assert abs(offset - 0.2) <= delay / 2 + 1e-6  # the 200 ms shift, within the sample's uncertainty
            w = warnings_for(caplog, 1)
            assert len(w) == 1  # once per peer, not once per poll
            rt = logged_round_trip_ms(w[0].getMessage())
            assert abs(logged_offset_ms(w[0]) - 200) <= rt / 2 + 0.1  # (0.1: the log's rounding)
        finally:
            await a.close()
            await b.close()

    run(main())


# ------------------------------------------------------------------ over MemoryTransport


def test_symmetric_delay_gives_zero_offset_and_the_round_trip():
    vt = VirtualClock()

    async def main():
        bus, a, b = await memory_pair()
        bus.set_link("a", "b", delay=0.01, symmetric=True)
        ClockSync(clock=vt.time).serve(a, P, 1)
        client = ClockSync(b, P, 2, clock=vt.time)
        for _ in range(3):
            await client.poll(1)
        offset, delay, _ = client.offsets()[1]
        assert offset == pytest.approx(0.0, abs=1e-9)
        assert delay == pytest.approx(0.02, abs=1e-9)

    vrun(vt, main())


def test_lowest_delay_sample_of_the_last_window_wins():
    vt = VirtualClock()

    async def main():
        bus, a, b = await memory_pair()
        ClockSync(clock=vt.time).serve(a, P, 1)
        client = ClockSync(b, P, 2, window=8, clock=vt.time)
        await client.poll(1)  # fast sample (no delay): becomes the estimate
        fast = client.offsets()[1]
        assert fast[:2] == pytest.approx((0.0, 0.0), abs=1e-9)
        bus.set_link("b", "a", delay=0.03)  # request path only: asymmetric, biases the offset
        for _ in range(3):
            o, d = await client.poll(1)
            assert d == pytest.approx(0.03, abs=1e-9) and o == pytest.approx(0.015, abs=1e-9)  # half the asymmetry
        assert client.offsets()[1][:2] == fast[:2]
        for _ in range(8):  # the fast sample falls out of the window
            await client.poll(1)
        assert client.offsets()[1][1] == pytest.approx(0.03, abs=1e-9)

    vrun(vt, main())


def test_warning_once_until_recovered(caplog):
    caplog.set_level(logging.INFO, logger="companion.timesync")

    vt = VirtualClock()

    async def main():
        bus, a, b = await memory_pair()
        shift = [0.5]
        ClockSync(clock=lambda: vt.time() + shift[0]).serve(a, P, 1)
        client = ClockSync(b, P, 2, warn_offset=0.05, window=2, clock=vt.time)
        for _ in range(5):
            await client.poll(1)
        assert len(warnings_for(caplog, 1)) == 1
        shift[0] = 0.0
        for _ in range(3):
            await client.poll(1)
        assert any("back within" in r.getMessage() for r in caplog.records)
        assert client.offsets()[1][0] == pytest.approx(0.0, abs=1e-9)
        shift[0] = -0.3
        for _ in range(3):
            await client.poll(1)
        w = warnings_for(caplog, 1)
        assert len(w) == 2 and logged_offset_ms(w[1]) == pytest.approx(-300, abs=0.1)

    vrun(vt, main())


def test_malformed_and_mismatched_replies_are_counted_not_raised():
    async def main():
        bus, a, b = await memory_pair()
        now = time.time()
        good_but_stale = wire.TimeSyncResponse(sender=4, seq=0, send_time=now, peer=2, t0=now - 100,
                                               t1=now, t2=now).encode()
        for_someone_else = wire.TimeSyncResponse(sender=5, seq=0, send_time=now, peer=9, t0=now,
                                                 t1=now, t2=now).encode()
        wrong_sender = wire.TimeSyncResponse(sender=1, seq=0, send_time=now, peer=2, t0=now,
                                             t1=now, t2=now).encode()
        a.declare_queryable(keys.time(P, 3), lambda k, p: b"\x00garbage")
        a.declare_queryable(keys.time(P, 4), lambda k, p: good_but_stale)
        a.declare_queryable(keys.time(P, 5), lambda k, p: for_someone_else)
        a.declare_queryable(keys.time(P, 6), lambda k, p: wrong_sender)
        a.declare_queryable(keys.time(P, 7), lambda k, p: p)  # echoes the request (wrong kind)
        client = ClockSync(b, P, 2, timeout=0.2)
        for peer in (3, 4, 5, 6, 7):
            assert await client.poll(peer) is None
        assert client.stats["malformed"] == 5
        assert client.offsets() == {}
        assert await client.poll(8) is None  # nobody serves agent 8
        assert client.stats["no_reply"] == 1

    run(main())


def test_server_ignores_bad_requests():
    sync = ClockSync(agent_id=1)
    assert sync._answer(keys.time(P, 1), b"junk") is None
    other = wire.TimeSyncRequest(sender=2, seq=0, send_time=time.time(), peer=7, t0=time.time()).encode()
    assert sync._answer(keys.time(P, 1), other) is None  # addressed to agent 7
    mine = wire.TimeSyncRequest(sender=2, seq=0, send_time=time.time(), peer=1, t0=time.time()).encode()
    resp = wire.decode(wire.TimeSyncResponse, sync._answer(keys.time(P, 1), mine))
    assert resp.sender == 1 and resp.peer == 2 and resp.t2 >= resp.t1
    assert sync.stats["bad_requests"] == 2 and sync.stats["served"] == 1


def test_run_polls_every_peer_until_cancelled():
    vt = VirtualClock()  # ClockSync.run paces its polls on the loop's clock: the virtual one here

    async def main():
        bus = MemoryBus()
        ts = [bus.transport(str(i)) for i in (1, 2, 3)]
        for t in ts:
            await t.start()
        for i, t in zip((1, 2, 3), ts):
            ClockSync(clock=vt.time).serve(t, P, i)
        client = ClockSync(ts[0], P, 1, clock=vt.time)
        task = asyncio.create_task(client.run([1, 2, 3], period=0.02))
        await asyncio.sleep(0.15)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert set(client.offsets()) == {2, 3}  # not itself
        assert client.stats["polls"] >= 6  # 2 peers every 0.02 s for 0.15 s
        polls = client.stats["polls"]
        await asyncio.sleep(0.1)
        assert client.stats["polls"] == polls  # cancelled: no more

    vrun(vt, main())


def test_run_spreads_the_polls_over_the_period_instead_of_a_burst():
    vt = VirtualClock()

    async def main():
        bus = MemoryBus()
        ts = [bus.transport(str(i)) for i in range(1, 6)]
        for t in ts:
            await t.start()
        for i, t in enumerate(ts, 1):
            ClockSync(clock=vt.time).serve(t, P, i)
        client = ClockSync(ts[0], P, 1, clock=vt.time)
        asked: list[float] = []
        real = client.poll

        async def poll(p):
            asked.append(vt.monotonic())
            return await real(p)

        client.poll = poll
        task = asyncio.create_task(client.run([1, 2, 3, 4, 5], period=0.4))
        await asyncio.sleep(0.35)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert len(asked) == 4  # four peers, one every 0.1 s: three of them still to come at 0.35 s, not at once
        assert [b - a for a, b in zip(asked, asked[1:])] == pytest.approx([0.1] * 3, abs=1e-9)

    vrun(vt, main())


def test_poll_without_transport_is_a_programming_error():
    with pytest.raises(RuntimeError, match="transport"):
        run(ClockSync().poll(1))


# ------------------------------------------------------------------ under load (issue 12)


def slow_replies(server: ClockSync, seconds: float):
    """The server's handler, answering ``seconds`` late: its t2 is taken, then the reply
    queues (as on a loaded host), so the round trip is long and all on the reply leg."""
    def handler(key, payload):
        reply = server._answer(key, payload)
        time.sleep(seconds)
        return reply
    return handler


def test_a_shared_clock_under_load_is_never_warned_about(caplog):
    """Both ends on this machine's one clock; replies queue for 0.8 s. Each sample then says
    the peer is ~400 ms behind with an ~800 ms round trip: the false warning seen in SITL
    ('off by -397.6 ms ... round trip 870.60 ms'). Such samples are rejected, never used."""
    caplog.set_level(logging.DEBUG, logger="companion.timesync")

    async def main():
        a, b = await zenoh_pair()
        try:
            server = ClockSync(agent_id=1)
            a.declare_queryable(keys.time(P, 1), slow_replies(server, 0.8))
            client = ClockSync(b, P, 2, warn_offset=0.01, timeout=3.0)
            deadline = time.monotonic() + 10
            while client.stats["rejected"] < 3 and time.monotonic() < deadline:
                assert await client.poll(1) is None  # rejected: not a usable sample
            assert client.stats["rejected"] >= 3, client.stats
            assert 1 not in client.offsets()
            slow = [r.getMessage() for r in caplog.records if "rejected" in r.getMessage()]
            assert slow and logged_round_trip_ms(slow[0]) >= 800  # the sample really held the 800 ms queueing
            assert warnings_for(caplog, 1) == []
        finally:
            await a.close()
            await b.close()

    run(main())


async def loaded_link(vt: VirtualClock, reply_delay: float, server_ahead: float = 0.0) -> ClockSync:
    """A client (agent 2) of agent 1 whose replies take ``reply_delay`` s (one leg only);
    agent 1's clock is ``server_ahead`` s ahead. Both on the virtual clock ``vt``."""
    bus, a, b = await memory_pair()
    bus.set_link("a", "b", delay=reply_delay)  # server -> client only
    ClockSync(clock=lambda: vt.time() + server_ahead).serve(a, P, 1)
    return ClockSync(b, P, 2, warn_offset=0.01, clock=vt.time)


def test_an_offset_within_the_samples_own_uncertainty_is_not_skew(caplog):
    """A 40 ms reply-leg delay (below the 50 ms round-trip bound) makes a shared clock look
    20 ms behind: more than the 10 ms bound, but within 10 ms + delay / 2. No warning."""
    caplog.set_level(logging.INFO, logger="companion.timesync")

    vt = VirtualClock()

    async def main():
        client = await loaded_link(vt, reply_delay=0.04)
        got = [await client.poll(1) for _ in range(4)]
        assert got == [pytest.approx((-0.02, 0.04), abs=1e-9)] * 4
        for offset, delay in got:
            assert offset < -0.01  # beyond the 10 ms bound on its face
            assert abs(offset) <= 0.01 + delay / 2  # but within the sample's own uncertainty
        assert warnings_for(caplog, 1) == []

    vrun(vt, main())


def test_a_skewed_clock_still_warns_under_the_same_load(caplog):
    caplog.set_level(logging.INFO, logger="companion.timesync")

    vt = VirtualClock()

    async def main():
        client = await loaded_link(vt, reply_delay=0.04, server_ahead=0.3)
        for _ in range(3):
            await client.poll(1)
        w = warnings_for(caplog, 1)
        assert len(w) == 1 and logged_offset_ms(w[0]) == pytest.approx(280, abs=0.1)  # 300 - 40 / 2

    vrun(vt, main())


def test_rejected_samples_never_displace_the_estimate():
    vt = VirtualClock()

    async def main():
        bus, a, b = await memory_pair()
        ClockSync(clock=vt.time).serve(a, P, 1)
        client = ClockSync(b, P, 2, window=2, max_round_trip=0.05, clock=vt.time)
        await client.poll(1)
        fast = client.offsets()[1][:2]
        bus.set_link("a", "b", delay=0.08)  # 80 ms round trips: every one rejected
        for _ in range(4):  # more than the window: they would have pushed the fast sample out
            assert await client.poll(1) is None
        assert client.stats["rejected"] == 4 and client.stats["replies"] == 5
        assert client.offsets()[1][:2] == fast

    vrun(vt, main())


def test_max_round_trip_must_be_positive():
    with pytest.raises(ValueError, match="max_round_trip"):
        ClockSync(max_round_trip=0.0)


def test_a_clock_that_stays_off_is_warned_about_again_every_30_s(caplog):
    from companion.timesync import REWARN_S, Sample

    caplog.set_level(logging.INFO, logger="companion.timesync")
    client = ClockSync(warn_offset=0.01, window=1)
    for t in (0.0, 10.0, REWARN_S + 1.0, REWARN_S + 2.0):
        client._record(1, Sample(0.3, 0.002, t))
    w = warnings_for(caplog, 1)
    assert len(w) == 2 and "still" in w[1].getMessage()
