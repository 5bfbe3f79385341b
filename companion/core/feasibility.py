"""Physical feasibility: can a vehicle fly the motion a formation asks of it?

This is *not* the paper's feasibility condition (10), h_ip(k+1) = h_ip(k) + T h_iv(k).
(10) is a consistency condition on the sampled formation vector for the
double-integrator model: it says h_v is the velocity of h_p, so that the
formation error can go to zero (``formation.feasibility_defect``). Any speed
meets it, and so does the paper's circle at any rate. Physical feasibility asks
whether a real vehicle can produce the motion that h asks for. Once the error
has converged, agent i moves exactly as h_i. Its velocity is h_iv and its input
is u_i = h_ia (eq. 6). h_i is the agent's whole motion: it includes the
formation's rotation and any movement of its centre, so the swarm's own motion
is counted. A multirotor turns an acceleration into a tilt of its thrust. PX4
does this with MPC_ACC_DECOUPLE = 1, the default (docs/plants.md), and the tilt
it needs is

    tilt = atan(|a_hor| / g),   g = 9.81 m/s^2,

which PX4 clips at MPC_TILTMAX_AIR (default 45 deg). So a horizontal
acceleration above g tan(45 deg) = 9.81 m/s^2 cannot be flown. The paper's
circle (r = 1 m, w = 3.14 rad/s) needs r w^2 = 9.86 m/s^2, which is 45.1 deg.

h is sampled with ``formation.sample``, as the daemon samples it. The peaks are
taken over every agent and every sample of a time window, and each is compared
with a vehicle limit. A peak above a limit cannot be flown. A peak within
``margin`` (10 %) of a limit can be flown, but only just.

Pure functions over numpy arrays; no IO.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .formation import Formation, FormationSequence, RigidFormation, sample

G = 9.81  # m/s^2
MARGIN = 0.1  # a peak within 10 % of its limit is reported


@dataclass(frozen=True)
class Peaks:
    """The largest motion h asks of any agent over a window."""

    velocity: float  # horizontal speed |h_v,xy|, m/s
    vertical_velocity: float  # |h_v,z|, m/s (0 in 2-D)
    acceleration: float  # |h_a| (the full norm, as the daemon clamps it), m/s^2
    tilt_deg: float  # atan(|h_a,xy| / g), deg


@dataclass(frozen=True)
class Limits:
    """The vehicle limits (``safety.max_*``); inf means no limit."""

    max_velocity: float = math.inf
    max_acceleration: float = math.inf
    max_tilt_deg: float = 45.0
    max_vertical_velocity: float = math.inf


# quantity of Peaks -> field of Limits
LIMIT_OF = {"velocity": "max_velocity", "vertical_velocity": "max_vertical_velocity",
            "acceleration": "max_acceleration", "tilt_deg": "max_tilt_deg"}


@dataclass(frozen=True)
class Exceedance:
    """A peak above (or near) its limit."""

    quantity: str  # a field of Peaks
    needed: float
    limit: float  # the value of Limits.<LIMIT_OF[quantity]>

    @property
    def ratio(self) -> float:
        return self.needed / self.limit


@dataclass(frozen=True)
class Window:
    """A part of the formation's time: ``kind`` is formation (the whole), step m (the shape of
    sequence step m alone), transition m (the blend from step m-1 into step m) or entry (the way in)."""

    kind: str
    index: int
    formation: Formation
    t0: float
    t1: float


@dataclass(frozen=True)
class WindowCheck:
    window: Window
    peaks: Peaks
    over: tuple[Exceedance, ...]  # cannot be flown
    near: tuple[Exceedance, ...]  # within the margin of a limit

    @property
    def feasible(self) -> bool:
        return not self.over


def tilt_deg(a: np.ndarray, g: float = G) -> np.ndarray:
    """Tilt (deg) for accelerations ``a`` (..., D): atan(|a_xy| / g)."""
    a = np.asarray(a, dtype=float)
    return np.degrees(np.arctan(np.linalg.norm(a[..., :2], axis=-1) / g))


def peaks(hv: np.ndarray, ha: np.ndarray, g: float = G) -> Peaks:
    """Peaks over samples of h_v and h_a, both (K, N, D)."""
    hv = np.asarray(hv, dtype=float)
    ha = np.asarray(ha, dtype=float)
    if hv.shape != ha.shape or hv.ndim != 3 or hv.shape[-1] not in (2, 3) or hv.size == 0:
        raise ValueError(f"h_v and h_a must have the same shape (K, N, 2|3), got {hv.shape} and {ha.shape}")
    vz = float(np.abs(hv[..., 2]).max()) if hv.shape[-1] == 3 else 0.0
    return Peaks(velocity=float(np.linalg.norm(hv[..., :2], axis=-1).max()), vertical_velocity=vz,
                 acceleration=float(np.linalg.norm(ha, axis=-1).max()), tilt_deg=float(tilt_deg(ha, g).max()))


def window_peaks(formation: Formation, T: float, t0: float, t1: float, *, exact: bool = True,
                 g: float = G) -> Peaks:
    """Peaks of h sampled with ``sample`` at every sample k T from t0 to t1 (both included)."""
    if not t1 >= t0:
        raise ValueError(f"window end {t1!r} before its start {t0!r}")
    k = np.arange(int(math.floor(t0 / T + 1e-9)), int(math.ceil(t1 / T - 1e-9)) + 1)
    s = sample(formation, k, T, exact=exact)
    return peaks(s.hv, s.ha, g)


def judge(p: Peaks, limits: Limits, margin: float = MARGIN) -> tuple[tuple[Exceedance, ...], tuple[Exceedance, ...]]:
    """(over, near): the peaks above their limit, and those within ``margin`` of it."""
    over, near = [], []
    for q, lim in LIMIT_OF.items():
        needed, limit = getattr(p, q), getattr(limits, lim)
        if not math.isfinite(limit):
            continue
        if needed > limit:
            over.append(Exceedance(q, needed, limit))
        elif needed >= (1 - margin) * limit and needed > 0:
            near.append(Exceedance(q, needed, limit))
    return tuple(over), tuple(near)


def rotation_period(formation: Formation) -> float:
    """2 pi / |w| for a rotating rigid shape, else 0 (nothing periodic to cover)."""
    if isinstance(formation, RigidFormation) and formation.rotation_rate != 0:
        return 2 * math.pi / abs(formation.rotation_rate)
    return 0.0


def windows(formation: Formation, duration: float, entry: tuple[Formation, float] | None = None) -> list[Window]:
    """The windows to check over a flight of ``duration`` s.

    A single shape is one window over the longer of the flight and one rotation period.
    A sequence gives each step's shape alone, from its start to the next step's start
    (the last one to the end of the flight, or one rotation period if that is longer),
    and each transition over its blend. ``entry`` = (the entered formation, its duration)
    adds the way in."""
    out = []
    if entry is not None:
        out.append(Window("entry", 0, entry[0], 0.0, float(entry[1])))
    if isinstance(formation, FormationSequence):
        starts, tr = formation.start_times, formation.transition
        for m, shape in enumerate(formation.shapes):
            t0 = starts[m]
            end = starts[m + 1] if m + 1 < len(starts) else max(duration, t0 + tr)
            out.append(Window("step", m, shape, t0, max(end, t0 + rotation_period(shape))))
            if m:
                out.append(Window("transition", m, formation, t0, t0 + tr))
        return out
    out.append(Window("formation", 0, formation, 0.0, max(duration, rotation_period(formation))))
    return out


def check_windows(ws: list[Window], T: float, limits: Limits, *, exact: bool = True, margin: float = MARGIN,
                  g: float = G) -> list[WindowCheck]:
    """Peaks and verdict of each window."""
    out = []
    for w in ws:
        p = window_peaks(w.formation, T, w.t0, w.t1, exact=exact, g=g)
        over, near = judge(p, limits, margin)
        out.append(WindowCheck(w, p, over, near))
    return out


# ----------------------------------------------------------------- geofence


@dataclass(frozen=True)
class FenceExcursion:
    """The sample of a window at which h_p lies farthest outside the geofence's horizontal box."""

    agent: int  # 0-based slot of h
    t: float  # s from the formation's start
    axis: str  # "x" or "y"
    side: str  # "min" or "max"
    value: float  # h_p on that axis, m
    limit: float  # the fence's bound on that axis, m
    lo: tuple[float, float]  # the extent of h_p over the window: (x, y) lowest
    hi: tuple[float, float]  # and highest

    @property
    def outside(self) -> float:
        """How far beyond the fence, m."""
        return abs(self.value - self.limit)


def outside_fence(formation: Formation, T: float, t0: float, t1: float, fence_min, fence_max, *,
                  exact: bool = True, tol: float = 1e-9) -> FenceExcursion | None:
    """None when every h_i, sampled with ``sample`` at every k T from t0 to t1, lies inside the horizontal
    box fence_min[:2] <= (x, y) <= fence_max[:2] (bounds included); else where it is farthest out."""
    if not t1 >= t0:
        raise ValueError(f"window end {t1!r} before its start {t0!r}")
    lo_f = np.asarray(fence_min, dtype=float)[:2]
    hi_f = np.asarray(fence_max, dtype=float)[:2]
    k = np.arange(int(math.floor(t0 / T + 1e-9)), int(math.ceil(t1 / T - 1e-9)) + 1)
    hp = sample(formation, k, T, exact=exact).hp[..., :2]  # (K, N, 2)
    below, above = lo_f - hp, hp - hi_f  # > 0 outside
    worst = np.maximum(below, above)
    if not worst.max() > tol:
        return None
    s, agent, ax = np.unravel_index(int(np.argmax(worst)), worst.shape)
    side = "min" if below[s, agent, ax] >= above[s, agent, ax] else "max"
    limit = lo_f[ax] if side == "min" else hi_f[ax]
    ext_lo, ext_hi = hp.min(axis=(0, 1)), hp.max(axis=(0, 1))
    return FenceExcursion(agent=int(agent), t=float(k[s] * T), axis="xy"[ax], side=side,
                          value=float(hp[s, agent, ax]), limit=float(limit),
                          lo=(float(ext_lo[0]), float(ext_lo[1])), hi=(float(ext_hi[0]), float(ext_hi[1])))
