"""Setpoints through the real MAVSDK library to the PX4 stand-in: latency and sustainable rate.

    python benchmarks/bench_setpoints.py [--seconds 8]

The MAVSDK vehicle driver connects to a PX4 stand-in (in this process, on
loopback UDP), takes off, enters OFFBOARD, then streams velocity +
acceleration setpoints at 20, 50, 100 and 200 Hz. Each setpoint carries a
unique value, so the stand-in's first receipt of it gives the latency from
the control tick's `set_setpoint` call (p50, p99). Reported per rate: the
rate achieved, the share of distinct setpoints that arrived, and the CPU of
this process *without* the stand-in's own threads (from /proc), in % of
one core. Target: 50 Hz at < 5 % of one core.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import threading
import time
from pathlib import Path

import numpy as np

from companion.config import VehicleConfig
from companion.vehicle.mavsdk_driver import MavsdkVehicle
from sim_harness.px4_standin import PX4StandIn

HZ = os.sysconf("SC_CLK_TCK")


def free_instance(first=180) -> int:
    for i in range(first, 254):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("0.0.0.0", 14540 + i))
                return i
            except OSError:
                continue
    raise RuntimeError("no free port")


def thread_cpu(tid: int) -> float:
    try:
        f = Path(f"/proc/self/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
    except FileNotFoundError:
        return 0.0
    return (int(f[11]) + int(f[12])) / HZ


def process_cpu() -> float:
    t = os.times()
    return t.user + t.system


def standin_cpu(prefix: str) -> float:
    return sum(thread_cpu(t.native_id) for t in threading.enumerate() if t.name.startswith(prefix))


async def stream(v, rate: float, seconds: float, base: float) -> dict[float, float]:
    """Send unique setpoints at ``rate``; returns value -> send time (monotonic)."""
    sent = {}
    period = 1.0 / rate
    t_next = time.monotonic()
    n = int(rate * seconds)
    for i in range(n):
        t_next += period
        value = base + i * 1e-4
        sent[round(value, 6)] = time.monotonic()
        v.set_setpoint(np.array([value, 0.0, 0.0]), np.zeros(3), 0.0)  # ENU x -> NED y
        delay = t_next - time.monotonic()
        if delay > 0.002:
            await asyncio.sleep(delay - 0.002)
        while time.monotonic() < t_next:
            time.sleep(0.0002)
    return sent


async def main(seconds: float) -> list[dict]:
    inst = free_instance()
    px4 = PX4StandIn(inst, plant="ideal", local_port=0, params={"COM_DISARM_LAND": 0.5}).start()
    prefix = f"px4-standin-{inst}"
    v = MavsdkVehicle(VehicleConfig(driver="mavsdk", connection=f"udpin://0.0.0.0:{14540 + inst}"), 1)
    rows = []
    try:
        await v.connect(15)
        await v.arm()
        await v.takeoff(1.0)
        end = time.time() + 15
        while not (v.state().in_air and v.state().mode.value == "hold") and time.time() < end:
            await asyncio.sleep(0.1)
        for _ in range(30):
            v.set_setpoint(np.zeros(3), np.zeros(3), 0.0)
            await asyncio.sleep(0.05)
        await v.start_offboard()
        for k, rate in enumerate((20, 50, 100, 200)):
            base = 0.01 + k  # distinct values per rate
            t0 = time.monotonic()
            c0, s0, w0 = process_cpu(), standin_cpu(prefix), time.time()
            sent = await stream(v, rate, seconds, base)
            c1, s1, w1 = process_cpu(), standin_cpu(prefix), time.time()
            await asyncio.sleep(0.3)
            first = {}
            for sp in px4.setpoints_since(t0):
                key = round(sp.velocity[1], 6)  # ENU x is NED y
                if key in sent and key not in first:
                    first[key] = sp.t
            lat = np.array([first[key] - sent[key] for key in first]) * 1e3
            rows.append({
                "rate_hz": rate, "achieved_hz": len(sent) / (max(sent.values()) - min(sent.values()) + 1 / rate),
                "delivered": len(first) / len(sent),
                "latency_ms_p50": float(np.percentile(lat, 50)), "latency_ms_p99": float(np.percentile(lat, 99)),
                "cpu_percent_without_standin": 100 * ((c1 - c0) - (s1 - s0)) / (w1 - w0),
            })
            for _ in range(5):
                v.set_setpoint(np.zeros(3), np.zeros(3), 0.0)
                await asyncio.sleep(0.05)
        await v.land()
    finally:
        await v.close()
        px4.stop()
    return rows


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    rows = asyncio.run(main(args.seconds))
    print(f"{'rate Hz':>8} {'achieved':>9} {'delivered':>10} {'latency p50/p99 ms':>20} {'CPU % (driver)':>15}")
    for r in rows:
        print(f"{r['rate_hz']:>8} {r['achieved_hz']:>9.1f} {r['delivered']:>10.1%} "
              f"{r['latency_ms_p50']:>9.3f}/{r['latency_ms_p99']:.3f} {r['cpu_percent_without_standin']:>15.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
