"""The flight daemon: ``companion --id N --config swarm.yaml``.

The runtime composes the drivers (transport, vehicle, mocap) with the pure
core; it owns time, the flight state machine and safety. Each tick k of the
swarm clock (t_k = epoch + k T):

1. read the newest mocap pose, estimate the velocity, check mocap freshness,
   the vehicle's link and mode (pilot takeover), the geofence;
2. publish this agent's STATE for sample k;
3. in FORMATION: wait up to ``gather`` for the in-neighbours' sample k, then
   take for each in-edge of G(kappa) the newest sample x_j(k - tau_ij) (with
   ``delays.inject``, the newest at least the configured tau_ij old), form
   eps_j = x_j - h_j at the sender's own sample, and compute u_i with the
   core's protocol (5); send v_i + T u_i with u_i as feed-forward;
4. in the other phases: what the state machine's phase asks for (stream a
   hold setpoint, nothing, ...);
5. record the tick, kick the watchdogs.

A watchdog thread sends a zero-velocity setpoint if the loop stalls (MAVSDK
re-sends the last setpoint by itself, which would otherwise keep a stalled
vehicle flying its last command). Network input never raises into the loop;
an unexpected error in a tick is logged and makes the state machine land.
"""

from __future__ import annotations

import asyncio
import gc
import json
import logging
import math
import signal
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from . import keys, security, wire
from . import statemachine as S
from .clock import SwarmClock, Ticker
from .config import SwarmConfig
from .core.formation import Formation, FormationSequence, sample, started_formation
from .core.protocol import agent_input
from .core.reference import anchor, reference_step, tracking_setpoint
from .estimator import VelocityEstimator
from .logsetup import DropLog
from .neighbours import NeighbourTable
from .ratelimit import for_period as input_rate_limiter
from .safety import Geofence, MocapStatus, MocapWatch, SeparationMonitor, clamp_setpoint
from .safety import Watchdog as StallTimer
from .scenario import build, build_formation
from .vehicle.base import AutopilotMode, Vehicle, VehicleError

log = logging.getLogger("companion")

HEIGHT_P = 1.0  # height hold for axes = 2: v_z = HEIGHT_P (z_ref - z)
HOLD_I_MAX = 0.3  # m/s: the most the hover's integral term (and its velocity-bias correction) may add
HOLD_BIAS_TAU = 0.1  # s: low-pass of the autopilot's velocity-estimate bias the hover corrects
GROUND_ID = 0  # the ground station's sender id
GROUND_Z_MAX = 1.5  # m: a ground level measured beyond this before take-off is not trusted
PEER_START_GRACE = 2.0  # s after entering FORMATION before a peer still out of it makes this agent hover (PeerHold)
_REFUSED = {  # security.CommandVerifier's reasons, for the log
    "unsigned": "not signed",
    "bad_signature": "the signature is not the ground's",
    "replayed": "an old command replayed (its counter is not above the last obeyed)",
    "stale": "its signature time is too far from this agent's clock",
}
DROP_LOG_S = 1.0  # s: dropped input is logged once per reason, then summed up once per kind, in this time
TAKEOVER_SETTLE = 2.0  # s after a mode command before a different autopilot mode counts as a takeover


@dataclass
class LoopStats:
    lateness: deque = field(default_factory=lambda: deque(maxlen=1200))  # s
    compute: deque = field(default_factory=lambda: deque(maxlen=1200))  # s
    latency: deque = field(default_factory=lambda: deque(maxlen=1200))  # mocap received -> setpoint out, s
    ticks: int = 0
    missed: int = 0
    started: float = 0.0

    @staticmethod
    def pct(d, q) -> float:
        return float(np.percentile(np.asarray(d), q)) if d else float("nan")

    def summary(self) -> dict:
        ms = 1e3
        return {
            "ticks": self.ticks, "missed_deadlines": self.missed,
            "jitter_ms": {"p50": self.pct(self.lateness, 50) * ms, "p99": self.pct(self.lateness, 99) * ms,
                          "max": (max(self.lateness) * ms) if self.lateness else float("nan")},
            "compute_ms": {"p50": self.pct(self.compute, 50) * ms, "p99": self.pct(self.compute, 99) * ms},
            "mocap_to_setpoint_ms": {"p50": self.pct(self.latency, 50) * ms, "p99": self.pct(self.latency, 99) * ms},
        }


class Watchdog(threading.Thread):
    """Sends the vehicle a safe setpoint from its own thread if the loop stops ticking.

    The timing is safety.Watchdog's; this thread only polls it and, while the
    daemon streams, re-sends a zero-velocity setpoint every ``timeout`` of a stall."""

    def __init__(self, vehicle: Vehicle, timeout: float, clock=time.monotonic):
        super().__init__(name="companion-watchdog", daemon=True)
        self.vehicle, self.timeout, self.clock = vehicle, timeout, clock
        self.timer = StallTimer(timeout, start=clock())
        self.armed = False  # only while the daemon streams setpoints
        self.fired = 0
        self._stop = threading.Event()

    def kick(self, streaming: bool) -> None:
        self.timer.kick(self.clock())
        self.armed = streaming

    def run(self) -> None:
        while not self._stop.wait(self.timeout / 2):
            now = self.clock()
            if self.armed and self.timer.expired(now):
                stalled = self.timer.age(now)
                try:
                    self.vehicle.safe_setpoint_threadsafe()
                except Exception:  # pragma: no cover - last line of defence
                    log.exception("watchdog could not send the safe setpoint")
                if self.fired == 0:
                    log.error("control loop stalled for %.0f ms: zero-velocity setpoint sent", stalled * 1e3)
                self.fired += 1
                self.timer.kick(now)  # re-send every timeout while stalled

    def stop(self) -> None:
        self._stop.set()


class Daemon:
    def __init__(self, cfg: SwarmConfig, agent_id: int, *, transport=None, vehicle: Vehicle | None = None,
                 mocap=None, recorder=None, notifier=None, clock=time.time, gather: float | None = None):
        if not 1 <= agent_id <= cfg.n:
            raise ValueError(f"--id {agent_id} is not one of the config's agents 1..{cfg.n}")
        self.cfg, self.id, self.i = cfg, agent_id, agent_id - 1
        self.sc = build(cfg)
        self.T = cfg.T
        self.dim = cfg.axes
        self.prefix = cfg.transport.key_prefix or cfg.swarm
        self.clock = SwarmClock(cfg.T, 0.0, clock)
        self.now = clock
        self.gather = 0.2 * cfg.T if gather is None else gather
        self.formation: Formation = self.sc.formation
        self.k0: int | None = None  # sample at which the formation starts (from START)
        # formation slot of each agent (0-based; START's assign=, else agent i takes slot i): h_i := h_sigma(i)
        self.sigma = np.arange(cfg.n)
        self.slot = self.i  # = sigma[i]: this agent's row of h
        self._start_sigma = self.sigma  # from the START being handled
        self._start_formation: Formation = self.sc.formation  # and the formation it flies
        self.drops = wire.DropCounter()
        self.seq = wire.SeqCounter()
        # delays.inject: tau_ij of the config on top of the link's own delay (the paper's experiment 2)
        self.inject = ({j: int(self.sc.tau[self.i, j - 1]) for j in range(1, cfg.n + 1) if j != agent_id}
                       if cfg.delays.inject else None)
        # a STATE further from the sender's last than it can fly (1.5 x the fastest commanded + 0.2 m) is dropped
        self.neighbours = NeighbourTable(agent_id, cfg.T, cfg.delays.tau_max, cfg.safety.neighbour_timeout,
                                         inject=self.inject,
                                         max_speed=math.hypot(cfg.safety.max_velocity,
                                                              cfg.safety.max_vertical_velocity))
        # per sender (STATE) / claimed ground or not (CMD): 3/T samples a second, a burst of 0.5 s, before decoding
        self._input_limit = input_rate_limiter(cfg.T)
        self._drop_log = DropLog(DROP_LOG_S)  # log lines about dropped network input; self.drops counts each
        self.sm = S.FlightStateMachine.from_config(cfg.safety, hover_offboard=cfg.vehicle.hover == "offboard")
        sf = cfg.safety
        self.geofence = Geofence(sf.geofence.min, sf.geofence.max)
        self.separation = SeparationMonitor(sf.min_separation)
        self.mocap_watch = MocapWatch(sf.mocap_timeout, sf.mocap_land_after)
        self.estimator = VelocityEstimator(cfg.mocap.velocity_window)
        self.stats = LoopStats()
        self.transport = transport
        self.vehicle = vehicle
        self.mocap = mocap
        self.recorder = recorder
        self.notifier = notifier
        self.watchdog: Watchdog | None = None
        self.hold_point: np.ndarray | None = None
        self._hold_integral = np.zeros(3)
        self._hold_bias = np.zeros(3)
        self.tracking = cfg.control.tracking()
        self._ref: tuple[np.ndarray, np.ndarray] | None = None  # control.mode reference: r_i = (p_r, v_r)
        self._ref_integral = np.zeros(self.dim)
        self.altitude = cfg.vehicle.takeoff_altitude
        self.ground_z = 0.0  # z measured on the ground at the take-off command
        self._arrived = asyncio.Event()
        self._pending: list[tuple[object, str]] = []  # (event, detail) raised outside the tick
        self._tasks: set[asyncio.Task] = set()
        self._exit = asyncio.Event()
        self._last_health = 0.0
        self._last_u = np.zeros(self.dim)
        self._signals = 0
        self._lost: set[int] = set()  # in-neighbours whose edge went stale
        self._network_down = False  # every peer silent past the neighbour timeout
        self._ground_heard: float | None = None  # receive time of the last ground heartbeat (None: never)
        self._ground_down = False  # the ground heartbeat, heard before, silent past safety.ground_timeout
        self._clock_unsynced = False  # a peer clock offset beyond safety.clock_offset_warn, at the last HEALTH
        self._verifier: security.CommandVerifier | None = None  # security.enabled: checks the ground's signatures
        self._missed_reported = 0  # missed deadlines at the last HEALTH
        self._h_cache: dict[int, tuple] = {}
        self._takeover_ticks = 0
        self._sep_armed: set[int] = set()
        self.sync = None
        self._last_ping = 0.0
        self._ping_period = 1.0

    # -------------------------------------------------------------- wiring
    def _home(self) -> np.ndarray:
        p = np.zeros(3)
        p[: self.dim] = self.sc.p0[self.i][: self.dim]
        p[2] = 0.0
        return p

    async def _open(self) -> None:
        cfg = self.cfg
        if self.transport is None:
            from .transport.zenoh_transport import for_swarm

            self.transport = for_swarm(cfg, security.drone(self.id), clock=self.now)
        if cfg.security.enabled and self._verifier is None:  # only the ground's signed commands are obeyed
            self._verifier = security.CommandVerifier(cfg.security.keys, self.prefix, cfg.security.command_max_age)
        agent = cfg.agents[self._agent_index()]
        if self.vehicle is None and (agent.vehicle.driver or cfg.vehicle.driver) == "mavsdk":
            from .vehicle.mavsdk_driver import MavsdkVehicle

            self.vehicle = MavsdkVehicle(cfg.vehicle, self.id, connection=agent.vehicle.connection)
        if self.vehicle is None:
            from .vehicle.sim import SimVehicle

            # the ideal plant is exact under a zero-order hold, so it needs no finer step than T
            dt = cfg.T if cfg.vehicle.plant == "ideal" else 0.01
            self.vehicle = SimVehicle(plant=cfg.vehicle.plant, params=cfg.sim.realistic, T=cfg.T, dt=dt,
                                      home=self._home(), seed=cfg.sim.seed + self.id)
        if self.mocap is None:
            from .mocap.sources import SimMocap, VehicleMocap, ZenohMocap

            if cfg.mocap.driver == "sim" and self.vehicle.simulates_mocap:
                self.mocap = SimMocap(self.vehicle, clock=self.now, latency=self.vehicle.measure_latency)
            elif cfg.mocap.driver in ("sim", "vehicle"):  # sim with a simulated PX4 (SITL, stand-in): its estimate
                self.mocap = VehicleMocap(self.vehicle, agent.vehicle.origin, clock=self.now)
            else:
                forward = None if cfg.vehicle.mocap_forward == "none" else self.vehicle.forward_mocap

                def on_pose(pose, forward=forward) -> None:
                    # every pose, at the mocap rate, into the velocity fit (the tick only sees the newest)
                    self.estimator.update(pose.meas_time, pose.position)
                    if forward is not None:
                        forward(pose)

                self.mocap = ZenohMocap(self.transport, self.prefix, self.id, self.drops, clock=self.now,
                                        on_pose=on_pose)
        await self.transport.start()
        self.transport.subscribe(keys.all_states(self.prefix), self._on_state, latest=True)
        self.transport.subscribe(keys.cmd(self.prefix), self._on_cmd)
        self.transport.subscribe(keys.ground(self.prefix), self._on_ground)
        await self.mocap.start()
        await self.vehicle.connect(cfg.vehicle.connect_timeout)
        from .timesync import ClockSync

        self.sync = ClockSync(self.transport, self.prefix, self.id, clock=self.now,
                              warn_offset=cfg.safety.clock_offset_warn,
                              max_round_trip=cfg.safety.clock_max_round_trip)
        self.sync.serve()
        self._spawn(self.sync.run([a.id for a in cfg.agents if a.id != self.id], period=2.0))
        if self.vehicle.faults or self.mocap.faults:  # a simulated vehicle: accept simulated faults
            self.transport.subscribe(keys.sim_fault(self.prefix, self.id), self._on_sim_fault)
        self.watchdog = Watchdog(self.vehicle, cfg.safety.watchdog_timeout)
        self.watchdog.start()
        try:  # report what matters on the autopilot (parameters are read, never written)
            for name, ok, detail in await self.vehicle.preflight():
                (log.info if ok else log.warning)("preflight %s: %s", name, detail)
                self._event("preflight", f"{'ok' if ok else 'CHECK'} {name}: {detail}")
        except Exception as exc:  # a failed check is reported, not fatal
            log.warning("preflight check failed: %s", exc)

    def _ground_level(self) -> float:
        """The height measured on the ground before take-off (0 if unknown or implausible,
        beyond GROUND_Z_MAX): the geofence's and the hover height's z are relative to it."""
        pose = self.mocap.latest() if self.mocap is not None else None
        z = float(pose.position[2]) if pose is not None else 0.0
        if not math.isfinite(z) or abs(z) > GROUND_Z_MAX:
            log.warning("ground level z = %.3f m before take-off is implausible: using 0", z)
            return 0.0
        return z

    def _agent_index(self) -> int:
        return next(m for m, a in enumerate(self.cfg.agents) if a.id == self.id)

    async def _close(self) -> None:
        self._drop_log.flush(log, self.now(), force=True)
        if self.watchdog is not None:
            self.watchdog.stop()
        for t in list(self._tasks):
            t.cancel()
        for part in (self.mocap, self.vehicle, self.transport):
            if part is not None:
                try:
                    await part.close()
                except Exception:  # closing must finish whatever one part does
                    log.exception("closing %s failed", type(part).__name__)
        if self.recorder is not None:
            self.recorder.close()

    # ----------------------------------------------------------- network in
    def _on_state(self, key: str, payload: bytes, recv_time: float) -> None:
        sender = keys.agent_id(key)
        # one bucket per agent of the swarm, one for every other key: a flood is cut before it costs a decode
        if not self._input_limit.allow(("state", sender if sender is not None and 1 <= sender <= self.cfg.n
                                        else None), recv_time):
            self._state_dropped("rate_limited", recv_time, f"from {key}")
            return
        msg, reason, detail = wire.safe_decode_detail(wire.Kind.STATE, payload, expected_id=sender, now=recv_time,
                                                      drops=self.drops)
        if msg is None:
            self._drop_log.drop(log, "STATE", reason, recv_time, "STATE dropped: %s (%s)", detail, key)
            return
        if not 1 <= msg.sender <= self.cfg.n:
            self._state_dropped("unknown_agent", recv_time, f"agent {msg.sender}")
            return
        link = self.neighbours.links.get(msg.sender)
        switches = 0 if link is None else link.track_switches
        why = self.neighbours.accept(msg, recv_time, self.clock.k_of(recv_time))
        if why is None and self.neighbours.links[msg.sender].track_switches > switches:
            self._event("neighbour_new_track", f"agent {msg.sender}: {self.neighbours.recover_after} consistent "
                                               "states in a row implausible against its last: they are its track now")
        if why is not None:
            if why != "own":
                detail = f"agent {msg.sender}, k={msg.k}"
                jump = self.neighbours.links[msg.sender].last_jump if why == "implausible_jump" else None
                if jump is not None:
                    detail += f": {jump[0]:.2f} m from its last state in {jump[1]:.3f} s (at most {jump[2]:.2f} m)"
                self._state_dropped(why, recv_time, detail)
            return
        self._arrived.set()

    def _state_dropped(self, reason: str, now: float, detail: str) -> None:
        self.drops.record(reason)
        self._drop_log.drop(log, "STATE", reason, now, "STATE dropped: %s: %s", reason, detail)

    def _on_ground(self, key: str, payload: bytes, recv_time: float) -> None:
        """The ground heartbeat (HEALTH from sender 0, docs/keys.md): only its arrival time matters."""
        if not self._input_limit.allow(("ground",), recv_time):  # a flood of them costs no decode
            self.drops.record("rate_limited")
            return
        msg, _ = wire.safe_decode(wire.Kind.HEALTH, payload, expected_id=GROUND_ID, now=recv_time, drops=self.drops)
        if msg is not None:
            self._ground_heard = recv_time

    def _on_cmd(self, key: str, payload: bytes, recv_time: float) -> None:
        # before the signature check and the decode: one bucket for what claims to be the ground, one for the rest
        # (only someone who could forge any command can use up the ground's)
        ground = (len(payload) >= wire.HEADER.size and payload[:2] == wire.MAGIC
                  and int.from_bytes(payload[4:6], "little") == GROUND_ID)
        if not self._input_limit.allow(("cmd", ground), recv_time):
            self.drops.record("rate_limited")
            self._drop_log.drop(log, "CMD", "rate_limited", recv_time, "command dropped: rate_limited: more than "
                                "%.0f a second%s", self._input_limit.rate, " claiming the ground" if ground else "")
            return
        if self._verifier is not None:
            body, why = self._verifier.verify(payload, recv_time)
            if body is None:
                if why != "repeat":  # the ground sends each command a few times: the repeats are not news
                    self.drops.record(f"cmd_{why}")
                    self._drop_log.drop(log, "CMD", f"cmd_{why}", recv_time, "command refused: %s (only commands "
                                        "signed by the ground's key, newer than the last, within %.1f s are obeyed)",
                                        _REFUSED[why], self.cfg.security.command_max_age)
                return
            payload = body
        # say what was wrong, e.g. a START whose assign= is not a permutation
        msg, reason, detail = wire.safe_decode_detail(wire.Kind.CMD, payload, now=recv_time, drops=self.drops)
        if msg is None:  # a flood of them costs a line per reason and a summary per DROP_LOG_S; the counters keep each
            self._drop_log.drop(log, "CMD", reason, recv_time, "command dropped: %s", detail)
            return
        if msg.sender != GROUND_ID:
            self.drops.record("cmd_not_from_ground")
            self._drop_log.drop(log, "CMD", "cmd_not_from_ground", recv_time,
                                "command from sender %d ignored: only the ground station (id 0) commands", msg.sender)
            return
        if not msg.addressed_to(self.id):
            return
        C = wire.Command
        if msg.command == C.TAKEOFF:
            self.altitude = msg.arg if msg.arg > 0 else self.cfg.vehicle.takeoff_altitude
            if not self.sm.is_airborne:
                self.ground_z = self._ground_level()
            self._post(S.CmdTakeoff(self.altitude), "ground: takeoff")
        elif msg.command == C.START:
            skew = self._own_clock_skew()
            if skew is not None:
                log.warning("START refused: this agent's clock is %+.3f s off the swarm's (median over its peers; "
                            "safety.clock_offset_max %.3f s): fix its time sync (chrony) first", skew,
                            self.cfg.safety.clock_offset_max)
                self.drops.record("clock_skew")
                return
            slots = msg.assignment
            if slots is not None and len(slots) != self.cfg.n:
                log.warning("START rejected: %s assigns %d slots, the swarm has %d agents", msg.payload, len(slots),
                            self.cfg.n)
                self.drops.record("bad_assignment")
                return
            self._start_sigma = np.arange(self.cfg.n) if slots is None else np.array(slots) - 1
            try:
                self._start_formation = self._entry_formation(msg.hover_positions, self._start_sigma)
            except ValueError as exc:
                log.warning("START rejected: %s", exc)
                self.drops.record("bad_entry")
                return
            self._post(S.CmdStart(msg.epoch), f"ground: start at {msg.epoch:.3f}"
                       + (f", slot {self._start_sigma[self.i] + 1} ({msg.payload})" if slots else ""))
        elif msg.command == C.LAND:
            self._post(S.CmdLand(), "ground: land")
        elif msg.command == C.HOLD:
            self._post(S.CmdHold(), "ground: hold")
        elif msg.command == C.KILL:
            self._post(S.CmdKill(), "ground: kill")
        elif msg.command == C.SET_FORMATION:
            self._set_formation(msg.payload, msg.epoch)
        elif msg.command == C.STATUS_REQUEST:
            self._last_health = 0.0

    def _on_sim_fault(self, key: str, payload: bytes, recv_time: float) -> None:
        """Simulator only: inject a fault into the sim vehicle / mocap (tests, the harness)."""
        fault = payload.decode("utf-8", "replace").strip()
        hooks = {
            **self.mocap.faults,  # mocap_off, mocap_on
            **self.vehicle.faults,  # pilot_takeover, link_loss, link_restore
            "stall": lambda: time.sleep(1.0),  # blocks the loop thread: the watchdog must act
        }
        hook = hooks.get(fault)
        if hook is None:
            log.warning("unknown sim fault %r", fault)
            return
        self._event("sim_fault", fault)
        hook()

    def _set_formation(self, text: str, t_switch: float | None) -> None:
        """Blend into a new formation from swarm time t_switch (C2 transition)."""
        import yaml
        from pydantic import TypeAdapter

        from .config import FormationConfig, _check_formation

        try:
            spec = TypeAdapter(FormationConfig).validate_python(yaml.safe_load(text))
            problems = _check_formation(spec, self.cfg.n, self.dim, ("formation",))
            if problems:
                raise ValueError("; ".join(m for _, m in problems))
            new = build_formation(spec, self.cfg.n, self.dim)
        except Exception as exc:  # a bad formation from the ground must not touch the running one
            self._event("set_formation_rejected", str(exc).splitlines()[0])
            return
        start = self.clock.k_of(t_switch) if t_switch is not None else self.clock.k_now() + int(round(1 / self.T))
        kappa = start - (self.k0 if self.k0 is not None else start)
        self.formation = FormationSequence((self.formation, new), (0.0, max(kappa, 1) * self.T), transition=2.0)
        self._event("set_formation", f"new formation from sample {start}")

    def _entry_formation(self, positions, sigma) -> Formation:
        """The formation a START flies: with ``formation.entry`` > 0 and the hover positions the
        ground sent, it begins where the agents hover and blends into the shape (eq. (10) still
        holds); otherwise the shape itself. ValueError if the positions do not fit the swarm."""
        if self.cfg.formation.entry > 0 and positions is None:
            log.warning("START without hover positions (from=): formation.entry is %g s, but the formation "
                        "starts on the shape", self.cfg.formation.entry)
        return started_formation(self.sc.formation, positions, sigma, self.cfg.formation.entry)

    def _post(self, event, detail: str) -> None:
        self._pending.append((event, detail))

    # -------------------------------------------------------- state machine
    def _event(self, kind: str, detail: str) -> None:
        log.info("%s: %s", kind, detail)
        if self.recorder is not None:
            self.recorder.event(kind, detail, self.now())

    def _fire(self, event, detail: str = "") -> None:
        tr = self.sm.handle(event, self.now())
        if tr is None:
            log.debug("event %s ignored in %s", type(event).__name__, self.sm.phase.name)
            return
        if isinstance(event, S.CmdStart):
            self.k0 = self.clock.k_of(event.epoch)
            self.sigma, self.slot = self._start_sigma, int(self._start_sigma[self.i])
            self.formation = self._start_formation
        self._apply(tr, detail)

    def _apply(self, tr, detail: str = "") -> None:
        """Record a transition and carry out its actions on the vehicle."""
        self._event("transition", f"{tr.source.name} -> {tr.target.name}: {tr.reason}"
                    + (f" ({detail})" if detail else ""))
        self._spawn(self._act(tr))

    def _spawn(self, coro) -> None:
        t = asyncio.ensure_future(coro)
        self._tasks.add(t)
        t.add_done_callback(self._tasks.discard)

    async def _act(self, tr) -> None:
        """Carry out a transition's actions on the vehicle; a refusal becomes an event."""
        v = self.vehicle
        for action in tr.actions:
            try:
                if action == S.Action.ARM:
                    await v.arm()
                elif action == S.Action.AUTOPILOT_TAKEOFF:
                    await v.takeoff(self.altitude)
                elif action == S.Action.START_OFFBOARD:
                    await self._start_offboard()
                elif action == S.Action.AUTOPILOT_HOLD:
                    await v.hold()
                elif action == S.Action.AUTOPILOT_LAND:
                    await v.land()
                elif action == S.Action.STOP_OFFBOARD:
                    # stop streaming only (the driver switches no mode: that would fight a pilot)
                    await v.stop_offboard()
                elif action == S.Action.KILL:
                    await v.kill()
                if action in (S.Action.AUTOPILOT_TAKEOFF, S.Action.START_OFFBOARD, S.Action.AUTOPILOT_HOLD,
                              S.Action.AUTOPILOT_LAND):
                    # the takeover check counts from when the vehicle accepted the mode, not when we asked
                    self.sm.command_accepted(self.now())
            except VehicleError as exc:
                self._event("vehicle_refused", f"{action.name}: {exc}")
                if action == S.Action.START_OFFBOARD:
                    self._post(S.OffboardRefused(str(exc)), str(exc))
                elif tr.target not in (S.Phase.FAILSAFE_LAND, S.Phase.KILLED):
                    self._post(S.Error(f"{action.name} refused: {exc}"), str(exc))
                return

    async def _start_offboard(self) -> None:
        """Offboard needs setpoints streamed first: HOVER streams them already (>= 1 s); retry as configured."""
        last = None
        for attempt in range(self.cfg.vehicle.offboard_retries + 1):
            try:
                await self.vehicle.start_offboard()
                return
            except VehicleError as exc:
                last = exc
                await asyncio.sleep(0.2)
        raise VehicleError(f"offboard refused after {self.cfg.vehicle.offboard_retries + 1} attempts: {last}")

    # ----------------------------------------------------------------- tick
    def _h(self, kappa: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """h(kappa) of every agent; the last few samples are cached (neighbours' samples repeat)."""
        kappa = max(kappa, 0)
        hit = self._h_cache.get(kappa)
        if hit is not None and hit[0] is self.formation:
            return hit[1]
        s = sample(self.formation, [kappa], self.T, exact=self.sc.exact)
        value = (s.hp[0], s.hv[0], s.ha[0])
        if len(self._h_cache) > 2 * self.cfg.delays.tau_max + 8:
            self._h_cache.clear()
        self._h_cache[kappa] = (self.formation, value)
        return value

    def _in_neighbours(self, kappa: int) -> dict[int, float]:
        A = self.sc.schedule.adjacency_at(max(kappa, 0))
        return {int(j) + 1: float(A[self.i, j]) for j in np.nonzero(A[self.i])[0]}

    def _checks(self, now: float, pose, vs) -> None:
        """Turn what the sensors say into state-machine events."""
        st = self.mocap_watch.update(now, None if pose is None else pose.meas_time)
        if st is not None:
            ev = {MocapStatus.LOST: S.MocapLost(), MocapStatus.LOST_LONG: S.MocapLostLong(),
                  MocapStatus.OK: S.MocapRecovered()}[st]
            self._fire(ev, f"mocap {st.name.lower()}")
        if not vs.connected:
            self._fire(S.LinkLost(), "no link to the vehicle")
        elif self.sm.phase == S.Phase.BOOT:
            self._fire(S.VehicleConnected())
            if vs.armed and vs.in_air:
                # (re)started with the vehicle flying, e.g. systemd restarted us: take it over in a hold,
                # from which the ground can land it
                self._fire(S.ConnectedInAir(), "the vehicle is already in the air")
        elif self.sm.link_lost:
            self._fire(S.LinkRecovered(vs.mode.value))
        if vs.connected:
            if self.sm.phase in (S.Phase.LANDING, S.Phase.FAILSAFE_LAND, S.Phase.STANDDOWN, S.Phase.KILLED) \
                    and not vs.armed and not vs.in_air:
                self._fire(S.Landed())
            if self.sm.phase == S.Phase.LANDED and not vs.armed:
                self._fire(S.Disarmed())
            if self.sm.phase == S.Phase.TAKEOFF and vs.in_air and vs.mode == AutopilotMode.HOLD:
                self._fire(S.ReachedAltitude())
            # A mode we did not command, seen on two ticks in a row and at least TAKEOVER_SETTLE after our own
            # command (PX4 reports its mode in the 1 Hz heartbeat): a pilot or PX4 took over.
            self.sm.note_mode(vs.mode)
            if vs.armed and self.sm.takeover_suspected(vs.mode, now, settle=TAKEOVER_SETTLE):
                self._takeover_ticks += 1
                if self._takeover_ticks >= 2:
                    self._fire(S.PilotTakeover(vs.mode.value), f"autopilot mode is {vs.mode.value}")
            else:
                self._takeover_ticks = 0
        if pose is not None and self.sm.is_airborne:
            # z from the take-off ground; no floor while PX4's own take-off climbs from it or a landing ends on it
            why = self.geofence.breach(pose.position, ground_z=self.ground_z,
                                       floor=self.sm.phase in (S.Phase.HOVER, S.Phase.FORMATION, S.Phase.HOLD))
            if why:
                self._fire(S.GeofenceBreach(why), why)

    async def _tick(self, k: int, late: float) -> None:
        t_tick = self.clock.t_of(k)
        now = self.now()
        pending, self._pending = self._pending, []
        for ev, detail in pending:
            self._fire(ev, detail)
        tr = self.sm.tick(now)  # timers inside the state machine (hold_before_land)
        if tr is not None:
            self._apply(tr)
        if self.watchdog is not None and self.watchdog.fired:
            self.watchdog.fired = 0
            self._fire(S.LoopStalled(), "the watchdog had to send a safe setpoint")
        pose = self.mocap.latest()
        vs = self.vehicle.state()
        fresh = pose is not None and now - pose.meas_time <= self.cfg.safety.mocap_timeout
        if pose is not None and fresh:
            self.estimator.update(pose.meas_time, pose.position)
        self._checks(now, pose if fresh else None, vs)
        self._check_network(now)
        self._check_ground(now)
        if fresh:
            p3 = pose.position
            if self.cfg.mocap.velocity_source == "vehicle" or pose.velocity is not None:
                v3 = vs.velocity if self.cfg.mocap.velocity_source == "vehicle" else pose.velocity
            else:
                v3 = self.estimator.velocity()
                v3 = np.zeros(3) if v3 is None else v3
        else:
            p3, v3 = vs.position, vs.velocity
        mode = self.sm.phase.flight_mode
        if fresh:
            self._publish_state(k, pose.meas_time, p3, v3, mode)
        out = self.sm.output
        setpoint = None
        tick_info: dict = {}
        if out == S.Output.STREAM_FORMATION and fresh and self.k0 is not None and k >= self.k0:
            if self.gather > 0:
                await self._gather(k, t_tick)
            setpoint, tick_info = self._formation_setpoint(k, p3, v3, now, vs.velocity)
            self.hold_point = None  # a HOVER after the formation (CmdHold, PeerHold) holds where it left it
        elif out in (S.Output.STREAM_FORMATION, S.Output.STREAM_HOLD) and fresh:
            setpoint = self._hold_setpoint(p3, latch=vs.mode == AutopilotMode.OFFBOARD, v3=v3,
                                           v_vehicle=vs.velocity)
            self._ref = None
        else:
            self.hold_point = None
            self._ref = None
        if setpoint is not None:
            v_sp, a_sp = setpoint
            v_sp, a_sp, clamped = clamp_setpoint(v_sp, a_sp, self.cfg.safety)
            if self.cfg.vehicle.setpoint_mode == "velocity":
                a_sp = None
            self.vehicle.set_setpoint(v_sp, a_sp, self.cfg.vehicle.yaw_deg)
            out_t = self.now()
            self.stats.latency.append(out_t - pose.recv_time)
            tick_info["setpoint"] = {"v": v_sp, "a": a_sp, "clamped": clamped}
        self._check_peers(k, now)  # after this tick's setpoint, so that its edges have logged a lost neighbour
        if self.watchdog is not None:
            self.watchdog.kick(streaming=setpoint is not None)
        self.stats.ticks += 1
        self.stats.lateness.append(late)
        self.stats.compute.append(self.now() - now)
        if self.recorder is not None:
            self.recorder.tick(k=k, t=t_tick, mode=self.sm.phase.name,
                               own={"p": p3, "v": v3, "meas_time": pose.meas_time if pose else None},
                               vehicle={"p": vs.position, "v": vs.velocity, "mode": vs.mode.value},
                               timing={"wake_late_ms": late * 1e3, "compute_ms": (self.now() - now) * 1e3,
                                       "mocap_age_ms": (now - pose.meas_time) * 1e3 if pose else None},
                               **tick_info)
        if now - self._last_health >= 1.0:
            self._last_health = now
            self._publish_health(k, mode)

    async def _gather(self, k: int, t_tick: float) -> None:
        """Wait (at most until t_k + gather) for the in-neighbours' sample k (with delays.inject, the
        sample k - tau_ij each edge will use)."""
        kappa = k - self.k0
        want = [j for j in self._in_neighbours(kappa) if j in self.neighbours.links]
        deadline = t_tick + self.gather
        inject = self.inject or {}
        while want:
            want = [j for j in want if (self.neighbours.links[j].latest is None
                                        or self.neighbours.links[j].latest.k < k - inject.get(j, 0))]
            remaining = deadline - self.now()
            if not want or remaining <= 0:
                return
            self._arrived.clear()
            try:
                await asyncio.wait_for(self._arrived.wait(), remaining)
            except asyncio.TimeoutError:
                return

    def _formation_setpoint(self, k: int, p3, v3, now: float, v_vehicle=None):
        """Protocol (5) for this agent at sample k (formation sample kappa = k - k0).

        control.mode direct: eps_i from the measured state, v_sp = v_i + T u_i. reference: eps_i from the
        reference r_i, which the vehicle tracks (companion.core.reference, (R1)-(R3))."""
        d = self.dim
        kappa = k - self.k0
        hp, hv, ha = self._h(kappa)
        reference = self.cfg.control.mode == "reference"
        if reference:
            if self._ref is None:
                self._ref = (p3[:d].copy(), v3[:d].copy())
                self._ref_integral = np.zeros(d)
            r_p, r_v, pulled = anchor(self._ref[0], self._ref[1], p3[:d], v3[:d], self.tracking.anchor)
            eps_i = np.stack([r_p - hp[self.slot], r_v - hv[self.slot]])
        else:
            eps_i = np.stack([p3[:d] - hp[self.slot], v3[:d] - hv[self.slot]])
        edges = self.neighbours.edges(k, self._in_neighbours(kappa), now)
        self._note_lost(edges)
        used = [e for e in edges if e.used]
        eps_n, a = [], []
        nb_info = []
        for e in edges:
            info = {"id": e.j, "a": e.a, "tau": e.tau, "used": e.used, "why": e.why}
            if self.inject is not None:
                info["tau_injected"] = e.injected
            if e.sample is not None:
                info.update(k=e.sample.k, meas_time=e.sample.meas_time, delay_ms=e.sample.delay * 1e3,
                            p=e.sample.p, v=e.sample.v)
            if e.used:
                hpj, hvj, _ = self._h(e.sample.k - self.k0)  # h_j at the sender's own sample
                m = self.sigma[e.j - 1]  # the neighbour's slot
                eps_n.append(np.stack([e.sample.p[:d] - hpj[m], e.sample.v[:d] - hvj[m]]))
                a.append(e.a)
            nb_info.append(info)
        u = agent_input(eps_i, ha[self.slot], np.array(eps_n).reshape(len(used), 2, d), np.array(a), self.sc.gains)
        self._last_u = u
        v_sp = np.zeros(3)
        a_sp = np.zeros(3)
        ref_info = None
        if reference:
            jerk = (self._h(kappa + 1)[2][self.slot] - ha[self.slot]) / self.T
            v_sp[:d], a_sp[:d], self._ref_integral = tracking_setpoint(
                r_p, r_v, u, jerk, p3[:d], self._ref_integral, self.T, self.tracking)
            v_sp += self._velocity_bias(v3, v_vehicle)
            ref_info = {"p": r_p, "v": r_v, "anchored": bool(np.any(pulled))}
            self._ref = reference_step(r_p, r_v, u, self.T)
        else:
            v_sp[:d] = v3[:d] + self.T * u
            a_sp[:d] = u
        if d == 2:
            v_sp[2] = HEIGHT_P * (self.ground_z + self.altitude - p3[2])
        # axes = 2: a peer on the ground counts at ground level, so that flying over a landed one is no violation
        own, positions = self.neighbours.obstacles(now, p3, d, float(p3[2]) - self.ground_z)
        for j, q in positions.items():  # a pair counts once it has been apart (simulated PX4s may share a spawn point)
            if np.linalg.norm(q - own) > self.cfg.safety.min_separation:
                self._sep_armed.add(j)
        close = [(j, dist) for j, dist in self.separation.check(own, positions) if j in self._sep_armed]
        if close:
            self._post(S.SeparationViolation(), ", ".join(f"agent {j} at {dist:.2f} m" for j, dist in close))
        info = {"h": {"p": hp[self.slot], "v": hv[self.slot], "a": ha[self.slot]}, "slot": self.slot + 1,
                "eps": {"p": eps_i[0], "v": eps_i[1]},
                "u": u, "neighbours": nb_info, "Df_local": float(np.linalg.norm(eps_i)), "kappa": kappa}
        if ref_info is not None:
            info["ref"] = ref_info
        return (v_sp, a_sp), info

    def _hold_setpoint(self, p3, latch: bool = True, v3=None, v_vehicle=None):
        """Hold the point where the autopilot took our setpoints (HOVER in OFFBOARD, or before the
        epoch). Until it does (``latch`` False: PX4 holds on its own, e.g. still settling after its
        take-off), the point follows the vehicle, so that OFFBOARD starts with a still setpoint
        instead of pulling the vehicle back to where streaming began."""
        if self.hold_point is None or not latch:
            self.hold_point = np.array(p3, dtype=float)
            self.hold_point[2] = max(self.hold_point[2], self.ground_z + 0.2)
            self._hold_integral = np.zeros(3)
            self._hold_bias = np.zeros(3)
        err = self.hold_point - p3
        vc = self.cfg.vehicle
        if vc.hold_ki > 0:  # bounded, so that it cannot wind up to more than HOLD_I_MAX m/s
            self._hold_integral = np.clip(self._hold_integral + self.T * err, -HOLD_I_MAX / vc.hold_ki,
                                          HOLD_I_MAX / vc.hold_ki)
        v_sp = vc.hold_kp * err + vc.hold_ki * self._hold_integral
        # velocity only: a hold has no feed-forward. A zero one would claim the velocity stays as it is, which
        # a vehicle that follows the feed-forward (the ideal sim plant) takes literally after a formation
        return v_sp + self._velocity_bias(v3, v_vehicle), None

    def _velocity_bias(self, v3, v_vehicle) -> np.ndarray:
        """The autopilot tracks v_sp against its own velocity estimate; what that gets wrong for seconds at a
        time (SITL: 0.1 m/s) the mocap velocity shows: command v_sp in the autopilot's belief, low-passed
        (only with velocities from our own mocap estimator; zero otherwise)."""
        if (self.cfg.mocap.velocity_source == "estimator" and v3 is not None and v_vehicle is not None
                and np.all(np.isfinite(v_vehicle)) and np.all(np.isfinite(v3))):
            alpha = self.T / (HOLD_BIAS_TAU + self.T)
            self._hold_bias = np.clip(self._hold_bias + alpha * ((v_vehicle - v3) - self._hold_bias),
                                      -HOLD_I_MAX, HOLD_I_MAX)
            return self._hold_bias
        return np.zeros(3)

    # ---------------------------------------------------------- network out
    def _publish_state(self, k, meas_time, p3, v3, mode) -> None:
        d = self.dim
        pos = np.zeros(3)
        vel = np.zeros(3)
        pos[:d], vel[:d] = p3[:d], v3[:d]
        try:
            msg = wire.State(sender=self.id, seq=self.seq.next(wire.Kind.STATE), send_time=self.now(), k=k,
                             meas_time=meas_time, dim=d, position=tuple(pos), velocity=tuple(vel), mode=mode,
                             flags=self._flags())
            self.transport.publish(keys.state(self.prefix, self.id), msg.encode())
        except (wire.WireError, ValueError) as exc:  # e.g. a position outside the plausible range
            self._event("state_not_sent", str(exc))

    def _flags(self) -> wire.HealthFlag:
        """HEALTH/STATE flags: the state machine's (mocap, link, geofence hold, ground) and the daemon's own."""
        f = self.sm.health_flags
        if self.mocap_watch.status_now != MocapStatus.OK:  # also before the state machine heard of mocap at all
            f |= wire.HealthFlag.MOCAP_STALE
        if self._lost:
            f |= wire.HealthFlag.NEIGHBOUR_LOST
        if self.stats.missed > self._missed_reported:
            f |= wire.HealthFlag.DEADLINE_MISSED  # since the last HEALTH
        if self._clock_unsynced:  # worked out once a second, with HEALTH (the estimate scans a window)
            f |= wire.HealthFlag.CLOCK_UNSYNCED
        return f

    def _check_network(self, now: float) -> None:
        """NetworkLost when every peer heard so far has gone silent past the neighbour timeout (the router or
        the network is down; one lost agent leaves the others heard); NetworkRecovered when one is heard again."""
        silent = self.neighbours.all_silent(now)
        if silent and not self._network_down:
            self._network_down = True
            log.warning("no peer heard for %.2f s: the network or the router is down",
                        self.cfg.safety.neighbour_timeout)
            self._fire(S.NetworkLost("no peer heard"), "no peer heard")
        elif not silent and self._network_down:
            self._network_down = False
            log.info("peers heard again")
            self._fire(S.NetworkRecovered(), "peers heard again")

    def _check_ground(self, now: float) -> None:
        """GroundLost when the ground heartbeat, heard at least once, has been silent for safety.ground_timeout
        (a daemon that never heard the ground, e.g. on a bench, never misses it); GroundRecovered when it is
        heard again. On the ground the state machine only notes it (and refuses a take-off)."""
        if self._ground_heard is None:
            return
        silent = now - self._ground_heard > self.cfg.safety.ground_timeout
        if silent and not self._ground_down:
            self._ground_down = True
            log.warning("no ground heartbeat for %.1f s (ctl monitor, mocap-bridge): the ground station is lost; "
                        "in the air: hold, land after %.0f s", self.cfg.safety.ground_timeout,
                        self.cfg.safety.ground_land_after)
            self._fire(S.GroundLost("no ground heartbeat"), "no ground heartbeat")
        elif not silent and self._ground_down:
            self._ground_down = False
            log.info("ground heartbeat back")
            self._fire(S.GroundRecovered(), "ground heartbeat back")

    def _check_peers(self, k: int, now: float) -> None:
        """PeerHold while the formation is under way and any agent (not only a graph neighbour: a collision is
        with anyone) is in the air out of formation, or went silent after it was last heard in the air: the
        moving shape would carry this agent into it (issue 8). Not before the epoch (until then the formation
        holds still), nor within PEER_START_GRACE of the START (the peers' FORMATION state is on its way: on a
        loaded machine a peer took the same START more than the 0.5 s neighbour timeout later, and both hovered),
        nor with the network down (NetworkLost holds and lands)."""
        if (self.sm.phase != S.Phase.FORMATION or self.k0 is None or k < self.k0 or self._network_down
                or now - self.sm.since < max(self.cfg.safety.neighbour_timeout, PEER_START_GRACE)):
            return
        held = self.neighbours.out_of_formation(now)
        if held:
            j, why = next(iter(held.items()))
            detail = ", ".join(f"agent {m}: {w}" for m, w in held.items())
            log.warning("out of formation in the air: %s; hovering here until the ground starts again", detail)
            self._fire(S.PeerHold(j, why), detail)

    def _note_lost(self, edges) -> None:
        """Log once when an in-neighbour's edge goes stale (heard before, silent past the timeout) and when it
        comes back; NEIGHBOUR_LOST is set while any is."""
        lost = {e.j for e in edges if e.why == "stale"}
        back = {e.j for e in edges if e.used}
        for j in sorted(lost - self._lost):
            log.warning("neighbour %d lost: nothing heard for %.2f s; its edge is dropped", j,
                        self.cfg.safety.neighbour_timeout)
            if self.recorder is not None:
                self.recorder.event("neighbour_lost", f"agent {j}", self.now())
        for j in sorted(self._lost & back):
            log.info("neighbour %d back", j)
            self._event("neighbour_back", f"agent {j}")
        self._lost = (self._lost | lost) - back

    def _publish_health(self, k: int, mode) -> None:
        self._clock_unsynced = abs(self._worst_offset()) > self.cfg.safety.clock_offset_warn
        active = set()
        if self.k0 is not None and self.sm.phase == S.Phase.FORMATION:
            active = {e.j for e in self.neighbours.edges(k, self._in_neighbours(k - self.k0), self.now()) if e.used}
        s = self.stats.summary()
        try:
            msg = wire.Health(sender=self.id, seq=self.seq.next(wire.Kind.HEALTH), send_time=self.now(), mode=mode,
                              flags=self._flags(), missed_deadlines=min(self.stats.missed, 2 ** 32 - 1),
                              jitter_p99_ms=float(np.nan_to_num(s["jitter_ms"]["p99"])),
                              loop_rate_hz=float(self._rate()), clock_offset_s=self._worst_offset(),
                              edges=tuple(self.neighbours.stats(k, active))[:255])
            self.transport.publish(keys.health(self.prefix, self.id), msg.encode())
        except (wire.WireError, ValueError) as exc:
            self._event("health_not_sent", str(exc))
        self._missed_reported = self.stats.missed
        if self.recorder is not None:
            offsets = {} if self.sync is None else {str(j): {"offset_ms": o * 1e3, "delay_ms": d * 1e3}
                                                     for j, (o, d, _) in self.sync.offsets().items()}
            self.recorder.health({**s, "drops": self.drops.as_dict(), "phase": self.sm.phase.name,
                                  "clock_offsets": offsets,
                                  "edges": [e.__dict__ for e in self.neighbours.stats(k, active)]}, self.now())
        if self.notifier is not None:
            self.notifier.status(f"{self.sm.phase.name} k={k} jitter_p99={s['jitter_ms']['p99']:.2f}ms")

    def _own_clock_skew(self) -> float | None:
        """Our clock minus the swarm's (s) when more than half the peers with an estimate see it beyond
        safety.clock_offset_max (the odd one out is this agent), else None."""
        offsets = self._peer_offsets()
        bound = self.cfg.safety.clock_offset_max
        if not offsets or sum(abs(o) > bound for o in offsets) * 2 <= len(offsets):
            return None
        return -float(np.median(offsets))

    def _peer_offsets(self) -> list[float]:
        """Each peer's clock minus ours (s), for the peers with an estimate."""
        return [o for o, _, _ in self.sync.offsets().values()] if self.sync is not None else []

    def _worst_offset(self) -> float:
        """The peer clock offset of largest magnitude (s), 0 before any estimate."""
        offsets = self._peer_offsets()
        return float(max(offsets, key=abs)) if offsets else 0.0

    def _rate(self) -> float:
        elapsed = self.now() - self.stats.started
        return self.stats.ticks / elapsed if elapsed > 0 else 0.0

    # ------------------------------------------------------------------ run
    def _on_signal(self) -> None:
        self._signals += 1
        self._post(S.Shutdown(), "signal")
        if self._signals > 1 and not self.sm.is_airborne:
            self._exit.set()

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                loop.add_signal_handler(sig, self._on_signal)
            except (NotImplementedError, RuntimeError):  # not the main thread (tests)
                pass
        try:
            await self._open()
        except security.SecurityError as exc:  # a missing or foreign key: restarting cannot help
            log.error("start-up failed: %s", exc)
            await self._close()
            return 2
        except Exception as exc:
            log.error("start-up failed: %s", exc)
            await self._close()
            return 1
        gc.collect()
        gc.freeze()  # start-up objects (modules, config, numpy) leave the collector's scans: shorter pauses
        if self.notifier is not None:
            self.notifier.ready(f"agent {self.id} ticking at {1 / self.T:g} Hz")
            # WatchdogSec/2 as systemd recommends; 1 s when the unit sets no watchdog
            self._ping_period = min(self.notifier.watchdog_interval() or 1.0, 1.0)
        ticker = Ticker(self.clock)
        self.stats.started = self.now()
        try:
            ticker_failed = False
            while not self._exit.is_set():
                try:
                    k, late = await ticker.next()
                    ticker_failed = False
                except Exception as exc:  # the scheduler too: log, land, and tick on a plain sleep of T
                    if not ticker_failed:
                        log.exception("tick scheduling failed after tick %d", ticker.k)
                    ticker_failed = True
                    self._fire(S.Error(str(exc)), "tick scheduling failed")
                    await asyncio.sleep(self.T)
                    k, late = ticker.k + 1, 0.0  # the lateness is unknown
                    ticker.k = k
                self.stats.missed = ticker.missed
                try:
                    await self._tick(k, late)
                except Exception as exc:  # never crash in the air: log, land
                    log.exception("tick %d failed", k)
                    self._fire(S.Error(str(exc)), "tick failed")
                self._drop_log.flush(log, self.now())  # the summary of a flood that has stopped
                if self.notifier is not None and self.now() - self._last_ping >= self._ping_period:
                    self._last_ping = self.now()
                    self.notifier.watchdog()
                if self.sm.wants_exit:
                    break
        finally:
            if self.notifier is not None:
                self.notifier.stopping("landing done, closing")
            await self._close()
        log.info("exit: %s", json.dumps(self.stats.summary()))
        return 0


def run_daemon(cfg: SwarmConfig, agent_id: int, **kwargs) -> int:
    """Entry point: build the daemon from the config and run it to the end."""
    from .logsetup import setup_logging
    from .sdnotify import SdNotifier

    setup_logging(cfg.logging.level, agent_id=agent_id)
    recorder = kwargs.pop("recorder", None)
    config_text = kwargs.pop("config_text", None)  # for the record only (with logging.record: false, unused)
    if recorder is None and cfg.logging.record:
        from pathlib import Path

        from .record import FlightRecorder, prune_records, record_path

        record_dir = Path(cfg.logging.record_dir)
        try:
            record_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:  # fly without a record rather than not at all; say so loudly
            logging.getLogger("companion").error("cannot create record_dir %s: %s", record_dir, exc)
        path = record_path(record_dir, cfg.swarm, agent_id, time.time())
        lc = cfg.logging  # records that cannot fill the disk: delete this swarm's oldest first (docs/record.md)
        prune_records(record_dir, cfg.swarm, keep=[path], max_total_mb=lc.record_max_total_mb,
                      max_age_days=lc.record_max_age_days, min_free_mb=lc.record_min_free_mb,
                      keep_active=lc.record_keep_active)
        recorder = FlightRecorder(path, agent_id=agent_id, swarm=cfg.swarm, T=cfg.T, axes=cfg.axes, metadata={},
                                  config_text=config_text)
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
