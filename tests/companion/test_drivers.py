"""companion.drivers (the one place drivers are chosen), companion.loop, companion.actions, and what the
daemon's import costs a drone."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys

import numpy as np
import pytest

import companion.statemachine as S
from companion import drivers
from companion.actions import carry_out
from companion.clock import SwarmClock
from companion.loop import TickLoop
from companion.vehicle.base import VehicleError
from companion.vehicle.sim import SimVehicle
from tests.companion.daemon_harness import make_config
from tests.conftest import EXAMPLES


def test_the_sim_driver_is_the_default_vehicle():
    v = drivers.make_vehicle(make_config(), 1, np.zeros(3))
    assert isinstance(v, SimVehicle)


def test_an_agents_own_driver_line_picks_mavsdk_without_loading_it_for_the_others():
    cfg = make_config()
    agents = [a.model_copy(update={"vehicle": a.vehicle.model_copy(update={"driver": "mavsdk"})}) if a.id == 2 else a
              for a in cfg.agents]
    cfg = cfg.model_copy(update={"agents": agents})
    from companion.vehicle.mavsdk_driver import MavsdkVehicle

    assert isinstance(drivers.make_vehicle(cfg, 2, np.zeros(3)), MavsdkVehicle)
    assert isinstance(drivers.make_vehicle(cfg, 1, np.zeros(3)), SimVehicle)


def test_an_object_that_is_not_a_vehicle_is_refused_naming_what_it_lacks():
    class Half:
        async def connect(self, timeout): ...

    with pytest.raises(TypeError, match=r"Half is not a companion Vehicle: it lacks .*arm.*set_setpoint"):
        drivers.check_vehicle(Half())


def test_the_daemon_imports_nothing_of_the_simulator_the_plots_or_the_ground_tools():
    code = ("import sys, json, companion.daemon; print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))")
    mods = set(json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                         check=True).stdout))
    assert not mods & {"sim_harness", "matplotlib", "pymavlink", "rich", "scipy", "foxglove", "motioncapture"}


def test_a_ground_tool_on_a_drones_install_names_the_extra_to_install():
    # rich absent, as on `pip install companion`: ModuleNotFoundError for it
    code = ("import sys; sys.modules['rich'] = None; from companion.cli import main; "
            f"sys.exit(main(['ctl', 'status', '--config', r'{EXAMPLES / 'paper_section4.yaml'}', '--wait', '0.1']))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "needs rich," in r.stderr and "pip install 'companion[ground]'" in r.stderr and "Traceback" not in r.stderr


# ------------------------------------------------------------------ the loop

def test_a_failing_tick_is_handed_on_and_the_loop_ticks_on():
    async def go():
        clock = SwarmClock(0.01, 0.0, __import__("time").time)
        ticks, errors = [], []

        async def tick(k, late):
            ticks.append(k)
            if len(ticks) == 2:
                raise RuntimeError("boom")

        await TickLoop(clock, clock.now).run(tick, lambda exc, why: errors.append((str(exc), why)), lambda: None,
                                             lambda: len(ticks) >= 4)
        return ticks, errors

    ticks, errors = asyncio.run(go())
    assert len(ticks) == 4 and errors == [("boom", "tick failed")]


# ------------------------------------------------------------------ actions

class _Refusing(SimVehicle):
    async def start_offboard(self):
        raise VehicleError("no setpoints streamed")


def test_a_refused_offboard_becomes_offboard_refused_after_the_retries():
    async def go():
        v = _Refusing(plant="ideal", T=0.05, dt=0.05, home=np.zeros(3))
        sm = S.FlightStateMachine.from_config(make_config().safety)
        posted, recorded = [], []
        tr = S.Transition(S.Phase.HOVER, S.Phase.FORMATION, "test", [S.Action.START_OFFBOARD])
        await carry_out(tr, v, sm, altitude=1.0, offboard_retries=1, clock=lambda: 0.0,
                        post=lambda ev, d: posted.append(ev), event=lambda k, d: recorded.append((k, d)))
        return posted, recorded

    posted, recorded = asyncio.run(go())
    assert [type(e) for e in posted] == [S.OffboardRefused]
    assert recorded[0][0] == "vehicle_refused" and "after 2 attempts" in recorded[0][1]


def test_the_watchdog_names_where_the_stalled_loop_was_and_counts_a_stall_once(caplog):
    import threading
    import time

    from companion.actions import Watchdog

    class Vehicle:
        safe = 0

        def safe_setpoint_threadsafe(self):
            Vehicle.safe += 1

    wd = Watchdog(Vehicle(), timeout=0.05)
    wd.start()

    def a_loop_busy_in_here():
        wd.kick(streaming=True)
        time.sleep(0.4)  # the loop thread stuck, for eight watchdog timeouts

    try:
        with caplog.at_level("ERROR", logger="companion"):
            t = threading.Thread(target=a_loop_busy_in_here)
            t.start()
            t.join()
    finally:
        wd.stop()
    assert Vehicle.safe >= 2  # re-sent while it lasted
    assert wd.stalls == 1
    stalls = [r.getMessage() for r in caplog.records if "stalled" in r.getMessage()]
    assert len(stalls) == 1 and "a_loop_busy_in_here" in stalls[0], stalls


def test_the_watchdog_sleeps_until_the_last_kick_would_be_a_timeout_old():
    from companion.actions import Watchdog

    now = [100.0]
    wd = Watchdog(object(), timeout=0.2, clock=lambda: now[0])
    wd.timer = type(wd.timer)(0.2)  # never kicked
    assert wd.next_wait(100.0) == pytest.approx(0.1)
    wd.kick(streaming=True)  # at 100.0
    assert wd.next_wait(100.05) == pytest.approx(0.15)  # a stall from now is caught at exactly 0.2 s
    assert wd.next_wait(100.199) == pytest.approx(0.01)  # never a spin on an early wake
    assert wd.next_wait(100.5) == pytest.approx(0.01)
