"""The flight daemon: ``companion --id N --config swarm.yaml``: one agent's flight, tick by tick.

The runtime (companion.runtime) composes its drivers and runs it; the state
machine alone changes flight state. Each tick k of the swarm clock
(t_k = epoch + k T, companion.loop):

1. fire the events raised since the last tick (commands, signals, the
   watchdog) and the state machine's timers;
2. read the mocap pose and the vehicle's state and turn them into events
   (companion.events: mocap, link, takeover, geofence, network, ground);
3. publish this agent's STATE for sample k (companion.telemetry);
4. in FORMATION: wait up to ``gather`` for the in-neighbours' sample k and
   compute protocol (5) (companion.controller); in the other streaming
   phases a hold; clamp the setpoint to safety.max_* and send it;
5. check separation and the peers (PeerHold), record the tick, kick the
   watchdog thread (companion.actions), publish HEALTH once a second.

Network input never raises into the loop (companion.intake); an unexpected
error in a tick is logged and makes the state machine land.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time

import numpy as np

from . import events, runtime
from . import statemachine as S
from .actions import Watchdog, after, carry_out
from .clock import SwarmClock
from .commands import Commands
from .config import SwarmConfig
from .controller import FormationController
from .estimator import VelocityEstimator
from .intake import NetworkInput
from .loop import TickLoop
from .neighbours import NeighbourTable, gather
from .safety import Geofence, MocapStatus, MocapWatch, clamp_setpoint
from .scenario import build
from .telemetry import ClockView, LoopStats, Telemetry
from .timequality import TimeQualityMonitor
from .vehicle.base import AutopilotMode, Vehicle

log = logging.getLogger("companion")


class Daemon:
    def __init__(self, cfg: SwarmConfig, agent_id: int, *, transport=None, vehicle: Vehicle | None = None,
                 mocap=None, recorder=None, notifier=None, clock=time.time, sleep=time.sleep,
                 gather: float | None = None):
        if not 1 <= agent_id <= cfg.n:
            raise ValueError(f"--id {agent_id} is not one of the config's agents 1..{cfg.n}")
        self.cfg, self.id, self.i = cfg, agent_id, agent_id - 1
        self.sc = build(cfg)
        self.T, self.dim = cfg.T, cfg.axes
        self.prefix = cfg.transport.key_prefix or cfg.swarm
        self.clock = SwarmClock(cfg.T, 0.0, clock)
        self.now = clock
        self.gather = 0.2 * cfg.T if gather is None else gather
        sf = cfg.safety
        # delays.inject: tau_ij of the config on top of the link's own delay (the paper's experiment 2)
        self.inject = ({j: int(self.sc.tau[self.i, j - 1]) for j in range(1, cfg.n + 1) if j != agent_id}
                       if cfg.delays.inject else None)
        # a STATE further from the sender's last than it can fly (1.5 x the fastest commanded + 0.2 m) is dropped
        self.neighbours = NeighbourTable(agent_id, cfg.T, cfg.delays.tau_max, sf.neighbour_timeout,
                                         inject=self.inject, max_speed=math.hypot(sf.max_velocity,
                                                                                  sf.max_vertical_velocity))
        self.ctrl = FormationController(cfg, self.sc, agent_id, self.neighbours, self.inject)
        self.input = NetworkInput(cfg.n, agent_id, cfg.T, self.neighbours, self.clock.k_of, self.event,
                                  command_max_age=cfg.security.command_max_age)
        self.drops = self.input.drops
        self.sm = S.FlightStateMachine.from_config(sf, hover_offboard=cfg.vehicle.hover == "offboard")
        self.mocap_watch = MocapWatch(sf.mocap_timeout, sf.mocap_land_after)
        self.sensor_checks = events.SensorChecks(self.mocap_watch, Geofence(sf.geofence.min, sf.geofence.max))
        self.link_checks = events.LinkChecks(sf.neighbour_timeout, sf.ground_timeout, sf.ground_land_after)
        self.separation = events.SeparationCheck(sf.min_separation)
        self.clocks = ClockView(sf.clock_offset_max)
        self.estimator = VelocityEstimator(cfg.mocap.velocity_window, fit=cfg.mocap.velocity_fit)
        self.stats = LoopStats()
        self.transport, self.vehicle, self.mocap = transport, vehicle, mocap
        self.recorder, self.notifier = recorder, notifier
        self.telemetry: Telemetry | None = None
        self.watchdog: Watchdog | None = None
        self.lost = events.NeighbourLoss(sf.neighbour_timeout, self.event)
        self.time_quality = TimeQualityMonitor(sf.clock_sync_check, sf.clock_offset_max)
        self.commands = Commands(cfg, self.ctrl, self.clock, self.clocks, self.time_quality, self.drops, self.post,
                                 self.event)
        self.loop = TickLoop(self.clock, clock, notifier, sleep)
        self._arrived = asyncio.Event()
        self._pending: list[tuple[object, str]] = []  # (event, detail) raised outside the tick
        self.tasks: set[asyncio.Task] = set()
        self._actions: asyncio.Future | None = None  # the last transition's actions (they run in order)
        self.exit_now = asyncio.Event()
        self._last_health = 0.0
        self.signals = 0
        self._clock_unsynced = False  # a peer clock offset beyond safety.clock_offset_warn, at the last HEALTH

    async def run(self) -> int:
        """Open the drivers, tick until the state machine is done, close (companion.runtime): the exit status."""
        return await runtime.run(self)

    # ----------------------------------------------------------- network in
    def on_state(self, key: str, payload: bytes, recv_time: float) -> None:
        if self.input.state(key, payload, recv_time):
            self._arrived.set()

    def on_cmd(self, key: str, payload: bytes, recv_time: float) -> None:
        msg = self.input.command(payload, recv_time)
        if msg is not None and self.commands.handle(msg, self.sm.is_airborne, self.mocap and self.mocap.latest()):
            self._last_health = 0.0  # STATUS_REQUEST: HEALTH at the next tick

    # -------------------------------------------------------- state machine
    def post(self, event, detail: str) -> None:
        """An event for the state machine, fired at the next tick (from callbacks outside the tick)."""
        self._pending.append((event, detail))

    def event(self, kind: str, detail: str, quiet: bool = False) -> None:
        """Something for the log and the record's events."""
        if not quiet:
            log.info("%s: %s", kind, detail)
        if self.recorder is not None:
            self.recorder.event(kind, detail, self.now())

    def fire(self, event, detail: str = "") -> None:
        tr = self.sm.handle(event, self.now())
        if tr is None:
            log.debug("event %s ignored in %s", type(event).__name__, self.sm.phase.name)
            return
        if isinstance(event, S.CmdStart):
            self.ctrl.begin(self.clock.k_of(event.epoch))
        self._apply(tr, detail)

    def _fire_all(self, evs) -> None:
        for ev, detail in evs:
            self.fire(ev, detail)

    def _apply(self, tr, detail: str = "") -> None:
        """Record a transition and carry out its actions on the vehicle."""
        self.event("transition", f"{tr.source.name} -> {tr.target.name}: {tr.reason}"
                    + (f" ({detail})" if detail else ""))
        work = carry_out(tr, self.vehicle, self.sm, altitude=self.ctrl.altitude, clock=self.now,
                         offboard_retries=self.cfg.vehicle.offboard_retries, post=self.post, event=self.event)
        urgent = S.Action.KILL in tr.actions  # a kill waits for nothing
        self._actions = self.spawn(work if urgent else after(self._actions, work))

    def spawn(self, coro) -> asyncio.Future:
        t = asyncio.ensure_future(coro)
        self.tasks.add(t)
        t.add_done_callback(self.tasks.discard)
        return t

    # ----------------------------------------------------------------- tick
    async def tick(self, k: int, late: float) -> None:
        t_tick, now, cfg, ctrl = self.clock.t_of(k), self.now(), self.cfg, self.ctrl
        cpu0 = time.thread_time()  # compute's wall time less its CPU time is the time the host gave to others
        self.stats.missed = self.loop.missed
        pending, self._pending = self._pending, []
        self._fire_all(pending)
        tr = self.sm.tick(now)  # timers inside the state machine (hold_before_land)
        if tr is not None:
            self._apply(tr)
        if self.watchdog is not None and self.watchdog.fired:
            self.watchdog.fired = 0
            self.fire(S.LoopStalled(), "the watchdog had to send a safe setpoint")
        pose, vs = self.mocap.latest(), self.vehicle.state()
        fresh = pose is not None and now - pose.meas_time <= cfg.safety.mocap_timeout
        if fresh:
            self.estimator.update(pose.meas_time, pose.position)
        self._fire_all(self.sensor_checks.derive(self.sm, now, pose if fresh else None, vs, ctrl.ground_z))
        self._fire_all(self.link_checks.derive(self.neighbours.all_silent(now), self.input.ground_heard, now))
        p3, v3 = vs.position, vs.velocity
        v_measured = True
        if fresh:
            p3 = pose.position
            if cfg.mocap.velocity_source == "vehicle":
                v3 = vs.velocity
            else:
                v3 = pose.velocity if pose.velocity is not None else self.estimator.velocity()
                v_measured = v3 is not None
                v3 = np.zeros(3) if v3 is None else v3
            self.telemetry.state(k, pose.meas_time, p3, v3, self.sm.phase.flight_mode, self.flags())
        out, setpoint, tick_info, waited = self.sm.output, None, {}, 0.0
        if out == S.Output.STREAM_FORMATION and fresh and ctrl.k0 is not None and k >= ctrl.k0:
            if self.gather > 0:
                g0, gcpu0 = self.now(), time.thread_time()
                await gather(self.neighbours, ctrl.in_neighbours(k - ctrl.k0), k, t_tick + self.gather, self.now,
                             self._arrived)
                waited = self.now() - g0
                cpu0 += time.thread_time() - gcpu0  # the other callbacks the loop ran meanwhile are not the tick's
                self.stats.gather.append(waited)
            setpoint, tick_info, edges = ctrl.formation_setpoint(k, p3, v3, now, vs.velocity, v_measured)
            self.lost.update(edges)
            # axes = 2: a peer on the ground counts at ground level, so that flying over a landed one is no violation
            own, positions = self.neighbours.obstacles(now, p3, self.dim, float(p3[2]) - ctrl.ground_z)
            for ev, detail in self.separation.derive(own, positions):
                self.post(ev, detail)
        elif out in (S.Output.STREAM_FORMATION, S.Output.STREAM_HOLD) and fresh:
            setpoint = ctrl.hold_setpoint(p3, latch=vs.mode == AutopilotMode.OFFBOARD, v3=v3, v_vehicle=vs.velocity,
                                          climb=self.sm.after_takeoff)
        else:
            ctrl.idle()
        if setpoint is not None:
            v_sp, a_sp, clamped = clamp_setpoint(*setpoint, cfg.safety)
            a_sp = None if cfg.vehicle.setpoint_mode == "velocity" else a_sp
            self.vehicle.set_setpoint(v_sp, a_sp, cfg.vehicle.yaw_deg)
            self.stats.latency.append(self.now() - pose.recv_time)
            tick_info["setpoint"] = {"v": v_sp, "a": a_sp, "clamped": clamped}
        # after this tick's setpoint, so that its edges have logged a lost neighbour
        self._fire_all(events.peer_hold(self.sm, ctrl.k0 is not None and k >= ctrl.k0, now, self.link_checks.network.on,
                                        lambda: self.neighbours.out_of_formation(now), cfg.safety.neighbour_timeout))
        if self.watchdog is not None:
            self.watchdog.kick(streaming=setpoint is not None)
        self.stats.ticks += 1
        self.stats.lateness.append(late)
        compute = self.now() - now - waited  # the tick's own time: waking to here, less the gather wait
        cpu = time.thread_time() - cpu0
        self.stats.compute.append(compute)
        self.stats.cpu.append(cpu)
        if self.recorder is not None:
            self.recorder.tick(k=k, t=t_tick, mode=self.sm.phase.name,
                               own={"p": p3, "v": v3, "meas_time": pose.meas_time if pose else None},
                               vehicle={"p": vs.position, "v": vs.velocity, "mode": vs.mode.value},
                               timing={"wake_late_ms": late * 1e3, "compute_ms": compute * 1e3,
                                       "gather_ms": waited * 1e3, "cpu_ms": cpu * 1e3,
                                       "mocap_age_ms": (now - pose.meas_time) * 1e3 if pose else None},
                               **tick_info)
        if now - self._last_health >= 1.0:
            self._last_health = now
            self._publish_health(k)

    def flags(self):
        """HEALTH/STATE flags (companion.telemetry) from the state machine and the daemon's own checks."""
        return self.telemetry.flags(self.sm.health_flags, mocap_ok=self.mocap_watch.status_now == MocapStatus.OK,
                                    neighbour_lost=bool(self.lost.lost), stats=self.stats,
                                    clock_bad=self._clock_unsynced or self.time_quality.bad() is not None)

    def _publish_health(self, k: int) -> None:
        self._clock_unsynced = abs(self.clocks.worst()) > self.cfg.safety.clock_offset_warn
        active, ctrl = set(), self.ctrl
        if ctrl.k0 is not None and self.sm.phase == S.Phase.FORMATION:
            active = {e.j for e in self.neighbours.edges(k, ctrl.in_neighbours(k - ctrl.k0), self.now()) if e.used}
        edges = list(self.neighbours.stats(k, active))
        s = self.telemetry.health(self.sm.phase.flight_mode, self.flags(), self.stats, self.clocks.worst(), edges)
        if self.recorder is not None:
            self.recorder.health({**s, "drops": self.drops.as_dict(), "phase": self.sm.phase.name,
                                  "state_decodes": self.input.decoded,
                                  "clock_offsets": self.clocks.as_record(), "edges": [e.__dict__ for e in edges]},
                                 self.now())
        if self.notifier is not None:
            self.notifier.status(f"{self.sm.phase.name} k={k} jitter_p99={s['jitter_ms']['p99']:.2f}ms")


def run_daemon(cfg: SwarmConfig, agent_id: int, **kwargs) -> int:
    """Entry point: build the daemon from the config and run it to the end."""
    from .logsetup import setup_logging
    from .sdnotify import SdNotifier

    setup_logging(cfg.logging.level, agent_id=agent_id)
    recorder = kwargs.pop("recorder", None)
    config_text = kwargs.pop("config_text", None)  # for the record only (with logging.record: false, unused)
    if recorder is None and cfg.logging.record:
        from .record import open_flight_record

        recorder = open_flight_record(cfg, agent_id, config_text)
    forced = kwargs.pop("forced", None) or []
    offset = cfg.sim.clock_offsets.get(agent_id)  # sim vehicles only (config check): a badly synced drone
    if offset is not None and "clock" not in kwargs:
        log.warning("sim.clock_offsets: this daemon's clock runs %+.3f s off true time", offset)
        kwargs["clock"] = lambda: time.time() + offset
    daemon = Daemon(cfg, agent_id, recorder=recorder, notifier=SdNotifier(), **kwargs)
    for reason in forced:  # --force: flying a config that 'companion check' fails; say so as loudly as we can
        log.error("--force: flying a config that fails the start-up check: %s", reason)
        if recorder is not None:
            recorder.event("forced", reason, time.time())
    return asyncio.run(daemon.run())
