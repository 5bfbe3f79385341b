"""The in-process swarm simulator: all agents, one process, faster than real time.

Each sample k it evaluates protocol (5) for every agent, reading
eps_j(k - tau_ij) from a history of the formation errors, switches the
topology by the schedule, and advances the plant: the paper's double
integrator (1) or the realistic multirotor (PX4-like velocity loop +
attitude lag, with mocap noise and latency).

Two loops:

* the ideal plant (1) runs on :class:`_IdealSwarm`, a flat-array kernel:
  buffers allocated once, the delayed errors eps_j(k - tau_ij) read from a
  sliding window of the history through flat indices computed once per
  topology, Df (20) a chunk of samples at a time, and B scenarios of one n,
  dim and T stacked on one agent axis (:func:`simulate_batch`). For
  :func:`simulate` it evaluates (5) with the same floating-point operations,
  in the same order, as ``companion.core.protocol.protocol_input`` (the
  function the daemon calls per tick), so its trajectories and Df are the
  ones a loop over ``protocol_input`` and ``ErrorHistory`` gives, bit for bit
  (tests/sim_harness/test_sim_fast.py holds the two side by side); batches
  default to a factored form of the neighbour sum, equal up to rounding;
* the realistic plant runs the step-by-step loop over ``protocol_input``
  and ``ErrorHistory`` itself (vehicle model, mocap noise, reference mode).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from companion.core.formation import (
    Formation,
    FormationSequence,
    RigidFormation,
    sample,
    tracked_point,
)
from companion.core.protocol import EdgeSet, ErrorHistory, protocol_input
from companion.core.reference import Tracking, anchor, formation_jerk, reference_step, tracking_setpoint
from companion.scenario import Scenario

from .plants import DoubleIntegrator, Multirotor, MultirotorParams

CHUNK = 256  # samples of h computed at once (at most; fewer for large batches), and the progress period
_ROWS = 1 << 16  # bound on samples x agents per chunk of the ideal kernel (its buffers stay in cache)
_USE_SPARSE = True  # the factored form's neighbour sum by scipy.sparse when available (tests switch it off)


@dataclass
class SimResult:
    """Trajectories of a run. Arrays indexed by sample k; p, v, hp, hv and Df
    have steps + 1 rows (k = 0..steps), u and graph have steps rows."""

    scenario: Scenario
    plant: str
    steps: int
    p: np.ndarray | None
    v: np.ndarray | None
    u: np.ndarray | None
    hp: np.ndarray | None
    hv: np.ndarray | None
    Df: np.ndarray
    Df_rel: np.ndarray
    graph: np.ndarray
    dropped_edges: list[tuple[int, int, int]] = field(default_factory=list)

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.steps + 1) * self.scenario.T


def simulate(sc: Scenario, steps: int, *, plant: str = "ideal", params: MultirotorParams | None = None,
             seed: int = 0, record: bool = True, progress: Callable[[int], None] | None = None,
             limits: tuple[float, float] | None = None, control: str = "direct",
             tracking: Tracking | None = None) -> SimResult:
    """Run ``steps`` samples of the closed loop.

    plant: "ideal" (eq. 1) or "realistic" (sim_harness.plants.Multirotor).
    record: keep full trajectories (False keeps only Df, for benchmarks).
    limits: optional (max velocity, max acceleration) clamps on the setpoint.
    progress: called with the number of samples done, every CHUNK samples.
    control: "direct" (u from the measured state, v_sp = v + T u: the paper's
    protocol as written) or "reference" (protocol (5) on an internal double
    integrator that the vehicle tracks, companion.core.reference). On the
    ideal plant the two are the same.
    """
    if control not in ("direct", "reference"):
        raise ValueError(f"unknown control mode {control!r}: expected 'direct' or 'reference'")
    if plant == "ideal":
        return _IdealSwarm([sc], steps).run(record=record, limits=limits, progress=progress)[0]
    if plant == "realistic":
        return _simulate_realistic(sc, steps, params=params, seed=seed, record=record, progress=progress,
                                   limits=limits, control=control, tracking=tracking)
    raise ValueError(f"unknown plant {plant!r}: expected 'ideal' or 'realistic'")


def simulate_batch(scenarios: Sequence[Scenario], steps: int, *, limits: tuple[float, float] | None = None,
                   progress: Callable[[int], None] | None = None, bitwise: bool = False) -> list[SimResult]:
    """Run B scenarios of one n, dim and T on the ideal plant (1) in one array pass.

    The scenarios may differ in everything else: gains K1, K2, formation h_i,
    delays tau_ij (and tau_max), topologies a_ij(k) and their schedules,
    initial states. Agent i of scenario b is agent b n + i of one swarm of
    B n agents whose edges never cross scenarios, so the per-sample cost of
    the Python loop is paid once for all B. For gain sweeps, tuning and
    Monte Carlo runs.

    bitwise=False (default) evaluates the neighbour sum of (5) in the
    factored form (5') (see _IdealSwarm): each scenario's Df (20) is
    ``simulate(scenario, steps, record=False, limits=limits)``'s up to
    rounding (relative ~1e-15 on a converging run), about twice as fast as
    bitwise=True, which gives simulate's numbers bit for bit.

    Returns one SimResult per scenario, as ``simulate(..., record=False)``
    does (trajectories None; Df, Df_rel, graph and dropped_edges set).
    Raises ValueError when the scenarios do not share n, dim and T, naming
    what differs.
    """
    scenarios = list(scenarios)
    if not scenarios:
        raise ValueError("simulate_batch needs at least one scenario")
    first = scenarios[0]
    for b, sc in enumerate(scenarios[1:], start=1):
        for attr in ("n", "dim", "T"):
            if getattr(sc, attr) != getattr(first, attr):
                raise ValueError(
                    f"simulate_batch needs one n, dim and T for all scenarios: scenario {b} ({sc.name!r}) has "
                    f"{attr} = {getattr(sc, attr)}, scenario 0 ({first.name!r}) has {attr} = {getattr(first, attr)}")
    return _IdealSwarm(scenarios, steps, bitwise=bitwise).run(record=False, limits=limits, progress=progress)


# --------------------------------------------------------------------------
# Ideal plant: the flat-array kernel
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class _Edges:
    """The E in-edges (i, j, a_ij, tau_ij) active at one sample in every scenario, laid out for one
    evaluation of the neighbour sum of (5) per sample (layouts as in :class:`_IdealSwarm`).

    idx:  flat indices into the window of slots k - tau_max .. k. Protocol form: (2, 2, D, E) into W,
          [0, c, x, e] is eps_j(k - tau_ij) of edge e, channel c (0: p, 1: v), axis x, and [1, c, x, e]
          eps_i(k) of its receiver i. Factored form: (D, E) into S, s_j(k - tau_ij) axis x.
    bins: (D E,) the entry x M + i of u (D, M) that each (axis, edge) term adds to.
    a:    a_ij of each edge, (D, E); None in the factored form when all are 1.
    k21, k22: K2 of each edge, (D, E), or floats when one value serves all (protocol form).
    deg:  (D, M) in-degree d_i = sum_j a_ij of each agent (factored form).
    A:    the factored form's whole neighbour sum as a sparse (D M, window) matrix: a_ij at (bins, idx)
          and -d_i at s_i(k), one gather-multiply-add pass (scipy.sparse; None without it: take, bincount).
    """

    idx: np.ndarray
    bins: np.ndarray
    a: np.ndarray | None
    k21: np.ndarray | float | None = None
    k22: np.ndarray | float | None = None
    deg: np.ndarray | None = None
    A: object = None

    @property
    def size(self) -> int:
        return int(self.idx.shape[-1])


class _IdealSwarm:
    """B scenarios of one n, dim and T as one swarm of M = B n agents (agent i of scenario b is b n + i)
    on the ideal plant (1).

    Arrays are axis-major: p, v, u and h are (D, M), so every per-sample
    operation runs over contiguous memory, into buffers allocated once. The
    formation errors eps(k) = x(k) - h(k) live in a window ``W`` of
    tau_max + K + 1 slots of shape (2, D, M) ([p, v] channels): eps(k) is
    slot tau_max + (k - c0) in the chunk of K samples from c0, so
    eps_j(k - tau_ij) is at a fixed offset from eps(k) and one set of flat
    indices per topology gathers every edge (no per-sample index arithmetic).
    At the end of a chunk Df (20) of its K samples is computed at once, the
    last tau_max + 1 slots move to the front and h of the next K samples is
    sampled. Slots before k = 0 hold eps(0): the paper's eps(k <= 0) = eps(0).

    The neighbour sum of (5) is evaluated in one of two forms:

    * ``bitwise=True``, the protocol form: per edge
      a_ij (k21 (e_jp(k - tau_ij) - e_ip(k)) + k22 (e_jv(k - tau_ij) - e_iv(k))),
      summed per receiver in edge order: protocol_input's operations in its
      order, so the bits of a loop over protocol_input (and Df (20) by the
      same sums as _errors);
    * ``bitwise=False``, the factored form (5'): with s_i = k21 e_ip + k22 e_iv
      (per axis) kept in a window ``S`` like eps,

          sum_j a_ij (s_j(k - tau_ij) - s_i(k)) = sum_j a_ij s_j(k - tau_ij) - d_i s_i(k),   d_i = sum_j a_ij,

      one value per (edge, axis) to gather instead of four: equal to (5) up to
      rounding (relative 1e-16 per sample), about twice as fast on large batches.
    """

    def __init__(self, scenarios: list[Scenario], steps: int, *, bitwise: bool = True):
        first = scenarios[0]
        self.scenarios, self.steps, self.bitwise = scenarios, int(steps), bitwise
        self.B, self.n, self.d, self.T = len(scenarios), first.n, first.dim, first.T
        DoubleIntegrator(self.T)  # validates T
        self.M = self.B * self.n
        self.tau_max = max(int(sc.tau_max) for sc in scenarios)
        self.K = max(8, min(CHUNK, _ROWS // self.M))
        memo: dict[tuple[int, int, int], tuple[list[EdgeSet], list[tuple[int, int, int]]]] = {}
        for sc in scenarios:  # scenarios of a sweep share their schedule and delays: scan them once
            key = (id(sc.schedule), id(sc.tau), int(sc.tau_max))
            if key not in memo:
                memo[key] = _edge_sets(sc)
        self.edge_sets = [memo[(id(sc.schedule), id(sc.tau), int(sc.tau_max))][0] for sc in scenarios]
        self.dropped = [memo[(id(sc.schedule), id(sc.tau), int(sc.tau_max))][1] for sc in scenarios]
        self.graph_of_k = np.array([sc.schedule.graph_index(np.arange(steps)) for sc in scenarios],
                                   dtype=np.int64).reshape(self.B, steps)
        switch = np.ones(steps, dtype=bool)  # k = 0 and the samples where some scenario's topology switches
        switch[1:] = np.any(self.graph_of_k[:, 1:] != self.graph_of_k[:, :-1], axis=0)
        self.switch = switch.tolist()
        self._cache: dict[tuple[int, ...], _Edges] = {}
        gains = [sc.gains for sc in scenarios]
        self.k11 = self._per_agent([g.k11 for g in gains])
        self.k12 = self._per_agent([g.k12 for g in gains])
        self.k21, self.k22 = [g.k21 for g in gains], [g.k22 for g in gains]
        self.k21_agent, self.k22_agent = self._per_agent(self.k21), self._per_agent(self.k22)
        groups: dict[object, tuple[_Sampler, list[int]]] = {}  # equal formations are sampled once
        for b, sc in enumerate(scenarios):
            key = _formation_key(sc.formation, sc.exact)
            if key not in groups:
                groups[key] = (_Sampler(sc.formation, sc.exact, self.T, self.K + 1), [])
            groups[key][1].append(b)
        self.groups = list(groups.values())
        self.h = np.empty((3, self.K + 1, self.d, self.M))  # h_ip, h_iv, h_ia of the chunk

    def _per_agent(self, values: list[float]) -> np.ndarray | float:
        """One gain per scenario, as a float when all scenarios share it, else a (D, M) array."""
        if all(x == values[0] for x in values):
            return float(values[0])
        return np.tile(np.repeat(np.asarray(values, dtype=float), self.n), (self.d, 1))

    def edges(self, k: int) -> _Edges:
        """The edges active at sample k (a few combinations of topologies recur: cached)."""
        combo = tuple(self.graph_of_k[:, k].tolist())
        e = self._cache.get(combo)
        if e is None:
            if len(self._cache) >= 16:
                self._cache.pop(next(iter(self._cache)))
            e = self._cache[combo] = self._build_edges(combo)
        return e

    def _build_edges(self, combo: tuple[int, ...]) -> _Edges:
        n, d, M, tm = self.n, self.d, self.M, self.tau_max
        sets = [self.edge_sets[b][g] for b, g in enumerate(combo)]
        ei = np.concatenate([es.edge_i + b * n for b, es in enumerate(sets)])  # sorted by i, as EdgeSet's
        ej = np.concatenate([es.edge_j + b * n for b, es in enumerate(sets)])
        tau = np.concatenate([es.tau for es in sets])
        a = np.concatenate([es.a for es in sets])
        bins = (np.arange(d)[:, None] * M + ei[None, :]).ravel().astype(np.intp)
        if not self.bitwise:
            # window-relative flat index of s at (slot, axis x, agent): (slot D + x) M + agent
            idx = (((tm - tau)[None, :] * d + np.arange(d)[:, None]) * M + ej[None, :]).astype(np.intp)
            deg = np.tile(np.bincount(ei, weights=a, minlength=M), (d, 1))
            a_d = np.tile(a, (d, 1))
            try:
                from scipy.sparse import csr_matrix
            except ImportError:  # pragma: no cover - scipy comes with the sim extra
                csr_matrix = None
            A = None
            if csr_matrix is not None and _USE_SPARSE:
                own = np.arange(d * M)  # -d_i s_i(k): row x M + i, column (tau_max D + x) M + i
                A = csr_matrix((np.concatenate([a_d.ravel(), -deg.ravel()]),
                                (np.concatenate([bins, own]), np.concatenate([idx.ravel(), tm * d * M + own]))),
                               shape=(d * M, (tm + 1) * d * M))
            return _Edges(idx, bins, None if np.all(a == 1.0) else a_d, deg=deg, A=A)
        # window-relative flat index of eps at (slot, channel c, axis x, agent): ((slot 2 + c) D + x) M + agent
        slot_agent = np.stack([(tm - tau) * (2 * d * M) + ej, tm * (2 * d * M) + ei])  # (2, E)
        cx = (np.arange(2)[:, None] * d + np.arange(d)[None, :]) * M  # (2, D)
        idx = (slot_agent[:, None, None, :] + cx[None, :, :, None]).astype(np.intp)

        def per_edge(values):
            if all(x == values[0] for x in values):
                return float(values[0])
            return np.tile(np.repeat(np.asarray(values, dtype=float), [len(es) for es in sets]), (d, 1))

        return _Edges(idx, bins, np.tile(a, (d, 1)), per_edge(self.k21), per_edge(self.k22))

    def formation(self, k0: int, k1: int) -> np.ndarray:
        """h_ip, h_iv and h_ia (6) of all agents at samples k0 .. k1 - 1: (3, k1 - k0, D, B', n), B' = B or
        1 when every scenario has the same formation (broadcast over the batch, unless n is so small
        that broadcasting costs more than copying)."""
        ks = np.arange(k0, k1)
        if len(self.groups) == 1 and (self.B == 1 or self.n >= 32):
            return self.groups[0][0].sample_into(ks)[:, :, :, None, :]
        h = self.h[:, :ks.size].reshape(3, ks.size, self.d, self.B, self.n)
        for sampler, members in self.groups:
            hg = sampler.sample_into(ks)[:, :, :, None, :]
            if len(members) == self.B:
                h[...] = hg
            else:
                h[:, :, :, members] = hg
        return h

    def run(self, *, record: bool, limits: tuple[float, float] | None,
            progress: Callable[[int], None] | None) -> list[SimResult]:
        B, n, d, M, T, K, tm, steps = self.B, self.n, self.d, self.M, self.T, self.K, self.tau_max, self.steps
        bitwise = self.bitwise
        p = np.concatenate([np.asarray(sc.p0, dtype=float).reshape(n, d) for sc in self.scenarios]).T.copy()
        v = np.concatenate([np.asarray(sc.v0, dtype=float).reshape(n, d) for sc in self.scenarios]).T.copy()
        P, V, U, HP, HV = _trajectories(steps, M, d, record)
        Df = np.empty((steps + 1, B))
        Df_rel = np.empty((steps + 1, B))
        errors = _Errors(K + 1, B, n, d, bitwise=bitwise)

        W = np.empty((tm + K + 1, 2, d, M))  # eps
        Wflat = W.reshape(-1)
        S = None if bitwise else np.empty((tm + K + 1, d, M))  # s = k21 e_p + k22 e_v (factored form)
        Sflat = None if bitwise else S.reshape(-1)
        k11, k12, k21, k22 = self.k11, self.k12, self.k21_agent, self.k22_agent
        c0 = 0
        W3 = W.reshape(tm + K + 1, 2, d, B, n)  # W, p, v, u and h by scenario (h may broadcast over them)
        p3, v3 = p.reshape(d, B, n), v.reshape(d, B, n)

        def by_agent(x):  # (D, B' n) -> (M, D), for the record
            return np.broadcast_to(x, (d, B, n)).reshape(d, M).T

        hp, hv, ha = self.formation(0, min(K, steps) + 1)
        W3[:tm + 1, 0], W3[:tm + 1, 1] = p3 - hp[0], v3 - hv[0]  # eps(0), and eps(k < 0) = eps(0)
        if not bitwise:
            S[:tm + 1] = k21 * W[0, 0] + k22 * W[0, 1]
        u, tmp = np.empty((d, M)), np.empty((d, M))
        e: _Edges | None = None
        G = diff = g = g2 = None
        for k in range(steps):
            j = k - c0
            if j == K:  # end of a chunk: its Df, then the history's last tau_max + 1 slots to the front, next h
                errors(W[tm:tm + K], Df[c0:k], Df_rel[c0:k])
                W[:tm + 1] = W[K:K + tm + 1]
                if not bitwise:
                    S[:tm + 1] = S[K:K + tm + 1]
                c0, j = k, 0
                hp, hv, ha = self.formation(k, min(k + K, steps) + 1)
            if progress is not None and k and k % CHUNK == 0:
                progress(k)
            s = tm + j
            ep, ev = W[s]  # eps_i(k): position and velocity channels, (D, M) each
            if record:
                P[k], V[k], HP[k], HV[k] = p.T, v.T, by_agent(hp[j]), by_agent(hv[j])
            if self.switch[k]:
                e = self.edges(k)
                E = e.size
                if bitwise:
                    G, diff, g, g2 = np.empty((2, 2, d, E)), np.empty((2, d, E)), np.empty((d, E)), np.empty((d, E))
                else:
                    g = np.empty((d, E))
            # (5) u_i = K1 eps_i(k) + h_ia(k) + K2 sum_j a_ij (eps_j(k - tau_ij) - eps_i(k))
            np.multiply(k11, ep, out=u)
            np.multiply(k12, ev, out=tmp)
            np.add(u, tmp, out=u)
            np.add(u.reshape(d, B, n), ha[j], out=u.reshape(d, B, n))
            if e.size and bitwise:  # protocol_input's operations in protocol_input's order
                np.take(Wflat[(s - tm) * 2 * d * M:(s + 1) * 2 * d * M], e.idx, out=G, mode="clip")
                np.subtract(G[0], G[1], out=diff)  # eps_j(k - tau_ij) - eps_i(k), channels p and v
                np.multiply(e.k21, diff[0], out=g)
                np.multiply(e.k22, diff[1], out=g2)
                np.add(g, g2, out=g)
                np.multiply(e.a, g, out=g)
                np.add(u, np.bincount(e.bins, weights=g.reshape(-1), minlength=d * M).reshape(d, M), out=u)
            elif e.size:  # (5'): sum_j a_ij s_j(k - tau_ij) - d_i s_i(k)
                window = Sflat[(s - tm) * d * M:(s + 1) * d * M]
                if e.A is not None:
                    np.add(u, (e.A @ window).reshape(d, M), out=u)
                else:
                    np.take(window, e.idx, out=g, mode="clip")
                    if e.a is not None:
                        np.multiply(e.a, g, out=g)
                    nb = np.bincount(e.bins, weights=g.reshape(-1), minlength=d * M).reshape(d, M)
                    np.multiply(e.deg, S[s], out=tmp)
                    np.subtract(nb, tmp, out=nb)
                    np.add(u, nb, out=u)
            if limits is not None:
                u = _clamp_norm(u, limits[1], axis=0)
            if record:
                U[k] = u.T
            # (1) p(k+1) = p(k) + T v(k), v(k+1) = v(k) + T u(k)
            np.multiply(T, v, out=tmp)
            np.add(p, tmp, out=p)
            np.multiply(T, u, out=tmp)
            np.add(v, tmp, out=v)
            np.subtract(p3, hp[j + 1], out=W3[s + 1, 0])  # eps(k+1)
            np.subtract(v3, hv[j + 1], out=W3[s + 1, 1])
            if not bitwise:  # s(k+1)
                np.multiply(k21, W[s + 1, 0], out=S[s + 1])
                np.multiply(k22, W[s + 1, 1], out=tmp)
                np.add(S[s + 1], tmp, out=S[s + 1])
        j = steps - c0
        errors(W[tm:tm + j + 1], Df[c0:], Df_rel[c0:])
        if record:
            P[steps], V[steps], HP[steps], HV[steps] = p.T, v.T, by_agent(hp[j]), by_agent(hv[j])
        if progress is not None:
            progress(steps)

        out = []
        for b, sc in enumerate(self.scenarios):
            part = slice(b * n, (b + 1) * n)
            trajectories = [None if X is None else X[:, part] for X in (P, V, U, HP, HV)]
            out.append(SimResult(sc, "ideal", steps, *trajectories, Df[:, b].copy(), Df_rel[:, b].copy(),
                                 self.graph_of_k[b].copy(), list(self.dropped[b])))
        return out


def _edge_sets(sc: Scenario) -> tuple[list[EdgeSet], list[tuple[int, int, int]]]:
    """EdgeSet.from_adjacency(A, tau, tau_max) of each topology of the schedule (the same arrays), and the
    links they leave out because tau_ij > tau_max (Remark 4), 1-based (i, j, tau_ij) and sorted: from one
    scan of each adjacency."""
    tau = np.asarray(sc.tau, dtype=np.int64)
    sets, dropped = [], set()
    for g in sc.schedule.graphs:
        A = np.asarray(g.A, dtype=float)
        ii, jj = np.nonzero(A != 0)  # np.nonzero(A)'s indices, faster on a large float matrix
        t = tau[ii, jj]
        keep = t <= sc.tau_max
        sets.append(EdgeSet(ii[keep].astype(np.int64), jj[keep].astype(np.int64), A[ii[keep], jj[keep]], t[keep]))
        dropped |= {(int(i) + 1, int(j) + 1, int(x)) for i, j, x in zip(ii[~keep], jj[~keep], t[~keep])}
    return sets, sorted(dropped)


class _Errors:
    """:func:`_errors` of up to ``rows`` samples of B scenarios at once, from window slots (R, 2, D, B n),
    into buffers allocated once.

    bitwise=True: the same sums over the same elements in the same order as _errors on each scenario's
    (n, 2, D) eps, so the same bits (the sum of squares pairwise over the agent-major block, the mean
    agent by agent); bitwise=False: the sums taken along the agents in the window's own axis-major
    layout (no transposition), equal up to rounding."""

    def __init__(self, rows: int, B: int, n: int, d: int, *, bitwise: bool):
        self.B, self.n, self.c, self.bitwise = B, n, 2 * d, bitwise
        shape = (rows, B, n, 2 * d) if bitwise else (rows, 2 * d, B, n)
        self.eps = np.empty(shape) if bitwise else None  # agent-major, as ErrorHistory keeps eps
        self.sq = np.empty(shape)
        self.by_agent = np.empty((n, rows, B, 2 * d)) if bitwise else None
        self.ones = np.ones(n)

    def __call__(self, W: np.ndarray, df: np.ndarray, df_rel: np.ndarray) -> None:
        R, B, n, c = W.shape[0], self.B, self.n, self.c
        if not self.bitwise:  # sums over the agents as products with ones (BLAS), whatever n
            eps, sq, ones = W.reshape(R, c, B, n), self.sq[:R], self.ones
            np.multiply(eps, eps, out=sq)
            df[...] = np.sqrt(sq.sum(axis=1).reshape(-1, n) @ ones).reshape(R, B)  # Df (20)
            mean = (eps.reshape(-1, n) @ ones).reshape(R, c, B, 1) / n
            np.subtract(eps, mean, out=sq)
            np.multiply(sq, sq, out=sq)
            df_rel[...] = np.sqrt(sq.sum(axis=1).reshape(-1, n) @ ones).reshape(R, B)
            return
        eps, sq, by_agent = self.eps[:R], self.sq[:R], self.by_agent[:, :R]
        np.copyto(eps, W.reshape(R, c, B, n).transpose(0, 2, 3, 1))
        np.multiply(eps, eps, out=sq)
        np.sqrt(np.sum(sq.reshape(R, B, -1), axis=2), out=df)  # Df (20)
        np.copyto(by_agent, eps.transpose(2, 0, 1, 3))
        mean = by_agent.reshape(n, -1).sum(axis=0).reshape(R, B, 1, c) / n  # row by row: eps.mean(axis=0)'s order
        np.subtract(eps, mean, out=sq)
        np.multiply(sq, sq, out=sq)
        np.sqrt(np.sum(sq.reshape(R, B, -1), axis=2), out=df_rel)


def _rigid_positions(f: RigidFormation, t: np.ndarray, out: np.ndarray, tmp: np.ndarray) -> None:
    """RigidFormation.positions(t), bit for bit, into out (R, D, N) (axis-major), tmp (R, N) scratch.

    R_z(theta) o_i + c as two products per axis, the same products summed in the same pairs as the
    einsum of RigidFormation.positions (whose terms with the rotation's zero entries add nothing),
    several times faster on a thousand agents and without temporaries."""
    o = f.offsets.T
    theta = f.rotation_rate * t + f.phase
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    np.multiply(c, o[0], out=out[:, 0])
    np.multiply(-s, o[1], out=tmp)
    np.add(out[:, 0], tmp, out=out[:, 0])
    np.multiply(s, o[0], out=out[:, 1])
    np.multiply(c, o[1], out=tmp)
    np.add(out[:, 1], tmp, out=out[:, 1])
    if o.shape[0] == 3:
        out[:, 2] = o[2]
    np.add(out, f.center[:, None], out=out)


class _RigidFast(RigidFormation):
    """A RigidFormation whose positions are :func:`_rigid_positions` (the same bits): for the rigid shapes
    inside a FormationSequence, which ``sample`` evaluates through their ``positions``."""

    def positions(self, t):
        t = np.atleast_1d(np.asarray(t, dtype=float))
        out = np.empty((t.size, self.dim, self.n))
        _rigid_positions(self, t, out, np.empty((t.size, self.n)))
        return out.transpose(0, 2, 1)


class _Sampler:
    """h_ip(k), h_iv(k) and h_ia(k) (6) of one formation for chunks of samples k, axis-major (D, N) per
    sample: ``companion.core.formation.sample``'s arithmetic, operation for operation. A rigid shape is
    evaluated in place (:func:`_rigid_positions`) into buffers allocated once; other formations go
    through ``sample`` itself (their rigid shapes through :class:`_RigidFast`)."""

    def __init__(self, formation: Formation, exact: bool, T: float, rows: int):
        self.exact, self.T = exact, T
        self.rigid = type(formation) is RigidFormation
        self.f = formation if self.rigid else _fast(formation)
        d, n = formation.dim, formation.n
        self.out = np.empty((3, rows, d, n))
        self.p1, self.p2, self.tmp = np.empty((rows, d, n)), np.empty((rows, d, n)), np.empty((rows, n))

    def _velocities(self, t: np.ndarray, out: np.ndarray) -> None:
        """RigidFormation.velocities(t) (the literal sampling) into out (R, D, N)."""
        f, rel = self.f, self.p2[:t.size]
        _rigid_positions(f, t, rel, self.tmp[:t.size])
        np.subtract(rel, f.center[:, None], out=rel)
        np.multiply(-f.rotation_rate, rel[:, 1], out=out[:, 0])
        np.multiply(f.rotation_rate, rel[:, 0], out=out[:, 1])
        if out.shape[1] == 3:
            out[:, 2] = 0.0

    def sample_into(self, ks: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """[h_ip, h_iv, h_ia] at samples ks into out (3, len(ks), D, N) (default: an internal buffer)."""
        R, T = ks.size, self.T
        out = self.out[:, :R] if out is None else out
        hp, hv, ha = out
        if not self.rigid:
            s = sample(self.f, ks, T, exact=self.exact)
            for o, h in zip(out, (s.hp, s.hv, s.ha)):
                np.copyto(o, h.transpose(0, 2, 1))
            return out
        t, p1, p2, tmp = ks * T, self.p1[:R], self.p2[:R], self.tmp[:R]
        _rigid_positions(self.f, t, hp, tmp)  # p0
        if self.exact:
            _rigid_positions(self.f, t + T, p1, tmp)
            _rigid_positions(self.f, t + 2 * T, p2, tmp)
            np.subtract(p1, hp, out=hv)  # hv0 = (p1 - p0) / T
            np.divide(hv, T, out=hv)
            np.subtract(p2, p1, out=p1)  # hv1 = (p2 - p1) / T
            np.divide(p1, T, out=p1)
        else:
            self._velocities(t, hv)
            self._velocities(t + T, p1)
        np.subtract(p1, hv, out=ha)  # h_ia = (hv1 - hv0) / T, eq. (6)
        np.divide(ha, T, out=ha)
        return out


def _formation_key(f: Formation, exact: bool) -> object:
    """Equal keys for formations that sample to the same h (rigid ones by value, others by identity)."""
    if type(f) is RigidFormation:
        return ("rigid", f.offsets.shape, f.offsets.tobytes(), float(f.rotation_rate), float(f.phase),
                f.center.tobytes(), exact)
    return (id(f), exact)


def _fast(f: Formation) -> Formation:
    """The formation with its rigid shapes (also inside a sequence) evaluated by :class:`_RigidFast`."""
    if type(f) is RigidFormation:
        return _RigidFast(f.offsets, f.rotation_rate, f.phase, f.center)
    if type(f) is FormationSequence:
        return FormationSequence(tuple(_fast(s) for s in f.shapes), f.start_times, f.transition)
    return f


# --------------------------------------------------------------------------
# Realistic plant: the step-by-step loop
# --------------------------------------------------------------------------


def _simulate_realistic(sc: Scenario, steps: int, *, params: MultirotorParams | None, seed: int, record: bool,
                        progress: Callable[[int], None] | None, limits: tuple[float, float] | None,
                        control: str, tracking: Tracking | None) -> SimResult:
    """simulate() on the realistic plant: protocol (5) by protocol_input on the measured errors, the
    vehicle model between u and the state."""
    tr = tracking or Tracking()
    n, d, T = sc.n, sc.dim, sc.T
    edge_sets, dropped = _edge_sets(sc)
    graph_of_k = sc.schedule.graph_index(np.arange(steps))
    rng = np.random.default_rng(seed)
    formation = _fast(sc.formation)

    vehicle = Multirotor(params or MultirotorParams(), T=T, n_agents=n, dim=d)
    vehicle.reset(sc.p0, sc.v0)
    p, v = vehicle.p.copy(), vehicle.v.copy()

    P, V, U, HP, HV = _trajectories(steps, n, d, record)
    Df = np.empty(steps + 1)
    Df_rel = np.empty(steps + 1)

    use_ref = control == "reference"

    def chunk(c0):
        """h at samples c0.., and what the published errors are taken against: h_p, h_v, or in reference
        mode where each vehicle is meant to be (R4)."""
        ks = np.arange(c0, min(c0 + CHUNK, steps) + 2)
        hs = sample(formation, ks, T, exact=sc.exact)
        return hs, (tracked_point(formation, ks, T, tr.shift) if use_ref else (hs.hp, hs.hv))

    hs, ht = chunk(0)
    c0 = 0
    meas_p, meas_v = vehicle.measure(rng)
    eps = np.stack([meas_p - ht[0][0], meas_v - ht[1][0]], axis=1)
    hist = ErrorHistory(eps, sc.tau_max)
    if use_ref:
        r_p, r_v = meas_p.copy(), meas_v.copy()
        integral = np.zeros_like(r_p)
        ha_prev = hs.ha[0]  # h_ia(k - 1) for formation_jerk; none before k = 0
    for k in range(steps):
        if k - c0 >= CHUNK:
            c0 = k
            hs, ht = chunk(c0)
            if progress:
                progress(k)
        j = k - c0
        Df[k], Df_rel[k] = _errors(np.stack([p - hs.hp[j], v - hs.hv[j]], axis=1))
        if record:
            P[k], V[k], HP[k], HV[k] = p, v, hs.hp[j], hs.hv[j]
        e = edge_sets[graph_of_k[k]]
        if use_ref:
            r_p, r_v, _ = anchor(r_p, r_v, meas_p, meas_v, tr.anchor)
            own = np.stack([r_p - hs.hp[j], r_v - hs.hv[j]], axis=1)
        else:
            own = hist.current
        # (R5) consensus "measured": the sum compares with the own published error, as the neighbours' are
        u = protocol_input(own, hs.ha[j], hist.delayed(e), e.edge_i, e.a, sc.gains,
                           hist.current if use_ref and tr.consensus == "measured" else None)
        if limits is not None:
            u = _clamp_norm(u, limits[1])
        if record:
            U[k] = u
        if use_ref:
            jerk = formation_jerk(ha_prev, hs.ha[j], hs.ha[j + 1], T, tr.shift)
            v_sp, u_ff, integral = tracking_setpoint(r_p, r_v, u, jerk, meas_p, integral, T, tr, meas_v)
            r_p, r_v = reference_step(r_p, r_v, u, T)
            ha_prev = hs.ha[j]
        else:
            v_sp, u_ff = meas_v + T * u, u  # velocity the double integrator would reach at k+1
        if limits is not None:
            v_sp = _clamp_norm(v_sp, limits[0])
        vehicle.step(v_sp, u_ff)
        p, v = vehicle.p.copy(), vehicle.v.copy()
        meas_p, meas_v = vehicle.measure(rng)
        hist.push(np.stack([meas_p - ht[0][j + 1], meas_v - ht[1][j + 1]], axis=1))
    j = steps - c0
    Df[steps], Df_rel[steps] = _errors(np.stack([p - hs.hp[j], v - hs.hv[j]], axis=1))
    if record:
        P[steps], V[steps], HP[steps], HV[steps] = p, v, hs.hp[j], hs.hv[j]
    if progress:
        progress(steps)
    return SimResult(sc, "realistic", steps, P, V, U, HP, HV, Df, Df_rel, graph_of_k, dropped)


def _trajectories(steps: int, m: int, d: int, record: bool):
    """Empty P, V, U, HP, HV for ``m`` agents (None each when not recording): SimResult's arrays."""
    if not record:
        return None, None, None, None, None
    shape = (steps + 1, m, d)
    return np.empty(shape), np.empty(shape), np.empty((steps, m, d)), np.empty(shape), np.empty(shape)


def _errors(eps: np.ndarray) -> tuple[float, float]:
    """Df (20) and the error about the common reference, ||eps - mean_i eps_i||_2:
    the part Definition 2 asks to vanish when h_R(k) is not zero (k11 = 0)."""
    rel = eps - eps.mean(axis=0)
    return float(np.sqrt(np.sum(eps * eps))), float(np.sqrt(np.sum(rel * rel)))


def _clamp_norm(x: np.ndarray, limit: float, axis: int = -1) -> np.ndarray:
    """Scale each agent's vector (along ``axis``) down to at most ``limit`` in norm."""
    norm = np.linalg.norm(x, axis=axis, keepdims=True)
    return x * np.minimum(1.0, limit / np.maximum(norm, 1e-300))
