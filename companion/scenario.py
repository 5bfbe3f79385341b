"""Turn a validated SwarmConfig into the core's objects: gains, formation,
schedule, the tau_ij table and initial states. Pure construction, no IO."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import config as C
from .core import formation as F
from .core.protocol import Gains
from .core.topology import Graph, Schedule, adjacency_from_edges


@dataclass(frozen=True)
class Scenario:
    name: str
    T: float
    n: int
    dim: int
    gains: Gains
    formation: F.Formation
    exact: bool
    schedule: Schedule
    tau: np.ndarray  # (N, N) tau_ij in samples; what i receives from j
    tau_max: int
    p0: np.ndarray  # (N, D)
    v0: np.ndarray  # (N, D)


def build_formation(f, n: int, dim: int) -> F.Formation:
    if isinstance(f, C.SequenceFormation):
        shapes = tuple(build_formation(s.shape, n, dim) for s in f.steps)
        return F.FormationSequence(shapes, tuple(float(s.start) for s in f.steps), f.transition)
    if isinstance(f, C.CircleFormation):
        return F.circle(n, f.radius, f.omega, phases=f.phases, dim=dim, center=f.center)
    if isinstance(f, C.PolygonFormation):
        return F.polygon(n, f.radius, rotation_rate=f.rotation_rate, phase=f.phase, dim=dim, center=f.center)
    if isinstance(f, C.LineFormation):
        return F.line(n, f.spacing, heading_deg=f.heading_deg, dim=dim, rotation_rate=f.rotation_rate)
    if isinstance(f, C.WedgeFormation):
        return F.wedge(n, f.spacing, angle_deg=f.angle_deg, heading_deg=f.heading_deg, dim=dim,
                       rotation_rate=f.rotation_rate)
    if isinstance(f, C.OffsetsFormation):
        return F.RigidFormation(np.array(f.offsets, dtype=float), rotation_rate=f.rotation_rate)
    raise TypeError(f"unknown formation {type(f).__name__}")  # pragma: no cover


def build_graph(name: str, g: C.GraphConfig, n: int) -> Graph:
    if g.edges is not None:
        edges = [(int(e[0]) - 1, int(e[1]) - 1, *(e[2:] or [1.0])) for e in g.edges]
        return Graph(name, adjacency_from_edges(n, edges, undirected=g.undirected))
    i = np.arange(n)
    A = np.zeros((n, n))
    if g.kind == "directed_ring":
        A[i, (i - 1) % n] = 1  # agent i hears agent i-1
    elif g.kind == "undirected_ring":
        A[i, (i - 1) % n] = A[i, (i + 1) % n] = 1
    elif g.kind == "path":
        A[i[1:], i[:-1]] = A[i[:-1], i[1:]] = 1
    elif g.kind == "star":
        r = g.root - 1
        A[:, r] = 1
    elif g.kind == "complete":
        A[:] = 1
    np.fill_diagonal(A, 0)
    return Graph(name, A * g.weight)


def build_schedule(cfg: C.SwarmConfig) -> Schedule:
    topo = cfg.topology
    names = list(topo.graphs)
    graphs = tuple(build_graph(name, topo.graphs[name], cfg.n) for name in names)
    if topo.graph is not None:
        return Schedule(graphs, ((names.index(topo.graph), 1),), repeat=True)
    segs = tuple((names.index(s.graph), C.samples(s.duration, cfg.T)) for s in topo.schedule)
    return Schedule(graphs, segs, repeat=topo.repeat)


def build_tau(cfg: C.SwarmConfig) -> np.ndarray:
    """The tau_ij table in samples (simulation); listed entries win."""
    n, dl = cfg.n, cfg.delays
    if dl.random is not None:
        rng = np.random.default_rng(dl.random.seed)
        tau = rng.integers(dl.random.low, dl.random.high + 1, size=(n, n))
    else:
        tau = np.full((n, n), dl.default_tau, dtype=np.int64)
    for i, j, t in dl.tau:
        tau[i - 1, j - 1] = t
        if dl.symmetric:
            tau[j - 1, i - 1] = t
    np.fill_diagonal(tau, 0)
    return tau.astype(np.int64)


def initial_states(cfg: C.SwarmConfig, formation: F.Formation, exact: bool) -> tuple[np.ndarray, np.ndarray]:
    """x_i(0) from the config; agents without one start on their formation point."""
    h0 = F.sample(formation, [0], cfg.T, exact=exact)
    p0, v0 = h0.hp[0].copy(), h0.hv[0].copy()
    for a in cfg.agents:
        if a.initial is not None:
            p0[a.id - 1] = a.initial.p
            v0[a.id - 1] = a.initial.v
    return p0, v0


def build(cfg: C.SwarmConfig) -> Scenario:
    formation = build_formation(cfg.formation, cfg.n, cfg.axes)
    exact = cfg.formation.sampling == "exact"
    p0, v0 = initial_states(cfg, formation, exact)
    g = cfg.gains
    return Scenario(
        name=cfg.swarm, T=cfg.T, n=cfg.n, dim=cfg.axes, gains=Gains(g.k11, g.k12, g.k21, g.k22),
        formation=formation, exact=exact, schedule=build_schedule(cfg), tau=build_tau(cfg),
        tau_max=cfg.delays.tau_max, p0=p0, v0=v0,
    )
