"""The realistic vehicle model: a multirotor as PX4 v1.16 flies it in OFFBOARD.

:class:`Multirotor` takes a velocity + acceleration feed-forward setpoint
(position NaN) once per control period T and runs the velocity PID of
``PositionControl::_velocityControl`` (mc_pos_control, PositionControl.cpp)
with its anti-windup, tilt and thrust limits, followed by a first-order lag
of the real acceleration behind the commanded one (attitude / thrust-vector
response), integrated with ``substeps`` fine steps inside each period while
the setpoint is held (zero-order hold). ``measure`` returns what motion
capture + the estimator would report: delayed, noisy position and velocity.
Vectorised over N agents and D axes (D = 2 or 3); numpy and pydantic only,
no IO and no clocks (time is the number of steps taken).

:func:`linear_axis` is the same model without its limits, for one axis: the
fine-step matrices of the state [p, v, a, integrator, vdot, v_prev] and the
measurement taps, from which the stability check (companion.core.vehicle_loop)
builds the closed loop of the swarm with the vehicle inside.

Frame: axes 0 and 1 are horizontal; for D == 3 axis 2 is vertical and points
*up*. (PX4 works in NED; the model flips the vertical sign internally, which
is all that matters because the law is symmetric about the vertical axis.)
For D == 2 the altitude is assumed held perfectly (vertical thrust equals
hover thrust, so the horizontal acceleration is g * tan(tilt)).

Used by the flight daemon's ``sim`` vehicle, the simulator (sim_harness) and
the stability check; see docs/plants.md for equations, parameter provenance
and the calibration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

__all__ = [
    "GRAVITY",
    "MultirotorParams",
    "Multirotor",
    "AxisModel",
    "linear_axis",
    "as_state",
    "measurement_taps",
    "AXIS_STATE",
]

#: CONSTANTS_ONE_G in PX4 (lib/geo/geo.h).
GRAVITY = 9.80665


def as_state(x, name: str) -> np.ndarray:
    """``x`` as a float array of shape (N, 2|3), or ValueError naming it."""
    a = np.array(x, dtype=float)
    if a.ndim != 2 or a.shape[1] not in (2, 3):
        raise ValueError(f"{name} must have shape (N, 2|3), got {a.shape}")
    return a


# --------------------------------------------------------------------------
# Multirotor under PX4 offboard velocity control
# --------------------------------------------------------------------------


class MultirotorParams(BaseModel):
    """Parameters of :class:`Multirotor`; defaults are stock PX4 v1.16.

    The gains come from mc_pos_control's multicopter_position_control_gain_params.yaml,
    the limits from multicopter_position_control_limits_params.yaml and
    multicopter_position_control_params.yaml. ``attitude_time_constant`` is
    not a PX4 parameter: it is calibrated so that the model's velocity lags
    a commanded step by ~0.7 s as measured on PX4 v1.16 SITL (SIH).
    """

    model_config = ConfigDict(extra="forbid")

    # velocity PID (horizontal)
    vel_p_acc: float = Field(1.8, gt=0, description="Horizontal velocity P gain, (m/s^2)/(m/s). PX4: MPC_XY_VEL_P_ACC.")
    vel_i_acc: float = Field(0.4, ge=0, description="Horizontal velocity I gain, (m/s^2)/m. PX4: MPC_XY_VEL_I_ACC.")
    vel_d_acc: float = Field(0.2, ge=0, description="Horizontal velocity D gain on the measured velocity derivative, (m/s^2)/(m/s^2). PX4: MPC_XY_VEL_D_ACC.")
    # velocity PID (vertical, used when D == 3)
    z_vel_p_acc: float = Field(4.0, gt=0, description="Vertical velocity P gain. PX4: MPC_Z_VEL_P_ACC.")
    z_vel_i_acc: float = Field(2.0, ge=0, description="Vertical velocity I gain. PX4: MPC_Z_VEL_I_ACC.")
    z_vel_d_acc: float = Field(0.0, ge=0, description="Vertical velocity D gain. PX4: MPC_Z_VEL_D_ACC.")
    veld_lp: float = Field(5.0, ge=0, description="Cut-off (Hz) of the low-pass on the velocity derivative used by the D term; 0 = unfiltered. PX4: MPC_VELD_LP.")
    # limits
    tilt_max_deg: float = Field(45.0, gt=0, lt=90, description="Maximum tilt of the thrust vector (deg); bounds horizontal acceleration to g*tan(tilt). PX4: MPC_TILTMAX_AIR.")
    acc_hor_max: float | None = Field(
        None,
        gt=0,
        description=(
            "Extra bound (m/s^2) on the norm of the horizontal acceleration setpoint. None = stock PX4 v1.16: "
            "in OFFBOARD the trajectory_setpoint goes straight to PositionControl, whose only horizontal "
            "acceleration bound is the tilt limit MPC_TILTMAX_AIR (g*tan(45 deg) = 9.81 m/s^2) and the thrust "
            "limits MPC_THR_MAX / MPC_THR_XY_MARG. MPC_ACC_HOR_MAX (default 5 m/s^2) is used only by Position "
            "mode (MPC_POS_MODE 0) and is NOT applied in OFFBOARD."
        ),
    )
    vel_max: float = Field(12.0, gt=0, description="Maximum horizontal velocity setpoint norm (m/s). PX4: MPC_XY_VEL_MAX.")
    z_vel_max_up: float = Field(3.0, gt=0, description="Maximum climb velocity setpoint (m/s). PX4: MPC_Z_VEL_MAX_UP.")
    z_vel_max_dn: float = Field(1.5, gt=0, description="Maximum descent velocity setpoint (m/s). PX4: MPC_Z_VEL_MAX_DN.")
    hover_thrust: float = Field(0.5, gt=0, lt=1, description="Normalised thrust that balances gravity (assumed exact, i.e. perfect hover-thrust estimate). PX4: MPC_THR_HOVER.")
    thr_min: float = Field(0.12, ge=0, lt=1, description="Minimum collective thrust in flight (normalised). PX4: MPC_THR_MIN.")
    thr_max: float = Field(1.0, gt=0, le=1, description="Maximum collective thrust (normalised). PX4: MPC_THR_MAX.")
    thr_xy_margin: float = Field(0.3, ge=0, le=0.5, description="Horizontal thrust kept when vertical thrust saturates (normalised). PX4: MPC_THR_XY_MARG.")
    # plant response (not a PX4 parameter)
    attitude_time_constant: float = Field(
        0.26,
        ge=0,
        description=(
            "Time constant (s) of the first-order lag of the real acceleration behind the commanded one: lumps the "
            "attitude/rate loops (MC_ROLL_P, MC_PITCH_P, MC_*RATE_*), motor response and estimator delay. "
            "Calibrated so the velocity reaches 63 % of a 1 m/s step in ~0.7 s, as measured on PX4 v1.16 SITL (SIH)."
        ),
    )
    drag: float = Field(
        0.0,
        ge=0,
        le=10,
        description=(
            "Linear aerodynamic drag per unit mass (1/s): the airframe adds -drag * v to the acceleration, which "
            "PX4's velocity loop does not know of (its integral takes it out only at a constant velocity). "
            "Not a PX4 parameter. PX4 SIH: SIH_KDV / SIH_MASS = 1.0 / 1.0 (simulator_sih, sih.cpp: Fa = -KDV v)."
        ),
    )
    substeps: int = Field(10, ge=1, description="Fine integration steps per control period T; the PX4 controller runs once per fine step (PX4 runs at the vehicle_local_position rate, ~100-250 Hz).")
    # measurement
    mocap_noise_std: float = Field(0.0005, ge=0, description="Std (m) of the gaussian noise on measured position, per axis; 0.5 mm as the paper's OptiTrack.")
    mocap_latency: float = Field(0.005, ge=0, description="Latency (s) of measured position and velocity; 5 ms as the paper.")
    velocity_noise_std: float = Field(0.005, ge=0, description="Std (m/s) of the gaussian noise on the estimator's velocity, per axis (EKF2 local velocity with mocap fusion).")

    @property
    def acc_hor_limit(self) -> float:
        """The horizontal acceleration bound the model applies (m/s^2), at hover thrust."""
        tilt = GRAVITY * math.tan(math.radians(self.tilt_max_deg))
        return tilt if self.acc_hor_max is None else min(tilt, self.acc_hor_max)


class Multirotor:
    """N multirotors under PX4 v1.16 OFFBOARD velocity control with acceleration feed-forward.

    Per fine step dt = T / substeps, with the setpoint held over T:

    1. PX4 ``_velocityControl``: acc_sp = a_ff + P (v_sp - v) + I_int - D vdot,
       vdot being the low-passed derivative of the velocity (MPC_VELD_LP),
       then ``_accelerationControl`` (thrust direction from (-a_x, -a_y, g),
       tilt-limited to MPC_TILTMAX_AIR; collective from the vertical demand),
       vertical-priority thrust saturation with horizontal margin, vertical
       anti-windup and horizontal tracking anti-windup (gain 2/P), integrator
       update, vertical integral limited to +-g.
    2. The commanded acceleration a_cmd = g/hover * thrust + gravity drives a
       first-order lag a' = (a_cmd - a) / tau, integrated exactly together
       with p and v over dt (a_cmd held); the airframe's linear drag
       v' = a - drag v is added to p and v by one explicit step of dt
       (drag dt = 0.005 at the defaults: second-order terms below 1e-5).

    The controller sees the true velocity (the estimator is assumed fast);
    latency and noise appear only in :meth:`measure`.
    """

    def __init__(self, params: MultirotorParams | None = None, T: float = 0.02, n_agents: int = 1, dim: int = 2) -> None:
        self.params = MultirotorParams() if params is None else params
        if not (T > 0 and math.isfinite(T)):
            raise ValueError(f"T must be a positive finite period, got {T!r}")
        if dim not in (2, 3):
            raise ValueError(f"dim must be 2 or 3, got {dim!r}")
        if n_agents < 1:
            raise ValueError(f"n_agents must be >= 1, got {n_agents!r}")
        self.T = float(T)
        self.n = int(n_agents)
        self.dim = int(dim)
        self.dt = self.T / self.params.substeps
        pr = self.params
        self._gain_p = np.array([pr.vel_p_acc, pr.vel_p_acc, pr.z_vel_p_acc])
        self._gain_i = np.array([pr.vel_i_acc, pr.vel_i_acc, pr.z_vel_i_acc])
        self._gain_d = np.array([pr.vel_d_acc, pr.vel_d_acc, pr.z_vel_d_acc])
        self._tilt = math.radians(pr.tilt_max_deg)
        # history length (fine steps) needed to read the delayed state
        self._hist_len = int(math.ceil(pr.mocap_latency / self.dt)) + 2
        self.reset(np.zeros((self.n, self.dim)), np.zeros((self.n, self.dim)))

    # -- state ------------------------------------------------------------

    def reset(self, p0, v0) -> None:
        """Start at rest-acceleration with positions p0 and velocities v0, shape (N, D)."""
        p0 = as_state(p0, "p0")
        v0 = np.asarray(v0, dtype=float)
        if p0.shape != (self.n, self.dim) or v0.shape != p0.shape:
            raise ValueError(f"p0 and v0 must have shape {(self.n, self.dim)}, got {p0.shape}, {v0.shape}")
        # internal state is 3-D, PX4 NED-like (column 2 points down)
        self._p = self._to_ned(p0)
        self._v = self._to_ned(v0)
        self._a = np.zeros((self.n, 3))
        self._vel_int = np.zeros((self.n, 3))
        self._vel_prev = self._v.copy()
        self._vel_dot = np.zeros((self.n, 3))
        self._acc_sp = np.zeros((self.n, 3))
        self._thr_sp = np.zeros((self.n, 3))
        self._thr_sp[:, 2] = -self.params.hover_thrust
        self.fine_steps = 0
        self._hist_p = [self._p.copy()]
        self._hist_v = [self._v.copy()]

    def set_integrator(self, value) -> None:
        """Set the velocity-PID integral (m/s^2, shape (N, D)), e.g. to what balances a known drag."""
        value = np.asarray(value, dtype=float)
        if value.shape != (self.n, self.dim):
            raise ValueError(f"integrator must have shape {(self.n, self.dim)}, got {value.shape}")
        self._vel_int = self._to_ned(value)

    @property
    def t(self) -> float:
        """Simulated time since reset (s)."""
        return self.fine_steps * self.dt

    @property
    def p(self) -> np.ndarray:
        """True positions, shape (N, D)."""
        return self._from_ned(self._p)

    @property
    def v(self) -> np.ndarray:
        """True velocities, shape (N, D)."""
        return self._from_ned(self._v)

    @property
    def a(self) -> np.ndarray:
        """True accelerations, shape (N, D)."""
        return self._from_ned(self._a)

    @property
    def acc_setpoint(self) -> np.ndarray:
        """Last PX4 acceleration setpoint (PID + feed-forward, before the tilt limit), shape (N, D)."""
        return self._from_ned(self._acc_sp)

    @property
    def integrator(self) -> np.ndarray:
        """Velocity-PID integral (m/s^2), shape (N, D)."""
        return self._from_ned(self._vel_int)

    def _to_ned(self, x: np.ndarray) -> np.ndarray:
        out = np.zeros((x.shape[0], 3))
        out[:, : self.dim] = x
        if self.dim == 3:
            out[:, 2] = 0.0 - out[:, 2]  # flip up <-> down without producing -0.0
        return out

    def _from_ned(self, x: np.ndarray) -> np.ndarray:
        out = x[:, : self.dim].copy()
        if self.dim == 3:
            out[:, 2] = 0.0 - out[:, 2]  # flip up <-> down without producing -0.0
        return out

    # -- dynamics ---------------------------------------------------------

    def step(self, v_sp, a_ff=None) -> None:
        """Advance one period T holding the setpoint (v_sp, a_ff), each shape (N, D).

        ``a_ff`` None means no acceleration feed-forward (PX4: NaN acceleration).
        """
        v_sp = np.asarray(v_sp, dtype=float)
        if v_sp.shape != (self.n, self.dim):
            raise ValueError(f"v_sp must have shape {(self.n, self.dim)}, got {v_sp.shape}")
        a_ff = np.zeros_like(v_sp) if a_ff is None else np.asarray(a_ff, dtype=float)
        if a_ff.shape != v_sp.shape:
            raise ValueError(f"a_ff must have shape {v_sp.shape}, got {a_ff.shape}")
        vel_sp = self._constrain_velocity(self._to_ned(v_sp))
        acc_ff = self._to_ned(a_ff)
        for _ in range(self.params.substeps):
            a_cmd = self._velocity_control(vel_sp, acc_ff)
            self._integrate(a_cmd)
            self.fine_steps += 1
            self._hist_p.append(self._p.copy())
            self._hist_v.append(self._v.copy())
        del self._hist_p[: -self._hist_len]
        del self._hist_v[: -self._hist_len]

    def _constrain_velocity(self, vel_sp: np.ndarray) -> np.ndarray:
        """PositionControl::_positionControl with NaN position: xy norm <= MPC_XY_VEL_MAX, z in [-up, down]."""
        pr = self.params
        out = vel_sp.copy()
        norm = np.linalg.norm(out[:, :2], axis=1)
        scale = np.where(norm > pr.vel_max, pr.vel_max / np.maximum(norm, 1e-12), 1.0)
        out[:, :2] *= scale[:, None]
        if self.dim == 3:
            out[:, 2] = np.clip(out[:, 2], -pr.z_vel_max_up, pr.z_vel_max_dn)
        return out

    def _velocity_derivative(self) -> np.ndarray:
        """BlockDerivative (controllib) with BlockLowPass at MPC_VELD_LP."""
        raw = (self._v - self._vel_prev) / self.dt
        self._vel_prev = self._v  # _integrate makes a new _v each fine step, never writes into it
        fc = self.params.veld_lp
        if fc <= 0:
            self._vel_dot = raw
        else:
            b = 2.0 * math.pi * fc * self.dt
            alpha = b / (1.0 + b)
            self._vel_dot = alpha * raw + (1.0 - alpha) * self._vel_dot
        return self._vel_dot

    # The two controllers below run ten times a tick for every agent of a simulation: they are written column by
    # column (hypot, minimum/maximum) rather than with norm/clip/stack, whose per-call cost on (N, 3) arrays was
    # most of a fine step (86 -> 60 us per fine step for 4 agents, the same numbers to 1e-13).

    def _velocity_control(self, vel_sp: np.ndarray, acc_ff: np.ndarray) -> np.ndarray:
        """One PX4 PositionControl::_velocityControl(dt); returns the commanded acceleration (NED)."""
        pr = self.params
        g, h, dt = GRAVITY, pr.hover_thrust, self.dt
        vel_dot = self._velocity_derivative()

        vi = self._vel_int
        vi[:, 2] = np.minimum(np.maximum(vi[:, 2], -g), g)
        vel_error = vel_sp - self._v
        acc_sp = acc_ff + vel_error * self._gain_p + vi - vel_dot * self._gain_d
        if self.dim == 2:
            vel_error[:, 2] = 0.0
            acc_sp[:, 2] = 0.0
        if pr.acc_hor_max is not None:  # not in stock PX4 offboard; optional extra clamp
            n_xy = np.hypot(acc_sp[:, 0], acc_sp[:, 1])
            s = np.where(n_xy > pr.acc_hor_max, pr.acc_hor_max / np.maximum(n_xy, 1e-12), 1.0)
            acc_sp[:, :2] *= s[:, None]
        self._acc_sp = acc_sp

        thr_sp = self._acceleration_control(acc_sp)

        # integrator anti-windup in vertical direction
        tz, ez = thr_sp[:, 2], vel_error[:, 2]
        stuck = ((tz >= -pr.thr_min) & (ez >= 0.0)) | ((tz <= -pr.thr_max) & (ez <= 0.0))
        vel_error[stuck, 2] = 0.0

        # prioritise vertical control while keeping a horizontal margin
        thr_xy_norm = np.hypot(thr_sp[:, 0], thr_sp[:, 1])
        thr_max_sq = pr.thr_max**2
        allocated_xy = np.minimum(thr_xy_norm, pr.thr_xy_margin)
        thr_sp[:, 2] = np.maximum(thr_sp[:, 2], -np.sqrt(thr_max_sq - allocated_xy**2))
        thr_max_xy = np.sqrt(np.maximum(thr_max_sq - thr_sp[:, 2] ** 2, 0.0))
        sat = thr_xy_norm > thr_max_xy
        if sat.any():
            thr_sp[sat, :2] *= (thr_max_xy[sat] / thr_xy_norm[sat])[:, None]

        # tracking anti-windup in horizontal direction (Rundqwist 1990), only while saturated
        produced = thr_sp[:, :2] * (g / h)
        acc_xy = acc_sp[:, :2]
        saturated = np.hypot(acc_xy[:, 0], acc_xy[:, 1]) > np.hypot(produced[:, 0], produced[:, 1])
        if saturated.any():
            vel_error[saturated, :2] -= (2.0 / self._gain_p[0]) * (acc_xy[saturated] - produced[saturated])

        vi += vel_error * self._gain_i * dt
        self._thr_sp = thr_sp

        a_cmd = thr_sp * (g / h)
        a_cmd[:, 2] += g
        if self.dim == 2:
            a_cmd[:, 2] = 0.0
        return a_cmd

    def _acceleration_control(self, acc_sp: np.ndarray) -> np.ndarray:
        """PositionControl::_accelerationControl with MPC_ACC_DECOUPLE = 1 (default) and ControlMath::limitTilt.

        body_z is (-ax, -ay, g) normalised, tilted back towards world z until its angle is at most the tilt max:
        its horizontal part keeps the direction of (-ax, -ay), with length sin(angle), and its z is cos(angle).
        """
        pr = self.params
        g, h = GRAVITY, pr.hover_thrust
        ax, ay = acc_sp[:, 0], acc_sp[:, 1]
        xy = np.hypot(ax, ay)
        norm = np.sqrt(xy * xy + g * g)  # |(-ax, -ay, g)|
        angle = np.minimum(np.arccos(np.minimum(g / norm, 1.0)), self._tilt)
        flat = xy < 1e-7 * norm  # no horizontal direction: PX4 takes x
        safe = np.where(flat, 1.0, xy)
        rx = np.where(flat, 1.0, -ax / safe)
        ry = np.where(flat, 0.0, -ay / safe)
        sin_a, cos_a = np.sin(angle), np.cos(angle)
        collective = np.minimum((acc_sp[:, 2] * (h / g) - h) / cos_a, -pr.thr_min)
        out = np.empty_like(acc_sp)
        out[:, 0] = sin_a * rx * collective
        out[:, 1] = sin_a * ry * collective
        out[:, 2] = cos_a * collective
        return out

    def _integrate(self, a_cmd: np.ndarray) -> None:
        """Exact integration over dt of p' = v, v' = a, a' = (a_cmd - a)/tau with a_cmd held."""
        dt, tau = self.dt, self.params.attitude_time_constant
        p, v, a = self._p, self._v, self._a
        if tau <= 0.0:
            self._p = p + v * dt + 0.5 * a_cmd * dt**2
            self._v = v + a_cmd * dt
            self._a = a_cmd.copy()
            self._drag(v)
            return
        e = math.exp(-dt / tau)
        d = a - a_cmd
        self._p = p + v * dt + 0.5 * a_cmd * dt**2 + d * tau * (dt - tau * (1.0 - e))
        self._v = v + a_cmd * dt + d * tau * (1.0 - e)
        self._a = a_cmd + d * e
        self._drag(v)

    def _drag(self, v: np.ndarray) -> None:
        """The airframe's drag over dt from the velocity at the step's start: v' = a - drag v (a 2-D plant's
        vertical velocity is zero throughout, so its vertical state stays zero)."""
        kd = self.params.drag
        if kd > 0.0:
            dt = self.dt
            self._p = self._p - (0.5 * kd * dt * dt) * v
            self._v = self._v - (kd * dt) * v

    # -- measurement ------------------------------------------------------

    def _delayed(self, hist: list[np.ndarray]) -> np.ndarray:
        """State mocap_latency ago, linearly interpolated between fine steps (clamped to the oldest kept)."""
        (i0, w0), (i1, w1) = measurement_taps(self.params.mocap_latency, self.dt)
        last = len(hist) - 1
        return w0 * hist[max(last - i0, 0)] + w1 * hist[max(last - i1, 0)]

    def measure(self, rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(p_meas, v_meas), shape (N, D): the state mocap_latency ago plus gaussian noise.

        ``rng`` may be None only when both noise levels are zero.
        """
        pr = self.params
        p = self._from_ned(self._delayed(self._hist_p))
        v = self._from_ned(self._delayed(self._hist_v))
        if pr.mocap_noise_std > 0 or pr.velocity_noise_std > 0:
            if rng is None:
                raise ValueError("measure() needs an rng when noise is enabled")
            if pr.mocap_noise_std > 0:
                p = p + rng.normal(0.0, pr.mocap_noise_std, size=p.shape)
            if pr.velocity_noise_std > 0:
                v = v + rng.normal(0.0, pr.velocity_noise_std, size=v.shape)
        return p, v


def measurement_taps(latency: float, dt: float) -> tuple[tuple[int, float], tuple[int, float]]:
    """What :meth:`Multirotor.measure` reads: ((i0, w0), (i0 + 1, w1)), the state i fine steps ago with weight w.

    The latency is lag = latency / dt fine steps; the measurement interpolates
    linearly between the states floor(lag) and floor(lag) + 1 fine steps ago
    (w1 = 0 when lag is a whole number, to 1e-9).
    """
    lag_steps = latency / dt
    i0 = int(math.floor(lag_steps + 1e-9))
    frac = lag_steps - i0
    if frac < 1e-9:
        frac = 0.0
    return (i0, 1.0 - frac), (i0 + 1, frac)


# --------------------------------------------------------------------------
# Linearisation: one axis, no limit active
# --------------------------------------------------------------------------

#: Names of the per-axis state of :class:`AxisModel`, in order.
AXIS_STATE = ("p", "v", "a", "integrator", "vel_dot", "vel_prev")


@dataclass(frozen=True)
class AxisModel:
    """:class:`Multirotor` along one axis while no limit is active, as linear maps.

    State x = [p, v, a, integrator, vdot, v_prev] (``AXIS_STATE``: position,
    velocity, acceleration, the velocity-PID integral, the low-passed velocity
    derivative of the D term and the velocity one fine step ago), input
    w = [v_sp, a_ff] held over the period. One fine step dt = T / substeps is

        vdot'  = alpha (v - v_prev) / dt + (1 - alpha) vdot,   v_prev' = v
        a_cmd  = a_ff + P (v_sp - v) + integrator - D vdot'
        integrator' = integrator + I dt (v_sp - v)
        [p, v, a]'  = exact solution over dt of p' = v, v' = a, a' = (a_cmd - a) / tau,
                      then p' -= drag dt^2 v / 2, v' -= drag dt v (the airframe's drag)

    i.e. x' = F x + G w; one period is ``substeps`` of them. Linear because
    nothing saturates: the velocity setpoint is inside ``vel_max``, the
    acceleration inside the tilt limit (and ``acc_hor_max``), the thrust
    inside its limits (so the anti-windup is off), and for a 3-D vehicle
    the vertical acceleration is near zero (the horizontal thrust is
    scaled by 1 - a_z / g, here taken as 1). With an I gain of 0 the
    integrator is held at zero (as it stays from a reset) instead of being
    a free state.

    ``taps`` says what :meth:`Multirotor.measure` returns at the end of a
    period: sum over (i, w) of w times the state i fine steps before it.
    """

    F: np.ndarray
    G: np.ndarray
    substeps: int
    dt: float
    taps: tuple[tuple[int, float], ...]

    def advance(self, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """(F^steps, sum_{i < steps} F^(steps - 1 - i) G): the state after ``steps`` fine steps is Fn x + Gn w."""
        Fn = np.eye(self.F.shape[0])
        Gn = np.zeros_like(self.G)
        for _ in range(steps):
            Fn, Gn = self.F @ Fn, self.F @ Gn + self.G
        return Fn, Gn

    def period(self) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) of one control period: x(k+1) = A x(k) + B w(k)."""
        return self.advance(self.substeps)


def linear_axis(params: MultirotorParams | None = None, T: float = 0.02, vertical: bool = False) -> AxisModel:
    """The per-axis linear model of ``Multirotor(params, T)`` (horizontal, or the vertical axis' gains)."""
    pr = MultirotorParams() if params is None else params
    if not (T > 0 and math.isfinite(T)):
        raise ValueError(f"T must be a positive finite period, got {T!r}")
    dt = T / pr.substeps  # as Multirotor computes it, so the taps agree to the last bit
    if vertical:
        kp, ki, kd = pr.z_vel_p_acc, pr.z_vel_i_acc, pr.z_vel_d_acc
    else:
        kp, ki, kd = pr.vel_p_acc, pr.vel_i_acc, pr.vel_d_acc
    if pr.veld_lp <= 0:
        alpha = 1.0
    else:
        b = 2.0 * math.pi * pr.veld_lp * dt
        alpha = b / (1.0 + b)
    P, V, A, I, VD, VP = range(6)
    # the controller: vdot', v_prev', integrator' and a_cmd as linear functions of (x, w)
    ctl = np.zeros((6, 6))   # rows: next vdot, v_prev, integrator (others filled below)
    ctl_w = np.zeros((6, 2))
    ctl[VD, V], ctl[VD, VP], ctl[VD, VD] = alpha / dt, -alpha / dt, 1.0 - alpha
    ctl[VP, V] = 1.0
    # with I = 0 the integral starts at zero and never moves: hold it at zero rather than keep a free
    # integrator (an eigenvalue 1 that no trajectory of the vehicle excites)
    ctl[I, I], ctl[I, V], ctl_w[I, 0] = (1.0 if ki > 0 else 0.0), -ki * dt, ki * dt
    acmd = np.zeros(6)
    acmd[V], acmd[I] = -kp, 1.0
    acmd = acmd - kd * ctl[VD]
    acmd_w = np.array([kp, 1.0])
    # the lag: [p, v, a]' = M [p, v, a] + m a_cmd, exactly over dt
    tau = pr.attitude_time_constant
    if tau <= 0.0:
        M = np.array([[1.0, dt, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
        m = np.array([0.5 * dt * dt, dt, 1.0])
    else:
        e = math.exp(-dt / tau)
        c_p, c_v = tau * (dt - tau * (1.0 - e)), tau * (1.0 - e)
        M = np.array([[1.0, dt, c_p], [0.0, 1.0, c_v], [0.0, 0.0, e]])
        m = np.array([0.5 * dt * dt - c_p, dt - c_v, 1.0 - e])
    # the airframe's drag, one explicit step as Multirotor._drag: p -= drag dt^2 / 2 v, v -= drag dt v
    M[0, 1] -= 0.5 * pr.drag * dt * dt
    M[1, 1] -= pr.drag * dt
    F = np.zeros((6, 6))
    G = np.zeros((6, 2))
    F[:3, :3] = M
    F[:3] += np.outer(m, acmd)
    G[:3] = np.outer(m, acmd_w)
    F[3:] = ctl[3:]
    G[3:] = ctl_w[3:]
    return AxisModel(F=F, G=G, substeps=pr.substeps, dt=dt, taps=measurement_taps(pr.mocap_latency, dt))
