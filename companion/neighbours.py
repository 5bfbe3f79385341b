"""What agent i knows of its neighbours: their timestamped states, the delay
of each, and the edges protocol (5) may use at sample k.

Every STATE carries the sender's sample index k_j and the swarm-clock time
of the measurement it refers to. At tick k the newest sample of j is
x_j(k_j), so the protocol term is x_j(k - tau_ij) - h_j(k - tau_ij) with
tau_ij = k - k_j samples, h_j evaluated at the sender's own sample k_j.
An edge is used only while:

* tau_ij <= tau_max (the paper's Remark 4: a delay that long is a lost link),
* the neighbour was heard within ``timeout`` seconds (neighbour loss),
* the neighbour reports FORMATION mode (an agent in a failsafe hold is not
  steering by the formation; following it would drag the others along).

Duplicates and out-of-order samples are dropped; a sample stamped in the
future (meas_time or k ahead of the receiver's clock beyond a tolerance) is
dropped and counted as clock skew.

Plausibility (with ``max_speed``): a STATE whose position is further from the
sender's previous *accepted* state than it could have flown is dropped as
``implausible_jump`` and never reaches the control law or the separation
monitor (see :meth:`NeighbourLink.accept` for the bound and the recovery). A
rejected state changes nothing else: not the newest k the duplicate and order
checks compare with, nor the loss statistics, so a forged state cannot shadow
the real sender's next one.

With ``inject`` (``delays.inject``: the paper's experiment 2) the table delays
each edge by the configured tau_ij on top of the transport: edge (i, j) uses
the newest sample with k_j <= k - tau_ij, i.e. x_j(k - tau_ij) indexed by the
sender's own sample. Its tau is then tau_ij while the link delivers within
tau_ij samples, and the link's own when it is slower (a late or lost sample is
never replaced by a newer one); past tau_max it is dropped like any other.

The measured delay of a message is receive time - measurement time (both
swarm clock); the statistics per edge (mean, p95, max, loss, and the link's
own tau) go into HEALTH and the flight record.

Beyond the graph, the table answers two safety questions about *every* agent
heard (a collision is with anyone, not only with a neighbour):

* :meth:`NeighbourTable.out_of_formation`: who is in the air but not flying
  the formation (a hold, a hover, a landing, a pilot), or went silent after
  last being heard in the air. The formation's time-varying shape would carry
  the others into it; the daemon then sends PeerHold (issue 8).
* :meth:`NeighbourTable.obstacles`: the positions the separation monitor
  compares. With ``axes: 2`` a STATE has no height, so a peer in the air is
  taken at this agent's own height and one on the ground at ground level:
  flying over a landed vehicle is no separation violation.
"""

from __future__ import annotations

import asyncio
import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from .wire import EdgeStats, FlightMode, State

#: Wire modes of a vehicle that may be off the ground: its daemon's phase is airborne (statemachine.AIRBORNE;
#: FAILSAFE is the value older daemons sent for a failsafe phase).
AIRBORNE_MODES = frozenset({FlightMode.TAKING_OFF, FlightMode.HOVER, FlightMode.FORMATION, FlightMode.HOLD,
                            FlightMode.LANDING, FlightMode.FAILSAFE_LAND, FlightMode.STANDDOWN, FlightMode.FAILSAFE})
#: Wire modes of a vehicle on the ground: disarmed, landed, or with its motors stopped (KILLED is not airborne
#: to the state machine either). UNKNOWN (a daemon booting) is neither: it reports its phase a tick later.
GROUND_MODES = frozenset({FlightMode.IDLE, FlightMode.LANDED, FlightMode.KILLED})


@dataclass(frozen=True)
class Sample:
    k: int
    meas_time: float
    recv_time: float
    p: np.ndarray  # (3,) ENU
    v: np.ndarray  # (3,)
    mode: FlightMode

    @property
    def delay(self) -> float:
        return self.recv_time - self.meas_time


#: A STATE may be at most JUMP_FACTOR * max_speed * dt + JUMP_SLACK metres from the sender's previous accepted
#: state, dt the time between their measurement times: 1.5 x the fastest the daemon ever commands, and 0.2 m for
#: mocap noise, a mocap glitch of a few cm and the sender's own overshoot (at 3.64 m/s and T = 0.05 s: 0.47 m a sample).
JUMP_FACTOR = 1.5
JUMP_SLACK = 0.2  # m


def jump_bound(max_speed: float, dt: float) -> float:
    """The furthest (m) a neighbour may plausibly have moved in dt s (dt < 0 counts as 0)."""
    return JUMP_FACTOR * max_speed * max(dt, 0.0) + JUMP_SLACK


class NeighbourLink:
    """One neighbour j as heard by this agent."""

    def __init__(self, j: int, depth: int, stats_window: int = 200, *, max_speed: float | None = None,
                 recover_after: int = 10):
        """max_speed: m/s, the fastest the neighbour can fly (None: no plausibility check);
        recover_after: consistent implausible states in a row after which they become the track."""
        self.j = j
        self.samples: deque[Sample] = deque(maxlen=max(depth, 1))
        self.delays: deque[float] = deque(maxlen=stats_window)
        self.max_speed = max_speed
        self.recover_after = max(int(recover_after), 1)
        self.candidate: deque[Sample] = deque(maxlen=max(depth, self.recover_after))  # rejected, consistent so far
        self.received = 0
        self.expected = 0  # samples the sender's k sequence says we should have had
        self.duplicates = 0
        self.out_of_order = 0
        self.future = 0
        self.implausible = 0
        self.track_switches = 0  # times the candidate track replaced the accepted one
        self.last_jump: tuple[float, float, float] | None = None  # (distance, dt, bound) of the last rejection
        self.sighted: Sample | None = None  # the newest state dropped only as "future" (see seen)

    @property
    def latest(self) -> Sample | None:
        return self.samples[-1] if self.samples else None

    @property
    def seen(self) -> Sample | None:
        """The newest place and mode the neighbour claimed: the latest accepted sample, or a newer one dropped
        only for its timing (its clock is off: ``future``). For the obstacle view (who is where, in which
        mode), never for the control law."""
        s, f = self.latest, self.sighted
        if f is None or (s is not None and s.recv_time >= f.recv_time):
            return s
        return f

    def accept(self, msg: State, recv_time: float, k_now: int, *, future_tolerance: float) -> str | None:
        """Store a STATE; return None if kept, else the reason it was dropped.

        Plausibility (when ``max_speed`` is set): a state further than
        ``jump_bound(max_speed, dt)`` = 1.5 max_speed dt + 0.2 m from the previous accepted one, dt the time
        between their ``meas_time`` (the sender's own clock for both), is dropped as ``implausible_jump`` and
        leaves the link as it was: the next state is checked against the same accepted one, so the real
        sender's states keep being used while someone publishes a forged track for it on the side.

        Recovery: the accepted track may itself be the wrong one (a forged state got in first, or the neighbour
        really jumped: mocap re-acquired it elsewhere, an estimator reset). The rejected states are kept as a
        candidate track while each is plausible against the previous one with a higher k; once
        ``recover_after`` of them arrive in a row with nothing accepted in between (default: a
        ``neighbour_timeout`` of samples, 10 at 20 Hz: the accepted track has been silent that long, and its
        edge would have gone stale anyway), the candidate replaces the accepted track. Any accepted state
        clears the candidate, so a forged track interleaved with a live sender never takes over. A neighbour
        silent for a while may also simply reappear as far as it could have flown meanwhile (the bound grows
        with dt).

        Limits: this stops spikes and glitches, not a forger who moves no faster than the bound (about 0.5 m a
        sample at 20 Hz with the default limits), nor one who speaks for a silent agent: the wire format is not
        signed, zenoh's TLS and access control (``security``) are the defence against that. A neighbour flown
        faster than the bound (a pilot in stand-down) is dropped until it slows down."""
        if msg.meas_time > recv_time + future_tolerance or msg.k > k_now + 1:
            self.future += 1
            # a sender whose clock is off is still somewhere: where it says it is, for the obstacle view only
            self.sighted = Sample(int(msg.k), float(msg.meas_time), float(recv_time),
                                  np.array(msg.position, dtype=float), np.array(msg.velocity, dtype=float),
                                  FlightMode(msg.mode))
            return "future"
        last = self.latest
        if last is not None:
            if msg.k == last.k:
                self.duplicates += 1
                return "duplicate"
            if msg.k < last.k:
                self.out_of_order += 1
                return "out_of_order"
        s = Sample(int(msg.k), float(msg.meas_time), float(recv_time), np.array(msg.position, dtype=float),
                   np.array(msg.velocity, dtype=float), FlightMode(msg.mode))
        if last is not None and not self._plausible(last, s):
            return self._reject(last, s)
        self.candidate.clear()
        self.expected += 1 if last is None else s.k - last.k
        self.samples.append(s)
        self.received += 1
        self.delays.append(s.delay)
        return None

    def _plausible(self, prev: Sample, s: Sample, record: bool = False) -> bool:
        if self.max_speed is None:
            return True
        dist = float(np.linalg.norm(s.p - prev.p))
        dt = s.meas_time - prev.meas_time
        bound = jump_bound(self.max_speed, dt)
        if record:
            self.last_jump = (dist, dt, bound)
        return dist <= bound

    def _reject(self, last: Sample, s: Sample) -> str | None:
        """An implausible state: count it, extend or restart the candidate track, switch to it when it is long
        enough (None: accepted as the new track)."""
        self.implausible += 1
        self._plausible(last, s, record=True)
        top = self.candidate[-1] if self.candidate else None
        if top is None or s.k <= top.k or not self._plausible(top, s):
            self.candidate.clear()
        self.candidate.append(s)
        if len(self.candidate) < self.recover_after:
            return "implausible_jump"
        self.expected += s.k - last.k
        self.samples.clear()
        for c in self.candidate:
            self.samples.append(c)
            self.delays.append(c.delay)
        self.received += len(self.candidate)
        self.candidate.clear()
        self.track_switches += 1
        return None

    def newest_at(self, k: int) -> Sample | None:
        """The newest sample with k_j <= k."""
        for s in reversed(self.samples):
            if s.k <= k:
                return s
        return None

    def loss(self) -> float:
        return 0.0 if self.expected <= 0 else max(0.0, 1.0 - self.received / self.expected)

    def stats(self, T: float, k_now: int, active: bool) -> EdgeStats:
        d = np.array(self.delays) * 1e3 if self.delays else np.zeros(1)
        last = self.latest
        tau = 255 if last is None else int(min(max(k_now - last.k, 0), 255))
        return EdgeStats(neighbour=self.j, mean_ms=float(d.mean()), p95_ms=float(np.percentile(d, 95)),
                         max_ms=float(d.max()), tau_samples=tau, loss=float(min(self.loss(), 1.0)), active=active)


@dataclass(frozen=True)
class EdgeUse:
    """One in-edge as protocol (5) sees it at sample k (or why it is not used)."""

    j: int
    a: float
    tau: int | None
    sample: Sample | None
    used: bool
    why: str  # "ok", "never heard", "no sample k - tau_ij yet", "stale", "tau > tau_max", "not in formation"
    injected: int = 0  # samples of tau added by delays.inject (tau = injected + what the link added)


INJECT_MARGIN = 4  # samples of history kept beyond tau_max + 2 when delays are injected


class NeighbourTable:
    def __init__(self, own_id: int, T: float, tau_max: int, timeout: float, future_tolerance: float = 0.05,
                 inject: Mapping[int, int] | None = None, max_speed: float | None = None,
                 recover_after: int | None = None):
        """inject: {j: tau_ij} samples added to every edge from j on top of the link's own delay
        (None: no injection, the newest sample is used). max_speed: m/s, the fastest a neighbour can fly
        (None: no plausibility check); recover_after: implausible but consistent states in a row that replace
        the accepted track (default ceil(timeout / T), at least 3); see NeighbourLink.accept."""
        self.own_id = own_id
        self.T = T
        self.tau_max = tau_max
        self.timeout = timeout
        self.future_tolerance = future_tolerance
        self.inject = None if inject is None else {int(j): int(t) for j, t in inject.items()}
        self.max_speed = max_speed
        self.recover_after = (max(3, math.ceil(timeout / T - 1e-9)) if recover_after is None
                              else int(recover_after))
        self.links: dict[int, NeighbourLink] = {}

    @property
    def depth(self) -> int:
        """Samples kept per neighbour: enough to find x_j(k - tau) for every tau <= tau_max + 1, from a
        newest sample up to one ahead of k; with injection a margin more for late and bunched arrivals."""
        return self.tau_max + 2 + (INJECT_MARGIN if self.inject is not None else 0)

    def all_silent(self, now: float) -> bool:
        """True when peers were heard and none has been within ``timeout``: the network, not one agent, is down
        (a single lost agent leaves the others heard, so this never follows from one agent's fault)."""
        heard = [ln.latest.recv_time for ln in self.links.values() if ln.latest is not None]
        return bool(heard) and now - max(heard) > self.timeout

    def link(self, j: int) -> NeighbourLink:
        if j not in self.links:
            self.links[j] = NeighbourLink(j, depth=self.depth, max_speed=self.max_speed,
                                          recover_after=self.recover_after)
        return self.links[j]

    def accept(self, msg: State, recv_time: float, k_now: int) -> str | None:
        if msg.sender == self.own_id:
            return "own"
        return self.link(msg.sender).accept(msg, recv_time, k_now, future_tolerance=self.future_tolerance)

    def edges(self, k: int, in_neighbours: dict[int, float], now: float) -> list[EdgeUse]:
        """The in-edges {j: a_ij} of the active graph, each with its tau and whether it is used.

        With injection the sample is the newest with k_j <= k - tau_ij, and "stale" means that
        nothing at all was heard from j within the timeout (the delayed sample is older by design)."""
        out = []
        for j, a in sorted(in_neighbours.items()):
            link = self.links.get(j)
            injected = self.inject.get(j, 0) if self.inject is not None else 0
            if link is None or link.latest is None:
                out.append(EdgeUse(j, a, None, None, False, "never heard", injected))
                continue
            if injected > self.tau_max:  # Remark 4: an edge delayed that long is a lost link
                out.append(EdgeUse(j, a, injected, None, False, "tau > tau_max", injected))
                continue
            s = link.newest_at(k - injected)
            if s is None:  # heard, but nothing yet as old as k - tau_ij
                why = "never heard" if self.inject is None else "no sample k - tau_ij yet"
                out.append(EdgeUse(j, a, None, None, False, why, injected))
                continue
            tau = k - s.k
            heard = link.latest.recv_time if injected else s.recv_time
            if now - heard > self.timeout:
                out.append(EdgeUse(j, a, tau, s, False, "stale", injected))
            elif tau > self.tau_max:
                out.append(EdgeUse(j, a, tau, s, False, "tau > tau_max", injected))
            elif s.mode != FlightMode.FORMATION:
                out.append(EdgeUse(j, a, tau, s, False, "not in formation", injected))
            else:
                out.append(EdgeUse(j, a, tau, s, True, "ok", injected))
        return out

    def positions(self, now: float) -> dict[int, np.ndarray]:
        """Latest fresh position of every neighbour heard (for the separation monitor)."""
        return {j: l.latest.p for j, l in self.links.items()
                if l.latest is not None and now - l.latest.recv_time <= self.timeout}

    def obstacles(self, now: float, own_p, dim: int, height: float) -> tuple[np.ndarray, dict[int, np.ndarray]]:
        """(own position, {j: position}) of every fresh peer, for the separation monitor.

        ``dim`` 3: the positions as measured. ``dim`` 2: a STATE carries no height, so the distance gets one
        more coordinate, the height above the ground: ``height`` (this agent's own, above its take-off ground)
        for itself and for a peer in the air (the formation flies in one plane), 0 for a peer on the ground
        (:data:`GROUND_MODES`): flying over a landed vehicle at the formation height is no violation."""
        own = np.asarray(own_p, dtype=float)[:dim]
        fresh = {j: l.seen for j, l in self.links.items()
                 if l.seen is not None and now - l.seen.recv_time <= self.timeout}
        if dim != 2:
            return own, {j: s.p[:dim] for j, s in fresh.items()}
        return np.append(own, height), {j: np.append(s.p[:2], 0.0 if s.mode in GROUND_MODES else height)
                                        for j, s in fresh.items()}

    def out_of_formation(self, now: float) -> dict[int, str]:
        """{j: why} of every peer in the formation's way: heard within ``timeout`` in an airborne mode other
        than FORMATION (it holds, hovers, lands or is flown by a pilot: the formation would carry the others
        into it), or silent past ``timeout`` after it was last heard in the air (its own daemon holds on
        NetworkLost, PX4 holds on offboard loss: where it is, nobody knows). A silence counts only while
        another peer was heard within ``timeout / 2``: when every peer falls silent together the network is
        down, which is NetworkLost's business (:meth:`all_silent`), not one agent's fault. A peer last heard
        on the ground, or never heard, is in nobody's way. A peer whose clock is off (its states dropped as
        ``future``) is heard here all the same (:attr:`NeighbourLink.seen`): it hovers somewhere."""
        out: dict[int, str] = {}
        latest = {j: l.seen for j, l in sorted(self.links.items()) if l.seen is not None}
        for j, s in latest.items():
            if s.mode not in AIRBORNE_MODES:
                continue
            age = now - s.recv_time
            if age <= self.timeout:
                if s.mode != FlightMode.FORMATION:
                    out[j] = s.mode.name
            elif any(now - o.recv_time <= self.timeout / 2 for m, o in latest.items() if m != j):
                out[j] = f"silent for {age:.2f} s, last heard in {s.mode.name}"
        return out

    def stats(self, k_now: int, active: set[int]) -> list[EdgeStats]:
        return [l.stats(self.T, k_now, j in active) for j, l in sorted(self.links.items())]


async def gather(table: NeighbourTable, want, k: int, deadline: float, now, arrived: asyncio.Event) -> None:
    """Wait, at most until ``deadline`` (t_k + gather), for each agent in ``want`` to have sent its sample
    k (with delays.inject, k - tau_ij: the sample each edge will use). ``arrived`` is set by the receiver
    on every STATE taken."""
    inject = table.inject or {}
    want = [j for j in want if j in table.links]
    while want:
        want = [j for j in want if table.links[j].latest is None or table.links[j].latest.k < k - inject.get(j, 0)]
        remaining = deadline - now()
        if not want or remaining <= 0:
            return
        arrived.clear()
        try:
            await asyncio.wait_for(arrived.wait(), remaining)
        except asyncio.TimeoutError:
            return
