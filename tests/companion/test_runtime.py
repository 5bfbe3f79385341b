"""companion.runtime: what composes the daemon (its own pieces; the daemon's runs are in test_daemon*)."""

from __future__ import annotations

import gc

import numpy as np

from companion.runtime import ForwardGate, GcPauses


def test_gc_pauses_counts_each_collection_and_its_longest_pause():
    ticks = iter([1.0, 1.002, 5.0, 5.010])
    pauses = GcPauses(clock=lambda: next(ticks))
    pauses("start", {})
    pauses("stop", {})
    pauses("start", {})
    pauses("stop", {})
    s = pauses.summary()
    assert s["runs"] == 2
    assert abs(s["max_ms"] - 10.0) < 1e-6 and abs(s["total_ms"] - 12.0) < 1e-6


def test_gc_pauses_hears_the_real_collector_until_removed():
    pauses = GcPauses().install()
    try:
        gc.collect()
        assert pauses.summary()["runs"] >= 1
    finally:
        pauses.remove()
    n = pauses.runs
    gc.collect()
    assert pauses.runs == n and pauses not in gc.callbacks


def _cfg(subscribe: str):
    from tests.companion.daemon_harness import make_config, with_subscribe

    return with_subscribe(make_config(), subscribe)


def test_with_subscribe_all_an_agent_measures_every_other_agents_clock():
    from companion.runtime import clock_peers

    class Ctrl:
        def schedule_in_neighbours(self):
            return [2]

        def schedule_out_neighbours(self):
            return [3]

    cfg = _cfg("all")
    assert clock_peers(cfg, 1, Ctrl()) == [a.id for a in cfg.agents if a.id != 1]


def test_with_subscribe_neighbours_an_agent_measures_its_neighbours_clocks_and_at_least_three():
    from companion.runtime import clock_peers

    class Ctrl:
        def __init__(self, ins, outs):
            self.ins, self.outs = ins, outs

        def schedule_in_neighbours(self):
            return self.ins

        def schedule_out_neighbours(self):
            return self.outs

    cfg = _cfg("neighbours")
    assert cfg.n == 4
    assert clock_peers(cfg, 1, Ctrl([2], [2])) == [2, 3, 4]  # made up to three by the lowest ids
    assert clock_peers(cfg, 3, Ctrl([4], [2])) == [1, 2, 4]


def test_forward_gate_passes_every_pose_at_its_rate_despite_jitter():
    rng = np.random.default_rng(1)
    t = np.arange(500) * 0.02 + rng.uniform(-0.004, 0.004, 500)  # 50 Hz, 16-24 ms apart (SITL's truth)
    gate = ForwardGate(50.0)
    assert sum(gate.allow(float(x)) for x in t) == 500


def test_forward_gate_halves_poses_at_twice_its_rate():
    gate = ForwardGate(50.0)
    passed = [gate.allow(n * 0.01) for n in range(1000)]  # 10 s of 100 Hz poses
    assert 500 <= sum(passed) <= 502  # 50 a second, plus the bucket's one pose of slack
    assert not any(a and b for a, b in zip(passed[10:], passed[11:]))  # never two 10 ms apart once settled


def test_forward_gate_starts_afresh_when_the_clock_steps_back():
    gate = ForwardGate(50.0)
    for n in range(100):
        gate.allow(100.0 + n * 0.02)
    assert gate.allow(50.0) and gate.allow(50.02)  # not held until the clock is back at 102 s
