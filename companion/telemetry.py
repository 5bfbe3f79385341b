"""What a daemon tells the swarm and the ground: STATE each tick, HEALTH once a second, the loop's numbers.

``Telemetry`` encodes and publishes (a message that cannot be encoded, e.g. a
position outside the plausible range, becomes an event, never an exception
in the loop); ``LoopStats`` keeps the tick timing the exit line, HEALTH and
the benchmarks report; ``ClockView`` turns the clock-sync estimates into
the offsets HEALTH carries and START checks.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from . import keys, wire


@dataclass
class LoopStats:
    lateness: deque = field(default_factory=lambda: deque(maxlen=1200))  # s
    compute: deque = field(default_factory=lambda: deque(maxlen=1200))  # the tick's own time (no gather wait), s
    gather: deque = field(default_factory=lambda: deque(maxlen=1200))  # waiting for the neighbours' sample k, s
    cpu: deque = field(default_factory=lambda: deque(maxlen=1200))  # the loop thread's CPU time in compute, s
    latency: deque = field(default_factory=lambda: deque(maxlen=1200))  # mocap received -> setpoint out, s
    ticks: int = 0
    missed: int = 0
    started: float = 0.0

    @staticmethod
    def p50_p99_ms(d) -> dict:
        """{"p50", "p99"} of ``d`` (s) in ms, from one percentile call."""
        p50, p99 = (float(x) * 1e3 for x in np.percentile(np.asarray(d), (50, 99))) if d else (math.nan,) * 2
        return {"p50": p50, "p99": p99}

    def summary(self) -> dict:
        return {
            "ticks": self.ticks, "missed_deadlines": self.missed,
            "jitter_ms": {**self.p50_p99_ms(self.lateness),
                          "max": (max(self.lateness) * 1e3) if self.lateness else float("nan")},
            "compute_ms": self.p50_p99_ms(self.compute),
            "gather_ms": self.p50_p99_ms(self.gather),
            "compute_cpu_ms": self.p50_p99_ms(self.cpu),
            "mocap_to_setpoint_ms": self.p50_p99_ms(self.latency),
        }

    def rate(self, now: float) -> float:
        elapsed = now - self.started
        return self.ticks / elapsed if elapsed > 0 else 0.0


class ClockView:
    """Each peer's clock minus ours, from ``timesync.ClockSync`` (None before it runs)."""

    def __init__(self, offset_max: float):
        self.offset_max = offset_max
        self.sync = None

    def peer_offsets(self) -> list[float]:
        """Each peer's clock minus ours (s), for the peers with an estimate."""
        return [o for o, _, _ in self.sync.offsets().values()] if self.sync is not None else []

    def worst(self) -> float:
        """The peer clock offset of largest magnitude (s), 0 before any estimate."""
        offsets = self.peer_offsets()
        return float(max(offsets, key=abs)) if offsets else 0.0

    def own_skew(self) -> float | None:
        """Our clock minus the swarm's (s) when more than half the peers with an estimate see it beyond
        safety.clock_offset_max (the odd one out is this agent), else None."""
        offsets = self.peer_offsets()
        if not offsets or sum(abs(o) > self.offset_max for o in offsets) * 2 <= len(offsets):
            return None
        return -float(np.median(offsets))

    def as_record(self) -> dict:
        if self.sync is None:
            return {}
        return {str(j): {"offset_ms": o * 1e3, "delay_ms": d * 1e3} for j, (o, d, _) in self.sync.offsets().items()}


class Telemetry:
    """Agent ``agent_id``'s STATE and HEALTH on ``transport`` (docs/wire_format.md)."""

    def __init__(self, transport, prefix: str, agent_id: int, dim: int, clock=time.time, on_error=None):
        self.transport, self.prefix, self.id, self.dim, self.now = transport, prefix, agent_id, dim, clock
        self.seq = wire.SeqCounter()
        self.on_error = on_error or (lambda kind, detail: None)  # (event kind, detail): the daemon logs it
        self.missed_reported = 0  # missed deadlines at the last HEALTH
        self._state_key = keys.state(prefix, agent_id)

    def state(self, k: int, meas_time: float, p3, v3, mode, flags: wire.HealthFlag) -> None:
        d, pad = self.dim, (0.0,) * (3 - self.dim)  # axes = 2: z is 0 on the wire
        try:
            msg = wire.State(sender=self.id, seq=self.seq.next(wire.Kind.STATE), send_time=self.now(), k=int(k),
                             meas_time=float(meas_time), dim=d, position=(*map(float, p3[:d]), *pad),
                             velocity=(*map(float, v3[:d]), *pad), mode=mode, flags=flags)
            self.transport.publish(self._state_key, msg.encode())
        except (wire.WireError, ValueError) as exc:
            self.on_error("state_not_sent", str(exc))

    def health(self, mode, flags: wire.HealthFlag, stats: LoopStats, clock_offset: float, edges) -> dict:
        """Publish HEALTH; returns ``stats.summary()`` (the daemon records it too)."""
        s = stats.summary()
        try:
            msg = wire.Health(sender=self.id, seq=self.seq.next(wire.Kind.HEALTH), send_time=self.now(), mode=mode,
                              flags=flags, missed_deadlines=min(stats.missed, 2 ** 32 - 1),
                              jitter_p99_ms=float(np.nan_to_num(s["jitter_ms"]["p99"])),
                              loop_rate_hz=float(stats.rate(self.now())), clock_offset_s=clock_offset,
                              edges=tuple(edges)[:255])
            self.transport.publish(keys.health(self.prefix, self.id), msg.encode())
        except (wire.WireError, ValueError) as exc:
            self.on_error("health_not_sent", str(exc))
        self.missed_reported = stats.missed
        return s

    def flags(self, sm_flags: wire.HealthFlag, *, mocap_ok: bool, neighbour_lost: bool, stats: LoopStats,
              clock_bad: bool) -> wire.HealthFlag:
        """HEALTH/STATE flags: the state machine's (mocap, link, geofence hold, ground) and the daemon's own."""
        F, f = wire.HealthFlag, sm_flags
        if not mocap_ok:  # also before the state machine heard of mocap at all
            f |= F.MOCAP_STALE
        if neighbour_lost:
            f |= F.NEIGHBOUR_LOST
        if stats.missed > self.missed_reported:
            f |= F.DEADLINE_MISSED  # since the last HEALTH
        if clock_bad:
            f |= F.CLOCK_UNSYNCED
        return f
