"""The formation controller: one agent's setpoint from its own state and its neighbours'.

It owns what a formation flight needs between ticks (the formation and its
epoch k0, the slot assignment sigma, the reference r_i of ``control.mode:
reference``, the hold point) and nothing else: no IO, no asyncio, no state
machine. The daemon asks it, each tick, for

* ``formation_setpoint(k, ...)``: protocol (5) at sample k (kappa = k - k0),
  eq. (5) with h_ia of eq. (6); in ``control.mode: direct`` eps_i comes from
  the measured state and the vehicle is sent v_i + T u_i with u_i as
  feed-forward; in ``reference`` from the internal double integrator r_i,
  which the vehicle tracks by (R1)-(R3) (companion.core.reference);
* ``hold_setpoint(...)``: a PI hold on the mocap position (HOVER, and before
  the epoch).

The neighbours' samples come from a ``NeighbourTable`` (x_j(k - tau_ij), with
``delays.inject`` on top of the link's own delay).
"""

from __future__ import annotations

import logging

import numpy as np

from .config import SwarmConfig
from .core.formation import Formation, FormationSequence, sample, started_formation, tracked_point
from .core.protocol import agent_input
from .core.reference import anchor, formation_jerk, reference_step, tracking_setpoint
from .neighbours import NeighbourTable
from .scenario import Scenario, build_formation

log = logging.getLogger("companion")

HEIGHT_P = 1.0  # height hold for axes = 2: v_z = HEIGHT_P (z_ref - z)
HOLD_I_MAX = 0.3  # m/s: the most the hover's integral term (and its velocity-bias correction) may add
H_BLOCK = 8  # samples of h(kappa) computed at once (controller.h)


class BadAssignment(ValueError):
    """A START's slot assignment does not fit the swarm."""


class FormationController:
    """Agent ``agent_id``'s protocol (5), tracking law and hold (docs/control.md)."""

    def __init__(self, cfg: SwarmConfig, sc: Scenario, agent_id: int, neighbours: NeighbourTable,
                 inject: dict[int, int] | None = None):
        self.cfg, self.sc, self.i = cfg, sc, agent_id - 1
        self.T, self.dim = cfg.T, cfg.axes
        self.neighbours, self.inject = neighbours, inject
        self.formation: Formation = sc.formation
        self.k0: int | None = None  # sample at which the formation starts (from START)
        # formation slot of each agent (0-based; START's assign=, else agent i takes slot i): h_i := h_sigma(i)
        self.sigma = np.arange(cfg.n)
        self.slot = self.i  # = sigma[i]: this agent's row of h
        self._next: tuple[np.ndarray, Formation] = (self.sigma, sc.formation)  # from the START being handled
        self.tracking = cfg.control.tracking()
        self.altitude = cfg.vehicle.takeoff_altitude
        self.ground_z = 0.0  # z measured on the ground at the take-off command
        self.hold_point: np.ndarray | None = None
        self.last_u = np.zeros(self.dim)
        self._hold_integral = np.zeros(3)
        self._hold_bias = np.zeros(3)
        self._ref: tuple[np.ndarray, np.ndarray] | None = None  # control.mode reference: r_i = (p_r, v_r)
        self._ref_integral = np.zeros(self.dim)
        self._h_cache: dict[int, tuple] = {}
        self._in_cache: dict[int, tuple[np.ndarray, dict[int, float]]] = {}  # id(A) -> (A, {j: a_ij})

    # ------------------------------------------------------------ formation
    def prepare_start(self, slots, hover_positions) -> None:
        """Check a START's slot assignment and way in (ValueError naming what is wrong); ``begin`` flies it."""
        n = self.cfg.n
        if slots is not None and len(slots) != n:
            raise BadAssignment(f"assigns {len(slots)} slots, the swarm has {n} agents")
        sigma = np.arange(n) if slots is None else np.array(slots) - 1
        if self.cfg.formation.entry > 0 and hover_positions is None:
            log.warning("START without hover positions (from=): formation.entry is %g s, but the formation "
                        "starts on the shape", self.cfg.formation.entry)
        # with formation.entry > 0 it begins where the agents hover and blends into the shape (eq. (10) holds)
        self._next = (sigma, started_formation(self.sc.formation, hover_positions, sigma, self.cfg.formation.entry))

    @property
    def next_slot(self) -> int:
        """This agent's slot (0-based) in the START last prepared."""
        return int(self._next[0][self.i])

    def begin(self, k0: int) -> None:
        """The prepared START is accepted: the formation's sample 0 is swarm sample k0."""
        self.k0 = k0
        self.sigma, self.formation = self._next
        self.slot = int(self.sigma[self.i])

    def set_formation(self, text: str, start: int) -> None:
        """Blend into the formation ``text`` (a formation section's YAML) from swarm sample ``start`` (C2
        transition). ValueError naming what is wrong; the running formation is untouched then."""
        import yaml
        from pydantic import TypeAdapter

        from .config import FormationConfig, formation_problems

        try:
            spec = TypeAdapter(FormationConfig).validate_python(yaml.safe_load(text))
        except Exception as exc:
            raise ValueError(str(exc).splitlines()[0]) from None
        problems = formation_problems(spec, self.cfg.n, self.dim)
        if problems:
            raise ValueError("; ".join(problems))
        new = build_formation(spec, self.cfg.n, self.dim)
        kappa = start - (self.k0 if self.k0 is not None else start)
        self.formation = FormationSequence((self.formation, new), (0.0, max(kappa, 1) * self.T), transition=2.0)

    def h(self, kappa: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """h(kappa) = (h_p, h_v, h_a) of every agent. Sampled H_BLOCK samples at a time (one vectorised call
        costs what one sample does; the next ticks need the next samples) and cached with the last few
        (the neighbours' samples repeat)."""
        return self._h_entry(kappa)[1]

    def tracked(self, kappa: int) -> tuple[np.ndarray, np.ndarray]:
        """What a neighbour's published state is compared with at kappa (cached with h): in control.mode
        reference where each agent's vehicle is meant to be, its formation position and tangent velocity
        at kappa T + shift (core.formation.tracked_point, (R4)); in direct mode h_p, h_v themselves."""
        return self._h_entry(kappa)[2]

    def _h_entry(self, kappa: int) -> tuple:
        kappa = max(kappa, 0)
        hit = self._h_cache.get(kappa)
        if hit is not None and hit[0] is self.formation:
            return hit
        ks = range(kappa, kappa + H_BLOCK)
        s = sample(self.formation, ks, self.T, exact=self.sc.exact)
        tp, tv = (tracked_point(self.formation, ks, self.T, self.tracking.shift)
                  if self.cfg.control.mode == "reference" else (s.hp, s.hv))
        keep = 2 * self.cfg.delays.tau_max + 8  # samples older than kappa that may still be asked for
        if len(self._h_cache) > keep + H_BLOCK:
            self._h_cache = {q: v for q, v in self._h_cache.items() if kappa - keep <= q < kappa}
        for i, q in enumerate(ks):
            self._h_cache[q] = (self.formation, (s.hp[i], s.hv[i], s.ha[i]), (tp[i], tv[i]))
        return self._h_cache[kappa]

    def schedule_in_neighbours(self) -> list[int]:
        """Every agent j with a_ij > 0 in any graph of the schedule: whom this agent ever listens to."""
        return sorted({int(j) + 1 for g in self.sc.schedule.graphs for j in np.nonzero(g.A[self.i])[0]})

    def schedule_out_neighbours(self) -> list[int]:
        """Every agent j with a_ji > 0 in any graph of the schedule: who ever listens to this agent."""
        return sorted({int(j) + 1 for g in self.sc.schedule.graphs for j in np.nonzero(g.A[:, self.i])[0]})

    def in_neighbours(self, kappa: int) -> dict[int, float]:
        """{j: a_ij} of G(kappa) (a fresh dict; worked out once per graph of the schedule)."""
        A = self.sc.schedule.adjacency_at(max(kappa, 0))
        row = self._in_cache.get(id(A))
        if row is None or row[0] is not A:
            row = (A, {int(j) + 1: float(A[self.i, j]) for j in np.nonzero(A[self.i])[0]})
            self._in_cache[id(A)] = row
        return dict(row[1])

    # ------------------------------------------------------------ setpoints
    def formation_setpoint(self, k: int, p3, v3, now: float, v_vehicle=None, v_measured: bool = True):
        """Protocol (5) for this agent at sample k: ((v_sp, a_ff), info for the record, the edges used).
        ``v_measured`` False: ``v3`` is a stand-in (no velocity fit yet), which kv must not damp on."""
        d = self.dim
        kappa = k - self.k0
        hp, hv, ha = self.h(kappa)
        reference = self.cfg.control.mode == "reference"
        if reference:
            if self._ref is None:
                self._ref = (p3[:d].copy(), v3[:d].copy())
                self._ref_integral = np.zeros(d)
            r_p, r_v, pulled = anchor(self._ref[0], self._ref[1], p3[:d], v3[:d], self.tracking.anchor)
            eps_i = np.array([r_p - hp[self.slot], r_v - hv[self.slot]])
        else:
            eps_i = np.array([p3[:d] - hp[self.slot], v3[:d] - hv[self.slot]])
        edges = self.neighbours.edges(k, self.in_neighbours(kappa), now)
        eps_n, a, nb_info = [], [], []
        for e in edges:
            info = {"id": e.j, "a": e.a, "tau": e.tau, "used": e.used, "why": e.why}
            if self.inject is not None:
                info["tau_injected"] = e.injected
            if e.sample is not None:
                info.update(k=e.sample.k, meas_time=e.sample.meas_time, delay_ms=e.sample.delay * 1e3,
                            p=e.sample.p, v=e.sample.v)
            if e.used:
                hpj, hvj = self.tracked(e.sample.k - self.k0)  # at the sender's own sample
                m = self.sigma[e.j - 1]  # the neighbour's slot
                eps_n.append(np.array([e.sample.p[:d] - hpj[m], e.sample.v[:d] - hvj[m]]))
                a.append(e.a)
            nb_info.append(info)
        eps_c = None
        if reference and self.tracking.consensus == "measured":  # (R5): the own vehicle against its tracked point
            tp, tv = self.tracked(kappa)
            eps_c = np.array([p3[:d] - tp[self.slot], (v3[:d] if v_measured else r_v) - tv[self.slot]])
        u = agent_input(eps_i, ha[self.slot], np.array(eps_n).reshape(len(eps_n), 2, d), np.array(a),
                        self.sc.gains, eps_c)
        self.last_u = u
        v_sp, a_sp = np.zeros(3), np.zeros(3)
        info = {"h": {"p": hp[self.slot], "v": hv[self.slot], "a": ha[self.slot]}, "slot": self.slot + 1,
                "eps": {"p": eps_i[0], "v": eps_i[1]},
                "u": u, "neighbours": nb_info, "Df_local": float(np.linalg.norm(eps_i)), "kappa": kappa}
        if reference:
            jerk = formation_jerk(self.h(kappa - 1)[2][self.slot], ha[self.slot], self.h(kappa + 1)[2][self.slot],
                                  self.T, self.tracking.shift)
            v_sp[:d], a_sp[:d], self._ref_integral = tracking_setpoint(
                r_p, r_v, u, jerk, p3[:d], self._ref_integral, self.T, self.tracking,
                v3[:d] if v_measured else None)
            v_sp += self._velocity_bias(v3, v_vehicle)
            info["ref"] = {"p": r_p, "v": r_v, "anchored": bool(np.any(pulled))}
            self._ref = reference_step(r_p, r_v, u, self.T)
        else:
            v_sp[:d] = v3[:d] + self.T * u
            a_sp[:d] = u
        if d == 2:
            v_sp[2] = HEIGHT_P * (self.ground_z + self.altitude - p3[2])
        self.hold_point = None  # a HOVER after the formation (CmdHold, PeerHold) holds where it left it
        return (v_sp, a_sp), info, edges

    def hold_setpoint(self, p3, latch: bool = True, v3=None, v_vehicle=None, climb: bool = False):
        """Hold the point where the autopilot took our setpoints (HOVER in OFFBOARD, or before the
        epoch). Until it does (``latch`` False: PX4 holds on its own, e.g. still settling after its
        take-off), the point follows the vehicle, so that OFFBOARD starts with a still setpoint
        instead of pulling the vehicle back to where streaming began. ``climb`` (the hover straight
        after the take-off, which PX4 ends up to NAV_MC_ALT_RAD = 0.8 m short of its height): the point
        is at least the take-off height, as PX4's own Hold's would be."""
        self._ref = None
        if self.hold_point is None or not latch:
            self.hold_point = np.array(p3, dtype=float)
            floor = self.ground_z + (self.altitude if climb else 0.2)
            self.hold_point[2] = max(self.hold_point[2], floor)
            self._hold_integral = np.zeros(3)
            self._hold_bias = np.zeros(3)
        err = self.hold_point - p3
        vc = self.cfg.vehicle
        if vc.hold_ki > 0:  # bounded, so that it cannot wind up to more than HOLD_I_MAX m/s
            self._hold_integral = np.clip(self._hold_integral + self.T * err, -HOLD_I_MAX / vc.hold_ki,
                                          HOLD_I_MAX / vc.hold_ki)
        v_sp = vc.hold_kp * err + vc.hold_ki * self._hold_integral
        if vc.hold_kv > 0 and v3 is not None and np.all(np.isfinite(v3)):
            v_sp = v_sp - vc.hold_kv * np.asarray(v3, dtype=float)
        # velocity only: a hold has no feed-forward
        return v_sp + self._velocity_bias(v3, v_vehicle), None

    def idle(self) -> None:
        """No setpoint this tick: the next hold latches afresh and the reference restarts from the vehicle."""
        self.hold_point = None
        self._ref = None

    def _velocity_bias(self, v3, v_vehicle) -> np.ndarray:
        """The autopilot tracks v_sp against its own velocity estimate; what that gets wrong for seconds at a
        time (SITL: 0.1 m/s) the mocap velocity shows: command v_sp in the autopilot's belief, low-passed
        (only with velocities from our own mocap estimator; zero otherwise)."""
        tau = self.cfg.vehicle.velocity_bias_tau
        if (tau > 0 and self.cfg.mocap.velocity_source == "estimator" and v3 is not None and v_vehicle is not None
                and np.all(np.isfinite(v_vehicle)) and np.all(np.isfinite(v3))):
            alpha = self.T / (tau + self.T)
            self._hold_bias = np.clip(self._hold_bias + alpha * ((v_vehicle - v3) - self._hold_bias),
                                      -HOLD_I_MAX, HOLD_I_MAX)
            return self._hold_bias
        return np.zeros(3)
