"""``companion mocap-bridge --config FILE``: the ground station's motion-capture bridge.

It reads the poses of every agent's body from one *source* and publishes
each as a MOCAP message (:class:`companion.wire.Mocap`) on
``<prefix>/mocap/<agent id>``, stamped with the swarm clock (``time.time()``)
at capture, through the same zenoh transport the daemons use. Sources are
chosen by name in :data:`SOURCES` (``mocap.bridge.source``):

* ``motioncapture`` (:mod:`companion.mocap.motioncapture_source`): a lab's
  Vicon / OptiTrack / Qualisys / VRPN system through libmotioncapture,
  published in the system's own frame (``mocap.frame``);
* ``px4-sitl`` (:mod:`companion.mocap.px4_sitl`): the ground truth of PX4
  SITL instances (HIL_STATE_QUATERNION), published in one ENU frame.

A source runs its own thread and hands each pose to :class:`Bridge`, which
adds the configured noise, delays it by the configured latency, encodes it and
publishes it from that thread (a zenoh put; no event-loop hop). The event
loop watches the bodies: one missing for ``missing_after`` is logged once per
episode (at most every :data:`LOG_INTERVAL` s per body), and again when it is
back. While poses flow it also publishes the ground heartbeat once a second
(companion.ground, ``<prefix>/ground/health``): once the daemons have heard
it, a bridge that stops in the air makes them hold, then land.
On SIGTERM / SIGINT (or after ``--duration``) the bridge stops the
source, closes the zenoh session, prints per-body counts and exits 0. A bad
config or a source it cannot reach is one error line and exit 2.

docs/mocap_bridge.md describes the config keys, the mapping of agents to
bodies and how to run it in a lab and on SITL.
"""

from __future__ import annotations

import abc
import asyncio
import ctypes
import gc
import importlib
import json
import logging
import math
import queue
import signal
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import keys, wire
from ..config import MocapBridgeConfig, SwarmConfig

log = logging.getLogger("companion.mocap.bridge")

LOG_INTERVAL = 10.0  # s: at most one missing-body log line per body this often
MONITOR_PERIOD = 0.1  # s
LATENCY_SAMPLES = 100_000  # capture-to-publish latencies kept for the exit statistics

#: source name -> "module:class", imported only when chosen (each source has its own heavy import)
SOURCES: dict[str, str] = {
    "motioncapture": "companion.mocap.motioncapture_source:MotionCaptureSource",
    "px4-sitl": "companion.mocap.px4_sitl:Px4SitlSource",
}

#: one MOCAP message as wire.Mocap.encode() lays it out (header + body); the bridge packs it in one call
MOCAP_STRUCT = struct.Struct("<" + wire.HEADER.format.lstrip("<") + wire.MOCAP_BODY.format.lstrip("<"))

FRAMES = {"enu": wire.Frame.ENU, "ned": wire.Frame.NED, "optitrack_yup": wire.Frame.OPTITRACK_YUP}


class BridgeError(Exception):
    """The bridge cannot run: a config it cannot use or a source it cannot reach. One line, exit 2."""


@dataclass(frozen=True)
class Body:
    """One agent's body in the source: ``ref`` is what the source calls it (a rigid-body
    name, a MAVLink system id); ``label`` names it in logs."""

    agent: int
    ref: str | int
    label: str


class Source(abc.ABC):
    """A pose source. ``open()`` connects (raising :class:`BridgeError`), ``run()`` delivers
    poses to the sink from the bridge's source thread until ``stop`` is set, ``close()``
    releases everything (and may be called from another thread to end a blocking ``open``)."""

    #: frame of the poses it delivers
    frame: wire.Frame = wire.Frame.ENU
    #: per-body stream rate (Hz) when the source has no common frames; None: frames are counted
    nominal_rate: float | None = None

    def __init__(self, cfg: SwarmConfig, bodies: list[Body], clock: Callable[[], float] = time.time):
        self.cfg = cfg
        self.bcfg: MocapBridgeConfig = cfg.mocap.bridge
        self.bodies = bodies
        self.clock = clock

    @classmethod
    @abc.abstractmethod
    def resolve(cls, cfg: SwarmConfig) -> list[Body]:
        """Each agent's body in this source; BridgeError for a mapping it cannot use."""

    @abc.abstractmethod
    def open(self) -> None: ...

    @abc.abstractmethod
    def run(self, sink: Sink, stop: threading.Event) -> None: ...

    def close(self) -> None:
        pass

    def describe(self) -> str:
        return type(self).__name__

    def diagnose(self) -> str:
        """What the source has seen so far, for the error when no configured body shows up."""
        return ""


class Sink(abc.ABC):
    @abc.abstractmethod
    def on_frame(self, t: float) -> None:
        """A frame of the whole system arrived at ``t`` (sources with frames)."""

    @abc.abstractmethod
    def on_pose(self, agent: int, t: float, position, quaternion) -> None:
        """A pose of ``agent``'s body captured at ``t`` (swarm clock), in the source's frame."""


def source_class(name: str) -> type[Source]:
    try:
        module, cls = SOURCES[name].split(":")
    except KeyError:
        raise BridgeError(f"unknown mocap bridge source {name!r}; expected one of {', '.join(SOURCES)}") from None
    return getattr(importlib.import_module(module), cls)


def check_unique(bodies: list[Body], what: str) -> list[Body]:
    seen: dict[str | int, int] = {}
    for b in bodies:
        if b.ref in seen:
            raise BridgeError(f"agents {seen[b.ref]} and {b.agent} both map to {b.label} "
                              f"(agents[].mocap.rigid_body; {what})")
        seen[b.ref] = b.agent
    return bodies


def _percentile(values, q: float) -> float | None:
    return float(np.percentile(np.fromiter(values, float), q)) if values else None


@dataclass
class BodyStats:
    agent: int
    label: str
    first: float | None = None  # capture time of the first pose
    last: float | None = None
    received: int = 0
    published: int = 0
    invalid: int = 0
    longest_gap: float = 0.0
    ended_gap: float = 0.0  # the newest gap longer than missing_after
    episodes: int = 0  # times it went missing
    missing_since: float | None = None
    logged_missing: bool = False
    last_log: float = -math.inf
    suppressed: int = 0  # missing episodes not logged (rate limit)

    def expected(self, frames: int, rate: float | None) -> int:
        if rate is None:
            return frames
        if self.first is None:
            return 0
        return int(round((self.last - self.first) * rate)) + 1

    def as_dict(self, frames: int, rate: float | None) -> dict:
        exp = self.expected(frames, rate)
        return {"agent": self.agent, "body": self.label, "expected": exp, "received": self.received,
                "published": self.published, "invalid": self.invalid,
                "lost": max(0, exp - self.received), "missing_episodes": self.episodes,
                "longest_gap_s": round(self.longest_gap, 4)}


@dataclass
class _Delayed:
    due: float
    agent: int
    t: float
    position: tuple
    quaternion: tuple


@dataclass
class BridgeStats:
    started: float
    frames: int = 0
    bodies: dict[int, BodyStats] = field(default_factory=dict)
    latency: deque = field(default_factory=lambda: deque(maxlen=LATENCY_SAMPLES))
    dropped_at_exit: int = 0


class Bridge(Sink):
    """Publishes what a :class:`Source` delivers; see the module docstring."""

    def __init__(self, cfg: SwarmConfig, source: Source, transport, clock: Callable[[], float] = time.time):
        self.cfg = cfg
        self.bcfg = cfg.mocap.bridge
        self.source = source
        self.transport = transport
        self.clock = clock
        self.prefix = cfg.transport.key_prefix or cfg.swarm
        self.frame = source.frame
        self._keys = {b.agent: keys.mocap(self.prefix, b.agent) for b in source.bodies}
        self._seq = {b.agent: 0 for b in source.bodies}
        self.stats = BridgeStats(started=clock(),
                                 bodies={b.agent: BodyStats(b.agent, b.label) for b in source.bodies})
        self._rng = np.random.default_rng(cfg.sim.seed)
        self._stop = threading.Event()
        self._delay_q: queue.Queue[_Delayed] | None = queue.Queue() if self.bcfg.latency > 0 else None
        self._threads: list[threading.Thread] = []
        self._source_error: BaseException | None = None
        self._source_done = threading.Event()
        self._first_pose = threading.Event()
        self._invalid_logged = -math.inf
        from ..ground import GroundHeartbeat

        self.heartbeat = GroundHeartbeat(transport, self.prefix, clock=clock)  # the daemons' "ground is there"

    # ---------------------------------------------------------------- sink (source thread)

    def on_frame(self, t: float) -> None:
        self.stats.frames += 1

    def on_pose(self, agent: int, t: float, position, quaternion) -> None:
        # the heartbeat from the source thread as well: a stalled asyncio loop here (seen for 3 s on a loaded SITL
        # machine while the poses kept flowing) must not look like a lost ground to every daemon
        self.heartbeat.tick()
        st = self.stats.bodies.get(agent)
        if st is None:
            return
        if st.last is not None:
            gap = t - st.last
            if gap > st.longest_gap:
                st.longest_gap = gap
            if gap > self.bcfg.missing_after:
                st.ended_gap = gap
        else:
            st.first = t
        st.last = t
        st.received += 1
        if not self._first_pose.is_set():
            self._first_pose.set()
        p = (float(position[0]), float(position[1]), float(position[2]))
        if self.bcfg.noise > 0:
            p = tuple(float(c) for c in np.asarray(p) + self._rng.normal(0.0, self.bcfg.noise, 3))
        if self._delay_q is not None:
            self._delay_q.put(_Delayed(t + self.bcfg.latency, agent, t, p, tuple(quaternion)))
            return
        self._publish(agent, t, p, quaternion)

    def _publish(self, agent: int, t: float, p: tuple, quaternion) -> None:
        st = self.stats.bodies[agent]
        try:
            data = encode_mocap(agent, self._seq[agent], self.clock(), self.frame, t, p, quaternion)
        except wire.WireError as exc:
            st.invalid += 1
            now = time.monotonic()
            if now - self._invalid_logged >= LOG_INTERVAL:
                self._invalid_logged = now
                log.warning("agent %d (%s): pose not published: %s", agent, st.label, exc)
            return
        self._seq[agent] = (self._seq[agent] + 1) & 0xFFFFFFFF
        self.transport.publish(self._keys[agent], data)
        st.published += 1
        self.stats.latency.append(self.clock() - t)

    # ---------------------------------------------------------------- threads

    def _run_source(self) -> None:
        try:
            self.source.run(self, self._stop)
        except BaseException as exc:  # noqa: BLE001 - reported by the loop, which exits 1
            if not self._stop.is_set():
                self._source_error = exc
                log.debug("source thread failed", exc_info=True)
        finally:
            self._source_done.set()

    def _run_delay(self) -> None:
        q = self._delay_q
        assert q is not None
        while not self._stop.is_set():
            try:
                d = q.get(timeout=0.1)
            except queue.Empty:
                continue
            wait = d.due - self.clock()
            if wait > 0 and self._stop.wait(wait):
                q.put(d)
                break
            self._publish(d.agent, d.t, d.position, d.quaternion)
        self.stats.dropped_at_exit = q.qsize()

    def _start_threads(self) -> None:
        targets = [("source", self._run_source)] + ([("delay", self._run_delay)] if self._delay_q else [])
        for name, fn in targets:
            th = threading.Thread(target=fn, name=f"mocap-bridge-{name}", daemon=True)
            th.start()
            self._threads.append(th)

    def _stop_threads(self) -> None:
        self._stop.set()
        self.source.close()
        for th in self._threads:
            th.join(1.0)
        if self._threads and self._threads[0].is_alive():
            # blocked inside the source's library call (no frame arrives): let it be, never free it under it
            log.warning("the %s source did not stop within 1 s; leaving its thread", self.source.describe())
            keep_forever(self.source)

    # ---------------------------------------------------------------- monitor (loop thread)

    def check_missing(self, now: float) -> None:
        after = self.bcfg.missing_after
        for st in self.stats.bodies.values():
            last = st.last if st.last is not None else self.stats.started
            if st.missing_since is None:
                if now - last > after:
                    st.missing_since = last
                    st.episodes += 1
                    st.logged_missing = now - st.last_log >= LOG_INTERVAL
                    if st.logged_missing:
                        st.last_log = now
                        more = f"; {st.suppressed} more episodes not logged" if st.suppressed else ""
                        st.suppressed = 0
                        seen = "" if st.last is not None else " (never seen" + (
                            f"; the source has {d}" if (d := self.source.diagnose()) else "") + ")"
                        log.warning("agent %d (%s) missing: no pose for %.1f s%s%s", st.agent, st.label,
                                    now - last, seen, more)
                    else:
                        st.suppressed += 1
            elif st.last is not None and st.last > st.missing_since:
                if st.logged_missing:
                    log.info("agent %d (%s) back after %.2f s", st.agent, st.label, st.ended_gap)
                st.missing_since = None

    # ---------------------------------------------------------------- lifecycle

    async def run(self, duration: float | None = None) -> int:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                loop.add_signal_handler(sig, stop.set)
            except (NotImplementedError, RuntimeError):  # not the main thread
                pass
        from ..transport.base import TransportError

        try:
            log.info("mocap bridge: %s -> %s/mocap/<id>, frame %s", self.source.describe(), self.prefix,
                     self.frame.name)
            for b in self.source.bodies:
                log.info("agent %d <- %s", b.agent, b.label)
            if not await self._until(loop.run_in_executor(None, self.source.open), stop):
                return 0
            try:
                await self.transport.start()
            except TransportError as exc:
                raise BridgeError(str(exc)) from None
            self.stats.started = self.clock()
            gc.collect()
            gc.freeze()  # start-up objects (modules, config, zenoh, numpy) leave the collector's scans: shorter pauses
            self._start_threads()
            give_up = loop.time() + self.bcfg.connect_timeout
            while not self._first_pose.is_set() and loop.time() < give_up and self._source_error is None:
                if stop.is_set():
                    return 0
                await asyncio.sleep(0.02)
            if not self._first_pose.is_set():
                if self._source_error is not None:
                    raise BridgeError(f"{self.source.describe()}: {self._source_error}")
                d = self.source.diagnose()
                raise BridgeError(f"{self.source.describe()}: no pose of any agent's body within "
                                  f"{self.bcfg.connect_timeout:g} s (mocap.bridge.connect_timeout)"
                                  + (f"; {d}" if d else ""))
            log.info("first pose after %.2f s", self.clock() - self.stats.started)
            end = None if duration is None else loop.time() + duration
            while not stop.is_set():
                if self._source_error is not None:
                    log.error("%s failed: %s", self.source.describe(), self._source_error)
                    return 1
                if self._source_done.is_set():
                    log.info("%s ended", self.source.describe())
                    break
                self.check_missing(self.clock())
                self.heartbeat.tick()
                timeout = MONITOR_PERIOD if end is None else min(MONITOR_PERIOD, end - loop.time())
                if timeout <= 0:
                    break
                try:
                    await asyncio.wait_for(stop.wait(), timeout)
                except (asyncio.TimeoutError, TimeoutError):
                    pass
            return 0
        finally:
            self._stop.set()
            await loop.run_in_executor(None, self._stop_threads)
            await self.transport.close()
            for sig in (signal.SIGTERM, signal.SIGINT):
                try:
                    loop.remove_signal_handler(sig)
                except (NotImplementedError, RuntimeError):
                    pass

    async def _until(self, fut, stop: asyncio.Event) -> bool:
        """Wait for ``fut`` unless ``stop`` comes first (then close the source to end it; False)."""
        waiter = asyncio.ensure_future(stop.wait())
        try:
            done, _ = await asyncio.wait({fut, waiter}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            waiter.cancel()
        if fut in done:
            fut.result()  # raises what open() raised
            return True
        self.source.close()
        try:
            await asyncio.wait_for(asyncio.shield(fut), 2.0)
        except BaseException:  # noqa: BLE001 - shutting down anyway
            pass
        return False

    # ---------------------------------------------------------------- report

    def report(self) -> dict:
        rate = self.source.nominal_rate
        lat = self.stats.latency
        elapsed = max(0.0, self.clock() - self.stats.started)
        p50, p99 = _percentile(lat, 50), _percentile(lat, 99)
        return {
            "source": self.source.describe(), "frame": self.frame.name, "duration_s": round(elapsed, 3),
            "frames": self.stats.frames if rate is None else None,
            "bodies": [st.as_dict(self.stats.frames, rate) for st in self.stats.bodies.values()],
            "latency_ms": {"p50": None if p50 is None else p50 * 1e3, "p99": None if p99 is None else p99 * 1e3,
                           "n": len(lat)},
            "dropped_at_exit": self.stats.dropped_at_exit,
            "publish_errors": getattr(self.transport, "stats", {}).get("publish_errors", 0),
        }


def encode_mocap(sender: int, seq: int, send_time: float, frame: wire.Frame, meas_time: float, position,
                 quaternion) -> bytes:
    """What ``wire.Mocap(...).encode()`` gives for a pose (its quaternion normalised first), in one
    struct call and a few checks instead of the general validation: a bridge publishes hundreds of
    these a second. Raises :class:`wire.WireError` for a pose the format cannot carry."""
    w, x, y, z = (float(c) for c in quaternion)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not (math.isfinite(n) and n > 1e-6):
        raise wire.WireError("quaternion", f"quaternion {(w, x, y, z)} is not a rotation")
    px, py, pz = position
    lim = wire.POSITION_LIMIT_M
    if not (-lim <= px <= lim and -lim <= py <= lim and -lim <= pz <= lim):  # NaN fails too
        raise wire.WireError("range", f"position {tuple(position)} is outside +-{lim:g} m")
    if not (0.0 < meas_time <= wire.TIME_LIMIT_S and 0.0 < send_time <= wire.TIME_LIMIT_S):
        raise wire.WireError("range", f"times {meas_time!r}, {send_time!r} are not on the swarm clock")
    return MOCAP_STRUCT.pack(wire.MAGIC, wire.VERSION, int(wire.Kind.MOCAP), sender, seq, send_time, int(frame),
                             meas_time, px, py, pz, w / n, x / n, y / n, z / n)


def report_lines(r: dict) -> list[str]:
    frames = "" if r["frames"] is None else f", {r['frames']} frames"
    lines = [f"mocap-bridge: {r['duration_s']:.1f} s from {r['source']}{frames}, published in {r['frame']}"]
    for b in r["bodies"]:
        lost = 100.0 * b["lost"] / b["expected"] if b["expected"] else 0.0
        lines.append(f"  agent {b['agent']} ({b['body']}): expected {b['expected']}, received {b['received']}, "
                     f"published {b['published']}, lost {lost:.1f} %, invalid {b['invalid']}, "
                     f"missing {b['missing_episodes']}x, longest gap {b['longest_gap_s']:.3f} s")
    lat = r["latency_ms"]
    if lat["n"]:
        lines.append(f"  capture-to-publish latency p50 {lat['p50']:.3f} ms, p99 {lat['p99']:.3f} ms "
                     f"({lat['n']} poses)")
    if r["dropped_at_exit"] or r["publish_errors"]:
        lines.append(f"  dropped at exit {r['dropped_at_exit']}, publish errors {r['publish_errors']}")
    return lines


_KEPT: list = []


def keep_forever(obj) -> None:
    """Never free ``obj`` (a library object a stuck thread may still be inside), not even at exit."""
    _KEPT.append(obj)
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(obj))


def build(cfg: SwarmConfig, source: str | None = None, connect: list[str] | None = None):
    """(bridge, transport) for a config; BridgeError for a mapping or source it cannot use."""
    from ..ctl import _transport
    from ..security import MOCAP_BRIDGE

    name = source or cfg.mocap.bridge.source
    if source and source != cfg.mocap.bridge.source:
        cfg = cfg.model_copy(update={"mocap": cfg.mocap.model_copy(
            update={"bridge": cfg.mocap.bridge.model_copy(update={"source": source})})})
    cls = source_class(name)
    src = cls(cfg, cls.resolve(cfg))
    tr = _transport(cfg, connect, MOCAP_BRIDGE)
    return Bridge(cfg, src, tr), tr


def run_bridge(cfg: SwarmConfig, *, source: str | None = None, duration: float | None = None,
               connect: list[str] | None = None, stats_path: str | None = None) -> int:
    """Entry point of ``companion mocap-bridge``: 0 after a signal or ``duration``, 2 when the bridge
    cannot run (one line on stderr), 1 when the source fails while running."""
    from ..logsetup import setup_logging

    setup_logging(cfg.logging.level, agent_id=None)
    try:
        bridge, _ = build(cfg, source, connect)
    except BridgeError as exc:
        return _fail(exc)
    try:
        rc = asyncio.run(bridge.run(duration))
    except BridgeError as exc:
        return _fail(exc)
    r = bridge.report()
    for line in report_lines(r):
        print(line, flush=True)
    if stats_path:
        Path(stats_path).write_text(json.dumps(r, indent=2))
    return rc


def _fail(exc: BridgeError) -> int:
    import sys

    print(f"companion: error: mocap-bridge: {exc}", file=sys.stderr, flush=True)
    return 2
