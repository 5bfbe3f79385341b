"""Safety limits and monitors the daemon applies every control tick.

Everything here is pure: no IO, no clocks, no asyncio. Time is always passed
in (``now``, seconds on one clock the caller chooses), so every check is a
plain function of its arguments and trivially testable.

Frames: positions and velocities are ENU metres (x east, y north, z up), as
everywhere in the daemon (see :mod:`companion.vehicle.base`).

=====================  ======================================================
``clamp_setpoint``     velocity / acceleration setpoint limits; NaN -> zeros
``Limits``             the three limits (or pass a ``SafetyConfig``)
``Geofence``           box fence: ``contains``, ``breach``, ``hold_point``
``SeparationMonitor``  neighbours closer than ``min_separation``
``MocapWatch``         pose staleness: OK -> LOST (hold) -> LOST_LONG (land)
``Watchdog``           control-loop stall detection
``NeighbourWatch``     which neighbours' states are fresh
=====================  ======================================================
"""

from __future__ import annotations

import enum
import math
from collections.abc import Hashable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "DEFAULT_FENCE_MARGIN",
    "Geofence",
    "Limits",
    "MocapStatus",
    "MocapWatch",
    "NeighbourWatch",
    "SeparationMonitor",
    "Watchdog",
    "clamp_setpoint",
]

#: Default distance (m) the geofence hold point keeps from every fence face.
DEFAULT_FENCE_MARGIN = 0.5

_AXES = ("x", "y", "z")

#: Timeouts count as reached within this many seconds, so that tick arithmetic
#: (100.0 + 6 * 0.05 - 100.0 = 0.2999...) does not miss a boundary by a rounding error.
_TIME_EPS = 1e-9


def _positive(name: str, x: Any) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {x!r}") from None
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name} must be finite and > 0, got {x!r}")
    return v


def _vec3(name: str, p: Any) -> np.ndarray:
    arr = np.array(p, dtype=float)
    if arr.shape != (3,):
        raise ValueError(f"{name} must be an [x, y, z] vector, got shape {arr.shape}")
    return arr


# --------------------------------------------------------------------------
# Setpoint limits
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class Limits:
    """Setpoint limits (a ``SafetyConfig`` has the same three fields and can be passed instead)."""

    max_velocity: float  # horizontal speed, m/s
    max_vertical_velocity: float  # |v_z|, m/s
    max_acceleration: float  # |a| (3-D norm), m/s^2

    def __post_init__(self) -> None:
        for name in ("max_velocity", "max_vertical_velocity", "max_acceleration"):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))

    @classmethod
    def of(cls, limits: Any) -> Limits:
        """``limits`` itself, or a ``Limits`` built from any object with the three fields."""
        if isinstance(limits, cls):
            return limits
        return cls(limits.max_velocity, limits.max_vertical_velocity, limits.max_acceleration)


def _norms(vec: np.ndarray) -> float:
    """The larger of numpy's and math.hypot's norm: they can differ in the last bit, and the limit must hold
    however a reader measures it."""
    return max(float(np.linalg.norm(vec)), math.hypot(*(float(x) for x in vec)))


def _shrink_to(vec: np.ndarray, limit: float) -> np.ndarray:
    """Scale ``vec`` so that its norm is <= ``limit`` exactly (no rounding overshoot)."""
    vec = vec * (limit / _norms(vec))
    while _norms(vec) > limit:
        vec = vec * (1.0 - 2.0**-52)
    return vec


def clamp_setpoint(v: Any, a: Any, limits: Any) -> tuple[np.ndarray, np.ndarray | None, bool]:
    """Limit a velocity (and optional acceleration feed-forward) setpoint.

    ``v``: ENU velocity, ``[vx, vy, vz]`` (or ``[vx, vy]``: horizontal only).
    ``a``: ENU acceleration of the same length, or ``None`` (velocity-only
    setpoints; ``None`` is returned). ``limits``: a :class:`Limits` or a
    ``SafetyConfig``. Returns new arrays ``(v, a, clamped)``:

    * the horizontal speed ``|(vx, vy)|`` is scaled down (direction kept) to
      ``max_velocity``; ``|vz|`` is clipped to ``max_vertical_velocity``;
    * where a velocity component was clamped, the acceleration feed-forward
      pushing further out along it is removed (PX4 adds the feed-forward to
      its velocity loop, so leaving it would drive the vehicle past the
      clamped velocity);
    * ``|a|`` is then scaled down to ``max_acceleration``;
    * any NaN or inf in ``v`` or ``a`` makes both all zeros (zero velocity =
      hold position) with ``clamped`` True: a corrupted computation is not
      trusted in part.

    ``clamped`` is True whenever the output differs from the input.
    Wrong shapes raise ``ValueError`` (a programming error, not a flight state).
    """
    lim = Limits.of(limits)
    v_out = np.array(v, dtype=float)
    if v_out.ndim != 1 or v_out.shape[0] not in (2, 3):
        raise ValueError(f"velocity must be [vx, vy] or [vx, vy, vz], got shape {v_out.shape}")
    a_out = None
    if a is not None:
        a_out = np.array(a, dtype=float)
        if a_out.shape != v_out.shape:
            raise ValueError(f"acceleration shape {a_out.shape} differs from velocity shape {v_out.shape}")
    if not np.all(np.isfinite(v_out)) or (a_out is not None and not np.all(np.isfinite(a_out))):
        return np.zeros_like(v_out), (None if a_out is None else np.zeros_like(a_out)), True

    clamped = False
    speed = math.hypot(v_out[0], v_out[1])
    if speed > lim.max_velocity:
        clamped = True
        v_out[:2] = _shrink_to(v_out[:2], lim.max_velocity)
        if a_out is not None:
            u = v_out[:2] / math.hypot(v_out[0], v_out[1])
            outward = float(a_out[:2] @ u)
            if outward > 0.0:
                a_out[:2] = a_out[:2] - outward * u
    if v_out.shape[0] == 3 and abs(v_out[2]) > lim.max_vertical_velocity:
        clamped = True
        sign = math.copysign(1.0, v_out[2])
        v_out[2] = sign * lim.max_vertical_velocity
        if a_out is not None and a_out[2] * sign > 0.0:
            a_out[2] = 0.0
    if a_out is not None and float(np.linalg.norm(a_out)) > lim.max_acceleration:
        clamped = True
        a_out = _shrink_to(a_out, lim.max_acceleration)
    return v_out, a_out, clamped


# --------------------------------------------------------------------------
# Geofence
# --------------------------------------------------------------------------


class Geofence:
    """An axis-aligned box ``min <= p <= max`` (ENU metres, bounds inclusive)."""

    def __init__(self, min: Any, max: Any, margin: float = DEFAULT_FENCE_MARGIN) -> None:  # noqa: A002
        self.min = _vec3("geofence min", min)
        self.max = _vec3("geofence max", max)
        if not (np.all(np.isfinite(self.min)) and np.all(np.isfinite(self.max))):
            raise ValueError("geofence corners must be finite")
        if not np.all(self.min < self.max):
            raise ValueError(f"geofence min {self.min.tolist()} must be below max {self.max.tolist()} on every axis")
        self.margin = float(margin)
        if not (math.isfinite(self.margin) and self.margin >= 0.0):
            raise ValueError(f"margin must be finite and >= 0, got {margin!r}")

    @classmethod
    def from_config(cls, geofence: Any, margin: float = DEFAULT_FENCE_MARGIN) -> Geofence:
        """From ``SafetyConfig.geofence`` (or anything with ``min`` and ``max``)."""
        return cls(geofence.min, geofence.max, margin)

    def contains(self, p: Any) -> bool:
        """True when ``p`` is inside or on the fence; a non-finite position is never inside."""
        q = _vec3("position", p)
        return bool(np.all(np.isfinite(q)) and np.all(q >= self.min) and np.all(q <= self.max))

    def breach(self, p: Any, *, ground_z: float = 0.0, floor: bool = True) -> str | None:
        """``None`` inside the fence, else what is wrong, naming every axis and side
        (e.g. ``"x above max (5.200 > 5.000 m)"``).

        ``ground_z``: z is judged as the height above this ground level (the height
        measured where the vehicle took off: an EKF's local z on the ground is not 0,
        and mocap noise puts a vehicle on the floor below z = 0). ``floor=False`` skips
        the z-min side (during take-off, when the vehicle starts on the floor)."""
        q = _vec3("position", p)
        if not np.all(np.isfinite(q)):
            return f"position is not finite: {q.tolist()}"
        if not math.isfinite(ground_z):
            raise ValueError(f"ground_z must be finite, got {ground_z!r}")
        q = q.copy()
        q[2] -= ground_z
        problems = []
        for axis, value, lo, hi in zip(_AXES, q, self.min, self.max):
            where = f" above the take-off ground at z = {ground_z:.3f} m" if axis == "z" and ground_z else ""
            if value < lo and (floor or axis != "z"):
                problems.append(f"{axis} below min ({value:.3f} < {lo:.3f} m{where})")
            elif value > hi:
                problems.append(f"{axis} above max ({value:.3f} > {hi:.3f} m{where})")
        return "; ".join(problems) or None

    def hold_point(self, p: Any, margin: float | None = None) -> np.ndarray:
        """``p`` clamped into the fence shrunk by ``margin`` (default: the fence's).

        On an axis narrower than twice the margin the point goes to the middle.
        A non-finite ``p`` raises ``ValueError``: there is no safe guess for
        where an unknown vehicle should go.
        """
        q = _vec3("position", p)
        if not np.all(np.isfinite(q)):
            raise ValueError(f"cannot compute a hold point for a non-finite position {q.tolist()}")
        m = self.margin if margin is None else float(margin)
        if not (math.isfinite(m) and m >= 0.0):
            raise ValueError(f"margin must be finite and >= 0, got {margin!r}")
        lo, hi = self.min + m, self.max - m
        mid = (self.min + self.max) / 2.0
        narrow = lo > hi
        lo, hi = np.where(narrow, mid, lo), np.where(narrow, mid, hi)
        return np.clip(q, lo, hi)


# --------------------------------------------------------------------------
# Separation
# --------------------------------------------------------------------------


class SeparationMonitor:
    """Neighbours closer than ``min_separation`` (Euclidean distance in the given dimensions)."""

    def __init__(self, min_separation: float) -> None:
        self.min_separation = _positive("min_separation", min_separation)

    def check(self, own_p: Any, neighbour_positions: Mapping[Hashable, Any]) -> list[tuple[Hashable, float]]:
        """``[(id, distance), ...]`` of every neighbour strictly closer than
        ``min_separation``, closest first.

        Non-finite positions are skipped (an unknown position is the staleness
        trackers' business, not a separation verdict); with a non-finite own
        position the list is empty.
        """
        own = np.array(own_p, dtype=float)
        if own.ndim != 1:
            raise ValueError(f"own position must be a vector, got shape {own.shape}")
        if not np.all(np.isfinite(own)):
            return []
        out = []
        for nid, p in neighbour_positions.items():
            q = np.array(p, dtype=float)
            if q.shape != own.shape:
                raise ValueError(f"neighbour {nid!r} position shape {q.shape} differs from own {own.shape}")
            if not np.all(np.isfinite(q)):
                continue
            d = float(np.linalg.norm(q - own))
            if d < self.min_separation:
                out.append((nid, d))
        out.sort(key=lambda item: (item[1], str(item[0])))
        return out


# --------------------------------------------------------------------------
# Staleness
# --------------------------------------------------------------------------


class MocapStatus(str, enum.Enum):
    OK = "ok"
    LOST = "lost"  # no pose for timeout_hold: hold
    LOST_LONG = "lost_long"  # no pose for timeout_land: land


class MocapWatch:
    """Motion-capture pose staleness.

    ``update(now, pose_time)`` is called every tick. ``pose_time`` is the
    measurement time of a pose received this tick, or ``None`` when no new
    pose arrived. A pose stamped in the future (clock offset) counts as
    measured ``now``. A pose older than the newest one seen changes nothing.
    The age is ``now`` minus the newest measurement time:

    * ``age < timeout_hold``: OK;
    * ``timeout_hold <= age < timeout_land``: LOST;
    * ``age >= timeout_land``, or no pose ever: LOST_LONG.

    ``update`` (and ``poll(now)``, which records no pose) return the status
    only when it differs from the one last returned, and ``None`` otherwise.
    The first call always returns it. So each transition is emitted exactly
    once: LOST once, then LOST_LONG once, then OK on recovery. If the age
    jumps from OK straight past ``timeout_land``, only LOST_LONG is emitted.
    A timeout counts as reached within 1 ns, so that tick arithmetic cannot
    miss it by a rounding error.
    ``status(now)`` is the level, with no side effect. ``status_now`` is the
    level as of the last ``update``/``poll``.
    """

    def __init__(self, timeout_hold: float, timeout_land: float) -> None:
        self.timeout_hold = _positive("timeout_hold", timeout_hold)
        self.timeout_land = _positive("timeout_land", timeout_land)
        if self.timeout_land <= self.timeout_hold:
            raise ValueError(f"timeout_land ({timeout_land!r}) must exceed timeout_hold ({timeout_hold!r})")
        self._last: float | None = None
        self._emitted: MocapStatus | None = None
        self.status_now: MocapStatus = MocapStatus.LOST_LONG

    @classmethod
    def from_config(cls, safety: Any) -> MocapWatch:
        return cls(safety.mocap_timeout, safety.mocap_land_after)

    @property
    def last_pose_time(self) -> float | None:
        return self._last

    def update(self, now: float, pose_time: float | None) -> MocapStatus | None:
        """Record a pose measured at ``pose_time`` (None: none this tick); return a status change."""
        if pose_time is not None:
            t = min(float(pose_time), float(now))
            if math.isfinite(t) and (self._last is None or t > self._last):
                self._last = t
        return self.poll(now)

    def age(self, now: float) -> float:
        """Seconds since the newest pose was measured (inf if none; never negative)."""
        if self._last is None:
            return math.inf
        return max(0.0, float(now) - self._last)

    def status(self, now: float) -> MocapStatus:
        age = self.age(now) + _TIME_EPS
        if age >= self.timeout_land:
            return MocapStatus.LOST_LONG
        if age >= self.timeout_hold:
            return MocapStatus.LOST
        return MocapStatus.OK

    def poll(self, now: float) -> MocapStatus | None:
        """The status if it changed since the last ``update``/``poll``, else None."""
        status = self.status(now)
        self.status_now = status
        if status is self._emitted:
            return None
        self._emitted = status
        return status


class Watchdog:
    """Control-loop stall detection: ``expired`` once ``timeout`` passes without a ``kick``.

    Never kicked (and no ``start``) counts as expired. ``tripped(now)`` is
    True once per expiry (re-armed by the next kick), for emitting a single
    LoopStalled event.
    """

    def __init__(self, timeout: float, start: float | None = None) -> None:
        self.timeout = _positive("timeout", timeout)
        self._last: float | None = None
        self._tripped = False
        if start is not None:
            self.kick(start)

    @classmethod
    def from_config(cls, safety: Any, start: float | None = None) -> Watchdog:
        return cls(safety.watchdog_timeout, start)

    def kick(self, now: float) -> None:
        now = float(now)
        if not math.isfinite(now):
            return
        if self._last is None or now > self._last:
            self._last = now
        self._tripped = False

    def age(self, now: float) -> float:
        if self._last is None:
            return math.inf
        return max(0.0, float(now) - self._last)

    def expired(self, now: float) -> bool:
        return self.age(now) + _TIME_EPS >= self.timeout

    def tripped(self, now: float) -> bool:
        if not self.expired(now) or self._tripped:
            return False
        self._tripped = True
        return True


class NeighbourWatch:
    """Which neighbours' states are fresh (updated within ``timeout``, e.g. ``neighbour_timeout``)."""

    def __init__(self, timeout: float) -> None:
        self.timeout = _positive("timeout", timeout)
        self._last: dict[Hashable, float] = {}

    @classmethod
    def from_config(cls, safety: Any) -> NeighbourWatch:
        return cls(safety.neighbour_timeout)

    def update(self, nid: Hashable, now: float, stamp: float | None = None) -> None:
        """A state from ``nid`` measured at ``stamp`` (default ``now``; future stamps count as ``now``)."""
        t = now if stamp is None else min(float(stamp), float(now))
        if math.isfinite(t) and t > self._last.get(nid, -math.inf):
            self._last[nid] = t

    def forget(self, nid: Hashable) -> None:
        self._last.pop(nid, None)

    def age(self, nid: Hashable, now: float) -> float:
        t = self._last.get(nid)
        return math.inf if t is None else max(0.0, float(now) - t)

    def fresh(self, now: float) -> set[Hashable]:
        return {nid for nid in self._last if self.age(nid, now) + _TIME_EPS < self.timeout}

    def stale(self, now: float) -> set[Hashable]:
        """Neighbours heard from before but not within ``timeout``."""
        return set(self._last) - self.fresh(now)
