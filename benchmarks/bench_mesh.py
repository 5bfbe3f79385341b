"""STATE traffic of a 100-agent swarm over a mesh of zenoh routers: latency, loss and router load.

    python benchmarks/bench_mesh.py [--agents 100] [--routers 3] [--duration 20] [--processes 4]
                                    [--in-degree 3] [--sessions agent|worker] [--decode after|live]
                                    [--callback indirect|direct] [--congestion drop|block] [--express]
                                    [--stagger] [--switch-interval S] [--router-config FILE] [--json FILE]

No daemons and no vehicles: only the swarm's STATE traffic, as the daemons publish it with
``transport.subscribe: neighbours``. Starts R routers (``python -m companion.transport.router``, plain tcp
on loopback, no TLS; router k listens on its own port and connects to every router before it, so R = 3 is
a full mesh), then P worker processes. Agent a belongs to worker (a - 1) mod P and, in client mode, to
router (a - 1) mod R. Each agent publishes a wire.State on companion.keys.state(prefix, a) at 1/T = 20 Hz
(every agent on the same tick boundaries, as daemons started with one epoch do; batched, not express, with
congestion control DROP, as companion's transport publishes STATE) with send_time = time.time() just before encoding, and
subscribes to the STATE keys of its in-neighbours on a ring: a - 1, a + 1 (and a - 2 with in-degree 3).
With R >= 2 the ring's neighbours sit on other routers, so the traffic crosses the mesh.

``--sessions agent`` (default): one zenoh client session per agent (what a swarm is: each drone its own
session), the P workers holding 100 / P sessions each. ``--sessions worker``: one session per worker
process, its client link to router (w mod R); messages between two agents of the same worker then never
leave the process, so agents are spread over the workers round-robin and the report counts such edges.

Receivers stamp time.time() in zenoh's callback thread as the sample arrives (as ZenohTransport does) and
keep the payload; after the run each is decoded and validated (wire.decode), and recv_time - send_time
(one clock: one machine) and the sequence numbers per (receiver, sender) are kept (``--decode live``:
decoded in the callback, as a daemon's handler does; on a small machine the GIL then costs latency).
Loss = 1 - distinct samples received / samples the in-neighbours published. Reports one-way latency p50 / p99 / p99.9 / max (all edges, and the cross-router ones), loss,
messages per second published and delivered, and each router's and worker's CPU % of one core.
Targets (the issue): p99 < 10 ms, loss < 0.1 %.

The defaults are what companion does; the other flags find where the cost is: ``--congestion block`` and
``--express`` (the publishers': how companion published STATE before), ``--router-config`` (e.g. larger ``transport/link/tx/queue`` sizes or
``congestion_control/drop/wait_before_drop`` on the routers), ``--stagger`` (the STATEs spread over the tick
instead of a burst of N on its instant), ``--callback direct`` and ``--switch-interval`` (the workers' own
Python costs, which a swarm of separate computers does not have).

Every subscriber is undeclared and every session closed before a worker exits (a live callback subscriber
hangs the interpreter at exit); the routers and workers get SIGTERM should the benchmark itself be killed
(PR_SET_PDEATHSIG), and SIGTERM / SIGINT to the benchmark end them all through its ``finally``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from sim_harness.swarm import cpu_seconds, free_port, wait_port

HERE = Path(__file__).resolve()
PREFIX = "meshbench"


# ------------------------------------------------------------- helpers






def machine_ticks() -> tuple[int, int, int]:
    """(busy, total, steal) jiffies of every CPU, from /proc/stat (steal: a hypervisor's other guests)."""
    v = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]][:8]
    idle = v[3] + (v[4] if len(v) > 4 else 0)
    return sum(v) - idle, sum(v), (v[7] if len(v) > 7 else 0)


def in_neighbours(n: int, in_degree: int = 3) -> dict[int, list[int]]:
    """Agent a hears a - 1 and a + 1, and with in-degree 3 also a - 2 (ring, 1-based, no self loops)."""
    offsets = (-1, 1, -2)[:in_degree]
    out = {}
    for a in range(1, n + 1):
        js = []
        for off in offsets:
            j = (a - 1 + off) % n + 1
            if j != a and j not in js:
                js.append(j)
        out[a] = js
    return out


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM when the benchmark dies (prctl PR_SET_PDEATHSIG), so that a
    SIGKILLed benchmark leaves no router or worker behind."""
    import ctypes

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)
    except OSError:  # noqa: S110 - not glibc: the finally blocks still end everything
        pass


def _stop(p: subprocess.Popen, timeout: float = 10.0) -> None:
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


# --------------------------------------------------------------- worker


def worker_main() -> int:
    """One worker process: reads its spec (one JSON line) on stdin, prints 'ready', waits for 'go T0',
    publishes and listens, writes its result file, prints 'done'."""
    import zenoh

    from companion import keys, wire
    from companion.config import TransportConfig
    from companion.transport.zenoh_transport import build_config

    spec = json.loads(sys.stdin.readline())
    if spec.get("switch_interval"):
        sys.setswitchinterval(spec["switch_interval"])  # how soon a callback thread waiting for the GIL gets it
    T, ticks = spec["T"], spec["ticks"]
    agents: list[int] = spec["agents"]
    router_of = {int(k): v for k, v in spec["router_of"].items()}
    endpoints: list[str] = spec["endpoints"]
    hears = {int(k): v for k, v in spec["in"].items()}
    prefix = spec["prefix"]
    stagger, n_all = spec["stagger"], len(router_of)

    def open_session(router: int):
        tc = TransportConfig(mode="client", connect=[endpoints[router]], listen=[])
        return zenoh.open(build_config(tc))

    lock = threading.Lock()
    lat: dict[bool, list[float]] = {True: [], False: []}  # cross-router? -> ms
    seqs: dict[tuple[int, int], set] = {(a, j): set() for a in agents for j in hears[a]}
    dup = [0]
    bad = [0]

    def record(a: int, t: float, data: bytes) -> None:
        try:
            msg = wire.decode(wire.Kind.STATE, data)
        except Exception:  # noqa: BLE001 - count, never raise into zenoh
            bad[0] += 1
            return
        j = msg.sender
        if j not in hears_set[a]:
            bad[0] += 1
            return
        with lock:
            s = seqs[(a, j)]
            if msg.seq in s:
                dup[0] += 1
                return
            s.add(msg.seq)
            lat[router_of[a] != router_of[j]].append((t - msg.send_time) * 1e3)

    hears_set = {a: set(hears[a]) for a in agents}
    raw: list = []  # decode after: (agent, receive time, payload) as they arrive

    def on_sample_for(a: int):
        if spec["decode"] == "after":  # the callback only stamps and keeps: the least time holding the GIL
            def on_sample(sample) -> None:  # zenoh callback thread
                raw.append((a, time.time(), sample.payload.to_bytes()))
        else:  # decode and validate in the callback, as a daemon's handler does
            def on_sample(sample) -> None:
                record(a, time.time(), sample.payload.to_bytes())
        return on_sample

    sessions: dict[int, object] = {}  # agent (or 0: the worker's one session) -> zenoh.Session
    subs, pubs = [], {}
    try:
        if spec["sessions"] == "worker":
            s = open_session(spec["worker_router"])
            sessions = {a: s for a in agents}
        else:
            sessions = {a: open_session(router_of[a]) for a in agents}
        for a in agents:
            for j in hears[a]:
                cb = on_sample_for(a)
                if spec["callback"] == "direct":  # in zenoh's network thread (zenoh-python's default: its own thread)
                    cb = zenoh.handlers.Callback(cb, indirect=False)
                subs.append(sessions[a].declare_subscriber(keys.state(prefix, j), cb))
            cc = zenoh.CongestionControl.DROP if spec["congestion"] == "drop" else zenoh.CongestionControl.BLOCK
            pubs[a] = sessions[a].declare_publisher(keys.state(prefix, a), congestion_control=cc,
                                                    express=spec["express"])
        print("ready", flush=True)
        line = sys.stdin.readline().split()
        if not line or line[0] != "go":
            return 2
        t_start = float(line[1])
        cpu0, tw0 = cpu_seconds(os.getpid()), time.time()
        published = {a: 0 for a in agents}
        errors = 0
        late = []  # ms the worker woke after each tick instant
        for k in range(ticks):
            t_k = t_start + k * T
            d = t_k - time.time()
            if d > 0:
                time.sleep(d)
            late.append((time.time() - t_k) * 1e3)
            for a in agents:
                if stagger:  # agent a publishes (a - 1) / n of a tick after the tick instant
                    d = t_k + (a - 1) / n_all * T - time.time()
                    if d > 0:
                        time.sleep(d)
                ang = 0.1 * a + 0.025 * k
                now = time.time()
                try:
                    data = wire.State(sender=a, seq=k + 1, send_time=now, k=k, meas_time=now, dim=2,
                                      position=(np.cos(ang), np.sin(ang), 0.0), velocity=(0.0, 0.0, 0.0),
                                      mode=wire.FlightMode.FORMATION).encode()
                    pubs[a].put(data)
                    published[a] += 1
                except Exception:  # noqa: BLE001
                    errors += 1
        cpu1, tw1 = cpu_seconds(os.getpid()), time.time()
        time.sleep(spec["drain"])
        for e in subs:
            e.undeclare()
        subs.clear()
        for a, t, data in raw:
            record(a, t, data)
    finally:
        for e in subs + list(pubs.values()):  # a live callback subscriber hangs the interpreter at exit
            try:
                e.undeclare()
            except Exception:  # noqa: BLE001, S110 - best effort, keep closing
                pass
        for s in {id(s): s for s in sessions.values()}.values():
            try:
                s.close()
            except Exception:  # noqa: BLE001, S110
                pass
    with lock:
        np.save(spec["out"] + ".cross.npy", np.asarray(lat[True], dtype=np.float64))
        np.save(spec["out"] + ".same.npy", np.asarray(lat[False], dtype=np.float64))
        result = {"worker": spec["worker"], "published": published, "publish_errors": errors,
                  "received": {f"{a}<-{j}": len(s) for (a, j), s in seqs.items()},
                  "first_seq": {f"{a}<-{j}": (min(s) if s else None) for (a, j), s in seqs.items()},
                  "duplicates": dup[0],
                  "rejected": bad[0], "cpu_percent": (None if cpu0 is None or cpu1 is None
                                                      else 100 * (cpu1 - cpu0) / (tw1 - tw0)),
                  "tick_late_ms": {"p50": float(np.percentile(late, 50)), "p99": float(np.percentile(late, 99)),
                                   "max": float(max(late))} if late else None}
    Path(spec["out"] + ".json").write_text(json.dumps(result))
    print("done", flush=True)
    return 0


# --------------------------------------------------------------- parent


def _pct(a: np.ndarray) -> dict:
    if a.size == 0:
        return {"n": 0, "p50": None, "p99": None, "p999": None, "max": None}
    return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "p999": float(np.percentile(a, 99.9)), "max": float(a.max())}


def run_mesh(agents: int = 100, routers: int = 3, duration: float = 20.0, processes: int = 4, *,
             in_degree: int = 3, sessions: str = "agent", decode: str = "after",
             callback: str = "indirect", congestion: str = "drop", express: bool = False,
             switch_interval: float | None = None, stagger: bool = False, router_config: str | None = None,
             T: float = 0.05, settle: float = 2.0, drain: float = 1.0,
             python: str = sys.executable, workdir: Path | None = None, log=print) -> dict:
    """Start the routers and workers, run ``duration`` s of traffic, end every process; the result dict."""
    n, R, P = agents, max(1, routers), max(1, min(processes, agents))
    workdir = Path(workdir or tempfile.mkdtemp(prefix="bench-mesh-"))
    workdir.mkdir(parents=True, exist_ok=True)
    ports = [free_port() for _ in range(R)]
    endpoints = [f"tcp/127.0.0.1:{p}" for p in ports]
    hears = in_neighbours(n, in_degree)
    router_of = {a: (a - 1) % R for a in range(1, n + 1)}
    worker_of = {a: (a - 1) % P for a in range(1, n + 1)}
    ticks = round(duration / T)
    procs_r: list[subprocess.Popen] = []
    procs_w: list[subprocess.Popen] = []
    logs = []
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    t_begin = time.time()
    try:
        for k in range(R):
            args = [python, "-m", "companion.transport.router", "--listen", endpoints[k]]
            if router_config:
                args += ["--zenoh-config", str(router_config)]
            for other in endpoints[:k]:
                args += ["--connect", other]
            f = open(workdir / f"router{k + 1}.log", "w")
            logs.append(f)
            procs_r.append(subprocess.Popen(args, stdout=f, stderr=subprocess.STDOUT, env=env,
                                            preexec_fn=_die_with_parent))
            wait_port(ports[k], 15.0)
        for w in range(P):
            mine = [a for a in range(1, n + 1) if worker_of[a] == w]
            spec = {"worker": w, "agents": mine, "in": {a: hears[a] for a in mine}, "router_of": router_of,
                    "endpoints": endpoints, "worker_router": w % R, "sessions": sessions, "prefix": PREFIX,
                    "T": T, "ticks": ticks, "drain": drain, "decode": decode, "callback": callback,
                    "congestion": congestion, "express": express, "switch_interval": switch_interval,
                    "stagger": stagger, "out": str(workdir / f"worker{w}")}
            f = open(workdir / f"worker{w}.log", "w")
            logs.append(f)
            p = subprocess.Popen([python, str(HERE), "--worker"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                 stderr=f, text=True, env=env, cwd=str(HERE.parents[1]), preexec_fn=_die_with_parent)
            p.stdin.write(json.dumps(spec) + "\n")
            p.stdin.flush()
            procs_w.append(p)
        ready_by = time.time() + 30.0 + n / 5
        for w, p in enumerate(procs_w):
            line = _readline(p, ready_by)
            if line != "ready":
                raise RuntimeError(f"worker {w} did not get ready (said {line!r}; see {workdir}/worker{w}.log)")
        time.sleep(settle)  # the subscriptions' declarations cross the mesh
        t_start = time.time() + 0.5
        for p in procs_w:
            p.stdin.write(f"go {t_start!r}\n")
            p.stdin.flush()
        time.sleep(max(0.0, t_start - time.time()))
        c0 = [cpu_seconds(p.pid) for p in procs_r]
        m0, tw0 = machine_ticks(), time.time()
        time.sleep(duration)
        c1 = [cpu_seconds(p.pid) for p in procs_r]
        m1, tw1 = machine_ticks(), time.time()
        load = os.getloadavg()
        done_by = time.time() + drain + 30.0 + n / 5
        for w, p in enumerate(procs_w):
            line = _readline(p, done_by)
            if line != "done":
                raise RuntimeError(f"worker {w} did not finish (said {line!r}; see {workdir}/worker{w}.log)")
        for p in procs_w:
            p.wait(max(1.0, done_by - time.time()))
    finally:
        for p in procs_w:
            _stop(p)
            if p.stdin:
                try:
                    p.stdin.close()
                except OSError:
                    pass
            if p.stdout:
                p.stdout.close()
        for p in procs_r:
            _stop(p)
        for f in logs:
            f.close()
    results = [json.loads((workdir / f"worker{w}.json").read_text()) for w in range(P)]
    cross = np.concatenate([np.load(workdir / f"worker{w}.cross.npy") for w in range(P)])
    same = np.concatenate([np.load(workdir / f"worker{w}.same.npy") for w in range(P)])
    published = {int(a): c for r in results for a, c in r["published"].items()}
    received = {k: c for r in results for k, c in r["received"].items()}
    expected = {f"{a}<-{j}": published[j] for a in hears for j in hears[a]}
    n_exp, n_got = sum(expected.values()), sum(min(received.get(k, 0), e) for k, e in expected.items())
    worst = sorted(((1 - received.get(k, 0) / e if e else 0.0), k) for k, e in expected.items())[-3:][::-1]
    dt = tw1 - tw0
    edges = sum(len(v) for v in hears.values())
    local = sum(1 for a in hears for j in hears[a] if sessions == "worker" and worker_of[a] == worker_of[j])
    return {
        "agents": n, "routers": R, "processes": P, "sessions": sessions, "in_degree": in_degree, "edges": edges,
        "edges_cross_router": sum(1 for a in hears for j in hears[a] if router_of[a] != router_of[j]),
        "edges_in_process": local, "decode": decode, "callback": callback,
        "congestion": congestion, "express": express, "switch_interval_s": switch_interval or sys.getswitchinterval(),
        "stagger": stagger, "router_config": router_config, "duration_s": duration, "rate_hz": 1 / T, "transport": "tcp on loopback, no TLS",
        "latency_ms": _pct(np.concatenate([cross, same])), "latency_cross_router_ms": _pct(cross),
        "latency_same_router_ms": _pct(same),
        "expected": n_exp, "received": n_got, "loss_percent": 100 * (1 - n_got / n_exp) if n_exp else None,
        "worst_edges": [{"edge": k, "loss_percent": 100 * x} for x, k in worst],
        "pairs_silent": sum(1 for k, e in expected.items() if e and received.get(k, 0) == 0),
        "duplicates": sum(r["duplicates"] for r in results), "rejected": sum(r["rejected"] for r in results),
        "publish_errors": sum(r["publish_errors"] for r in results),
        "published_per_s": sum(published.values()) / duration, "delivered_per_s": n_got / duration,
        "router_cpu_percent": [None if a is None or b is None else 100 * (b - a) / dt for a, b in zip(c0, c1)],
        "worker_cpu_percent": [r["cpu_percent"] for r in results],
        "worker_tick_late_ms": [r["tick_late_ms"] for r in results],
        "machine_busy_percent": 100 * (m1[0] - m0[0]) / max(1, m1[1] - m0[1]), "machine_cores": os.cpu_count(),
        "machine_steal_percent": 100 * (m1[2] - m0[2]) / max(1, m1[1] - m0[1]),
        "loadavg": list(load), "pids": [p.pid for p in procs_r + procs_w],
        "left_running": [p.pid for p in procs_r + procs_w if p.poll() is None],
        "elapsed_s": time.time() - t_begin, "workdir": str(workdir),
    }


def _readline(p: subprocess.Popen, deadline: float) -> str:
    """A line of the worker's stdout before ``deadline`` ('' at EOF or on time-out)."""
    out: list[str] = []
    t = threading.Thread(target=lambda: out.append(p.stdout.readline()), daemon=True)
    t.start()
    t.join(max(0.0, deadline - time.time()))
    return out[0].strip() if out else ""


def _f(v, fmt=".2f") -> str:
    return "-" if v is None else format(v, fmt)


def print_report(r: dict) -> None:
    print(f"{r['agents']} agents in {r['processes']} worker processes ({r['sessions']} sessions), {r['routers']} "
          f"router(s), {r['transport']}, in-degree {r['in_degree']} ring ({r['edges']} edges, "
          f"{r['edges_cross_router']} across routers, {r['edges_in_process']} inside a process), "
          f"{r['rate_hz']:g} Hz, {r['duration_s']:g} s, decoded {r['decode']}, {r['callback']} callbacks, congestion "
          f"{r['congestion']}, express {'on' if r['express'] else 'off'}, GIL switch interval "
          f"{r['switch_interval_s'] * 1e3:g} ms{', staggered' if r['stagger'] else ', on the tick instant'}")
    for name, key in (("all edges", "latency_ms"), ("cross-router", "latency_cross_router_ms"),
                      ("same router", "latency_same_router_ms")):
        lat = r[key]
        print(f"  latency {name:>12}: p50 {_f(lat['p50'], '.3f')} ms, p99 {_f(lat['p99'], '.3f')} ms, "
              f"p99.9 {_f(lat['p999'], '.2f')} ms, max {_f(lat['max'], '.1f')} ms ({lat['n']} samples)")
    print(f"  loss {_f(r['loss_percent'], '.4f')} % ({r['expected'] - r['received']} of {r['expected']}; "
          f"{r['pairs_silent']} edges heard nothing; duplicates {r['duplicates']}, rejected {r['rejected']}, "
          f"publish errors {r['publish_errors']})")
    print(f"  {r['published_per_s']:.0f} STATE/s published, {r['delivered_per_s']:.0f} delivered/s")
    print(f"  router CPU % of one core: {', '.join(_f(c, '.1f') for c in r['router_cpu_percent'])}; workers: "
          f"{', '.join(_f(c, '.1f') for c in r['worker_cpu_percent'])}; worker tick lateness p99 "
          f"{', '.join(_f((t or {}).get('p99'), '.1f') for t in r['worker_tick_late_ms'])} ms")
    print(f"  machine {r['machine_busy_percent']:.0f} % busy ({r['machine_steal_percent']:.0f} % stolen by the "
          f"hypervisor) of {r['machine_cores']} cores, load "
          f"{', '.join(f'{x:.2f}' for x in r['loadavg'])}; targets p99 < 10 ms: "
          f"{'met' if (r['latency_ms']['p99'] or 1e9) < 10 else 'NOT met'}, loss < 0.1 %: "
          f"{'met' if r['loss_percent'] is not None and r['loss_percent'] < 0.1 else 'NOT met'}")


def main(argv=None) -> int:
    if argv is None and sys.argv[1:2] == ["--worker"]:
        return worker_main()
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", type=int, default=100)
    ap.add_argument("--routers", type=int, default=3)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--processes", type=int, default=4)
    ap.add_argument("--in-degree", type=int, choices=[2, 3], default=3)
    ap.add_argument("--sessions", choices=["agent", "worker"], default="agent")
    ap.add_argument("--decode", choices=["after", "live"], default="after",
                    help="after: the callback stamps the time and keeps the payload, decoded after the run; live: "
                         "decoded and validated in zenoh's callback, as a daemon does")
    ap.add_argument("--callback", choices=["indirect", "direct"], default="indirect",
                    help="indirect: zenoh-python's default, each subscriber's callback in a Python thread of its own "
                         "(as companion's transport subscribes); direct: in zenoh's network thread")
    ap.add_argument("--congestion", choices=["drop", "block"], default="drop",
                    help="the publishers' congestion control (drop: companion's)")
    ap.add_argument("--express", action="store_true",
                    help="publish the STATEs express, each alone (companion batches them)")
    ap.add_argument("--switch-interval", type=float, metavar="S",
                    help="the workers' sys.setswitchinterval (Python's default 0.005 s: a zenoh callback thread may "
                         "wait that long for the GIL while the worker publishes)")
    ap.add_argument("--stagger", action="store_true",
                    help="spread the agents' STATEs over the tick (agent a at (a - 1) / N of it) instead of every "
                         "agent on the tick instant, as daemons started with one epoch publish")
    ap.add_argument("--router-config", metavar="FILE",
                    help="a zenoh config (JSON5) for the routers, e.g. larger transport/link/tx/queue sizes")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    if args.agents < 3:
        ap.error("--agents must be at least 3")
    r = run_mesh(args.agents, args.routers, args.duration, args.processes, in_degree=args.in_degree,
                 sessions=args.sessions, decode=args.decode,
                 callback=args.callback, congestion=args.congestion, express=args.express,
                 switch_interval=args.switch_interval, stagger=args.stagger,
                 router_config=args.router_config)
    print_report(r)
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=2))
    return 0 if not r["left_running"] else 1


def _exit_on_signal(signum, _frame):
    raise SystemExit(128 + signum)  # unwinds through the finally blocks: sessions closed, processes ended


if __name__ == "__main__":
    for _sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(_sig, _exit_on_signal)
    sys.exit(main())
