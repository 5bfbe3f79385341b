"""Tests for companion.core.topology: Laplacians, spanning trees, schedules.

Convention under test: a_ij > 0 means agent i hears agent j (0-based).
Expected values are worked out by hand in the comments, or come from an
independent reachability computation (boolean transitive closure).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core.topology import (
    Graph,
    Schedule,
    adjacency_from_edges,
    d_max,
    has_spanning_tree,
    laplacian,
    min_spanning_window,
    random_sparse_graph,
    spanning_tree_roots,
    union_adjacency,
    windows_have_spanning_tree,
)

FAST = settings(max_examples=50, deadline=None)


# ------------------------------------------------------------------ helpers


def paper_graphs() -> tuple[Graph, Graph, Graph, Graph]:
    """The project's reading of the paper's Fig. 3, written edge by edge (0-based)."""
    # G1 directed ring: 2 <- 1, 3 <- 2, 4 <- 3, 1 <- 4   (i hears j  ->  A[i, j])
    A1 = np.zeros((4, 4))
    A1[1, 0] = A1[2, 1] = A1[3, 2] = A1[0, 3] = 1.0
    # G2 undirected path 1-2-3-4
    A2 = np.zeros((4, 4))
    for a, b in [(0, 1), (1, 2), (2, 3)]:
        A2[a, b] = A2[b, a] = 1.0
    # G3 star from agent 1: 2, 3, 4 hear 1
    A3 = np.zeros((4, 4))
    A3[1, 0] = A3[2, 0] = A3[3, 0] = 1.0
    # G4 two pairs {1, 2}, {3, 4}
    A4 = np.zeros((4, 4))
    A4[0, 1] = A4[1, 0] = A4[2, 3] = A4[3, 2] = 1.0
    return Graph("G1", A1), Graph("G2", A2), Graph("G3", A3), Graph("G4", A4)


def paper_schedule() -> Schedule:
    return Schedule(paper_graphs(), ((0, 50), (1, 50), (2, 50), (3, 50)), repeat=True)


def closure_roots(A: np.ndarray) -> list[int]:
    """Independent spanning-tree roots: r is a root iff r reaches every agent
    along "is heard by" links (j -> i when a_ij > 0), via boolean closure."""
    n = A.shape[0]
    R = (np.asarray(A).T > 0) | np.eye(n, dtype=bool)  # R[j, i]: j reaches i in <= 1 step
    for _ in range(max(n.bit_length(), 1) + 1):  # repeated squaring: paths of length >= n
        R = R | ((R.astype(int) @ R.astype(int)) > 0)
    return [r for r in range(n) if R[r].all()]


@st.composite
def random_adjacency(draw, min_n: int = 1, max_n: int = 9):
    n = draw(st.integers(min_n, max_n))
    seed = draw(st.integers(0, 2**32 - 1))
    density = draw(st.floats(0.0, 1.0))
    rng = np.random.default_rng(seed)
    A = np.where(rng.random((n, n)) < density, rng.uniform(0.05, 5.0, (n, n)), 0.0)
    np.fill_diagonal(A, 0.0)
    return A, rng


# ---------------------------------------------------------------- Laplacian


def test_laplacian_of_hand_drawn_three_node_digraph_is_exact():
    # 0 hears 1 (weight 2), 0 hears 2 (weight 1), 1 hears 2 (weight 3); 2 hears nobody.
    A = adjacency_from_edges(3, [(0, 1, 2.0), (0, 2, 1.0), (1, 2, 3.0)])
    expected_A = np.array([[0.0, 2.0, 1.0], [0.0, 0.0, 3.0], [0.0, 0.0, 0.0]])
    expected_L = np.array([[3.0, -2.0, -1.0], [0.0, 3.0, -3.0], [0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(A, expected_A)
    np.testing.assert_array_equal(laplacian(A), expected_L)


def test_laplacian_annihilates_ones_and_diagonal_is_row_sum():
    A = adjacency_from_edges(3, [(0, 1, 2.0), (0, 2, 1.0), (1, 2, 3.0)])
    L = laplacian(A)
    np.testing.assert_array_equal(L @ np.ones(3), np.zeros(3))
    np.testing.assert_array_equal(L.sum(axis=1), np.zeros(3))
    np.testing.assert_array_equal(np.diag(L), [3.0, 3.0, 0.0])


def test_adjacency_from_edges_undirected_sets_both_directions_and_default_weight_one():
    A = adjacency_from_edges(3, [(0, 1), (1, 2, 0.5)], undirected=True)
    expected = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.5], [0.0, 0.5, 0.0]])
    np.testing.assert_array_equal(A, expected)


def test_adjacency_from_edges_rejects_self_loop_and_out_of_range():
    with pytest.raises(ValueError):
        adjacency_from_edges(3, [(1, 1)])
    with pytest.raises(ValueError):
        adjacency_from_edges(3, [(0, 3)])


def test_graph_rejects_negative_weights_self_loops_and_non_square():
    with pytest.raises(ValueError):
        Graph("neg", np.array([[0.0, -1.0], [0.0, 0.0]]))
    with pytest.raises(ValueError):
        Graph("loop", np.array([[1.0, 0.0], [0.0, 0.0]]))
    with pytest.raises(ValueError):
        Graph("rect", np.zeros((2, 3)))


def test_graph_edges_lists_i_hears_j_with_weight():
    g = Graph("g", adjacency_from_edges(3, [(2, 0, 1.5), (0, 1, 2.0)]))
    assert sorted(g.edges()) == [(0, 1, 2.0), (2, 0, 1.5)]


@FAST
@given(random_adjacency())
def test_laplacian_properties_for_random_nonnegative_adjacency(data):
    A, _ = data
    n = A.shape[0]
    L = laplacian(A)
    np.testing.assert_allclose(L @ np.ones(n), 0.0, atol=1e-12)
    in_degree = [sum(A[i, j] for j in range(n)) for i in range(n)]
    np.testing.assert_allclose(np.diag(L), in_degree, rtol=1e-14, atol=1e-14)
    off = L[~np.eye(n, dtype=bool)]
    assert np.all(off <= 0.0)
    np.testing.assert_array_equal(off, -A[~np.eye(n, dtype=bool)])


# -------------------------------------------------------------------- d_max


def test_d_max_is_largest_weighted_in_degree_over_all_graphs():
    A1 = adjacency_from_edges(3, [(0, 1, 1.0), (1, 0, 1.5), (1, 2, 1.0)])  # in-degrees 1, 2.5, 0
    A2 = adjacency_from_edges(3, [(0, 1, 1.0), (0, 2, 2.0), (2, 0, 0.5)])  # in-degrees 3, 0, 0.5
    A3 = np.zeros((3, 3))
    assert d_max([A1]) == 2.5
    assert d_max([A1, A2, A3]) == 3.0
    assert d_max([A3]) == 0.0
    assert d_max(A for A in [A2, A1]) == 3.0  # any iterable


def test_d_max_of_paper_schedule_is_two_from_the_path_graph():
    # G1, G3, G4: every in-degree <= 1; G2 path: agents 2 and 3 hear two neighbours.
    assert paper_schedule().d_max() == 2.0
    assert d_max(g.A for g in paper_graphs()) == 2.0


def test_schedule_d_max_ignores_graphs_no_segment_uses():
    g1, _, _, g4 = paper_graphs()
    heavy = Graph("heavy", 7.0 * (np.ones((4, 4)) - np.eye(4)))  # in-degree 21, never active
    s = Schedule((g1, heavy, g4), ((0, 10), (2, 10)))
    assert s.d_max() == 1.0


# ----------------------------------------------------------- spanning trees


def test_directed_ring_has_spanning_tree_rooted_everywhere():
    g1 = paper_graphs()[0]
    assert has_spanning_tree(g1.A)
    assert spanning_tree_roots(g1.A) == [0, 1, 2, 3]


def test_two_disconnected_pairs_have_no_spanning_tree():
    g4 = paper_graphs()[3]
    assert not has_spanning_tree(g4.A)
    assert spanning_tree_roots(g4.A) == []


def test_star_from_agent_one_has_spanning_tree_with_root_zero_only():
    g3 = paper_graphs()[2]
    assert has_spanning_tree(g3.A)
    assert spanning_tree_roots(g3.A) == [0]


def test_reversed_star_has_no_spanning_tree():
    # agent 1 hears 2, 3 and 4, nobody hears agent 1: the leaves never learn anything.
    A = np.zeros((4, 4))
    A[0, 1:] = 1.0
    assert not has_spanning_tree(A)
    assert spanning_tree_roots(A) == []


def test_undirected_path_has_spanning_tree_rooted_everywhere():
    g2 = paper_graphs()[1]
    assert spanning_tree_roots(g2.A) == [0, 1, 2, 3]


def test_single_agent_trivially_has_spanning_tree():
    assert has_spanning_tree(np.zeros((1, 1)))
    assert spanning_tree_roots(np.zeros((1, 1))) == [0]


@FAST
@given(random_adjacency())
def test_spanning_tree_roots_match_boolean_transitive_closure(data):
    A, _ = data
    assert spanning_tree_roots(A) == closure_roots(A)
    assert has_spanning_tree(A) == bool(closure_roots(A))


@FAST
@given(random_adjacency(), st.floats(0.0, 1.0))
def test_adding_edges_never_removes_a_spanning_tree(data, extra_density):
    A, rng = data
    n = A.shape[0]
    extra = np.where(rng.random((n, n)) < extra_density, rng.uniform(0.05, 5.0, (n, n)), 0.0)
    np.fill_diagonal(extra, 0.0)
    B = A + extra
    if has_spanning_tree(A):
        assert has_spanning_tree(B)
    assert set(spanning_tree_roots(A)) <= set(spanning_tree_roots(B))


@FAST
@given(random_adjacency(), st.integers(0, 2**32 - 1))
def test_spanning_tree_survives_positive_reweighting(data, seed):
    A, _ = data
    w = np.random.default_rng(seed).uniform(1e-3, 1e3, A.shape)
    B = A * w
    assert has_spanning_tree(B) == has_spanning_tree(A)
    assert spanning_tree_roots(B) == spanning_tree_roots(A)


def test_union_adjacency_has_an_edge_wherever_any_graph_has_one():
    g1, _, g3, g4 = paper_graphs()
    U = union_adjacency([g3.A, g4.A])
    np.testing.assert_array_equal(U > 0, (g3.A > 0) | (g4.A > 0))
    np.testing.assert_array_equal(union_adjacency([g1.A, g1.A]), 2 * g1.A)
    # G3 + G4 has a spanning tree though G4 alone has none: agent 1 reaches all
    # through the star, and agent 2 reaches agent 1 through the pair {1, 2}.
    assert spanning_tree_roots(U) == [0, 1]


@pytest.mark.parametrize("n,out_degree,seed", [(2, 1, 0), (5, 1, 1), (7, 3, 2), (12, 4, 3)])
def test_random_sparse_graph_has_spanning_tree_and_no_self_loops(n, out_degree, seed):
    g = random_sparse_graph(n, out_degree, np.random.default_rng(seed))
    assert g.n == n
    assert np.all(np.diag(g.A) == 0)
    assert has_spanning_tree(g.A)
    for i in range(n):  # the documented ring: i hears i - 1
        assert g.A[i, (i - 1) % n] == 1.0


def test_random_sparse_graph_single_agent_is_the_empty_graph():
    # regression: the ring edge for n = 1 used to be the self loop A[0, 0] = 1, which Graph rejects
    g = random_sparse_graph(1, 2, np.random.default_rng(0))
    assert g.n == 1
    assert has_spanning_tree(g.A)


# ---------------------------------------------------------------- schedules


def test_schedule_graph_index_repeating():
    gs = paper_graphs()
    s = Schedule(gs, ((0, 3), (1, 2)), repeat=True)  # 0 0 0 1 1 | 0 0 0 1 1 | ...
    assert s.period == 5
    assert [s.graph_index(k) for k in range(11)] == [0, 0, 0, 1, 1, 0, 0, 0, 1, 1, 0]
    assert s.graph_index(12) == 0 and s.graph_index(13) == 1 and s.graph_index(1004) == 1
    np.testing.assert_array_equal(s.graph_index(np.array([2, 3, 7, 9])), [0, 1, 0, 1])
    assert s.graph_at(3).name == "G2"
    assert s.adjacency_at(5) is gs[0].A


def test_schedule_graph_index_non_repeating_holds_last_graph():
    gs = paper_graphs()
    s = Schedule(gs, ((2, 2), (0, 1), (3, 3)), repeat=False)  # 2 2 0 3 3 3 then 3 for ever
    assert [s.graph_index(k) for k in range(6)] == [2, 2, 0, 3, 3, 3]
    assert s.graph_index(6) == 3 and s.graph_index(10_000) == 3
    np.testing.assert_array_equal(s.graph_index(np.arange(8)), [2, 2, 0, 3, 3, 3, 3, 3])


def test_schedule_fixed_always_returns_the_one_graph():
    g = paper_graphs()[1]
    s = Schedule.fixed(g)
    assert all(s.graph_index(k) == 0 for k in (0, 1, 99))
    assert s.graph_at(57) is g


def test_schedule_rejects_bad_segments():
    gs = paper_graphs()
    with pytest.raises(ValueError):
        Schedule(gs, ((4, 10),))
    with pytest.raises(ValueError):
        Schedule(gs, ((0, 0),))
    with pytest.raises(ValueError):
        Schedule(gs, ())
    with pytest.raises(ValueError):
        Schedule((gs[0], Graph("small", np.zeros((3, 3)))), ((0, 1),))


def test_paper_schedule_window_of_50_fails_inside_g4():
    s = paper_schedule()
    ok, k0 = windows_have_spanning_tree(s, 50)
    # windows starting at 0, 50 and 100 see one graph each (G1, G2, G3: fine); the
    # window starting at 150 sees only G4; every earlier start spans a good graph.
    assert ok is False
    assert k0 == 150


def test_paper_schedule_window_of_51_passes():
    # any 51 consecutive samples touch two consecutive graphs, and every pair
    # (G1+G2, G2+G3, G3+G4, G4+G1) has a spanning tree
    assert windows_have_spanning_tree(paper_schedule(), 51) == (True, None)


def test_paper_schedule_min_spanning_window_is_51():
    assert min_spanning_window(paper_schedule()) == 51


def test_windows_longer_than_a_period_still_pass_on_paper_schedule():
    assert windows_have_spanning_tree(paper_schedule(), 450) == (True, None)


def test_schedule_of_only_g4_has_no_spanning_window():
    g4 = paper_graphs()[3]
    s = Schedule((g4,), ((0, 50),))
    assert min_spanning_window(s) is None
    assert windows_have_spanning_tree(s, 50)[0] is False


def test_non_repeating_schedule_ending_on_g4_has_no_spanning_window():
    gs = paper_graphs()
    s = Schedule(gs, ((0, 50), (3, 50)), repeat=False)  # G1 then G4 held for ever
    assert min_spanning_window(s) is None
    assert windows_have_spanning_tree(s, 1000)[0] is False


def test_non_repeating_schedule_ending_on_a_spanning_graph_gets_a_window():
    gs = paper_graphs()
    s = Schedule(gs, ((3, 10), (0, 5)), repeat=False)  # 10 samples G4, then G1 for ever
    # a window must reach past the G4 block: starting at 0 it needs 11 samples
    assert min_spanning_window(s) == 11
    assert windows_have_spanning_tree(s, 10) == (False, 0)


def test_window_must_be_positive():
    with pytest.raises(ValueError):
        windows_have_spanning_tree(paper_schedule(), 0)


def test_min_spanning_window_checks_each_set_of_graphs_once(monkeypatch):
    """A period has many windows but a schedule few distinct graph sets: each union is checked once."""
    import companion.core.topology as T

    rng = np.random.default_rng(3)
    graphs = (T.random_sparse_graph(32, 2, rng, "A"), T.random_sparse_graph(32, 2, rng, "B"))
    sched = T.Schedule(graphs, ((0, 50), (1, 50)))
    calls = []
    real = T.has_spanning_tree
    monkeypatch.setattr(T, "has_spanning_tree", lambda A: calls.append(1) or real(A))
    assert T.min_spanning_window(sched) == 1  # each graph has a ring: every window is spanned
    assert len(calls) <= 3  # {A}, {B}, {A, B}
