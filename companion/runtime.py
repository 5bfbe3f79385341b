"""The runtime: composes a daemon's drivers, runs its loop to the end, and closes everything.

``open_drivers`` builds what the caller did not pass in (companion.drivers:
transport, vehicle, mocap), subscribes the daemon to its keys, connects the
vehicle, starts the clock sync, the time-quality monitor and the watchdog
thread, and reports the vehicle's preflight checks. ``run`` installs the
signal handlers (the first SIGTERM/SIGINT lands: Shutdown; a second one
exits at once only on the ground), ticks the daemon (companion.loop) until
the state machine says it is done, and closes every part whatever one of
them does. A start-up failure is one log line and an exit status: 2 for a
missing or foreign key (security.SecurityError: no restart can help), 1
otherwise.
"""

from __future__ import annotations

import asyncio
import gc
import json
import logging
import math
import signal
import time

import numpy as np

from . import drivers, security
from . import keys as K
from . import statemachine as S
from .actions import Watchdog
from .ratelimit import RateLimiter
from .telemetry import Telemetry
from .vehicle import faults as sim_faults

log = logging.getLogger("companion")


class ForwardGate:
    """Which mocap poses go on to the autopilot: at most ``hz`` a second on average, by the poses' own
    measurement times. A token bucket with one pose of slack, so that poses coming at ``hz`` with jitter
    (SITL's 50 Hz truth arrives 16-24 ms apart) all pass; a fixed 18 ms minimum gap between poses passed
    only 43 of them a second there. A clock that steps back starts afresh."""

    def __init__(self, hz: float):
        self.hz = float(hz)
        self._last = -math.inf
        self._restart()

    def _restart(self) -> None:
        self._bucket = RateLimiter(self.hz, 2.0, max_keys=1)

    def allow(self, t: float) -> bool:
        if t < self._last:
            self._restart()
        self._last = t
        return self._bucket.allow(None, t)


async def open_drivers(d) -> None:
    cfg = d.cfg
    if d.transport is None:
        d.transport = drivers.make_transport(cfg, d.id, d.now)
    if cfg.security.enabled and d.input.verifier is None:  # only the ground's signed commands are obeyed
        d.input.verifier = security.CommandVerifier(cfg.security.keys, d.prefix, cfg.security.command_max_age)
    if d.vehicle is None:
        home = np.zeros(3)
        home[: d.dim] = d.sc.p0[d.i][: d.dim]
        d.vehicle = drivers.make_vehicle(cfg, d.id, home, d.now)
    if d.mocap is None:
        forward = None if cfg.vehicle.mocap_forward == "none" else d.vehicle.forward_mocap
        gate = ForwardGate(cfg.vehicle.mocap_forward_hz)
        with_velocity = cfg.vehicle.mocap_forward == "vision_odometry"

        def on_pose(pose) -> None:  # every pose, at the mocap rate, into the velocity fit (the tick sees the newest)
            d.estimator.update(pose.meas_time, pose.position)
            if forward is not None and gate.allow(pose.meas_time):
                if with_velocity:
                    forward(pose, d.estimator.velocity())
                else:
                    forward(pose)

        d.mocap = drivers.make_mocap(cfg, d.id, d.vehicle, d.transport, d.drops, d.now, on_pose)
    d.telemetry = Telemetry(d.transport, d.prefix, d.id, d.dim, clock=d.now, on_error=d.event)
    await d.transport.start()
    if cfg.transport.subscribe == "all":
        d.transport.subscribe_others(K.all_states(d.prefix), d.on_state, latest=True)  # not our own STATE back
    else:  # only whom protocol (5) uses (docs/daemon.md, Traffic)
        for j in d.ctrl.schedule_in_neighbours():
            d.transport.subscribe(K.state(d.prefix, j), d.on_state, latest=True)
    d.transport.subscribe(K.cmd(d.prefix), d.on_cmd)
    d.transport.subscribe(K.ground(d.prefix), d.input.ground)
    await d.mocap.start()
    await d.vehicle.connect(cfg.vehicle.connect_timeout)
    from .timesync import ClockSync

    d.clocks.sync = ClockSync(d.transport, d.prefix, d.id, clock=d.now, warn_offset=cfg.safety.clock_offset_warn,
                              max_round_trip=cfg.safety.clock_max_round_trip)
    d.clocks.sync.serve()
    d.spawn(d.clocks.sync.run(clock_peers(cfg, d.id, d.ctrl), period=2.0))
    d.spawn(d.time_quality.run())  # chrony's (or the kernel's) view of this clock (docs/deploy.md)
    sim_faults.attach(d.transport, d.prefix, d.id, d.vehicle, d.mocap, d.event)
    d.watchdog = Watchdog(d.vehicle, cfg.safety.watchdog_timeout)
    d.watchdog.start()
    try:  # report what matters on the autopilot (parameters are read, never written)
        for name, ok, detail in await d.vehicle.preflight():
            (log.info if ok else log.warning)("preflight %s: %s", name, detail)
            d.event("preflight", f"{'ok' if ok else 'CHECK'} {name}: {detail}")
    except Exception as exc:  # a failed check is reported, not fatal
        log.warning("preflight check failed: %s", exc)


async def close_drivers(d) -> None:
    d.input.drop_log.flush(log, d.now(), force=True)
    if d.watchdog is not None:
        d.watchdog.stop()
    for t in list(d.tasks):
        t.cancel()
    for part in (d.mocap, d.vehicle, d.transport):
        if part is not None:
            try:
                await part.close()
            except Exception:  # closing must finish whatever one part does
                log.exception("closing %s failed", type(part).__name__)
    if d.recorder is not None:
        d.recorder.close()


def on_signal(d) -> None:
    d.signals += 1
    d.post(S.Shutdown(), "signal")
    if d.signals > 1 and not d.sm.is_airborne:
        d.exit_now.set()


async def run(d) -> int:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        try:
            loop.add_signal_handler(sig, on_signal, d)
        except (NotImplementedError, RuntimeError):  # not the main thread (tests)
            pass
    try:
        await open_drivers(d)
    except Exception as exc:
        log.error("start-up failed: %s", exc)
        await close_drivers(d)
        return 2 if isinstance(exc, security.SecurityError) else 1
    gc.collect()
    gc.freeze()  # start-up objects (modules, config, numpy) leave the collector's scans: shorter pauses
    pauses = GcPauses().install()
    d.loop.ready(f"agent {d.id} ticking at {1 / d.T:g} Hz")
    d.stats.started = d.now()
    try:
        await d.loop.run(d.tick, lambda exc, why: d.fire(S.Error(str(exc)), why),
                         lambda: d.input.drop_log.flush(log, d.now()),  # the summary of a flood that has stopped
                         lambda: d.exit_now.is_set() or d.sm.wants_exit)
    finally:
        if d.notifier is not None:
            d.notifier.stopping("landing done, closing")
        await close_drivers(d)
        pauses.remove()
    elapsed = d.now() - d.stats.started
    log.info("exit: %s", json.dumps({**d.stats.summary(), "state_decodes": d.input.decoded,
                                     "state_decodes_per_s": d.input.decoded / elapsed if elapsed > 0 else 0.0,
                                     "loop_stalls": d.watchdog.stalls if d.watchdog is not None else 0,
                                     "gc": pauses.summary()}))
    return 0


CLOCK_PEERS_MIN = 3  # a clock vote (own skew: more than half the peers see it) needs a few voices


def clock_peers(cfg, agent_id: int, ctrl) -> list[int]:
    """The peers whose clocks this agent measures. Every other agent with ``transport.subscribe: all``;
    with ``neighbours``, the schedule's in- and out-neighbours (whose STATEs it uses, who use its), made
    up to CLOCK_PEERS_MIN by the lowest other ids: at N = 32 polling all 31 peers every 2 s was half of
    the swarm's time-sync traffic for nothing the agent used."""
    others = [a.id for a in cfg.agents if a.id != agent_id]
    if cfg.transport.subscribe == "all":
        return others
    near = set(ctrl.schedule_in_neighbours()) | set(ctrl.schedule_out_neighbours())
    for j in others:
        if len(near) >= min(CLOCK_PEERS_MIN, len(others)):
            break
        near.add(j)
    return sorted(near)


class GcPauses:
    """The garbage collector's runs and their longest pause (for the exit line): whether gc is what
    stalls a loop."""

    def __init__(self, clock=time.perf_counter) -> None:
        self.clock, self.runs, self.max_s, self.total_s, self._t0 = clock, 0, 0.0, 0.0, None

    def __call__(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t0 = self.clock()
        elif self._t0 is not None:
            dt = self.clock() - self._t0
            self.runs, self.total_s, self.max_s, self._t0 = self.runs + 1, self.total_s + dt, max(self.max_s, dt), None

    def install(self) -> GcPauses:
        gc.callbacks.append(self)
        return self

    def remove(self) -> None:
        if self in gc.callbacks:
            gc.callbacks.remove(self)

    def summary(self) -> dict:
        return {"runs": self.runs, "max_ms": self.max_s * 1e3, "total_ms": self.total_s * 1e3}
