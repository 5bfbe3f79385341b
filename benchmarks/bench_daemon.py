"""One daemon's timing, CPU and memory, as a real process on real zenoh.

    python benchmarks/bench_daemon.py [--agents 1] [--duration 30] [--plant ideal|realistic]

Runs the multi-process harness (a zenoh router, N `companion --id i`
processes on the sim vehicle), flies `duration` s of formation, and reports
per daemon: tick jitter (wake lateness after the tick instant: p50, p99,
max), per-tick compute time (waking to the setpoint out, less the wait for the
neighbours' sample k, shown beside it as the gather wait), mocap-in to setpoint-out latency (p50, p99),
CPU use of one core and resident memory during formation (from /proc), and how
busy the machine was meanwhile (and how much time its hypervisor stole).
``--threads`` also prints each daemon's CPU per thread (Python's own threads
by id: the flight recorder's writer and the watchdog; zenoh's by name).
Targets (issue 11): latency p99 < 0.8 ms, jitter p99 < 0.5 ms, < 1.5 % of one core, < 60 MB RSS.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import tempfile
import time
from pathlib import Path

from companion import wire
from companion.config import load_config
from companion.ctl import start_epoch
from sim_harness.swarm import Swarm, cpu_seconds, in_mode, rss_mb, subset

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def thread_cpu(pid: int) -> dict[int, tuple[str, float]]:
    """CPU seconds of each thread of ``pid``: {tid: (name, user + system s)}, from /proc."""
    out = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            text = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
        except OSError:
            continue
        name, fields = text[text.index("(") + 1:text.rindex(")")], text.rsplit(")", 1)[1].split()
        out[int(tid)] = (name, (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK"))
    return out


def machine_ticks() -> list[int]:
    """The machine's CPU time so far (/proc/stat "cpu" line: user nice system idle iowait irq softirq steal)."""
    return [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]]


def machine_load(m0: list[int], m1: list[int]) -> dict[str, float]:
    """Over the window: the machine's busy and steal time (steal: the hypervisor ran someone else), in % of
    all its cores; a daemon's timing on a busy or stolen machine says more about the machine than the daemon."""
    d = [b - a for a, b in zip(m0, m1)]
    total = sum(d) or 1
    return {"busy_percent": 100 * (total - d[3] - d[4] - d[7]) / total, "steal_percent": 100 * d[7] / total}


def by_thread(t0: dict, t1: dict, seconds: float) -> dict[str, float]:
    """Percent of a core per thread name (zenoh's threads of one name summed; the main thread is "main",
    Python's own threads, which the OS knows as "python", each by thread id)."""
    main = min(t1) if t1 else None
    use: dict[str, float] = {}
    for tid, (name, c) in t1.items():
        key = "main (asyncio loop)" if tid == main else f"python-{tid}" if name == "python" else name
        use[key] = use.get(key, 0.0) + 100 * (c - t0.get(tid, (name, 0.0))[1]) / seconds
    return dict(sorted(use.items(), key=lambda kv: -kv[1]))


async def fly(swarm: Swarm, duration: float) -> dict:
    F = wire.FlightMode
    await swarm.wait_for(lambda v: len(v.states) == v.cfg.n, 30)
    await swarm.command(wire.Command.TAKEOFF, arg=swarm.cfg.vehicle.takeoff_altitude)
    await swarm.wait_for(in_mode(F.HOVER), 30)
    epoch = start_epoch(swarm.cfg.T, 2.0, time.time())
    await swarm.command(wire.Command.START, epoch=epoch)
    await asyncio.sleep(epoch + 1.0 - time.time())
    pids = {i: p.pid for i, p in swarm.agents.items()}
    c0, t0 = {i: cpu_seconds(pid) for i, pid in pids.items()}, time.time()
    th0, m0 = {i: thread_cpu(pid) for i, pid in pids.items()}, machine_ticks()
    await asyncio.sleep(duration)
    m1 = machine_ticks()
    c1, t1 = {i: cpu_seconds(pid) for i, pid in pids.items()}, time.time()
    th1 = {i: thread_cpu(pid) for i, pid in pids.items()}
    rss = {i: rss_mb(pid) for i, pid in pids.items()}
    await swarm.command(wire.Command.LAND)
    await swarm.wait_for(in_mode(F.LANDED, F.IDLE), 30)
    return {i: {"cpu_percent": 100 * (c1[i] - c0[i]) / (t1 - t0), "rss_mb": rss[i],
                "cpu_percent_by_thread": by_thread(th0[i], th1[i], t1 - t0), "machine": machine_load(m0, m1)}
            for i in pids}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--agents", type=int, default=1)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--plant", choices=["ideal", "realistic"], default="ideal")
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--profile", action="store_true", help="each daemon writes OUT/agentN.prof (companion --profile)")
    ap.add_argument("--threads", action="store_true", help="also print each daemon's CPU per thread")
    args = ap.parse_args()
    cfg = load_config(EXAMPLES / "paper_section4.yaml")
    cfg = cfg.model_copy(update={
        "vehicle": cfg.vehicle.model_copy(update={"plant": args.plant}),
        "formation": cfg.formation.model_copy(update={"omega": 0.5}),
        "agents": [a.model_copy(update={"initial": None}) for a in cfg.agents],
    })
    cfg = subset(cfg, args.agents)
    out = Path(tempfile.mkdtemp(prefix="bench-daemon-"))
    swarm = Swarm(cfg, out, profile=args.profile)
    try:
        swarm.start()
        usage = asyncio.run(fly(swarm, args.duration))
        swarm.signal_all(signal.SIGTERM)
        swarm.wait_exit(30)
    finally:
        swarm.close()
    rows = {}
    for i in swarm.agents:
        line = [ln for ln in (out / f"agent{i}.log").read_text().splitlines() if " exit: " in ln][-1]
        stats = json.loads(line.split(" exit: ", 1)[1])
        rows[i] = {**stats, **usage[i]}
    m = next(iter(rows.values()))["machine"]
    print(f"{args.agents} daemon(s), {args.plant} sim vehicle, {args.duration:g} s of formation at 20 Hz"
          + (f"; profiles in {out}" if args.profile else "")
          + f"; the machine ({os.cpu_count()} cores) {m['busy_percent']:.0f} % busy, {m['steal_percent']:.1f} % stolen")
    print(f"{'agent':>5} {'jitter p50/p99/max ms':>24} {'compute p50/p99 ms':>19} {'latency p50/p99 ms':>19}"
          f" {'gather wait p50/p99 ms':>23} {'CPU %':>6} {'RSS MB':>7}")
    for i, r in rows.items():
        j, c, lat, g = r["jitter_ms"], r["compute_ms"], r["mocap_to_setpoint_ms"], r["gather_ms"]
        print(f"{i:>5} {j['p50']:>8.3f}/{j['p99']:.3f}/{j['max']:.2f} {c['p50']:>10.3f}/{c['p99']:.3f}"
              f" {lat['p50']:>10.3f}/{lat['p99']:.3f} {g['p50']:>14.3f}/{g['p99']:.3f}"
              f" {r['cpu_percent']:>6.2f} {r['rss_mb']:>7.1f}")
        if args.threads:
            print("      CPU % by thread: " + ", ".join(f"{n} {c:.2f}" for n, c in r["cpu_percent_by_thread"].items()
                                                       if c > 0))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
