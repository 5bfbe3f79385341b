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
dropped and counted as clock skew. The measured delay of a message is
receive time - measurement time (both swarm clock); the statistics per
edge (mean, p95, max, loss) go into HEALTH and the flight record.
"""

from __future__ import annotations

from collections import deque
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
    why: str  # "ok", "never heard", "stale", "tau > tau_max", "not in formation"


class NeighbourTable:
    def __init__(self, own_id: int, T: float, tau_max: int, timeout: float, future_tolerance: float = 0.05):
        self.own_id = own_id
        self.T = T
        self.tau_max = tau_max
        self.timeout = timeout
        self.future_tolerance = future_tolerance
        self.links: dict[int, NeighbourLink] = {}

    def link(self, j: int) -> NeighbourLink:
        if j not in self.links:
            self.links[j] = NeighbourLink(j, depth=self.tau_max + 2)
        return self.links[j]

    def accept(self, msg: State, recv_time: float, k_now: int) -> str | None:
        if msg.sender == self.own_id:
            return "own"
        return self.link(msg.sender).accept(msg, recv_time, k_now, future_tolerance=self.future_tolerance)

    def edges(self, k: int, in_neighbours: dict[int, float], now: float) -> list[EdgeUse]:
        """The in-edges {j: a_ij} of the active graph, each with its tau and whether it is used."""
        out = []
        for j, a in sorted(in_neighbours.items()):
            link = self.links.get(j)
            s = link.newest_at(k) if link else None
            if s is None:
                out.append(EdgeUse(j, a, None, None, False, "never heard"))
                continue
            tau = k - s.k
            if now - s.recv_time > self.timeout:
                out.append(EdgeUse(j, a, tau, s, False, "stale"))
            elif tau > self.tau_max:
                out.append(EdgeUse(j, a, tau, s, False, "tau > tau_max"))
            elif s.mode != FlightMode.FORMATION:
                out.append(EdgeUse(j, a, tau, s, False, "not in formation"))
            else:
                out.append(EdgeUse(j, a, tau, s, True, "ok"))
        return out

    def positions(self, now: float) -> dict[int, np.ndarray]:
        """Latest fresh position of every neighbour heard (for the separation monitor)."""
        return {j: l.latest.p for j, l in self.links.items()
                if l.latest is not None and now - l.latest.recv_time <= self.timeout}

    def stats(self, k_now: int, active: set[int]) -> list[EdgeStats]:
        return [l.stats(self.T, k_now, j in active) for j, l in sorted(self.links.items())]
