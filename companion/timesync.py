"""NTP-style peer clock-offset estimation over a :class:`Transport`.

Every agent serves the queryable ``<prefix>/agent/<id>/time``: a
TIMESYNC_REQUEST carrying the client's send time ``t0`` is answered with a
TIMESYNC_RESPONSE carrying the server's receive time ``t1`` and send time
``t2`` (server clock). With its own receive time ``t3`` the client gets

    offset = ((t1 - t0) + (t2 - t3)) / 2      (server clock - client clock)
    delay  = (t3 - t0) - (t2 - t1)            (round trip, without server time)

(:meth:`companion.wire.TimeSyncResponse.offset_and_delay`). Whatever the
clocks, the true offset lies within ``offset +- delay / 2``: all of the round
trip may have been spent on one leg. Under load that is large: a daemon that
shared one machine's clock with its peer measured -397.6 ms with an 870.6 ms
round trip (the reply had queued for most of it). Hence:

* a sample whose round trip exceeds ``max_round_trip`` (``safety.
  clock_max_round_trip``, 50 ms) is rejected, counted in ``stats["rejected"]``
  and never used: it can only bound the offset to +-25 ms or worse, too coarse
  to judge a 10 ms bound, and on a LAN such round trips come from queueing,
  which is when the legs are most asymmetric;
* of the accepted samples the one with the lowest delay among the last
  ``window`` (8) is the estimate: queueing delays only ever add, so the fastest
  exchange is the most trustworthy;
* a warning (logger ``companion.timesync``) is logged only when the offset is
  outside the estimate's own uncertainty, ``|offset| > warn_offset + delay / 2``
  (an offset that a one-sided delay could explain is no evidence of skew), once
  per peer, then again every ``REWARN_S`` (30 s) while it lasts, until it comes
  back (then an info line).

Malformed, mismatched or late replies are counted in ``stats`` and ignored;
nothing here raises on bad input.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from companion import keys, wire
from companion.transport.base import Transport, TransportError

__all__ = ["ClockSync", "Sample"]

_log = logging.getLogger("companion.timesync")
REWARN_S = 30.0  # s: a peer's clock still off is warned about again this often


@dataclass(frozen=True)
class Sample:
    offset: float  # s, peer clock - our clock
    delay: float  # s, round trip
    taken: float  # time.monotonic() when the reply arrived


class ClockSync:
    """Clock-offset estimation against peers, and the time server for them.

    ``transport``, ``prefix`` and ``agent_id`` may be given here or to
    :meth:`serve` (which then sets them for :meth:`poll` too). ``clock`` is the
    swarm clock (``time.time``; inject a shifted one in tests). ``warn_offset``
    is the |offset| bound in seconds (``safety.clock_offset_warn``);
    ``max_round_trip`` the longest round trip (s) a sample may have to be used
    (``safety.clock_max_round_trip``).
    """

    def __init__(self, transport: Transport | None = None, prefix: str | None = None,
                 agent_id: int | None = None, *, clock: Callable[[], float] = time.time,
                 warn_offset: float = 0.01, max_round_trip: float = 0.05, timeout: float = 0.5,
                 window: int = 8, logger: logging.Logger | None = None) -> None:
        if window < 1:
            raise ValueError("window must be >= 1")
        if not max_round_trip > 0:
            raise ValueError("max_round_trip must be > 0")
        self.transport = transport
        self.prefix = prefix
        self.agent_id = agent_id
        self.clock = clock
        self.warn_offset = float(warn_offset)
        self.max_round_trip = float(max_round_trip)
        self.timeout = float(timeout)
        self.window = int(window)
        self.log = logger or _log
        self._seq = wire.SeqCounter()
        self._samples: dict[int, deque[Sample]] = {}
        self._warned: dict[int, float] = {}  # peer -> monotonic time of the last warning about its offset
        self._rejected_run: dict[int, int] = {}  # consecutive rejected samples per peer
        self.stats: dict[str, int] = {"polls": 0, "replies": 0, "no_reply": 0, "malformed": 0,
                                      "rejected": 0, "errors": 0, "served": 0, "bad_requests": 0}

    # ------------------------------------------------------------ server

    def serve(self, transport: Transport | None = None, prefix: str | None = None,
              agent_id: int | None = None) -> str:
        """Declare the queryable ``keys.time(prefix, agent_id)``; returns the key."""
        if transport is not None:
            self.transport = transport
        if prefix is not None:
            self.prefix = prefix
        if agent_id is not None:
            self.agent_id = agent_id
        t, prefix, me = self._need()
        key = keys.time(prefix, me)
        t.declare_queryable(key, self._answer)
        return key

    def _answer(self, key: str, payload: bytes) -> bytes | None:
        """Queryable handler (may run in a transport thread): keep it short."""
        t1 = self.clock()
        req, reason = wire.safe_decode(wire.Kind.TIMESYNC_REQUEST, payload)
        me = self.agent_id
        if req is None or me is None or req.peer not in (0, me):  # type: ignore[union-attr]
            self.stats["bad_requests"] += 1
            self.log.debug("ignoring time request on %s: %s", key, reason or "not for us")
            return None
        try:
            t2 = max(self.clock(), t1)
            resp = wire.TimeSyncResponse(sender=me, seq=self._seq.next(wire.Kind.TIMESYNC_RESPONSE),
                                         send_time=t2, peer=req.sender, t0=req.t0, t1=t1, t2=t2)
            data = resp.encode()
        except wire.WireError as exc:  # e.g. a broken injected clock
            self.stats["bad_requests"] += 1
            self.log.debug("cannot answer time request: %s", exc)
            return None
        self.stats["served"] += 1
        return data

    # ------------------------------------------------------------ client

    def _need(self) -> tuple[Transport, str, int]:
        if self.transport is None or self.prefix is None or self.agent_id is None:
            raise RuntimeError("ClockSync needs transport, prefix and agent_id (constructor or serve())")
        return self.transport, self.prefix, self.agent_id

    async def poll(self, peer_id: int) -> tuple[float, float] | None:
        """One exchange with ``peer_id``: returns ``(offset_s, delay_s)`` of this
        sample, or None when no valid reply came back or its round trip was
        above ``max_round_trip`` (counted in ``stats``; such a sample is not used)."""
        t, prefix, me = self._need()
        self.stats["polls"] += 1
        t0 = self.clock()
        try:
            req = wire.TimeSyncRequest(sender=me, seq=self._seq.next(wire.Kind.TIMESYNC_REQUEST),
                                       send_time=t0, peer=peer_id, t0=t0).encode()
        except wire.WireError as exc:
            self.stats["errors"] += 1
            self.log.warning("cannot build a time request for peer %s: %s", peer_id, exc)
            return None
        try:
            replies = await t.query(keys.time(prefix, peer_id), req, self.timeout)
        except TransportError as exc:
            self.stats["errors"] += 1
            self.log.debug("time query to peer %s failed: %s", peer_id, exc)
            return None
        t3 = self.clock()
        best: Sample | None = None
        for key, data in replies:
            s = self._check(peer_id, me, t0, t3, key, data)
            if s is not None and (best is None or s.delay < best.delay):
                best = s
        if best is None:
            if not replies:
                self.stats["no_reply"] += 1
            return None
        self.stats["replies"] += 1
        if best.delay > self.max_round_trip:
            self._reject(peer_id, best)
            return None
        self._rejected_run.pop(peer_id, None)
        self._record(peer_id, best)
        return best.offset, best.delay

    def _reject(self, peer: int, s: Sample) -> None:
        """A sample too slow to bound the offset usefully: counted, never used."""
        self.stats["rejected"] += 1
        run = self._rejected_run[peer] = self._rejected_run.get(peer, 0) + 1
        self.log.debug("time sample from agent %s rejected: round trip %.2f ms > %.1f ms (offset %+.1f ms)",
                       peer, s.delay * 1e3, self.max_round_trip * 1e3, s.offset * 1e3)
        if run == self.window:  # once per streak: the estimate is getting old, say why
            self.log.info("clock of agent %s not measured: the last %d round trips were all above %.1f ms",
                          peer, run, self.max_round_trip * 1e3)

    @staticmethod
    def uncertainty(s: Sample) -> float:
        """Half the round trip: how far a one-sided delay can move the measured offset (s)."""
        return s.delay / 2

    def _check(self, peer: int, me: int, t0: float, t3: float, key: str, data: bytes) -> Sample | None:
        try:
            resp, reason = wire.safe_decode(wire.Kind.TIMESYNC_RESPONSE, data, expected_id=peer)
            if resp is None:
                raise ValueError(reason)
            if keys.agent_id(key) not in (None, peer):
                raise ValueError(f"reply on {key} is not from peer {peer}")
            if resp.peer != me:  # type: ignore[union-attr]
                raise ValueError(f"reply is for agent {resp.peer}")  # type: ignore[union-attr]
            if resp.t0 != t0:  # type: ignore[union-attr]
                raise ValueError("t0 does not echo our request (stale reply)")
            offset, delay = resp.offset_and_delay(t3)  # type: ignore[union-attr]
            if not (0.0 <= delay < 60.0):
                raise ValueError(f"implausible round-trip delay {delay!r}")
        except Exception as exc:  # noqa: BLE001 - malformed replies are counted, never raised
            self.stats["malformed"] += 1
            self.log.debug("malformed time reply from peer %s: %s", peer, exc)
            return None
        return Sample(offset, delay, time.monotonic())

    def _record(self, peer: int, s: Sample) -> None:
        q = self._samples.get(peer)
        if q is None:
            q = self._samples[peer] = deque(maxlen=self.window)
        q.append(s)
        est = min(q, key=lambda x: x.delay)
        if abs(est.offset) > self.warn_offset + self.uncertainty(est):  # not explained by the round trip
            last = self._warned.get(peer)
            if last is None or s.taken - last >= REWARN_S:  # once, then again every REWARN_S while it lasts
                self._warned[peer] = s.taken
                self.log.warning("clock of agent %s is off by %+.1f ms (bound %.1f ms, round trip %.2f ms)%s",
                                 peer, est.offset * 1e3, self.warn_offset * 1e3, est.delay * 1e3,
                                 "" if last is None else f", still, {s.taken - last:.0f} s after the last warning")
        elif peer in self._warned:
            del self._warned[peer]
            self.log.info("clock of agent %s back within %.1f ms (%+.2f ms)",
                          peer, self.warn_offset * 1e3, est.offset * 1e3)

    def estimate(self, peer_id: int) -> tuple[float, float, float] | None:
        """``(offset_s, delay_s, age_s)`` for one peer, or None before any sample."""
        q = self._samples.get(peer_id)
        if not q:
            return None
        est = min(q, key=lambda x: x.delay)
        return est.offset, est.delay, time.monotonic() - est.taken

    def offsets(self) -> dict[int, tuple[float, float, float]]:
        """Per peer: ``(offset_s, delay_s, age_s)`` of the lowest-delay sample of
        the last ``window``; offset is the peer's clock minus ours, age is how
        long ago that sample was taken."""
        out = {}
        for peer in list(self._samples):
            e = self.estimate(peer)
            if e is not None:
                out[peer] = e
        return out

    async def run(self, peers: Iterable[int], period: float = 2.0) -> None:
        """Poll every peer once each ``period`` seconds until cancelled, the polls spread evenly over the
        period (one every ``period / len(peers)`` s) rather than in one burst: a burst of 31 queries at
        N = 32 loaded the router and the daemon's loop at once."""
        peers = [p for p in peers if p != self.agent_id]
        if not peers:
            return
        gap = period / len(peers)
        pending: set[asyncio.Task] = set()

        def done(p: int, task: asyncio.Task) -> None:
            pending.discard(task)
            if not task.cancelled() and task.exception() is not None:
                self.stats["errors"] += 1
                self.log.warning("time poll of agent %s failed: %r", p, task.exception())

        loop = asyncio.get_running_loop()  # paced on the clock asyncio.sleep itself keeps
        due = loop.time()
        try:
            while True:
                for p in peers:
                    task = asyncio.ensure_future(self.poll(p))
                    pending.add(task)
                    task.add_done_callback(lambda t, p=p: done(p, t))
                    due = max(due + gap, loop.time())  # late: go on from now, never a burst to catch up
                    await asyncio.sleep(max(0.0, due - loop.time()))
        finally:
            for task in list(pending):
                task.cancel()
