"""Tests for companion.core.stability: Theorem 1, Algorithm 1, the lifted
transition (14), the numerical verdict and the combined check.

The lifted transition is checked against a closed-loop simulation that uses
only the protocol (5) and the double integrator (1), with its own delay
buffer, so the two computations share no code.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core.formation import circle, max_feasibility_defect, sample
from companion.core.protocol import EdgeSet, Gains, double_integrator_step, formation_error, protocol_input
from companion.core.stability import (
    algorithm1_gains,
    check,
    lifted_transition,
    numeric_verdict,
    theorem1_conditions,
    theorem1_holds,
)
from companion.core.topology import Graph, Schedule, random_sparse_graph

FAST = settings(max_examples=50, deadline=None)

T_PAPER = 0.05
PAPER_GAINS = Gains(-5.0, -1.0, 0.2, 0.4)
PAPER_GAINS_K11_0 = Gains(0.0, -1.0, 0.2, 0.4)


# ------------------------------------------------------------------ helpers


def paper_graphs() -> tuple[Graph, Graph, Graph, Graph]:
    A1 = np.zeros((4, 4))
    A1[1, 0] = A1[2, 1] = A1[3, 2] = A1[0, 3] = 1.0  # 2<-1, 3<-2, 4<-3, 1<-4
    A2 = np.zeros((4, 4))
    for a, b in [(0, 1), (1, 2), (2, 3)]:
        A2[a, b] = A2[b, a] = 1.0  # path 1-2-3-4
    A3 = np.zeros((4, 4))
    A3[1:, 0] = 1.0  # 2, 3, 4 hear 1
    A4 = np.zeros((4, 4))
    A4[0, 1] = A4[1, 0] = A4[2, 3] = A4[3, 2] = 1.0  # pairs {1,2}, {3,4}
    return Graph("G1", A1), Graph("G2", A2), Graph("G3", A3), Graph("G4", A4)


def paper_schedule() -> Schedule:
    return Schedule(paper_graphs(), ((0, 50), (1, 50), (2, 50), (3, 50)), repeat=True)


def paper_tau() -> np.ndarray:
    """Section 4 delays in samples (symmetric), 0-based."""
    tau = np.zeros((4, 4), dtype=np.int64)
    for (a, b), t in {(0, 1): 1, (1, 2): 1, (0, 2): 2, (2, 3): 2, (0, 3): 3, (1, 3): 3}.items():
        tau[a, b] = tau[b, a] = t
    return tau


def paper_initial_state() -> np.ndarray:
    """Section 4 initial states as x[i, channel, axis]; rows given as [px, vx, py, vy]."""
    rows = np.array([[0.8, -0.1, -0.4, 0.5], [-0.7, 0.0, 0.7, -0.1], [-0.5, 0.5, -0.8, 0.0], [0.6, 0.1, -0.7, 0.2]])
    x = np.zeros((4, 2, 2))
    x[:, 0, 0], x[:, 1, 0], x[:, 0, 1], x[:, 1, 1] = rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3]
    return x


def run_closed_loop(adj_at, tau, tau_max, gains, T, eps_past, steps, h=None):
    """Simulate protocol (5) + double integrator (1).

    eps_past: [eps(0), eps(-1), ..., eps(-tau_max)], each (N, 2, D).
    h: FormationSamples covering k = 0..steps, or None for h = 0.
    Returns {k: eps(k)} for k = -tau_max .. steps. Edges with tau > tau_max
    are not used (Remark 4), as the library's EdgeSet does.
    """
    eps = {-m: np.array(e, dtype=float) for m, e in enumerate(eps_past)}
    n, _, d = eps[0].shape

    def h_at(k):
        if h is None:
            return np.zeros((n, 2, d)), np.zeros((n, d))
        return np.stack([h.hp[k], h.hv[k]], axis=1), h.ha[k]

    x = eps[0] + h_at(0)[0]
    for k in range(steps):
        A = adj_at(k)
        hk, ha = h_at(k)
        ei, a, delayed = [], [], []
        for i in range(n):
            for j in range(n):
                if A[i, j] > 0 and tau[i, j] <= tau_max:
                    ei.append(i)
                    a.append(A[i, j])
                    delayed.append(eps[k - int(tau[i, j])][j])
        delayed = np.array(delayed).reshape(-1, 2, d)
        u = protocol_input(x - hk, ha, delayed, np.array(ei, dtype=np.int64), np.array(a), gains)
        p, v = double_integrator_step(x[:, 0], x[:, 1], u, T)
        x = np.stack([p, v], axis=1)
        eps[k + 1] = x - h_at(k + 1)[0]
    return eps


def eta(eps_by_k, k, tau_max, axis):
    """Documented stacking: [eps(k), ..., eps(k - tau_max)], eps = [e1p, e1v, ..., eNp, eNv]."""
    return np.concatenate([eps_by_k[k - m][:, :, axis].reshape(-1) for m in range(tau_max + 1)])


def cond_by_name(conds, name):
    (c,) = [c for c in conds if c.name == name]
    return c


LAST = "1 + (1 + k12 R_K) T / R_K > d_max k22 T"


# ---------------------------------------------------------------- Theorem 1


def test_theorem1_paper_gains_fail_only_the_k11_zero_condition():
    # R_K = 0.4 / 0.2 = 2 > T; 1 + k12 R_K = -1 < 0; 1 + (-1)(0.05)/2 = 0.975 > 2 * 0.4 * 0.05 = 0.04
    conds = theorem1_conditions(PAPER_GAINS, T_PAPER, 2.0)
    failing = {c.name for c in conds if not c.ok}
    assert failing == {"k11 = 0"}
    assert not theorem1_holds(PAPER_GAINS, T_PAPER, 2.0)


def test_theorem1_all_hold_for_paper_gains_with_k11_zero_and_paper_d_max():
    d = paper_schedule().d_max()
    assert d == 2.0
    conds = theorem1_conditions(PAPER_GAINS_K11_0, T_PAPER, d)
    assert all(c.ok for c in conds), [c for c in conds if not c.ok]
    assert len(conds) == 7  # four sign conditions and the three inequalities
    assert theorem1_holds(PAPER_GAINS_K11_0, T_PAPER, d)


def test_theorem1_reports_the_last_inequality_failing_with_its_numbers():
    g = Gains(0.0, -1.0, 1.0, 2.0)
    T, d = 0.1, 5.0
    # R_K = 2: lhs = 1 + (1 - 2) * 0.1 / 2 = 0.95; rhs = 5 * 2 * 0.1 = 1.0  ->  0.95 > 1 is false
    lhs, rhs = 0.95, 1.0
    conds = theorem1_conditions(g, T, d)
    c = cond_by_name(conds, LAST)
    assert c.ok is False
    numbers = [float(s) for s in re.findall(r"-?\d+(?:\.\d+)?(?:e[-+]?\d+)?", c.detail)]
    assert any(abs(x - lhs) < 1e-9 for x in numbers), c.detail
    assert any(abs(x - rhs) < 1e-9 for x in numbers), c.detail
    assert any(abs(x - d) < 1e-9 for x in numbers), c.detail
    assert {x.name for x in conds if not x.ok} == {LAST}
    assert not theorem1_holds(g, T, d)


def test_theorem1_rejects_T_not_below_R_K_and_nonnegative_1_plus_k12_R_K():
    conds = theorem1_conditions(Gains(0.0, -0.1, 1.0, 0.04), 0.05, 1.0)  # R_K = 0.04 <= T; 1 - 0.004 > 0
    failing = {c.name for c in conds if not c.ok}
    assert "T < R_K" in failing
    assert "1 + k12 R_K < 0" in failing


def test_theorem1_with_nonpositive_k21_reports_R_K_undefined():
    conds = theorem1_conditions(Gains(0.0, -1.0, 0.0, 0.4), 0.05, 2.0)
    assert cond_by_name(conds, "k21 > 0").ok is False
    assert any(not c.ok and "R_K" in c.name for c in conds if c.name != "k21 > 0")


# -------------------------------------------------------------- Algorithm 1


_gain = st.one_of(st.just(0.0), st.floats(1e-3, 10.0), st.floats(-10.0, -1e-3))


@FAST
@given(k11=_gain, k12=_gain, k21=_gain, k22=_gain, T=st.floats(0.01, 0.2), d=st.floats(1.0, 10.0))
def test_algorithm1_gains_always_satisfy_theorem1(k11, k12, k21, k22, T, d):
    g = algorithm1_gains(Gains(k11, k12, k21, k22), T, d)
    assert theorem1_holds(g, T, d), [c for c in theorem1_conditions(g, T, d) if not c.ok]
    assert g.k11 == 0.0


def test_algorithm1_keeps_paper_gains_apart_from_k11():
    # paper gains already satisfy every inequality but k11 = 0, so only k11 changes
    g = algorithm1_gains(PAPER_GAINS, T_PAPER, 2.0)
    assert g == PAPER_GAINS_K11_0


@pytest.mark.parametrize("gains,T,d", [
    (Gains(0.0, -1.0, 5e-324, 0.4), 0.05, 2.0),
    (Gains(0.0, -10.0, 1e-308, 10.0), 0.2, 1.0),
])
def test_algorithm1_gains_satisfy_theorem1_for_tiny_k21(gains, T, d):
    g = algorithm1_gains(gains, T, d)
    assert theorem1_holds(g, T, d), [c for c in theorem1_conditions(g, T, d) if not c.ok]


# ------------------------------------------------------- lifted transition


def _random_case(seed, n, tau_max, d=3):
    rng = np.random.default_rng(seed)
    A = random_sparse_graph(n, 2, rng).A * rng.uniform(0.2, 2.0, (n, n))
    tau = rng.integers(0, tau_max + 2, (n, n))  # some delays exceed tau_max: dropped (Remark 4)
    eps0 = rng.normal(size=(n, 2, d))
    return A, tau, eps0


@pytest.mark.parametrize("seed,n,tau_max", [(0, 4, 2), (1, 3, 0), (2, 6, 3), (3, 1, 1)])
def test_lifted_transition_equals_closed_loop_simulation_for_consensus(seed, n, tau_max):
    A, tau, eps0 = _random_case(seed, n, tau_max)
    gains, T = Gains(-1.5, -0.8, 0.3, 0.5), 0.05
    steps = 12
    sim = run_closed_loop(lambda k: A, tau, tau_max, gains, T, [eps0] * (tau_max + 1), steps)
    G = lifted_transition(A, tau, tau_max, gains, T)
    assert G.shape == (2 * n * (tau_max + 1),) * 2
    for axis in range(eps0.shape[2]):
        e = eta(sim, 0, tau_max, axis)
        for k in range(1, steps + 1):
            e = G @ e
            np.testing.assert_allclose(e, eta(sim, k, tau_max, axis), rtol=1e-11, atol=1e-12)


def test_lifted_transition_with_arbitrary_prehistory_matches_simulation():
    n, tau_max = 4, 3
    rng = np.random.default_rng(11)
    A, tau = paper_graphs()[1].A, paper_tau()
    past = [rng.normal(size=(n, 2, 2)) for _ in range(tau_max + 1)]
    sim = run_closed_loop(lambda k: A, tau, tau_max, PAPER_GAINS, T_PAPER, past, 7)
    G = lifted_transition(A, tau, tau_max, PAPER_GAINS, T_PAPER)
    for axis in range(2):
        np.testing.assert_allclose(np.linalg.matrix_power(G, 7) @ eta(sim, 0, tau_max, axis),
                                   eta(sim, 7, tau_max, axis), rtol=1e-11, atol=1e-12)


def test_lifted_transition_product_follows_switching_schedule():
    s, tau, tau_max = paper_schedule(), paper_tau(), 3
    eps0 = np.random.default_rng(5).normal(size=(4, 2, 2))
    sim = run_closed_loop(s.adjacency_at, tau, tau_max, PAPER_GAINS, T_PAPER, [eps0] * 4, 110)  # G1 -> G2 -> G3
    e = [eta(sim, 0, tau_max, a) for a in range(2)]
    for k in range(110):
        G = lifted_transition(s.adjacency_at(k), tau, tau_max, PAPER_GAINS, T_PAPER)
        e = [G @ x for x in e]
    for a in range(2):
        np.testing.assert_allclose(e[a], eta(sim, 110, tau_max, a), rtol=1e-10, atol=1e-12)


def test_feasible_formation_leaves_eps_dynamics_unchanged():
    # with (10) met, eps(k+1) depends on eps only, so the eps trajectory is the one of h = 0
    A, tau, tau_max = paper_graphs()[0].A, paper_tau(), 3
    h = sample(circle(4, 1.0, 3.14), np.arange(41), T_PAPER, exact=True)
    eps0 = paper_initial_state() - np.stack([h.hp[0], h.hv[0]], axis=1)
    with_h = run_closed_loop(lambda k: A, tau, tau_max, PAPER_GAINS, T_PAPER, [eps0] * 4, 40, h=h)
    without = run_closed_loop(lambda k: A, tau, tau_max, PAPER_GAINS, T_PAPER, [eps0] * 4, 40)
    for k in range(41):
        np.testing.assert_allclose(with_h[k], without[k], atol=1e-10)


def test_literal_formation_disturbs_eps_dynamics():
    A, tau, tau_max = paper_graphs()[0].A, paper_tau(), 3
    h = sample(circle(4, 1.0, 3.14), np.arange(41), T_PAPER, exact=False)
    eps0 = np.zeros((4, 2, 2))
    sim = run_closed_loop(lambda k: A, tau, tau_max, PAPER_GAINS, T_PAPER, [eps0] * 4, 40, h=h)
    # a zero error would stay zero if h met (10); the residual ~1 cm per sample pushes it off
    assert formation_error(sim[1]) > 1e-3


@pytest.mark.parametrize("gains", [PAPER_GAINS, PAPER_GAINS_K11_0, Gains(-5.0, 1.0, 0.2, 0.4)],
                         ids=["paper", "k11=0", "k12=+1"])
def test_period_monodromy_from_simulation_has_the_verdicts_spectral_radius(gains):
    s, tau, tau_max = paper_schedule(), paper_tau(), 3
    size = 2 * 4 * (tau_max + 1)
    # one simulation axis per basis vector of eta(0): the columns of the one-period map
    basis = np.eye(size)
    past = [basis[m * 8:(m + 1) * 8].reshape(4, 2, size) for m in range(tau_max + 1)]  # eps(-m)[i, c, q]
    sim = run_closed_loop(s.adjacency_at, tau, tau_max, gains, T_PAPER, past, s.period)
    for q in range(size):  # axis q starts from the q-th basis vector
        np.testing.assert_array_equal(eta(sim, 0, tau_max, q), basis[:, q])
    Phi = np.column_stack([eta(sim, s.period, tau_max, q) for q in range(size)])
    eig = np.linalg.eigvals(Phi)
    v = numeric_verdict(s, tau, tau_max, gains, T_PAPER)
    assert v.period == 200
    if gains.k11 == 0:
        # the consensus direction is a fixed point (eigenvalue 1); the verdict factors it out
        assert v.quotient is True
        drop = int(np.argmin(np.abs(eig - 1.0)))
        assert abs(eig[drop] - 1.0) < 1e-8
        eig = np.delete(eig, drop)
    else:
        assert v.quotient is False
    rho = float(np.max(np.abs(eig)))
    assert v.rho_period == pytest.approx(rho, rel=1e-6)
    assert v.stable is (rho < 1)
    assert v.rate_per_step == pytest.approx(rho ** (1 / 200), rel=1e-9)


# ------------------------------------------------------- numerical verdict


@pytest.mark.parametrize("gains", [PAPER_GAINS, PAPER_GAINS_K11_0, Gains(-5.0, 1.0, 0.2, 0.4)],
                         ids=["paper", "k11=0", "k12=+1"])
def test_power_iteration_verdict_agrees_with_dense_verdict(gains, monkeypatch):
    # the large-N path (no Gamma formed) must give the same verdict as the dense one
    from companion.core import stability
    if not hasattr(stability, "DENSE_LIMIT"):
        pytest.skip("this version of numeric_verdict has no power-iteration path")
    s, tau = paper_schedule(), paper_tau()
    dense = numeric_verdict(s, tau, 3, gains, T_PAPER)
    monkeypatch.setattr(stability, "DENSE_LIMIT", 0)
    power = numeric_verdict(s, tau, 3, gains, T_PAPER)
    assert power.stable is dense.stable
    assert power.quotient is dense.quotient
    assert power.period == dense.period
    assert power.rho_period == pytest.approx(dense.rho_period, rel=0.1)


def test_numeric_verdict_paper_schedule_paper_gains_is_stable():
    v = numeric_verdict(paper_schedule(), paper_tau(), 3, PAPER_GAINS, T_PAPER)
    assert v.stable is True
    assert 0 <= v.rho_period < 1
    assert v.settling_time_s < 40.0  # within the paper's 40 s run


def test_numeric_verdict_paper_schedule_k11_zero_is_stable_on_the_quotient():
    v = numeric_verdict(paper_schedule(), paper_tau(), 3, PAPER_GAINS_K11_0, T_PAPER)
    assert v.stable is True
    assert v.quotient is True
    assert v.rho_period < 1


def test_paper_simulation_with_exact_circle_drives_Df_to_zero():
    s, tau = paper_schedule(), paper_tau()
    h = sample(circle(4, 1.0, 3.14), np.arange(801), T_PAPER, exact=True)
    eps0 = paper_initial_state() - np.stack([h.hp[0], h.hv[0]], axis=1)
    sim = run_closed_loop(s.adjacency_at, tau, 3, PAPER_GAINS, T_PAPER, [eps0] * 4, 800, h=h)
    assert formation_error(sim[800]) < 1e-3 * formation_error(sim[0])


def test_k11_zero_converges_to_a_common_offset_not_to_zero():
    # Theorem 2: with k11 = 0 every agent ends on the same offset h_R, set by the initial states
    s, tau = paper_schedule(), paper_tau()
    rng = np.random.default_rng(2)
    eps0 = rng.normal(size=(4, 2, 2)) + np.array([1.0, 0.0])[None, :, None]
    sim = run_closed_loop(s.adjacency_at, tau, 3, PAPER_GAINS_K11_0, T_PAPER, [eps0] * 4, 1000)
    e = sim[1000]
    spread = e[:, 0] - e[:, 0].mean(axis=0)
    assert np.abs(spread).max() < 1e-2 * np.abs(eps0).max()
    assert np.abs(e[:, 1]).max() < 1e-2 * np.abs(eps0).max()
    assert np.abs(e[:, 0].mean(axis=0)).max() > 0.05  # a nonzero common offset remains


def test_unstable_gain_set_is_reported_unstable():
    bad = Gains(-5.0, 1.0, 0.2, 0.4)  # k12 > 0: negative velocity damping
    s, tau = paper_schedule(), paper_tau()
    v = numeric_verdict(s, tau, 3, bad, T_PAPER)
    assert v.stable is False
    assert v.rho_period > 1
    # and the simulation indeed grows over two periods
    eps0 = np.random.default_rng(4).normal(size=(4, 2, 2))
    sim = run_closed_loop(s.adjacency_at, tau, 3, bad, T_PAPER, [eps0] * 4, 400)
    assert formation_error(sim[400]) > 10 * formation_error(sim[0])


# ------------------------------------------------------------------ check()


def test_check_passes_for_paper_setting_with_exact_circle():
    s = paper_schedule()
    defect = max_feasibility_defect(circle(4, 1.0, 3.14), T_PAPER, 800, exact=True)
    r = check(s, paper_tau(), 3, PAPER_GAINS, T_PAPER, defect)
    assert r.passed, r.reasons
    assert r.d_max == 2.0
    assert r.spanning_tree_window == 51
    assert r.feasible is True
    assert r.theorem1_holds is False  # k11 = -5; not a failure, the theorem is only sufficient
    assert r.suggestion is not None and theorem1_holds(r.suggestion, T_PAPER, 2.0)


def test_check_lists_a_reason_for_unstable_gains():
    r = check(paper_schedule(), paper_tau(), 3, Gains(-5.0, 1.0, 0.2, 0.4), T_PAPER, 0.0)
    assert not r.passed
    assert r.numeric.stable is False
    assert any("unstable" in x for x in r.reasons), r.reasons


def test_check_fails_schedule_of_only_g4_with_spanning_tree_reason():
    g4 = paper_graphs()[3]
    s = Schedule((g4,), ((0, 50),))
    r = check(s, paper_tau(), 3, PAPER_GAINS, T_PAPER, 0.0)
    assert not r.passed
    assert r.spanning_tree_window is None
    assert any("spanning tree" in x for x in r.reasons), r.reasons


def test_check_fails_literal_circle_with_feasibility_reason():
    defect = max_feasibility_defect(circle(4, 1.0, 3.14), T_PAPER, 800, exact=False)
    assert defect > 1e-3
    r = check(paper_schedule(), paper_tau(), 3, PAPER_GAINS, T_PAPER, defect)
    assert not r.passed
    assert r.feasible is False
    assert any("feasibility" in x for x in r.reasons), r.reasons
    assert not any("spanning tree" in x or "unstable" in x for x in r.reasons), r.reasons


# ------------------------------------------------------- centre drift (k11 = 0)


def _paper_parts():
    from companion.config import load_config
    from companion.scenario import build
    from tests.conftest import EXAMPLES

    sc = build(load_config(EXAMPLES / "paper_section4.yaml"))
    return sc.schedule, sc.tau, sc.tau_max, sc.T


def test_k11_zero_gets_a_drift_warning_with_a_stable_anchor():
    from companion.core.stability import anchor_k11, centre_drift_warning, numeric_verdict

    schedule, tau, tau_max, T = _paper_parts()
    free = Gains(0.0, -1.0, 0.2, 0.4)
    w = centre_drift_warning(schedule, tau, tau_max, free, T)
    assert w is not None and "free to drift" in w and "k11 = -0.25" in w
    k11, v = anchor_k11(schedule, tau, tau_max, free, T)
    assert k11 == -0.25 and v.stable and not v.quotient  # anchored: the full state converges, not a quotient
    assert numeric_verdict(schedule, tau, tau_max, Gains(k11, -1.0, 0.2, 0.4), T).stable
    assert centre_drift_warning(schedule, tau, tau_max, Gains(-5.0, -1.0, 0.2, 0.4), T) is None


def test_the_anchor_is_critical_damping_of_the_own_loop_and_backs_off_when_unstable():
    from companion.core.stability import anchor_k11

    schedule, tau, tau_max, T = _paper_parts()
    assert anchor_k11(schedule, tau, tau_max, Gains(0.0, -2.0, 0.2, 0.4), T)[0] == -1.0  # -k12^2 / 4
    assert anchor_k11(schedule, tau, tau_max, Gains(0.0, 1.0, 0.2, 0.4), T) is None  # k12 > 0: nothing helps


def test_a_common_offset_stays_with_k11_zero_and_decays_with_the_anchor():
    """The drift itself: every agent displaced alike, protocol (5) on the paper's schedule."""
    from companion.core.protocol import ErrorHistory, protocol_input

    schedule, tau, tau_max, T = _paper_parts()
    n = schedule.n
    edge_sets = [EdgeSet.from_adjacency(g.A, tau, tau_max) for g in schedule.graphs]
    final = {}
    for k11 in (0.0, -0.25):
        gains = Gains(k11, -1.0, 0.2, 0.4)
        eps0 = np.zeros((n, 2, 1))
        eps0[:, 0, 0] = 1.0  # the whole formation 1 m off, at rest
        hist = ErrorHistory(eps0, tau_max)
        for k in range(int(20 / T)):
            e = edge_sets[schedule.graph_index(k)]
            eps = hist.current
            u = protocol_input(eps, np.zeros((n, 1)), hist.delayed(e), e.edge_i, e.a, gains)
            hist.push(np.stack([eps[:, 0] + T * eps[:, 1], eps[:, 1] + T * u], axis=1))
        final[k11] = float(np.abs(hist.current[:, 0]).max())
    assert final[0.0] == pytest.approx(1.0, abs=1e-9)  # nothing pulls it back
    assert final[-0.25] < 0.01
