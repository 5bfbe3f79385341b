"""Fit the realistic plant (``Multirotor``) to flight records: ``sim-harness fit RECORD...``.

A record (companion/record.py) holds, per tick, the setpoint the daemon sent
(``setpoint.v``, ``setpoint.a``) and the mocap position of the vehicle
(``own.p``, at ``own.meas_time``). The fit cuts the ticks flown under our
setpoints (HOVER and FORMATION, the autopilot in OFFBOARD) into windows of
``window`` seconds, starts one plant per window at the recorded position
and velocity (a quadratic fit of the mocap positions) with PX4's velocity
integral where it balances the drag at that velocity, drives all of them at
once (the plant is vectorised over agents) with the recorded setpoints, and
minimises the horizontal position error over every window by nonlinear
least squares (scipy.optimize.least_squares) in the airframe's

    attitude_time_constant, drag                      (AIRFRAME, the default)

with PX4's velocity-loop gains held at the vehicle's parameters (stock
PX4 v1.16 unless ``base`` says otherwise: they are known, the airframe is
not), or, with ``free_gains``, also in vel_p_acc, vel_d_acc, vel_i_acc (a
black box: on SITL records it fits the windows closer and predicts the
closed loop far worse, README), for each whole-tick transport delay
0..max_delay between the setpoint and PX4 (the best is kept). The fit error
is the rms of the position residual (m) over all windows, reported beside
that of the base parameters.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.record import read_record

from .plants import Multirotor, MultirotorParams

FLOWN = ("HOVER", "FORMATION")
AIRFRAME = ("attitude_time_constant", "drag")
GAINS = ("vel_p_acc", "vel_d_acc", "vel_i_acc")
BOUNDS = {"attitude_time_constant": (0.02, 1.0), "vel_p_acc": (0.3, 6.0), "vel_d_acc": (0.0, 2.0),
          "vel_i_acc": (0.0, 3.0), "drag": (0.0, 5.0)}


class FitError(ValueError):
    """The records cannot be fitted (too short, no setpoints, ...)."""


@dataclass
class Segments:
    """Windows of recorded flight: (W, L) ticks each."""

    T: float
    p: np.ndarray      # (W, L + 1, 2) mocap positions
    v0: np.ndarray     # (W, 2) initial velocities
    v_sp: np.ndarray   # (W, L + max_delay, 2) velocity setpoints (the first max_delay from before the window)
    a_sp: np.ndarray   # (W, L + max_delay, 2)
    max_delay: int


@dataclass
class FitResult:
    params: MultirotorParams
    names: tuple[str, ...]  # the fitted parameters
    delay_ticks: int
    rms: float            # m, position residual with the fitted parameters
    rms_default: float    # m, with the stock parameters
    windows: int
    seconds: float

    def lines(self) -> list[str]:
        p = self.params
        return [f"windows: {self.windows} of {self.seconds / self.windows:.1f} s ({self.seconds:.0f} s of flight)",
                *(f"{name}: {getattr(p, name):.3f}" for name in self.names),
                f"setpoint delay: {self.delay_ticks} tick(s)",
                f"fit error (position rms over each window): {self.rms * 100:.1f} cm "
                f"(base parameters: {self.rms_default * 100:.1f} cm)"]


def segments(paths: list[str | Path], window: float = 2.0, max_delay: int = 3) -> Segments:
    """Cut the records' OFFBOARD flight into windows of ``window`` s."""
    P, V0, VS, AS = [], [], [], []
    T = None
    for path in paths:
        rec = read_record(path)
        T = rec.T if T is None else T
        if rec.T is None or abs(rec.T - T) > 1e-9:
            raise FitError(f"{path}: sample period {rec.T} differs from {T}")
        k = np.array([tk.get("k", -1) for tk in rec.ticks])
        mode = [tk.get("mode") for tk in rec.ticks]
        vmode = [(tk.get("vehicle") or {}).get("mode") for tk in rec.ticks]
        p = rec.array("own.p")
        vs = rec.array("setpoint.v")
        acc = rec.array("setpoint.a")
        if p.ndim != 2 or vs.ndim != 2:
            continue
        acc = np.where(np.isfinite(acc), acc, 0.0) if acc.ndim == 2 else np.zeros_like(vs)
        ok = np.array([m in FLOWN and vm == "offboard" for m, vm in zip(mode, vmode)])
        ok &= np.all(np.isfinite(p[:, :2]), axis=1) & np.all(np.isfinite(vs[:, :2]), axis=1)
        L = int(round(window / T))
        i = max(max_delay, 3)
        while i + L + 4 <= len(k):
            sl = slice(i - max(max_delay, 3), i + L + 4)
            if ok[sl].all() and np.all(np.diff(k[sl]) == 1):
                P.append(p[i:i + L + 1, :2])
                V0.append(_slope(p[i - 3:i + 4, :2], T))
                VS.append(vs[i - max_delay:i + L, :2])
                AS.append(acc[i - max_delay:i + L, :2])
                i += L
            else:
                i += 1
    if not P:
        raise FitError(f"no {window:g} s stretch of OFFBOARD flight (HOVER or FORMATION) with setpoints in "
                       f"{len(paths)} record(s)")
    return Segments(float(T), np.array(P), np.array(V0), np.array(VS), np.array(AS), max_delay)


def _slope(p: np.ndarray, T: float) -> np.ndarray:
    """Velocity at the middle of ``p`` (2m + 1 samples) by a least-squares quadratic: mocap positions come
    quantised (SITL's ground truth in 1 cm steps), so a central difference is too noisy to start a window."""
    m = len(p) // 2
    t = (np.arange(len(p)) - m) * T
    coef = np.polyfit(t, p, 2)
    return coef[1]


def simulate_segments(seg: Segments, params: MultirotorParams, delay: int) -> np.ndarray:
    """Positions (W, L + 1, 2) of the plant driven by the recorded setpoints delayed by ``delay`` ticks."""
    W, L1, _ = seg.p.shape
    plant = Multirotor(params, T=seg.T, n_agents=W, dim=2)
    plant.reset(seg.p[:, 0], seg.v0)
    # PX4's velocity integral is not in the record: start it where it balances the drag at v0 (a vehicle
    # flown for a while at about v0), not at zero, which would make every window start by slowing down
    plant.set_integrator(params.drag * seg.v0)
    out = np.empty_like(seg.p)
    out[:, 0] = plant.p
    off = seg.max_delay - delay
    for j in range(L1 - 1):
        plant.step(seg.v_sp[:, off + j], seg.a_sp[:, off + j])
        out[:, j + 1] = plant.p
    return out


def fit(paths: list[str | Path], *, window: float = 2.0, max_delay: int = 3,
        base: MultirotorParams | None = None, free_gains: bool = False) -> FitResult:
    """Least-squares fit of AIRFRAME (and GAINS with ``free_gains``) and the delay to the records."""
    names = AIRFRAME + (GAINS if free_gains else ())
    from scipy.optimize import least_squares

    base = base or MultirotorParams(mocap_noise_std=0.0, velocity_noise_std=0.0)
    seg = segments(paths, window, max_delay)

    def with_x(x) -> MultirotorParams:
        return base.model_copy(update=dict(zip(names, map(float, x))))

    def residual(x, delay):
        return (simulate_segments(seg, with_x(x), delay) - seg.p).ravel()

    lo, hi = (np.array([BOUNDS[n][b] for n in names]) for b in (0, 1))
    start = {"drag": 0.5} if base.drag == 0 else {}  # from inside the bounds: at 0 the first step may not leave it
    x0 = np.clip(np.array([start.get(n, getattr(base, n)) for n in names]), lo, hi)
    best = None
    for delay in range(max_delay + 1):
        sol = least_squares(residual, x0, args=(delay,), bounds=(lo, hi), x_scale="jac", max_nfev=60)
        cost = float(np.sqrt(np.mean(sol.fun ** 2)))
        if best is None or cost < best[0]:
            best = (cost, delay, sol.x)
    rms, delay, x = best
    rms_default = float(np.sqrt(np.mean((simulate_segments(seg, base, 0) - seg.p).ravel() ** 2)))
    W, L1, _ = seg.p.shape
    return FitResult(with_x(x), names, delay, rms, rms_default, W, W * (L1 - 1) * seg.T)
