"""The daemon's behaviour, in this process: real Daemon objects, sim vehicles, the memory transport."""

import asyncio
import logging
import math
import re

import numpy as np
import pytest

from companion import keys, runtime, wire
from companion.vehicle.base import AutopilotMode
from companion.transport.memory import MemoryBus
from tests.companion.daemon_harness import Fleet, make_config, now, sim_vehicle, with_subscribe
from tests.companion.virtual_time import VirtualClock



def run(coro):
    """On virtual time: the fleet's clocks, sleeps and timeouts take no wall-clock time (daemon_harness.Fleet)."""
    return VirtualClock().run(asyncio.wait_for(coro, 300))


NAMES = ("agent1", "agent2", "agent3", "agent4", "ground")


def _silence(bus: MemoryBus, name: str) -> None:
    """Nobody else on the bus hears ``name`` any more."""
    for other in NAMES:
        if other != name:
            bus.set_link(name, other, drop=1.0)


def test_four_daemons_take_off_fly_the_formation_and_land():
    async def go():
        cfg = make_config()
        async with Fleet(cfg) as f:
            await f.takeoff()
            for d in f.daemons.values():
                assert d.vehicle.state().position[2] == pytest.approx(0.5, abs=0.06)
            await f.start()
            df0 = f.formation_error()
            await asyncio.sleep(8.0)
            assert f.formation_error() < 0.1 * df0
            d1 = f.daemons[1]
            edges = d1.neighbours.edges(d1.clock.k_now() - 1, d1.ctrl.in_neighbours(d1.clock.k_now() - 1 - d1.ctrl.k0),
                                        now())
            assert edges and all(e.used for e in edges)
            f.cmd(wire.Command.LAND)
            await f.until(lambda: all(p in ("LANDED", "CONNECTED") for p in f.phases().values()), 10, "landed")
            for d in f.daemons.values():
                assert not d.vehicle.state().armed
    run(go())


def test_measured_tau_matches_an_injected_delay():
    async def go():
        cfg = make_config()
        bus = MemoryBus()
        bus.set_link("agent2", "agent1", delay=0.1)
        async with Fleet(cfg, bus=bus) as f:
            await f.formation()
            await asyncio.sleep(2.0)
            d1 = f.daemons[1]
            link = d1.neighbours.links[2]
            delays = np.array(link.delays)[-20:]
            undelayed = np.array(d1.neighbours.links[4].delays)[-20:]
            # the link's 100 ms: on virtual time no loop runs late, so within a sample of it however loaded
            assert np.all(delays >= 0.0995) and np.median(delays) <= 0.1 + cfg.T, delays
            k = d1.clock.k_now()
            stats = link.stats(cfg.T, k, True)
            assert 99.5 <= stats.mean_ms <= 1e3 * (0.1 + cfg.T)
            # 100 ms = 2 samples, +1 between ticks until the gather window of the next
            assert k - link.newest_at(k).k in (2, 3, 4)
            assert np.median(undelayed) < 0.01
            # the undelayed link, delivered by the same loop over the same second, measures the 100 ms less
            assert np.median(undelayed) + 0.05 < np.median(delays), (undelayed, delays)
    run(go())


def test_the_tick_compute_time_leaves_out_the_wait_for_the_neighbours_sample_k():
    async def go():
        cfg = make_config()
        bus = MemoryBus()
        bus.set_link("agent4", "agent1", delay=0.006)  # inside the gather window (0.2 T = 10 ms); agent 1 hears 4
        async with Fleet(cfg, bus=bus) as f:
            await f.formation()
            d1 = f.daemons[1]
            d1.stats.compute.clear()
            d1.stats.gather.clear()
            d1.stats.cpu.clear()
            await asyncio.sleep(2.0)
            waits, compute = np.array(d1.stats.gather), np.array(d1.stats.compute)
            # on virtual time the tick itself takes no time: all of it is the wait for agent 4's sample k
            assert len(waits) >= 30 and np.max(waits) == pytest.approx(0.006, abs=1e-3)
            assert np.max(compute) < 1e-3
            cpu = np.array(d1.stats.cpu)  # real CPU time, per tick, without what the loop ran during the wait
            assert len(cpu) == len(compute) and np.all(cpu >= 0) and np.median(cpu) < 0.05
            summary = d1.stats.summary()
            assert summary["gather_ms"]["p99"] == pytest.approx(6.0, abs=1.0) and summary["compute_ms"]["p99"] < 1.0
    run(go())


def test_edge_drops_above_tau_max_and_comes_back():
    async def go():
        cfg = make_config()
        bus = MemoryBus()
        async with Fleet(cfg, bus=bus) as f:
            await f.formation()
            await asyncio.sleep(0.5)
            d2 = f.daemons[2]  # in G2 agent 2 hears 1 and 3; in G1 and G3 it hears 1

            def edge(why_ok=True):
                k = d2.clock.k_now()
                es = {e.j: e for e in d2.neighbours.edges(k, {1: 1.0}, now())}
                return es[1]
            assert edge().used
            bus.set_link("agent1", "agent2", delay=0.25)  # 5 samples > tau_max = 3
            await f.until(lambda: not edge().used and edge().why == "tau > tau_max", 3, "edge dropped")
            assert f.phases()[2] == "FORMATION"
            bus.set_link("agent1", "agent2", delay=0.0)
            await f.until(lambda: edge().used, 3, "edge back")
    run(go())


def test_a_lost_neighbour_on_the_ground_loses_its_edge_while_the_formation_goes_on():
    async def go():
        cfg = make_config()
        bus = MemoryBus()
        async with Fleet(cfg, bus=bus) as f:
            for i in (1, 2, 3):  # agent 4 stays on the ground (one last heard in the air holds the others)
                f.cmd(wire.Command.TAKEOFF, target=i, arg=cfg.vehicle.takeoff_altitude)
            await f.until_phase("HOVER", 10, ids=[1, 2, 3])
            epoch = now() + 0.5
            f.cmd(wire.Command.START, epoch=math.ceil(epoch / cfg.T) * cfg.T)
            await f.until_phase("FORMATION", 5, ids=[1, 2, 3])
            await asyncio.sleep(1.0)
            _silence(bus, "agent4")
            d1 = f.daemons[1]
            await f.until(lambda: d1.neighbours.edges(d1.clock.k_now(), {4: 1.0}, now())[0].why == "stale",
                          3, "stale edge")
            await asyncio.sleep(0.5)
            assert [f.phases()[i] for i in (1, 2, 3)] == ["FORMATION"] * 3
    run(go())


def _bad_states():
    good = wire.State(sender=2, seq=1, send_time=now(), k=10, meas_time=now(), dim=2,
                      position=(0.1, 0.2, 0.0), velocity=(0.0, 0.0, 0.0), mode=wire.FlightMode.FORMATION)
    raw = bytearray(good.encode())
    nan = bytearray(raw)
    nan[35:43] = np.float64(np.nan).tobytes()
    version = bytearray(raw)
    version[2] = 9
    wrong_id = wire.State(sender=3, seq=1, send_time=now(), k=10, meas_time=now(), dim=2,
                          position=(0.1, 0.2, 0.0), velocity=(0.0, 0.0, 0.0)).encode()
    future = wire.State(sender=2, seq=2, send_time=now() + 30, k=10, meas_time=now() + 30, dim=2,
                        position=(0.1, 0.2, 0.0), velocity=(0.0, 0.0, 0.0)).encode()
    return {"short": bytes(raw[:40]), "nonfinite": bytes(nan), "version": bytes(version),
            "id_mismatch": wrong_id, "future": future, "magic": b"garbage" * 12, "empty": b""}


def test_malformed_messages_are_counted_and_dropped_while_the_loop_keeps_its_rate():
    async def go():
        cfg = make_config()
        async with Fleet(cfg, ids=[1]) as f:
            d = f.daemons[1]
            bad = _bad_states()
            k0, ticks0 = d.clock.k_now(), d.stats.ticks
            for _ in range(50):
                for payload in bad.values():
                    f.ground.publish(keys.state(f.prefix, 2), payload)
                f.ground.publish(keys.cmd(f.prefix), b"\x00" * 7)
                await asyncio.sleep(0.02)
            ticked, samples = d.stats.ticks - ticks0, d.clock.k_now() - k0
            counts = d.drops.as_dict()
            for reason in ("short", "nonfinite", "version", "id_mismatch", "future", "magic"):
                assert counts.get(reason, 0) >= 1, (reason, counts)  # the first of each fits in the burst
            assert counts.get("rate_limited", 0) > 0  # 350 a second on agent 2's key: most never decoded
            assert sum(counts.values()) >= 50 * (len(bad) + 1), counts  # and every one counted
            # the loop ticked on through the flood, every sample (on virtual time a loaded machine misses none;
            # the loop's own rate on the wall clock is benchmarks' business)
            assert samples > 10 and ticked >= samples - 1, (ticked, samples)  # samples: a second and more
            assert 2 not in d.neighbours.links or d.neighbours.links[2].received == 0
    run(go())


def test_commands_from_anyone_but_the_ground_are_ignored():
    async def go():
        async with Fleet(make_config(), ids=[1]) as f:
            f.cmd(wire.Command.TAKEOFF, sender=3, arg=0.5)
            await asyncio.sleep(0.5)
            assert f.phases()[1] == "CONNECTED"
            assert f.daemons[1].drops.get("cmd_not_from_ground") >= 1
    run(go())


def test_mocap_loss_holds_then_lands():
    async def go():
        async with Fleet(make_config()) as f:
            await f.formation()
            f.fault(1, "mocap_off")
            await f.until_phase("HOLD", 2, ids=[1])
            await f.until_phase("FAILSAFE_LAND", 3, ids=[1])
            await f.until(lambda: f.phases()[1] in ("LANDED", "CONNECTED"), 10, "landed")
            assert not f.daemons[1].vehicle.state().in_air
            assert all(f.phases()[i] == "HOVER" for i in (2, 3, 4))  # they stopped for it (PeerHold)
    run(go())


def test_mocap_back_within_the_timeout_returns_to_hover_not_formation():
    async def go():
        cfg = make_config(mocap_land_after=5.0)
        async with Fleet(cfg, ids=[1]) as f:
            await f.formation()
            f.fault(1, "mocap_off")
            await f.until_phase("HOLD", 2)
            f.fault(1, "mocap_on")
            await f.until_phase("HOVER", 2)
    run(go())


def test_pilot_takeover_stands_down_and_sends_nothing():
    async def go():
        async with Fleet(make_config(), ids=[1]) as f:
            await f.formation()
            v = f.daemons[1].vehicle
            f.fault(1, "pilot_takeover")
            await f.until_phase("STANDDOWN", 4)  # takeovers count from 2 s after our own mode command
            n = v.setpoints_received
            await asyncio.sleep(0.5)
            assert v.setpoints_received == n
            assert v.state().mode.value == "manual"
    run(go())


def test_vehicle_link_loss_leaves_the_autopilot_in_charge_then_lands_on_recovery():
    async def go():
        async with Fleet(make_config(), ids=[1]) as f:
            await f.formation()
            v = f.daemons[1].vehicle
            f.fault(1, "link_loss")
            await f.until_phase("FAILSAFE_LAND", 2)
            assert f.daemons[1].sm.link_lost
            f.fault(1, "link_restore")
            await f.until(lambda: v.state().mode.value == "land", 3, "LAND re-issued")
    run(go())


def test_offboard_refused_stays_in_hover_with_the_reason():
    async def go():
        cfg = make_config()
        v = sim_vehicle(cfg, 1, refuse_offboard=True)
        async with Fleet(cfg, ids=[1], vehicles={1: v}) as f:
            await f.takeoff()
            epoch = now() + 0.5
            f.cmd(wire.Command.START, epoch=math.ceil(epoch / cfg.T) * cfg.T)
            await f.until(lambda: f.daemons[1].sm.offboard_refusal is not None, 5, "refusal recorded")
            await f.until_phase("HOVER", 2)
            assert "refused" in str(f.daemons[1].sm.offboard_refusal)
            assert v.state().mode.value == "hold"
    run(go())


def test_geofence_breach_holds_then_lands():
    async def go():
        cfg = make_config()
        cfg = cfg.model_copy(update={"safety": cfg.safety.model_copy(update={
            "geofence": cfg.safety.geofence.model_copy(update={"min": [-0.9, -5.0, 0.0], "max": [5.0, 5.0, 3.0]})})})
        async with Fleet(cfg, ids=[1]) as f:  # agent 1 alone: its circle point reaches x = -1
            await f.formation()
            await f.until_phase("HOLD", 10)
            await f.until_phase("FAILSAFE_LAND", 3)
    run(go())


def test_stalled_loop_still_gives_the_vehicle_a_safe_setpoint():
    async def go():
        async with Fleet(make_config(), ids=[1]) as f:
            await f.formation()
            await asyncio.sleep(0.5)
            d = f.daemons[1]
            seen = []

            def spy():
                seen.append(np.array(d.vehicle._sp_v))
            orig = d.vehicle.safe_setpoint_threadsafe
            d.vehicle.safe_setpoint_threadsafe = lambda: (orig(), spy())
            f.fault(1, "stall")  # blocks the loop thread for 1 s
            await f.until_phase("HOLD", 4)
            assert seen and np.allclose(seen[0], 0.0)
    run(go())


def test_kill_cuts_the_motors_from_formation():
    async def go():
        async with Fleet(make_config(), ids=[1]) as f:
            await f.formation()
            f.cmd(wire.Command.KILL)
            await f.until_phase("KILLED", 2)
            assert not f.daemons[1].vehicle.state().armed
    run(go())


def test_shutdown_in_the_air_lands_before_exiting():
    async def go():
        cfg = make_config()
        bus = MemoryBus()
        f = Fleet(cfg, ids=[1], bus=bus)
        await f.ground.start()
        d = f.daemons[1]
        task = asyncio.create_task(d.run())
        await f.until(lambda: d.stats.ticks > 2, 5)
        await f.takeoff()
        runtime.on_signal(d)
        await f.until_phase("LANDING", 2)
        code = await asyncio.wait_for(task, 15)
        assert code == 0
        assert not d.vehicle.state().in_air
        await f.ground.close()
    run(go())


def test_set_formation_blends_into_the_new_shape():
    async def go():
        cfg = make_config()
        async with Fleet(cfg) as f:
            await f.formation()
            f.cmd(wire.Command.SET_FORMATION, epoch=now() + 0.2, payload="{type: polygon, radius: 1.5, rotation_rate: 0.5}")
            await asyncio.sleep(5.0)
            d1 = f.daemons[1]
            kappa = d1.clock.k_now() - d1.ctrl.k0
            from companion.core.formation import polygon, sample
            want = sample(polygon(4, 1.5, rotation_rate=0.5), [kappa], cfg.T).hp[0]
            got = sample(d1.ctrl.formation, [kappa], cfg.T).hp[0]
            np.testing.assert_allclose(got, want, atol=1e-9)
            assert set(f.phases().values()) == {"FORMATION"}
            assert f.formation_error() < 0.5
    run(go())


def test_bad_set_formation_is_rejected_and_the_formation_kept():
    async def go():
        async with Fleet(make_config(), ids=[1]) as f:
            before = f.daemons[1].ctrl.formation
            f.cmd(wire.Command.SET_FORMATION, payload="{type: offsets, offsets: [[0, 0]]}")
            await asyncio.sleep(0.3)
            assert f.daemons[1].ctrl.formation is before
    run(go())


def test_a_peer_clock_offset_is_measured_and_warned_about(caplog):
    async def go():
        cfg = make_config()
        bus = MemoryBus()
        f = Fleet(cfg, ids=[1, 2], bus=bus)
        f.daemons[2] = type(f.daemons[1])(cfg, 2, transport=bus.transport("agent2b"),
                                          clock=lambda: now() + 0.03)
        async with f:
            await f.until(lambda: 2 in f.daemons[1].clocks.sync.offsets(), 6, "offset estimate")
            offset, delay, _ = f.daemons[1].clocks.sync.offsets()[2]
            assert offset == pytest.approx(0.03, abs=0.003)
            assert f.daemons[1].clocks.worst() == pytest.approx(0.03, abs=0.003)
            await f.until(lambda: any("clock of agent 2 is off by +" in r.getMessage() for r in caplog.records),
                          6, "the warning")
    import logging

    with caplog.at_level(logging.WARNING, logger="companion.timesync"):
        run(go())


def test_an_exception_in_a_tick_lands_and_the_loop_keeps_ticking():
    async def go():
        async with Fleet(make_config(), ids=[1]) as f:
            await f.formation()
            d = f.daemons[1]

            def broken(*a, **k):
                raise RuntimeError("injected bug")
            d.ctrl.formation_setpoint = broken
            await f.until_phase("FAILSAFE_LAND", 2)
            ticks = d.stats.ticks
            await f.until(lambda: d.stats.ticks >= ticks + 8, 10, "ticks after the exception")
            await f.until(lambda: not d.vehicle.state().in_air, 10, "on the ground")
    run(go())


def test_an_exception_from_the_ticker_lands_and_the_loop_keeps_ticking(monkeypatch):
    from companion.clock import Ticker

    broken = {"on": False}
    real_next = Ticker.next

    async def next_or_raise(self):
        if broken["on"]:
            raise RuntimeError("injected scheduler bug")
        return await real_next(self)

    monkeypatch.setattr(Ticker, "next", next_or_raise)

    async def go():
        async with Fleet(make_config(), ids=[1]) as f:
            await f.formation()
            d = f.daemons[1]
            broken["on"] = True
            await f.until_phase("FAILSAFE_LAND", 2)
            ticks = d.stats.ticks
            await f.until(lambda: d.stats.ticks >= ticks + 5, 10, "ticks after the exception")
            await f.until(lambda: not d.vehicle.state().in_air, 10, "on the ground")
            assert not f.tasks[1].done()
    run(go())


def test_zenoh_mocap_poses_in_optitrack_frame_become_the_enu_state():
    async def go():
        cfg = make_config()
        cfg = cfg.model_copy(update={"mocap": cfg.mocap.model_copy(update={"driver": "zenoh"})})
        async with Fleet(cfg, ids=[1]) as f:
            d = f.daemons[1]
            heard = []
            f.ground.subscribe(keys.state(f.prefix, 1), lambda k, p, t: heard.append(wire.decode(wire.Kind.STATE, p)))
            seq = wire.SeqCounter()
            for n in range(20):
                t = now()
                m = wire.Mocap(sender=1, seq=seq.next(wire.Kind.MOCAP), send_time=t, frame=wire.Frame.OPTITRACK_YUP,
                               meas_time=t, position=(0.5, 1.5, -1.0), quaternion=(1.0, 0.0, 0.0, 0.0))
                f.ground.publish(keys.mocap(f.prefix, 1), m.encode())
                forged = wire.Mocap(sender=2, seq=n, send_time=t, frame=wire.Frame.ENU, meas_time=t,
                                    position=(9.0, 9.0, 9.0), quaternion=(1.0, 0.0, 0.0, 0.0))
                f.ground.publish(keys.mocap(f.prefix, 1), forged.encode())
                await asyncio.sleep(0.05)
            assert heard, "no state published"
            np.testing.assert_allclose(heard[-1].position[:2], [0.5, 1.0])  # ENU x, y; axes = 2
            assert d.drops.get("id_mismatch") >= 10
    run(go())


def test_vehicles_that_start_at_one_point_may_spread_but_not_close_in_again():
    """Simulated PX4 instances can spawn at one point: separation counts once a pair has been apart."""
    async def go():
        cfg = make_config(min_separation=0.3)
        vehicles = {i: sim_vehicle(cfg, 1) for i in (1, 2)}  # both at agent 1's home
        async with Fleet(cfg, ids=[1, 2], vehicles=vehicles) as f:
            await f.formation()
            await asyncio.sleep(3.0)
            assert set(f.phases().values()) == {"FORMATION"}
            d1 = f.daemons[1]
            assert 2 in d1.separation._armed  # they spread out to their circle points
            # agent 2 stops where it is, still in formation; agent 1's formation point goes onto it
            p2 = f.daemons[2].vehicle.state().position
            still = type(d1.ctrl.formation)(np.array([[p2[0], p2[1]], [p2[0], p2[1]], [3.0, 0.0], [0.0, -3.0]]))
            d1.ctrl.formation = f.daemons[2].ctrl.formation = still
            await f.until(lambda: f.phases()[1] == "HOLD", 8, "separation hold")
    run(go())


def test_a_daemon_started_with_the_vehicle_in_the_air_holds_and_can_land_it():
    async def go():
        cfg = make_config()
        v = sim_vehicle(cfg, 1)
        p = v.home + np.array([0.0, 0.0, 1.0])
        v.hover_at(p)  # flying, as after a daemon restart in flight
        async with Fleet(cfg, ids=[1], vehicles={1: v}) as f:
            await f.until_phase("HOLD", 3)
            assert v.state().mode.value == "hold"
            # through the state machine's own row, recorded in its history
            sm = f.daemons[1].sm
            assert [(t.source.name, t.target.name, type(t.event).__name__) for t in sm.history[:2]] == [
                ("BOOT", "CONNECTED", "VehicleConnected"), ("CONNECTED", "HOLD", "ConnectedInAir")]
            assert sm.expected_modes == {AutopilotMode.HOLD}
            f.cmd(wire.Command.LAND)
            await f.until(lambda: not v.state().in_air and not v.state().armed, 10, "landed")
    run(go())


def test_reference_mode_flies_the_formation_on_the_realistic_vehicle_and_records_the_reference():
    async def go():
        cfg = make_config()
        cfg = cfg.model_copy(update={
            "vehicle": cfg.vehicle.model_copy(update={"plant": "realistic"}),
            "control": cfg.control.model_copy(update={"mode": "reference"}),
        })
        async with Fleet(cfg) as f:
            await f.takeoff()
            await f.start()
            df0 = f.formation_error()
            await asyncio.sleep(8.0)
            assert f.formation_error() < 0.4 * df0  # real-time ticks on a shared machine: not the simulator's 0.02
            d1 = f.daemons[1]
            r_p, r_v = d1.ctrl._ref
            p = d1.mocap.latest().position[:2]
            assert np.linalg.norm(r_p - p) <= cfg.control.anchor + 1e-9  # (R3)
    run(go())


class _TickLog:
    """A recorder that keeps the ticks in memory."""

    def __init__(self):
        self.ticks = []

    def tick(self, **fields):
        self.ticks.append(fields)

    def event(self, *args):
        pass

    def health(self, *args):
        pass

    def close(self):
        pass


def test_inject_makes_each_edge_use_the_neighbours_sample_tau_ij_old():
    async def go():
        cfg = make_config()
        cfg = cfg.model_copy(update={"delays": cfg.delays.model_copy(update={"inject": True})})
        logs = {i: _TickLog() for i in range(1, cfg.n + 1)}
        async with Fleet(cfg, recorders=logs) as f:
            await f.formation()
            await asyncio.sleep(3.0)  # G1 then G2: every agent hears at least one neighbour
            tau = f.daemons[1].sc.tau
        seen = {}
        for i, log in logs.items():
            for tk in log.ticks:
                for nb in tk.get("neighbours", []):
                    if nb["used"]:
                        want = int(tau[i - 1, nb["id"] - 1])
                        assert nb["tau_injected"] == want and nb["tau"] == tk["k"] - nb["k"] >= want
                        seen.setdefault((i, nb["id"]), []).append(nb["tau"])
        assert {(1, 4), (2, 1), (4, 3)} <= set(seen)  # tau_14 = 3, tau_21 = 1, tau_43 = 2
        for (i, j), taus in seen.items():  # the memory bus adds nothing: most ticks use exactly tau_ij
            assert np.median(taus) == tau[i - 1, j - 1], (i, j, taus)
    run(go())


def test_a_lost_neighbour_is_logged_once_and_flagged_in_health(caplog):
    async def go():
        cfg = make_config()
        bus = MemoryBus()
        async with Fleet(cfg, bus=bus) as f:
            await f.formation()
            await asyncio.sleep(0.5)
            _silence(bus, "agent4")
            d1 = f.daemons[1]  # hears agent 4 in G1 (the directed ring)
            await f.until(lambda: 4 in d1.lost.lost, 8, "agent 4 lost")
            assert d1.flags() & wire.HealthFlag.NEIGHBOUR_LOST
            await asyncio.sleep(0.5)
    with caplog.at_level("WARNING", logger="companion"):
        run(go())
    lost = [r for r in caplog.records if "neighbour 4 lost" in r.getMessage()]
    assert 1 <= len(lost) <= 3  # once per agent that hears agent 4, not once per tick


def test_a_geofence_hold_sets_the_geofence_flag():
    async def go():
        cfg = make_config()
        cfg = cfg.model_copy(update={"safety": cfg.safety.model_copy(update={
            "geofence": cfg.safety.geofence.model_copy(update={"min": [-0.9, -5.0, 0.0], "max": [5.0, 5.0, 3.0]})})})
        async with Fleet(cfg, ids=[1]) as f:
            heard = {wire.Kind.STATE: [], wire.Kind.HEALTH: []}

            def on(kind):
                def handler(key, payload, recv_time):
                    msg, _ = wire.safe_decode(kind, payload, expected_id=1, now=recv_time)
                    if msg is not None:
                        heard[kind].append(msg.flags)
                return handler
            f.ground.subscribe(keys.state(f.prefix, 1), on(wire.Kind.STATE))
            f.ground.subscribe(keys.health(f.prefix, 1), on(wire.Kind.HEALTH))
            await f.formation()
            await f.until_phase("HOLD", 10)
            assert f.daemons[1].flags() & wire.HealthFlag.GEOFENCE_BREACH
            f.cmd(wire.Command.STATUS_REQUEST)  # a HEALTH at the next tick
            # on the wire, not only in the daemon: the ground sees why the agent holds
            await f.until(lambda: all(any(fl & wire.HealthFlag.GEOFENCE_BREACH for fl in heard[k]) for k in heard),
                          2, "GEOFENCE_BREACH in STATE and HEALTH")
    run(go())


def test_a_silent_network_holds_every_agent_then_lands_it(caplog):
    async def go():
        cfg = make_config()
        bus = MemoryBus()
        async with Fleet(cfg, bus=bus) as f:
            await f.formation()
            await asyncio.sleep(0.5)
            for name in NAMES:  # the router goes down: nobody hears anybody
                _silence(bus, name)
            await f.until(lambda: all(p == "HOLD" for p in f.phases().values()), 5, "all holding")
            assert all("NetworkLost" in d.sm.hold_causes for d in f.daemons.values())
            await f.until(lambda: all(p in ("FAILSAFE_LAND", "LANDED", "CONNECTED") for p in f.phases().values()),
                          10, "all landing after the hold")
    with caplog.at_level("WARNING", logger="companion"):
        run(go())
    assert any("the network or the router is down" in r.getMessage() for r in caplog.records)


def test_one_silent_agent_is_no_network_loss_for_the_others():
    async def go():
        cfg = make_config()
        bus = MemoryBus()
        async with Fleet(cfg, bus=bus) as f:
            await f.formation()
            await asyncio.sleep(0.5)
            _silence(bus, "agent4")
            await asyncio.sleep(2.0)
            # it was last heard in the air: the others hover for it (PeerHold), they do not hold and land
            assert [f.phases()[i] for i in (1, 2, 3)] == ["HOVER"] * 3
            assert not any(d.link_checks.network.on for i, d in f.daemons.items() if i != 4)
    run(go())


def test_a_flood_of_malformed_commands_logs_a_line_not_a_line_each(caplog):
    async def go():
        cfg = make_config()
        async with Fleet(cfg, ids=[1]) as f:
            await asyncio.sleep(0.3)
            for i in range(1000):
                f.ground.publish(keys.cmd(f.prefix), b"garbage" * 8)
            await asyncio.sleep(0.5)
            assert sum(f.daemons[1].drops.as_dict().values()) >= 1000  # every one counted
    with caplog.at_level("WARNING", logger="companion"):
        run(go())
    dropped = [r for r in caplog.records if "command dropped" in r.getMessage()]
    assert 1 <= len(dropped) <= 2


def test_an_agent_whose_clock_is_off_the_swarms_refuses_start_and_the_others_take_it(caplog):
    async def go():
        cfg = make_config()
        bus = MemoryBus()
        f = Fleet(cfg, ids=[1, 2, 3], bus=bus)
        f.daemons[3] = type(f.daemons[1])(cfg, 3, transport=bus.transport("agent3b"),
                                          clock=lambda: now() + 0.3)
        async with f:
            await f.until(lambda: len(f.daemons[3].clocks.sync.offsets()) == 2 and len(f.daemons[1].clocks.sync.offsets()) == 2,
                          8, "offset estimates")
            assert f.daemons[3].clocks.own_skew() == pytest.approx(0.3, abs=0.01)
            assert f.daemons[1].clocks.own_skew() is None  # one peer of two off: not this agent's clock
            await f.takeoff()
            f.cmd(wire.Command.START, epoch=now() + 0.5)
            await f.until_phase("FORMATION", 5, ids=[1, 2])
            await asyncio.sleep(0.5)
            assert f.phases()[3] == "HOVER"
            assert f.daemons[3].drops.as_dict().get("clock_skew", 0) >= 1
    with caplog.at_level("WARNING", logger="companion"):
        run(go())
    refused = [float(m.group(1)) for r in caplog.records
               if (m := re.search(r"START refused: this agent's clock is ([+-]\d+\.\d+) s off", r.getMessage()))]
    assert refused and refused[0] == pytest.approx(0.3, abs=0.01)  # the skew estimate's own tolerance, as above


# ------------------------------------------------------------------ untrusted input (issue 8), handlers called directly

T0 = 1_700_000_000.0  # a swarm-clock time to stamp states with (no clock is read)


def _state(sender, k, p, meas=None):
    t = k * 0.05 if meas is None else meas
    return wire.State(sender=sender, seq=k % 2**32, send_time=t, k=k, meas_time=t, dim=2, position=(*p, 0.0),
                      velocity=(0.0, 0.0, 0.0), mode=wire.FlightMode.FORMATION).encode()


def _daemon():
    from companion.daemon import Daemon

    return Daemon(make_config(), 1, transport=MemoryBus().transport("agent1"))


def test_a_state_flood_is_rate_limited_per_sender_before_it_is_decoded():
    d = _daemon()
    for _ in range(100):  # all at one instant
        d.on_state(keys.state(d.prefix, 2), b"garbage" * 12, T0)
    assert d.drops.get("magic") == d.input.limit.burst == 10  # only the burst was decoded
    assert d.drops.get("rate_limited") == 90
    d.on_state(keys.state(d.prefix, 3), b"garbage" * 12, T0)  # another sender has its own bucket
    assert d.drops.get("magic") == 11
    for i in range(60):  # 1 s later agent 2 has 60 tokens again (3 / T), not more than the burst of 10
        d.on_state(keys.state(d.prefix, 2), b"garbage" * 12, T0 + 1.0)
    assert d.drops.get("magic") == 21 and d.drops.get("rate_limited") == 140


def test_a_command_flood_is_rate_limited_and_leaves_the_grounds_commands_through():
    from companion import statemachine as S

    d = _daemon()
    for _ in range(1000):
        d.on_cmd(keys.cmd(d.prefix), b"garbage" * 8, T0)
    assert d.drops.get("magic") == 10 and d.drops.get("rate_limited") == 990
    takeoff = wire.Cmd(sender=0, seq=1, send_time=T0, command=wire.Command.TAKEOFF, arg=0.5).encode()
    d.on_cmd(keys.cmd(d.prefix), takeoff, T0)  # the flood did not claim the ground: its bucket is full
    assert [type(e) for e, _ in d._pending] == [S.CmdTakeoff]


def test_a_forged_spike_is_dropped_counted_and_logged_once_a_second_while_the_real_states_are_used(caplog):
    """Agent 2 at (0.5, -1); someone publishes agent 2 3 m off for 3 s, each just before the real one."""
    d = _daemon()
    key = keys.state(d.prefix, 2)
    k0 = int(T0 / 0.05)
    d.on_state(key, _state(2, k0, (0.5, -1.0)), k0 * 0.05 + 0.001)
    with caplog.at_level("WARNING", logger="companion"):
        for k in range(k0 + 1, k0 + 61):
            t = k * 0.05
            d.on_state(key, _state(2, k, (3.5, -1.0)), t + 0.001)
            d.on_state(key, _state(2, k, (0.5, -1.0)), t + 0.002)
            (e,) = d.neighbours.edges(k, {2: 1.0}, t + 0.002)
            assert e.used and e.sample.p[0] == 0.5
        d.input.drop_log.flush(logging.getLogger("companion"), (k0 + 61) * 0.05, force=True)
    assert d.drops.get("implausible_jump") == 60 and d.drops.get("duplicate") == 0
    lines = [r.getMessage() for r in caplog.records if "STATE" in r.getMessage()]
    assert lines[0].startswith("STATE dropped: implausible_jump: agent 2, k=")
    assert "3.00 m from its last state in 0.050 s (at most 0.47 m)" in lines[0]
    assert 3 <= len(lines) <= 4  # that line, then one summary a second
    assert all(ln.startswith("dropped ") and ln.endswith(" STATE samples in the last 1.0 s: implausible_jump "
                                                        + ln.split()[1]) for ln in lines[1:-1])
    assert sum(int(ln.split()[1]) for ln in lines[1:]) == 59  # every drop but the first in a summary



# ------------------------------------------------------------------ the ground heartbeat (issue 8)


def _heartbeat(f):
    """The ground heartbeat from the fleet's ground transport, 5 Hz (a task: cancel it to lose the ground)."""
    from companion.ground import GroundHeartbeat

    return asyncio.ensure_future(GroundHeartbeat(f.ground, f.prefix, period=0.2, clock=f.now).run())


def test_a_silent_ground_holds_every_agent_then_lands_it(caplog):
    async def go():
        cfg = make_config(ground_timeout=0.5, ground_land_after=1.0)
        async with Fleet(cfg, ids=[1, 2]) as f:
            beat = _heartbeat(f)
            await f.formation()
            beat.cancel()  # the ground station goes away
            await f.until(lambda: all(p == "HOLD" for p in f.phases().values()), 5, "all holding")
            assert all(d.sm.hold_causes == {"GroundLost"} for d in f.daemons.values())
            assert all(d.flags() & wire.HealthFlag.GROUND_LOST for d in f.daemons.values())
            await f.until(lambda: all(p in ("FAILSAFE_LAND", "LANDED", "CONNECTED") for p in f.phases().values()),
                          10, "all landing after ground_land_after")
    with caplog.at_level("WARNING", logger="companion"):
        run(go())
    assert any("no ground heartbeat" in r.getMessage() for r in caplog.records)


def test_the_ground_back_before_the_landing_returns_a_ground_hold_to_hover_not_formation():
    async def go():
        cfg = make_config(ground_timeout=0.5, ground_land_after=30.0)
        async with Fleet(cfg, ids=[1, 2]) as f:
            beat = _heartbeat(f)
            await f.formation()
            beat.cancel()
            await f.until_phase("HOLD", 5)
            beat = _heartbeat(f)
            try:
                await f.until_phase("HOVER", 5)
                assert not any(d.flags() & wire.HealthFlag.GROUND_LOST for d in f.daemons.values())
            finally:
                beat.cancel()
    run(go())


def test_a_daemon_that_never_heard_the_ground_flies_on_without_it():
    async def go():
        cfg = make_config(ground_timeout=0.3)
        async with Fleet(cfg, ids=[1]) as f:
            await f.formation()
            await asyncio.sleep(1.0)  # more than three ground timeouts
            assert f.phases() == {1: "FORMATION"}
            assert not f.daemons[1].link_checks.ground.on
    run(go())


def test_subscribing_to_the_neighbours_only_decodes_only_the_schedules_in_neighbours():
    async def go():
        cfg = with_subscribe(make_config(), "neighbours")
        async with Fleet(cfg) as f:
            await f.formation()
            await asyncio.sleep(1.0)
            for i, d in f.daemons.items():
                listens = set(d.ctrl.schedule_in_neighbours())
                assert set(d.neighbours.links) == listens, i  # nobody else's STATE reached it
            assert f.phases() == {i: "FORMATION" for i in f.ids}
            assert f.formation_error() < 1.0
    run(go())


def test_with_subscribe_neighbours_the_decode_counter_runs_at_the_in_degree_times_the_tick_rate():
    async def go():
        cfg = with_subscribe(make_config(), "neighbours")
        async with Fleet(cfg) as f:
            sent: dict[int, int] = {}  # STATEs each agent published, heard by the ground (it hears every one)
            f.ground.subscribe(keys.all_states(f.prefix),
                               lambda k, p, t: sent.__setitem__(keys.agent_id(k), sent.get(keys.agent_id(k), 0) + 1))
            await f.formation()
            first = {i: (d.input.decoded, dict(sent)) for i, d in f.daemons.items()}
            await asyncio.sleep(1.5)
            for i, d in f.daemons.items():
                n0, sent0 = first[i]
                ins = d.ctrl.schedule_in_neighbours()
                theirs = sum(sent.get(j, 0) - sent0.get(j, 0) for j in ins)  # one a tick each: in-degree x rate
                assert theirs > 0, i
                # every STATE its in-neighbours sent is decoded, and nobody else's (at each end of the window up
                # to one a neighbour is on its way: counted by the ground already, not yet by the daemon)
                assert abs((d.input.decoded - n0) - theirs) <= 2 * len(ins), (i, d.input.decoded - n0, theirs)
    run(go())


def test_subscribing_to_everyone_hears_every_agent():
    async def go():
        async with Fleet(make_config()) as f:
            await f.takeoff()
            await asyncio.sleep(0.5)
            assert all(set(d.neighbours.links) == set(f.ids) - {i} for i, d in f.daemons.items())
    run(go())


def test_mocap_poses_reach_the_autopilot_at_most_at_mocap_forward_hz_and_the_estimator_takes_every_one():
    from companion.vehicle.sim import SimVehicle

    class Counting(SimVehicle):
        forwarded = 0

        def forward_mocap(self, pose) -> bool:
            Counting.forwarded += 1
            return True

    async def go():
        cfg = make_config()
        cfg = cfg.model_copy(update={"mocap": cfg.mocap.model_copy(update={"driver": "zenoh"}),
                                     "vehicle": cfg.vehicle.model_copy(update={"mocap_forward": "vision_position",
                                                                               "mocap_forward_hz": 50.0})})
        v = Counting(plant="ideal", T=cfg.T, home=np.zeros(3))
        async with Fleet(cfg, ids=[1], vehicles={1: v}) as f:
            d = f.daemons[1]
            t0 = now() - 1.0
            for n in range(100):  # one second of 100 Hz poses, in a burst: the rate is the poses' own clock
                m = wire.Mocap(sender=1, seq=n, send_time=now(), frame=wire.Frame.ENU, meas_time=t0 + n * 0.01,
                               position=(0.0, 0.0, 0.1 + 0.001 * n), quaternion=(1.0, 0.0, 0.0, 0.0))
                f.ground.publish(keys.mocap(f.prefix, 1), m.encode())
            await f.until(lambda: d.mocap.received == 100, 5, "every pose")
            assert 50 <= Counting.forwarded <= 51  # 50 a second, and ForwardGate's one pose of slack
            assert d.estimator.velocity()[2] == pytest.approx(0.1, abs=0.01)  # the fit over every pose: 1 mm / 10 ms
    run(go())


def test_vision_odometry_forwards_each_pose_with_the_mocap_velocity_estimate():
    from companion.vehicle.sim import SimVehicle

    class Recording(SimVehicle):
        velocities: list = []

        def forward_mocap(self, pose, velocity=None) -> bool:
            Recording.velocities.append(velocity)
            return True

    async def go():
        cfg = make_config()
        cfg = cfg.model_copy(update={"mocap": cfg.mocap.model_copy(update={"driver": "zenoh"}),
                                     "vehicle": cfg.vehicle.model_copy(update={"mocap_forward": "vision_odometry"})})
        v = Recording(plant="ideal", T=cfg.T, home=np.zeros(3))
        async with Fleet(cfg, ids=[1], vehicles={1: v}) as f:
            d = f.daemons[1]
            t0 = now() - 1.0
            for n in range(50):  # 0.2 m/s east, 50 Hz
                m = wire.Mocap(sender=1, seq=n, send_time=now(), frame=wire.Frame.ENU, meas_time=t0 + n * 0.02,
                               position=(0.004 * n, 0.0, 0.5), quaternion=(1.0, 0.0, 0.0, 0.0))
                f.ground.publish(keys.mocap(f.prefix, 1), m.encode())
            await f.until(lambda: d.mocap.received == 50, 5, "every pose")
            assert len(Recording.velocities) == 50
            assert Recording.velocities[-1] == pytest.approx([0.2, 0.0, 0.0], abs=1e-6)  # the fit's, after the pose
    run(go())


def test_a_transitions_actions_reach_the_vehicle_after_the_previous_transitions():
    """FORMATION's offboard start is slow to be acknowledged (a loaded link) and the loop stalls meanwhile:
    FORMATION -> HOLD. The Hold must reach the vehicle after the offboard start, not before it, or the
    vehicle flies on in OFFBOARD while the daemon holds (and calls that a pilot takeover)."""
    import companion.statemachine as S
    from companion.vehicle.sim import SimVehicle

    class SlowOffboard(SimVehicle):
        slow = False

        async def start_offboard(self) -> None:
            if self.slow:
                await asyncio.sleep(0.8)
            await super().start_offboard()

    async def go():
        cfg = make_config(hold_before_land=10.0)
        v = SlowOffboard(plant="ideal", T=cfg.T, home=sim_vehicle(cfg, 1).home)
        async with Fleet(cfg, ids=[1], vehicles={1: v}) as f:
            await f.takeoff()
            v.slow = True
            await f.start()
            await f.until_phase("FORMATION", 5)
            f.daemons[1].post(S.LoopStalled(), "test: a stall while the offboard start is on its way")
            await f.until_phase("HOLD", 2)
            await asyncio.sleep(1.5)  # the slow offboard start has been acknowledged by now
            assert f.phases() == {1: "HOLD"}
            assert v.state().mode == AutopilotMode.HOLD
    run(go())


def test_the_hover_in_offboard_after_the_take_off_climbs_on_to_the_take_off_height():
    """PX4 reports its Hold up to NAV_MC_ALT_RAD (0.8 m) short of the take-off height, and the daemon switches
    to OFFBOARD then (vehicle.hover: offboard): its hover must finish the climb, not hold where PX4 said Hold."""
    async def go():
        cfg = make_config()
        cfg = cfg.model_copy(update={"vehicle": cfg.vehicle.model_copy(update={"hover": "offboard",
                                                                               "takeoff_altitude": 1.5})})
        async with Fleet(cfg, ids=[1]) as f:
            v = f.daemons[1].vehicle
            f.cmd(wire.Command.TAKEOFF, arg=1.5)
            await f.until_phase("HOVER", 10)
            assert v.state().position[2] < 1.0  # PX4's Hold came 0.8 m short
            await f.until(lambda: v.state().mode == AutopilotMode.OFFBOARD, 3, "offboard")
            await asyncio.sleep(6.0)
            assert v.state().position[2] == pytest.approx(1.5, abs=0.05)
            assert f.daemons[1].sm.phase.name == "HOVER"
    run(go())
