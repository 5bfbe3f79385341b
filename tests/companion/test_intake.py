"""companion.intake, companion.commands and companion.telemetry: network in, ground commands, network out."""

from __future__ import annotations

import math

import numpy as np
import pytest

import companion.statemachine as S
from companion import keys, wire
from companion.commands import Commands, ground_level
from companion.controller import FormationController
from companion.intake import GROUND_ID, NetworkInput
from companion.mocap.base import Pose
from companion.neighbours import NeighbourTable
from companion.scenario import build
from companion.telemetry import ClockView, LoopStats, Telemetry
from companion.timequality import TimeQuality, TimeQualityMonitor
from tests.companion.daemon_harness import make_config

T0 = 1000.0


class Sink:
    """Collects what is published (the transport's publish side)."""

    def __init__(self):
        self.sent: list[tuple[str, bytes]] = []

    def publish(self, key: str, payload: bytes) -> None:
        self.sent.append((key, payload))


def state(sender, k, p=(0.5, -1.0), seq=None):
    return wire.State(sender=sender, seq=k if seq is None else seq, send_time=k * 0.05, k=k, meas_time=k * 0.05,
                      dim=2, position=(*p, 0.0), velocity=(0.0, 0.0, 0.0), mode=wire.FlightMode.FORMATION).encode()


def cmd(command, sender=GROUND_ID, **kw):
    return wire.Cmd(sender=sender, seq=1, send_time=T0, command=command, **kw).encode()


def intake(n=4, agent_id=1):
    table = NeighbourTable(agent_id, 0.05, 3, 0.5)
    seen = []
    return NetworkInput(n, agent_id, 0.05, table, lambda t: int(round(t / 0.05)),
                        lambda kind, detail: seen.append(kind)), table


def test_a_state_from_a_peer_goes_into_the_neighbour_table():
    net, table = intake()
    assert net.state(keys.state("paper", 2), state(2, 100), 100 * 0.05 + 0.001)
    assert table.links[2].latest.k == 100


def test_garbage_on_a_state_key_is_counted_and_never_raises():
    net, table = intake()
    assert not net.state(keys.state("paper", 2), b"\x00" * 40, T0)
    assert sum(net.drops.as_dict().values()) == 1 and 2 not in table.links


def test_a_state_from_an_agent_outside_the_swarm_is_dropped():
    net, table = intake()
    assert not net.state(keys.state("paper", 9), state(9, 100), 100 * 0.05)
    assert net.drops.as_dict() == {"unknown_agent": 1} and 9 not in table.links


def test_a_flood_from_one_sender_is_cut_before_decoding():
    net, _ = intake()
    for _ in range(200):
        net.state(keys.state("paper", 2), b"garbage" * 12, T0)
    assert net.drops.get("rate_limited") == 200 - net.limit.burst


def test_only_the_ground_commands():
    net, _ = intake()
    assert net.command(cmd(wire.Command.LAND, sender=3), T0) is None
    assert net.drops.get("cmd_not_from_ground") == 1
    got = net.command(cmd(wire.Command.LAND), T0)
    assert got is not None and got.command == wire.Command.LAND


def test_a_command_for_another_agent_is_not_this_agents():
    net, _ = intake()
    assert net.command(cmd(wire.Command.LAND, target=2), T0) is None


def test_commands_for_other_agents_cost_this_agent_no_rate_bucket():
    net, _ = intake()
    n = int(10 * net.limit.burst)
    for _ in range(n):  # a ground retrying one agent's START, fast
        assert net.command(cmd(wire.Command.START, target=3, epoch=T0 + 3.0), T0) is None
    got = net.command(cmd(wire.Command.LAND), T0)  # then a LAND for everyone, at the same instant
    assert got is not None and got.command == wire.Command.LAND
    assert net.not_for_us == n and net.drops.get("rate_limited") == 0


def test_a_signed_command_for_another_agent_is_not_even_verified():
    class Verifier:
        calls = 0

        def verify(self, payload, now):
            Verifier.calls += 1
            return payload[:-4], None

    net, _ = intake()
    net.verifier = Verifier()
    assert net.command(cmd(wire.Command.LAND, target=2) + b"sig!", T0) is None
    assert Verifier.calls == 0
    assert net.command(cmd(wire.Command.LAND, target=1) + b"sig!", T0) is not None
    assert Verifier.calls == 1


def test_the_ground_heartbeat_is_timed_on_arrival():
    net, _ = intake()
    hb = wire.Health(sender=GROUND_ID, seq=1, send_time=T0, mode=wire.FlightMode.IDLE).encode()
    net.ground(keys.ground("paper"), hb, T0 + 0.01)
    assert net.ground_heard == T0 + 0.01


# ------------------------------------------------------------------ commands

def commands(time_quality=None):
    cfg = make_config()
    table = NeighbourTable(1, cfg.T, cfg.delays.tau_max, 0.5)
    ctrl = FormationController(cfg, build(cfg), 1, table)
    posted = []
    clocks = ClockView(cfg.safety.clock_offset_max)
    tq = time_quality or TimeQualityMonitor("off", cfg.safety.clock_offset_max)
    net, _ = intake()

    class Clock:
        def k_of(self, t):
            return int(t / cfg.T)

        def k_now(self):
            return 1000

    return Commands(cfg, ctrl, Clock(), clocks, tq, net.drops, lambda ev, d: posted.append(ev),
                    lambda k, d: None), posted, ctrl


def _decoded(command, **kw):
    return wire.decode(wire.Kind.CMD, cmd(command, **kw))


def test_takeoff_notes_its_height_and_the_ground_level():
    c, posted, ctrl = commands()
    p = Pose(meas_time=T0, recv_time=T0, position=np.array([0.0, 0.0, -0.6]), quaternion=np.array([1.0, 0, 0, 0]))
    c.handle(_decoded(wire.Command.TAKEOFF, arg=1.5), airborne=False, pose=p)
    assert ctrl.altitude == 1.5 and ctrl.ground_z == pytest.approx(-0.6)
    assert isinstance(posted[0], S.CmdTakeoff)


def test_an_implausible_ground_level_counts_as_zero():
    p = Pose(meas_time=T0, recv_time=T0, position=np.array([0.0, 0.0, 4.0]), quaternion=np.array([1.0, 0, 0, 0]))
    assert ground_level(p) == 0.0 and ground_level(None) == 0.0


def test_a_start_is_refused_when_this_agents_time_sync_is_bad():
    tq = TimeQualityMonitor("chrony", 0.02, reader=lambda m: TimeQuality("chrony", False, None, None, "x"))
    tq.update(TimeQuality("chrony", False, None, None, "chrony: not synchronised"))
    c, posted, _ = commands(tq)
    c.handle(_decoded(wire.Command.START, epoch=T0 + 3), airborne=True, pose=None)
    assert posted == [] and c.drops.get("clock_unsynced") == 1


def test_a_start_with_a_bad_assignment_is_rejected_and_counted():
    c, posted, _ = commands()
    c.handle(_decoded(wire.Command.START, epoch=T0 + 3, payload="assign=2,1,3"), airborne=True, pose=None)
    assert posted == [] and c.drops.get("bad_assignment") == 1


def test_a_start_becomes_the_state_machines_event():
    c, posted, ctrl = commands()
    c.handle(_decoded(wire.Command.START, epoch=T0 + 3, payload="assign=2,1,3,4"), airborne=True, pose=None)
    assert isinstance(posted[0], S.CmdStart) and ctrl.next_slot == 1


def test_a_status_request_asks_for_health_now():
    c, posted, _ = commands()
    assert c.handle(_decoded(wire.Command.STATUS_REQUEST), airborne=False, pose=None) is True and posted == []


# ------------------------------------------------------------------ telemetry

def test_state_goes_out_on_the_agents_own_key_and_decodes():
    sink = Sink()
    t = Telemetry(sink, "paper", 2, 2, clock=lambda: T0)
    t.state(7, T0, np.array([1.0, 2.0, 0.5]), np.array([0.1, 0.2, 0.0]), wire.FlightMode.HOVER, wire.HealthFlag.NONE)
    key, data = sink.sent[0]
    msg = wire.decode(wire.Kind.STATE, data)
    assert key == keys.state("paper", 2) and msg.k == 7 and msg.position[:2] == (1.0, 2.0)


def test_a_state_that_cannot_be_encoded_is_an_event_not_an_exception():
    errors = []
    t = Telemetry(Sink(), "paper", 2, 2, clock=lambda: T0, on_error=lambda kind, d: errors.append(kind))
    t.state(7, T0, np.array([math.inf, 0.0, 0.0]), np.zeros(3), wire.FlightMode.HOVER, wire.HealthFlag.NONE)
    assert errors == ["state_not_sent"]


def test_deadline_missed_is_flagged_until_the_next_health():
    sink = Sink()
    t = Telemetry(sink, "paper", 1, 2, clock=lambda: T0)
    stats = LoopStats(started=T0 - 10, ticks=200, missed=1)
    F = wire.HealthFlag
    assert t.flags(F.NONE, mocap_ok=True, neighbour_lost=False, stats=stats, clock_bad=False) == F.DEADLINE_MISSED
    t.health(wire.FlightMode.HOVER, F.DEADLINE_MISSED, stats, 0.0, [])
    assert t.flags(F.NONE, mocap_ok=True, neighbour_lost=False, stats=stats, clock_bad=False) == F.NONE
    assert wire.decode(wire.Kind.HEALTH, sink.sent[-1][1]).loop_rate_hz == pytest.approx(20.0)


def test_each_condition_sets_its_own_flag():
    t = Telemetry(Sink(), "paper", 1, 2)
    F, stats = wire.HealthFlag, LoopStats()
    got = t.flags(F.GROUND_LOST, mocap_ok=False, neighbour_lost=True, stats=stats, clock_bad=True)
    assert got == F.GROUND_LOST | F.MOCAP_STALE | F.NEIGHBOUR_LOST | F.CLOCK_UNSYNCED


def test_the_agent_is_the_odd_clock_out_only_when_most_peers_see_it_off():
    class Sync:
        def __init__(self, offsets):
            self.o = offsets

        def offsets(self):
            return {j: (o, 0.001, 0) for j, o in self.o.items()}

    view = ClockView(0.02)
    view.sync = Sync({2: -0.3, 3: -0.3, 4: 0.0})
    assert view.own_skew() == pytest.approx(0.3) and view.worst() == pytest.approx(-0.3)
    view.sync = Sync({2: -0.3, 3: 0.0})
    assert view.own_skew() is None
