"""Lag-aware formation control: protocol (5) on an internal reference that the vehicle tracks.

Protocol (5) is designed for the double integrator (1), which takes u_i at
once. A multirotor under PX4 does not: its velocity loop and attitude lag
delay the achieved acceleration by a few hundred ms, and with the input
computed from the *measured* state that lag sits inside the formation loop
(``control.mode: direct``). At the paper's k11 = -5 the loop goes unstable.

``control.mode: reference`` moves the lag out of the loop. Each agent keeps
a reference state r_i = [p_r, v_r] that is exactly the double integrator (1)
driven by protocol (5):

    eps_i^r(k) = r_i(k) - h_i(k)
    u_i(k)     = K1 eps_i^r(k) + h_ia(k) + K2 sum_j a_ij (eps_j(k - tau_ij) - eps_i^r(k))     (5)
    r_i(k+1)   = [p_r + T v_r, v_r + T u_i]                                                   (1)

eps_j is what neighbour j published (its measured state, delayed by tau_ij).
Agent i's own K1 term, the stiff one, runs on r_i and sees no vehicle lag;
only the weak K2 coupling closes through the neighbours' real vehicles.

The vehicle tracks r_i with velocity + acceleration setpoints (PX4's own
velocity loop runs inside; the position loop is ours, on mocap):

    v_sp = v_r + (lead + s) a_m + kp e_i + ki sum T e_i                 (R1)
    e_i  = p_r + s v_r + (s^2 - s T)/2 u_i - p_i
    a_ff = ff a_s + jerk j_i + drag (v_r + s a_m + jerk a_s)            (R2)

PX4 holds each setpoint from t_k to t_k + T, so every term is taken at the
middle of the hold, led by the shift s (R0): in model (1) v_r(k) is the
velocity at t_k + T/2 and u_i(k) the acceleration at t_k + T, so
a_m = u_i - (T/2) j_i is the acceleration at t_k + T/2 and
a_s = u_i + (s - T/2) j_i at t_k + T/2 + s; j_i is the formation's jerk at
t_k + T/2 + s (:func:`formation_jerk`; known ahead, free of the neighbours'
noise).

(R2) inverts the vehicle's velocity loop: PX4's velocity PID subtracts
D times the measured acceleration (MPC_XY_VEL_D_ACC), so ff = 1 + D gives
back the acceleration, and the attitude lag (time constant tau_a) is undone
by leading the acceleration by its derivative: jerk = tau_a. The airframe's
drag (-drag v per unit mass, which PX4's loop does not know of; its
integral takes it out only at a constant velocity) is paid ahead: at the
velocity being tracked, led by the same attitude lag. ``lead`` instead
previews the velocity setpoint, v_r(t + lead) ~ v_r + lead u_i, for a
vehicle whose loop is not known. ``Tracking.for_vehicle`` derives ff and
jerk from a plant's parameters (fitted to PX4 by ``sim-harness fit``).
``shift`` s makes the vehicle track r(t + s) instead of r(t); half a sample
trades the exact-sampled h_iv(k), a secant velocity, against h_ip(k)
(docs/control.md).

A neighbour's published (measured) state is compared with where its vehicle
is meant to be, its formation position and tangent velocity at kT + s
(``core.formation.tracked_point``, (R4)), not with the sampled h_j.

The reference stays anchored to the vehicle: after each step p_r is pulled
back to within ``anchor`` metres of the measured position and v_r to within
``anchor`` (m/s) of the measured velocity (R3). A vehicle that cannot follow
(a wall, wind, a saturated motor) therefore never leaves a reference running
away ahead of it, and what the neighbours see (the measured state) is never
far from what the agent is steering to.

Pure functions over numpy arrays of shape (N, D) (or (D,) for one agent):
no IO, no clocks. The daemon and the simulator call the same ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Tracking:
    """Gains of the tracking law (R1)-(R3)."""

    kp: float = 1.5       # 1/s, position error -> velocity setpoint
    ki: float = 0.3       # 1/s^2, integral of the position error
    lead: float = 0.0     # s, velocity feed-forward preview
    shift: float = 0.0    # s, the tracked point is r(t + shift) ~ [p_r + shift v_r + shift^2 u / 2, v_r + shift u]
    ff: float = 1.2       # acceleration feed-forward gain, 1 + MPC_XY_VEL_D_ACC
    jerk: float = 0.25    # s, jerk feed-forward, the vehicle's attitude time constant
    drag: float = 0.0     # 1/s, drag feed-forward: the airframe's linear drag per unit mass
    anchor: float = 0.5   # m (and m/s), largest reference-vehicle gap (R3)
    i_max: float = 0.3    # m/s, the most the integral may add
    kv: float = 0.0       # velocity error -> velocity setpoint (damping from the measured velocity)
    consensus: str = "reference"  # (R5): the own error in (5)'s neighbour sum: "reference" r_i - h_i, or "measured"

    @classmethod
    def for_vehicle(cls, vel_d_acc: float, attitude_time_constant: float, drag: float = 0.0, **kw) -> "Tracking":
        """(R2) inverting a vehicle with velocity D gain ``vel_d_acc``, attitude lag ``attitude_time_constant``
        and linear drag ``drag``."""
        return cls(ff=1.0 + vel_d_acc, jerk=attitude_time_constant, drag=drag, **kw)


def reference_step(p_r: np.ndarray, v_r: np.ndarray, u: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray]:
    """r(k+1) of model (1) under u(k)."""
    return p_r + T * v_r, v_r + T * u


def anchor(p_r: np.ndarray, v_r: np.ndarray, p: np.ndarray, v: np.ndarray, radius: float
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R3): project p_r onto the ball of ``radius`` around p, and v_r around v.

    Returns (p_r, v_r, pulled) with pulled a boolean per agent (True where
    the reference had to be moved).
    """
    def project(x, c):
        gap = x - c
        norm = np.linalg.norm(gap, axis=-1, keepdims=True)
        over = norm > radius
        scale = np.where(over, radius / np.maximum(norm, 1e-300), 1.0)
        return c + gap * scale, over[..., 0]
    p_out, pp = project(np.asarray(p_r, dtype=float), np.asarray(p, dtype=float))
    v_out, pv = project(np.asarray(v_r, dtype=float), np.asarray(v, dtype=float))
    return p_out, v_out, pp | pv


def formation_jerk(ha_prev: np.ndarray, ha: np.ndarray, ha_next: np.ndarray, T: float, shift: float) -> np.ndarray:
    """The formation's jerk at t_k + T/2 + shift, the time (R2) needs it at.

    h_ia(k) is the acceleration at t_k + T (model (1)), so (h_ia(k) - h_ia(k-1)) / T
    is the jerk at t_k + T/2 and (h_ia(k+1) - h_ia(k)) / T the jerk at t_k + 3T/2;
    the shift interpolates between them (extrapolates beyond T).
    """
    back = (ha - ha_prev) / T
    return back + (shift / T) * ((ha_next - ha) / T - back)


def tracking_setpoint(p_r: np.ndarray, v_r: np.ndarray, u: np.ndarray, j: np.ndarray, p: np.ndarray,
                      integral: np.ndarray, T: float, tr: Tracking, v: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R1), (R2): the velocity and acceleration setpoints that make the vehicle track r.

    ``v`` is the measured velocity: with ``tr.kv`` > 0, (R1) adds kv (v_r(t_k + s) - v), the velocity
    error at the instant the position error is taken, v_r(t_k + s) = v_r + (s - T/2) a_m.

    ``j`` is the formation's jerk at t_k + T/2 + shift (:func:`formation_jerk`).
    ``integral`` is the running sum of T (p_r - p), bounded so the integral
    term adds at most ``tr.i_max``; the updated sum is returned.
    Returns (v_sp, a_ff, integral).

    The setpoints are held from t_k to t_k + T, so every feed-forward term
    is taken at the middle of the hold, t_k + T/2, led by the shift s. In
    model (1) v_r(k) is the velocity at t_k + T/2 (p_r moves by T v_r) and
    u(k) the acceleration at t_k + T (v_r moves by T u). Hence (R0):

        a_m = u - (T/2) j          acceleration at t_k + T/2
        a_s = u + (s - T/2) j      acceleration at t_k + T/2 + s
        e   = p_r + s v_r + (s^2 - s T)/2 u - p      (the point r(t_k + s))
    """
    s = tr.shift
    a_m = u - (0.5 * T) * j
    a_s = u + (s - 0.5 * T) * j
    err = p_r + s * v_r + (0.5 * s * (s - T)) * u - p
    if tr.ki > 0:
        lim = tr.i_max / tr.ki
        integral = np.clip(integral + T * err, -lim, lim)
    v_sp = v_r + (tr.lead + s) * a_m + tr.kp * err + tr.ki * integral
    if tr.kv > 0 and v is not None:
        v_sp = v_sp + tr.kv * (v_r + (s - 0.5 * T) * a_m - v)
    return v_sp, tr.ff * a_s + tr.jerk * j + tr.drag * (v_r + s * a_m + tr.jerk * a_s), integral
