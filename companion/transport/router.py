"""A minimal zenoh router, standing in for ``zenohd``.

    python -m companion.transport.router --listen tcp/0.0.0.0:7447
    python -m companion.transport.router --zenoh-config keys/router.json5   # TLS + access control

Opens a zenoh session in ``router`` mode on the given listen endpoints
(multicast scouting off unless ``--multicast-scouting``), prints
``router listening on <endpoints>``, runs until SIGINT or SIGTERM, then
closes the session and exits 0. Exit status 1 if the session cannot open
(e.g. the port is taken), 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

import zenoh

from companion.transport.zenoh_transport import ROUTER_TX_QUEUE, RX_MAX_MESSAGE_SIZE

DEFAULT_LISTEN = "tcp/0.0.0.0:7447"


def build_router_config(listen: list[str], connect: list[str] | None = None,
                        multicast_scouting: bool = False) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect or [])))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    # zenoh drops a message larger than this (the link stays up) instead of forwarding it
    conf.insert_json5("transport/link/rx/max_message_size", json.dumps(RX_MAX_MESSAGE_SIZE))
    conf.insert_json5("transport/link/tx/queue", json.dumps(ROUTER_TX_QUEUE))  # the swarm's tick bursts
    return conf


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m companion.transport.router",
                                 description="Run a zenoh router (a stand-in for zenohd).")
    ap.add_argument("--listen", action="append", metavar="ENDPOINT",
                    help=f"endpoint to listen on, repeatable (default {DEFAULT_LISTEN})")
    ap.add_argument("--connect", action="append", metavar="ENDPOINT", default=[],
                    help="another router to connect to, repeatable")
    ap.add_argument("--multicast-scouting", action="store_true", help="enable multicast scouting (off by default)")
    ap.add_argument("--zenoh-config", metavar="FILE",
                    help="a zenoh router config (JSON5), e.g. the TLS + access-control router.json5 of "
                         "'companion keys init'; --listen / --connect replace its endpoints")
    args = ap.parse_args(argv)
    listen = args.listen or [DEFAULT_LISTEN]

    if args.zenoh_config:
        try:
            conf = zenoh.Config.from_file(args.zenoh_config)
            conf.insert_json5("mode", json.dumps("router"))
            if args.listen:
                conf.insert_json5("listen/endpoints", json.dumps(list(args.listen)))
            if args.connect:
                conf.insert_json5("connect/endpoints", json.dumps(list(args.connect)))
            listen = args.listen or json.loads(conf.get_json("listen/endpoints"))
        except Exception as exc:  # zenoh.ZError: no such file, bad JSON5, unknown key
            print(f"router: cannot use {args.zenoh_config}: {exc}", file=sys.stderr)
            return 2
    else:
        try:
            conf = build_router_config(listen, args.connect, args.multicast_scouting)
        except Exception as exc:  # zenoh.ZError: malformed endpoint
            print(f"router: bad endpoint: {exc}", file=sys.stderr)
            return 2

    stop = threading.Event()

    def on_signal(signum, _frame):
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            session = zenoh.open(conf)
        except Exception as exc:
            print(f"router: cannot open a zenoh router session on {', '.join(listen)}: {exc}",
                  file=sys.stderr)
            return 1
        try:
            print(f"router listening on {', '.join(listen)} (zid {session.zid()})", flush=True)
            while not stop.wait(0.2):
                pass
        finally:
            session.close()
        print("router stopped", flush=True)
        return 0
    finally:
        for s, h in old.items():
            signal.signal(s, h)


if __name__ == "__main__":
    sys.exit(main())
