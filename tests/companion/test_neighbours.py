"""Delay accounting: tau from sample indices, duplicates, order, future stamps, edge rules."""

import numpy as np
import pytest

from companion.neighbours import NeighbourTable
from companion.wire import FlightMode, State

T = 0.05


def state(sender, k, meas, mode=FlightMode.FORMATION):
    return State(sender=sender, seq=k % 2**32, send_time=meas, k=k, meas_time=meas, dim=2,
                 position=(1.0, 2.0, 0.0), velocity=(0.0, 0.0, 0.0), mode=mode)


def test_tau_is_the_age_in_samples_of_the_newest_sample():
    nt = NeighbourTable(1, T, tau_max=3, timeout=1.0)
    assert nt.accept(state(2, 100, 5.0), 5.1, 102) is None
    (e,) = nt.edges(102, {2: 1.0}, 5.1)
    assert e.tau == 2 and e.used and abs(e.sample.delay - 0.1) < 1e-12


def test_edge_beyond_tau_max_is_not_used():
    nt = NeighbourTable(1, T, tau_max=3, timeout=1.0)
    nt.accept(state(2, 100, 5.0), 5.01, 100)
    (e,) = nt.edges(104, {2: 1.0}, 5.2)
    assert not e.used and e.why == "tau > tau_max"


def test_stale_neighbour_is_not_used():
    nt = NeighbourTable(1, T, tau_max=3, timeout=0.5)
    nt.accept(state(2, 100, 5.0), 5.0, 100)
    (e,) = nt.edges(101, {2: 1.0}, 5.6)
    assert not e.used and e.why == "stale"


def test_neighbour_not_in_formation_is_not_followed():
    nt = NeighbourTable(1, T, tau_max=3, timeout=1.0)
    nt.accept(state(2, 100, 5.0, FlightMode.FAILSAFE), 5.0, 100)
    assert nt.edges(100, {2: 1.0}, 5.0)[0].why == "not in formation"


def test_never_heard_neighbour_is_reported():
    nt = NeighbourTable(1, T, tau_max=3, timeout=1.0)
    assert nt.edges(100, {3: 1.0}, 5.0)[0].why == "never heard"


def test_duplicates_and_out_of_order_samples_are_dropped():
    nt = NeighbourTable(1, T, tau_max=3, timeout=1.0)
    assert nt.accept(state(2, 100, 5.0), 5.0, 100) is None
    assert nt.accept(state(2, 100, 5.0), 5.0, 100) == "duplicate"
    assert nt.accept(state(2, 99, 4.95), 5.0, 100) == "out_of_order"
    assert nt.links[2].received == 1


def test_future_stamped_samples_are_flagged():
    nt = NeighbourTable(1, T, tau_max=3, timeout=1.0, future_tolerance=0.05)
    assert nt.accept(state(2, 100, 6.0), 5.0, 100) == "future"
    assert nt.accept(state(2, 105, 5.0), 5.0, 100) == "future"  # k ahead of the receiver's clock
    assert nt.links[2].future == 2


def test_own_messages_are_ignored():
    nt = NeighbourTable(1, T, tau_max=3, timeout=1.0)
    assert nt.accept(state(1, 100, 5.0), 5.0, 100) == "own"


def test_stats_give_delay_percentiles_and_loss():
    nt = NeighbourTable(1, T, tau_max=3, timeout=1.0)
    for k in range(100, 200):
        if k % 10 == 0:
            continue  # 10 % lost
        nt.accept(state(2, k, k * T), k * T + 0.002 + 0.001 * (k % 3), k)
    s = nt.stats(200, {2})[0]
    assert s.neighbour == 2 and s.active
    assert 2.0 <= s.mean_ms <= 4.0 and s.max_ms <= 4.0 + 1e-6
    assert abs(s.loss - 0.1) < 0.02


def test_newest_at_ignores_samples_from_the_future_of_k():
    nt = NeighbourTable(1, T, tau_max=3, timeout=1.0)
    for k in (100, 101, 102):
        nt.accept(state(2, k, k * T), k * T, 102)
    assert nt.links[2].newest_at(101).k == 101
    assert np.allclose(nt.links[2].newest_at(102).p, [1.0, 2.0, 0.0])


def test_inject_uses_the_newest_sample_at_least_tau_ij_old():
    nt = NeighbourTable(1, T, tau_max=3, timeout=1.0, inject={2: 2, 3: 0})
    for k in range(100, 106):
        nt.accept(state(2, k, k * T), k * T, k)
        nt.accept(state(3, k, k * T), k * T, k)
    e2, e3 = nt.edges(105, {2: 1.0, 3: 1.0}, 105 * T)
    assert (e2.sample.k, e2.tau, e2.injected, e2.used) == (103, 2, 2, True)
    assert (e3.sample.k, e3.tau, e3.injected) == (105, 0, 0)


def test_inject_delay_is_tau_ij_while_the_link_is_faster_and_the_links_beyond():
    def edge(link_samples):  # the link delivers sample k link_samples samples late
        nt = NeighbourTable(1, T, tau_max=3, timeout=1.0, inject={2: 2})
        for k in range(100, 106 - link_samples):
            nt.accept(state(2, k, k * T), (k + link_samples) * T, k + link_samples)
        (e,) = nt.edges(105, {2: 1.0}, 105 * T)
        return e.sample.k, e.tau, e.used
    assert edge(1) == (103, 2, True)
    assert edge(3) == (102, 3, True)  # the newest heard is older than k - tau_ij
    assert edge(4) == (101, 4, False)  # > tau_max: dropped (Remark 4)


def test_injected_tau_above_tau_max_drops_the_edge():
    nt = NeighbourTable(1, T, tau_max=3, timeout=1.0, inject={2: 4})
    for k in range(100, 106):
        nt.accept(state(2, k, k * T), k * T, k)
    (e,) = nt.edges(105, {2: 1.0}, 105 * T)
    assert not e.used and e.why == "tau > tau_max" and e.tau == 4


def test_inject_keeps_history_beyond_tau_max():
    nt = NeighbourTable(1, T, tau_max=3, timeout=1.0, inject={2: 3})
    plain = NeighbourTable(1, T, tau_max=3, timeout=1.0)
    for k in range(100, 120):
        nt.accept(state(2, k, k * T), k * T, k)
        plain.accept(state(2, k, k * T), k * T, k)
    assert len(nt.links[2].samples) == nt.depth > len(plain.links[2].samples) == 3 + 2


def test_an_injected_edge_is_stale_only_when_nothing_was_heard_within_the_timeout():
    nt = NeighbourTable(1, T, tau_max=3, timeout=0.12, inject={2: 3})
    for k in range(100, 106):
        nt.accept(state(2, k, k * T), k * T, k)
    (e,) = nt.edges(105, {2: 1.0}, 105 * T + 0.01)  # its sample is 0.15 s old, but 2 was heard just now
    assert e.used and e.tau == 3
    (e,) = nt.edges(105, {2: 1.0}, 105 * T + 0.2)
    assert not e.used and e.why == "stale"


def test_without_inject_the_newest_sample_is_used():
    nt = NeighbourTable(1, T, tau_max=3, timeout=1.0)
    for k in range(100, 106):
        nt.accept(state(2, k, k * T), k * T, k)
    (e,) = nt.edges(105, {2: 1.0}, 105 * T)
    assert (e.sample.k, e.tau, e.injected) == (105, 0, 0)


# ------------------------------------------------------------------ plausibility (issue 8)

MAX_SPEED = float(np.hypot(3.5, 1.0))  # what the daemon passes for the default safety limits


def at(sender, k, meas, p, recv=None):
    """A STATE of ``sender`` for sample k measured at ``meas`` at position p (3D)."""
    return State(sender=sender, seq=k % 2**32, send_time=meas, k=k, meas_time=meas, dim=3,
                 position=tuple(float(c) for c in p), velocity=(0.0, 0.0, 0.0), mode=FlightMode.FORMATION)


def checked(**kw):
    return NeighbourTable(1, T, tau_max=3, timeout=0.5, max_speed=MAX_SPEED, **kw)


def test_a_state_further_than_the_sender_can_fly_is_dropped_as_an_implausible_jump():
    nt = checked()
    assert nt.accept(at(2, 100, 5.0, (1.0, 2.0, 1.0)), 5.0, 100) is None
    assert nt.accept(at(2, 101, 5.05, (4.0, 2.0, 1.0)), 5.05, 101) == "implausible_jump"  # 3 m in 50 ms
    (e,) = nt.edges(101, {2: 1.0}, 5.05)
    assert e.used and e.sample.k == 100 and np.allclose(e.sample.p, [1.0, 2.0, 1.0])
    assert nt.positions(5.05)[2].tolist() == [1.0, 2.0, 1.0]  # nor does the separation monitor see it
    assert nt.links[2].implausible == 1
    dist, dt, bound = nt.links[2].last_jump
    assert dist == 3.0 and abs(dt - 0.05) < 1e-9 and abs(bound - (1.5 * MAX_SPEED * 0.05 + 0.2)) < 1e-9


def test_flight_at_the_speed_limit_with_mocap_noise_and_lost_samples_is_never_rejected():
    rng = np.random.default_rng(8)
    nt = checked()
    r, w = 2.0, MAX_SPEED / 2.0  # a circle flown at MAX_SPEED
    for k in range(1000, 1600):
        if k % 7 == 0:
            continue  # lost on the way: the next one comes 2 T later
        t = k * T
        p = np.array([r * np.cos(w * t), r * np.sin(w * t), 1.0]) + rng.normal(0.0, 0.005, 3)  # 5 mm mocap noise
        assert nt.accept(at(2, k, t, p), t + 0.003, k) is None, k
    assert nt.links[2].implausible == 0


@pytest.mark.parametrize("ahead", [0, 1], ids=["same_k", "next_k"])
def test_a_forged_3_m_spike_for_3_s_is_rejected_while_the_real_agents_states_keep_being_used(ahead):
    """The issue's attack: someone publishes STATEs for agent 2, 3 m off, for 3 s, each one arriving just before
    agent 2's own (with its k, or the next one). Every forged state is dropped, every real one used."""
    nt = checked()
    real = lambda k: np.array([0.5 + 0.5 * (k - 100) * T, -1.0, 1.0])  # noqa: E731 - agent 2 flies at 0.5 m/s
    assert nt.accept(at(2, 100, 100 * T, real(100)), 100 * T, 100) is None
    for k in range(101, 161):  # 60 samples: 3 s at 20 Hz
        t = k * T
        forged = real(k + ahead) + np.array([3.0, 0.0, 0.0])
        assert nt.accept(at(2, k + ahead, t + ahead * T, forged), t + 0.001, k) == "implausible_jump"
        assert nt.accept(at(2, k, t, real(k)), t + 0.002, k) is None  # not "duplicate"/"out_of_order"
        (e,) = nt.edges(k, {2: 1.0}, t + 0.002)
        assert e.used and e.tau == 0 and np.allclose(e.sample.p, real(k))
    link = nt.links[2]
    assert link.implausible == 60 and link.track_switches == 0 and link.loss() == 0.0


def test_a_rejected_state_leaves_the_duplicate_order_and_loss_bookkeeping_alone():
    nt = checked()
    nt.accept(at(2, 100, 5.0, (0.0, 0.0, 1.0)), 5.0, 100)
    assert nt.accept(at(2, 101, 5.05, (9.0, 0.0, 1.0)), 5.05, 101) == "implausible_jump"
    link = nt.links[2]
    assert (link.latest.k, link.received, link.expected, link.duplicates) == (100, 1, 1, 0)
    assert nt.accept(at(2, 101, 5.05, (0.1, 0.0, 1.0)), 5.06, 101) is None  # the real k = 101 after the forged one
    assert (link.latest.k, link.received, link.expected, link.loss()) == (101, 2, 2, 0.0)


def test_a_neighbour_that_really_jumped_becomes_its_track_after_recover_after_consistent_states():
    """E.g. mocap re-acquired it 3 m away, or the first state heard was a forged one: after recover_after
    consistent states in a row (nothing accepted in between) they replace the accepted track."""
    nt = checked()
    assert nt.recover_after == 10  # a neighbour_timeout (0.5 s) of samples at 20 Hz
    nt.accept(at(2, 100, 100 * T, (0.0, 0.0, 1.0)), 100 * T, 100)
    for k in range(101, 110):
        assert nt.accept(at(2, k, k * T, (3.0, 0.01 * k, 1.0)), k * T, k) == "implausible_jump"
        assert nt.edges(k, {2: 1.0}, k * T)[0].sample.k == 100
    assert nt.accept(at(2, 110, 110 * T, (3.0, 1.1, 1.0)), 110 * T, 110) is None
    link = nt.links[2]
    assert link.track_switches == 1 and [s.k for s in link.samples] == list(range(111 - nt.depth, 111))
    assert nt.accept(at(2, 111, 111 * T, (3.0, 1.11, 1.0)), 111 * T, 111) is None  # the new track goes on
    (e,) = nt.edges(111, {2: 1.0}, 111 * T)
    assert e.used and np.allclose(e.sample.p, [3.0, 1.11, 1.0])


def test_implausible_states_that_are_not_consistent_with_each_other_never_become_the_track():
    rng = np.random.default_rng(3)
    nt = checked()
    nt.accept(at(2, 100, 100 * T, (0.0, 0.0, 1.0)), 100 * T, 100)
    for k in range(101, 131):  # 1.5 s of states 20 m or more away (it could have flown 8 m), each far from the last
        p = (20.0 + 10.0 * (k % 2), rng.uniform(-4, 4), 1.0)
        assert nt.accept(at(2, k, k * T, p), k * T, k) == "implausible_jump"
    assert nt.links[2].track_switches == 0 and nt.links[2].latest.k == 100


def test_a_neighbour_silent_for_a_while_may_reappear_as_far_as_it_could_have_flown():
    nt = checked()
    nt.accept(at(2, 100, 100 * T, (0.0, 0.0, 1.0)), 100 * T, 100)
    assert nt.accept(at(2, 140, 140 * T, (5.0, 0.0, 1.0)), 140 * T, 140) is None  # 5 m in 2 s: 2.5 m/s


def test_without_max_speed_positions_are_not_checked():
    nt = NeighbourTable(1, T, tau_max=3, timeout=0.5)
    nt.accept(at(2, 100, 5.0, (0.0, 0.0, 1.0)), 5.0, 100)
    assert nt.accept(at(2, 101, 5.05, (9.0, 0.0, 1.0)), 5.05, 101) is None


def peer(sender, k, meas, mode, p=(1.0, 2.0, 0.0)):
    return State(sender=sender, seq=k % 2**32, send_time=meas, k=k, meas_time=meas, dim=2, position=p,
                 velocity=(0.0, 0.0, 0.0), mode=mode)


def test_peers_in_the_air_out_of_formation_are_in_the_formations_way():
    nt = NeighbourTable(1, T, tau_max=3, timeout=0.5)
    for j, mode in {2: FlightMode.HOLD, 3: FlightMode.HOVER, 4: FlightMode.FORMATION, 5: FlightMode.LANDED,
                    6: FlightMode.FAILSAFE_LAND, 7: FlightMode.IDLE}.items():
        nt.accept(peer(j, 100, 5.0, mode), 5.0, 100)
    assert nt.out_of_formation(5.1) == {2: "HOLD", 3: "HOVER", 6: "FAILSAFE_LAND"}


def test_a_peer_silent_after_it_was_heard_in_the_air_is_in_the_way_while_the_others_are_heard():
    nt = NeighbourTable(1, T, tau_max=3, timeout=0.5)
    nt.accept(peer(2, 100, 5.0, FlightMode.FORMATION), 5.0, 100)
    nt.accept(peer(3, 112, 5.6, FlightMode.FORMATION), 5.6, 112)
    assert nt.out_of_formation(5.6) == {2: "silent for 0.60 s, last heard in FORMATION"}


def test_every_peer_falling_silent_together_puts_none_in_the_way():
    nt = NeighbourTable(1, T, tau_max=3, timeout=0.5)
    nt.accept(peer(2, 100, 5.0, FlightMode.FORMATION), 5.0, 100)
    nt.accept(peer(3, 101, 5.05, FlightMode.HOLD), 5.05, 101)
    assert nt.out_of_formation(5.6) == {}  # the network is down: NetworkLost's business


def test_a_peer_last_heard_on_the_ground_is_in_nobodys_way_even_when_silent():
    nt = NeighbourTable(1, T, tau_max=3, timeout=0.5)
    nt.accept(peer(2, 100, 5.0, FlightMode.LANDED), 5.0, 100)
    nt.accept(peer(3, 112, 5.6, FlightMode.FORMATION), 5.6, 112)
    assert nt.out_of_formation(5.6) == {}


def test_in_the_plane_a_landed_peer_is_an_obstacle_at_ground_level_and_one_in_the_air_at_our_height():
    nt = NeighbourTable(1, T, tau_max=3, timeout=0.5)
    nt.accept(peer(2, 100, 5.0, FlightMode.LANDED, (1.0, 2.0, 0.0)), 5.0, 100)
    nt.accept(peer(3, 100, 5.0, FlightMode.HOLD, (1.1, 2.0, 0.0)), 5.0, 100)
    own, pos = nt.obstacles(5.0, np.array([1.0, 2.0, 0.7]), 2, 0.5)
    assert own.tolist() == [1.0, 2.0, 0.5]
    assert pos[2].tolist() == [1.0, 2.0, 0.0] and pos[3].tolist() == [1.1, 2.0, 0.5]


def test_in_3d_the_obstacles_are_the_measured_positions():
    nt = NeighbourTable(1, T, tau_max=3, timeout=0.5)
    nt.accept(peer(2, 100, 5.0, FlightMode.LANDED, (1.0, 2.0, 0.1)), 5.0, 100)
    own, pos = nt.obstacles(5.0, np.array([1.0, 2.0, 0.7]), 3, 0.5)
    assert own.tolist() == [1.0, 2.0, 0.7] and pos[2].tolist() == [1.0, 2.0, 0.1]


def test_a_peer_whose_clock_is_ahead_is_still_an_obstacle_where_it_says_it_hovers():
    from companion.neighbours import NeighbourTable
    from companion.wire import FlightMode, State

    t = NeighbourTable(1, 0.05, 3, 0.5)
    now = 1000.0
    ahead = now + 0.3  # its clock, 0.3 s ahead: every state "future"
    msg = State(sender=3, seq=1, send_time=ahead, k=int(ahead / 0.05), meas_time=ahead, dim=2,
                position=(1.0, 2.0, 0.0), velocity=(0.0, 0.0, 0.0), mode=FlightMode.HOVER)
    assert t.accept(msg, now, int(now / 0.05)) == "future"
    assert t.links[3].latest is None  # never used by the control law
    assert t.out_of_formation(now + 0.01) == {3: "HOVER"}
    _, obstacles = t.obstacles(now + 0.01, (0.0, 0.0, 0.0), 2, 1.0)
    assert list(obstacles) == [3] and list(obstacles[3][:2]) == [1.0, 2.0]
