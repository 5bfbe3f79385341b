"""ZenohTransport against REAL zenoh sessions on loopback (no mock of zenoh).

Static endpoints on 127.0.0.1 with free ports, multicast scouting off.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from companion import keys
from companion.config import TransportConfig
from companion.transport.base import TransportError
from companion.transport.zenoh_transport import ZenohTransport, build_config
from tests.ports import free_port

ROOT = Path(__file__).resolve().parents[3]
PREFIX = "ztest"


def ep(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def run(coro, timeout: float = 15.0):
    async def bounded():
        return await asyncio.wait_for(coro, timeout)

    return asyncio.run(bounded())


def mesh_configs(n: int) -> list[TransportConfig]:
    """n peers; peer i listens on its own port and connects to every earlier one."""
    ports = [free_port() for _ in range(n)]
    return [TransportConfig(mode="peer", listen=[ep(ports[i])], connect=[ep(p) for p in ports[:i]])
            for i in range(n)]


@contextlib.asynccontextmanager
async def two_transports():
    """Two started ZenohTransports on one loopback mesh, closed afterwards."""
    ca, cb = mesh_configs(2)
    a, b = ZenohTransport(ca), ZenohTransport(cb)
    await a.start()
    await b.start()
    try:
        yield a, b
    finally:
        await a.close()
        await b.close()


async def eventually(cond, timeout: float = 5.0, step: float = 0.02, tick=None) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if tick is not None:
            tick()
        if cond():
            return True
        await asyncio.sleep(step)
    return cond()


def python(code: str, timeout: float, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, **kw)


# ------------------------------------------------------------------ config


def test_build_config_sets_the_documented_keys():
    cfg = TransportConfig(mode="client", connect=["tcp/127.0.0.1:7447"], listen=["tcp/127.0.0.1:7448"],
                          multicast_scouting=False, timestamping=True)
    conf = build_config(cfg)
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7448"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("timestamping/enabled")) == {"router": True, "peer": True, "client": True}

    off = build_config(TransportConfig(timestamping=False, multicast_scouting=True))
    assert json.loads(off.get_json("mode")) == "peer"
    assert json.loads(off.get_json("scouting/multicast/enabled")) is True
    assert json.loads(off.get_json("timestamping/enabled")) == {"router": True, "peer": False, "client": False}


def test_passthrough_is_applied_last_and_wins():
    cfg = TransportConfig(zenoh={"queries_default_timeout": 1234, "scouting/multicast/enabled": True,
                                 "transport/link/tx/lease": 5000})
    conf = build_config(cfg)
    assert json.loads(conf.get_json("queries_default_timeout")) == 1234
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is True
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 5000


def test_timestamping_setting_takes_effect_on_real_sessions():
    import zenoh

    for ts in (True, False):
        ca, cb = mesh_configs(2)
        a = zenoh.open(build_config(ca.model_copy(update={"timestamping": ts})))
        b = zenoh.open(build_config(cb.model_copy(update={"timestamping": ts})))
        stamps = []
        sub = b.declare_subscriber("ztest/ts", lambda s: stamps.append(s.timestamp))
        try:
            deadline = time.monotonic() + 5
            while not stamps and time.monotonic() < deadline:
                a.put("ztest/ts", b"x")
                time.sleep(0.02)
        finally:
            sub.undeclare()
            a.close()
            b.close()
        assert stamps, "no sample arrived"
        assert (stamps[0] is not None) is ts


def test_bad_passthrough_key_raises_naming_it():
    with pytest.raises(TransportError, match="no/such/key"):
        build_config(TransportConfig(zenoh={"no/such/key": 1}))
    with pytest.raises(TransportError, match="transport/link/tx/lease"):
        build_config(TransportConfig(zenoh={"transport/link/tx/lease": "soon"}))
    t = ZenohTransport(TransportConfig(zenoh={"bogus_key": True}))
    with pytest.raises(TransportError, match="bogus_key"):
        run(t.start())
    run(t.close())  # safe after a failed start


def test_bad_endpoint_raises_naming_the_key():
    with pytest.raises(TransportError, match="connect/endpoints"):
        build_config(TransportConfig(connect=["nonsense"]))


# ------------------------------------------------------------------ pub/sub


def test_two_peers_exchange_states_in_the_loop_thread():
    async def main():
        async with two_transports() as (a, b):
            loop_thread = threading.get_ident()
            got: list[tuple[str, bytes, float, int, float]] = []
            sent: dict[bytes, float] = {}
            b.subscribe(keys.state(PREFIX, 1), lambda k, p, t: got.append((k, p, t, threading.get_ident(),
                                                                          time.time())))
            a.subscribe(keys.state(PREFIX, 2), lambda k, p, t: got.append((k, p, t, threading.get_ident(),
                                                                          time.time())))
            i = 0

            def tick():
                nonlocal i
                payload = b"state-%d" % i
                sent[payload] = time.time()
                a.publish(keys.state(PREFIX, 1), payload)
                b.publish(keys.state(PREFIX, 2), b"from-b")
                i += 1

            assert await eventually(lambda: {g[0] for g in got} == {keys.state(PREFIX, 1), keys.state(PREFIX, 2)},
                                    tick=tick, step=0.05)
            # 20 Hz for 1 s, then look at what arrived
            got.clear()
            for _ in range(20):
                tick()
                await asyncio.sleep(0.05)

            def from_a():
                return [g for g in got if g[0] == keys.state(PREFIX, 1)]
            assert await eventually(lambda: len(from_a()) >= 18)  # loopback, DROP only under congestion
            for key, payload, t_rx, tid, t_handler in got:
                assert tid == loop_thread
                assert t_rx <= t_handler + 1e-6  # stamped on receipt, before the handler ran
                if key == keys.state(PREFIX, 1):
                    assert payload in sent
                    assert t_rx >= sent[payload]  # ... and after it was sent (the latency is benchmarks' business)
            assert any(p == b"from-b" for _, p, *_ in got)
            assert a.stats["published"] >= 20 and a.stats["publish_errors"] == 0
            assert b.stats["received"] >= 18 and b.stats["callback_errors"] == 0

    run(main())


def test_four_transports_see_each_other_with_a_wildcard():
    async def main():
        ts = [ZenohTransport(c) for c in mesh_configs(4)]
        for t in ts:
            await t.start()
        try:
            seen: list[set[int]] = [set() for _ in ts]
            for i, t in enumerate(ts):
                t.subscribe(keys.all_states(PREFIX), lambda k, p, _t, i=i: seen[i].add(keys.agent_id(k)))

            def tick():
                for i, t in enumerate(ts, start=1):
                    t.publish(keys.state(PREFIX, i), b"s%d" % i)

            assert await eventually(lambda: all(s == {1, 2, 3, 4} for s in seen), timeout=8.0, step=0.05,
                                    tick=tick), seen
        finally:
            for t in ts:
                await t.close()

    run(main())


def test_subscribe_others_hears_every_session_but_its_own():
    """A daemon's all-states subscription without its own STATE: zenoh would hand that back from one of its
    threads, a GIL hand-over and a wake-up of the loop each tick, only for the daemon to drop it."""
    async def main():
        async with two_transports() as (a, b):
            others, every = set(), set()
            a.subscribe_others(keys.all_states(PREFIX), lambda k, p, _t: others.add(keys.agent_id(k)))
            a.subscribe(keys.all_states(PREFIX), lambda k, p, _t: every.add(keys.agent_id(k)))

            def tick():
                a.publish(keys.state(PREFIX, 1), b"from-a")
                b.publish(keys.state(PREFIX, 2), b"from-b")

            assert await eventually(lambda: every == {1, 2}, tick=tick), every
            for _ in range(5):
                tick()
                await asyncio.sleep(0.02)
            assert others == {2}

    run(main())


def test_publish_never_raises_and_counts_errors():
    async def main():
        (c,) = mesh_configs(1)
        t = ZenohTransport(c)
        t.publish("ztest/agent/1/state", b"x")  # not started
        await t.start()
        t.publish("ztest/agent/1/state", b"x")
        t.publish("not//a/valid/key", b"x")  # zenoh rejects the key
        await t.close()
        t.publish("ztest/agent/1/state", b"x")  # closed
        assert t.stats["published"] == 1
        assert t.stats["publish_errors"] == 3

    run(main())


def test_handler_exceptions_are_counted_not_raised():
    async def main():
        (c,) = mesh_configs(1)
        t = ZenohTransport(c)
        await t.start()
        try:
            ok = []

            def bad(k, p, rt):
                raise ValueError("boom")

            t.subscribe("ztest/x", bad)
            t.subscribe("ztest/x", lambda k, p, rt: ok.append(p))
            assert await eventually(lambda: len(ok) >= 3, tick=lambda: t.publish("ztest/x", b"p"))
            assert t.stats["callback_errors"] >= 3
        finally:
            await t.close()

    run(main())


def test_a_direct_subscription_delivers_while_the_loop_is_busy():
    async def main():
        async with two_transports() as (a, b):
            got: list[tuple[bytes, str]] = []
            b.subscribe_direct("ztest/pose", lambda k, p, rt: got.append((p, threading.current_thread().name)))
            a.subscribe("ztest/pose", lambda k, p, rt: None)
            assert await eventually(lambda: got, tick=lambda: a.publish("ztest/pose", b"warm-up"))
            got.clear()
            a.publish("ztest/pose", b"while-busy")
            end = time.monotonic() + 3.0
            while b"while-busy" not in [p for p, _ in got] and time.monotonic() < end:
                time.sleep(0.01)  # the loop thread is busy (a long tick): nothing of the loop's can run
            threads = {p: name for p, name in got}
            assert b"while-busy" in threads
            assert threads[b"while-busy"] != threading.current_thread().name  # zenoh's thread, not the loop's

    run(main())


def test_a_direct_handler_that_raises_is_counted():
    async def main():
        async with two_transports() as (a, b):
            calls = []

            def bad(k, p, rt):
                calls.append(p)
                raise ValueError("boom")

            b.subscribe_direct("ztest/pose", bad)
            assert await eventually(lambda: len(calls) >= 3, tick=lambda: a.publish("ztest/pose", b"p"))
            assert b.stats["callback_errors"] >= 3

    run(main())


def test_subscriber_is_robust_to_a_closed_loop():
    (ca, cb) = mesh_configs(2)
    a, b = ZenohTransport(ca), ZenohTransport(cb)
    got = []

    async def start_a():
        await a.start()
        a.subscribe("ztest/late", lambda k, p, t: got.append(p))

    run(start_a())  # asyncio.run closes this loop; a's session stays open

    async def publish_from_b():
        await b.start()
        try:
            assert await eventually(lambda: a.stats["dropped_loop_closed"] >= 3,
                                    tick=lambda: b.publish("ztest/late", b"x"))
        finally:
            await b.close()

    run(publish_from_b())
    assert got == []  # nothing ran on the dead loop, nothing raised in zenoh's thread
    run(a.close())


# ------------------------------------------------------------------ lifecycle


def test_close_is_idempotent_and_safe_without_start():
    async def main():
        (c,) = mesh_configs(1)
        never = ZenohTransport(c)
        await never.close()
        await never.close()
        t = ZenohTransport(c)
        await t.start()
        t.subscribe("ztest/**", lambda *a: None)
        t.declare_queryable("ztest/q", lambda k, p: b"r")
        t.publish("ztest/a", b"x")
        await asyncio.gather(t.close(), t.close())
        await t.close()
        assert t.session is None
        with pytest.raises(TransportError, match="not open"):
            t.subscribe("ztest/**", lambda *a: None)

    run(main())


def test_async_context_manager_closes():
    async def main():
        (c,) = mesh_configs(1)
        async with ZenohTransport(c) as t:
            assert t.is_open
            t.subscribe("ztest/**", lambda *a: None)
        assert not t.is_open

    run(main())


SUBSCRIBE_AND_EXIT = """
    import asyncio, socket
    from companion.config import TransportConfig
    from companion.transport.zenoh_transport import ZenohTransport

    s = socket.socket(); s.bind(("127.0.0.1", 0)); port = s.getsockname()[1]; s.close()

    async def main():
        t = ZenohTransport(TransportConfig(listen=[f"tcp/127.0.0.1:{port}"]))
        await t.start()
        t.subscribe("ztest/**", lambda k, p, rt: None)
        t.declare_queryable("ztest/q", lambda k, p: b"r")
        t.publish("ztest/a", b"x")
        await asyncio.sleep(0.1)
        if CLOSE:
            await t.close()
        print("done", flush=True)

    asyncio.run(main())
"""


def test_subprocess_with_a_callback_exits_after_close():
    r = python("CLOSE = True\n" + textwrap.dedent(SUBSCRIBE_AND_EXIT), timeout=20)  # a hang: TimeoutExpired
    assert r.returncode == 0, r.stderr
    assert "done" in r.stdout


def test_subprocess_that_forgets_close_still_exits():
    # the interpreter-exit safety net closes the session (and says so)
    r = python("CLOSE = False\n" + textwrap.dedent(SUBSCRIBE_AND_EXIT), timeout=20)
    assert r.returncode == 0, r.stderr
    assert "not closed" in r.stderr


# ------------------------------------------------------------------ client mode / router


def test_client_towards_nothing_raises_with_the_endpoint():
    endpoint = ep(free_port())  # nothing listens there
    t = ZenohTransport(TransportConfig(mode="client", connect=[endpoint]))
    with pytest.raises(TransportError) as e:  # not the TimeoutError of a start that waits on
        run(t.start(), timeout=10)
    assert endpoint in str(e.value)
    assert "client" in str(e.value)
    run(t.close())


def test_client_without_endpoints_is_refused_clearly():
    with pytest.raises(TransportError, match="transport.connect"):
        run(ZenohTransport(TransportConfig(mode="client")).start())


def test_peer_listen_conflict_raises():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(TransportError, match=f"127.0.0.1:{port}"):
            run(ZenohTransport(TransportConfig(listen=[ep(port)])).start())


def _read_line(stream, timeout: float) -> str:
    out: list[str] = []
    th = threading.Thread(target=lambda: out.append(stream.readline()), daemon=True)
    th.start()
    th.join(timeout)
    return out[0] if out else ""


def test_router_subprocess_and_two_clients():
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "companion.transport.router", "--listen", ep(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        line = _read_line(proc.stdout, 10)
        assert line.startswith(f"router listening on {ep(port)}"), (line, proc.poll())

        async def main():
            c1 = ZenohTransport(TransportConfig(mode="client", connect=[ep(port)]))
            c2 = ZenohTransport(TransportConfig(mode="client", connect=[ep(port)]))
            await c1.start()
            await c2.start()
            try:
                got1, got2 = [], []
                c1.subscribe(keys.all_states(PREFIX), lambda k, p, t: got1.append((k, p)))
                c2.subscribe(keys.all_states(PREFIX), lambda k, p, t: got2.append((k, p)))
                c2.declare_queryable(keys.time(PREFIX, 2), lambda k, p: b"pong:" + p)

                def tick():
                    c1.publish(keys.state(PREFIX, 1), b"one")
                    c2.publish(keys.state(PREFIX, 2), b"two")

                assert await eventually(lambda: (keys.state(PREFIX, 2), b"two") in got1
                                        and (keys.state(PREFIX, 1), b"one") in got2, tick=tick, step=0.05)
                replies = await c1.query(keys.time(PREFIX, 2), b"ping", timeout=2.0)
                assert replies == [(keys.time(PREFIX, 2), b"pong:ping")]
            finally:
                await c1.close()
                await c2.close()

        run(main())
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        assert "router stopped" in proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def test_router_refuses_a_taken_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "companion.transport.router", "--listen", ep(port)],
                           capture_output=True, text=True, timeout=20, cwd=ROOT)
    assert r.returncode == 1
    assert f"127.0.0.1:{port}" in r.stderr


# ------------------------------------------------------------------ query


def test_a_query_starts_no_thread_in_the_callers_loop(monkeypatch):
    import threading

    async def main():
        async with two_transports() as (a, b):
            a.declare_queryable(keys.time(PREFIX, 1), lambda k, p: b"one")
            deadline = time.monotonic() + 5
            while not await b.query(keys.time(PREFIX, 1), b"x", timeout=0.5) and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            started = []
            real = threading.Thread.start
            monkeypatch.setattr(threading.Thread, "start", lambda self: (started.append(self.name), real(self))[1])
            replies = [await b.query(keys.time(PREFIX, 1), b"x", timeout=0.5) for _ in range(5)]
            monkeypatch.undo()
            assert replies == [[(keys.time(PREFIX, 1), b"one")]] * 5
            assert started == []  # zenoh's default callback starts one per query, and the loop waits for it

    run(main())


def test_query_queryable_round_trip():
    async def main():
        async with two_transports() as (a, b):
            seen = []
            a.declare_queryable(keys.time(PREFIX, 1), lambda k, p: (seen.append((k, p)), p[::-1])[1])
            b.declare_queryable(keys.time(PREFIX, 2), lambda k, p: b"two")
            b.declare_queryable(keys.time(PREFIX, 3), lambda k, p: None)  # declines to answer

            async def ready():
                return await b.query(keys.time(PREFIX, 1), b"abc", timeout=0.5)

            deadline = time.monotonic() + 5
            replies = await ready()
            while not replies and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
                replies = await ready()
            assert replies == [(keys.time(PREFIX, 1), b"cba")]
            assert seen[-1] == (keys.time(PREFIX, 1), b"abc")

            every = await b.query(f"{PREFIX}/agent/*/time", b"x", timeout=1.0)
            assert sorted(every) == [(keys.time(PREFIX, 1), b"x"), (keys.time(PREFIX, 2), b"two")]

            assert await b.query(keys.time(PREFIX, 9), b"x", timeout=1.0) == []  # nobody serves it
            assert await b.query(keys.time(PREFIX, 3), b"x", timeout=1.0) == []

    run(main())


def test_an_oversized_payload_is_dropped_and_counted_before_it_is_copied():
    from companion.transport.zenoh_transport import MAX_PAYLOAD

    async def main():
        async with two_transports() as (a, b):
            got: list[bytes] = []
            b.subscribe(keys.state(PREFIX, 1), lambda k, p, t: got.append(p))

            def tick():
                a.publish(keys.state(PREFIX, 1), b"small")
                a.publish(keys.state(PREFIX, 1), b"x" * (MAX_PAYLOAD + 1))

            assert await eventually(lambda: b.stats.get("dropped_oversize", 0) >= 3 and b"small" in got,
                                    tick=tick, step=0.05)
            assert all(len(p) <= MAX_PAYLOAD for p in got)

    run(main())


def test_a_latest_subscription_coalesces_a_flood_per_key_and_keeps_the_newest():
    from companion.transport.zenoh_transport import LATEST_BACKLOG

    async def main():
        async with two_transports() as (a, b):
            calls: list[bytes] = []
            b.subscribe(keys.all_states(PREFIX), lambda k, p, t: calls.append(p), latest=True)
            assert await eventually(lambda: bool(calls), tick=lambda: a.publish(keys.state(PREFIX, 1), b"hello"),
                                    step=0.05)
            await asyncio.sleep(0.2)
            calls.clear()
            received0 = b.stats.get("received", 0)
            i = 0
            for _burst in range(10):  # the loop does not run meanwhile
                for _ in range(5000):  # as fast as zenoh takes them (DROP: a loaded machine drops most)
                    a.publish(keys.state(PREFIX, 1), b"%d" % i)
                    i += 1
                last, stable_since, deadline = -1, time.monotonic(), time.monotonic() + 20
                while time.monotonic() < deadline and time.monotonic() - stable_since < 0.5:  # until arrivals stop
                    n = b.stats.get("received", 0)
                    if n != last:
                        last, stable_since = n, time.monotonic()
                    time.sleep(0.02)
                arrived = last - received0
                if arrived > 4 * LATEST_BACKLOG:  # enough past the backlog to coalesce (a loaded CI run: 90 of 5000)
                    break
            assert arrived > 4 * LATEST_BACKLOG
            await asyncio.sleep(0.2)  # now the loop runs what waited for it
            assert len(calls) <= LATEST_BACKLOG + 1  # not one loop call per sample
            assert int(calls[-1]) == max(int(c) for c in calls)  # the newest is handed on last
            assert b.stats.get("coalesced", 0) >= arrived - LATEST_BACKLOG - 1

    run(main())


# ------------------------------------------------------------------ message size limit in zenoh (issue 8)


def test_build_config_caps_the_message_size_zenoh_receives():
    from companion.transport.zenoh_transport import MAX_PAYLOAD, RX_MAX_MESSAGE_SIZE

    conf = build_config(TransportConfig())
    assert json.loads(conf.get_json("transport/link/rx/max_message_size")) == RX_MAX_MESSAGE_SIZE == 2 * MAX_PAYLOAD
    wide = build_config(TransportConfig(zenoh={"transport/link/rx/max_message_size": 1 << 20}))
    assert json.loads(wide.get_json("transport/link/rx/max_message_size")) == 1 << 20  # the passthrough wins


def test_the_router_config_caps_the_message_size_it_receives():
    from companion.transport.router import build_router_config
    from companion.transport.zenoh_transport import RX_MAX_MESSAGE_SIZE

    conf = build_router_config([ep(free_port())])
    assert json.loads(conf.get_json("transport/link/rx/max_message_size")) == RX_MAX_MESSAGE_SIZE


def test_a_routers_queues_hold_a_whole_swarms_tick_burst():
    from companion.transport.router import build_router_config

    q = json.loads(build_router_config([ep(free_port())]).get_json("transport/link/tx/queue"))
    assert q["size"]["data"] == 16
    assert q["size"]["control"] == 2  # the other priorities keep zenoh's defaults
    # and so does the wait before a drop: a longer one lets one slow subscriber hold up the others
    assert q["congestion_control"]["drop"]["wait_before_drop"] == 1000


def test_a_daemons_own_session_never_waits_to_publish():
    q = json.loads(build_config(TransportConfig()).get_json("transport/link/tx/queue"))
    assert q["congestion_control"]["drop"]["wait_before_drop"] == 1000 and q["size"]["data"] == 2  # zenoh's own


def test_state_and_health_are_batched_and_everything_else_is_express():
    from companion import keys
    from companion.transport.zenoh_transport import express

    assert not express(keys.state("lab/swarm", 12)) and not express(keys.health("paper4", 3))
    assert express(keys.cmd("paper4")) and express(keys.mocap("paper4", 3))
    assert express("paper4/agent/3/statex") and express("paper4/ground/health")


def test_zenoh_drops_a_1_mb_message_and_the_link_keeps_delivering_normal_ones():
    """Over the network (shared memory off, as between two drones: on one host zenoh hands large payloads over
    in shared memory, where the limit does not apply) zenoh drops the 1 MB message itself, at defragmentation,
    and keeps the link: our own MAX_PAYLOAD check never sees it."""
    no_shm = {"transport/shared_memory/enabled": False}
    port = free_port()
    ca = TransportConfig(mode="peer", listen=[ep(port)], zenoh=no_shm)
    cb = TransportConfig(mode="peer", listen=[ep(free_port())], connect=[ep(port)], zenoh=no_shm)

    async def main():
        a, b = ZenohTransport(ca), ZenohTransport(cb)
        await a.start()
        await b.start()
        try:
            got: list[bytes] = []
            b.subscribe(keys.state(PREFIX, 1), lambda k, p, t: got.append(p))
            key = keys.state(PREFIX, 1)
            assert await eventually(lambda: b"before" in got, tick=lambda: a.publish(key, b"before"), step=0.05)
            for _ in range(3):
                a.publish(key, b"x" * 1_000_000)
            assert await eventually(lambda: b"after" in got, tick=lambda: a.publish(key, b"after"), step=0.05)
            await asyncio.sleep(0.3)  # anything still on the way
            assert {len(p) for p in got} <= {len(b"before"), len(b"after")}
            assert b.stats.get("dropped_oversize", 0) == 0  # zenoh dropped it, not our callback
            assert a.stats["publish_errors"] == 0
        finally:
            await a.close()
            await b.close()

    run(main())
