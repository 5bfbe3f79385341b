"""Stability of the formation loop with the vehicle inside: protocol (5) on a PX4 multirotor.

The ideal check (stability.py) takes each agent as the double integrator (1).
A PX4 vehicle is not one: its velocity PID and attitude lag sit between u_i
and the achieved acceleration. This module builds the closed loop of the
swarm *including* the vehicle model, linearised (companion.models.multirotor
``linear_axis``: no limit active, so the axes decouple), per axis:

* vehicle i: x_i = [p, v, a, integrator, vdot, v_prev], over one period T
  (``substeps`` fine steps, setpoint held)  x_i(k+1) = A x_i(k) + B w_i(k),
  w_i = [v_sp, a_ff]; and the measurement y_i = [p_m, v_m], the state
  ``mocap_latency`` ago (interpolated between fine steps: the model keeps
  the fine-step states it needs, x_i(kT - m dt) for the offsets m of
  ``snapshots``);
* eps_i(k) = y_i(k) - h_i(k): what agent i publishes and its neighbours read
  tau_ij samples later (the delay buffer eps(k-1) .. eps(k - tau_max));
* the control law of ``control.mode`` exactly as sim_harness.sim runs it:

  direct:     u_i = (5) on own = eps_i(k);   v_sp = v_m + T u_i,  a_ff = u_i
  reference:  u_i = (5) on own = r_i(k) - h_i(k), neighbours' eps_j measured;
              (v_sp, a_ff, s_i) = core.reference.tracking_setpoint(r_i, u_i, j_i, p_m, s_i)   (R1)-(R2)
              (the same function the daemon and the simulator call, its integral bound lifted),
              r_i(k+1) = [p_r + T v_r, v_r + T u_i]                                         (1)

Stacked, the state X = [x_1..x_N (all snapshots), r_1, s_1 .. r_N, s_N,
eps(k-1) .. eps(k - tau_max)] obeys X(k+1) = Gamma_g X(k) + f(k) for the
topology g active at k, f(k) from the formation h (zero for the stability
question). Stability is the spectral radius of the product of Gamma over one
schedule period (< 1), on the quotient by the common-offset direction when
that is a fixed point of every Gamma (k11 = 0: the formation converges to
h_i plus a common offset, Theorem 2), as the ideal check does; for a
non-repeating schedule the last graph held for ever, and joint spectral
radius bounds of the dwell-time blocks for arbitrary switching.

Not linearised, so not decided here: the tilt limit (horizontal acceleration
<= g tan(MPC_TILTMAX_AIR)), MPC_XY_VEL_MAX, the thrust limits and their
anti-windup, the reference's anchor (R3) and the integral bound ``i_max``,
the vertical/horizontal thrust coupling of a 3-D vehicle, measurement noise.
``predict`` runs the same linear model forward with the formation's forcing
and reports the peak acceleration and velocity so a prediction beyond the
vehicle's limits can be flagged.

Pure functions over numpy arrays: no IO, no clocks.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from ..models.multirotor import AxisModel, MultirotorParams, linear_axis
from .formation import Formation, sample, tracked_point
from .protocol import Gains
from .reference import Tracking, formation_jerk, reference_step, tracking_setpoint
from .stability import _jsr_bounds, spectral_radius
from .topology import Schedule

MODES = ("direct", "reference")
NX = 6  # per-axis vehicle state, companion.models.multirotor.AXIS_STATE
DENSE_LIMIT = 1500  # lifted state size above which the verdict uses power iteration


# ------------------------------------------------------------------ topology


@dataclass(frozen=True)
class Coupling:
    """One topology as the loop uses it: Ups[m] (N, N) holds a_ij where tau_ij == m, deg the in-degrees.

    Edges with tau_ij > tau_max are dropped (Remark 4), as EdgeSet does.
    """

    ups: tuple[tuple[int, np.ndarray], ...]
    deg: np.ndarray

    @classmethod
    def of(cls, A: np.ndarray, tau: np.ndarray, tau_max: int) -> "Coupling":
        A = np.asarray(A, dtype=float)
        tau = np.asarray(tau, dtype=np.int64)
        A = np.where(tau <= tau_max, A, 0.0)
        ups = tuple((m, np.where(tau == m, A, 0.0)) for m in range(tau_max + 1) if np.any(A[tau == m]))
        return cls(ups, A.sum(axis=1))


# ---------------------------------------------------------------- the loop


def snapshot_offsets(axis: AxisModel) -> tuple[int, ...]:
    """Fine-step offsets m (x(kT - m dt)) the state must hold: 0, the measurement's taps, and the older
    states those need when the latency exceeds one period."""
    need = {0} | {i for i, w in axis.taps if w != 0.0}
    todo = sorted(need)
    while todo:
        m = todo.pop()
        if m > axis.substeps and m - axis.substeps not in need:
            need.add(m - axis.substeps)
            todo.append(m - axis.substeps)
    return tuple(sorted(need))


@dataclass(frozen=True)
class Forcing:
    """The formation's part of one step, per agent and column (N, B): h_p(k), h_v(k), h_a(k), the jerk at
    the middle of the hold (reference.formation_jerk), and tp, tv: what the published errors are taken
    against, the tracked point (formation.tracked_point, (R4)) in reference mode and h_p, h_v in direct."""

    hp: np.ndarray
    hv: np.ndarray
    ha: np.ndarray
    jerk: np.ndarray
    tp: np.ndarray
    tv: np.ndarray


class VehicleLoop:
    """The linear closed loop of N agents on one axis (see the module docstring).

    Columns of a state matrix X (size, B) are independent states: B = size and
    X = I gives Gamma; B = the spatial axes (times gain sets) runs the model
    forward.
    """

    def __init__(self, axis: AxisModel, n: int, tau_max: int, T: float, mode: str = "direct",
                 tracking: Tracking | None = None):
        if mode not in MODES:
            raise ValueError(f"unknown control mode {mode!r}: expected one of {MODES}")
        self.axis, self.n, self.tau_max, self.T, self.mode = axis, int(n), int(tau_max), float(T), mode
        self.tracking = tracking or Tracking()
        self._linear_tr = dataclasses.replace(self.tracking, i_max=math.inf)
        self.snaps = snapshot_offsets(axis)
        self._slot = {m: s for s, m in enumerate(self.snaps)}
        s = axis.substeps
        # the new snapshot m is computed from x(kT) over s - m fine steps, or shifted from the old m - s
        self._new = []
        for m in self.snaps:
            if m <= s:
                Fn, Gn = axis.advance(s - m)
                self._new.append(("adv", Fn, Gn))
            else:
                self._new.append(("old", self._slot[m - s], None))
        self.taps = [(self._slot[i], w) for i, w in axis.taps if w != 0.0]
        self.n_plant = n * len(self.snaps) * NX
        self.n_ref = 3 * n if mode == "reference" else 0
        self.n_buf = 2 * n * self.tau_max
        self.size = self.n_plant + self.n_ref + self.n_buf

    # -- layout ----------------------------------------------------------

    def _split(self, X: np.ndarray):
        B = X.shape[1]
        Z = X[:self.n_plant].reshape(self.n, len(self.snaps), NX, B)
        R = X[self.n_plant:self.n_plant + self.n_ref].reshape(self.n, 3 if self.n_ref else 0, B)
        buf = X[self.n_plant + self.n_ref:].reshape(self.tau_max, self.n, 2, B)
        return Z, R, buf

    def measure(self, Z: np.ndarray) -> np.ndarray:
        """y = [p_m, v_m] per agent (N, 2, B) from the snapshots."""
        return sum(w * Z[:, slot, :2] for slot, w in self.taps)

    def position_direction(self) -> np.ndarray:
        """The state of a common position offset (every p, p_r and buffered eps_p one, the rest zero),
        normalised: the direction k11 = 0 leaves fixed."""
        X = np.zeros((self.size, 1))
        Z, R, buf = self._split(X)
        Z[:, :, 0] = 1.0
        if self.n_ref:
            R[:, 0] = 1.0
        buf[:, :, 0] = 1.0
        v = X[:, 0]
        return v / np.linalg.norm(v)

    def initial_state(self, p0: np.ndarray, v0: np.ndarray, hp0: np.ndarray, hv0: np.ndarray) -> np.ndarray:
        """X(0) for columns of initial positions and velocities (N, B) as simulate() starts: the vehicle
        at rest-acceleration, its past equal to the start, r = the measurement, the buffer eps(0)."""
        p0, v0 = np.asarray(p0, dtype=float), np.asarray(v0, dtype=float)
        X = np.zeros((self.size, p0.shape[1]))
        Z, R, buf = self._split(X)
        Z[:, :, 0], Z[:, :, 1], Z[:, :, 5] = p0[:, None], v0[:, None], v0[:, None]
        if self.n_ref:
            R[:, 0], R[:, 1] = p0, v0
        buf[:, :, 0], buf[:, :, 1] = p0 - hp0, v0 - hv0
        return X

    def true_state(self, X: np.ndarray) -> np.ndarray:
        """[p, v, a] of the vehicles now, (N, 3, B)."""
        Z, _, _ = self._split(X)
        return Z[:, self._slot[0], :3]

    # -- one step --------------------------------------------------------

    def step(self, X: np.ndarray, cp: Coupling, k, f: Forcing | None = None) -> np.ndarray:
        """X(k+1) from X(k) under topology ``cp``; ``k`` = (k11, k12, k21, k22), each a scalar or (B,)."""
        k11, k12, k21, k22 = k
        T, tr = self.T, self.tracking
        Z, R, buf = self._split(X)
        y = self.measure(Z)
        eps = y.copy()
        if f is not None:
            eps[:, 0] -= f.tp
            eps[:, 1] -= f.tv
        if self.mode == "reference":
            own = R[:, :2].copy()
            if f is not None:
                own[:, 0] -= f.hp
                own[:, 1] -= f.hv
        else:
            own = eps
        measured = self.mode == "reference" and tr.consensus == "measured"  # (R5)
        coup = -cp.deg[:, None, None] * (eps if measured else own)
        for m, U in cp.ups:
            coup = coup + np.einsum("ij,jcb->icb", U, eps if m == 0 else buf[m - 1])
        u = k11 * own[:, 0] + k12 * own[:, 1] + k21 * coup[:, 0] + k22 * coup[:, 1]
        if f is not None:
            u = u + f.ha
        out = np.empty_like(X)
        Zn, Rn, bn = self._split(out)
        if self.mode == "reference":
            # the law itself (core.reference), with its integral bound lifted: linear in every argument
            jerk = np.zeros_like(u) if f is None else f.jerk
            v_sp, a_ff, integ = tracking_setpoint(R[:, 0], R[:, 1], u, jerk, y[:, 0], R[:, 2], T, self._linear_tr,
                                                  y[:, 1])
            if tr.ki <= 0:  # the simulator never updates the sum then: keep it at zero, not a free integrator
                integ = np.zeros_like(u)
            Rn[:, 0], Rn[:, 1] = reference_step(R[:, 0], R[:, 1], u, T)
            Rn[:, 2] = integ
        else:
            v_sp, a_ff = y[:, 1] + T * u, u
        W = np.stack([v_sp, a_ff], axis=1)  # (N, 2, B)
        x0 = Z[:, self._slot[0]]
        for s, (kind, a, b) in enumerate(self._new):
            if kind == "adv":
                Zn[:, s] = np.einsum("ab,nbc->nac", a, x0) + np.einsum("ab,nbc->nac", b, W)
            else:
                Zn[:, s] = Z[:, a]
        if self.tau_max:
            bn[0] = eps
            bn[1:] = buf[:-1]
        return out

    def transition(self, cp: Coupling, gains: Gains) -> np.ndarray:
        """Gamma of one topology: X(k+1) = Gamma X(k) with no formation forcing."""
        return self.step(np.eye(self.size), cp, (gains.k11, gains.k12, gains.k21, gains.k22))


def axis_loops(params: MultirotorParams, T: float, n: int, tau_max: int, dim: int, mode: str,
               tracking: Tracking | None) -> list[tuple[str, VehicleLoop]]:
    """The distinct per-axis loops: horizontal, and vertical too for a 3-D protocol."""
    loops = [("horizontal", VehicleLoop(linear_axis(params, T), n, tau_max, T, mode, tracking))]
    if dim == 3:
        loops.append(("vertical", VehicleLoop(linear_axis(params, T, vertical=True), n, tau_max, T, mode,
                                              tracking)))
    return loops


# ------------------------------------------------------------------ verdict


@dataclass
class ModeInfo:
    """The dominant mode: how much of its position amplitude is the agents' common motion, and its frequency."""

    common_fraction: float
    frequency_hz: float
    multiplicity: int = 1  # modes within 1e-4 of its rate per step (one per agent: a mode of each vehicle alone)

    def describe(self, gains: Gains) -> str:
        if self.multiplicity > 1:
            what = (f"one mode of each vehicle alike ({self.multiplicity} nearly equal eigenvalues, about one per "
                    "agent): the vehicle's own loop (e.g. PX4's velocity integrator), which the formation gains "
                    "barely move")
        elif self.common_fraction >= 0.5:
            what = (f"the agents moving together ({100 * self.common_fraction:.0f} % common motion): each agent's "
                    f"own-error loop K1 = [{gains.k11:g}, {gains.k12:g}] through the vehicle's lag")
        else:
            what = (f"the agents moving against each other ({100 * (1 - self.common_fraction):.0f} % relative "
                    f"motion): the neighbour coupling K2 = [{gains.k21:g}, {gains.k22:g}] through the delays and "
                    "the vehicle's lag")
        return what + (f", oscillating at {self.frequency_hz:.2f} Hz" if self.frequency_hz > 1e-3
                       else ", not oscillating")


@dataclass
class GraphRate:
    name: str
    rate_per_step: float
    frequency_hz: float


@dataclass
class VehicleVerdict:
    """The verdict of the loop with the vehicle, for one axis."""

    axis: str
    mode: str
    stable: bool
    period: int
    rho_period: float
    rate_per_step: float
    settling_time_s: float
    quotient: bool
    size: int
    dominant: ModeInfo | None
    graphs: list[GraphRate]
    jsr_lower: float = math.nan
    jsr_upper: float = math.nan
    dwell: int = 0
    jsr_products: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def margin(self) -> float:
        """1 - rho per step: > 0 stable (the error shrinks by that fraction per sample), < 0 unstable."""
        return 1.0 - self.rate_per_step

    def as_dict(self) -> dict:
        d = dict(self.__dict__)
        d["margin"] = self.margin
        d["dominant"] = None if self.dominant is None else dict(self.dominant.__dict__)
        d["graphs"] = [dict(g.__dict__) for g in self.graphs]
        return {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in d.items()}


def _quotient(mats, c: np.ndarray) -> np.ndarray | None:
    if all(np.allclose(M @ c, c, atol=1e-10) for M in mats):
        q, _ = np.linalg.qr(np.column_stack([c, np.eye(c.size)]))
        return q[:, 1:]
    return None


def _dominant(Mred: np.ndarray, period: int = 1):
    """(dominant eigenvalue, its eigenvector, how many modes share its rate per step to 1e-4; a complex pair
    counts once)."""
    w, V = np.linalg.eig(Mred)
    i = int(np.argmax(np.abs(w)))
    r = np.abs(w) ** (1 / period)
    close = (np.abs(r - r[i]) < 1e-4) & (w.imag >= -1e-12 * max(1.0, abs(w[i])))
    return w[i], V[:, i], int(close.sum())


def _mode_info(loop: VehicleLoop, gammas: list[np.ndarray], vec: np.ndarray) -> ModeInfo:
    """Common-motion fraction and mean frequency of the (complex) mode ``vec`` followed over ``gammas``:
    the phase advance of the largest agent's position, per second."""
    n = loop.n
    X = vec.reshape(-1, 1)
    p0 = loop.true_state(X)[:, 0, 0]  # (N,) complex positions
    amp = np.abs(p0) ** 2
    common = float(abs(p0.sum()) ** 2 / (n * amp.sum())) if amp.sum() > 0 else 0.0
    j = int(np.argmax(np.abs(p0)))
    phases = [np.angle(p0[j])]
    for G in gammas:
        X = G @ X
        X = X / max(float(np.linalg.norm(X)), 1e-300)
        phases.append(np.angle(loop.true_state(X)[j, 0, 0]))
    advance = abs(float(np.sum(np.angle(np.exp(1j * np.diff(phases))))))
    return ModeInfo(common, advance / (2 * math.pi * max(len(gammas), 1) * loop.T))


def vehicle_verdict(schedule: Schedule, tau: np.ndarray, tau_max: int, gains: Gains, T: float,
                    loop: VehicleLoop, axis: str = "horizontal", jsr_max_len: int = 4,
                    describe: bool = True) -> VehicleVerdict:
    """Spectral radius of the loop with the vehicle over one schedule period (and the JSR bounds)."""
    if loop.size > DENSE_LIMIT:
        return _power_verdict(schedule, tau, tau_max, gains, T, loop, axis)
    used = sorted({g for g, _ in schedule.segments})
    gam = {g: loop.transition(Coupling.of(schedule.graphs[g].A, tau, tau_max), gains) for g in used}
    c = loop.position_direction()
    basis = _quotient(list(gam.values()), c)

    def reduce(M):
        return M if basis is None else basis.T @ M @ basis

    notes = []
    if schedule.repeat:
        Phi = np.eye(loop.size)
        for g, length in schedule.segments:
            Phi = np.linalg.matrix_power(gam[g], length) @ Phi
        period = schedule.period
        seq = [gam[g] for g, length in schedule.segments for _ in range(length)]
    else:
        last = schedule.segments[-1][0]
        Phi, period, seq = gam[last], 1, [gam[last]]
        notes.append("non-repeating schedule: the verdict is for the last graph, held for ever")
    if basis is not None:
        notes.append("k11 = 0: eps converges to a common offset; rho is taken on the quotient by that direction")
    lam, v, mult = _dominant(reduce(Phi), period)
    rho = float(abs(lam))
    rate = rho ** (1 / period) if rho > 0 else 0.0
    settle = (math.log(1e-3) / math.log(rate)) * T if 0 < rate < 1 else math.inf
    dominant = None
    graphs = []
    if describe:
        full = v if basis is None else basis @ v
        dominant = _mode_info(loop, seq, full)
        dominant.multiplicity = mult
        if period == 1:
            dominant.frequency_hz = abs(float(np.angle(lam))) / (2 * math.pi * T)
        for g in used:
            lg, _, _ = _dominant(reduce(gam[g]))
            graphs.append(GraphRate(schedule.graphs[g].name, float(abs(lg)),
                                    abs(float(np.angle(lg))) / (2 * math.pi * T)))
    verdict = VehicleVerdict(axis, loop.mode, bool(rho < 1.0), period, rho, rate, settle, basis is not None,
                             loop.size, dominant, graphs, notes=notes)
    if jsr_max_len > 0:
        dwell = min(length for _, length in schedule.segments)
        if len(used) == 1:
            verdict.dwell, verdict.jsr_products = 1, 1
            verdict.jsr_lower = verdict.jsr_upper = spectral_radius(reduce(gam[used[0]]))
        else:
            blocks = [reduce(np.linalg.matrix_power(gam[g], dwell)) for g in used]
            lo, hi, count = _jsr_bounds(blocks, jsr_max_len, budget=400)
            verdict.dwell, verdict.jsr_products = dwell, count
            verdict.jsr_lower, verdict.jsr_upper = lo ** (1 / dwell), hi ** (1 / dwell)
    return verdict


def _power_verdict(schedule, tau, tau_max, gains, T, loop: VehicleLoop, axis: str, periods: int = 30,
                   seed: int = 0) -> VehicleVerdict:
    """rho over a period by iterating the loop from a random state (large swarms): no matrix formed."""
    rng = np.random.default_rng(seed)
    cps = [Coupling.of(g.A, tau, tau_max) for g in schedule.graphs]
    k = (gains.k11, gains.k12, gains.k21, gains.k22)
    c = loop.position_direction()
    quotient = gains.k11 == 0
    X = rng.normal(size=(loop.size, 1))
    period = schedule.period if schedule.repeat else 1
    logs, step = [], 0
    for _ in range(periods):
        if quotient:
            X -= c[:, None] * (c @ X)
        X /= np.linalg.norm(X)
        for _ in range(period):
            g = schedule.graph_index(step) if schedule.repeat else schedule.segments[-1][0]
            X = loop.step(X, cps[g], k)
            step += 1
        if quotient:
            X -= c[:, None] * (c @ X)
        logs.append(math.log(max(float(np.linalg.norm(X)), 1e-300)))
    rho = float(math.exp(np.mean(logs[len(logs) // 2:])))
    rate = rho ** (1 / period)
    settle = (math.log(1e-3) / math.log(rate)) * T if 0 < rate < 1 else math.inf
    return VehicleVerdict(axis, loop.mode, bool(rho < 1.0), period, rho, rate, settle, quotient, loop.size, None,
                          [], notes=[f"{loop.size} lifted states: rho estimated by power iteration over {periods} "
                                     "periods"])


# --------------------------------------------------------------- prediction


@dataclass
class Prediction:
    """The linear model run forward from the initial states with the formation's forcing."""

    t: np.ndarray
    Df: np.ndarray                 # (steps + 1, C): Df (20) of the true state, per gain set
    Df_rel: np.ndarray             # (steps + 1, C): the same about the agents' mean error (the common offset)
    peak_acceleration: np.ndarray  # (C,) m/s^2: the largest norm of an agent's acceleration (horizontal axes)
    peak_velocity: np.ndarray      # (C,) m/s: the same for the velocity

    def df_tail(self, seconds: float = 10.0) -> np.ndarray:
        """(C,) max Df over the last ``seconds`` (the issue's benchmark measure)."""
        keep = self.t >= self.t[-1] - seconds - 1e-9
        return self.Df[keep].max(axis=0)


def predict(loops, schedule: Schedule, tau: np.ndarray, tau_max: int, gains: list[Gains], formation: Formation,
            exact: bool, p0: np.ndarray, v0: np.ndarray, steps: int) -> Prediction:
    """Run X(k+1) = Gamma_g X(k) + f(k) for ``steps`` samples from p0, v0 (N, D), for C gain sets side by side.

    ``loops``: one VehicleLoop per spatial axis (or one for all). Linear: the limits are not applied, so a
    prediction whose peaks exceed the vehicle's limits is optimistic.
    """
    gl = list(gains)
    C = len(gl)
    p0, v0 = np.asarray(p0, dtype=float), np.asarray(v0, dtype=float)
    n, D = p0.shape
    per_axis = list(loops) if isinstance(loops, (list, tuple)) else [loops] * D
    if len(per_axis) != D:
        raise ValueError(f"need one loop per axis ({D}), got {len(per_axis)}")
    T = per_axis[0].T
    groups: dict[int, tuple[VehicleLoop, list[int]]] = {}
    for a, lp in enumerate(per_axis):
        groups.setdefault(id(lp), (lp, []))[1].append(a)
    hs = sample(formation, np.arange(steps + 2), T, exact=exact)
    tracked = {key: tracked_point(formation, np.arange(steps + 2), T, lp.tracking.shift)
               if lp.mode == "reference" else (hs.hp, hs.hv) for key, (lp, _) in groups.items()}
    cps = [Coupling.of(g.A, tau, tau_max) for g in schedule.graphs]
    gi = schedule.graph_index(np.arange(steps))
    gain_cols = {}
    state = {}
    for key, (lp, axes) in groups.items():
        m = len(axes)
        gain_cols[key] = tuple(np.repeat(np.array([getattr(g, name) for g in gl], dtype=float), m)
                               for name in ("k11", "k12", "k21", "k22"))
        tp, tv = tracked[key]
        state[key] = lp.initial_state(_cols(p0, axes, C), _cols(v0, axes, C), _cols(tp[0], axes, C),
                                      _cols(tv[0], axes, C))
    Df = np.empty((steps + 1, C))
    Df_rel = np.empty((steps + 1, C))
    peak_a = np.zeros(C)
    peak_v = np.zeros(C)
    horizontal = [a for a in range(D) if a < 2]

    def score(i):
        full = np.empty((n, 3, C, D))
        for key, (lp, axes) in groups.items():
            full[:, :, :, axes] = lp.true_state(state[key]).reshape(n, 3, C, len(axes))
        eps = np.stack([full[:, 0] - hs.hp[i][:, None, :], full[:, 1] - hs.hv[i][:, None, :]], axis=1)
        Df[i] = np.sqrt((eps ** 2).sum(axis=(0, 1, 3)))
        rel = eps - eps.mean(axis=0)
        Df_rel[i] = np.sqrt((rel ** 2).sum(axis=(0, 1, 3)))
        np.maximum(peak_a, np.sqrt((full[:, 2][..., horizontal] ** 2).sum(axis=2)).max(axis=0), out=peak_a)
        np.maximum(peak_v, np.sqrt((full[:, 1][..., horizontal] ** 2).sum(axis=2)).max(axis=0), out=peak_v)

    with np.errstate(over="ignore", invalid="ignore"):
        for i in range(steps):
            score(i)
            for key, (lp, axes) in groups.items():
                jerk = formation_jerk(hs.ha[max(i - 1, 0)], hs.ha[i], hs.ha[i + 1], T, lp.tracking.shift)
                tp, tv = tracked[key]
                f = Forcing(_cols(hs.hp[i], axes, C), _cols(hs.hv[i], axes, C), _cols(hs.ha[i], axes, C),
                            _cols(jerk, axes, C), _cols(tp[i], axes, C), _cols(tv[i], axes, C))
                state[key] = lp.step(state[key], cps[gi[i]], gain_cols[key], f)
        score(steps)
    return Prediction(np.arange(steps + 1) * T, Df, Df_rel, peak_a, peak_v)


def _cols(a: np.ndarray, axes: list[int], C: int) -> np.ndarray:
    """(N, D) -> (N, C * len(axes)): the chosen axes, repeated for every gain set (gain set major)."""
    return np.tile(np.asarray(a)[:, axes], (1, C))
