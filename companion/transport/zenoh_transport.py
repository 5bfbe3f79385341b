"""The Eclipse Zenoh transport (``eclipse-zenoh`` 1.x).

One :class:`ZenohTransport` per daemon owns one zenoh session:

* ``publish`` uses one publisher per key (declared lazily, cached) with
  congestion control ``DROP``: a state that cannot be sent now is worth
  nothing later, and the control loop must never block on the network.
  STATE and HEALTH, which every agent publishes on the same tick instant, are
  batched (zenoh's batching, 1 ms); everything else (CMD, MOCAP, clock sync)
  is *express*. Express messages each take a queue slot of their own, so the
  whole swarm's burst of express STATEs overflowed the routers' queues:
  benchmarks/bench_mesh.py, 100 agents over 3 routers, lost 0.2 % express and
  0 % batched, with a p99 of 20.6 ms express and 13.3 ms batched.
* ``subscribe`` registers a zenoh callback that stamps the receive time with
  ``time.time()`` in the zenoh callback thread as the sample arrives, copies the
  payload to ``bytes`` and hands ``(key, payload, receive_time)`` to the asyncio
  loop with ``loop.call_soon_threadsafe``.
* ``declare_queryable`` / ``query`` carry request/reply traffic (clock sync).
* ``close`` undeclares every subscriber, queryable and publisher, then closes
  the session. It is idempotent and safe after a failed ``start``. A session
  left open with a Python callback hangs the interpreter at exit, so as a last
  resort every still-open transport is closed (with a warning) when the
  interpreter shuts down.

Config: :func:`build_config` maps :class:`~companion.config.TransportConfig` to
a ``zenoh.Config`` (see docs/keys.md for the keys).
"""

from __future__ import annotations

import asyncio
import json
import logging
import re
import threading
import time
import weakref
from typing import Any, Callable

import zenoh

from dataclasses import dataclass

from companion.config import SwarmConfig, TransportConfig
from companion.security import Identity, access_control, load_identity, tls_config
from companion.transport.base import Handler, QueryHandler, Transport, TransportError

__all__ = ["ZenohTransport", "build_config", "for_swarm", "SessionSecurity", "session_security"]

_log = logging.getLogger("companion.transport.zenoh")

#: Largest payload handed on (bytes). The largest wire message is a HEALTH with 255 edges, about 5 KB;
#: anything much larger is not ours and is dropped (counted as ``dropped_oversize``) before it is copied.
MAX_PAYLOAD = 65536
#: zenoh's own limit (``transport/link/rx/max_message_size``, default 1 GiB): a message larger than this, after
#: defragmentation, is dropped by zenoh itself, the link stays up. MAX_PAYLOAD plus as much again for the key,
#: encoding, timestamp and attachment. Not applied to shared memory (same host; SHM is on by default).
RX_MAX_MESSAGE_SIZE = 2 * MAX_PAYLOAD
#: A router's outgoing queues (``transport/link/tx/queue``; zenoh 1.x defaults: 2 batches per priority, a
#: DROP publication waits 1 ms for room). Every daemon publishes its STATE on the same tick instant, so a
#: router receives the whole swarm's burst at once: 16 data batches hold it (benchmarks/bench_mesh.py, 100
#: agents over 3 routers, batched STATE: 0 lost). The 1 ms wait stays zenoh's: the router waits in the
#: thread that forwards, so a longer wait would let one slow subscriber (a starved process, a bad radio
#: link) hold up every other agent's states -- one fault cascading through the swarm. Routers only: a
#: daemon's own publication must never wait (it is the tick).
ROUTER_TX_QUEUE = {"size": {"data": 16}}
#: The keys every agent publishes on each tick instant (companion.keys.state / health): batched, not express.
BATCHED_KEYS = re.compile(r".*/agent/[^/]+/(state|health)")


def express(key: str) -> bool:
    """Whether ``key``'s publisher is express (sent at once, alone) or batched (see the module docstring)."""
    return BATCHED_KEYS.fullmatch(key) is None


#: ``subscribe(latest=True)``: samples waiting for the loop beyond which only the newest per key is kept.
LATEST_BACKLOG = 64

# zenoh error texts end with " at <source file>.rs:<line>." -- not useful to an operator.
_RS_LOCATION = re.compile(r"\s+at \S+\.rs:\d+\.?\s*$")


def _zmsg(exc: BaseException) -> str:
    text = str(exc).strip()
    return _RS_LOCATION.sub("", text) or type(exc).__name__


def _insert(conf: zenoh.Config, key: str, value: Any, what: str) -> None:
    try:
        text = json.dumps(value)
    except (TypeError, ValueError) as exc:
        raise TransportError(f"{what} {key!r}: value {value!r} is not JSON-serialisable ({exc})") from None
    try:
        conf.insert_json5(key, text)
    except Exception as exc:  # zenoh.ZError: unknown key, wrong type, malformed endpoint
        raise TransportError(f"{what} {key!r} = {text}: {_zmsg(exc)}") from None


@dataclass(frozen=True)
class SessionSecurity:
    """What a session needs for the swarm's mutual TLS (``security.enabled``): its identity's files, and
    the access-control config applied to links that connect to it (None: it does not listen)."""

    identity: Identity
    acl: dict | None = None
    verify_names: bool = True


def session_security(cfg: SwarmConfig, name: str) -> SessionSecurity | None:
    """The security of identity ``name``'s session under ``cfg`` (None when ``security.enabled`` is off).
    Raises :class:`~companion.security.SecurityError` naming a missing or foreign key file."""
    if not cfg.security.enabled:
        return None
    ident = load_identity(cfg.security.keys, name)
    listens = bool(cfg.transport.listen) and cfg.transport.mode == "peer"
    acl = access_control(cfg.transport.key_prefix or cfg.swarm, [a.id for a in cfg.agents]) if listens else None
    return SessionSecurity(ident, acl, cfg.security.verify_names)


def for_swarm(cfg: SwarmConfig, name: str, connect: list[str] | None = None,
              clock: Callable[[], float] = time.time) -> "ZenohTransport":
    """The transport identity ``name`` (``security.GROUND``, ``security.drone(3)``, ...) uses in ``cfg``'s
    swarm; ``connect`` replaces the config's endpoints. Every identity but a drone's is a client of the
    connect endpoints (when there are any), listening nowhere."""
    tc = cfg.transport
    if connect:
        tc = tc.model_copy(update={"connect": list(connect), "listen": []})
    if not name.startswith("drone-") and tc.connect:
        # The ground's tools never listen where the drones do, nor on zenoh's default listener (plain tcp on every
        # interface). With one router they are its clients. With several, in peer mode, a client would hang with
        # a hung router for zenoh's 10 s lease, so they stay peers of every router, listening on loopback only.
        if tc.mode == "peer" and len(tc.connect) > 1:
            scheme = "tls" if cfg.security.enabled else "tcp"
            tc = tc.model_copy(update={"listen": [f"{scheme}/127.0.0.1:0"]})
        else:
            tc = tc.model_copy(update={"mode": "client", "listen": []})
    return ZenohTransport(tc, security=session_security(cfg, name), clock=clock)


def build_config(cfg: TransportConfig, security: SessionSecurity | None = None) -> zenoh.Config:
    """Build the zenoh session config for ``cfg``.

    Sets ``mode``, ``connect/endpoints``, ``listen/endpoints`` (only when
    given; zenoh's default otherwise), ``scouting/multicast/enabled`` and
    ``timestamping/enabled`` (``{router: true, peer: ts, client: ts}``) and
    ``transport/link/rx/max_message_size`` (:data:`RX_MAX_MESSAGE_SIZE`), then
    applies every ``cfg.zenoh`` passthrough entry (zenoh config path -> value,
    JSON-encoded) with ``insert_json5``, so passthrough entries win.
    Raises :class:`TransportError` naming the key that zenoh rejects.
    """
    conf = zenoh.Config()
    _insert(conf, "mode", cfg.mode, "transport.mode:")
    _insert(conf, "connect/endpoints", list(cfg.connect), "transport.connect: zenoh key")
    if cfg.listen:
        _insert(conf, "listen/endpoints", list(cfg.listen), "transport.listen: zenoh key")
    _insert(conf, "scouting/multicast/enabled", bool(cfg.multicast_scouting),
            "transport.multicast_scouting: zenoh key")
    ts = bool(cfg.timestamping)
    _insert(conf, "timestamping/enabled", {"router": True, "peer": ts, "client": ts},
            "transport.timestamping: zenoh key")
    _insert(conf, "transport/link/rx/max_message_size", RX_MAX_MESSAGE_SIZE, "zenoh key")
    if security is not None:
        _insert(conf, "transport/link/tls", tls_config(security.identity, listen=bool(cfg.listen),
                                                       verify_names=security.verify_names), "security: zenoh key")
        if security.acl is not None:
            _insert(conf, "access_control", security.acl, "security: zenoh key")
    for key, value in cfg.zenoh.items():
        _insert(conf, str(key), value, "transport.zenoh passthrough key")
    return conf


# Transports still open; closed at interpreter exit before non-daemon threads are joined
# (zenoh's Python callback threads are such threads: without this the process would hang).
_OPEN: "weakref.WeakSet[ZenohTransport]" = weakref.WeakSet()
_OPEN_LOCK = threading.Lock()


def _close_all_at_exit() -> None:
    with _OPEN_LOCK:
        left = list(_OPEN)
    for t in left:
        _log.warning("ZenohTransport was not closed; closing it at interpreter exit")
        t._close_sync()


_register = getattr(threading, "_register_atexit", None)
if _register is not None:
    _register(_close_all_at_exit)
else:  # pragma: no cover - CPython < 3.9
    import atexit

    atexit.register(_close_all_at_exit)


class ZenohTransport(Transport):
    """A :class:`Transport` over one zenoh session (peer or client mode)."""

    def __init__(self, cfg: TransportConfig, *, loop: asyncio.AbstractEventLoop | None = None,
                 security: SessionSecurity | None = None, clock: Callable[[], float] = time.time) -> None:
        """clock: the swarm clock receive times are stamped with (``time.time``)."""
        self.cfg = cfg
        self.security = security
        self.clock = clock
        self._loop_arg = loop
        self._loop: asyncio.AbstractEventLoop | None = loop
        self._session: zenoh.Session | None = None
        self._lock = threading.Lock()
        self._publishers: dict[str, Any] = {}
        self._subscribers: list[Any] = []
        self._queryables: list[Any] = []
        self._close_future: asyncio.Future | None = None
        self._stats_lock = threading.Lock()
        self.stats: dict[str, int] = {
            "published": 0,
            "publish_errors": 0,
            "received": 0,
            "callback_errors": 0,
            "dropped_loop_closed": 0,
            "query_errors": 0,
        }

    build_config = staticmethod(build_config)

    # ------------------------------------------------------------ lifecycle

    @property
    def session(self) -> zenoh.Session | None:
        """The open zenoh session (None before start / after close)."""
        return self._session

    @property
    def is_open(self) -> bool:
        return self._session is not None

    async def start(self) -> None:
        if self._session is not None:
            return
        if self._close_future is not None and not self._close_future.done():
            await asyncio.shield(self._close_future)
        self._close_future = None
        loop = asyncio.get_running_loop()
        self._loop = self._loop_arg or loop
        cfg = self.cfg
        if cfg.mode == "client" and not cfg.connect and not cfg.multicast_scouting:
            raise TransportError("zenoh client mode needs transport.connect endpoints "
                                 "(multicast scouting is off), e.g. tcp/192.168.1.10:7447")
        conf = build_config(cfg, self.security)
        fut = loop.run_in_executor(None, zenoh.open, conf)
        try:
            session = await asyncio.shield(fut)
        except asyncio.CancelledError:
            fut.add_done_callback(_close_orphan)
            raise
        except Exception as exc:
            raise TransportError(self._open_error(exc)) from None
        self._session = session
        with _OPEN_LOCK:
            _OPEN.add(self)
        _log.info("zenoh %s session %s open (listen %s, connect %s)", cfg.mode, session.zid(),
                  list(cfg.listen) or "default", list(cfg.connect) or "none")

    def _open_error(self, exc: BaseException) -> str:
        cfg, msg = self.cfg, _zmsg(exc)
        if self.security is not None:
            msg += (f" [mutual TLS as {self.security.identity.name!r}: the router must run the swarm's TLS config "
                    f"(router.json5 from 'companion keys init') with the same CA]")
        if cfg.mode == "client":
            return (f"zenoh client could not connect to {', '.join(cfg.connect) or 'any router'}"
                    f" (is the router running and reachable?): {msg}")
        return (f"zenoh peer session could not open (listen {', '.join(cfg.listen) or 'default'}; "
                f"connect {', '.join(cfg.connect) or 'none'}): {msg}")

    async def close(self) -> None:
        if self._close_future is not None:
            if not self._close_future.done():
                await asyncio.shield(self._close_future)
            return
        loop = asyncio.get_running_loop()
        self._close_future = loop.create_future()
        try:
            if self._session is not None:
                try:
                    await loop.run_in_executor(None, self._close_sync)
                except RuntimeError:  # executor already shut down (interpreter exit)
                    self._close_sync()
        finally:
            self._close_sync()  # no-op unless the executor path failed half-way
            self._close_future.set_result(None)

    def _close_sync(self) -> None:
        """Undeclare everything, close the session. Idempotent, thread-safe, never raises."""
        with self._lock:
            session, self._session = self._session, None
            entities = self._subscribers + self._queryables + list(self._publishers.values())
            self._subscribers, self._queryables, self._publishers = [], [], {}
        with _OPEN_LOCK:
            _OPEN.discard(self)
        for e in entities:
            try:
                e.undeclare()
            except Exception as exc:  # noqa: BLE001 - best effort, keep closing
                _log.debug("undeclare failed: %s", _zmsg(exc))
        if session is not None:
            try:
                session.close()
            except Exception as exc:  # noqa: BLE001
                _log.warning("zenoh session close failed: %s", _zmsg(exc))

    def _require_session(self, what: str) -> zenoh.Session:
        s = self._session
        if s is None:
            raise TransportError(f"{what}: the zenoh transport is not open (call start() first)")
        return s

    def _count(self, name: str, n: int = 1) -> int:
        with self._stats_lock:
            self.stats[name] = v = self.stats.get(name, 0) + n
            return v

    # ------------------------------------------------------------ pub/sub

    def publish(self, key: str, payload: bytes) -> None:
        try:
            with self._lock:
                session = self._session
                if session is None:
                    raise TransportError("not open")
                pub = self._publishers.get(key)
                if pub is None:
                    pub = session.declare_publisher(
                        key, congestion_control=zenoh.CongestionControl.DROP, express=express(key))
                    self._publishers[key] = pub
            pub.put(bytes(payload))
        except Exception as exc:  # noqa: BLE001 - publish never raises
            n = self._count("publish_errors")
            if n == 1 or n % 100 == 0:
                _log.warning("publish on %r failed (%d so far): %s", key, n, _zmsg(exc))
            return
        self._count("published")

    def subscribe(self, key_expr: str, handler: Handler, latest: bool = False) -> None:
        self._subscribe(key_expr, handler, latest, zenoh.Locality.ANY)

    def subscribe_others(self, key_expr: str, handler: Handler, latest: bool = False) -> None:
        """Without this session's own publications: zenoh delivers those from one of its threads, which
        costs a GIL hand-over and a wake-up of the loop for each (a daemon's own STATE: one per tick)."""
        self._subscribe(key_expr, handler, latest, zenoh.Locality.REMOTE)

    def _subscribe(self, key_expr: str, handler: Handler, latest: bool, origin: zenoh.Locality) -> None:
        session = self._require_session(f"subscribe {key_expr!r}")
        loop = self._loop
        assert loop is not None
        pending: dict[str, tuple[bytes, float]] = {}  # latest: the newest sample per key not yet handed on
        pending_lock = threading.Lock()
        inflight = [0]  # latest: samples handed to the loop and not yet run

        def drain() -> None:  # loop thread
            with pending_lock:
                items = list(pending.items())
                pending.clear()
            for key, (data, t) in items:
                self._dispatch(handler, key, data, t)

        def one(key: str, data: bytes, t: float) -> None:  # loop thread
            with pending_lock:
                inflight[0] -= 1
            self._dispatch(handler, key, data, t)

        clock = self.clock

        def on_sample(sample: zenoh.Sample) -> None:  # zenoh callback thread
            t = clock()
            got = self._sample_bytes(sample)
            if got is None:
                return
            key, data = got
            if latest:  # every sample while the loop keeps up; past a backlog, the newest per key only
                with pending_lock:
                    flood = inflight[0] >= LATEST_BACKLOG
                    if flood:
                        first = not pending
                        if key in pending:
                            self._count("coalesced")
                        pending[key] = (data, t)
                    else:
                        inflight[0] += 1
                if flood and not first:
                    return
            try:
                if latest:
                    if flood:
                        loop.call_soon_threadsafe(drain)
                    else:
                        loop.call_soon_threadsafe(one, key, data, t)
                else:
                    loop.call_soon_threadsafe(self._dispatch, handler, key, data, t)
            except RuntimeError:  # the loop is closed: nobody left to hand it to
                self._count("dropped_loop_closed")

        self._declare(session, key_expr, on_sample, allowed_origin=origin)

    def subscribe_direct(self, key_expr: str, handler: Handler) -> None:
        """``handler`` runs on zenoh's own thread as each sample arrives (``indirect=False``): no Python thread
        of zenoh's in between, and no wait for the event loop, which may be in a tick."""
        session = self._require_session(f"subscribe {key_expr!r}")
        clock = self.clock

        def on_sample(sample: zenoh.Sample) -> None:  # zenoh thread
            t = clock()
            got = self._sample_bytes(sample)
            if got is not None:
                self._dispatch(handler, *got, t)

        self._declare(session, key_expr, _callback(on_sample, None))

    def _sample_bytes(self, sample: zenoh.Sample) -> tuple[str, bytes] | None:  # zenoh thread
        """(key, payload bytes) of a sample, counted as received; None (counted) for one too large to copy."""
        try:
            if len(sample.payload) > MAX_PAYLOAD:  # before copying it: a flood of these costs no memory
                self._count("dropped_oversize")
                return None
            key, data = str(sample.key_expr), sample.payload.to_bytes()
        except Exception:  # noqa: BLE001 - never raise into zenoh
            self._count("callback_errors")
            return None
        self._count("received")
        return key, data

    def _declare(self, session, key_expr: str, callback, **kw) -> None:
        """Declare a subscriber and keep it for close(); TransportError if zenoh refuses or we were closed."""
        try:
            sub = session.declare_subscriber(key_expr, callback, **kw)
        except Exception as exc:
            raise TransportError(f"cannot subscribe to {key_expr!r}: {_zmsg(exc)}") from None
        with self._lock:
            if self._session is None:  # closed meanwhile
                sub.undeclare()
                raise TransportError(f"subscribe {key_expr!r}: the transport was closed")
            self._subscribers.append(sub)

    def _dispatch(self, handler: Handler, key: str, data: bytes, t: float) -> None:  # loop thread, or zenoh's (direct)
        if self._session is None:
            return
        try:
            handler(key, data, t)
        except Exception:  # noqa: BLE001 - one bad handler must not kill the loop
            n = self._count("callback_errors")
            if n == 1 or n % 100 == 0:
                _log.exception("subscriber handler for %r raised (%d so far)", key, n)

    # ------------------------------------------------------------ query

    def declare_queryable(self, key: str, handler: QueryHandler) -> None:
        session = self._require_session(f"declare_queryable {key!r}")

        def on_query(query: zenoh.Query) -> None:  # zenoh callback thread
            with query:  # finalises the query (the querier stops waiting for us)
                try:
                    payload = query.payload
                    data = payload.to_bytes() if payload is not None else b""
                    reply = handler(str(query.key_expr), data)
                    if reply is not None:
                        query.reply(key, bytes(reply))
                except Exception:  # noqa: BLE001
                    n = self._count("callback_errors")
                    if n == 1 or n % 100 == 0:
                        _log.exception("queryable handler for %r raised (%d so far)", key, n)

        try:
            q = session.declare_queryable(key, on_query)
        except Exception as exc:
            raise TransportError(f"cannot declare queryable {key!r}: {_zmsg(exc)}") from None
        with self._lock:
            if self._session is None:
                q.undeclare()
                raise TransportError(f"declare_queryable {key!r}: the transport was closed")
            self._queryables.append(q)

    async def query(self, key_expr: str, payload: bytes, timeout: float) -> list[tuple[str, bytes]]:
        """Query every matching queryable; return ``(key, payload)`` replies received
        within ``timeout`` s (error replies are counted in ``stats['query_errors']``).
        Network trouble yields fewer replies, never an exception; only querying a
        transport that is not open raises :class:`TransportError`."""
        session = self._require_session(f"query {key_expr!r}")
        loop = asyncio.get_running_loop()
        done = loop.create_future()
        replies: list[tuple[str, bytes]] = []
        rlock = threading.Lock()

        def on_reply(reply: zenoh.Reply) -> None:  # zenoh thread
            try:
                ok = reply.ok
                if ok is None:
                    self._count("query_errors")
                    return
                item = (str(ok.key_expr), ok.payload.to_bytes())
            except Exception:  # noqa: BLE001
                self._count("query_errors")
                return
            with rlock:
                replies.append(item)

        def finish() -> None:
            if not done.done():
                done.set_result(None)

        def on_done() -> None:  # zenoh thread: all replies in, or the query timed out
            try:
                loop.call_soon_threadsafe(finish)
            except RuntimeError:
                pass

        try:
            # indirect=False: the replies are handled on zenoh's own thread (on_reply only appends). The
            # default starts a Python thread per query, and Thread.start() waits in the event loop for it
            # to run: at N = 32 on two cores the time-sync queries so stalled loops 200-300 ms.
            session.get(key_expr, _callback(on_reply, on_done), payload=bytes(payload),
                        timeout=float(timeout), target=zenoh.QueryTarget.ALL,
                        consolidation=zenoh.ConsolidationMode.NONE,
                        congestion_control=zenoh.CongestionControl.DROP, express=True)
        except Exception as exc:  # noqa: BLE001
            self._count("query_errors")
            _log.warning("query %r failed: %s", key_expr, _zmsg(exc))
            return []
        try:
            await asyncio.wait_for(asyncio.shield(done), timeout + 0.5)
        except (asyncio.TimeoutError, TimeoutError):
            pass
        with rlock:
            return list(replies)


def _callback(on_item, on_done):
    """A zenoh callback handler run on zenoh's thread (``indirect=False``), where this zenoh has it."""
    try:
        return zenoh.handlers.Callback(on_item, on_done, indirect=False)
    except TypeError:  # a zenoh without the (unstable) argument: its default, one thread per handler
        return zenoh.handlers.Callback(on_item, on_done)


def _close_orphan(fut: asyncio.Future) -> None:
    """start() was cancelled while zenoh.open ran: close the session it produced."""
    if fut.cancelled() or fut.exception() is not None:
        return
    try:
        fut.result().close()
    except Exception:  # noqa: BLE001
        pass
