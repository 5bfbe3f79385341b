"""The mocap bridge as a real process: 10 bodies at 100 Hz from libmotioncapture's mock backend.

    python benchmarks/bench_mocap_bridge.py [--bodies 10] [--hz 100] [--duration 20]

Starts ``companion mocap-bridge`` (zenoh peer on loopback) with a mock system
of ``--bodies`` rigid bodies at ``--hz`` frames/s, listens to every MOCAP key
from this process and reports, after a 2 s warm-up:

* capture-to-publish latency p50 / p99 (from the frame's capture, right after
  libmotioncapture's waitForNextFrame returns, to the end of the zenoh put),
  as the bridge measures it (``--stats``);
* capture-to-receive p50 / p99 here (meas_time to this process's zenoh callback);
* the frame rate and the poses delivered;
* CPU of one core used by the bridge process (from /proc), over the window.

Targets: capture-to-publish p99 < 1 ms, < 5 % of one core.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from bench_daemon import cpu_seconds

from companion import wire
from companion.config import TransportConfig
from companion.transport.zenoh_transport import ZenohTransport

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_config(path: Path, bodies: int, hz: int, port: int) -> None:
    rbs = ";".join(f"b{i}({i * 0.5:.1f},{-i * 0.25:.2f},1.0,1,0,0,0)" for i in range(1, bodies + 1))
    data = {
        "swarm": "bench", "T": 0.05, "gains": {"k11": 0.0, "k12": -1.0, "k21": 0.2, "k22": 0.4},
        "agents": [{"id": i, "mocap": {"rigid_body": f"b{i}"}} for i in range(1, bodies + 1)],
        "formation": {"type": "circle", "radius": 1.0, "omega": 0.5},
        "topology": {"graphs": {"G": {"kind": "directed_ring"}}, "graph": "G"},
        "delays": {"tau_max": 2},
        "transport": {"mode": "peer", "listen": [f"tcp/127.0.0.1:{port}"]},
        "mocap": {"driver": "zenoh", "frame": "enu",
                  "bridge": {"type": "mock", "options": {"rigid_bodies": rbs, "frequency": hz}}},
        "logging": {"level": "warning", "record": False},
    }
    path.write_text(yaml.safe_dump(data, sort_keys=False))


async def measure(port: int, pid: int, warmup: float, duration: float) -> dict:
    lat: list[float] = []
    count = {"n": 0}
    window = {"on": False}

    def on_mocap(key: str, payload: bytes, t: float) -> None:
        if not window["on"]:
            return
        m = wire.decode(wire.Kind.MOCAP, payload)
        lat.append(t - m.meas_time)
        count["n"] += 1

    tr = ZenohTransport(TransportConfig(mode="peer", connect=[f"tcp/127.0.0.1:{port}"]))
    async with tr:
        tr.subscribe("bench/mocap/*", on_mocap)
        await asyncio.sleep(warmup)
        window["on"] = True
        c0, t0 = cpu_seconds(pid), time.time()
        await asyncio.sleep(duration)
        c1, t1 = cpu_seconds(pid), time.time()
        window["on"] = False
    a = np.array(lat) * 1e3
    return {"received": count["n"], "rate": count["n"] / (t1 - t0), "cpu_percent": 100 * (c1 - c0) / (t1 - t0),
            "recv_p50_ms": float(np.percentile(a, 50)) if len(a) else None,
            "recv_p99_ms": float(np.percentile(a, 99)) if len(a) else None}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bodies", type=int, default=10)
    ap.add_argument("--hz", type=int, default=100)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--warmup", type=float, default=2.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        cfg, stats = Path(tmp) / "bench.yaml", Path(tmp) / "stats.json"
        make_config(cfg, args.bodies, args.hz, port)
        proc = subprocess.Popen([sys.executable, "-m", "companion.cli", "mocap-bridge", "--config", str(cfg),
                                 "--stats", str(stats)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
        try:
            time.sleep(1.0)
            r = asyncio.run(measure(port, proc.pid, args.warmup, args.duration))
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.communicate(timeout=15)
        s = json.loads(stats.read_text())
    frames_per_s = s["frames"] / s["duration_s"]
    print(f"{args.bodies} bodies, mock at {args.hz} Hz ({frames_per_s:.1f} frames/s measured), "
          f"{args.duration:g} s window, exit {proc.returncode}")
    print(f"  capture-to-publish (bridge): p50 {s['latency_ms']['p50']:.3f} ms, p99 {s['latency_ms']['p99']:.3f} ms "
          f"over {s['latency_ms']['n']} poses (target p99 < 1 ms)")
    print(f"  capture-to-receive (here):   p50 {r['recv_p50_ms']:.3f} ms, p99 {r['recv_p99_ms']:.3f} ms; "
          f"{r['received']} poses, {r['rate']:.0f}/s")
    print(f"  CPU of one core: {r['cpu_percent']:.2f} % (target < 5 %)")
    lost = sum(b["lost"] for b in s["bodies"])
    print(f"  lost poses (expected - received, all bodies): {lost}")
    print(json.dumps({"bridge": s["latency_ms"], "here": r, "frames_per_s": frames_per_s}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
