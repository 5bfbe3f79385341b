"""Ground control's view: what ``ctl status`` / ``ctl monitor`` print for each agent."""

from __future__ import annotations

import time

import pytest
from rich.console import Console

from companion import wire
from companion.ctl import MODE_LABELS, SwarmView, mode_label
from companion.statemachine import Phase
from tests.companion.daemon_harness import make_config


def render(view: SwarmView) -> str:
    console = Console(record=True, width=200, color_system=None)
    console.print(view.table())
    return console.export_text()


def heard(view: SwarmView, agent: int, mode: wire.FlightMode) -> None:
    now = time.time()
    view.states[agent] = (wire.State(sender=agent, seq=0, send_time=now, k=1, meas_time=now, dim=2,
                                     position=(float(agent), 0.0, 0.0), velocity=(0.0, 0.0, 0.0), mode=mode), now)


def test_hover_and_the_failsafes_are_shown_as_different_things():
    cfg = make_config()
    view = SwarmView(cfg)
    shown = {}
    for phase in (Phase.HOVER, Phase.HOLD, Phase.FAILSAFE_LAND, Phase.STANDDOWN):
        heard(view, 1, phase.flight_mode)
        row = next(line for line in render(view).splitlines() if line.strip().startswith(("1 ", "│ 1 ", "┃ 1 ")))
        shown[phase] = row
    assert "hover" in shown[Phase.HOVER] and "failsafe" not in shown[Phase.HOVER]
    assert "hold (failsafe)" in shown[Phase.HOLD]
    assert "failsafe land" in shown[Phase.FAILSAFE_LAND]
    assert "standdown" in shown[Phase.STANDDOWN]
    assert len(set(shown.values())) == 4


def test_every_phase_has_a_label_and_failsafes_are_marked():
    labels = {mode_label(p.flight_mode) for p in Phase if p.is_airborne}
    assert len(labels) == len([p for p in Phase if p.is_airborne])
    assert set(MODE_LABELS) == set(wire.FlightMode)
    assert mode_label(wire.FlightMode.HOLD, markup=True) == "[bold red]hold (failsafe)[/bold red]"
    assert mode_label(wire.FlightMode.HOVER, markup=True) == "hover"


def test_the_ground_computes_df_against_the_slots_the_start_assigned():
    import numpy as np

    from companion.core.formation import sample
    from companion.ctl import start_epoch

    cfg = make_config()
    view = SwarmView(cfg)
    epoch = start_epoch(cfg.T, 0.0, time.time() - 1.0)
    start = wire.Cmd(sender=0, seq=0, send_time=time.time(), command=wire.Command.START, epoch=epoch,
                     payload="assign=2,1,4,3")
    view.on_cmd("x/cmd", start.encode(), time.time())
    assert list(view.sigma) == [1, 0, 3, 2]
    k = view.k0 + 5
    h = sample(view.sc.formation, [5], cfg.T).hp[0]
    for agent, slot in zip((1, 2, 3, 4), view.sigma):  # every agent exactly on its assigned slot
        now = time.time()
        view.states[agent] = (wire.State(sender=agent, seq=0, send_time=now, k=k, meas_time=now, dim=2,
                                         position=(*h[slot], 0.0), velocity=(0.0, 0.0, 0.0),
                                         mode=wire.FlightMode.FORMATION), now)
    hv = sample(view.sc.formation, [5], cfg.T).hv[0]
    assert view.formation_error() == pytest.approx(float(np.sqrt((hv ** 2).sum())), abs=1e-9)  # velocity part only


def test_monitor_publishes_the_ground_heartbeat_and_status_does_not():
    import asyncio

    from companion import keys
    from companion.config import TransportConfig
    from companion.ctl import watch
    from companion.transport.zenoh_transport import ZenohTransport

    from tests.ports import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = make_config()
    listener = ZenohTransport(TransportConfig(mode="peer", listen=[ep]))
    got = []

    async def go():
        await listener.start()
        try:
            listener.subscribe(keys.ground(cfg.transport.key_prefix or cfg.swarm), lambda k, p, t: got.append(p))
            await watch(cfg, 1.5, connect=[ep])  # what status and start listen with
            await asyncio.sleep(0.3)
            quiet = len(got)
            await watch(cfg, 1.5, connect=[ep], live=True)  # monitor
            await asyncio.sleep(0.3)
            return quiet, len(got)
        finally:
            await listener.close()
    quiet, loud = asyncio.run(asyncio.wait_for(go(), 30))
    assert quiet == 0 and loud >= 1
    assert wire.decode(wire.Kind.HEALTH, got[0], expected_id=0).sender == 0
