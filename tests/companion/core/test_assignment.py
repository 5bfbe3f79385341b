"""Slot assignment (minimum sum of squared distances) and the straight-line entry clearance."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from companion.core.assignment import assign_slots, assignment_cost, entry_clearance, hungarian
from companion.core.formation import circle, sample


def brute_force(cost: np.ndarray) -> float:
    n = cost.shape[0]
    return min(sum(cost[i, p[i]] for i in range(n)) for p in itertools.permutations(range(n)))


def spawn_line(n: int, y: float = -2.5, spacing: float = 1.0) -> np.ndarray:
    """Agents hovering on a line, as PX4 SITL spawns them."""
    return np.array([[spacing * (m - (n - 1) / 2), y] for m in range(n)])


def paper_circle_slots(n: int = 4) -> np.ndarray:
    """The paper's circle at kappa = 0, phases 2 pi (i - 1) / N."""
    return sample(circle(n, 1.0, 0.5), [0], 0.05).hp[0]


def test_entering_the_papers_circle_from_a_spawn_line_in_id_order_crosses():
    start, slots = spawn_line(4), paper_circle_slots(4)
    c = entry_clearance(start, slots)
    assert (c.i, c.j) == (0, 2)  # agents 1 and 3 meet: through agent 2's neighbourhood, as in SITL
    assert c.distance < 1e-9 and c.s == pytest.approx(0.5)


def test_the_assignment_enters_the_same_circle_without_crossing():
    start, slots = spawn_line(4), paper_circle_slots(4)
    perm = assign_slots(start, slots)
    assert sorted(perm) == [0, 1, 2, 3] and list(perm) != [0, 1, 2, 3]
    assert assignment_cost(start, slots, perm) < assignment_cost(start, slots, np.arange(4))
    assert entry_clearance(start, slots[perm]).distance > 0.8


def test_agents_already_on_their_slots_keep_them():
    slots = paper_circle_slots(6)
    assert list(assign_slots(slots + 0.05, slots)) == list(range(6))
    square = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    assert list(assign_slots(np.zeros((4, 2)), square)) == [0, 1, 2, 3]  # all tied: nobody swaps


def test_the_assignment_does_not_depend_on_where_the_formation_centre_is():
    rng = np.random.default_rng(3)
    start, slots = rng.normal(size=(7, 2)) * 3, rng.normal(size=(7, 2))
    assert list(assign_slots(start, slots)) == list(assign_slots(start, slots + [40.0, -25.0]))  # k11 = 0: free


def test_hungarian_is_optimal_against_brute_force():
    rng = np.random.default_rng(0)
    for n in range(1, 7):
        for _ in range(60):
            cost = rng.normal(size=(n, n))
            if rng.random() < 0.4:
                cost = np.round(cost)  # ties
            col = hungarian(cost)
            assert sorted(col) == list(range(n))
            assert cost[np.arange(n), col].sum() == pytest.approx(brute_force(cost), abs=1e-9)


def test_hungarian_rejects_bad_input():
    with pytest.raises(ValueError, match="square"):
        hungarian(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="finite"):
        hungarian(np.array([[0.0, np.inf], [1.0, 0.0]]))
    with pytest.raises(ValueError, match="shape"):
        assign_slots(np.zeros((3, 2)), np.zeros((4, 2)))


coords = st.floats(-20, 20, allow_nan=False, allow_infinity=False)


@st.composite
def positions_and_slots(draw):
    n = draw(st.integers(1, 9))
    d = draw(st.sampled_from([2, 3]))
    return (draw(arrays(float, (n, d), elements=coords)), draw(arrays(float, (n, d), elements=coords)))


@settings(max_examples=150, deadline=None)
@given(positions_and_slots())
def test_the_assignment_is_a_permutation_and_never_costs_more_than_id_order(ps):
    start, slots = ps
    n = len(start)
    perm = assign_slots(start, slots)
    assert sorted(perm.tolist()) == list(range(n))
    best, ident = assignment_cost(start, slots, perm), assignment_cost(start, slots, np.arange(n))
    assert best <= ident + 1e-9 * max(1.0, ident)
    if n <= 6:
        d2 = ((start[:, None] - slots[None]) ** 2).sum(axis=2)
        assert best == pytest.approx(brute_force(d2), rel=1e-9, abs=1e-9)


def test_entry_clearance_by_hand():
    head_on = entry_clearance(np.array([[0.0, 0.0], [4.0, 0.0]]), np.array([[4.0, 0.0], [0.0, 0.0]]))
    assert head_on.distance == pytest.approx(0.0) and head_on.s == pytest.approx(0.5)
    side_by_side = entry_clearance(np.array([[0.0, 0.0], [0.0, 1.0]]), np.array([[5.0, 0.0], [5.0, 1.0]]))
    assert side_by_side.distance == pytest.approx(1.0)
    closing = entry_clearance(np.array([[0.0, 0.0], [3.0, 0.0]]), np.array([[0.0, 0.0], [1.0, 0.0]]))
    assert closing.distance == pytest.approx(1.0) and closing.s == 1.0  # closest on arrival
    staying = entry_clearance(np.array([[0.0, 0.0], [2.0, 0.0]]), np.array([[0.0, 0.0], [2.0, 0.0]]))
    assert staying.distance == pytest.approx(2.0)
    crossing_3d = entry_clearance(np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.5]]),
                                  np.array([[2.0, 2.0, 0.0], [0.0, 2.0, 0.5]]))
    assert crossing_3d.distance == pytest.approx(0.5)  # the paths cross in x-y, half a metre apart in height
    assert entry_clearance(np.zeros((1, 2)), np.ones((1, 2))).distance == np.inf


@settings(max_examples=100, deadline=None)
@given(positions_and_slots(), st.floats(0, 1))
def test_entry_clearance_is_the_minimum_over_the_way(ps, s):
    start, goal = ps
    c = entry_clearance(start, goal)
    if len(start) < 2:
        return
    x = start + s * (goal - start)
    pair = [np.linalg.norm(x[i] - x[j]) for i, j in itertools.combinations(range(len(x)), 2)]
    assert c.distance <= min(pair) + 1e-9
    xc = start + c.s * (goal - start)
    assert np.linalg.norm(xc[c.i] - xc[c.j]) == pytest.approx(c.distance, abs=1e-9)


def test_path_clearance_finds_the_closest_pair_along_sampled_paths():
    from companion.core.assignment import path_clearance

    k = np.linspace(0, 1, 11)[:, None]
    a = np.hstack([-1 + 2 * k, np.zeros_like(k)])  # left to right along y = 0
    b = np.hstack([1 - 2 * k, 0.5 + 0 * k])  # right to left along y = 0.5
    c = path_clearance(np.stack([a, b], axis=1))
    assert c.distance == pytest.approx(0.5) and (c.i, c.j) == (0, 1) and c.s == pytest.approx(0.5)
