"""Plant models that stand in for PX4 vehicles in the simulator.

Two models, vectorised over N agents and D axes (D = 2 or 3), numpy only,
no IO and no clocks (time is the number of steps taken):

* :class:`DoubleIntegrator` - the paper's exact discrete double integrator,
  eq. (1): p(k+1) = p(k) + T v(k), v(k+1) = v(k) + T u(k).
* :class:`Multirotor` (with :class:`MultirotorParams` and ``GRAVITY``) - a
  multirotor as PX4 v1.16 flies it in OFFBOARD with a velocity +
  acceleration feed-forward setpoint. It lives in ``companion.models.multirotor``
  (the flight daemon's sim vehicle and ``companion check --plant`` use it
  too, and ``companion`` never imports ``sim_harness``) and is re-exported
  here, so ``from sim_harness.plants import Multirotor, MultirotorParams``
  keeps working.

Also the calibration helpers of the multirotor's lag (step response, 63 %
time, sine phase lag).

See docs/plants.md for equations, parameter provenance and the calibration.
"""

from __future__ import annotations

import math

import numpy as np

from companion.core.protocol import double_integrator_step
from companion.models.multirotor import GRAVITY, Multirotor, MultirotorParams
from companion.models.multirotor import as_state as _as_state

__all__ = [
    "GRAVITY",
    "DoubleIntegrator",
    "MultirotorParams",
    "Multirotor",
    "velocity_step_response",
    "velocity_lag_63",
    "sine_phase_lag",
]


# --------------------------------------------------------------------------
# Double integrator, eq. (1)
# --------------------------------------------------------------------------


class DoubleIntegrator:
    """Exact discrete double integrator per axis, the paper's eq. (1).

    p(k+1) = p(k) + T v(k)
    v(k+1) = v(k) + T u(k)
    """

    def __init__(self, T: float) -> None:
        if not (T > 0 and math.isfinite(T)):
            raise ValueError(f"T must be a positive finite period, got {T!r}")
        self.T = float(T)

    def step(self, p, v, u) -> tuple[np.ndarray, np.ndarray]:
        """One period: arrays of shape (N, D) in, new (p, v) out (inputs untouched)."""
        p = _as_state(p, "p")
        v = np.asarray(v, dtype=float)
        u = np.asarray(u, dtype=float)
        if v.shape != p.shape or u.shape != p.shape:
            raise ValueError(f"p, v and u must share one shape, got {p.shape}, {v.shape}, {u.shape}")
        return double_integrator_step(p, v, u, self.T)


# --------------------------------------------------------------------------
# Calibration helpers
# --------------------------------------------------------------------------


def velocity_step_response(
    params: MultirotorParams | None = None, T: float = 0.02, duration: float = 3.0, step: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal response to a velocity step of ``step`` m/s (no feed-forward) from hover.

    Returns (t, v): times (s) of each control period, starting at 0, and the
    true velocity along axis 0 at those times. Pure: builds its own plant.
    """
    plant = Multirotor(params, T, n_agents=1, dim=2)
    k = int(round(duration / T))
    t = np.arange(k + 1) * T
    v = np.empty(k + 1)
    v[0] = plant.v[0, 0]
    sp = np.array([[step, 0.0]])
    for i in range(1, k + 1):
        plant.step(sp)
        v[i] = plant.v[0, 0]
    return t, v


def velocity_lag_63(params: MultirotorParams | None = None, T: float = 0.02) -> float:
    """Time (s) for the velocity to first reach 63.2 % of a 1 m/s step (interpolated between periods)."""
    t, v = velocity_step_response(params, T, duration=5.0, step=1.0)
    target = 1.0 - math.exp(-1.0)
    idx = int(np.argmax(v >= target))
    if v[idx] < target:
        raise RuntimeError("the velocity never reached 63 % of the step")
    if idx == 0:
        return 0.0
    v0, v1 = v[idx - 1], v[idx]
    return float(t[idx - 1] + (target - v0) / (v1 - v0) * (t[idx] - t[idx - 1]))


def sine_phase_lag(
    params: MultirotorParams | None = None,
    freq_hz: float = 0.5,
    amplitude: float = 1.0,
    T: float = 0.02,
    cycles: int = 8,
    feedforward: bool = False,
) -> tuple[float, float]:
    """Steady-state (gain, time lag in s) of the velocity tracking v_sp = A sin(2 pi f t).

    With ``feedforward`` the analytic derivative of v_sp is sent as a_ff.
    Gain and phase are fitted by least squares over the last half of the run.
    """
    plant = Multirotor(params, T, n_agents=1, dim=2)
    w = 2.0 * math.pi * freq_hz
    k = int(round(cycles / freq_hz / T))
    t = np.arange(1, k + 1) * T
    v = np.empty(k)
    for i in range(k):
        # zero-order hold: the setpoint for period i is sampled at its start
        ts = i * T
        sp = np.array([[amplitude * math.sin(w * ts), 0.0]])
        ff = np.array([[amplitude * w * math.cos(w * ts), 0.0]]) if feedforward else None
        plant.step(sp, ff)
        v[i] = plant.v[0, 0]
    keep = t > t[-1] / 2
    basis = np.stack([np.sin(w * t[keep]), np.cos(w * t[keep])], axis=1)
    (c_s, c_c), *_ = np.linalg.lstsq(basis, v[keep], rcond=None)
    gain = math.hypot(c_s, c_c) / amplitude
    phase = math.atan2(c_c, c_s)  # v ~ gain sin(w t + phase); lag = -phase / w
    return gain, -phase / w
