"""Time-varying formation vectors h_i(k) = [h_ip(k), h_iv(k)] and h_ia(k).

A formation is a smooth function of time giving every agent's desired
position offset p_i(t) (shape (N, D)). It is turned into the sampled formation
vector of the paper in one of two ways:

* ``exact`` (default): h_ip(k) = p_i(kT) and h_iv(k) = (h_ip(k+1) - h_ip(k)) / T,
  so the feasibility condition (10), h_ip(k+1) = h_ip(k) + T h_iv(k), holds
  exactly (to rounding) for any shape;
* ``literal``: h_iv(k) = dp_i/dt (kT), the analytic velocity, as the paper's
  Section 4 writes its circle. That violates (10) by about T^2 w^2 r / 2 per
  sample and leaves a persistent formation error.

In both cases h_ia(k) = (h_iv(k+1) - h_iv(k)) / T, eq. (6).

Pure functions and immutable objects over numpy arrays; no IO, no clocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


class Formation:
    """Desired offsets p_i(t) of N agents in D axes."""

    n: int
    dim: int

    def positions(self, t: np.ndarray) -> np.ndarray:  # pragma: no cover - interface
        """p_i(t) for each time in t: shape (len(t), N, D)."""
        raise NotImplementedError

    def velocities(self, t: np.ndarray) -> np.ndarray:
        """Analytic dp_i/dt (used only by the ``literal`` sampling).

        The default is a central difference, accurate to ~1e-9 for smooth shapes.
        """
        t = np.asarray(t, dtype=float)
        dt = 1e-5
        return (self.positions(t + dt) - self.positions(t - dt)) / (2 * dt)


def _rotation_z(angle: np.ndarray, dim: int) -> np.ndarray:
    """Rotation matrices about z for each angle: shape (len(angle), D, D)."""
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros((angle.size, dim, dim))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1] = c, -s, s, c
    if dim == 3:
        R[:, 2, 2] = 1.0
    return R


@dataclass(frozen=True)
class RigidFormation(Formation):
    """Fixed offsets, optionally rotating about the z axis at ``rotation_rate``.

    p_i(t) = R_z(rotation_rate * t + phase) @ offsets_i + center.
    The paper's circle is a square of radius r rotating at w = 3.14 rad/s.
    """

    offsets: np.ndarray
    rotation_rate: float = 0.0
    phase: float = 0.0
    center: np.ndarray | None = None

    def __post_init__(self) -> None:
        off = np.array(self.offsets, dtype=float)
        if off.ndim != 2 or off.shape[1] not in (2, 3) or off.shape[0] < 1:
            raise ValueError(f"formation offsets must have shape (N, 2|3), got {off.shape}")
        if not np.all(np.isfinite(off)):
            raise ValueError("formation offsets must be finite")
        c = np.zeros(off.shape[1]) if self.center is None else np.array(self.center, dtype=float)
        if c.shape != (off.shape[1],):
            raise ValueError(f"formation center must have {off.shape[1]} components")
        off.setflags(write=False)
        c.setflags(write=False)
        object.__setattr__(self, "offsets", off)
        object.__setattr__(self, "center", c)

    @property
    def n(self) -> int:  # type: ignore[override]
        return self.offsets.shape[0]

    @property
    def dim(self) -> int:  # type: ignore[override]
        return self.offsets.shape[1]

    def positions(self, t):
        t = np.atleast_1d(np.asarray(t, dtype=float))
        R = _rotation_z(self.rotation_rate * t + self.phase, self.dim)
        return np.einsum("kab,nb->kna", R, self.offsets) + self.center

    def velocities(self, t):
        t = np.atleast_1d(np.asarray(t, dtype=float))
        rel = self.positions(t) - self.center
        v = np.zeros_like(rel)
        v[..., 0] = -self.rotation_rate * rel[..., 1]
        v[..., 1] = self.rotation_rate * rel[..., 0]
        return v


def circle(n: int, radius: float, omega: float, *, phases=None, dim: int = 2, center=None) -> RigidFormation:
    """The paper's circle: h_i = r [cos(wt + phi_i), sin(wt + phi_i)].

    Default phases phi_i = 2 pi (i - 1) / N, which is (i - 1) pi / 2 for the
    paper's four agents.
    """
    phases = 2 * np.pi * np.arange(n) / n if phases is None else np.asarray(phases, dtype=float)
    if phases.shape != (n,):
        raise ValueError(f"circle needs {n} phases, got {phases.shape[0]}")
    off = np.zeros((n, dim))
    off[:, 0] = radius * np.cos(phases)
    off[:, 1] = radius * np.sin(phases)
    return RigidFormation(off, rotation_rate=omega, center=center)


def polygon(n: int, radius: float, *, rotation_rate: float = 0.0, phase: float = 0.0, dim: int = 2, center=None):
    """A regular N-gon of circumradius ``radius``, optionally rotating."""
    return RigidFormation(circle(n, radius, 0.0, dim=dim).offsets, rotation_rate=rotation_rate, phase=phase, center=center)


def line(n: int, spacing: float, *, heading_deg: float = 0.0, dim: int = 2, rotation_rate: float = 0.0):
    """Agents evenly spaced on a line through the centre, along ``heading_deg``."""
    s = (np.arange(n) - (n - 1) / 2) * spacing
    off = np.zeros((n, dim))
    h = math.radians(heading_deg)
    off[:, 0], off[:, 1] = s * math.cos(h), s * math.sin(h)
    return RigidFormation(off, rotation_rate=rotation_rate)


def wedge(n: int, spacing: float, *, angle_deg: float = 90.0, heading_deg: float = 0.0, dim: int = 2,
          rotation_rate: float = 0.0):
    """A V (wedge): agent 1 at the apex, the others alternately on the left and
    right arms, ``spacing`` apart along each arm; centred on its mean."""
    half = math.radians(angle_deg) / 2
    pts = [(0.0, 0.0)]
    for m in range(1, n):
        rank = (m + 1) // 2
        side = 1.0 if m % 2 else -1.0
        pts.append((-rank * spacing * math.cos(half), side * rank * spacing * math.sin(half)))
    pts = np.array(pts)
    pts -= pts.mean(axis=0)
    h = math.radians(heading_deg)
    rot = np.array([[math.cos(h), -math.sin(h)], [math.sin(h), math.cos(h)]])
    off = np.zeros((n, dim))
    off[:, :2] = pts @ rot.T
    return RigidFormation(off, rotation_rate=rotation_rate)


def smootherstep(s: np.ndarray) -> np.ndarray:
    """6 s^5 - 15 s^4 + 10 s^3 on [0, 1]: C2 blend with zero velocity and
    acceleration at both ends."""
    s = np.clip(s, 0.0, 1.0)
    return s * s * s * (s * (6 * s - 15) + 10)


@dataclass(frozen=True)
class FormationSequence(Formation):
    """A timed sequence of shapes: shape m is held from ``start_times[m]``; the
    change from shape m-1 to m blends their positions over ``transition``
    seconds with :func:`smootherstep`, so the commanded acceleration stays
    bounded during a formation change in flight."""

    shapes: tuple[Formation, ...]
    start_times: tuple[float, ...]
    transition: float = 2.0

    def __post_init__(self) -> None:
        if not self.shapes or len(self.shapes) != len(self.start_times):
            raise ValueError("a formation sequence needs one start time per shape")
        if self.start_times[0] != 0.0:
            raise ValueError("the first shape of a sequence starts at t = 0")
        if any(b <= a for a, b in zip(self.start_times, self.start_times[1:])):
            raise ValueError("sequence start times must increase")
        if any(s.n != self.shapes[0].n or s.dim != self.shapes[0].dim for s in self.shapes):
            raise ValueError("all shapes of a sequence must have the same N and D")
        if self.transition <= 0:
            raise ValueError("transition must be > 0 s")

    @property
    def n(self) -> int:  # type: ignore[override]
        return self.shapes[0].n

    @property
    def dim(self) -> int:  # type: ignore[override]
        return self.shapes[0].dim

    def positions(self, t):
        t = np.atleast_1d(np.asarray(t, dtype=float))
        out = self.shapes[0].positions(t)
        for shape, t0 in zip(self.shapes[1:], self.start_times[1:]):
            w = smootherstep((t - t0) / self.transition)[:, None, None]
            active = w[:, 0, 0] > 0
            if np.any(active):
                out[active] = (1 - w[active]) * out[active] + w[active] * shape.positions(t[active])
        return out


@dataclass(frozen=True)
class FormationSamples:
    """h at sample indices k: h_ip (K, N, D), h_iv (K, N, D), h_ia (K, N, D)."""

    k: np.ndarray
    hp: np.ndarray
    hv: np.ndarray
    ha: np.ndarray


def sample(formation: Formation, k, T: float, *, exact: bool = True) -> FormationSamples:
    """Sample h_i(k) and h_ia(k) (eq. 6) at integer sample indices k."""
    k = np.atleast_1d(np.asarray(k, dtype=np.int64))
    t = k * T
    p0, p1 = formation.positions(t), formation.positions(t + T)
    if exact:
        p2 = formation.positions(t + 2 * T)
        hv0 = (p1 - p0) / T
        hv1 = (p2 - p1) / T
    else:
        hv0 = formation.velocities(t)
        hv1 = formation.velocities(t + T)
    return FormationSamples(k=k, hp=p0, hv=hv0, ha=(hv1 - hv0) / T)


def tracked_point(formation: Formation, k, T: float, shift: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Where a vehicle that tracks its reference exactly is at samples k (``control.mode: reference``, (R4)).

    A smooth vehicle that flies its formation offset p_i(t) led by ``shift``
    s is at p_i(kT + s) with the tangent velocity dp_i/dt (kT + s), not at
    [h_ip(k), h_iv(k)]: with exact sampling h_iv(k) is the secant velocity,
    which no smooth vehicle matches at the same instant as h_ip(k). Returns
    (positions, velocities), each (K, N, D).
    """
    t = np.atleast_1d(np.asarray(k, dtype=np.int64)) * T + shift
    return formation.positions(t), formation.velocities(t)


def feasibility_defect(hp: np.ndarray, hv: np.ndarray, T: float) -> np.ndarray:
    """Residual of condition (10): h_ip(k+1) - h_ip(k) - T h_iv(k).

    ``hp`` and ``hv`` are samples at consecutive k along axis 0; the result
    has one row fewer. Zero (to rounding) means h is feasible.
    """
    hp = np.asarray(hp, dtype=float)
    hv = np.asarray(hv, dtype=float)
    if hp.shape != hv.shape or hp.shape[0] < 2:
        raise ValueError("hp and hv must have the same shape with at least two samples")
    return hp[1:] - hp[:-1] - T * hv[:-1]


def max_feasibility_defect(formation: Formation, T: float, steps: int, *, exact: bool = True) -> float:
    """max |defect of (10)| over k = 0..steps-1 for a formation."""
    s = sample(formation, np.arange(steps + 1), T, exact=exact)
    return float(np.abs(feasibility_defect(s.hp, s.hv, T)).max())


@dataclass(frozen=True)
class RigidEntry(Formation):
    """A rigid (rotating) shape entered from ``start``: straight lines in the shape's own rotating frame,
    whose rotation starts from rest.

    With w = smootherstep(t / duration), c the centre and o_i the offsets, the
    frame turns at rotation_rate * w(t), so that every agent starts at rest (a
    frame turning at full rate from t = 0 asked agents 2.5 m from the centre of
    a 0.5 rad/s circle for 1.75 m/s at once):

        theta(t) = phase + rotation_rate (t + duration Phi(t / duration)),   theta' = rotation_rate w,
        Phi(x)   = integral_x^1 (1 - w(s)) ds = (1 - x) - 1/2 + x^6 - 3 x^5 + 5/2 x^4,
        q_i(0)   = R_z(theta(0))^T (start_i - c),
        h_i(t)   = c + R_z(theta(t)) [(1 - w) q_i(0) + w o_i].

    theta(t) = phase + rotation_rate t from t = duration on: the entry ends on
    the shape, with its velocity and acceleration (w is C2).

    A rotation keeps distances, so any two agents are as far apart as on straight
    lines from q(0) to o flown at proportional speed: the minimum-sum-of-squares
    slot assignment keeps them apart (core.assignment), and entry_clearance from
    the start to the shape at t = 0 is exactly the clearance flown along h."""

    shape: RigidFormation
    start: np.ndarray
    duration: float

    @property
    def n(self) -> int:  # type: ignore[override]
        return self.shape.n

    @property
    def dim(self) -> int:  # type: ignore[override]
        return self.shape.dim

    def theta(self, t) -> np.ndarray:
        """The frame's angle theta(t) (rad)."""
        t = np.asarray(t, dtype=float)
        x = np.clip(t / self.duration, 0.0, 1.0)
        phi = (1 - x) - 0.5 + x ** 6 - 3 * x ** 5 + 2.5 * x ** 4
        return self.shape.phase + self.shape.rotation_rate * (np.maximum(t, 0.0) + self.duration * phi)

    def _R0(self) -> np.ndarray:
        """R_z(theta(0)): the frame the entry starts in."""
        return _rotation_z(np.atleast_1d(self.theta(0.0)), self.shape.dim)[0]

    def positions(self, t):
        t = np.atleast_1d(np.asarray(t, dtype=float))
        f = self.shape
        q0 = (np.asarray(self.start, dtype=float) - f.center) @ self._R0()  # rows R0^T (start_i - c)
        w = smootherstep(t / self.duration)[:, None, None]
        q = (1 - w) * q0 + w * f.offsets
        R = _rotation_z(self.theta(t), f.dim)
        return np.einsum("kab,knb->kna", R, q) + f.center

    def start_slots(self) -> np.ndarray:
        """Where the slots are in the frame the entry starts in, R_z(theta(0)) o_i + c: what the agents'
        start positions are assigned to (straight lines in that frame are the paths flown)."""
        return self.shape.offsets @ self._R0().T + self.shape.center


def entry(formation: Formation, start: np.ndarray, duration: float) -> Formation:
    """``formation`` entered from ``start`` (N, D: where each slot's agent hovers at the epoch) over
    ``duration`` s. A rigid shape (circle, polygon, line, wedge, offsets) is entered on straight lines
    in its rotating frame (:class:`RigidEntry`); any other (a sequence) by the blend
    h(t) = (1 - w) start + w h_shape(t), w = smootherstep(t / duration).

    The formation then begins where the agents are (eps(0) = 0 in position), and the way in
    is h itself, which every agent tracks: the paths an entry check sees are the ones flown,
    unlike a step into the shape, which protocol (5) closes along its own curves. (10) holds
    with exact sampling as for any shape."""
    start = np.array(start, dtype=float)
    if start.shape != (formation.n, formation.dim):
        raise ValueError(f"entry start positions must have shape ({formation.n}, {formation.dim}), got {start.shape}")
    if not duration > 0:
        raise ValueError(f"entry duration must be > 0 s, got {duration!r}")
    if isinstance(formation, RigidFormation):
        return RigidEntry(formation, start, float(duration))
    # shape 1 starts at (just after) t = 0 and is blended in over ``duration``
    return FormationSequence((RigidFormation(start), formation), (0.0, 1e-9), transition=float(duration))


def entry_from_hover(formation: Formation, hover: np.ndarray, sigma: np.ndarray, duration: float) -> FormationSequence:
    """:func:`entry` from where each *agent* hovers: agent i (row i of ``hover``, (N, >= D)) takes slot
    ``sigma[i]``, so slot sigma[i] starts at hover[i]."""
    hover = np.asarray(hover, dtype=float)
    n, d = formation.n, formation.dim
    if hover.ndim != 2 or hover.shape[0] != n or hover.shape[1] < d:
        raise ValueError(f"{hover.shape[0] if hover.ndim == 2 else '?'} hover positions of "
                         f"{hover.shape[1] if hover.ndim == 2 else '?'} axes for a formation of {n} agents on {d}")
    start = np.empty((n, d))
    start[np.asarray(sigma, dtype=int)] = hover[:, :d]
    return entry(formation, start, duration)


def started_formation(formation: Formation, hover, sigma: np.ndarray, duration: float) -> Formation:
    """The formation a START flies: ``formation`` entered from where the agents hover (:func:`entry_from_hover`)
    when ``duration`` > 0 and the START gave the hover positions, else ``formation`` itself."""
    if duration <= 0 or hover is None:
        return formation
    return entry_from_hover(formation, np.asarray(hover, dtype=float), sigma, duration)
