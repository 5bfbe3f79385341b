"""The in-process swarm simulator: all agents, one process, faster than real time.

Each sample k it evaluates protocol (5) for every agent with the same core
function the daemon uses, reading eps_j(k - tau_ij) from a history of the
formation errors, switches the topology by the schedule, and advances the
plant: the paper's double integrator (1) or the realistic multirotor
(PX4-like velocity loop + attitude lag, with mocap noise and latency).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from companion.core.formation import sample
from companion.core.protocol import EdgeSet, ErrorHistory, protocol_input
from companion.core.reference import Tracking, anchor, reference_step, tracking_setpoint
from companion.scenario import Scenario

from .plants import DoubleIntegrator, Multirotor, MultirotorParams

CHUNK = 256  # samples of h computed at once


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
    tr = tracking or Tracking()
    n, d, T = sc.n, sc.dim, sc.T
    edge_sets = [EdgeSet.from_adjacency(g.A, sc.tau, sc.tau_max) for g in sc.schedule.graphs]
    dropped = sorted({(int(i) + 1, int(j) + 1, int(sc.tau[i, j])) for g in sc.schedule.graphs
                      for i, j in zip(*np.nonzero(g.A)) if sc.tau[i, j] > sc.tau_max})
    graph_of_k = sc.schedule.graph_index(np.arange(steps))
    rng = np.random.default_rng(seed)

    if plant == "ideal":
        p, v = sc.p0.copy(), sc.v0.copy()
        vehicle, ideal = None, DoubleIntegrator(T)
    elif plant == "realistic":
        vehicle = Multirotor(params or MultirotorParams(), T=T, n_agents=n, dim=d)
        vehicle.reset(sc.p0, sc.v0)
        p, v = vehicle.p.copy(), vehicle.v.copy()
    else:
        raise ValueError(f"unknown plant {plant!r}: expected 'ideal' or 'realistic'")

    shape = (steps + 1, n, d)
    P = np.empty(shape) if record else None
    V = np.empty(shape) if record else None
    U = np.empty((steps, n, d)) if record else None
    HP = np.empty(shape) if record else None
    HV = np.empty(shape) if record else None
    Df = np.empty(steps + 1)
    Df_rel = np.empty(steps + 1)

    hs = sample(sc.formation, np.arange(0, min(CHUNK, steps) + 2), T, exact=sc.exact)
    c0 = 0
    meas_p, meas_v = (p, v) if vehicle is None else vehicle.measure(rng)
    eps = np.stack([meas_p - hs.hp[0], meas_v - hs.hv[0]], axis=1)
    hist = ErrorHistory(eps, sc.tau_max)
    use_ref = control == "reference" and vehicle is not None
    if use_ref:
        r_p, r_v = meas_p.copy(), meas_v.copy()
        integral = np.zeros_like(r_p)
    for k in range(steps):
        if k - c0 >= CHUNK:
            c0 = k
            hs = sample(sc.formation, np.arange(c0, min(c0 + CHUNK, steps) + 2), T, exact=sc.exact)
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
        u = protocol_input(own, hs.ha[j], hist.delayed(e), e.edge_i, e.a, sc.gains)
        if limits is not None:
            u = _clamp_norm(u, limits[1])
        if record:
            U[k] = u
        if vehicle is None:
            p, v = ideal.step(p, v, u)
            meas_p, meas_v = p, v
        else:
            if use_ref:
                v_sp, u_ff, integral = tracking_setpoint(r_p, r_v, u, (hs.ha[j + 1] - hs.ha[j]) / T, meas_p,
                                                         integral, T, tr)
                r_p, r_v = reference_step(r_p, r_v, u, T)
            else:
                v_sp, u_ff = meas_v + T * u, u  # velocity the double integrator would reach at k+1
            if limits is not None:
                v_sp = _clamp_norm(v_sp, limits[0])
            vehicle.step(v_sp, u_ff)
            p, v = vehicle.p.copy(), vehicle.v.copy()
            meas_p, meas_v = vehicle.measure(rng)
        hist.push(np.stack([meas_p - hs.hp[j + 1], meas_v - hs.hv[j + 1]], axis=1))
    j = steps - c0
    Df[steps], Df_rel[steps] = _errors(np.stack([p - hs.hp[j], v - hs.hv[j]], axis=1))
    if record:
        P[steps], V[steps], HP[steps], HV[steps] = p, v, hs.hp[j], hs.hv[j]
    if progress:
        progress(steps)
    return SimResult(sc, plant, steps, P, V, U, HP, HV, Df, Df_rel, graph_of_k, dropped)


def _errors(eps: np.ndarray) -> tuple[float, float]:
    """Df (20) and the error about the common reference, ||eps - mean_i eps_i||_2:
    the part Definition 2 asks to vanish when h_R(k) is not zero (k11 = 0)."""
    rel = eps - eps.mean(axis=0)
    return float(np.sqrt(np.sum(eps * eps))), float(np.sqrt(np.sum(rel * rel)))


def _clamp_norm(x: np.ndarray, limit: float) -> np.ndarray:
    """Scale each agent's vector down to at most ``limit`` in norm."""
    norm = np.linalg.norm(x, axis=-1, keepdims=True)
    return x * np.minimum(1.0, limit / np.maximum(norm, 1e-300))
