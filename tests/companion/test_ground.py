"""The ground heartbeat (companion.ground): what it sends, how often, and from its own thread over real zenoh."""

import asyncio
import time

from companion import keys, wire
from companion.config import TransportConfig
from companion.ground import GroundHeartbeat, HeartbeatThread, heartbeat
from companion.transport.memory import MemoryBus
from companion.transport.zenoh_transport import ZenohTransport
from tests.ports import free_port


def run(coro, timeout: float = 20.0):
    return asyncio.run(asyncio.wait_for(coro, timeout))


class Recorder:
    def __init__(self):
        self.got: list[tuple[str, bytes]] = []

    def __call__(self, key, payload, _recv):
        self.got.append((key, payload))


def test_a_heartbeat_is_a_health_from_sender_0_on_the_ground_key():
    async def go():
        bus = MemoryBus()
        ground, agent = bus.transport("ground"), bus.transport("agent1")
        await ground.start()
        await agent.start()
        rec = Recorder()
        agent.subscribe(keys.ground("lab"), rec)
        GroundHeartbeat(ground, "lab").beat()
        await asyncio.sleep(0.1)
        await ground.close()
        await agent.close()
        return rec.got
    got = run(go())
    assert len(got) == 1
    key, payload = got[0]
    msg = wire.decode(wire.Kind.HEALTH, payload, expected_id=0)
    assert key == "lab/ground/health" and msg.sender == 0 and msg.edges == ()


def test_tick_publishes_once_a_period():
    now = [100.0]
    sent = []

    class Tr:
        def publish(self, key, payload):
            sent.append(key)

    hb = GroundHeartbeat(Tr(), "lab", period=1.0, clock=lambda: now[0])
    ticks = []
    for _ in range(25):  # 2.5 s in steps of 0.1 s
        ticks.append(hb.tick())
        now[0] += 0.1
    assert sum(ticks) == 3 and ticks[0] and len(sent) == 3


def test_the_heartbeat_context_publishes_only_while_the_block_runs():
    async def go():
        bus = MemoryBus()
        ground, agent = bus.transport("ground"), bus.transport("agent1")
        await ground.start()
        await agent.start()
        rec = Recorder()
        agent.subscribe(keys.ground("lab"), rec)
        async with heartbeat(ground, "lab", period=0.05):
            for _ in range(100):
                if len(rec.got) >= 3:
                    break
                await asyncio.sleep(0.02)
        during = len(rec.got)
        await asyncio.sleep(0.2)
        after = len(rec.got)
        async with heartbeat(ground, "lab", enabled=False):
            await asyncio.sleep(0.2)
        await ground.close()
        await agent.close()
        return during, after, len(rec.got)
    during, after, disabled = run(go())
    assert during >= 3 and after == during and disabled == after


def test_the_heartbeat_thread_publishes_over_zenoh_until_stopped():
    port = free_port()
    listener = ZenohTransport(TransportConfig(mode="peer", listen=[f"tcp/127.0.0.1:{port}"]))
    thread = HeartbeatThread(ZenohTransport(TransportConfig(mode="peer", connect=[f"tcp/127.0.0.1:{port}"],
                                                            listen=["tcp/127.0.0.1:0"])), "lab", period=0.1)
    rec = Recorder()

    async def go():
        await listener.start()
        try:
            listener.subscribe(keys.ground("lab"), rec)
            thread.start()
            assert await asyncio.get_running_loop().run_in_executor(None, thread.ready.wait, 10.0)
            assert thread.error is None
            end = time.monotonic() + 10.0
            while len(rec.got) < 3 and time.monotonic() < end:
                await asyncio.sleep(0.05)
            await asyncio.get_running_loop().run_in_executor(None, thread.stop)
            stopped = len(rec.got)
            await asyncio.sleep(0.3)
            return stopped, len(rec.got)
        finally:
            thread.stop()
            await listener.close()
    stopped, later = run(go(), 30.0)
    assert stopped >= 3 and later == stopped
    assert not thread.is_alive() and not thread.transport.is_open
