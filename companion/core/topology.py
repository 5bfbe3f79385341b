"""Communication graphs, Laplacians and switching schedules (paper Section 2.1).

Conventions follow the paper: ``a_ij > 0`` means agent *i* hears agent *j*
(j is in N_i), the in-degree of i is ``sum_j a_ij`` and ``L = W - A``.
Agents are indexed 0..N-1 inside the library; configs and reports use the
paper's 1-based ids.

Everything here is a pure function over numpy arrays.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Graph:
    """A weighted directed graph given by its adjacency matrix ``A = (a_ij)``."""

    name: str
    A: np.ndarray

    def __post_init__(self) -> None:
        A = np.asarray(self.A, dtype=float)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"graph {self.name!r}: adjacency must be square, got shape {A.shape}")
        if not np.all(np.isfinite(A)) or np.any(A < 0):
            raise ValueError(f"graph {self.name!r}: weights a_ij must be finite and >= 0")
        if np.any(np.diag(A) != 0):
            raise ValueError(f"graph {self.name!r}: a_ii must be 0 (no self loops)")
        A.setflags(write=False)
        object.__setattr__(self, "A", A)

    @property
    def n(self) -> int:
        return self.A.shape[0]

    def edges(self) -> list[tuple[int, int, float]]:
        """(i, j, a_ij) for every edge, 0-based, i hears j."""
        ii, jj = np.nonzero(self.A)
        return [(int(i), int(j), float(self.A[i, j])) for i, j in zip(ii, jj)]


def adjacency_from_edges(n: int, edges, *, undirected: bool = False) -> np.ndarray:
    """Build A from (i, j[, a_ij]) tuples, 0-based, meaning *i hears j*."""
    A = np.zeros((n, n))
    for e in edges:
        i, j = int(e[0]), int(e[1])
        a = float(e[2]) if len(e) > 2 else 1.0
        if not (0 <= i < n and 0 <= j < n):
            raise ValueError(f"edge ({i}, {j}) outside 0..{n - 1}")
        if i == j:
            raise ValueError(f"edge ({i}, {j}) is a self loop")
        A[i, j] = a
        if undirected:
            A[j, i] = a
    return A


def laplacian(A: np.ndarray) -> np.ndarray:
    """L = W - A with W = diag(deg_in) (Section 2.1); L @ 1 = 0."""
    A = np.asarray(A, dtype=float)
    return np.diag(A.sum(axis=1)) - A


def d_max(adjacencies) -> float:
    """Largest diagonal entry of L(k) over all topologies (Theorem 1 (i))."""
    return float(max((np.asarray(A).sum(axis=1).max() for A in adjacencies), default=0.0))


def reachable_from(A: np.ndarray, root: int) -> np.ndarray:
    """Boolean mask of agents that *root* has a directed path to.

    Information flows j -> i when a_ij > 0, so root reaches i if there is a
    chain root -> ... -> i of "is heard by" links.
    """
    A = np.asarray(A)
    n = A.shape[0]
    heard_by = A.T > 0  # heard_by[j, i]: i hears j
    seen = np.zeros(n, dtype=bool)
    seen[root] = True
    frontier = [root]
    while frontier:
        j = frontier.pop()
        for i in np.nonzero(heard_by[j] & ~seen)[0]:
            seen[i] = True
            frontier.append(int(i))
    return seen


def spanning_tree_roots(A: np.ndarray) -> list[int]:
    """Agents that have a directed path to every other agent (0-based)."""
    n = np.asarray(A).shape[0]
    return [r for r in range(n) if reachable_from(A, r).all()]


def has_spanning_tree(A: np.ndarray) -> bool:
    """True if the directed graph contains a directed spanning tree (Section 2.1)."""
    return len(spanning_tree_roots(A)) > 0


@dataclass(frozen=True)
class Schedule:
    """A switching topology sigma(k): graph ``graphs[index[k]]`` is active at sample k.

    ``segments`` is a sequence of (graph index, length in samples). With
    ``repeat`` the sequence repeats from k = 0 for ever; otherwise the last
    graph stays active after the sequence ends.
    """

    graphs: tuple[Graph, ...]
    segments: tuple[tuple[int, int], ...]
    repeat: bool = True
    _index: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.graphs:
            raise ValueError("a schedule needs at least one graph")
        n = self.graphs[0].n
        if any(g.n != n for g in self.graphs):
            raise ValueError("all graphs of a schedule must have the same number of agents")
        if not self.segments:
            raise ValueError("a schedule needs at least one segment")
        for g, length in self.segments:
            if not 0 <= g < len(self.graphs):
                raise ValueError(f"schedule segment names graph index {g}, which does not exist")
            if length < 1:
                raise ValueError("every schedule segment must last at least one sample")
        idx = np.concatenate([np.full(length, g, dtype=np.int64) for g, length in self.segments])
        idx.setflags(write=False)
        object.__setattr__(self, "_index", idx)

    @classmethod
    def fixed(cls, graph: Graph) -> "Schedule":
        return cls(graphs=(graph,), segments=((0, 1),), repeat=True)

    @property
    def n(self) -> int:
        return self.graphs[0].n

    @property
    def period(self) -> int:
        """Samples in one pass through the segments."""
        return int(self._index.size)

    def graph_index(self, k) -> np.ndarray | int:
        """Index of the active graph at sample(s) k (k >= 0)."""
        k = np.asarray(k, dtype=np.int64)
        if self.repeat:
            out = self._index[k % self.period]
        else:
            out = self._index[np.minimum(k, self.period - 1)]
        return int(out) if out.ndim == 0 else out

    def graph_at(self, k: int) -> Graph:
        return self.graphs[self.graph_index(k)]

    def adjacency_at(self, k: int) -> np.ndarray:
        return self.graphs[self.graph_index(k)].A

    def d_max(self) -> float:
        used = sorted({g for g, _ in self.segments})
        return d_max(self.graphs[g].A for g in used)


def union_adjacency(adjacencies) -> np.ndarray:
    """The union graph: an edge wherever any of the graphs has one (weights summed)."""
    adjacencies = list(adjacencies)
    return np.sum([np.asarray(A, dtype=float) for A in adjacencies], axis=0)


def windows_have_spanning_tree(schedule: Schedule, window: int,
                               _unions: dict[frozenset, bool] | None = None) -> tuple[bool, int | None]:
    """Theorem 1 (ii) for windows of ``window`` samples.

    Checks that the union of G(k) over *every* window [k, k + window) has a
    spanning tree; for a repeating schedule every start k in one period is
    enough, for a non-repeating one every start up to the end of the
    sequence (after it the last graph holds for ever and must have a
    spanning tree by itself). Returns (ok, first failing start sample).
    Each distinct set of graphs is checked once (``_unions``: the verdicts so far, shared by
    :func:`min_spanning_window`'s calls); a schedule has few such sets, a period many windows.
    """
    if window < 1:
        raise ValueError("window must be at least one sample")
    unions = {} if _unions is None else _unions
    starts = range(schedule.period)
    for k0 in starts:
        ks = np.arange(k0, k0 + window)
        used = frozenset(np.unique(schedule.graph_index(ks)).tolist())
        ok = unions.get(used)
        if ok is None:
            ok = unions[used] = has_spanning_tree(union_adjacency(schedule.graphs[g].A for g in sorted(used)))
        if not ok:
            return False, k0
    if not schedule.repeat and not has_spanning_tree(schedule.graphs[schedule.segments[-1][0]].A):
        return False, schedule.period
    return True, None


def min_spanning_window(schedule: Schedule) -> int | None:
    """Smallest mu such that every window of mu samples has a spanning-tree union.

    This is the bound mu of Theorem 1 (ii) for this schedule; None when no
    window length works (the union over a whole period lacks a spanning tree,
    or a non-repeating schedule ends on a graph without one).
    """
    limit = schedule.period + (0 if schedule.repeat else 1)
    unions: dict[frozenset, bool] = {}
    if not windows_have_spanning_tree(schedule, limit, unions)[0]:
        return None
    lo, hi = 1, limit
    while lo < hi:  # the property is monotone in the window length
        mid = (lo + hi) // 2
        if windows_have_spanning_tree(schedule, mid, unions)[0]:
            hi = mid
        else:
            lo = mid + 1
    return lo


def random_sparse_graph(n: int, out_degree: int, rng: np.random.Generator, name: str = "random") -> Graph:
    """A random digraph with a directed ring (so it has a spanning tree) plus
    ``out_degree - 1`` random extra neighbours per agent; weights 1."""
    A = np.zeros((n, n))
    idx = np.arange(n)
    if n > 1:
        A[idx, (idx - 1) % n] = 1.0  # i hears i-1: a directed ring
    for _ in range(max(out_degree - 1, 0)):
        j = rng.integers(0, n, size=n)
        keep = j != idx
        A[idx[keep], j[keep]] = 1.0
    return Graph(name, A)
