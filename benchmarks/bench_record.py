"""Flight-record write cost in microseconds per control tick.

    python benchmarks/bench_record.py [--ticks 20000] [--neighbours 3]

Each tick carries the full field set (own state, h, eps, u, setpoint, one
entry per neighbour, timing) with numpy arrays, as the 20 Hz loop records
it. Two numbers per mode:

* caller: time spent inside ``FlightRecorder.tick`` (what the control loop pays);
* total: wall time for all ticks plus ``flush`` / ticks (the writer thread's work
  included), i.e. the sustained cost.

"threaded" runs the ticks back to back (the caller then also waits for the
writer thread's share of the GIL); "threaded, paced" leaves 2 ms between
ticks, as a 20 Hz loop does (50 ms), so the caller pays only its own work.

Target: caller < 100 us per tick.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from companion.record import FlightRecorder, read_record, record_path


def fields(k: int, t: float, n_neigh: int, rng: np.random.Generator) -> dict:
    p, v = rng.normal(size=3), rng.normal(size=3)
    return dict(
        k=k, t=t, mode="formation",
        own={"p": p, "v": v, "meas_time": t - 0.012},
        h={"p": rng.normal(size=2), "v": rng.normal(size=2), "a": rng.normal(size=2)},
        eps={"p": rng.normal(size=2), "v": rng.normal(size=2)},
        u=rng.normal(size=2),
        setpoint={"v": rng.normal(size=3), "a": rng.normal(size=3)},
        neighbours=[{"id": j + 2, "k": k - 1, "tau": 1, "meas_time": t - 0.06, "delay_ms": 48.5,
                     "p": rng.normal(size=3), "v": rng.normal(size=3), "used": True} for j in range(n_neigh)],
        Df_local=float(rng.random()),
        timing={"wake_late_ms": 0.21, "compute_ms": 0.35, "mocap_age_ms": 11.8},
    )


def measure(threaded: bool, ticks: int, n_neigh: int, gap: float = 0.0) -> dict:
    rng = np.random.default_rng(0)
    data = [fields(k, 1_767_225_600.0 + 0.05 * k, n_neigh, rng) for k in range(ticks)]
    with tempfile.TemporaryDirectory() as d:
        path = record_path(d, "bench", 1, time.time())
        rec = FlightRecorder(path, agent_id=1, swarm="bench", T=0.05, axes=2, threaded=threaded)
        inside = 0.0
        start = time.perf_counter()
        for f in data:
            t0 = time.perf_counter()
            rec.tick(**f)
            inside += time.perf_counter() - t0
            if gap:
                time.sleep(gap)
        rec.flush(timeout=60)
        total = time.perf_counter() - start
        rec.close()
        size = Path(path).stat().st_size
        n = len(read_record(path).ticks)
    assert n == ticks, (n, ticks)
    mode = ("threaded" if threaded else "synchronous") + (", paced" if gap else "")
    return {"mode": mode, "ticks": ticks, "neighbours": n_neigh,
            "caller_us_per_tick": inside / ticks * 1e6, "total_us_per_tick": total / ticks * 1e6,
            "bytes_per_tick": size / ticks}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=20000)
    ap.add_argument("--neighbours", type=int, default=3)
    ap.add_argument("--json", help="also write the results to this file")
    args = ap.parse_args()
    results = [measure(True, args.ticks, args.neighbours), measure(False, args.ticks, args.neighbours),
               measure(True, max(1, args.ticks // 10), args.neighbours, gap=0.002)]
    for r in results:
        sustained = "" if "paced" in r["mode"] else f", {r['total_us_per_tick']:.1f} us/tick sustained"
        print(f"{r['mode']:>16}: {r['caller_us_per_tick']:.1f} us/tick in tick(){sustained}; "
              f"{r['bytes_per_tick']:.0f} bytes/tick ({r['ticks']} ticks, {r['neighbours']} neighbours)")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
