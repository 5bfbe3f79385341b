"""Simulator throughput in agent-steps per second.

    python benchmarks/bench_sim.py [--steps 2000] [--json FILE]

For N = 4, 64 and 1024: random sparse digraphs (a directed ring plus 3
random in-neighbours per agent), two of them switching every 2.5 s, delays
drawn per ordered pair from 0..4 samples (tau_max = 4), the paper's gains, a
rotating polygon, the ideal plant, trajectories not recorded. Target:
>= 1e6 agent-steps/s at N = 1024 on a 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from companion.core.formation import polygon
from companion.core.protocol import Gains
from companion.core.topology import Schedule, random_sparse_graph
from companion.scenario import Scenario
from sim_harness.sim import simulate


def scenario(n: int, seed: int = 0) -> Scenario:
    rng = np.random.default_rng(seed)
    graphs = (random_sparse_graph(n, 4, rng, "A"), random_sparse_graph(n, 4, rng, "B"))
    form = polygon(n, 2.0, rotation_rate=0.3)
    p0 = form.positions([0.0])[0] + rng.normal(0, 0.2, (n, 2))
    return Scenario(
        name=f"bench{n}", T=0.05, n=n, dim=2, gains=Gains(-5, -1, 0.2, 0.4), formation=form, exact=True,
        schedule=Schedule(graphs, ((0, 50), (1, 50))), tau=rng.integers(0, 5, (n, n)), tau_max=4,
        p0=p0, v0=np.zeros((n, 2)),
    )


def measure(n: int, steps: int, repeats: int = 3) -> dict:
    sc = scenario(n)
    simulate(sc, 50, record=False)  # warm up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = simulate(sc, steps, record=False)
        best = min(best, time.perf_counter() - t0)
    assert np.isfinite(res.Df[-1])
    edges = int(sum(np.count_nonzero(g.A) for g in sc.schedule.graphs) / 2)
    return {"N": n, "steps": steps, "edges_per_graph": edges, "seconds": best,
            "agent_steps_per_s": n * steps / best, "steps_per_s": steps / best}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    rows = [measure(n, args.steps) for n in (4, 64, 1024)]
    print(f"{'N':>6} {'edges':>7} {'steps/s':>10} {'agent-steps/s':>15}")
    for r in rows:
        print(f"{r['N']:>6} {r['edges_per_graph']:>7} {r['steps_per_s']:>10.0f} {r['agent_steps_per_s']:>15.3g}")
    target = rows[-1]["agent_steps_per_s"] / 1e6
    print(f"N = 1024: {target:.2f} x the 1e6 agent-steps/s target")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)


if __name__ == "__main__":
    main()
