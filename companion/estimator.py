"""Velocity from motion-capture positions: a least-squares slope over a short window.

Mocap gives positions only (OptiTrack to 0.1-1 mm); the protocol needs v_i
too. The slope of a line fitted to the poses of the last ``window`` seconds
is unbiased for constant velocity and averages the noise down; its lag is
about window / 2 (25 ms with the default 50 ms window).
"""

from __future__ import annotations

import math
import threading
from collections import deque

import numpy as np


class VelocityEstimator:
    """``fit``: ``slope``, the line's slope (the velocity at the window's middle: late by about window / 2, so
    on a circle it points behind the vehicle's); ``quadratic``, p(t) = c0 + v (t - t_n) + c2 (t - t_n)^2 fitted
    over the same poses, v at the newest pose's time t_n: no lag under a constant acceleration, at the price
    of more noise (about 4x the slope's for evenly spaced poses)."""

    def __init__(self, window: float = 0.05, max_samples: int = 64, fit: str = "slope"):
        if window <= 0:
            raise ValueError("window must be > 0 s")
        if fit not in ("slope", "quadratic"):
            raise ValueError(f"fit must be 'slope' or 'quadratic', got {fit!r}")
        self.window = window
        self.fit = fit
        self.samples: deque[tuple[float, np.ndarray]] = deque(maxlen=max_samples)
        self._lock = threading.Lock()  # poses come in on the transport's thread, the tick reads in the loop's

    def reset(self) -> None:
        with self._lock:
            self.samples.clear()

    def update(self, t: float, p) -> None:
        """Add a pose taken at time t; older-or-equal times are ignored."""
        p = np.asarray(p, dtype=float)
        if not math.isfinite(t) or not all(map(math.isfinite, p.ravel().tolist())):  # (a 3-vector: no numpy call)
            return
        with self._lock:
            if self.samples and t <= self.samples[-1][0]:
                return
            self.samples.append((t, p))
            while self.samples and self.samples[0][0] < t - self.window - 1e-9 and len(self.samples) > 2:
                self.samples.popleft()

    def velocity(self) -> np.ndarray | None:
        """The fitted slope, or None with fewer than two poses."""
        with self._lock:
            if len(self.samples) < 2:
                return None
            t = np.array([s[0] for s in self.samples])
            P = np.array([s[1] for s in self.samples])
        if self.fit == "quadratic" and len(t) >= 4:
            dt = t - t[-1]
            coef = np.linalg.lstsq(np.stack([np.ones_like(dt), dt, dt * dt], axis=1), P, rcond=None)[0]
            return coef[1]
        tc = t - t.mean()
        return (tc @ (P - P.mean(axis=0))) / (tc @ tc)
