"""Gains for the loop with the vehicle inside, Algorithm 1 style: ``companion tune``.

Algorithm 1 (stability.algorithm1_gains) picks gains that satisfy Theorem 1
for the double integrator. On a vehicle with a lag that is not enough (the
paper's k11 = -5 is unstable on PX4's velocity loop). This search keeps the
spirit - start from the given gains, keep only those the check proves stable,
refine - but decides on the vehicle model (vehicle_loop):

1. candidates: the config's gains, Algorithm 1's, and ``samples`` random sets
   around the config's (each |k| times 4^U(-1, 1), signs kept: k11 <= 0,
   k12 < 0, k21 > 0, k22 > 0; a zero k11 is drawn around -k12^2 / 4);
2. each is checked on the linearised loop with the vehicle (spectral radius
   over one schedule period, every axis) and on a vehicle 1.5 times slower
   (attitude lag and velocity-loop time constant), for robustness to the
   fit; only candidates stable on both with margin 1 - rho (per step) >=
   ``min_margin`` stay;
3. the survivors run forward on the linear model with the formation's
   forcing from the configured initial states (vehicle_loop.predict), giving
   the predicted Df (max over the last ``tail`` seconds) and the peak
   acceleration and velocity, which must stay inside the vehicle's limits
   (the model is linear: beyond them the prediction is optimistic);
4. the best by the objective (least Df, or largest margin) seeds
   ``rounds`` refinement rounds of ``refine`` candidates each, drawn
   closer around the best five.

Pure: no IO, no clocks; seeded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..models.multirotor import MultirotorParams
from .formation import Formation
from .protocol import Gains
from .stability import algorithm1_gains
from .topology import Schedule
from .vehicle_loop import VehicleLoop, predict, vehicle_verdict


@dataclass
class Candidate:
    gains: Gains
    stable: bool
    rate_per_step: float
    robust: bool = False
    df: float = math.inf
    peak_acceleration: float = math.nan
    peak_velocity: float = math.nan
    within_limits: bool = False
    source: str = "random"

    @property
    def margin(self) -> float:
        return 1.0 - self.rate_per_step

    def as_dict(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k != "gains"}
        d["gains"] = dict(self.gains.__dict__)
        d["margin"] = self.margin
        return {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in d.items()}


@dataclass
class TuneResult:
    best: Candidate | None
    start: Candidate
    ranked: list[Candidate]   # the usable candidates, best first
    evaluated: int
    notes: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class Problem:
    """What the search needs: the swarm, its formation and the per-axis loops (nominal and slower vehicle)."""

    schedule: Schedule
    tau: np.ndarray
    tau_max: int
    T: float
    formation: Formation
    exact: bool
    p0: np.ndarray
    v0: np.ndarray
    steps: int
    loops: tuple[VehicleLoop, ...]         # one per spatial axis
    robust_loops: tuple[VehicleLoop, ...]  # the same on the slower vehicle (empty: no robustness check)
    acc_limit: float
    vel_limit: float
    tail: float = 10.0


def slower_vehicle(params: MultirotorParams, factor: float = 1.5) -> MultirotorParams:
    """The same vehicle ``factor`` times slower: attitude lag times factor, velocity P and I gains over it
    (PX4's velocity loop time constant (1 + D) / P grows by factor)."""
    return params.model_copy(update={"attitude_time_constant": params.attitude_time_constant * factor,
                                     "vel_p_acc": params.vel_p_acc / factor,
                                     "vel_i_acc": params.vel_i_acc / factor,
                                     "z_vel_p_acc": params.z_vel_p_acc / factor,
                                     "z_vel_i_acc": params.z_vel_i_acc / factor})


def _distinct(loops) -> list[VehicleLoop]:
    out: list[VehicleLoop] = []
    for lp in loops:
        if all(lp is not o for o in out):
            out.append(lp)
    return out


def rate(problem: Problem, gains: Gains, loops=None) -> float:
    """The worst per-step spectral radius over the axes' loops (one schedule period)."""
    loops = _distinct(problem.loops if loops is None else loops)
    return max(vehicle_verdict(problem.schedule, problem.tau, problem.tau_max, gains, problem.T, lp,
                               jsr_max_len=0, describe=False).rate_per_step for lp in loops)


def _perturb(base: Gains, rng: np.random.Generator, count: int, spread: float) -> list[Gains]:
    """``count`` gain sets around ``base``: each magnitude times spread^U(-1, 1), signs as Theorem 1 wants."""
    k11 = abs(base.k11) if base.k11 != 0 else max(base.k12 ** 2 / 4, 0.05)
    mags = np.array([k11, max(abs(base.k12), 0.05), max(abs(base.k21), 0.01), max(abs(base.k22), 0.01)])
    f = spread ** rng.uniform(-1.0, 1.0, size=(count, 4))
    m = mags * f
    return [Gains(-a, -b, c, d) for a, b, c, d in m]


def _evaluate(problem: Problem, gains: list[Gains], sources: list[str], min_margin: float) -> list[Candidate]:
    out = []
    for g, src in zip(gains, sources):
        r = rate(problem, g)
        c = Candidate(g, bool(r < 1.0), r, source=src)
        if c.stable and c.margin >= min_margin:
            c.robust = not problem.robust_loops or rate(problem, g, problem.robust_loops) < 1.0
        out.append(c)
    keep = [c for c in out if c.stable and c.margin >= min_margin and c.robust]
    if keep:
        pred = predict(list(problem.loops), problem.schedule, problem.tau, problem.tau_max, [c.gains for c in keep],
                       problem.formation, problem.exact, problem.p0, problem.v0, problem.steps)
        df = pred.df_tail(problem.tail)
        for i, c in enumerate(keep):
            c.df = float(df[i]) if np.isfinite(df[i]) else math.inf
            c.peak_acceleration = float(pred.peak_acceleration[i])
            c.peak_velocity = float(pred.peak_velocity[i])
            c.within_limits = bool(c.peak_acceleration <= problem.acc_limit and c.peak_velocity <= problem.vel_limit)
    return out


def _key(objective: str):
    if objective == "margin":
        return lambda c: (not c.within_limits, -c.margin, c.df)
    return lambda c: (not c.within_limits, c.df, -c.margin)


def tune(problem: Problem, start: Gains, *, d_max: float, samples: int = 300, rounds: int = 2, refine: int = 100,
         objective: str = "df", min_margin: float = 2e-4, seed: int = 0) -> TuneResult:
    """Search gains for ``problem`` (see the module docstring); deterministic for a seed."""
    if objective not in ("df", "margin"):
        raise ValueError(f"unknown objective {objective!r}: expected 'df' or 'margin'")
    rng = np.random.default_rng(seed)
    seeds = [start, algorithm1_gains(start, problem.T, d_max)]
    if start.k11 == 0:
        seeds.append(Gains(-(start.k12 ** 2) / 4 if start.k12 < 0 else -0.25, start.k12, start.k21, start.k22))
    gains = seeds + _perturb(start, rng, samples, 4.0)
    sources = ["config", "algorithm 1"] + ["anchored"] * (len(seeds) - 2) + ["random"] * samples
    evaluated = _evaluate(problem, gains, sources, min_margin)
    first = evaluated[0]
    key = _key(objective)
    spread = 2.0
    for r in range(rounds):
        usable = sorted((c for c in evaluated if math.isfinite(c.df)), key=key)
        if not usable:
            break
        top = usable[:5]
        per = max(refine // len(top), 1)
        more, src = [], []
        for c in top:
            more += _perturb(c.gains, rng, per, spread)
            src += [f"refined (round {r + 1})"] * per
        evaluated += _evaluate(problem, more, src, min_margin)
        spread = 1.0 + (spread - 1.0) / 2
    usable = sorted((c for c in evaluated if math.isfinite(c.df)), key=key)
    if usable:  # suggest round numbers (3 significant digits) when they are as good
        b = usable[0]
        g = Gains(*(float(f"{x:.3g}") for x in (b.gains.k11, b.gains.k12, b.gains.k21, b.gains.k22)))
        if g != b.gains:
            r = _evaluate(problem, [g], [b.source], min_margin)[0]
            evaluated.append(r)
            if math.isfinite(r.df) and r.within_limits >= b.within_limits and r.df <= b.df * 1.02:
                usable.insert(0, r)  # within 2 % of the unrounded set's Df, and no worse on the limits
    notes = []
    if usable and not usable[0].within_limits:
        notes.append("no stable candidate keeps the predicted peak acceleration and velocity inside the vehicle's "
                     f"limits ({problem.acc_limit:.2f} m/s^2, {problem.vel_limit:.2f} m/s): the formation (or the "
                     "way in from the initial states) asks for more than the vehicle can give, and the linear "
                     "prediction is optimistic")
    return TuneResult(usable[0] if usable else None, first, usable, len(evaluated), notes)
