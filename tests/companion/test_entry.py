"""Formation entry without crossings (issue 12): formation.assign, the START's assignment, the entry check."""

from __future__ import annotations

import asyncio
import itertools
import logging
import subprocess
import sys

import numpy as np
import pytest
import yaml

from companion import keys, wire
from companion.config import InitialState, parse_config_text
from companion.core.formation import sample
from companion.ctl import plan_entry
from tests.companion.core.test_assignment import spawn_line
from tests.companion.daemon_harness import Fleet, make_config, now
from tests.companion.virtual_time import VirtualClock
from tests.conftest import EXAMPLES


def line_config(assign: str = "none", k11: float | None = None, **safety):
    """The harness's swarm (circle r = 1, phases in id order) spawned on a line 2.5 m south, as SITL does."""
    cfg = make_config(**safety)
    agents = [a.model_copy(update={"initial": InitialState(p=[float(x), float(y)], v=[0.0, 0.0])})
              for a, (x, y) in zip(cfg.agents, spawn_line(cfg.n))]
    gains = cfg.gains if k11 is None else cfg.gains.model_copy(update={"k11": k11})
    return cfg.model_copy(update={"agents": agents, "gains": gains,
                                  "formation": cfg.formation.model_copy(update={"assign": assign})})


def hovering(cfg) -> dict[int, np.ndarray]:
    return {a.id: np.array([*a.initial.p, 0.5]) for a in cfg.agents}


def run(coro, timeout=300):
    """On virtual time (daemon_harness.Fleet): no wall-clock time passes while the fleet flies."""
    return VirtualClock().run(asyncio.wait_for(coro, timeout))


def run_wall(coro, timeout=90):
    """On the wall clock: real daemon processes and zenoh."""
    return asyncio.run(asyncio.wait_for(coro, timeout))


# ------------------------------------------------------------------ config


def test_formation_assign_defaults_to_none_and_takes_auto(paper_yaml):
    assert parse_config_text(paper_yaml).formation.assign == "none"  # the paper's order: reproduction unchanged
    assert parse_config_text(paper_yaml.replace("sampling: exact", "sampling: exact\n  assign: auto")
                             ).formation.assign == "auto"


def test_formation_assign_is_checked(paper_yaml):
    from companion.config import ConfigError

    with pytest.raises(ConfigError, match="formation.assign"):
        parse_config_text(paper_yaml.replace("sampling: exact", "sampling: exact\n  assign: nearest"), "s.yaml")
    text = (EXAMPLES / "formation_change.yaml").read_text()
    bad = text.replace("shape: {type: line", "shape: {assign: auto, type: line", 1)
    assert bad != text
    with pytest.raises(ConfigError, match="assign belongs to the whole formation"):
        parse_config_text(bad, "s.yaml")


# ------------------------------------------------------------------ planning at the ground


def test_plan_entry_in_id_order_crosses_and_auto_does_not():
    none, auto = line_config("none"), line_config("auto")
    p = hovering(none)
    crossing = plan_entry(none, p)
    assert crossing.slots is None and crossing.payload == ""
    assert (crossing.clearance.i, crossing.clearance.j) == (0, 2) and crossing.clearance.distance < 0.01
    plan = plan_entry(auto, p)
    assert sorted(plan.slots) == [1, 2, 3, 4] and plan.payload == wire.format_assignment(plan.slots)
    assert plan.clearance.distance > 0.8
    assert "slots 1->" in plan.describe() and "entry clearance" in plan.describe()


def test_plan_entry_needs_every_agent_and_the_whole_swarm_for_auto():
    cfg = line_config("auto")
    p = hovering(cfg)
    del p[2]
    with pytest.raises(ValueError, match="agent 2 not heard"):
        plan_entry(cfg, p)
    with pytest.raises(ValueError, match="without --target"):
        plan_entry(cfg, hovering(cfg), target=1)
    one = plan_entry(line_config("none"), hovering(cfg), target=1)  # only agent 1 moves; the others stay
    assert one.clearance.distance > 0.3


def test_with_k11_zero_the_slots_are_taken_about_the_agents_centroid():
    cfg = line_config("none")
    cfg = cfg.model_copy(update={"gains": cfg.gains.model_copy(update={"k11": 0.0})})
    far = {i: p + [30.0, 30.0, 0.0] for i, p in hovering(cfg).items()}  # 40 m from the circle's centre
    near = plan_entry(cfg, hovering(cfg))
    assert plan_entry(cfg, far).clearance.distance == pytest.approx(near.clearance.distance)


# ------------------------------------------------------------------ companion check


def test_check_reports_the_entry_with_and_without_assignment(tmp_path):
    for assign in ("none", "auto"):
        path = tmp_path / f"{assign}.yaml"
        path.write_text(yaml.safe_dump(line_config(assign).model_dump(mode="json", exclude_none=True)))
        r = subprocess.run([sys.executable, "-m", "companion.cli", "check", "--config", str(path)],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert "in id order (formation.assign: none): entry clearance 0.00 m (agents 1 and 3, 50% of the way in)" \
            in r.stdout
        assert "formation.assign: auto: slots 1->" in r.stdout
        warned = [ln for ln in r.stdout.splitlines() if ln.startswith("WARNING: the way in")]
        if assign == "none":
            assert len(warned) == 1 and "agents 1 and 3 within 0.00 m" in warned[0] and "auto keeps" in warned[0]
        else:
            assert warned == []


# ------------------------------------------------------------------ daemons (in process)


def min_pair_distance(f: Fleet) -> float:
    p = {i: d.vehicle.state().position[:2] for i, d in f.daemons.items()}
    return min(np.linalg.norm(p[i] - p[j]) for i, j in itertools.combinations(p, 2))


def test_daemons_given_an_assignment_fly_their_slots_without_crossing():
    async def go():
        # k11 = -1: the paper's k11 = -5 (own loop s^2 + s + 5, damped 0.22) makes a 3 m way in violent, clamped
        # at 3.5 m/s and 10.5 m/s^2, and far from a straight line (0.34 m measured against 0.89 m planned)
        cfg = line_config("auto", k11=-1.0, min_separation=0.3)
        async with Fleet(cfg) as f:
            await f.takeoff()
            plan = plan_entry(cfg, {i: d.mocap.latest().position for i, d in f.daemons.items()})
            assert plan.slots != (1, 2, 3, 4)
            await f.start(payload=plan.payload)
            closest = np.inf
            end = now() + 8.0
            while now() < end:
                closest = min(closest, min_pair_distance(f))
                await asyncio.sleep(0.02)
            assert set(f.phases().values()) == {"FORMATION"}  # no separation hold
            assert closest > cfg.safety.min_separation, closest  # measured about 0.47 m (planned: 0.89 m)
            d1 = f.daemons[1]
            h = sample(d1.ctrl.formation, [d1.clock.k_now() - d1.ctrl.k0], cfg.T).hp[0]
            for i, d in f.daemons.items():
                assert d.ctrl.slot == plan.slots[i - 1] - 1 and list(d.ctrl.sigma) == [s - 1 for s in plan.slots]
                at = d.vehicle.state().position[:2]
                assert np.linalg.norm(at - h[d.ctrl.slot]) < 0.2 < np.linalg.norm(at - h[i - 1])  # its slot, not slot i
            assert f.formation_error() < 0.3
    run(go())


def test_daemons_entering_in_id_order_from_the_line_cross_as_in_sitl():
    """The failure this fixes, in process: without an assignment agents 1 and 3 meet on the way in."""
    async def go():
        cfg = line_config("none", k11=-1.0, min_separation=0.3)  # the same swarm, in id order: about 0.09 m
        async with Fleet(cfg) as f:
            await f.formation()
            await f.until(lambda: "HOLD" in f.phases().values(), 8, "a separation hold")
            assert {f.phases()[1], f.phases()[3]} & {"HOLD", "FAILSAFE_LAND"}
    run(go())


def test_a_start_with_a_bad_assignment_is_rejected_with_a_clear_log_line(caplog):
    async def go():
        cfg = line_config("none")
        async with Fleet(cfg, ids=[1]) as f:
            await f.takeoff()
            f.cmd(wire.Command.START, epoch=now() + 1.0, payload="assign=2,1,3")  # three slots, four agents
            bad = (wire.HEADER.pack(wire.MAGIC, wire.VERSION, int(wire.Kind.CMD), 0, 99, now())
                   + wire.CMD_BODY.pack(int(wire.Command.START), 0, now() + 1.0, 0.0, 14) + b"assign=1,1,3,4")
            f.ground.publish(keys.cmd(f.prefix), bad)
            await asyncio.sleep(0.5)
            d = f.daemons[1]
            assert f.phases()[1] == "HOVER" and d.ctrl.k0 is None and d.ctrl.slot == 0
            assert d.drops.get("bad_assignment") == 1
    with caplog.at_level(logging.WARNING, logger="companion"):
        run(go())
    text = "\n".join(r.getMessage() for r in caplog.records)
    assert "START rejected: assign=2,1,3 assigns 3 slots, the swarm has 4 agents" in text
    assert "command dropped: range: CMD.payload 'assign=1,1,3,4': the slots are not a permutation of 1..4" in text


# ------------------------------------------------------------------ ctl start (real processes, real zenoh)


@pytest.mark.slow
def test_ctl_start_refuses_a_crossing_entry_and_starts_the_assigned_one(tmp_path):
    from sim_harness.swarm import Swarm, in_mode

    swarm = Swarm(line_config("none", k11=-1.0, min_separation=0.3), tmp_path / "swarm")
    F = wire.FlightMode

    def ctl_start(config) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "companion.cli", "ctl", "start", "--config", str(config),
                               "--lead", "1", "--wait", "1.5"], capture_output=True, text=True, timeout=60,
                              env=swarm.env)
    try:
        swarm.start()

        async def hover():
            await swarm.wait_for(lambda v: len(v.states) == 4, 60)
            await swarm.command(wire.Command.TAKEOFF, arg=0.5)
            await swarm.wait_for(in_mode(F.HOVER), 60)
        run_wall(hover(), 120)
        r = ctl_start(swarm.config_path)
        assert r.returncode == 1, r.stdout + r.stderr
        assert "start refused: flying straight in from where they hover to their slots, agents 1 and 3 come " \
               "within 0.0" in r.stderr and "safety.min_separation = 0.3 m" in r.stderr
        assert "formation.assign: auto" in r.stderr and "Traceback" not in r.stderr
        run_wall(swarm.wait_for(in_mode(F.HOVER), 10))  # nothing was sent: still hovering
        assert not any("ground: start" in (swarm.out / f"agent{i}.log").read_text() for i in (1, 2, 3, 4))

        auto = yaml.safe_load(swarm.config_path.read_text())
        auto["formation"]["assign"] = "auto"
        auto_path = tmp_path / "auto.yaml"
        auto_path.write_text(yaml.safe_dump(auto, sort_keys=False))
        r = ctl_start(auto_path)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "slots 1->3, 2->4, 3->2, 4->1; entry clearance 0.89 m" in r.stdout
        run_wall(swarm.wait_for(in_mode(F.FORMATION), 30))
        logs = [(swarm.out / f"agent{i}.log").read_text() for i in (1, 2, 3, 4)]
        assert all(f"slot {s} (assign=3,4,2,1)" in log for s, log in zip((3, 4, 2, 1), logs))
    finally:
        swarm.close()


# ------------------------------------------------------------------ formation.entry: the way in is h itself


def entry_config(entry: float = 6.0, assign: str = "auto", **safety):
    cfg = line_config(assign, k11=-1.0, **safety)
    return cfg.model_copy(update={"formation": cfg.formation.model_copy(update={"entry": entry})})


def test_formation_entry_is_a_whole_formation_key(paper_yaml):
    from companion.config import ConfigError

    assert parse_config_text(paper_yaml).formation.entry == 0.0  # the paper starts on the shape
    text = (EXAMPLES / "formation_change.yaml").read_text()
    with pytest.raises(ConfigError, match="entry belongs to the whole formation"):
        parse_config_text(text.replace("shape: {type: line", "shape: {entry: 2, type: line", 1), "f.yaml")


def test_plan_entry_sends_the_hover_positions_and_checks_the_blended_paths():
    cfg = entry_config()
    plan = plan_entry(cfg, hovering(cfg))
    slots, positions = wire.parse_start_payload(plan.payload)
    assert slots == plan.slots and positions == tuple(tuple(a.initial.p) for a in cfg.agents)
    # the blend from the line into the circle keeps them apart, and the check measured h's own paths
    assert 0.5 < plan.clearance.distance < 1.0, plan.describe()


def test_daemons_with_an_entry_start_where_they_hover_and_end_on_their_slots():
    async def go():
        cfg = entry_config(entry=6.0, min_separation=0.3)
        async with Fleet(cfg) as f:
            await f.takeoff()
            at_start = {i: d.mocap.latest().position[:2] for i, d in f.daemons.items()}
            plan = plan_entry(cfg, {i: d.mocap.latest().position for i, d in f.daemons.items()})
            await f.start(payload=plan.payload)
            d1 = f.daemons[1]
            h0 = sample(d1.ctrl.formation, [0], cfg.T).hp[0]
            for i, d in f.daemons.items():  # h(0) of each agent's slot is where it hovered: no step at the epoch
                assert np.linalg.norm(h0[d.ctrl.slot] - at_start[i]) < 0.02
            closest = np.inf
            end = now() + 6.0
            while now() < end:
                closest = min(closest, min_pair_distance(f))
                await asyncio.sleep(0.02)
            assert set(f.phases().values()) == {"FORMATION"}
            # they lag h a little on the lagged plant: 0.67 m measured against 0.89 m along h (0.47 m without an entry)
            assert closest > 0.7 * plan.clearance.distance, (closest, plan.clearance.distance)
            assert f.formation_error() < 0.3
    run(go())


def test_a_start_whose_hover_positions_do_not_fit_the_swarm_is_rejected():
    async def go():
        cfg = entry_config()
        async with Fleet(cfg, ids=[1]) as f:
            await f.takeoff()
            f.cmd(wire.Command.START, epoch=now() + 1.0, payload="from=0,0/1,1")  # two positions, four agents
            await asyncio.sleep(0.5)
            assert f.phases()[1] == "HOVER" and f.daemons[1].drops.get("bad_entry") == 1
    run(go())
