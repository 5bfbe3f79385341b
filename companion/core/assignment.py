"""Which agent takes which formation slot, and whether the way in is clear.

Agents hovering on a spawn line and told to take the formation's slots in id
order can cross through one another on the way in (in SITL agents 1 and 3
passed through agent 2). With ``formation.assign: auto`` the ground assigns
the slots once, at START, by

    sigma = argmin over permutations of  sum_i |p_i - s_sigma(i)|^2,

p_i where agent i hovers, s_m the position of slot m at the formation's
sample kappa = 0. Squared distances, not the bottleneck (min of the largest
distance), because the minimum-sum-of-squares assignment is the one whose
straight-line paths, flown at proportional speed (all start and arrive
together), keep every pair apart whenever starts and goals are far enough
apart (Turpin, Michael, Kumar: CAPT, IJRR 2014; two crossing paths can always
be uncrossed at a lower sum of squares). It is also unchanged by translating
all the slots (the cross term sums to a constant over any permutation), so it
is the right one for k11 = 0 too, where the formation's centre is free.

The solver is a small Hungarian method (shortest augmenting paths, O(N^3)),
not scipy.optimize.linear_sum_assignment: it is the package's only use of
scipy, the package is the same on the flight computers (where scipy adds
tens of MB to install for nothing the daemon runs), and N is a swarm's size.
Pure functions over numpy arrays; no IO.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Clearance", "assign_slots", "assignment_cost", "entry_clearance", "hungarian", "path_clearance"]


def hungarian(cost: np.ndarray) -> np.ndarray:
    """Minimum-cost perfect assignment of a square cost matrix: ``col[i]`` for each row i.

    The shortest-augmenting-path Hungarian method with row and column
    potentials (Kuhn-Munkres, in the O(N^3) form), vectorised over columns.
    """
    c = np.asarray(cost, dtype=float)
    if c.ndim != 2 or c.shape[0] != c.shape[1]:
        raise ValueError(f"cost must be a square matrix, got shape {c.shape}")
    if not np.all(np.isfinite(c)):
        raise ValueError("cost must be finite")
    n = c.shape[0]
    u = np.zeros(n + 1)  # row potentials (1-based; 0 is the virtual start)
    v = np.zeros(n + 1)  # column potentials
    row_of = np.zeros(n + 1, dtype=np.int64)  # row_of[j]: row matched to column j (0: free)
    way = np.zeros(n + 1, dtype=np.int64)
    for i in range(1, n + 1):
        row_of[0] = i
        j0 = 0
        minv = np.full(n + 1, np.inf)
        used = np.zeros(n + 1, dtype=bool)
        while True:  # grow the alternating tree until it reaches a free column
            used[j0] = True
            i0 = row_of[j0]
            free = ~used
            free[0] = False
            reduced = c[i0 - 1] - u[i0] - v[1:]
            better = free[1:] & (reduced < minv[1:])
            minv[1:][better] = reduced[better]
            way[1:][better] = j0
            masked = np.where(free, minv, np.inf)
            j1 = int(np.argmin(masked))
            delta = masked[j1]
            u[row_of[used]] += delta
            v[used] -= delta
            minv[free] -= delta
            j0 = j1
            if row_of[j0] == 0:
                break
        while j0:  # augment along the path back to the start
            j1 = way[j0]
            row_of[j0] = row_of[j1]
            j0 = j1
    col = np.empty(n, dtype=np.int64)
    col[row_of[1:] - 1] = np.arange(n)
    return col


def _squared(positions: np.ndarray, slots: np.ndarray) -> np.ndarray:
    p = np.asarray(positions, dtype=float)
    s = np.asarray(slots, dtype=float)
    if p.ndim != 2 or p.shape != s.shape:
        raise ValueError(f"positions and slots must both have shape (N, D), got {p.shape} and {s.shape}")
    return np.sum((p[:, None, :] - s[None, :, :]) ** 2, axis=2)


def assignment_cost(positions: np.ndarray, slots: np.ndarray, perm) -> float:
    """sum_i |p_i - s_perm[i]|^2 (m^2)."""
    d2 = _squared(positions, slots)
    perm = np.asarray(perm, dtype=np.int64)
    return float(d2[np.arange(len(perm)), perm].sum())


def assign_slots(positions: np.ndarray, slots: np.ndarray) -> np.ndarray:
    """The slot of each agent (0-based: ``perm[i]`` for agent index i) minimising
    the sum of squared distances from ``positions`` (N, D) to ``slots`` (N, D).

    Ties keep the identity: when id order is already as short, nobody swaps.
    """
    d2 = _squared(positions, slots)
    n = d2.shape[0]
    perm = hungarian(d2)
    ident = np.arange(n)
    best, same = d2[ident, perm].sum(), d2[ident, ident].sum()
    if same <= best + 1e-12 * max(1.0, best):
        return ident
    return perm


@dataclass(frozen=True)
class Clearance:
    """The closest approach of any pair on straight-line paths: ``distance`` (m)
    between agents ``i`` and ``j`` (0-based) at fraction ``s`` of the way."""

    distance: float
    i: int
    j: int
    s: float


def entry_clearance(start: np.ndarray, goal: np.ndarray) -> Clearance:
    """Minimum distance between any two agents that move from ``start`` to ``goal``
    (both (N, D)) on straight lines at proportional speed: x_i(s) = start_i +
    s (goal_i - start_i), s in [0, 1], the same s for every agent (all leave
    and arrive together). For N < 2 the distance is infinite."""
    a = np.asarray(start, dtype=float)
    b = np.asarray(goal, dtype=float)
    if a.ndim != 2 or a.shape != b.shape:
        raise ValueError(f"start and goal must both have shape (N, D), got {a.shape} and {b.shape}")
    n = a.shape[0]
    if n < 2:
        return Clearance(float("inf"), 0, 0, 0.0)
    i, j = np.triu_indices(n, 1)
    d0 = a[i] - a[j]  # the pair's separation at s = 0
    dd = (b[i] - b[j]) - d0  # and how it changes by s = 1
    den = np.sum(dd * dd, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(den > 0, -np.sum(d0 * dd, axis=1) / np.where(den > 0, den, 1.0), 0.0)
    s = np.clip(s, 0.0, 1.0)
    dist = np.linalg.norm(d0 + s[:, None] * dd, axis=1)
    m = int(np.argmin(dist))
    return Clearance(float(dist[m]), int(i[m]), int(j[m]), float(s[m]))


def path_clearance(paths: np.ndarray) -> Clearance:
    """Minimum distance between any two agents along sampled paths (K, N, D), e.g. h over the
    entry of a formation; ``s`` is the fraction of the samples at which it occurs."""
    x = np.asarray(paths, dtype=float)
    if x.ndim != 3:
        raise ValueError(f"paths must have shape (K, N, D), got {x.shape}")
    k, n, _ = x.shape
    if n < 2 or k < 1:
        return Clearance(float("inf"), 0, 0, 0.0)
    i, j = np.triu_indices(n, 1)
    dist = np.linalg.norm(x[:, i] - x[:, j], axis=2)  # (K, pairs)
    kk, m = np.unravel_index(int(np.argmin(dist)), dist.shape)
    return Clearance(float(dist[kk, m]), int(i[m]), int(j[m]), float(kk / max(k - 1, 1)))
