"""benchmarks/bench_swarm.py's generated swarm passes the daemons' start-up check; benchmarks/bench_mesh.py's core
delivers every in-neighbour's STATEs across a two-router mesh."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


bench_swarm = _load("bench_swarm")
bench_mesh = _load("bench_mesh")


@pytest.mark.parametrize("subscribe", ["all", "neighbours"])
def test_bench_swarm_config_passes_the_daemons_check(subscribe):
    from companion.config import parse_config
    from companion.scenario import build

    cfg = bench_swarm.build_config(8, subscribe=subscribe)
    # what 'companion config check' does: the dumped config validates again
    again = parse_config(cfg.model_dump(mode="json", exclude_none=True))
    assert again.n == 8 and again.transport.subscribe == subscribe
    passed, reasons = bench_swarm.check_config(cfg)  # 'companion check', the daemon's refusal test
    assert passed, reasons
    sc = build(cfg)
    assert len(sc.schedule.graphs) == 2
    for g in sc.schedule.graphs:
        assert set((g.A > 0).sum(axis=1)) == {2}  # in-degree 2 in each graph
    union = sum(g.A > 0 for g in sc.schedule.graphs)
    assert set((union > 0).sum(axis=1)) == {3}  # 3 in-neighbours over the schedule
    slots = sc.p0
    gaps = [np.linalg.norm(slots[i] - slots[(i + 1) % 8]) for i in range(8)]
    assert min(gaps) >= 1.0
    f = cfg.formation
    assert f.radius * abs(f.rotation_rate) < cfg.safety.max_velocity
    assert cfg.safety.geofence.min[2] == -1.0
    assert math.isclose(bench_swarm.polygon_radius(32) * 2 * math.sin(math.pi / 32), bench_swarm.SPACING)


@pytest.mark.slow
@pytest.mark.process  # real routers and worker processes (tests/conftest.py's PROCESS_FILES lists files)
def test_bench_mesh_delivers_every_in_neighbour_across_two_routers(tmp_path):
    r = bench_mesh.run_mesh(agents=6, routers=2, duration=3.0, processes=2, workdir=tmp_path)
    assert r["left_running"] == []
    assert r["edges"] == 18 and r["edges_cross_router"] > 0
    # every agent published (a silent one would make its edges expect nothing); the rates and the latency are
    # the benchmark's numbers, not this test's
    published = {}
    for w in range(2):
        published.update(json.loads((tmp_path / f"worker{w}.json").read_text())["published"])
    assert sorted(int(a) for a in published) == list(range(1, 7)) and min(published.values()) > 0, published
    assert r["publish_errors"] == 0
    assert r["pairs_silent"] == 0, r["worst_edges"]
    assert r["loss_percent"] < 5.0, r["worst_edges"]
    assert r["latency_cross_router_ms"]["n"] > 0  # samples crossed the routers
