"""What mutual TLS + access control costs a STATE on loopback.

    python benchmarks/bench_tls.py [--messages 2000] [--rate 200] [--rounds 3]

A zenoh router in this process and two ZenohTransport clients (drone-1 publishes its STATE key, drone-2
subscribes), first over plain tcp, then over mutual TLS with the access control of `companion keys init`,
alternating for --rounds rounds. Latency is the receive time (stamped in zenoh's callback thread, as the
daemon stamps it) minus the send time carried in the payload, padded to a STATE's size. Reports p50 / p99
per transport and the TLS - tcp difference of the medians.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import socket
import statistics
import struct
import tempfile
import time
from pathlib import Path

import zenoh

from companion import keys, security, wire
from companion.config import parse_config_text
from companion.transport.zenoh_transport import for_swarm

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
PREFIX = "bench"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def open_router(keydir: Path, port: int, tls: bool) -> zenoh.Session:
    conf = zenoh.Config()
    if tls:
        parts = security.router_config(keydir, PREFIX, [1, 2], listen=[f"tls/127.0.0.1:{port}"])
    else:
        parts = {"mode": "router", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                 "scouting": {"multicast": {"enabled": False}}}
    for k, v in parts.items():
        conf.insert_json5(k, json.dumps(v))
    return zenoh.open(conf)


async def one_round(cfg, n: int, rate: float) -> list[float]:
    size = len(wire.State(sender=1, seq=0, send_time=time.time(), k=0, meas_time=time.time(), dim=2,
                          position=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0), mode=wire.FlightMode.FORMATION
                          ).encode())
    lat: list[float] = []
    async with for_swarm(cfg, security.drone(1)) as pub, for_swarm(cfg, security.drone(2)) as sub:
        sub.subscribe(keys.state(PREFIX, 1), lambda k, p, t: lat.append(t - struct.unpack_from("<d", p)[0]))
        await asyncio.sleep(1.0)
        for _ in range(n):
            pub.publish(keys.state(PREFIX, 1), struct.pack("<d", time.time()).ljust(size, b"\0"))
            await asyncio.sleep(1.0 / rate)
        await asyncio.sleep(0.5)
    return lat


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--messages", type=int, default=2000)
    ap.add_argument("--rate", type=float, default=200.0, help="Hz")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    base = parse_config_text((EXAMPLES / "paper_section4.yaml").read_text())
    results: dict[str, list[float]] = {"tcp": [], "tls": []}
    with tempfile.TemporaryDirectory() as tmp:
        keydir = Path(tmp)
        security.init_keys(keydir, [1, 2], prefix=PREFIX)
        for _ in range(args.rounds):
            for name in ("tcp", "tls"):
                port = free_port()
                router = open_router(keydir, port, name == "tls")
                try:
                    cfg = base.model_copy(update={
                        "transport": base.transport.model_copy(update={
                            "mode": "client", "listen": [], "key_prefix": PREFIX,
                            "connect": [f"{name}/127.0.0.1:{port}"]}),
                        "security": base.security.model_copy(update={"enabled": name == "tls",
                                                                     "keys": str(keydir)})})
                    results[name] += asyncio.run(one_round(cfg, args.messages, args.rate))
                finally:
                    router.close()
    out = {}
    for name, lat in results.items():
        q = statistics.quantiles([x * 1e3 for x in lat], n=100)
        out[name] = {"received": len(lat), "p50_ms": round(q[49], 3), "p99_ms": round(q[98], 3)}
    out["tls_minus_tcp_p50_ms"] = round(out["tls"]["p50_ms"] - out["tcp"]["p50_ms"], 3)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
