"""Simulator throughput in agent-steps per second, single scenario and batched.

    python benchmarks/bench_sim.py [--steps 2000] [--batch B] [--bitwise] [--repeats 3] [--json FILE]

For N = 4, 64 and 1024: random sparse digraphs (a directed ring plus 3
random in-neighbours per agent), two of them switching every 2.5 s, delays
drawn per ordered pair from 0..4 samples (tau_max = 4), the paper's gains, a
rotating polygon, the ideal plant, trajectories not recorded.

* single: ``simulate`` of one scenario (bit for bit the protocol_input loop);
* batched: ``simulate_batch`` of B scenarios in one array pass, a gain sweep
  (K2 spread over +-20 %) over B different random graphs, delay tables and
  initial states; B = 16384 // N by default (16k agents a step), set with
  --batch. The factored neighbour sum (5') unless --bitwise. The time
  includes simulate_batch's setup (edge tables of every scenario).

Best of --repeats runs. Targets on a 2-core machine at N = 1024:
>= 5e6 agent-steps/s single, >= 2e7 batched.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import numpy as np

from companion.core.formation import polygon
from companion.core.protocol import Gains
from companion.core.topology import Schedule, random_sparse_graph
from companion.scenario import Scenario
from sim_harness.sim import simulate, simulate_batch

SIZES = (4, 64, 1024)
TARGET_SINGLE, TARGET_BATCH = 5e6, 2e7  # agent-steps/s at N = 1024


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


def sweep(n: int, B: int) -> list[Scenario]:
    """B scenarios of N agents: K2 = [k21, k22] spread over +-20 % of the paper's, each on its own graphs."""
    out = []
    for b in range(B):
        x = b / max(B - 1, 1)
        sc = scenario(n, seed=b)
        out.append(dataclasses.replace(sc, name=f"bench{n}-{b}", gains=Gains(-5, -1, 0.2 * (0.8 + 0.4 * x),
                                                                               0.4 * (1.2 - 0.4 * x))))
    return out


def _best(run, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - t0)
    return best


def measure(n: int, steps: int, repeats: int = 3) -> dict:
    sc = scenario(n)
    simulate(sc, 50, record=False)  # warm up
    res = []
    best = _best(lambda: res.append(simulate(sc, steps, record=False)), repeats)
    assert np.isfinite(res[-1].Df[-1])
    edges = int(sum(np.count_nonzero(g.A) for g in sc.schedule.graphs) / 2)
    return {"N": n, "steps": steps, "edges_per_graph": edges, "seconds": best,
            "agent_steps_per_s": n * steps / best, "steps_per_s": steps / best}


def measure_batch(n: int, B: int, steps: int, repeats: int = 3, bitwise: bool = False) -> dict:
    scs = sweep(n, B)
    simulate_batch(scs[:2], 20, bitwise=bitwise)  # warm up
    res = []
    best = _best(lambda: res.append(simulate_batch(scs, steps, bitwise=bitwise)), repeats)
    assert all(np.isfinite(r.Df[-1]) for r in res[-1])
    return {"N": n, "B": B, "steps": steps, "bitwise": bitwise, "seconds": best,
            "agent_steps_per_s": n * B * steps / best, "steps_per_s": steps / best}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch", type=int, metavar="B", help="scenarios per batch (default 16384 // N)")
    ap.add_argument("--bitwise", action="store_true", help="batched in the protocol form (simulate's bits)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    load = os.getloadavg()[0]
    rows = []
    for n in SIZES:
        single = measure(n, args.steps, args.repeats)
        batch = measure_batch(n, args.batch or max(1, 16384 // n), args.steps, args.repeats, args.bitwise)
        rows.append({"N": n, "edges_per_graph": single["edges_per_graph"], "single": single, "batched": batch})
    print(f"load average at start: {load:.2f}")
    print(f"{'N':>6} {'edges':>7} {'single steps/s':>15} {'agent-steps/s':>14} {'B':>6} {'batched':>14}")
    for r in rows:
        s, b = r["single"], r["batched"]
        print(f"{r['N']:>6} {r['edges_per_graph']:>7} {s['steps_per_s']:>15.0f} {s['agent_steps_per_s']:>14.3g} "
              f"{b['B']:>6} {b['agent_steps_per_s']:>14.3g}")
    top = rows[-1]
    print(f"N = {top['N']}: single {top['single']['agent_steps_per_s'] / TARGET_SINGLE:.2f} x the 5e6 target, "
          f"batched {top['batched']['agent_steps_per_s'] / TARGET_BATCH:.2f} x the 2e7 target"
          + (" (bitwise)" if args.bitwise else ""))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"load_average": load, "rows": rows}, fh, indent=2)


if __name__ == "__main__":
    main()
