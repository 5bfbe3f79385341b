"""The multi-process harness with two routers: losing one (SIGKILL, or hung by SIGSTOP) while a small swarm flies."""

from __future__ import annotations

import asyncio
import signal
import socket
import time

import pytest

from companion import keys, wire
from companion.record import read_record
from sim_harness.swarm import Swarm, daemon_log_facts, subset, to_formation
from tests.companion.daemon_harness import make_config


def run(coro, timeout=120):
    return asyncio.run(asyncio.wait_for(coro, timeout))


@pytest.fixture
def two_router_swarm(tmp_path):
    made = []

    def make(n=2, **kw):
        s = Swarm(subset(make_config(), n), tmp_path / f"swarm{len(made)}", tls=False, routers=2, **kw)
        made.append(s)
        return s
    yield make
    for s in made:
        s.close()


class Listener:
    """What a peer of the swarm hears: each agent's STATE samples (k) and their arrival times, stamped in zenoh's
    callback thread (a session like a daemon's: the transport section of the swarm's config, as the ground)."""

    def __init__(self, swarm: Swarm):
        from companion.ctl import _transport

        self.prefix = swarm.cfg.transport.key_prefix or swarm.cfg.swarm
        self.transport = _transport(swarm.load(), None)
        self.arrivals: dict[int, list[tuple[float, int]]] = {}

    def on_state(self, key, payload, recv):
        msg, _ = wire.safe_decode(wire.Kind.STATE, payload, expected_id=keys.agent_id(key))
        if msg is not None:
            self.arrivals.setdefault(msg.sender, []).append((recv, msg.k))

    def gaps(self, t0: float, t1: float) -> dict:
        """Per agent, of the samples heard from t0 to t1: the longest run of samples (k) never heard between two
        heard ones, the samples missing, and the samples heard. Counted in the sender's samples, not in this
        process's arrival times (which a loaded machine stretches)."""
        out = {}
        for j, arr in self.arrivals.items():
            ks = sorted({k for t, k in arr if t0 <= t < t1})
            out[j] = {"gap_samples": max((b - a - 1 for a, b in zip(ks, ks[1:])), default=0),
                      "missing": (ks[-1] - ks[0] + 1 - len(ks)) if ks else 0, "samples": len(ks)}
        return out


def fly_through_a_router_kill(swarm: Swarm, victim: int, sig=signal.SIGKILL, before: float = 3.0,
                              after: float = 4.0):
    """Formation, ``before`` s of it, router ``victim`` killed (``sig``: SIGKILL, or SIGSTOP: hung), ``after`` s
    more, then SIGTERM (the agents land and exit). Returns the time of the kill and what a listening peer heard."""
    swarm.start()
    listener = Listener(swarm)

    async def go() -> float:
        await to_formation(swarm, lead=1.0)
        async with listener.transport:
            listener.transport.subscribe(keys.all_states(listener.prefix), listener.on_state)
            await asyncio.sleep(before)
            t_kill = time.time()
            swarm.kill_router(victim, sig)
            await asyncio.sleep(after)
        return t_kill
    t_kill = run(go())
    swarm.signal_all(signal.SIGTERM)
    assert swarm.wait_exit(30) == {i: 0 for i in swarm.agents}
    return t_kill, listener


# a hung router (SIGSTOP: its links stay open and forward nothing) is the harder case; a killed one is
# `sim-harness faults --case router_failover`
@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGSTOP], ids=["hung"])
def test_losing_a_router_leaves_peer_daemons_hearing_each_other(two_router_swarm, sig):
    s = two_router_swarm()
    t_kill, listener = fly_through_a_router_kill(s, victim=0, sig=sig)  # the first router in every connect list
    for i in s.agents:
        transitions = daemon_log_facts(s.out / f"agent{i}.log")["transitions"]
        tail = [t.split(":")[0] for t in transitions[-3:]]
        # SIGTERM reaches the daemons one after the other: the last may see the first land and hover (PeerHold)
        assert tail[0] in ("FORMATION -> LANDING", "HOVER -> LANDING"), transitions
        assert tail[1:] == ["LANDING -> LANDED", "LANDED -> CONNECTED"], transitions
        assert all("PeerHold" in t and "LANDING" in t for t in transitions if t.startswith("FORMATION -> HOVER"))
        assert not [t for t in transitions if "HOLD" in t or "Network" in t], transitions
        log = (s.out / f"agent{i}.log").read_text()
        assert "lost: nothing heard for" not in log and "the network or the router is down" not in log
    for rec in (read_record(p) for p in s.records()):  # every formation tick steered by its in-neighbours
        after = [tk for tk in rec.ticks if tk.get("mode") == "FORMATION" and tk["t"] > t_kill]
        assert len(after) > 40
        assert all(nb["used"] for tk in after for nb in tk.get("neighbours") or ()), "an edge went stale"
    heard = listener.gaps(t_kill, t_kill + 3.0)
    assert set(heard) == set(s.agents)
    for j, g in heard.items():  # no run of lost samples as long as the neighbour timeout
        assert g["samples"] > 0 and g["gap_samples"] < s.cfg.safety.neighbour_timeout / s.cfg.T, (j, g)


def test_a_real_time_priority_out_of_range_is_refused_naming_the_range():
    from sim_harness.swarm import check_realtime

    with pytest.raises(ValueError, match=r"real-time priority 0: SCHED_FIFO priorities are 1\.\.99"):
        check_realtime(0)


def test_the_daemons_run_at_the_real_time_priority_asked_for(tmp_path):
    """As companion@.service's CPUSchedulingPolicy=fifo: set in the child before exec."""
    import os
    import stat

    from sim_harness.swarm import check_realtime

    try:
        check_realtime(10)
    except ValueError as exc:
        pytest.skip(str(exc))
    fake = tmp_path / "python"  # stands in for the interpreter: reports its own scheduling and exits
    fake.write_text("#!/bin/sh\nexec python3 -c 'import os; print(os.sched_getscheduler(0), "
                    "os.sched_getparam(0).sched_priority)'\n")
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    swarm = Swarm(make_config(), tmp_path / "out", python=str(fake), rt_priority=10, tls=False)
    try:
        swarm.start_agent(1).wait(30)
    finally:
        swarm.close()
    assert (tmp_path / "out" / "agent1.log").read_text().split() == [str(os.SCHED_FIFO), "10"]


def test_the_router_runs_at_the_daemons_real_time_priority(tmp_path):
    """It stands in for the ground's zenohd, which the drones' daemons cannot starve (nor SITL's bridge)."""
    import os
    import stat

    from sim_harness.swarm import check_realtime

    try:
        check_realtime(10)
    except ValueError as exc:
        pytest.skip(str(exc))
    stand_in = tmp_path / "router.py"  # listens where the router would, reports its own scheduling, and exits
    stand_in.write_text("import os, socket, sys, time\n"
                        "port = int(sys.argv[sys.argv.index('--listen') + 1].rsplit(':', 1)[1])\n"
                        "print(os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, flush=True)\n"
                        "s = socket.create_server(('127.0.0.1', port)); time.sleep(2)\n")
    fake = tmp_path / "python"
    fake.write_text(f"#!/bin/sh\nexec python3 {stand_in} \"$@\"\n")
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    swarm = Swarm(make_config(), tmp_path / "out", python=str(fake), rt_priority=10, tls=False)
    try:
        swarm.start_router().wait(30)
    finally:
        swarm.close()
    assert (tmp_path / "out" / "router.log").read_text().split() == [str(os.SCHED_FIFO), "10"]


def test_the_harness_picks_listener_ports_below_the_ephemeral_range():
    from sim_harness.swarm import LISTEN_PORTS, _ephemeral_low, free_port

    ports = {free_port() for _ in range(20)}
    assert all(LISTEN_PORTS[0] <= p < min(LISTEN_PORTS[1] + 1, _ephemeral_low()) for p in ports)
    for p in ports:  # and each one is free for the router to bind
        with socket.socket() as s:
            s.bind(("127.0.0.1", p))
