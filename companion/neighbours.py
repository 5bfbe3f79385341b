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

With ``inject`` (``delays.inject``: the paper's experiment 2) the table delays
each edge by the configured tau_ij on top of the transport: edge (i, j) uses
the newest sample with k_j <= k - tau_ij, i.e. x_j(k - tau_ij) indexed by the
sender's own sample. Its tau is then tau_ij while the link delivers within
tau_ij samples, and the link's own when it is slower (a late or lost sample is
never replaced by a newer one); past tau_max it is dropped like any other.

The measured delay of a message is receive time - measurement time (both
swarm clock); the statistics per edge (mean, p95, max, loss, and the link's
own tau) go into HEALTH and the flight record.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from .wire import EdgeStats, FlightMode, State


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


class NeighbourLink:
    """One neighbour j as heard by this agent."""

    def __init__(self, j: int, depth: int, stats_window: int = 200):
        self.j = j
        self.samples: deque[Sample] = deque(maxlen=max(depth, 1))
        self.delays: deque[float] = deque(maxlen=stats_window)
        self.received = 0
        self.expected = 0  # samples the sender's k sequence says we should have had
        self.duplicates = 0
        self.out_of_order = 0
        self.future = 0

    @property
    def latest(self) -> Sample | None:
        return self.samples[-1] if self.samples else None

    def accept(self, msg: State, recv_time: float, k_now: int, *, future_tolerance: float) -> str | None:
        """Store a STATE; return None if kept, else the reason it was dropped."""
        if msg.meas_time > recv_time + future_tolerance or msg.k > k_now + 1:
            self.future += 1
            return "future"
        last = self.latest
        if last is not None:
            if msg.k == last.k:
                self.duplicates += 1
                return "duplicate"
            if msg.k < last.k:
                self.out_of_order += 1
                return "out_of_order"
            self.expected += msg.k - last.k
        else:
            self.expected += 1
        s = Sample(int(msg.k), float(msg.meas_time), float(recv_time), np.array(msg.position, dtype=float),
                   np.array(msg.velocity, dtype=float), FlightMode(msg.mode))
        self.samples.append(s)
        self.received += 1
        self.delays.append(s.delay)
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
                 inject: Mapping[int, int] | None = None):
        """inject: {j: tau_ij} samples added to every edge from j on top of the link's own delay
        (None: no injection, the newest sample is used)."""
        self.own_id = own_id
        self.T = T
        self.tau_max = tau_max
        self.timeout = timeout
        self.future_tolerance = future_tolerance
        self.inject = None if inject is None else {int(j): int(t) for j, t in inject.items()}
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
            self.links[j] = NeighbourLink(j, depth=self.depth)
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

    def stats(self, k_now: int, active: set[int]) -> list[EdgeStats]:
        return [l.stats(self.T, k_now, j in active) for j, l in sorted(self.links.items())]
