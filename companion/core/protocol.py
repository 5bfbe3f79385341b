"""The formation protocol (5) with the formation acceleration (6).

    u_i(k) = K1 (x_i(k) - h_i(k)) + h_ia(k)
           + K2 sum_{j in N_i(k)} a_ij(k) (x_j(k - tau_ij) - h_j(k - tau_ij) - x_i(k) + h_i(k))      (5)
    h_ia(k) = (h_iv(k+1) - h_iv(k)) / T                                                               (6)

applied per axis with x = [p, v], K1 = [k11, k12], K2 = [k21, k22]. Writing
eps = x - h (the paper's epsilon), (5) is

    u_i = K1 eps_i(k) + h_ia(k) + K2 sum_j a_ij (eps_j(k - tau_ij) - eps_i(k)).

Arrays: ``eps`` has shape (N, 2, D): axis 1 is [position, velocity], axis 2
the spatial axes. A neighbour term is one *edge* e = (i, j, a_ij, tau_ij):
agent i hears agent j with weight a_ij and delay tau_ij samples.

The same function serves the whole swarm (the simulator: N agents, all
edges) and one agent (the daemon: N = 1, its own in-edges), so the flight
code and the reproduction of the paper compute u with one piece of code.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Gains:
    """K1 = [k11, k12] and K2 = [k21, k22] of protocol (5)."""

    k11: float
    k12: float
    k21: float
    k22: float

    @property
    def K1(self) -> np.ndarray:
        return np.array([self.k11, self.k12])

    @property
    def K2(self) -> np.ndarray:
        return np.array([self.k21, self.k22])


def protocol_input(
    eps_i: np.ndarray,
    h_ia: np.ndarray,
    eps_j_delayed: np.ndarray,
    edge_i: np.ndarray,
    a: np.ndarray,
    gains: Gains,
    eps_c: np.ndarray | None = None,
) -> np.ndarray:
    """u_i(k) of protocol (5) for every agent, vectorised over agents and axes.

    eps_i:          (N, 2, D) eps_i(k) = x_i(k) - h_i(k), rows [p, v].
    h_ia:           (N, D) formation acceleration (6).
    eps_j_delayed:  (E, 2, D) eps_j(k - tau_ij) for each edge, i.e.
                    x_j(k - tau_ij) - h_j(k - tau_ij) with h_j at the sender's
                    own sample.
    edge_i:         (E,) receiving agent of each edge (0-based into eps_i).
    a:              (E,) weights a_ij(k) > 0.
    eps_c:          (N, 2, D) the own error the neighbours' are compared with in
                    the sum, K2 sum_j a_ij (eps_j(k - tau_ij) - eps_c_i); None:
                    eps_i, protocol (5) as written (control.consensus, (R5) of
                    docs/control.md, passes the measured one in reference mode).
    Returns u:      (N, D).
    """
    eps_i = np.asarray(eps_i, dtype=float)
    n, _, d = eps_i.shape
    u = gains.k11 * eps_i[:, 0] + gains.k12 * eps_i[:, 1] + h_ia
    if len(edge_i):
        own = eps_i if eps_c is None else np.asarray(eps_c, dtype=float)
        diff = eps_j_delayed - own[edge_i]  # (E, 2, D)
        w = np.asarray(a, dtype=float)[:, None] * (gains.k21 * diff[:, 0] + gains.k22 * diff[:, 1])  # (E, D)
        idx = (np.asarray(edge_i, dtype=np.int64)[:, None] * d + np.arange(d)).ravel()
        u = u + np.bincount(idx, weights=w.ravel(), minlength=n * d).reshape(n, d)
    return u


def agent_input(eps_i: np.ndarray, h_ia: np.ndarray, eps_nbrs: np.ndarray, a: np.ndarray, gains: Gains,
                eps_c: np.ndarray | None = None) -> np.ndarray:
    """u_i(k) of protocol (5) for one agent (the daemon's call).

    eps_i: (2, D); h_ia: (D,); eps_nbrs: (M, 2, D) eps_j(k - tau_ij) of the
    M neighbours in use; a: (M,) their weights; eps_c: (2, D) the own error
    of the neighbour sum (None: eps_i; see protocol_input). Returns u_i: (D,).
    """
    eps_nbrs = np.asarray(eps_nbrs, dtype=float).reshape(-1, *np.shape(eps_i))
    m = eps_nbrs.shape[0]
    return protocol_input(
        np.asarray(eps_i, dtype=float)[None], np.asarray(h_ia, dtype=float)[None], eps_nbrs,
        np.zeros(m, dtype=np.int64), np.asarray(a, dtype=float).reshape(m), gains,
        None if eps_c is None else np.asarray(eps_c, dtype=float)[None],
    )[0]


def lost_edges(adjacencies, tau: np.ndarray, tau_max: int) -> list[tuple[int, int, int]]:
    """The edges (i, j, tau_ij), 0-based and sorted, of any of the adjacencies whose tau_ij exceeds tau_max:
    the links EdgeSet leaves out (Remark 4), so that the swarm flies as if they did not exist."""
    tau = np.asarray(tau, dtype=np.int64)
    found = set()
    for A in adjacencies:
        ii, jj = np.nonzero(np.asarray(A, dtype=float))
        found |= {(int(i), int(j), int(tau[i, j])) for i, j in zip(ii, jj) if tau[i, j] > tau_max}
    return sorted(found)


@dataclass(frozen=True)
class EdgeSet:
    """The in-edges of a topology with their delays, as flat arrays.

    Edges whose tau_ij exceeds tau_max are left out (the paper's Remark 4: a
    delay that large is a lost link).
    """

    edge_i: np.ndarray
    edge_j: np.ndarray
    a: np.ndarray
    tau: np.ndarray

    @classmethod
    def from_adjacency(cls, A: np.ndarray, tau: np.ndarray, tau_max: int) -> "EdgeSet":
        """A: (N, N) weights a_ij; tau: (N, N) integer delays tau_ij in samples."""
        A = np.asarray(A, dtype=float)
        tau = np.asarray(tau, dtype=np.int64)
        ii, jj = np.nonzero(A)
        keep = tau[ii, jj] <= tau_max
        ii, jj = ii[keep], jj[keep]
        return cls(ii.astype(np.int64), jj.astype(np.int64), A[ii, jj], tau[ii, jj].astype(np.int64))

    def __len__(self) -> int:
        return int(self.edge_i.size)

    @property
    def tau_top(self) -> int:
        """The largest tau_ij of the set (-1 when empty)."""
        try:
            return self._tau_top
        except AttributeError:
            top = int(self.tau.max()) if self.tau.size else -1
            object.__setattr__(self, "_tau_top", top)
            return top


class ErrorHistory:
    """Ring buffer of eps(k) = x(k) - h(k) for k - tau_max .. k.

    Reads before k = 0 return eps(0): the paper's assumption eps(k <= 0) =
    eps(0) (proof of Theorem 2).
    """

    def __init__(self, eps0: np.ndarray, tau_max: int):
        self.depth = int(tau_max) + 1
        self.buf = np.repeat(np.asarray(eps0, dtype=float)[None], self.depth, axis=0)
        self.k = 0

    def push(self, eps: np.ndarray) -> None:
        """Store eps(k + 1) and advance k."""
        self.k += 1
        self.buf[self.k % self.depth] = eps

    def delayed(self, edges: EdgeSet) -> np.ndarray:
        """eps_j(k - tau_ij) for every edge: (E, 2, D)."""
        if edges.tau_top >= self.depth:
            raise ValueError(f"an edge has tau = {edges.tau_top} samples but the history keeps {self.depth - 1}")
        slot = np.maximum(self.k - edges.tau, 0) % self.depth
        return self.buf[slot, edges.edge_j]

    @property
    def current(self) -> np.ndarray:
        return self.buf[self.k % self.depth]


def double_integrator_step(p: np.ndarray, v: np.ndarray, u: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray]:
    """Model (1): p(k+1) = p(k) + T v(k); v(k+1) = v(k) + T u(k)."""
    return p + T * v, v + T * u


def formation_error(eps: np.ndarray) -> float:
    """Df(k) = ||x(k) - h(k)||_2 over all agents, both channels and all axes (20)."""
    return float(np.sqrt(np.sum(np.square(eps))))
