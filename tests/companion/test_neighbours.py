"""Delay accounting: tau from sample indices, duplicates, order, future stamps, edge rules."""

import numpy as np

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
