"""The simulator's array kernel on the ideal plant: bit for bit the loop over protocol_input that the
daemon's arithmetic defines, and the batched mode (simulate_batch) against simulate scenario by scenario."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.config import parse_config_text
from companion.core import formation as F
from companion.core.protocol import EdgeSet, ErrorHistory, Gains, protocol_input
from companion.core.topology import Graph, Schedule, random_sparse_graph
from companion.scenario import Scenario, build
from sim_harness import sim
from sim_harness.plants import DoubleIntegrator
from sim_harness.sim import CHUNK, simulate, simulate_batch
from tests.conftest import EXAMPLES


def _reference_ideal(sc: Scenario, steps: int, limits=None):
    """The ideal-plant loop as simulate ran it before the array kernel: protocol (5) by protocol_input on
    ErrorHistory, the plant by DoubleIntegrator, Df by _errors, h by formation.sample."""
    n, d, T = sc.n, sc.dim, sc.T
    edge_sets = [EdgeSet.from_adjacency(g.A, sc.tau, sc.tau_max) for g in sc.schedule.graphs]
    graph_of_k = sc.schedule.graph_index(np.arange(steps))
    hs = F.sample(sc.formation, np.arange(steps + 2), T, exact=sc.exact)
    p, v, plant = sc.p0.copy(), sc.v0.copy(), DoubleIntegrator(T)
    P, V, U = np.empty((steps + 1, n, d)), np.empty((steps + 1, n, d)), np.empty((steps, n, d))
    Df, Df_rel = np.empty(steps + 1), np.empty(steps + 1)
    hist = ErrorHistory(np.stack([p - hs.hp[0], v - hs.hv[0]], axis=1), sc.tau_max)
    for k in range(steps):
        Df[k], Df_rel[k] = sim._errors(np.stack([p - hs.hp[k], v - hs.hv[k]], axis=1))
        P[k], V[k] = p, v
        e = edge_sets[graph_of_k[k]]
        u = protocol_input(hist.current, hs.ha[k], hist.delayed(e), e.edge_i, e.a, sc.gains)
        if limits is not None:
            u = sim._clamp_norm(u, limits[1])
        U[k] = u
        p, v = plant.step(p, v, u)
        hist.push(np.stack([p - hs.hp[k + 1], v - hs.hv[k + 1]], axis=1))
    Df[steps], Df_rel[steps] = sim._errors(np.stack([p - hs.hp[steps], v - hs.hv[steps]], axis=1))
    P[steps], V[steps] = p, v
    return P, V, U, hs.hp[:steps + 1], hs.hv[:steps + 1], Df, Df_rel


def _paper(text_edit=lambda t: t) -> Scenario:
    return build(parse_config_text(text_edit((EXAMPLES / "paper_section4.yaml").read_text())))


def _random(n: int, seed: int, *, dim: int = 2, tau_max: int = 4, weighted: bool = False) -> Scenario:
    rng = np.random.default_rng(seed)
    graphs = [random_sparse_graph(n, 3, rng, "A"), random_sparse_graph(n, 4, rng, "B")]
    if weighted:
        graphs = [Graph(g.name, g.A * rng.uniform(0.5, 2.0, (n, n))) for g in graphs]
    star = np.zeros((n, n))
    star[1:, 0] = 1.0  # agent 1 hears no one
    graphs.append(Graph("star", star))
    form = F.polygon(n, 2.0, rotation_rate=0.4, phase=0.3, dim=dim, center=np.arange(dim) * 0.5)
    return Scenario(
        name=f"random{n}-{seed}", T=0.05, n=n, dim=dim, gains=Gains(-4.0, -1.5, 0.3, 0.5), formation=form,
        exact=True, schedule=Schedule(tuple(graphs), ((0, 37), (1, 41), (2, 23))), tau_max=tau_max,
        tau=rng.integers(0, tau_max + 2, (n, n)), p0=form.positions([0.0])[0] + rng.normal(0, 0.3, (n, dim)),
        v0=rng.normal(0, 0.1, (n, dim)),
    )


CASES = {
    "paper": lambda: (_paper(), 700),
    "literal": lambda: (_paper(lambda t: t.replace("sampling: exact", "sampling: literal")), 400),
    "no delays": lambda: (dataclasses.replace(_paper(), tau=np.zeros((4, 4), dtype=np.int64), tau_max=0), 300),
    "tau above tau_max": lambda: (_paper(lambda t: t.replace("tau_max: 3", "tau_max: 2")), 300),
    "sequence": lambda: (build(parse_config_text((EXAMPLES / "formation_change.yaml").read_text())), 700),
    "3-D": lambda: (build(parse_config_text((EXAMPLES / "swarm12_polygon.yaml").read_text())), 300),
    "weighted random": lambda: (_random(40, 1, weighted=True), 300),
    "random 3-D": lambda: (_random(17, 2, dim=3, tau_max=2), 300),
    "entry": lambda: (dataclasses.replace(_random(9, 3), formation=F.entry(
        F.circle(9, 1.5, 0.5), np.random.default_rng(4).normal(0, 2, (9, 2)), 3.0), exact=False), 300),
    "1024 agents": lambda: (_random(1024, 5), 2 * (sim._ROWS // 1024) + 7),  # crosses two chunks of the kernel
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_ideal_kernel_is_bit_for_bit_the_protocol_input_loop(case):
    sc, steps = CASES[case]()
    res = simulate(sc, steps)
    want = _reference_ideal(sc, steps)
    for name, got, ref in zip(("p", "v", "u", "hp", "hv", "Df", "Df_rel"),
                              (res.p, res.v, res.u, res.hp, res.hv, res.Df, res.Df_rel), want):
        assert got.shape == ref.shape, name
        assert np.array_equal(got, ref), f"{name}: max |diff| {np.abs(got - ref).max():.3g}"


def test_ideal_kernel_with_limits_is_bit_for_bit_the_loop():
    sc = _paper()
    res = simulate(sc, 300, limits=(1.0, 2.0))
    P, _, U, _, _, Df, _ = _reference_ideal(sc, 300, limits=(1.0, 2.0))
    assert np.array_equal(res.u, U) and np.array_equal(res.p, P) and np.array_equal(res.Df, Df)


def test_zero_and_one_steps():
    sc = _paper()
    for steps in (0, 1):
        res = simulate(sc, steps)
        want = _reference_ideal(sc, steps)
        assert res.Df.shape == (steps + 1,) and np.array_equal(res.Df, want[5]) and np.array_equal(res.p, want[0])


def test_progress_is_reported_every_chunk_and_at_the_end():
    seen = []
    simulate(_paper(), 2 * CHUNK + 10, record=False, progress=seen.append)
    assert seen == [CHUNK, 2 * CHUNK, 2 * CHUNK + 10]


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("exact", [True, False])
def test_in_place_rigid_sampling_is_formation_sample_bit_for_bit(dim, exact):
    f = F.polygon(7, 1.3, rotation_rate=-0.7, phase=0.2, dim=dim, center=np.linspace(-1, 1, dim))
    ks = np.arange(1000, 1040)
    want = F.sample(f, ks, 0.02, exact=exact)
    got = sim._Sampler(f, exact, 0.02, 64).sample_into(ks)
    for g, w in zip(got, (want.hp, want.hv, want.ha)):
        assert np.array_equal(g, w.transpose(0, 2, 1))
    t = ks * 0.02
    assert np.array_equal(sim._fast(f).positions(t), f.positions(t))


# ------------------------------------------------------------------ batch


def _sweep() -> list[Scenario]:
    """Scenarios of one n, dim and T that differ in gains, delays, topologies, formations, initial states."""
    base = _random(12, 10)
    rng = np.random.default_rng(11)
    out = [base]
    out.append(dataclasses.replace(base, gains=Gains(-2.0, -0.8, 0.15, 0.25)))
    out.append(dataclasses.replace(base, tau=rng.integers(0, 3, (12, 12)), tau_max=2))
    out.append(dataclasses.replace(_random(12, 12, weighted=True), gains=Gains(0.0, -1.2, 0.25, 0.6)))
    out.append(dataclasses.replace(base, formation=F.line(12, 0.7, heading_deg=30, rotation_rate=0.2),
                                   schedule=Schedule.fixed(base.schedule.graphs[1])))
    out.append(dataclasses.replace(base, formation=F.circle(12, 1.0, 1.5), exact=False,
                                   p0=base.p0 + 0.5, v0=-base.v0))
    out.append(dataclasses.replace(base, formation=F.entry(F.wedge(12, 0.8), base.p0, 2.0)))
    out.append(dataclasses.replace(base, gains=Gains(-6.0, -2.0, 0.4, 0.3)))
    return out


@pytest.mark.parametrize("bitwise", [False, True])
def test_batch_df_equals_simulate_of_each_scenario(bitwise):
    scs, steps = _sweep(), 500
    batch = simulate_batch(scs, steps, bitwise=bitwise)
    assert len(batch) == len(scs)
    for sc, got in zip(scs, batch):
        want = simulate(sc, steps, record=False)
        assert got.scenario is sc and got.plant == "ideal" and got.steps == steps and got.p is None
        assert np.array_equal(got.graph, want.graph) and got.dropped_edges == want.dropped_edges
        if bitwise:
            assert np.array_equal(got.Df, want.Df) and np.array_equal(got.Df_rel, want.Df_rel)
        else:
            np.testing.assert_allclose(got.Df, want.Df, rtol=0, atol=1e-9)
            np.testing.assert_allclose(got.Df_rel, want.Df_rel, rtol=0, atol=1e-9)
    assert len({float(r.Df[-1]) for r in batch}) == len(scs)  # the scenarios really differ


def test_batch_of_the_bench_shape_and_without_scipy(monkeypatch):
    """Many scenarios sharing one formation (h broadcast over the batch), and the numpy fallback of the
    factored neighbour sum."""
    scs = [dataclasses.replace(_random(40, s), gains=Gains(-5.0, -1.0, 0.1 + 0.05 * s, 0.4)) for s in range(5)]
    want = [simulate(sc, 300, record=False).Df for sc in scs]
    for sparse in (True, False):
        monkeypatch.setattr(sim, "_USE_SPARSE", sparse)
        for got, w in zip(simulate_batch(scs, 300), want):
            np.testing.assert_allclose(got.Df, w, rtol=0, atol=1e-9)


def test_batch_with_limits_equals_simulate_with_limits():
    scs = _sweep()[:3]
    for sc, got in zip(scs, simulate_batch(scs, 200, limits=(1.0, 1.5))):
        np.testing.assert_allclose(got.Df, simulate(sc, 200, record=False, limits=(1.0, 1.5)).Df, rtol=0, atol=1e-9)


def test_batch_of_one_is_simulate():
    sc = _paper()
    assert np.array_equal(simulate_batch([sc], 300, bitwise=True)[0].Df, simulate(sc, 300).Df)


@pytest.mark.parametrize("attr, other", [
    ("n", lambda: _random(13, 10)),
    ("dim", lambda: _random(12, 10, dim=3)),
    ("T", lambda: dataclasses.replace(_random(12, 10), T=0.02)),
])
def test_batch_rejects_scenarios_of_another_n_dim_or_T(attr, other):
    with pytest.raises(ValueError, match=rf"scenario 1 .* has {attr} = .*scenario 0 .* has {attr} = "):
        simulate_batch([_random(12, 10), other()], 10)


def test_batch_rejects_an_empty_list():
    with pytest.raises(ValueError, match="at least one scenario"):
        simulate_batch([], 10)
