"""A whole swarm of real daemons on one machine: what N agents cost, and whether they still fly.

    python benchmarks/bench_swarm.py --agents N [--duration 20] [--subscribe all|neighbours]
                                     [--plant ideal|realistic] [--blas-threads 1|default] [--json FILE]
                                     [--out DIR]

Builds an N-agent swarm (build_config: a rotating regular polygon whose radius grows with N so that
neighbouring slots stay 1.2 m apart, 0.5 m/s along the rim; a switching schedule of two graphs with
in-degree 2, a ring (i hears i - 1 and i + 1) and a skip ring (i hears i - 1 and i - 2); tau 0-2 samples),
checks it as the daemons will ('companion check': Theorem 1, (10), the numerical verdict, feasibility,
geofence), then flies it with the multi-process harness (sim_harness.swarm.Swarm: a zenoh router, mutual
TLS with the swarm's own keys, N `companion --id i` processes on the sim vehicle): take-off, START,
``duration`` s of formation, land, SIGTERM.

Reports per daemon, and the median and max over the daemons: tick jitter p50 / p99 / max, missed deadlines
(count and % of ticks), compute p99 (each from the daemon's exit line, i.e. over its last 1200 ticks,
60 s at 20 Hz: hover and landing are in them too), CPU % of one core and RSS during the formation window
(from /proc), STATE decodes per second (exit line: over the daemon's whole run); the router's CPU % over
the same window, the machine's CPU use and load, how many agents the ground heard and how many reached
HOVER and FORMATION. The daemons run with one BLAS thread each (--blas-threads 1, the default): with
numpy's default of one per core, N daemons starting together on a small machine spin against each other in
the start-up check for minutes. A swarm that does not reach FORMATION is a result, not an error: the window is
measured all the same, every process is ended, and the exit status is 0 (1: the config fails the check,
or the harness could not start).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path

from companion import wire
from companion.config import SwarmConfig, parse_config
from sim_harness.swarm import cpu_seconds, rss_mb

HZ = os.sysconf("SC_CLK_TCK")

#: One BLAS thread per daemon (a drone's computer runs one daemon; N on one machine with numpy's default
#: threads spin against each other in the start-up check: 16 daemons on 2 cores did not finish it in 5 min).
BLAS_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")

SPACING = 1.2  # m between neighbouring slots of the polygon (>= 1 m)
SPEED = 0.5  # m/s along the rim (safety.max_velocity is 3.5)


# ------------------------------------------------------------------ config


def polygon_radius(n: int, spacing: float = SPACING) -> float:
    """Circumradius of the regular n-gon whose neighbouring vertices are ``spacing`` apart (at least 1 m)."""
    if n < 2:
        return 1.0
    return max(1.0, spacing / (2 * math.sin(math.pi / n)))


def ring_edges(n: int, offsets) -> list[list[int]]:
    """[i, j] for every agent i and j = i + offset (mod n, 1-based): i hears j; self loops and repeats left out."""
    edges, seen = [], set()
    for i in range(1, n + 1):
        for off in offsets:
            j = (i - 1 + off) % n + 1
            if j != i and (i, j) not in seen:
                seen.add((i, j))
                edges.append([i, j])
    return edges


def build_config(n: int, *, subscribe: str = "all", plant: str = "ideal", duration: float = 20.0,
                 spacing: float = SPACING, speed: float = SPEED, dwell: float = 2.0, seed: int = 7) -> SwarmConfig:
    """The N-agent benchmark swarm, validated (raises companion.config.ConfigError).

    Polygon of radius polygon_radius(n) rotating at speed / radius (peak speed ``speed``), centred on the
    origin in the x-y plane (axes: 2, the height held at the take-off altitude); the agents start on their
    slots (no agents[].initial), so take-off and START need no way in. Schedule: ``ring`` (i hears i - 1 and
    i + 1) and ``skip`` (i hears i - 1 and i - 2), ``dwell`` s each, repeating: in-degree 2 in each, 3
    in-neighbours over the schedule, a spanning tree in both (the directed ring i <- i - 1 is in both).
    Delays drawn per pair in 0..2 samples (tau_max 3). Gains of examples/swarm12_polygon.yaml (Algorithm 1,
    k11 = 0): Theorem 1 holds for d_max <= 9. Geofence: the polygon plus 2 m, z from -1 to 3 m."""
    if n < 2:
        raise ValueError("the benchmark swarm needs at least 2 agents")
    radius = polygon_radius(n, spacing)
    fence = round(radius + 2.0, 2)
    data = {
        "swarm": f"bench{n}",
        "T": 0.05,
        "axes": 2,
        "gains": {"k11": 0.0, "k12": -1.0, "k21": 1.0, "k22": 2.0},
        "agents": [{"id": i, "name": f"uav{i}"} for i in range(1, n + 1)],
        "formation": {"type": "polygon", "radius": round(radius, 3), "rotation_rate": round(speed / radius, 4),
                      "center": [0.0, 0.0]},
        "topology": {
            "graphs": {"ring": {"edges": ring_edges(n, (-1, 1))}, "skip": {"edges": ring_edges(n, (-1, -2))}},
            "schedule": [{"graph": "ring", "duration": dwell}, {"graph": "skip", "duration": dwell}],
        },
        "delays": {"tau_max": 3, "random": {"low": 0, "high": 2, "seed": seed}},
        "safety": {"geofence": {"min": [-fence, -fence, -1.0], "max": [fence, fence, 3.0]},
                   "clock_sync_check": "off"},  # one machine, one clock: no chrony to ask
        "transport": {"subscribe": subscribe},
        "vehicle": {"driver": "sim", "plant": plant},
        "mocap": {"driver": "sim"},
        "sim": {"duration": max(40.0, duration + 30.0), "plant": plant},
    }
    return parse_config(data, f"<bench_swarm N={n}>")


def check_config(cfg: SwarmConfig) -> tuple[bool, list[str]]:
    """'companion check --config''s verdict, the one each daemon runs before it flies: (passed, reasons)."""
    from companion.cli import check_report

    data, _lines, passed = check_report(cfg)
    return passed, list(data["reasons"])


def max_in_degree(cfg: SwarmConfig) -> int:
    from companion.scenario import build

    return int(max((g.A > 0).sum(axis=1).max() for g in build(cfg).schedule.graphs))


# ---------------------------------------------------------------- /proc






def machine_ticks() -> tuple[int, int, int]:
    """(busy, total, steal) jiffies of every CPU, from /proc/stat (steal: time a hypervisor gave to another
    guest; busy includes it)."""
    v = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]][:8]
    idle = v[3] + (v[4] if len(v) > 4 else 0)
    return sum(v) - idle, sum(v), (v[7] if len(v) > 7 else 0)


def loadavg() -> list[float]:
    return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]


class Usage:
    """CPU seconds of a set of processes and of the machine between start() and stop()."""

    def __init__(self, pids: dict):
        self.pids = pids

    def start(self) -> None:
        self.t0, self.m0 = time.time(), machine_ticks()
        self.c0 = {k: cpu_seconds(p) for k, p in self.pids.items()}

    def stop(self) -> dict:
        c1 = {k: cpu_seconds(p) for k, p in self.pids.items()}
        t1, m1 = time.time(), machine_ticks()
        dt = t1 - self.t0
        cpu = {k: (None if self.c0[k] is None or c1[k] is None else 100 * (c1[k] - self.c0[k]) / dt) for k in self.pids}
        busy, total, steal = (m1[k] - self.m0[k] for k in range(3))
        return {"seconds": dt, "cpu_percent": cpu,
                "machine_busy_percent": 100 * busy / total if total else None,  # of all cores
                "machine_steal_percent": 100 * steal / total if total else None,
                "machine_cores": os.cpu_count(), "loadavg": loadavg()}


# ------------------------------------------------------------------ flight


def _mode_counts(view) -> dict[str, int]:
    out: dict[str, int] = {}
    for s, _ in view.states.values():
        name = wire.FlightMode(s.mode).name
        out[name] = out.get(name, 0) + 1
    return out


async def _poll(swarm, want, timeout: float, poll: float = 1.0) -> tuple[bool, dict, float]:
    """Listen (as the ground, in ``poll`` s slices) until ``want(view)``: (reached, best counts seen, seconds)."""
    from companion.ctl import watch

    t0 = time.time()
    best = {"heard": 0, "modes": {}, "peak": {}}
    peak: dict[str, int] = {}  # the most agents seen in each mode in one listen
    while True:
        view = await watch(swarm.load(), poll, connect=swarm.connect())
        counts = _mode_counts(view)
        for m, c in counts.items():
            peak[m] = max(peak.get(m, 0), c)
        if len(view.states) >= best["heard"]:
            best = {"heard": len(view.states), "modes": counts}
        if want(view, counts):
            return True, {"heard": len(view.states), "modes": counts, "peak": peak}, time.time() - t0
        if time.time() - t0 > timeout:
            return False, {**best, "peak": peak}, time.time() - t0


class GroundCommands:
    """The ground's signed commands from one session kept open for the whole flight (ctl's ``send`` opens a
    session per command: under load its three copies can go out before the router has told the fresh session
    who subscribes, and none arrives; 16 daemons on 2 cores missed TAKEOFF that way)."""

    def __init__(self, cfg: SwarmConfig, connect: list[str]):
        from companion import security
        from companion.transport.zenoh_transport import for_swarm

        self.cfg, self.prefix = cfg, cfg.transport.key_prefix or cfg.swarm
        self.transport = for_swarm(cfg, security.GROUND, connect)
        self.signer = (security.CommandSigner(security.load_identity(cfg.security.keys, security.GROUND), self.prefix)
                       if cfg.security.enabled else None)
        self.seq = wire.SeqCounter()
        self.sent: dict[str, int] = {}

    async def __aenter__(self):
        await self.transport.start()
        await asyncio.sleep(1.0)  # the router tells the session who subscribes to the command key
        return self

    async def __aexit__(self, *exc):
        await self.transport.close()

    async def send(self, command: wire.Command, *, target: int = 0, epoch: float | None = None, arg: float = 0.0,
                   repeat: int = 3, gap: float = 0.05) -> None:
        """One command (to ``target``, 0: every agent), published ``repeat`` times ``gap`` s apart."""
        from companion import keys

        msg = wire.Cmd(sender=0, seq=self.seq.next(wire.Kind.CMD), send_time=time.time(), command=command,
                       target=target, epoch=epoch, arg=arg, payload="")
        data = msg.encode() if self.signer is None else self.signer.sign(msg.encode())
        for _ in range(repeat):
            self.transport.publish(keys.cmd(self.prefix), data)
            await asyncio.sleep(gap)
        name = command.name + ("" if target == 0 else " (one agent)")
        self.sent[name] = self.sent.get(name, 0) + 1


def _acted(swarm, needle: str) -> dict[int, int]:
    """Per agent, how many of its logged transitions were caused by the event ``needle`` (e.g. 'CmdTakeoff(')."""
    out = {}
    for i in swarm.agents:
        try:
            text = (swarm.out / f"agent{i}.log").read_text(errors="replace")
        except OSError:
            text = ""
        out[i] = sum(1 for line in text.splitlines() if "transition: " in line and needle in line)
    return out


async def _command_until(swarm, ground: GroundCommands, command, want, timeout: float, resend: float = 5.0,
                         needle: str | None = None, **kw) -> tuple[bool, dict, float]:
    """Send ``command`` to every agent until ``want`` holds; every ``resend`` s again, as an operator would, but
    (with ``needle``) only to each agent whose log shows no transition on it yet: a daemon that took off and
    fell back to the ground in a failsafe is not sent up again. Without ``needle`` (LAND) to every agent."""
    t0 = time.time()
    best = {"heard": 0, "modes": {}}
    peak: dict[str, int] = {}
    before = _acted(swarm, needle) if needle else {}
    first = True
    while True:
        if first or not needle:
            await ground.send(command, **kw)
        else:
            now = _acted(swarm, needle)
            for j in (j for j in swarm.agents if now[j] <= before[j]):
                await ground.send(command, target=j, gap=0.0, **kw)
            await asyncio.sleep(0.05)
        first = False
        left = timeout - (time.time() - t0)
        ok, seen, _ = await _poll(swarm, want, max(0.0, min(resend, left)))
        for m, c in seen["peak"].items():
            peak[m] = max(peak.get(m, 0), c)
        if seen["heard"] >= best["heard"]:
            best = seen
        if ok or time.time() - t0 >= timeout:
            return ok, {**(seen if ok else best), "peak": peak}, time.time() - t0


async def fly(swarm, duration: float, stages: dict, settle: float = 1.0) -> dict:
    """Take-off, hover, START, formation for ``duration`` s (the measured window), land. Every stage has a
    timeout; one that times out is recorded in ``stages`` and the flight goes on with the next (commands
    go to every agent), so that a swarm too large to fly is still measured and landed."""
    from companion.ctl import start_epoch

    F = wire.FlightMode
    n = swarm.cfg.n
    slack = 2.0 * n
    # start-up: each daemon imports, runs 'companion check' (about 10 s of one core at N = 32: most of it the
    # spanning-tree windows of Theorem 1 (ii)) and opens its TLS session, all N at once on this machine's cores
    startup = 60.0 + 8.0 * n

    def every(*modes):
        names = {m.name for m in modes}
        return lambda v, c: len(v.states) == n and sum(c.get(m, 0) for m in names) == n

    stages["heard"] = await _poll(swarm, lambda v, c: len(v.states) == n, startup)
    async with GroundCommands(swarm.load(), swarm.connect()) as ground:
        stages["hover"] = await _command_until(swarm, ground, wire.Command.TAKEOFF, every(F.HOVER), 30.0 + slack,
                                               needle="CmdTakeoff(", arg=swarm.cfg.vehicle.takeoff_altitude)
        epoch = start_epoch(swarm.cfg.T, 2.0 + n / 16, time.time())
        stages["formation"] = await _command_until(swarm, ground, wire.Command.START, every(F.FORMATION),
                                                   30.0 + slack, needle="CmdStart(", epoch=epoch)
        await asyncio.sleep(settle)
        pids = {f"agent{i}": p.pid for i, p in swarm.agents.items()}
        pids.update({"router" if k == 0 else f"router{k + 1}": r.pid for k, r in enumerate(swarm.routers)})
        pids["ground"] = os.getpid()  # this process: the ground heartbeat thread and the idle command session
        usage = Usage(pids)
        usage.start()
        await asyncio.sleep(duration)
        window = usage.stop()
        window["rss_mb"] = {k: rss_mb(p) for k, p in pids.items()}
        stages["end_of_window"] = await _poll(swarm, lambda v, c: True, 0.0)
        stages["landed"] = await _command_until(swarm, ground, wire.Command.LAND, every(F.LANDED, F.IDLE),
                                                30.0 + slack)
        window["commands_sent"] = dict(ground.sent)
    return window


# --------------------------------------------------------------- report


def _agg(values) -> dict:
    vals = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    if not vals:
        return {"median": None, "max": None, "n": 0}
    return {"median": statistics.median(vals), "max": max(vals), "n": len(vals)}


def _stamp_of(log: Path, text: str) -> str:
    """The time stamp of the log line that holds ``text`` (ISO, sortable), or '~' when not found."""
    try:
        for line in log.read_text(errors="replace").splitlines():
            if text in line:
                return line.split(" ", 1)[0]
    except OSError:
        pass
    return "~"


def summarise(swarm, window: dict | None, stages: dict, exit_codes: dict, args, elapsed: float) -> dict:
    from sim_harness.swarm import daemon_log_facts, failsafes_of

    n = swarm.cfg.n
    per: dict[int, dict] = {}
    transitions = {}
    for i in sorted(swarm.agents):
        facts = daemon_log_facts(swarm.out / f"agent{i}.log")
        transitions[i] = facts["transitions"]
        ex = facts["exit"] or {}
        ticks, missed = ex.get("ticks"), ex.get("missed_deadlines")
        per[i] = {
            "exit_code": exit_codes.get(i),
            "ticks": ticks,
            "missed_deadlines": missed,
            "missed_percent": (100 * missed / ticks) if ticks and missed is not None else None,
            "jitter_ms": ex.get("jitter_ms"),
            "compute_ms": ex.get("compute_ms"),
            "mocap_to_setpoint_ms": ex.get("mocap_to_setpoint_ms"),
            "state_decodes": ex.get("state_decodes"),
            "state_decodes_per_s": ex.get("state_decodes_per_s"),
            "cpu_percent": None if window is None else window["cpu_percent"].get(f"agent{i}"),
            "rss_mb": None if window is None else window["rss_mb"].get(f"agent{i}"),
        }

    def col(*path):
        out = []
        for r in per.values():
            v = r
            for p in path:
                v = None if v is None else v.get(p)
            out.append(v)
        return out

    aggregate = {
        "jitter_p50_ms": _agg(col("jitter_ms", "p50")), "jitter_p99_ms": _agg(col("jitter_ms", "p99")),
        "jitter_max_ms": _agg(col("jitter_ms", "max")), "compute_p99_ms": _agg(col("compute_ms", "p99")),
        "missed_deadlines": _agg(col("missed_deadlines")), "missed_percent": _agg(col("missed_percent")),
        "cpu_percent": _agg(col("cpu_percent")), "rss_mb": _agg(col("rss_mb")),
        "state_decodes_per_s": _agg(col("state_decodes_per_s")),
    }
    st = {k: {"reached": v[0], "heard": v[1]["heard"], "modes": v[1]["modes"], "peak": v[1].get("peak", {}),
              "seconds": round(v[2], 1)} for k, v in stages.items()}
    in_window = st.get("end_of_window", {}).get("modes", {}).get("FORMATION", 0)
    failsafes = failsafes_of(transitions)
    # from the daemons' own logs: who entered FORMATION at all, and who left it for a failsafe or a PeerHold
    reached = sum(1 for tr in transitions.values() if any("-> FORMATION:" in t for t in tr))
    left_formation = {str(i): next(t for t in tr if t.startswith("FORMATION -> ") and "CmdLand" not in t)
                      for i, tr in transitions.items()
                      if any(t.startswith("FORMATION -> ") and "CmdLand" not in t for t in tr)}
    first_cause = sorted(left_formation.items(), key=lambda kv: _stamp_of(swarm.out / f"agent{kv[0]}.log", kv[1]))
    cfg = swarm.cfg
    return {
        "agents": n, "subscribe": cfg.transport.subscribe, "plant": cfg.vehicle.plant, "duration_s": args.duration,
        "tls": swarm.tls, "blas_threads": args.blas_threads, "formation": {"radius_m": cfg.formation.radius, "rotation_rate": cfg.formation.rotation_rate},
        "max_in_degree": max_in_degree(cfg),
        "heard": max((s["heard"] for s in st.values()), default=0),
        "reached_formation": reached, "in_formation_at_window_end": in_window,
        "flew": reached == n and in_window == n,
        "stages": st,
        "failsafes": {str(k): v for k, v in failsafes.items()},
        "left_formation": left_formation,  # agent -> its first transition out of FORMATION (not the LAND)
        "first_to_leave_formation": first_cause[:3],
        "exit_codes": {str(k): v for k, v in exit_codes.items()},
        "window": None if window is None else {
            "seconds": window["seconds"], "machine_busy_percent": window["machine_busy_percent"],
            "machine_cores": window["machine_cores"], "loadavg_end": window["loadavg"],
            "machine_steal_percent": window.get("machine_steal_percent"),
            "router_cpu_percent": window["cpu_percent"].get("router"),
            "router_rss_mb": window["rss_mb"].get("router"),
            "ground_cpu_percent": window["cpu_percent"].get("ground"),
            "commands_sent": window.get("commands_sent")},
        "aggregate": aggregate,
        "per_daemon": {str(k): v for k, v in per.items()},
        "elapsed_s": elapsed,
    }


def _f(v, fmt=".2f") -> str:
    return "-" if v is None else format(v, fmt)


def print_report(r: dict) -> None:
    w = r["window"] or {}
    print(f"{r['agents']} daemons, subscribe: {r['subscribe']}, {r['plant']} sim vehicle, "
          f"{r['duration_s']:g} s formation window, TLS {'on' if r['tls'] else 'off'}, BLAS threads "
          f"{r['blas_threads']}, polygon r = "
          f"{r['formation']['radius_m']:g} m at {r['formation']['rotation_rate']:g} rad/s")
    print(f"ground heard {r['heard']}/{r['agents']}; reached FORMATION {r['reached_formation']}/{r['agents']}, "
          f"in FORMATION at the window's end {r['in_formation_at_window_end']}/{r['agents']} -> "
          f"{'FLEW' if r['flew'] else 'DID NOT FLY'}")
    for name, s in r["stages"].items():
        print(f"  {name:>13}: {'ok' if s['reached'] else 'TIMEOUT':>7} after {s['seconds']:5.1f} s, heard {s['heard']}, "
              f"modes {s['modes']}, most seen at once {s['peak']}")
    if r["failsafes"]:
        print(f"  failsafes (HOLD, FAILSAFE_LAND, STANDDOWN) in {len(r['failsafes'])} agents")
    if r["left_formation"]:
        print(f"  {len(r['left_formation'])} agents left FORMATION before the LAND; the first: "
              + "; ".join(f"agent {i}: {t[:120]}" for i, t in r["first_to_leave_formation"]))
    print(f"{'agent':>5} {'jitter p50/p99/max ms':>24} {'missed':>12} {'compute p99':>11} {'CPU %':>6} "
          f"{'RSS MB':>7} {'decodes/s':>9} exit")
    for i, d in r["per_daemon"].items():
        j = d["jitter_ms"] or {}
        miss = "-" if d["missed_deadlines"] is None else f"{d['missed_deadlines']} ({_f(d['missed_percent'], '.1f')}%)"
        print(f"{i:>5} {_f(j.get('p50'), '.3f'):>8}/{_f(j.get('p99'), '.3f')}/{_f(j.get('max'), '.1f')} {miss:>12} "
              f"{_f((d['compute_ms'] or {}).get('p99'), '.3f'):>11} {_f(d['cpu_percent']):>6} {_f(d['rss_mb'], '.1f'):>7} "
              f"{_f(d['state_decodes_per_s'], '.0f'):>9} {d['exit_code']}")
    a = r["aggregate"]
    for stat in ("median", "max"):
        print(f"{stat:>5} {_f(a['jitter_p50_ms'][stat], '.3f'):>8}/{_f(a['jitter_p99_ms'][stat], '.3f')}/"
              f"{_f(a['jitter_max_ms'][stat], '.1f')} {_f(a['missed_deadlines'][stat], '.0f'):>5} "
              f"({_f(a['missed_percent'][stat], '.1f')}%) {_f(a['compute_p99_ms'][stat], '.3f'):>11} "
              f"{_f(a['cpu_percent'][stat]):>6} {_f(a['rss_mb'][stat], '.1f'):>7} "
              f"{_f(a['state_decodes_per_s'][stat], '.0f'):>9}")
    print(f"router CPU {_f(w.get('router_cpu_percent'))} % of one core, RSS {_f(w.get('router_rss_mb'), '.1f')} MB; "
          f"ground (this process) {_f(w.get('ground_cpu_percent'))} %; machine {_f(w.get('machine_busy_percent'), '.0f')} % "
          f"busy ({_f(w.get('machine_steal_percent'), '.0f')} % stolen by the hypervisor) of {w.get('machine_cores')} cores, load {w.get('loadavg_end')}; {r['elapsed_s']:.0f} s in all; "
          f"commands sent {w.get('commands_sent')}")


def _load_guard():
    """benchmarks/orphan_guard.py (this file may be imported by path, without benchmarks/ on sys.path)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("orphan_guard", Path(__file__).resolve().parent / "orphan_guard.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def run(args) -> dict:
    from sim_harness.swarm import Swarm

    cfg = build_config(args.agents, subscribe=args.subscribe, plant=args.plant, duration=args.duration)
    passed, reasons = check_config(cfg)
    if not passed:
        raise SystemExit("bench_swarm: the config fails 'companion check' (the daemons would refuse it): "
                         + "; ".join(reasons))
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix=f"bench-swarm{args.agents}-"))
    env = {} if args.blas_threads == "default" else {k: "1" for k in BLAS_ENV}
    swarm = Swarm(cfg, out, env=env)
    stages: dict = {}
    window = None
    t0 = time.time()
    codes: dict = {}
    guard = None
    try:
        swarm.start()
        guard = _load_guard().start_guard([p.pid for p in list(swarm.agents.values()) + swarm.routers])
        try:
            window = asyncio.run(fly(swarm, args.duration, stages))
        except Exception as exc:  # noqa: BLE001 - report what was measured, end every process
            print(f"bench_swarm: the flight stopped: {type(exc).__name__}: {exc}", file=sys.stderr)
        swarm.signal_all(signal.SIGTERM)
        codes = swarm.wait_exit(30.0 + args.agents)
    finally:
        swarm.close()
        if guard is not None:
            guard.stop()
    left = [p.pid for p in list(swarm.agents.values()) + swarm.routers if p.poll() is None]
    if left:
        print(f"bench_swarm: processes still running after close: {left}", file=sys.stderr)
    result = summarise(swarm, window, stages, codes, args, time.time() - t0)
    result["out"] = str(out)
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", type=int, default=4)
    ap.add_argument("--duration", type=float, default=20.0, help="s of formation measured")
    ap.add_argument("--subscribe", choices=["all", "neighbours"], default="all")
    ap.add_argument("--plant", choices=["ideal", "realistic"], default="ideal")
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--blas-threads", choices=["1", "default"], default="1",
                    help="the daemons' numpy BLAS threads: 1 (default: OPENBLAS/OMP/MKL_NUM_THREADS=1, as one "
                         "daemon per drone computer has the cores to itself) or numpy's default (one per core)")
    ap.add_argument("--out", metavar="DIR", help="the harness's directory (logs, records); default: a temp dir")
    args = ap.parse_args(argv)
    if args.agents < 2:
        ap.error("--agents must be at least 2")
    try:
        r = run(args)
    except (RuntimeError, TimeoutError, OSError) as exc:  # the harness could not start (every process ended)
        print(f"bench_swarm: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    print_report(r)
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=2))
    return 0


def _exit_on_signal(signum, _frame):
    raise SystemExit(128 + signum)  # unwinds through run()'s finally: Swarm.close() ends every process


if __name__ == "__main__":
    for _sig in (signal.SIGTERM, signal.SIGINT):  # SIGINT too: a shell's background job ignores it otherwise
        signal.signal(_sig, _exit_on_signal)
    sys.exit(main())
