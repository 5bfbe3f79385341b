"""Tests for companion.core.protocol against a plain reading of eq. (5).

The reference below is written straight from the paper, per agent and per
axis, with the state history x and the formation history h (not eps), and
with the paper's rule that a delayed read before k = 0 reads k = 0.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core.protocol import (
    EdgeSet,
    ErrorHistory,
    Gains,
    agent_input,
    double_integrator_step,
    formation_error,
    lost_edges,
    protocol_input,
)

FAST = settings(max_examples=50, deadline=None)


# ------------------------------------------------------ reference for (5)


def reference_u(x_hist, h_hist, k, A, tau, gains, T):
    """u_i(k) of (5)-(6), one agent and one axis at a time.

    x_hist[k][i][c][d], h_hist[k][i][c][d]: sample k, agent i, channel c
    (0 = position, 1 = velocity), axis d. h_hist must reach k + 1 (for h_ia).
    A[i][j] > 0: i hears j; tau[i][j]: delay in samples of what i gets from j.
    """
    n = len(x_hist[0])
    dim = len(x_hist[0][0][0])
    u = [[0.0] * dim for _ in range(n)]
    for i in range(n):
        for d in range(dim):
            e_ip = x_hist[k][i][0][d] - h_hist[k][i][0][d]
            e_iv = x_hist[k][i][1][d] - h_hist[k][i][1][d]
            h_ia = (h_hist[k + 1][i][1][d] - h_hist[k][i][1][d]) / T  # (6)
            total = gains.k11 * e_ip + gains.k12 * e_iv + h_ia
            for j in range(n):
                if A[i][j] > 0:
                    kd = k - int(tau[i][j])
                    if kd < 0:
                        kd = 0  # eps(k <= 0) = eps(0)
                    dp = x_hist[kd][j][0][d] - h_hist[kd][j][0][d] - x_hist[k][i][0][d] + h_hist[k][i][0][d]
                    dv = x_hist[kd][j][1][d] - h_hist[kd][j][1][d] - x_hist[k][i][1][d] + h_hist[k][i][1][d]
                    total += A[i][j] * (gains.k21 * dp + gains.k22 * dv)
            u[i][d] = total
    return np.array(u)


@st.composite
def protocol_case(draw):
    """A random graph with weights and delays 0..4, random histories and gains."""
    n = draw(st.integers(1, 12))
    dim = draw(st.sampled_from([2, 3]))
    k = draw(st.integers(0, 9))
    T = draw(st.floats(0.01, 0.2))
    seed = draw(st.integers(0, 2**32 - 1))
    density = draw(st.floats(0.0, 1.0))
    gains = Gains(*(draw(st.floats(-5.0, 5.0)) for _ in range(4)))
    rng = np.random.default_rng(seed)
    A = np.where(rng.random((n, n)) < density, rng.uniform(0.1, 3.0, (n, n)), 0.0)
    np.fill_diagonal(A, 0.0)
    tau = rng.integers(0, 5, (n, n))
    x_hist = rng.normal(0, 2, (k + 1, n, 2, dim))
    h_hist = rng.normal(0, 2, (k + 2, n, 2, dim))
    return dict(n=n, dim=dim, k=k, T=T, gains=gains, A=A, tau=tau, x=x_hist, h=h_hist)


def _h_ia(h_hist, k, T):
    return (h_hist[k + 1, :, 1] - h_hist[k, :, 1]) / T


def _delayed_from_histories(eps_hist, edges: EdgeSet, k):
    return np.stack([eps_hist[max(k - int(t), 0), int(j)] for j, t in zip(edges.edge_j, edges.tau)]) \
        if len(edges) else np.zeros((0,) + eps_hist.shape[2:])


# ------------------------------------------------------------ protocol (5)


@FAST
@given(protocol_case())
def test_protocol_input_matches_reference_loop_of_eq5(c):
    k, T = c["k"], c["T"]
    eps_hist = c["x"] - c["h"][: k + 1]
    edges = EdgeSet.from_adjacency(c["A"], c["tau"], tau_max=4)
    assert len(edges) == int(np.count_nonzero(c["A"]))
    u = protocol_input(eps_hist[k], _h_ia(c["h"], k, T), _delayed_from_histories(eps_hist, edges, k),
                       edges.edge_i, edges.a, c["gains"])
    ref = reference_u(c["x"].tolist(), c["h"].tolist(), k, c["A"].tolist(), c["tau"].tolist(), c["gains"], T)
    assert u.shape == (c["n"], c["dim"])
    np.testing.assert_allclose(u, ref, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(ref).max()))


@FAST
@given(protocol_case())
def test_protocol_input_fed_by_error_history_matches_reference_loop(c):
    k, T = c["k"], c["T"]
    eps_hist = c["x"] - c["h"][: k + 1]
    edges = EdgeSet.from_adjacency(c["A"], c["tau"], tau_max=4)
    hist = ErrorHistory(eps_hist[0], tau_max=4)
    for m in range(1, k + 1):
        hist.push(eps_hist[m])
    np.testing.assert_array_equal(hist.current, eps_hist[k])
    u = protocol_input(hist.current, _h_ia(c["h"], k, T), hist.delayed(edges), edges.edge_i, edges.a, c["gains"])
    ref = reference_u(c["x"].tolist(), c["h"].tolist(), k, c["A"].tolist(), c["tau"].tolist(), c["gains"], T)
    np.testing.assert_allclose(u, ref, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(ref).max()))


@FAST
@given(protocol_case())
def test_agent_input_equals_row_of_protocol_input(c):
    k, T = c["k"], c["T"]
    eps_hist = c["x"] - c["h"][: k + 1]
    edges = EdgeSet.from_adjacency(c["A"], c["tau"], tau_max=4)
    delayed = _delayed_from_histories(eps_hist, edges, k)
    h_ia = _h_ia(c["h"], k, T)
    u_all = protocol_input(eps_hist[k], h_ia, delayed, edges.edge_i, edges.a, c["gains"])
    for i in range(c["n"]):
        mine = edges.edge_i == i
        u_i = agent_input(eps_hist[k, i], h_ia[i], delayed[mine], edges.a[mine], c["gains"])
        assert u_i.shape == (c["dim"],)
        np.testing.assert_allclose(u_i, u_all[i], rtol=1e-12, atol=1e-12)


def test_agent_with_no_neighbours_gets_K1_eps_plus_h_ia():
    g = Gains(-5.0, -1.0, 0.2, 0.4)
    eps_i = np.array([[0.3, -0.2, 1.0], [0.5, 0.1, -2.0]])  # rows [p, v], 3 axes
    h_ia = np.array([1.0, -9.8, 0.25])
    expected = np.array([-5 * 0.3 - 1 * 0.5 + 1.0, -5 * -0.2 - 1 * 0.1 - 9.8, -5 * 1.0 - 1 * -2.0 + 0.25])
    u = agent_input(eps_i, h_ia, np.zeros((0, 2, 3)), np.zeros(0), g)
    np.testing.assert_allclose(u, expected, rtol=0, atol=1e-14)
    u_list = agent_input(eps_i, h_ia, [], [], g)
    np.testing.assert_allclose(u_list, expected, rtol=0, atol=1e-14)


def test_isolated_agent_in_a_swarm_gets_K1_eps_plus_h_ia():
    g = Gains(-2.0, -0.5, 1.0, 1.0)
    eps = np.array([[[1.0, 2.0], [0.0, 1.0]], [[3.0, -1.0], [2.0, 0.0]], [[0.5, 0.5], [0.5, 0.5]]])
    h_ia = np.array([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]])
    # only agent 0 hears agent 1 (delay 0); agents 1 and 2 hear nobody
    u = protocol_input(eps, h_ia, eps[[1]], np.array([0]), np.array([2.0]), g)
    np.testing.assert_allclose(u[2], -2.0 * eps[2, 0] - 0.5 * eps[2, 1] + h_ia[2], atol=1e-14)
    np.testing.assert_allclose(u[1], -2.0 * eps[1, 0] - 0.5 * eps[1, 1] + h_ia[1], atol=1e-14)
    d = eps[1] - eps[0]
    np.testing.assert_allclose(u[0], -2.0 * eps[0, 0] - 0.5 * eps[0, 1] + h_ia[0] + 2.0 * (d[0] + d[1]), atol=1e-14)


def test_protocol_input_by_hand_one_edge():
    g = Gains(0.0, -1.0, 0.2, 0.4)
    eps = np.array([[[1.0], [0.5]], [[0.0], [0.0]]])  # N = 2, D = 1
    h_ia = np.array([[2.0], [0.0]])
    # agent 1 hears agent 0 with a = 3: u_1 = 0 + 3 (0.2 * 1 + 0.4 * 0.5) = 1.2;  u_0 = -0.5 + 2 = 1.5
    u = protocol_input(eps, h_ia, eps[[0]], np.array([1]), np.array([3.0]), g)
    np.testing.assert_allclose(u, [[1.5], [1.2]], atol=1e-15)


def test_gains_vectors():
    g = Gains(1.0, 2.0, 3.0, 4.0)
    np.testing.assert_array_equal(g.K1, [1.0, 2.0])
    np.testing.assert_array_equal(g.K2, [3.0, 4.0])


# ----------------------------------------------------------------- EdgeSet


def test_edge_set_drops_edges_with_delay_above_tau_max():
    A = np.array([[0.0, 1.0, 2.0], [0.5, 0.0, 0.0], [0.0, 4.0, 0.0]])
    tau = np.array([[0, 1, 3], [2, 0, 9], [0, 4, 0]])
    e = EdgeSet.from_adjacency(A, tau, tau_max=2)
    got = sorted(zip(e.edge_i.tolist(), e.edge_j.tolist(), e.a.tolist(), e.tau.tolist()))
    # kept: (0,1) tau 1, (1,0) tau 2 (== tau_max is kept); dropped: (0,2) tau 3, (2,1) tau 4
    assert got == [(0, 1, 1.0, 1), (1, 0, 0.5, 2)]
    assert len(e) == 2


def test_edge_set_keeps_everything_when_tau_max_is_large():
    A = np.array([[0.0, 1.0, 2.0], [0.5, 0.0, 0.0], [0.0, 4.0, 0.0]])
    tau = np.array([[0, 1, 3], [2, 0, 9], [0, 4, 0]])
    e = EdgeSet.from_adjacency(A, tau, tau_max=4)
    got = sorted(zip(e.edge_i.tolist(), e.edge_j.tolist(), e.a.tolist(), e.tau.tolist()))
    assert got == [(0, 1, 1.0, 1), (0, 2, 2.0, 3), (1, 0, 0.5, 2), (2, 1, 4.0, 4)]


def test_lost_edges_are_the_edges_edge_set_drops_over_every_graph_and_no_non_edge():
    A1 = np.array([[0.0, 1.0, 2.0], [0.5, 0.0, 0.0], [0.0, 4.0, 0.0]])
    A2 = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    tau = np.array([[0, 1, 3], [2, 0, 9], [7, 4, 0]])  # (1, 2) = 9 is not an edge of either graph
    assert lost_edges([A1, A2], tau, tau_max=2) == [(0, 2, 3), (2, 0, 7), (2, 1, 4)]
    assert lost_edges([A1, A2], tau, tau_max=7) == []


# ------------------------------------------------------------ ErrorHistory


def test_error_history_reads_before_k0_return_eps0_and_delayed_samples_after_pushes():
    tau_max = 3
    N, D = 3, 2
    eps = [np.full((N, 2, D), float(m)) + np.arange(N)[:, None, None] * 100 for m in range(8)]
    # every agent hears agent (i+1) % 3 with delays 0, 2, 3
    A = np.zeros((N, N))
    tau = np.zeros((N, N), dtype=int)
    for i, t in zip(range(N), (0, 2, 3)):
        A[i, (i + 1) % N] = 1.0
        tau[i, (i + 1) % N] = t
    edges = EdgeSet.from_adjacency(A, tau, tau_max)
    hist = ErrorHistory(eps[0], tau_max)
    for k in range(8):
        if k > 0:
            hist.push(eps[k])
        assert hist.k == k
        np.testing.assert_array_equal(hist.current, eps[k])
        got = hist.delayed(edges)
        for e in range(len(edges)):
            want = eps[max(k - int(edges.tau[e]), 0)][edges.edge_j[e]]
            np.testing.assert_array_equal(got[e], want)


def test_error_history_does_not_alias_the_initial_array():
    eps0 = np.zeros((2, 2, 2))
    hist = ErrorHistory(eps0, 2)
    eps0[:] = 7.0
    np.testing.assert_array_equal(hist.current, 0.0)


# ----------------------------------------------------------- model (1), (20)


def test_double_integrator_step_matches_eq1_by_hand():
    p = np.array([[1.0, 2.0], [-0.5, 0.0]])
    v = np.array([[3.0, -1.0], [0.0, 4.0]])
    u = np.array([[0.5, 2.0], [-10.0, 1.0]])
    p1, v1 = double_integrator_step(p, v, u, 0.1)
    np.testing.assert_allclose(p1, [[1.3, 1.9], [-0.5, 0.4]], atol=1e-15)
    np.testing.assert_allclose(v1, [[3.05, -0.8], [-1.0, 4.1]], atol=1e-15)


def test_double_integrator_position_uses_old_velocity():
    # p(k+1) uses v(k), not v(k+1): with p = v = 0 a single step leaves p at 0
    p1, v1 = double_integrator_step(np.zeros(2), np.zeros(2), np.array([5.0, -5.0]), 0.05)
    np.testing.assert_array_equal(p1, [0.0, 0.0])
    np.testing.assert_allclose(v1, [0.25, -0.25])


def test_formation_error_is_the_two_norm():
    eps = np.zeros((2, 2, 2))
    eps[0, 0, 0], eps[1, 1, 1] = 3.0, 4.0
    assert formation_error(eps) == pytest.approx(5.0, abs=1e-15)
    rng = np.random.default_rng(3)
    e = rng.normal(size=(5, 2, 3))
    assert formation_error(e) == pytest.approx(math.sqrt(sum(float(x) ** 2 for x in e.ravel())), rel=1e-14)
    assert formation_error(np.zeros((4, 2, 2))) == 0.0


def test_history_refuses_an_edge_older_than_it_keeps():
    hist = ErrorHistory(np.zeros((2, 2, 2)), tau_max=2)
    edges = EdgeSet.from_adjacency(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0, 4], [0, 0]]), tau_max=4)
    with pytest.raises(ValueError, match="tau = 4"):
        hist.delayed(edges)


def test_a_measured_own_error_in_the_sum_cancels_an_error_every_agent_shares():
    """(R5): K1 on eps_i, the neighbour sum against eps_c. A tracking error e that the agent and its
    neighbours share moves u with eps_c = eps_i + e (it cancels in the sum) but not with eps_c = eps_i."""
    g = Gains(-1.0, -1.5, 0.2, 0.4)
    eps_r = np.array([[0.02, -0.01], [0.05, 0.0]])  # the reference's error r_i - h_i
    nbrs = np.array([[[0.03, 0.01], [0.04, -0.02]], [[-0.01, 0.02], [0.06, 0.01]]])
    a = np.array([1.0, 0.5])
    e = np.array([[0.04, -0.03], [0.02, 0.05]])  # every vehicle off its point by the same e
    base = agent_input(eps_r, np.zeros(2), nbrs, a, g, eps_c=eps_r + 0.0)
    shared = agent_input(eps_r, np.zeros(2), nbrs + e, a, g, eps_c=eps_r + e)
    np.testing.assert_allclose(shared, base, rtol=0, atol=1e-15)
    # as written, (5) compares with the reference's error: the shared e moves u by K2 e per unit weight
    as_written = agent_input(eps_r, np.zeros(2), nbrs + e, a, g)
    np.testing.assert_allclose(as_written - base, a.sum() * (g.k21 * e[0] + g.k22 * e[1]), rtol=0, atol=1e-15)


@FAST
@given(protocol_case())
def test_eps_c_none_is_protocol_5_as_written(c):
    k = c["k"]
    eps_hist = c["x"] - c["h"][: k + 1]
    edges = EdgeSet.from_adjacency(c["A"], c["tau"], tau_max=4)
    delayed = _delayed_from_histories(eps_hist, edges, k)
    h_ia = _h_ia(c["h"], k, c["T"])
    np.testing.assert_array_equal(
        protocol_input(eps_hist[k], h_ia, delayed, edges.edge_i, edges.a, c["gains"]),
        protocol_input(eps_hist[k], h_ia, delayed, edges.edge_i, edges.a, c["gains"], eps_hist[k]))
