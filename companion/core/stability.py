"""Stability of the formation error dynamics: Theorem 1, Algorithm 1, and a
numerical verdict for the actual topologies, delays and schedule.

With eps = x - h and a feasible h (condition (10)), each axis obeys (12):

    eps(k+1) = Xi(k) eps(k) + sum_{m=0}^{tau_max} (Upsilon_m(k) (x) B K2) eps(k - m),
    Xi(k) = I_N (x) (A + B K1) - L_d(k) (x) B K2,

and with eta(k) = [eps(k); eps(k-1); ...; eps(k - tau_max)] the lifted system
eta(k+1) = Gamma(k) eta(k) of (14) (here in eps coordinates; the paper's
change of variables P does not alter eigenvalues).

Theorem 1 is only sufficient and needs k11 = 0, which the paper's own
Section 4 gains (k11 = -5) break; so besides the theorem this module computes

* the spectral radius of the transition over one schedule period,
  Phi = Gamma(period-1) ... Gamma(0); rho(Phi) < 1 means the formation error
  of the periodic switched delayed system goes to zero (for k11 = 0 on the
  quotient by the consensus direction, where eps converges to a common
  offset: Definition 2 and Theorem 2);
* bounds on the joint spectral radius of the dwell-time blocks
  {Gamma_g ^ dwell}: the rate under *arbitrary* switching among the graphs,
  each held at least as long as the schedule's shortest segment.

Pure functions over numpy arrays.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from .protocol import Gains, lost_edges
from .topology import Schedule, laplacian, min_spanning_window


# ---------------------------------------------------------------- Theorem 1


@dataclass(frozen=True)
class Condition:
    name: str
    ok: bool
    detail: str


def theorem1_conditions(gains: Gains, T: float, d_max: float) -> list[Condition]:
    """Each inequality of Theorem 1 (i), with its numbers (R_K = k22 / k21)."""
    k11, k12, k21, k22 = gains.k11, gains.k12, gains.k21, gains.k22
    conds = [
        Condition("k11 = 0", k11 == 0, f"k11 = {k11:g}"),
        Condition("k12 < 0", k12 < 0, f"k12 = {k12:g}"),
        Condition("k21 > 0", k21 > 0, f"k21 = {k21:g}"),
        Condition("k22 > 0", k22 > 0, f"k22 = {k22:g}"),
    ]
    if k21 > 0 and k22 > 0:
        R = k22 / k21
        lhs = 1 + T * k21 / k22 + k12 * T  # = 1 + (1 + k12 R_K) T / R_K, finite for any positive k21, k22
        rhs = d_max * k22 * T
        conds += [
            Condition("T < R_K", T < R, f"T = {T:g} s, R_K = k22/k21 = {R:g}"),
            Condition("1 + k12 R_K < 0", 1 + k12 * R < 0, f"1 + k12 R_K = {1 + k12 * R:g}"),
            Condition(
                "1 + (1 + k12 R_K) T / R_K > d_max k22 T",
                lhs > rhs,
                f"{lhs:g} > {rhs:g} (d_max = {d_max:g})",
            ),
        ]
    else:
        conds.append(Condition("R_K = k22/k21 defined and positive", False, "needs k21 > 0 and k22 > 0"))
    return conds


def theorem1_holds(gains: Gains, T: float, d_max: float) -> bool:
    return all(c.ok for c in theorem1_conditions(gains, T, d_max))


def algorithm1_gains(gains: Gains, T: float, d_max: float, margin: float = 0.5) -> Gains:
    """Algorithm 1 (Fig. 2): gains that satisfy Theorem 1 (i), kept as close
    to the given ones as the procedure allows.

    Step 4: k11 = 0. Step 5: k21, k22 > 0 with T < R_K (kept if valid, else
    k22 raised so that R_K = 10 T). Steps 6-8: k12 in the open interval
    (d_max k22 - 1/T - 1/R_K, -1/R_K), which the last inequality and
    1 + k12 R_K < 0 demand; when the interval is empty k21 and k22 are scaled
    down (keeping R_K) until it is not ("back to Step 5").
    """
    k21 = gains.k21 if gains.k21 > 0 else 0.2
    k22 = gains.k22 if gains.k22 > 0 else 2 * k21
    if not 1e-9 < k22 / k21 < 1e9:  # R_K degenerate: fall back to the paper's ratio R_K = 2
        k21 = k22 / 2
    if k22 / k21 <= T:
        k22 = 10 * T * k21
    R = k22 / k21
    for _ in range(60):
        hi = -1 / R
        lo = max(d_max, 0.0) * k22 - 1 / T - 1 / R
        if hi - lo > 1e-9:
            break
        k21, k22 = k21 / 2, k22 / 2
    else:  # pragma: no cover - the interval opens as k22 -> 0
        raise ValueError("Algorithm 1 found no gains")
    if lo < gains.k12 < hi:
        k12 = gains.k12
    else:
        width = hi - lo
        k12 = lo + width / 2 if width < 2 * margin else hi - max(margin, 0.25 * width)
    return Gains(0.0, k12, k21, k22)


# ---------------------------------------------------- the lifted system (14)


def axis_matrices(gains: Gains, T: float) -> tuple[np.ndarray, np.ndarray]:
    """A + B K1 and B K2 for one axis (eq. 2, 7)."""
    A = np.array([[1.0, T], [0.0, 1.0]])
    B = np.array([[0.0], [T]])
    return A + B @ gains.K1[None], B @ gains.K2[None]


def lifted_transition(Adj: np.ndarray, tau: np.ndarray, tau_max: int, gains: Gains, T: float) -> np.ndarray:
    """Gamma for one topology, in eps coordinates, one axis: (14).

    State eta = [eps(k), ..., eps(k - tau_max)], eps(k) = [eps_1p, eps_1v, ...,
    eps_Np, eps_Nv]; size 2 N (tau_max + 1). Edges with tau_ij > tau_max are
    dropped (Remark 4).
    """
    Adj = np.asarray(Adj, dtype=float)
    tau = np.asarray(tau, dtype=np.int64)
    n = Adj.shape[0]
    Acl, BK2 = axis_matrices(gains, T)
    Adj = np.where(tau <= tau_max, Adj, 0.0)
    Ld = np.diag(laplacian(Adj).diagonal())
    s = 2 * n
    size = s * (tau_max + 1)
    G = np.zeros((size, size))
    G[:s, :s] = np.kron(np.eye(n), Acl) - np.kron(Ld, BK2)
    for m in range(tau_max + 1):
        Ups = np.where(tau == m, Adj, 0.0)
        G[:s, m * s:(m + 1) * s] += np.kron(Ups, BK2)
    for m in range(tau_max):
        G[(m + 1) * s:(m + 2) * s, m * s:(m + 1) * s] = np.eye(s)
    return G


def consensus_direction(n: int, tau_max: int) -> np.ndarray:
    """eta for a common position offset with zero velocity: the direction
    that stays fixed when k11 = 0 (Theorem 2's formation reference h_R)."""
    e = np.zeros(2 * n)
    e[0::2] = 1.0
    v = np.tile(e, tau_max + 1)
    return v / np.linalg.norm(v)


def _quotient_basis(mats: list[np.ndarray], n: int, tau_max: int) -> np.ndarray | None:
    """Orthonormal basis of the complement of the consensus direction if that
    direction is a fixed point of every matrix, else None."""
    c = consensus_direction(n, tau_max)
    if all(np.allclose(M @ c, c, atol=1e-12) for M in mats):
        q, _ = np.linalg.qr(np.column_stack([c, np.eye(c.size)]))
        return q[:, 1:]
    return None


def jsr_verdict(lower: float, upper: float) -> str:
    """What joint-spectral-radius bounds per step say about arbitrary switching."""
    if upper < 1:
        return "stable under any such switching"
    if lower >= 1 - 1e-12:
        return "some switching sequence does not converge"
    return "inconclusive"


def spectral_radius(M: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(M)))) if M.size else 0.0


@dataclass
class NumericVerdict:
    stable: bool
    period: int
    rho_period: float
    rate_per_step: float
    settling_time_s: float
    quotient: bool
    jsr_lower: float
    jsr_upper: float
    dwell: int
    jsr_products: int
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def _jsr_bounds(blocks: list[np.ndarray], max_len: int, budget: int = 1500) -> tuple[float, float, int]:
    """Lower and upper bounds of the joint spectral radius of ``blocks``:
    max rho(P)^(1/l) over products, and min over l of max ||P||_2^(1/l)."""
    lower, upper = 0.0, math.inf
    count = 0
    for length in range(1, max_len + 1):
        if len(blocks) ** length > budget:
            break
        norm_max = 0.0
        for combo in itertools.product(range(len(blocks)), repeat=length):
            P = blocks[combo[0]]
            for g in combo[1:]:
                P = blocks[g] @ P
            count += 1
            lower = max(lower, spectral_radius(P) ** (1 / length))
            norm_max = max(norm_max, np.linalg.norm(P, 2) ** (1 / length))
        upper = min(upper, norm_max)
    return lower, upper, count


DENSE_LIMIT = 1500  # lifted state size above which the verdict uses power iteration


def _power_iteration_verdict(schedule: Schedule, tau: np.ndarray, tau_max: int, gains: Gains, T: float,
                             periods: int = 40, seed: int = 0) -> NumericVerdict:
    """rho(Phi) estimated by iterating the error dynamics (12) over whole
    schedule periods from a random start, without forming Gamma (for large N).

    The growth of ||eta|| per period converges to rho(Phi); for k11 = 0 the
    common-offset direction is projected out after every period (the quotient).
    """
    from .protocol import EdgeSet, ErrorHistory, protocol_input

    n = schedule.n
    rng = np.random.default_rng(seed)
    edge_sets = [EdgeSet.from_adjacency(g.A, tau, tau_max) for g in schedule.graphs]
    quotient = gains.k11 == 0
    hist = ErrorHistory(np.zeros((n, 2, 1)), tau_max)
    hist.buf[:] = rng.normal(size=hist.buf.shape)
    period = schedule.period if schedule.repeat else 1
    zero_a = np.zeros((n, 1))
    logs = []

    def project(buf):
        if quotient:
            buf[:, :, 0, :] -= buf[:, :, 0, :].mean()
        return buf

    project(hist.buf)
    norm0 = np.linalg.norm(hist.buf)
    hist.buf /= norm0
    k = 0
    for _ in range(periods):
        for _ in range(period):
            e = edge_sets[schedule.graph_index(k) if schedule.repeat else schedule.segments[-1][0]]
            eps = hist.current
            u = protocol_input(eps, zero_a, hist.delayed(e), e.edge_i, e.a, gains)
            hist.push(np.stack([eps[:, 0] + T * eps[:, 1], eps[:, 1] + T * u], axis=1))
            k += 1
        project(hist.buf)
        growth = np.linalg.norm(hist.buf)
        logs.append(np.log(max(growth, 1e-300)))
        hist.buf /= growth
    rho = float(np.exp(np.mean(logs[len(logs) // 2:])))
    rate = rho ** (1 / period)
    settle = (math.log(1e-3) / math.log(rate)) * T if 0 < rate < 1 else math.inf
    notes = [f"{2 * n * (tau_max + 1)} lifted states: rho estimated by power iteration over {periods} periods; "
             "arbitrary-switching bound not computed"]
    if quotient:
        notes.append("k11 = 0: eps converges to a common offset; rho is taken on the quotient by that direction")
    return NumericVerdict(stable=bool(rho < 1.0), period=period, rho_period=rho, rate_per_step=rate,
                          settling_time_s=settle, quotient=quotient, jsr_lower=math.nan, jsr_upper=math.nan,
                          dwell=min(length for _, length in schedule.segments), jsr_products=0, notes=notes)


def numeric_verdict(schedule: Schedule, tau: np.ndarray, tau_max: int, gains: Gains, T: float,
                    jsr_max_len: int = 6) -> NumericVerdict:
    """Spectral radius of Gamma over one schedule period, and JSR bounds under
    arbitrary switching with the schedule's shortest dwell time."""
    n = schedule.n
    if 2 * n * (tau_max + 1) > DENSE_LIMIT:
        return _power_iteration_verdict(schedule, tau, tau_max, gains, T)
    used = sorted({g for g, _ in schedule.segments})
    gam = {g: lifted_transition(schedule.graphs[g].A, tau, tau_max, gains, T) for g in used}
    basis = _quotient_basis(list(gam.values()), n, tau_max)

    def reduce(M: np.ndarray) -> np.ndarray:
        return M if basis is None else basis.T @ M @ basis

    notes: list[str] = []
    if schedule.repeat:
        Phi = np.eye(next(iter(gam.values())).shape[0])
        for g, length in schedule.segments:
            Phi = np.linalg.matrix_power(gam[g], length) @ Phi
        period = schedule.period
    else:
        Phi = gam[schedule.segments[-1][0]]
        period = 1
        notes.append("non-repeating schedule: the verdict is for the last graph, held for ever")
    rho = spectral_radius(reduce(Phi))
    rate = rho ** (1 / period) if rho > 0 else 0.0
    settle = (math.log(1e-3) / math.log(rate)) * T if 0 < rate < 1 else math.inf
    if basis is not None:
        notes.append("k11 = 0: eps converges to a common offset; rho is taken on the quotient by that direction")

    dwell = min(length for _, length in schedule.segments)
    if len(used) == 1:  # one graph: the joint spectral radius is its spectral radius
        dwell, count = 1, 1
        lo_step = hi_step = spectral_radius(reduce(gam[used[0]]))
    else:
        blocks = [reduce(np.linalg.matrix_power(gam[g], dwell)) for g in used]
        lo, hi, count = _jsr_bounds(blocks, jsr_max_len)
        lo_step, hi_step = lo ** (1 / dwell), hi ** (1 / dwell)
    return NumericVerdict(
        stable=bool(rho < 1.0), period=period, rho_period=rho, rate_per_step=rate, settling_time_s=settle,
        quotient=basis is not None, jsr_lower=lo_step, jsr_upper=hi_step, dwell=dwell, jsr_products=count,
        notes=notes,
    )


# ------------------------------------------------------------------ report


@dataclass
class CheckReport:
    d_max: float
    theorem1: list[Condition]
    theorem1_holds: bool
    spanning_tree_window: int | None
    feasibility_defect: float
    feasible: bool
    numeric: NumericVerdict
    suggestion: Gains | None
    suggestion_numeric: NumericVerdict | None
    reasons: list[str]
    warnings: list[str] = field(default_factory=list)  # not failures: the exit status does not change
    lost_edges: list[tuple[int, int, int]] = field(default_factory=list)  # (i, j, tau_ij) 0-based: tau_ij > tau_max

    @property
    def passed(self) -> bool:
        return not self.reasons


def anchor_k11(schedule: Schedule, tau: np.ndarray, tau_max: int, gains: Gains, T: float,
               tries: int = 8) -> tuple[float, NumericVerdict] | None:
    """A small negative k11 that anchors the formation centre, with its numerical verdict.

    Starts from k11 = -k12^2 / 4, which makes each agent's own-error loop
    s^2 - k12 s - k11 critically damped (the centre settles without overshoot,
    time constant 2 / |k12|; -0.25 for the usual k12 = -1), and halves it until the
    numerical check finds the loop stable. None if no such value is found.
    """
    k11 = -(gains.k12 ** 2) / 4 if gains.k12 < 0 else -0.25
    for _ in range(tries):
        g = Gains(k11, gains.k12, gains.k21, gains.k22)
        v = numeric_verdict(schedule, tau, tau_max, g, T, jsr_max_len=0)  # rho over the period; no JSR bound
        if v.stable:
            return k11, v
        k11 /= 2
    return None


def centre_drift_warning(schedule: Schedule, tau: np.ndarray, tau_max: int, gains: Gains, T: float) -> str | None:
    """The warning for k11 = 0 (None otherwise): the formation's centre is free to drift, and how to anchor it."""
    if gains.k11 != 0:
        return None
    text = ("k11 = 0: protocol (5) has no absolute term, so the formation's centre is free to drift: the agents "
            "converge to h_i plus a common offset h_R (Theorem 2), not to h_i, and anything that moves them all "
            "alike (wind, an estimator bias) moves the whole formation (on real vehicles it drifted 5 m in 33 s). ")
    if gains.k12 < 0:
        text += (f"k12 = {gains.k12:g} < 0 alone only anchors the velocity: the common offset stops moving but stays "
                 "where it got to. ")
    found = anchor_k11(schedule, tau, tau_max, gains, T)
    if found is None:
        return text + "To anchor it, give k11 a small negative value (none tried here was numerically stable)."
    k11, v = found
    return text + (f"To anchor it, give k11 a small negative value, e.g. k11 = {k11:g} (the numerical check finds it "
                   f"stable: rho = {v.rho_period:.6g} over one schedule period, error /1000 in about "
                   f"{v.settling_time_s:.1f} s; Theorem 1 then does not apply).")


def lost_edges_reason(lost: list[tuple[int, int, int]], tau_max: int) -> str:
    """'delays: 2 edges of the topology have tau_ij > delays.tau_max = 3 samples: ...'."""
    listed = ", ".join(f"{i + 1} hears {j + 1} with tau_{i + 1}{j + 1} = {t} ({t - tau_max} over)" for i, j, t in lost)
    return (f"delays: {len(lost)} edge{'s' * (len(lost) > 1)} of the topology ha{'ve' if len(lost) > 1 else 's'} "
            f"tau_ij > delays.tau_max = {tau_max} samples: {listed}; such a link is lost (Remark 4: the daemons drop "
            f"it and the verdict above is for the graphs without it): raise delays.tau_max or lower the delays")


def check(schedule: Schedule, tau: np.ndarray, tau_max: int, gains: Gains, T: float, feasibility_defect: float,
          feasibility_tol: float = 1e-9, *, brief: bool = False) -> CheckReport:
    """Every condition of Theorem 1, (10), and the numerical verdict.

    The report fails (``reasons`` non-empty) when the formation breaks (10),
    when the union of the graphs over a schedule period has no spanning tree
    (the agents cannot agree on one formation: Theorem 1 (ii)), or when the
    numerical verdict is unstable. Theorem 1 failing alone is not a failure:
    it is only sufficient. ``brief`` computes only what ``reasons`` needs: no arbitrary-switching bounds, no
    Algorithm 1 suggestion and no k11 = 0 warning, which only inform the report.
    """
    dm = schedule.d_max()
    conds = theorem1_conditions(gains, T, dm)
    holds = all(c.ok for c in conds)
    mu = min_spanning_window(schedule)
    verdict = numeric_verdict(schedule, tau, tau_max, gains, T, **({"jsr_max_len": 0} if brief else {}))
    feasible = feasibility_defect <= feasibility_tol
    reasons = []
    if not feasible:
        reasons.append(
            f"the formation does not meet the feasibility condition (10): max |h_p(k+1) - h_p(k) - T h_v(k)| = "
            f"{feasibility_defect:.3g} m > {feasibility_tol:g} m; use sampling: exact")
    if mu is None:
        reasons.append("the union of the graphs over a schedule period has no spanning tree (Theorem 1 (ii)): "
                       "no agent's information reaches every other agent")
    lost = lost_edges([schedule.graphs[g].A for g in sorted({g for g, _ in schedule.segments})], tau, tau_max)
    if lost:
        reasons.append(lost_edges_reason(lost, tau_max))
    if not verdict.stable:
        reasons.append(f"the closed loop is unstable: spectral radius over one schedule period = "
                       f"{verdict.rho_period:.6g} >= 1")
    suggestion = sugg_verdict = None
    if not holds and not brief:
        suggestion = algorithm1_gains(gains, T, dm)
        sugg_verdict = numeric_verdict(schedule, tau, tau_max, suggestion, T)
    drift = None if brief else centre_drift_warning(schedule, tau, tau_max, gains, T)
    return CheckReport(dm, conds, holds, mu, feasibility_defect, feasible, verdict, suggestion,
                       sugg_verdict, reasons, [drift] if drift else [], lost)
