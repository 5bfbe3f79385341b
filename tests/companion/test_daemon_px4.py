"""The daemon flying PX4 stand-ins through the real MAVSDK library.

The same Daemon as with the sim vehicle; the only change is the config's
vehicle.driver: mavsdk (and mocap.driver: vehicle, since the stand-ins have
no mocap: the agents' state is PX4's own local position, shifted by each
vehicle's origin in the swarm frame)."""

import asyncio

import signal
import time

import numpy as np
import pytest

from companion import frames, wire
from companion.ctl import start_epoch
from sim_harness.px4_standin import PX4StandIn
from sim_harness.swarm import Swarm, subset, to_formation
from tests.companion.daemon_harness import Fleet, make_config
from tests.ports import free_instances


FAST = {"LNDMC_TRIG_TIME": 0.3, "COM_DISARM_LAND": 0.5}
TM_VEL_ACC = 0x0800
DO_SET_MODE = 176
ORIGINS = [[0.8, -0.4, 0.0], [-0.7, 0.7, 0.0], [-0.5, -0.8, 0.0], [0.6, -0.7, 0.0]]


def px4_config(n: int, instances: list[int], **safety):
    cfg = subset(make_config(**safety), n)
    agents = [a.model_copy(update={"vehicle": a.vehicle.model_copy(update={
        "connection": f"udpin://0.0.0.0:{14540 + inst}", "origin": ORIGINS[a.id - 1]})})
        for a, inst in zip(cfg.agents, instances)]
    return cfg.model_copy(update={
        "agents": agents,
        "vehicle": cfg.vehicle.model_copy(update={"driver": "mavsdk", "connect_timeout": 15.0, "offboard_retries": 0}),
        "mocap": cfg.mocap.model_copy(update={"driver": "vehicle", "velocity_source": "vehicle"}),
    })


@pytest.fixture
def standins():
    made = []

    def make(n, **kw):
        inst = free_instances(n)
        for i in inst:
            made.append(PX4StandIn(i, plant="ideal", local_port=0, params=FAST, **kw).start())
        return inst, made[-n:]
    yield make
    for s in made:
        s.stop()


def run(coro, timeout=120):
    return asyncio.run(asyncio.wait_for(coro, timeout))


@pytest.mark.slow
def test_two_px4_standins_fly_the_formation_and_land(standins):
    inst, px4 = standins(2)
    cfg = px4_config(2, inst)

    async def go():
        async with Fleet(cfg) as f:
            await f.until(lambda: all(d.vehicle.state().connected for d in f.daemons.values()), 15, "connected")
            await f.takeoff()
            assert all(p.mode == "AUTO_LOITER" and p.armed for p in px4)
            await f.start()
            df0 = f.formation_error()
            await asyncio.sleep(6.0)
            assert set(f.phases().values()) == {"FORMATION"}
            assert all(p.mode == "OFFBOARD" for p in px4)
            t1 = time.monotonic()
            await asyncio.sleep(1.0)
            for p, d in zip(px4, f.daemons.values()):
                recent = p.setpoints_since(t1)
                assert all(s.type_mask == TM_VEL_ACC for s in recent)
                # a stream PX4 stays in OFFBOARD for (over 2 Hz): the daemon's 20 Hz and MAVSDK's own re-sends
                # are rates for benchmarks/, the second's count only a broken stream misses
                assert len(recent) > 2, len(recent)
                last = recent[-1]
                v_enu = frames.enu_to_ned(np.asarray(last.velocity))  # the map is its own inverse
                assert np.all(np.isfinite(last.velocity)) and np.all(np.isfinite(last.acceleration))
                assert np.linalg.norm(v_enu[:2]) < 3.5
            assert f.formation_error() < 0.3 * df0
            f.cmd(wire.Command.LAND)
            await f.until(lambda: all(not p.armed for p in px4), 20, "disarmed")
            await f.until(lambda: all(ph in ("LANDED", "CONNECTED") for ph in f.phases().values()), 5, "landed")
    run(go())


def test_a_pilot_switching_mode_on_px4_makes_the_daemon_stand_down(standins):
    inst, (px4,) = standins(1)

    async def go():
        async with Fleet(px4_config(1, inst)) as f:
            await f.until(lambda: f.daemons[1].vehicle.state().connected, 15, "connected")
            await f.formation()
            await asyncio.sleep(1.0)
            assert px4.mode == "OFFBOARD"
            px4.pilot_mode_switch("POSCTL")
            await f.until_phase("STANDDOWN", 3)
            await asyncio.sleep(0.5)
            t = time.monotonic()
            await asyncio.sleep(1.0)
            assert px4.setpoints_since(t) == []  # nothing sent: never fight the pilot
            assert px4.mode == "POSCTL"
    run(go())


def test_a_lost_mavlink_link_leaves_px4_in_charge_then_lands(standins):
    """PX4's offboard-loss action set to Hold (COM_OBL_RC_ACT = 5): when the link returns the daemon lands."""
    inst, (px4,) = standins(1)
    px4.set_param("COM_OBL_RC_ACT", 5)

    async def go():
        async with Fleet(px4_config(1, inst)) as f:
            await f.until(lambda: f.daemons[1].vehicle.state().connected, 15, "connected")
            await f.formation()
            await asyncio.sleep(1.0)
            px4.drop_link(None)
            await f.until_phase("FAILSAFE_LAND", 5)
            assert not f.daemons[1].vehicle.state().connected
            px4.restore_link()
            await f.until(lambda: px4.mode == "AUTO_LAND" or not px4.armed, 10, "PX4 landing")
    run(go())


def test_offboard_refused_by_px4_keeps_the_daemon_in_hover(standins):
    inst, (px4,) = standins(1)

    async def go():
        async with Fleet(px4_config(1, inst)) as f:
            await f.until(lambda: f.daemons[1].vehicle.state().connected, 15, "connected")
            await f.takeoff()
            px4.refuse_next(DO_SET_MODE)  # the one OFFBOARD attempt (offboard_retries 0); the hold after it is not
            f.cmd(wire.Command.START, epoch=start_epoch(f.cfg.T, 0.5, time.time()))
            await f.until(lambda: f.daemons[1].sm.offboard_refusal is not None, 10, "refusal")
            await f.until_phase("HOVER", 3)
            assert "refused" in str(f.daemons[1].sm.offboard_refusal)
            await asyncio.sleep(1.0)  # and it stays there, on PX4's own hold
            assert f.phases()[1] == "HOVER"
            assert px4.mode != "OFFBOARD" and px4.armed
    run(go())


@pytest.mark.slow
def test_a_daemon_killed_with_sigkill_is_caught_by_px4s_offboard_loss_failsafe(standins, tmp_path):
    inst, (px4,) = standins(1)
    swarm = Swarm(px4_config(1, inst), tmp_path / "swarm", keep_vehicles=True)
    try:
        swarm.start()

        async def go():
            await to_formation(swarm, lead=0.5)
            await asyncio.sleep(1.0)
        run(go())
        assert px4.mode == "OFFBOARD"
        swarm.agents[1].send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        assert px4.wait_for(lambda p: p.mode != "OFFBOARD", 5.0)
        waited = time.monotonic() - t_kill
        of_loss = px4.get_param("COM_OF_LOSS_T")
        assert waited >= of_loss - 0.3  # PX4's timeout, not before it (the wait above bounds it: 5 s)
        assert px4.armed  # PX4 holds the vehicle; it did not fall
    finally:
        swarm.close()




def test_after_a_lost_link_px4_in_a_pilot_mode_is_left_alone(standins):
    """With PX4's default offboard-loss action (Position mode) the returning link shows a pilot mode:
    the daemon cannot tell PX4's failsafe from a pilot, so it stands down rather than fight."""
    inst, (px4,) = standins(1)

    async def go():
        async with Fleet(px4_config(1, inst)) as f:
            await f.until(lambda: f.daemons[1].vehicle.state().connected, 15, "connected")
            await f.formation()
            await asyncio.sleep(1.0)
            px4.drop_link(None)
            await f.until_phase("FAILSAFE_LAND", 5)
            await asyncio.sleep(1.5)  # PX4's COM_OF_LOSS_T (1 s) passes: it leaves OFFBOARD by itself
            px4.restore_link()
            await f.until_phase("STANDDOWN", 10)
            assert px4.mode == "POSCTL" and px4.armed
    run(go())


@pytest.mark.slow
def test_switching_from_the_sim_vehicle_to_px4_is_the_vehicle_driver_line(standins):
    """The sim config flies PX4 stand-ins with vehicle.driver: mavsdk; the only other
    change is the base port (a free one, so that tests never meet a real SITL)."""
    sim_cfg = subset(make_config(), 2)
    free = free_instances(2)  # consecutive: the daemons' ports are the base port + (id - 1)
    base = free[0]
    px4 = []
    from companion.scenario import build

    p0 = build(sim_cfg).p0
    for i, inst in enumerate(free):  # every stand-in shares one home: their local frames are the swarm frame
        px4.append(PX4StandIn(inst, plant="ideal", local_port=0, params=FAST,
                              start_ned=(p0[i][1], p0[i][0], 0.0)).start())
    try:
        cfg = sim_cfg.model_copy(update={"vehicle": sim_cfg.vehicle.model_copy(update={
            "driver": "mavsdk", "connection": f"udpin://0.0.0.0:{14540 + base}"})})
        diff = {k for k in sim_cfg.model_dump() if sim_cfg.model_dump()[k] != cfg.model_dump()[k]}
        assert diff == {"vehicle"}

        async def go():
            async with Fleet(cfg) as f:
                await f.until(lambda: all(d.vehicle.state().connected for d in f.daemons.values()), 15, "connected")
                await f.formation()
                df0 = f.formation_error()
                await asyncio.sleep(5.0)
                assert set(f.phases().values()) == {"FORMATION"}
                assert f.formation_error() < 0.3 * df0
                assert all(p.mode == "OFFBOARD" for p in px4)
        run(go())
    finally:
        for p in px4:
            p.stop()


def test_a_take_off_from_an_estimate_below_zero_is_no_geofence_breach(standins):
    """PX4 SIH's GNSS-based EKF2 reads -0.3 to -0.8 m on the ground: the fence's z is judged from
    the take-off ground, and its floor not at all while PX4's own take-off climbs."""
    inst, (px4,) = standins(1, ground_z=-0.8)

    async def go():
        async with Fleet(px4_config(1, inst)) as f:
            d = f.daemons[1]
            await f.until(lambda: d.vehicle.state().connected and d.mocap.latest() is not None, 15, "connected")
            assert d.mocap.latest().position[2] == pytest.approx(-0.8, abs=0.05)
            await f.takeoff()
            await asyncio.sleep(1.0)
            assert d.sm.phase.name == "HOVER" and px4.mode == "AUTO_LOITER"
            assert d.ctrl.ground_z == pytest.approx(-0.8, abs=0.05)
            assert not [t for t in d.sm.history if t.target.name in ("HOLD", "STANDDOWN")]
    run(go())
