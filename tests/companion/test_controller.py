"""companion.controller: one agent's protocol (5), tracking law and hold, with no IO and no clock."""

from __future__ import annotations

import numpy as np
import pytest

from companion import wire
from companion.controller import HEIGHT_P, BadAssignment, FormationController
from companion.core.formation import FormationSequence, sample
from companion.core.protocol import agent_input
from companion.neighbours import NeighbourTable
from companion.scenario import build
from tests.companion.daemon_harness import make_config

CIRCLE = "{type: circle, radius: 0.8, omega: 0.5}"


def controller(cfg=None, agent_id=1) -> FormationController:
    cfg = cfg or make_config()
    return FormationController(cfg, build(cfg), agent_id, NeighbourTable(agent_id, cfg.T, cfg.delays.tau_max, 0.5))


def test_a_start_assigning_the_wrong_number_of_slots_is_a_bad_assignment():
    c = controller()
    with pytest.raises(BadAssignment, match="assigns 3 slots, the swarm has 4 agents"):
        c.prepare_start([2, 1, 3], None)


def test_a_prepared_start_takes_effect_only_when_it_begins():
    c = controller()
    c.prepare_start([2, 1, 3, 4], None)
    assert c.slot == 0 and c.next_slot == 1 and c.k0 is None
    c.begin(500)
    assert c.k0 == 500 and c.slot == 1 and list(c.sigma) == [1, 0, 2, 3]


def test_a_bad_formation_from_the_ground_is_refused_and_the_running_one_kept():
    c = controller()
    before = c.formation
    with pytest.raises(ValueError):
        c.set_formation("{type: circle, radius: -1}", 100)
    with pytest.raises(ValueError):
        c.set_formation("[not, a, mapping", 100)
    assert c.formation is before


def test_a_new_formation_blends_in_from_its_start_sample():
    c = controller()
    c.begin(100)
    c.set_formation(CIRCLE, 140)
    assert isinstance(c.formation, FormationSequence)
    assert c.formation.start_times[1] == pytest.approx(40 * c.T)


def test_direct_mode_sends_the_measured_velocity_plus_T_u_with_u_from_protocol_5():
    cfg = make_config()
    c = controller(cfg)
    c.begin(0)
    p3, v3 = np.array([0.3, -0.2, 0.5]), np.array([0.1, 0.0, 0.0])
    (v_sp, a_sp), info, edges = c.formation_setpoint(10, p3, v3, now=0.0)
    s = sample(c.formation, [10], cfg.T, exact=c.sc.exact)
    eps = np.stack([p3[:2] - s.hp[0, 0], v3[:2] - s.hv[0, 0]])
    u = agent_input(eps, s.ha[0, 0], np.zeros((0, 2, 2)), np.zeros(0), c.sc.gains)  # no neighbour heard yet
    assert np.allclose(a_sp[:2], u) and np.allclose(v_sp[:2], v3[:2] + cfg.T * u)
    assert all(not e.used for e in edges)


def test_in_two_axes_the_height_is_held_above_the_take_off_ground():
    c = controller()
    c.begin(0)
    c.ground_z, c.altitude = -0.4, 1.0
    (v_sp, _), _, _ = c.formation_setpoint(0, np.array([0.0, 0.0, 0.2]), np.zeros(3), now=0.0)
    assert v_sp[2] == pytest.approx(HEIGHT_P * (-0.4 + 1.0 - 0.2))


def test_the_hold_latches_its_point_and_steers_back_to_it():
    cfg = make_config()
    c = controller(cfg)
    first, _ = c.hold_setpoint(np.array([1.0, 2.0, 1.0]))
    assert np.allclose(first, 0.0)
    v, _ = c.hold_setpoint(np.array([1.2, 2.0, 1.0]))
    assert v[0] < 0 and v[0] == pytest.approx(-cfg.vehicle.hold_kp * 0.2 - cfg.vehicle.hold_ki * cfg.T * 0.2)


def test_the_hold_commands_the_velocity_in_the_autopilots_belief_low_passed_by_velocity_bias_tau():
    cfg = make_config()
    assert cfg.mocap.velocity_source == "estimator"
    c = controller(cfg)
    p, v_mocap, v_px4 = np.array([1.0, 2.0, 1.0]), np.zeros(3), np.array([0.1, 0.0, 0.0])
    c.hold_setpoint(p, v3=v_mocap, v_vehicle=v_px4)
    v, _ = c.hold_setpoint(p, v3=v_mocap, v_vehicle=v_px4)
    a = cfg.T / (cfg.vehicle.velocity_bias_tau + cfg.T)
    assert v[0] == pytest.approx(0.1 * (1 - (1 - a) ** 2))  # two low-pass steps towards the 0.1 m/s bias


def test_hold_kv_damps_the_hover_with_the_mocap_velocity():
    cfg = make_config()
    cfg = cfg.model_copy(update={"vehicle": cfg.vehicle.model_copy(update={"hold_kv": 0.8,
                                                                          "velocity_bias_tau": 0.0})})
    c = controller(cfg)
    p = np.array([1.0, 2.0, 1.0])
    c.hold_setpoint(p, v3=np.zeros(3))
    v, _ = c.hold_setpoint(p, v3=np.array([0.2, -0.1, 0.0]))
    assert v == pytest.approx([-0.16, 0.08, 0.0])


def test_a_velocity_bias_tau_of_zero_turns_the_correction_off():
    cfg = make_config()
    cfg = cfg.model_copy(update={"vehicle": cfg.vehicle.model_copy(update={"velocity_bias_tau": 0.0})})
    c = controller(cfg)
    p = np.array([1.0, 2.0, 1.0])
    for _ in range(5):
        v, _ = c.hold_setpoint(p, v3=np.zeros(3), v_vehicle=np.array([0.1, 0.0, 0.0]))
    assert np.allclose(v, 0.0)


def test_the_hold_follows_the_vehicle_until_the_autopilot_takes_our_setpoints():
    c = controller()
    c.hold_setpoint(np.array([0.0, 0.0, 1.0]), latch=False)
    v, _ = c.hold_setpoint(np.array([0.5, 0.0, 1.0]), latch=False)
    assert np.allclose(v, 0.0) and np.allclose(c.hold_point, [0.5, 0.0, 1.0])


def test_a_hold_point_is_never_below_the_ground_plus_20_cm():
    c = controller()
    c.ground_z = 0.1
    c.hold_setpoint(np.array([0.0, 0.0, 0.05]))
    assert c.hold_point[2] == pytest.approx(0.3)


def test_the_reference_starts_from_the_vehicle_and_restarts_after_a_pause():
    cfg = make_config()
    cfg = cfg.model_copy(update={"control": cfg.control.model_copy(update={"mode": "reference"})})
    c = controller(cfg)
    c.begin(0)
    c.formation_setpoint(0, np.array([0.3, 0.1, 0.5]), np.zeros(3), now=0.0)
    _, info, _ = c.formation_setpoint(1, np.array([0.3, 0.1, 0.5]), np.zeros(3), now=0.05)
    assert np.linalg.norm(info["ref"]["p"] - [0.3, 0.1]) < 0.05  # one step of the double integrator from p
    c.idle()
    _, info, _ = c.formation_setpoint(2, np.array([-1.0, 0.0, 0.5]), np.zeros(3), now=0.1)
    assert np.allclose(info["ref"]["p"], [-1.0, 0.0])


def test_kv_does_not_damp_on_a_velocity_that_was_not_measured():
    """No velocity fit yet (the first pose after a gap): the daemon passes zeros, which kv must not take
    for a vehicle at rest and push the setpoint by kv times the reference's velocity."""
    cfg = make_config()
    cfg = cfg.model_copy(update={"control": cfg.control.model_copy(update={"mode": "reference", "kv": 1.0})})
    plain = cfg.model_copy(update={"control": cfg.control.model_copy(update={"kv": 0.0})})
    out = []
    for c_cfg, measured in ((cfg, False), (plain, True), (cfg, True)):
        c = controller(c_cfg)
        c.begin(0)
        p, v = np.array([0.3, 0.1, 0.5]), np.array([0.2, -0.1, 0.0])
        c.formation_setpoint(0, p, v, now=0.0)
        (v_sp, _), _, _ = c.formation_setpoint(1, p, np.zeros(3), now=0.05, v_measured=measured)
        out.append(v_sp)
    assert out[0] == pytest.approx(out[1])  # unmeasured: as without kv
    assert out[2] != pytest.approx(out[1])  # measured zeros: damped


def test_h_sampled_in_blocks_is_the_formation_sample_at_every_kappa_also_after_a_formation_change():
    """h(kappa) is computed H_BLOCK samples at a time and cached: each value is sample()'s own at that kappa,
    in any order of asking (a neighbour's older sample, a jump ahead), and a new formation is never answered
    from the old one's cache."""
    c = controller()
    c.begin(0)

    def expect(kappa):
        s = sample(c.formation, [max(kappa, 0)], c.T, exact=c.sc.exact)
        return s.hp[0], s.hv[0], s.ha[0]

    for kappa in [0, 1, 2, 9, 7, 3, -1, 40, 38, 500, 41, 5, 1000, 999, 1001]:
        for got, want in zip(c.h(kappa), expect(kappa)):
            assert np.array_equal(got, want), kappa
    assert len(c._h_cache) <= 2 * c.cfg.delays.tau_max + 8 + 2 * 8  # bounded however it is asked
    c.set_formation(CIRCLE, 1010)
    for kappa in [1000, 1001, 1020, 1100]:
        for got, want in zip(c.h(kappa), expect(kappa)):
            assert np.array_equal(got, want), kappa


def test_in_neighbours_is_a_fresh_dict_of_the_graph_at_kappa():
    c = controller()
    a = c.in_neighbours(0)
    A = c.sc.schedule.adjacency_at(0)
    assert a == {int(j) + 1: float(A[0, j]) for j in np.nonzero(A[0])[0]}
    a[99] = 1.0  # the caller's to change
    assert 99 not in c.in_neighbours(0)


def test_the_schedules_out_neighbours_are_the_agents_that_listen_to_this_one():
    cfg = make_config()
    A = sum(g.A for g in build(cfg).schedule.graphs)
    for i in range(cfg.n):
        c = controller(cfg, i + 1)
        assert c.schedule_out_neighbours() == [int(j) + 1 for j in np.nonzero(A[:, i])[0]]
        assert c.schedule_in_neighbours() == [int(j) + 1 for j in np.nonzero(A[i])[0]]
    assert any(controller(cfg, i + 1).schedule_out_neighbours() != controller(cfg, i + 1).schedule_in_neighbours()
               for i in range(cfg.n))  # a directed schedule: the two differ somewhere


def _with_neighbour_4(consensus: str, e: np.ndarray) -> np.ndarray:
    """u of agent 1 (it hears agent 4) at its second formation sample, with its own vehicle and agent 4's
    both off by the same position error ``e`` at that sample."""
    cfg = make_config()
    cfg = cfg.model_copy(update={"control": cfg.control.model_copy(update={"mode": "reference",
                                                                           "consensus": consensus})})
    c = controller(cfg)
    c.begin(0)
    p = np.array([0.3, 0.1, 0.5])
    c.formation_setpoint(0, p, np.zeros(3), now=0.0)
    tp, _ = c.tracked(1)
    x4 = tp[c.sigma[3]] + e
    c.neighbours.accept(wire.State(sender=4, seq=1, send_time=0.05, k=1, meas_time=0.05, dim=2,
                                   position=(float(x4[0]), float(x4[1]), 0.0), velocity=(0.0, 0.0, 0.0),
                                   mode=wire.FlightMode.FORMATION), 0.05, 1)
    _, info, edges = c.formation_setpoint(1, p + np.r_[e, 0.0], np.zeros(3), now=0.05)
    assert [x.j for x in edges if x.used] == [4]
    return np.asarray(info["u"])


def test_consensus_measured_lets_a_tracking_error_that_both_share_cancel_in_the_neighbour_sum():
    e = np.array([0.04, -0.03])
    g = make_config().gains
    measured = _with_neighbour_4("measured", e) - _with_neighbour_4("measured", np.zeros(2))
    reference = _with_neighbour_4("reference", e) - _with_neighbour_4("reference", np.zeros(2))
    assert np.allclose(measured, 0.0, atol=1e-12)
    assert np.allclose(reference, g.k21 * e, atol=1e-12)  # a_14 = 1: (5) as written moves r_1 by K2 e
