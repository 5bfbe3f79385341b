"""The ``swarm.yaml`` schema (pydantic v2) and its loader.

One file describes the whole swarm; every daemon (``companion --id N``) and
the simulator read the same file. Unknown keys are errors, and every error
names the file, the line, the key path and what was expected, e.g.::

    swarm.yaml:14: gains.k21: expected a number, got 'fast'

Units: seconds, metres, m/s, m/s^2; positions are ENU (x east, y north, z up)
unless a section says otherwise. Agent ids are the paper's 1-based ids.
See docs/config.md for every key.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal, Union

import yaml
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError

from .models.multirotor import MultirotorParams


class ConfigError(Exception):
    """A config that cannot be used; ``lines`` holds one message per problem."""

    def __init__(self, lines: list[str]):
        self.lines = lines
        super().__init__("\n".join(lines))

    def first(self) -> str:
        more = len(self.lines) - 1
        return self.lines[0] + (f" (and {more} more problem{'s' * (more > 1)}: "
                                f"'companion config check FILE' lists all)" if more else "")


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]
AgentId = Annotated[int, Field(ge=1, le=65535)]


def _yaml_off(value: Any) -> Any:
    """YAML 1.1 reads a bare ``off`` (also ``no``, ``false``) as false: take it as the word meant."""
    return "off" if value is False else value


ClockSyncCheck = Annotated[Literal["auto", "chrony", "adjtimex", "off"], BeforeValidator(_yaml_off)]


# ----------------------------------------------------------------- control


class GainsConfig(Strict):
    """K1 = [k11, k12], K2 = [k21, k22] of protocol (5)."""

    k11: Finite = Field(description="position gain on the agent's own formation error")
    k12: Finite = Field(description="velocity gain on the agent's own formation error")
    k21: Finite = Field(description="position gain on the relative error to neighbours")
    k22: Finite = Field(description="velocity gain on the relative error to neighbours")


class InitialState(Strict):
    """Initial position and velocity for simulation (one value per axis)."""

    p: list[Finite]
    v: list[Finite]


class AgentVehicle(Strict):
    """Per-agent overrides of the ``vehicle`` section."""

    driver: Literal["sim", "mavsdk"] | None = None
    connection: str | None = Field(None, description="MAVLink connection for this agent, e.g. udpin://0.0.0.0:14541")
    system_id: int | None = Field(None, ge=1, le=255,
                                  description="the autopilot's MAVLink system id (informational; not checked yet)")
    origin: list[Finite] | None = Field(
        None, description="ENU position (m) of this vehicle's local-frame origin in the swarm frame; "
                          "with mocap.driver: vehicle (e.g. PX4 SITL instances that each start at their own origin)")


class AgentMocap(Strict):
    """Per-agent motion-capture settings."""

    rigid_body: Annotated[int, Field(ge=0)] | Annotated[str, Field(min_length=1)] | None = Field(
        None, description="this agent's body in the mocap bridge's source (docs/mocap_bridge.md): motioncapture: "
                          "the rigid body's name (a number means the name that number spells; default: the agent's "
                          "name, else its id); px4-sitl: the PX4 instance's MAVLink system id (default: "
                          "vehicle.system_id, else the agent id); the daemon reads <prefix>/mocap/<agent id>")


class AgentConfig(Strict):
    id: AgentId = Field(description="the paper's agent index i (1..N)")
    name: str | None = Field(None, description="a human name, e.g. uav1")
    initial: InitialState | None = Field(None, description="initial state x_i(0) for simulation")
    vehicle: AgentVehicle = AgentVehicle()
    mocap: AgentMocap = AgentMocap()


# --------------------------------------------------------------- formation


class _FormationBase(Strict):
    sampling: Literal["exact", "literal"] = Field(
        "exact",
        description="exact: h_v(k) = (h_p(k+1) - h_p(k)) / T so (10) holds exactly; "
                    "literal: h_v = analytic derivative, as the paper writes it (breaks (10))",
    )
    assign: Literal["none", "auto"] = Field(
        "none",
        description="none: agent i takes slot i (the paper's order); auto: at START the ground assigns the slots by "
                    "minimum sum of squared distances from where the agents hover to the slots at the formation's "
                    "start, so that the way in does not cross (docs/daemon.md); the whole formation only, not a "
                    "sequence step",
    )
    entry: NonNeg = Field(
        0.0,
        description="s: > 0: at START the formation begins where the agents hover (the ground sends those positions "
                    "in the START) and blends into the shape over this long, so the way in is h itself and the "
                    "entry check sees the paths flown; 0: the formation starts on the shape (the paper's). The "
                    "whole formation only, not a sequence step",
    )


class CircleFormation(_FormationBase):
    """The paper's circle: h_i = r [cos(w t + phi_i), sin(w t + phi_i)]."""

    type: Literal["circle"]
    radius: Positive
    omega: Finite = Field(description="angular rate w, rad/s")
    phases: list[Finite] | None = Field(None, description="phi_i in rad; default 2 pi (i - 1) / N")
    center: list[Finite] | None = None


class PolygonFormation(_FormationBase):
    """A regular polygon of circumradius ``radius``, rotating at ``rotation_rate``."""

    type: Literal["polygon"]
    radius: Positive
    rotation_rate: Finite = 0.0
    phase: Finite = 0.0
    center: list[Finite] | None = None


class LineFormation(_FormationBase):
    type: Literal["line"]
    spacing: Positive
    heading_deg: Finite = 0.0
    rotation_rate: Finite = 0.0


class WedgeFormation(_FormationBase):
    type: Literal["wedge"]
    spacing: Positive
    angle_deg: Annotated[float, Field(gt=0, lt=180)] = 90.0
    heading_deg: Finite = 0.0
    rotation_rate: Finite = 0.0


class OffsetsFormation(_FormationBase):
    """Fixed offsets, one [x, y(, z)] per agent in id order, optionally rotating."""

    type: Literal["offsets"]
    offsets: list[list[Finite]]
    rotation_rate: Finite = 0.0


Shape = Annotated[
    Union[CircleFormation, PolygonFormation, LineFormation, WedgeFormation, OffsetsFormation],
    Field(discriminator="type"),
]


class SequenceStep(Strict):
    start: NonNeg = Field(description="time (s) from the formation epoch at which this shape is reached")
    shape: Shape


class SequenceFormation(_FormationBase):
    """A timed sequence of shapes with smooth (C2) transitions: a formation change in flight."""

    type: Literal["sequence"]
    transition: Positive = Field(2.0, description="blend duration in seconds")
    steps: list[SequenceStep] = Field(min_length=1)


FormationConfig = Annotated[
    Union[CircleFormation, PolygonFormation, LineFormation, WedgeFormation, OffsetsFormation, SequenceFormation],
    Field(discriminator="type"),
]


# ---------------------------------------------------------------- topology


class GraphConfig(Strict):
    """A communication graph. Either ``edges`` ([i, j] or [i, j, a_ij]: agent i
    hears agent j) or a generated ``kind``."""

    edges: list[list[Finite]] | None = None
    undirected: bool = Field(False, description="each listed edge also in the other direction")
    kind: Literal["directed_ring", "undirected_ring", "path", "star", "complete"] | None = None
    root: AgentId = Field(1, description="centre of a star")
    weight: Positive = Field(1.0, description="a_ij of generated edges")


class ScheduleEntry(Strict):
    graph: str
    duration: Positive = Field(description="seconds; must be a whole number of samples T")


class TopologyConfig(Strict):
    """A fixed graph (``graph``) or a switching ``schedule`` over ``graphs``."""

    graphs: dict[str, GraphConfig] = Field(min_length=1)
    graph: str | None = Field(None, description="name of the fixed graph")
    schedule: list[ScheduleEntry] | None = Field(None, description="graphs in turn, each for its duration")
    repeat: bool = Field(True, description="repeat the schedule from t = 0; false: the last graph holds")


class RandomDelays(Strict):
    low: Annotated[int, Field(ge=0)] = 0
    high: Annotated[int, Field(ge=0)]
    seed: int = 0


class DelayConfig(Strict):
    """Delays tau_ij in samples (what i receives from j is tau_ij samples old). The table (default_tau,
    tau, symmetric, random) is what the simulator applies, and what the daemons add with inject."""

    tau_max: Annotated[int, Field(ge=0, le=1000)] = Field(
        description="edges whose measured delay exceeds tau_max samples are dropped (Remark 4)")
    default_tau: Annotated[int, Field(ge=0)] = Field(0, description="simulation / inject: tau of pairs not listed")
    tau: list[list[int]] = Field(default_factory=list, description="simulation / inject: [i, j, tau_ij] entries")
    symmetric: bool = Field(False, description="an entry [i, j, t] also sets tau_ji = t")
    random: RandomDelays | None = Field(None, description="simulation / inject: tau of unlisted pairs drawn "
                                                          "uniformly")
    inject: bool = Field(
        False, description="real daemons: edge (i, j) uses x_j(k - tau_ij), the newest sample of j with "
                           "k_j <= k - tau_ij for the tau_ij of this table, on top of the transport (the paper's "
                           "experiment 2: 50-150 ms). The recorded tau per neighbour (k - k_j) is then tau_ij "
                           "while the link delivers within tau_ij samples, the link's own when it is slower; "
                           "tau_injected says what was configured. An edge whose tau exceeds tau_max is dropped "
                           "(Remark 4). false (default): the newest sample, the link's delay only. The simulator "
                           "applies the table either way")


# ------------------------------------------------------------ flight parts


class GeofenceConfig(Strict):
    min: list[Finite] = Field(description="[x, y, z] lower corner, ENU metres")
    max: list[Finite] = Field(description="[x, y, z] upper corner, ENU metres")


class SafetyConfig(Strict):
    """Limits the daemon enforces (the simulator reproduces the bare protocol
    unless ``sim.apply_safety`` is set)."""

    max_velocity: Positive = Field(3.5, description="horizontal velocity setpoint clamp, m/s")
    max_acceleration: Positive = Field(10.0, description="acceleration setpoint clamp, m/s^2")
    max_vertical_velocity: Positive = Field(1.0, description="vertical velocity clamp, m/s")
    max_tilt_deg: Annotated[float, Field(gt=0, lt=90, allow_inf_nan=False)] = Field(
        45.0, description="deg: the vehicle's tilt limit (PX4's MPC_TILTMAX_AIR, default 45). 'companion check' "
                          "fails a formation whose acceleration needs more tilt, atan(a_hor / g), g = 9.81 m/s^2; "
                          "nothing sets it on the vehicle, so raise MPC_TILTMAX_AIR to match")
    geofence: GeofenceConfig = GeofenceConfig(min=[-5.0, -5.0, 0.0], max=[5.0, 5.0, 3.0])
    min_separation: Positive = Field(0.3, description="warning / hold distance to any neighbour, m")
    mocap_timeout: Positive = Field(0.3, description="no pose for this long: hold (s)")
    mocap_land_after: Positive = Field(2.0, description="no pose for this long: land (s)")
    neighbour_timeout: Positive = Field(0.5, description="no state from a neighbour: drop its edge (s)")
    hold_before_land: Positive = Field(3.0, description="geofence breach: hold this long, then land (s)")
    ground_timeout: Positive = Field(
        3.0, description="no ground heartbeat (<prefix>/ground/health: ctl monitor, mocap-bridge, sim-harness "
                         "swarm) for this long in the air: hold (s). Only once the daemon has heard the ground at "
                         "least once: a bench test without a ground station is not grounded")
    ground_land_after: Positive = Field(
        10.0, description="the ground lost: hold this long, then land (s); the heartbeat back first: hover (the "
                          "operator STARTs again)")
    watchdog_timeout: Positive = Field(0.2, description="loop stalled this long: safe setpoint (s)")
    clock_offset_warn: Positive = Field(0.01, description="warn when a peer's clock is off by more (s), beyond "
                                                          "the sample's own uncertainty (half its round trip)")
    clock_offset_max: Positive = Field(
        0.025, description="START is refused while this agent's clock is off the swarm's by more (s): most peers "
                           "then see its states in the future or late (half a sample at 20 Hz)")
    clock_max_round_trip: Positive = Field(
        0.05, description="clock-offset samples whose round trip is longer are rejected, never used (s): they bound "
                          "the offset only to +- half of it, and long round trips come from queueing, when the two "
                          "legs are most asymmetric")
    clock_sync_check: ClockSyncCheck = Field(
        "auto", description="where this agent reads how good its own system clock is (companion/timequality.py, "
                            "every 10 s): chrony: 'chronyc -c tracking'; adjtimex: the kernel's NTP state; auto: "
                            "chrony when chronyc is installed, else adjtimex, reported but never refused; off: no "
                            "check (benches). START is refused (CLOCK_UNSYNCED) while the source says not "
                            "synchronised, or puts the clock off true time by more than clock_offset_max (chrony: "
                            "its error bound too); with chrony or adjtimex named, also while it cannot be read")


class TransportConfig(Strict):
    """Eclipse Zenoh session settings."""

    mode: Literal["peer", "client"] = "peer"
    connect: list[str] = Field(default_factory=list, description="endpoints, e.g. tcp/192.168.1.10:7447")
    listen: list[str] = Field(default_factory=list)
    multicast_scouting: bool = False
    timestamping: bool = True
    key_prefix: str | None = Field(None, description="default: the swarm name")
    subscribe: Literal["all", "neighbours"] = Field(
        "all", description="the STATE keys a daemon subscribes to: every agent's (separation and PeerHold see "
                           "everyone; traffic grows as N^2), or only its in-neighbours' in the schedule's graphs "
                           "(grows as N times the in-degree; separation and PeerHold then see only those: "
                           "docs/daemon.md)")
    zenoh: dict[str, Any] = Field(default_factory=dict, description="passthrough: zenoh config key -> JSON value")


class SecurityConfig(Strict):
    """Mutual TLS, zenoh access control and signed commands (docs/security.md). ``companion keys init`` makes
    the keys; every process of the swarm then needs the CA's certificate and its own key and certificate."""

    enabled: bool = Field(False, description="TLS on every zenoh link (every transport endpoint must be tls/...), "
                                             "access control on every listening session, and only commands "
                                             "signed by the ground's key are obeyed")
    keys: str = Field("keys", description="the directory 'companion keys init' wrote (relative to this file): "
                                          "ca.pem, ground.pem, and this process's own <identity>.pem/.key")
    verify_names: bool = Field(True, description="check that the router's certificate names the host connected "
                                                 "to (keys init --host); off: any certificate of the swarm CA")
    command_max_age: Positive = Field(2.0, description="s: a signed command older or newer than this on the "
                                                       "daemon's clock is refused (replay; the clocks are synced)")


class EkfOrigin(Strict):
    """PX4 needs a global origin for its own take-off, hold and land; indoors nothing gives it one."""

    mode: Literal["auto", "never"] = Field(
        "auto", description="auto: once mocap is forwarded and EKF2 has a local position (vision fusion has "
                            "started) but still no global position after `delay`, send SET_GPS_GLOBAL_ORIGIN; "
                            "never: send none (GNSS, or set by hand)")
    latitude: Annotated[float, Field(ge=-90, le=90)] = Field(47.397742, description="deg (default: PX4 SITL's home)")
    longitude: Annotated[float, Field(ge=-180, le=180)] = Field(8.545594, description="deg")
    altitude: Finite = Field(0.0, description="m AMSL. 0 (default): EKF2 v1.16 with vision-only height resets its "
                                            "local height by the origin's altitude when vision height is lost, and "
                                            "PX4's Hold then climbs (SITL, four short mocap outages: 5-7 m with 488 m, "
                                            "none with 0). Indoors nothing else needs the altitude")
    delay: NonNeg = Field(2.0, description="s of valid local position before the origin is sent (sent earlier, "
                                           "before vision fusion starts, EKF2's height comes out wrong)")


class VehicleConfig(Strict):
    """The vehicle driver: ``sim`` (in-process plant) or ``mavsdk`` (PX4)."""

    driver: Literal["sim", "mavsdk"] = "sim"
    connection: str = Field("udpin://0.0.0.0:14540", description="MAVSDK connection; agents may override")
    instance_ports: bool = Field(True, description="mavsdk: with udpin://HOST:PORT agent i listens on PORT + (i - 1), "
                                                 "PX4 SITL's scheme (unless the agent overrides the connection)")
    takeoff_altitude: Positive = Field(1.2, description="m above home (the paper's 1.2 m)")
    setpoint_mode: Literal["velocity_acceleration", "velocity"] = "velocity_acceleration"
    hover: Literal["autopilot", "offboard"] = Field(
        "autopilot", description="after take-off: autopilot: PX4 hovers in its own Hold (on its own estimate) until "
                                 "START; offboard: the daemon switches to OFFBOARD at once and hovers the vehicle on "
                                 "its mocap-fed hold setpoints (what a mocap lab wants: PX4's Hold drifted 0.1-0.4 m "
                                 "in SITL)")
    hold_kp: Positive = Field(0.95, description="1/s: the daemon's own hover, v = hold_kp e + hold_ki * integral of e "
                                               "(e: hover point - mocap position); 0.95 is PX4's MPC_XY_P")
    hold_ki: NonNeg = Field(0.0, description="1/s^2: integral gain of the hover; it removes what the autopilot's "
                                             "velocity estimate gets wrong for seconds at a time (SITL: 0.3)")
    hold_kv: NonNeg = Field(0.0, description="the hover's velocity damping: v_sp -= hold_kv v, on the mocap "
                                             "velocity (control.kv is the formation's)")
    velocity_bias_tau: NonNeg = Field(
        0.01, description="s: low-pass of the velocity-bias correction (with mocap.velocity_source estimator, every "
                          "velocity setpoint adds the low-passed autopilot velocity estimate minus the mocap's, "
                          "at most 0.3 m/s); 0 turns it off, for an autopilot that fuses the mocap velocity. "
                          "Short, because the error it removes changes within a second (SITL: 0.3-1.2 Hz; "
                          "0.1 s left Df 0.097-0.104 at w = 0.5, 0.01 s 0.088-0.091)")
    yaw_deg: Finite = 0.0
    connect_timeout: Positive = 30.0
    offboard_retries: Annotated[int, Field(ge=0, le=20)] = 3
    mocap_forward: Literal["odometry", "vision_position", "vision_odometry", "none"] = Field(
        "vision_position",
        description="how mocap poses reach EKF2: vision_position (VISION_POSITION_ESTIMATE, NED: EKF2 aligns its "
                    "heading and arms without GPS), vision_odometry (ODOMETRY in LOCAL_NED with the mocap "
                    "velocity as well, for EKF2_EV_CTRL with its velocity bit), odometry (ODOMETRY in MAVSDK's "
                    "LOCAL_FRD frame: PX4 v1.16 does not align its heading from it, so it arms only with GPS) "
                    "or none")
    mocap_forward_hz: Positive = Field(
        50.0, description="the most mocap poses a second forwarded to the autopilot (the daemon's own velocity "
                          "estimate still takes every pose): PX4 wants vision at 30-50 Hz, and each one costs "
                          "the daemon a MAVLink message")
    ekf_origin: EkfOrigin = Field(default_factory=lambda: EkfOrigin(),
                                  description="the EKF2 global origin set for flight without GNSS")
    set_parameters: dict[str, float] = Field(
        default_factory=dict, description="PX4 parameters to set at start (restored at exit); none by default")
    plant: Literal["ideal", "realistic"] = Field("realistic", description="sim driver: the plant model")


MOTIONCAPTURE_TYPES = ("vicon", "optitrack", "qualisys", "vrpn", "mock", "optitrack_closed_source", "nokov",
                       "motionanalysis", "fzmotion")


class MocapBridgeConfig(Strict):
    """``companion mocap-bridge``: the ground station's bridge from a pose source to MOCAP messages on
    <prefix>/mocap/<id> (docs/mocap_bridge.md)."""

    source: Literal["motioncapture", "px4-sitl"] = Field(
        "motioncapture", description="motioncapture: a lab's mocap system through libmotioncapture; px4-sitl: the "
                                     "ground truth (HIL_STATE_QUATERNION) of PX4 SITL instances")
    type: Literal[MOTIONCAPTURE_TYPES] | None = Field(  # type: ignore[valid-type]
        None, description="motioncapture: the system (libmotioncapture's name); required, no default: 'mock' serves "
                          "fixed poses for tests and must be chosen on purpose")
    hostname: str | None = Field(None, description="motioncapture: the mocap server's address (libmotioncapture's "
                                                   "default: localhost)")
    options: dict[str, str | int | float | bool] = Field(
        default_factory=dict, description="motioncapture: further connect options passed to libmotioncapture as "
                                          "text (e.g. interface_ip, port_command; mock: rigid_bodies, frequency)")
    connection: str = Field("udpin:0.0.0.0:14550", description="px4-sitl: where to listen for the instances' GCS "
                                                               "links, udpin:HOST:PORT (not 14540-14549: the "
                                                               "daemons' MAVSDK ports)")
    origin: list[Finite] | None = Field(
        None, description="px4-sitl: [lat deg, lon deg, alt m AMSL] of the swarm frame's ENU origin; required there")
    rate_hz: Annotated[float, Field(gt=0, le=1000, allow_inf_nan=False)] = Field(
        50.0, description="px4-sitl: the HIL_STATE_QUATERNION rate asked of each instance (Hz)")
    latency: Annotated[float, Field(ge=0, le=10, allow_inf_nan=False)] = Field(
        0.0, description="injected: each pose is published this long (s) after its capture (meas_time stays the "
                         "capture time)")
    noise: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] = Field(
        0.0, description="injected: Gaussian noise (m, standard deviation per axis) added to each position "
                         "(seeded by sim.seed)")
    missing_after: Positive = Field(0.5, description="a body unseen this long (s) is logged as missing (once per "
                                                     "episode, at most every 10 s per body), then as recovered")
    connect_timeout: Positive = Field(10.0, description="give up (exit 2) when the source is not reachable or "
                                                        "yields no pose of any body within this long (s)")


class MocapConfig(Strict):
    """Where the agent's own state comes from: ``zenoh`` (MOCAP poses from the
    ground's mocap bridge), ``sim`` (the simulator: the in-process sim vehicle's
    plant, or with ``vehicle.driver: mavsdk`` a simulated PX4's own estimate, so
    that sim -> PX4 SITL / stand-in is the one line ``vehicle.driver``) or
    ``vehicle`` (the autopilot's own local position estimate, e.g. SITL)."""

    driver: Literal["sim", "zenoh", "vehicle"] = "sim"
    frame: Literal["enu", "ned", "optitrack_yup"] = Field(
        "enu", description="the frame the mocap bridge publishes in: with the motioncapture source the mocap "
                           "system's own frame (published as it streams); px4-sitl always publishes enu. Each MOCAP "
                           "message also names its frame, and the daemon converts by that")
    rate_hz: Positive = Field(20.0, description="the mocap bridge's rate (informational)")
    velocity_source: Literal["estimator", "vehicle"] = Field(
        "estimator", description="estimator: a least-squares slope over every pose of the last velocity_window s; "
                                 "vehicle: the autopilot's own velocity estimate (with EKF2 fusing the poses: "
                                 "IMU-aided, smoother, and what PX4's own velocity loop compares the setpoint with)")
    velocity_window: Positive = Field(0.05, description="s, the estimator's window (its lag is about half of it); "
                                                        "coarse poses (PX4 SITL ground truth: 1 cm) need 0.1-0.2")
    velocity_fit: Literal["slope", "quadratic"] = Field(
        "slope", description="slope: a line's slope over the window (late by about velocity_window / 2); "
                             "quadratic: a parabola's velocity at the newest pose (no lag under a constant "
                             "acceleration, about 4x the noise)")
    bridge: MocapBridgeConfig = Field(default_factory=lambda: MocapBridgeConfig(),
                                      description="companion mocap-bridge, on the ground station")


class LoggingConfig(Strict):
    """Log level and the flight records (docs/record.md, *Disk space*). The caps are enforced when a daemon
    starts a new record: it deletes this swarm's oldest records in record_dir (never one written in the
    last record_keep_active seconds), and logs each file it deletes."""

    level: Literal["debug", "info", "warning", "error"] = "info"
    record: bool = True
    record_dir: str = "records"
    record_max_total_mb: Positive | None = Field(
        2048.0, description="MB (10^6 bytes): the most this swarm's records in record_dir may take before a new "
                            "one starts (the new flight's record comes on top); null: no size cap")
    record_max_age_days: Positive | None = Field(
        None, description="days: records last written longer ago are deleted when a new one starts; null: no age cap")
    record_min_free_mb: NonNeg = Field(
        256.0, description="MB: before a new record starts, the oldest records are deleted until the file system "
                           "of record_dir has this much free space (or none of this swarm's are left); 0: off")
    record_keep_active: NonNeg = Field(
        60.0, description="s: a record written to within this time is never deleted (another daemon on this "
                          "machine may be writing it)")


class ControlConfig(Strict):
    """How u_i reaches the vehicle (docs/control.md).

    direct: u_i from the measured state, v_sp = v_i + T u_i, a_ff = u_i (the paper's protocol as written;
    the vehicle's lag sits inside the formation loop). reference: protocol (5) runs on an internal double
    integrator r_i that the vehicle tracks with (R1)-(R2) of companion.core.reference, anchored to the
    measured state (R3)."""

    mode: Literal["direct", "reference"] = "direct"
    kp: NonNeg = Field(1.0, description="1/s: (R1) position gain on p_r + shift v_r - p")
    ki: NonNeg = Field(0.0, description="1/s^2: (R1) integral gain")
    lead: float = Field(0.0, ge=0, le=2, description="s: (R1) velocity feed-forward preview, v_r + lead u")
    shift: float = Field(0.0, ge=0, le=1, description="s: the tracked point is r(t + shift)")
    ff: float = Field(1.2, ge=0, le=5, description="(R2) acceleration feed-forward gain (1 + MPC_XY_VEL_D_ACC)")
    jerk: float = Field(0.25, ge=0, le=2, description="s: (R2) jerk feed-forward (the attitude time constant)")
    drag: float = Field(0.0, ge=0, le=5, description="1/s: (R2) drag feed-forward, a_ff += drag (v_r + (shift + jerk) "
                                                      "u): the airframe's linear drag per unit mass (PX4 SIH: "
                                                      "SIH_KDV / SIH_MASS = 1.0; sim-harness fit)")
    anchor: Positive = Field(0.5, description="m and m/s: (R3) the most the reference may lead the vehicle")
    i_max: NonNeg = Field(0.3, description="m/s: the most the integral term may add")
    kv: float = Field(0.0, ge=0, le=3, description="(R1) velocity gain: v_sp += kv (v_r(t + shift) - v) on the "
                                                    "measured velocity")
    consensus: Literal["reference", "measured"] = Field(
        "reference", description="reference mode: the own error the neighbours' errors are compared with in the "
                                 "sum of (5): the reference's, r_i - h_i, or the vehicle's measured error against "
                                 "its tracked point, as the neighbours' are (R5): a tracking error every vehicle "
                                 "shares then cancels in the sum instead of moving every reference")

    def tracking(self):
        from .core.reference import Tracking
        return Tracking(**self.model_dump(exclude={"mode"}))


class SimConfig(Strict):
    duration: Positive = Field(40.0, description="seconds")
    plant: Literal["ideal", "realistic"] = "ideal"
    realistic: MultirotorParams = MultirotorParams()
    apply_safety: bool = False
    seed: int = 0
    clock_offsets: dict[AgentId, Finite] = Field(
        default_factory=dict, description="sim vehicles only, for fault tests: agent id -> s its daemon's clock "
                                          "runs off true time (a badly synced drone; sim-harness faults)")


class SwarmConfig(Strict):
    swarm: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")] = Field(description="swarm name (zenoh key prefix)")
    T: Positive = Field(description="sample period, s (the paper's 0.05 s)")
    axes: Literal[2, 3] = Field(2, description="2: protocol on x, y (height held); 3: also on z")
    gains: GainsConfig
    agents: list[AgentConfig] = Field(min_length=1)
    formation: FormationConfig
    topology: TopologyConfig
    delays: DelayConfig
    safety: SafetyConfig = SafetyConfig()
    transport: TransportConfig = TransportConfig()
    security: SecurityConfig = SecurityConfig()
    vehicle: VehicleConfig = VehicleConfig()
    mocap: MocapConfig = MocapConfig()
    control: ControlConfig = ControlConfig()
    logging: LoggingConfig = LoggingConfig()
    sim: SimConfig = SimConfig()

    @property
    def n(self) -> int:
        return len(self.agents)


# ------------------------------------------------------------ cross checks


def _cross_check(cfg: SwarmConfig) -> list[tuple[tuple, str]]:
    """Checks that span sections; each problem with its key path."""
    errs: list[tuple[tuple, str]] = []
    n, d = cfg.n, cfg.axes
    ids = [a.id for a in cfg.agents]
    if sorted(ids) != list(range(1, n + 1)):
        errs.append((("agents",), f"agent ids must be 1..{n} without gaps or repeats, got {ids}"))
    for m, a in enumerate(cfg.agents):
        if a.initial is not None:
            for part in ("p", "v"):
                if len(getattr(a.initial, part)) != d:
                    errs.append((("agents", m, "initial", part),
                                 f"expected {d} values (axes: {d}), got {len(getattr(a.initial, part))}"))
    errs += _check_formation(cfg.formation, n, d, ("formation",))
    topo = cfg.topology
    if (topo.graph is None) == (topo.schedule is None):
        errs.append((("topology",), "give exactly one of 'graph' (fixed) or 'schedule' (switching)"))
    for name, g in topo.graphs.items():
        path = ("topology", "graphs", name)
        if (g.edges is None) == (g.kind is None):
            errs.append((path, "give exactly one of 'edges' or 'kind'"))
        for m, e in enumerate(g.edges or []):
            if len(e) not in (2, 3):
                errs.append((path + ("edges", m), f"expected [i, j] or [i, j, a_ij], got {e}"))
                continue
            i, j = e[0], e[1]
            for v in (i, j):
                if v != int(v) or not 1 <= v <= n:
                    errs.append((path + ("edges", m), f"agent id {v:g} is not one of 1..{n}"))
            if i == j:
                errs.append((path + ("edges", m), f"self loop [{i:g}, {j:g}]: a_ii must be 0"))
            if len(e) == 3 and not e[2] > 0:
                errs.append((path + ("edges", m), f"weight a_ij must be > 0, got {e[2]:g}"))
        if g.kind == "star" and g.root > n:
            errs.append((path + ("root",), f"agent id {g.root} is not one of 1..{n}"))
    names = [topo.graph] if topo.graph is not None else [s.graph for s in topo.schedule or []]
    for m, name in enumerate(names):
        if name not in topo.graphs:
            path = ("topology", "graph") if topo.graph is not None else ("topology", "schedule", m, "graph")
            errs.append((path, f"no graph named {name!r} (defined: {', '.join(topo.graphs)})"))
    for m, s in enumerate(topo.schedule or []):
        samples = s.duration / cfg.T
        if abs(samples - round(samples)) > 1e-6 or round(samples) < 1:
            errs.append((("topology", "schedule", m, "duration"),
                         f"{s.duration:g} s is not a whole number of samples (T = {cfg.T:g} s)"))
    dl = cfg.delays
    for m, e in enumerate(dl.tau):
        path = ("delays", "tau", m)
        if len(e) != 3:
            errs.append((path, f"expected [i, j, tau_ij], got {e}"))
            continue
        i, j, t = e
        if not (1 <= i <= n and 1 <= j <= n) or i == j:
            errs.append((path, f"[{i}, {j}] is not a pair of distinct agent ids in 1..{n}"))
        if t < 0:
            errs.append((path, f"tau_ij must be >= 0 samples, got {t}"))
    if dl.random is not None and dl.random.high < dl.random.low:
        errs.append((("delays", "random"), "high must be >= low"))
    fence = cfg.safety.geofence
    for key in ("min", "max"):
        if len(getattr(fence, key)) != 3:
            errs.append((("safety", "geofence", key), "expected [x, y, z]"))
    if len(fence.min) == 3 and len(fence.max) == 3:
        bad = [f"{axis}: {lo:g} >= {hi:g}" for axis, lo, hi in zip("xyz", fence.min, fence.max) if not lo < hi]
        if bad:
            errs.append((("safety", "geofence", "min"),
                         f"must be below safety.geofence.max on every axis, got {'; '.join(bad)} (min {fence.min}, "
                         f"max {fence.max})"))
    sf = cfg.safety
    if not sf.mocap_land_after > sf.mocap_timeout:
        errs.append((("safety", "mocap_land_after"),
                     f"{sf.mocap_land_after:g} s must be longer than safety.mocap_timeout = {sf.mocap_timeout:g} s "
                     f"(no pose for mocap_timeout: hold; for mocap_land_after: land)"))
    errs += _check_bridge(cfg.mocap.bridge)
    errs += _check_security(cfg)
    for j in cfg.sim.clock_offsets:
        a = next((a for a in cfg.agents if a.id == j), None)
        if a is None:
            errs.append((("sim", "clock_offsets"), f"agent {j} is not one of the agents {ids}"))
        elif (a.vehicle.driver or cfg.vehicle.driver) != "sim":
            errs.append((("sim", "clock_offsets"), f"agent {j}: a clock offset is for sim vehicles only "
                                                   f"(a real drone's clock is chrony's)"))
    return errs


def _check_security(cfg: SwarmConfig) -> list[tuple[tuple, str]]:
    if not cfg.security.enabled:
        return []
    errs = []
    tc = cfg.transport
    for key in ("connect", "listen"):
        for m, ep in enumerate(getattr(tc, key)):
            if not str(ep).startswith("tls/"):
                errs.append((("transport", key, m), f"{ep!r}: security.enabled needs tls/ endpoints (e.g. "
                                                     f"{'tls/' + str(ep).split('/', 1)[-1]})"))
    if tc.mode == "peer" and not tc.listen:
        errs.append((("security", "enabled"), "needs explicit tls/ transport.listen endpoints in peer mode (zenoh's "
                                              "default listener is plain tcp), or transport.mode: client"))
    return errs


def _check_bridge(b: MocapBridgeConfig) -> list[tuple[tuple, str]]:
    import re

    errs = []
    path = ("mocap", "bridge")
    m = re.fullmatch(r"udpin:([^:]+):(\d{1,5})", b.connection)
    if m is None or not 1 <= int(m.group(2)) <= 65535:
        errs.append((path + ("connection",), f"expected udpin:HOST:PORT, e.g. udpin:0.0.0.0:14550, got {b.connection!r}"))
    elif 14540 <= int(m.group(2)) <= 14549:
        errs.append((path + ("connection",), f"port {m.group(2)} is a PX4 SITL offboard port (14540 + i) the daemons' "
                                             f"MAVSDK links use; the instances' GCS links send to 14550"))
    if b.origin is not None:
        if len(b.origin) != 3:
            errs.append((path + ("origin",), f"expected [lat, lon, alt], got {len(b.origin)} values"))
        elif not (-90 <= b.origin[0] <= 90 and -180 <= b.origin[1] <= 180):
            errs.append((path + ("origin",), f"latitude must be in [-90, 90] and longitude in [-180, 180] degrees, "
                                             f"got {b.origin[0]:g}, {b.origin[1]:g}"))
    return errs


def formation_problems(f, n: int, d: int) -> list[str]:
    """What is wrong with a formation section ``f`` for n agents in d axes, one message per problem
    (empty: it can be flown). The daemon checks a SET_FORMATION from the ground with it."""
    return [m for _, m in _check_formation(f, n, d, ("formation",))]


def _check_formation(f, n: int, d: int, path: tuple) -> list[tuple[tuple, str]]:
    errs = []
    if isinstance(f, SequenceFormation):
        if f.steps[0].start != 0:
            errs.append((path + ("steps", 0, "start"), "the first step starts at 0"))
        for m, (a, b) in enumerate(zip(f.steps, f.steps[1:])):
            if b.start <= a.start:
                errs.append((path + ("steps", m + 1, "start"), "start times must increase"))
        for m, st in enumerate(f.steps):
            errs += _check_formation(st.shape, n, d, path + ("steps", m, "shape"))
            if st.shape.entry:
                errs.append((path + ("steps", m, "shape", "entry"),
                             "entry belongs to the whole formation (formation.entry), not to a step"))
            if st.shape.assign != "none":
                errs.append((path + ("steps", m, "shape", "assign"),
                             "assign belongs to the whole formation (formation.assign), not to a step"))
        return errs
    if isinstance(f, CircleFormation) and f.phases is not None and len(f.phases) != n:
        errs.append((path + ("phases",), f"expected {n} phases (one per agent), got {len(f.phases)}"))
    if getattr(f, "center", None) is not None and len(f.center) != d:
        errs.append((path + ("center",), f"expected {d} values, got {len(f.center)}"))
    if isinstance(f, OffsetsFormation):
        if len(f.offsets) != n:
            errs.append((path + ("offsets",), f"expected {n} offsets (one per agent), got {len(f.offsets)}"))
        for m, o in enumerate(f.offsets):
            if len(o) != d:
                errs.append((path + ("offsets", m), f"expected {d} values, got {len(o)}"))
    return errs


# ----------------------------------------------------------------- loading


class _Lines:
    """Line numbers of every key path in a YAML document, and duplicate keys."""

    def __init__(self, node):
        self.lines: dict[tuple, int] = {}
        self.duplicates: list[tuple[tuple, int]] = []
        if node is not None:
            self._walk(node, ())

    def _walk(self, node, path: tuple) -> None:
        self.lines.setdefault(path, node.start_mark.line + 1)
        if isinstance(node, yaml.MappingNode):
            seen = set()
            for k, v in node.value:
                key = k.value
                if key in seen:
                    self.duplicates.append((path + (key,), k.start_mark.line + 1))
                seen.add(key)
                self.lines[path + (key,)] = k.start_mark.line + 1
                self._walk(v, path + (key,))
        elif isinstance(node, yaml.SequenceNode):
            for m, v in enumerate(node.value):
                self._walk(v, path + (m,))

    def line(self, path: tuple) -> int | None:
        path = tuple(str(p) if not isinstance(p, int) else p for p in path)
        while path not in self.lines and path:
            path = path[:-1]
        return self.lines.get(path)


def format_path(loc) -> str:
    out = ""
    for p in loc:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "(top level)"


_FRIENDLY = {
    "extra_forbidden": "unknown key",
    "missing": "required key is missing",
    "float_parsing": "expected a number",
    "float_type": "expected a number",
    "int_parsing": "expected a whole number",
    "int_type": "expected a whole number",
    "int_from_float": "expected a whole number",
    "bool_parsing": "expected true or false",
    "bool_type": "expected true or false",
    "string_type": "expected a string",
    "list_type": "expected a list",
    "dict_type": "expected a mapping",
    "model_type": "expected a mapping",
    "finite_number": "expected a finite number (not nan or inf)",
}


def _pydantic_lines(exc: ValidationError) -> list[tuple[tuple, str]]:
    out = []
    for e in exc.errors(include_url=False):
        loc = tuple(p for p in e["loc"] if not (isinstance(p, str) and p in _TAGS))
        kind = e["type"]
        msg = _FRIENDLY.get(kind)
        if kind == "extra_forbidden":
            msg = f"unknown key {loc[-1]!r}"
        elif kind == "union_tag_invalid":
            msg = f"unknown type {e['input'].get('type')!r}; expected one of {e['ctx']['expected_tags']}" \
                if isinstance(e.get("input"), dict) else e["msg"]
        elif kind == "union_tag_not_found":
            msg = f"missing key 'type'; expected one of {e['ctx'].get('expected_tags', '')}".rstrip()
        elif msg is None:
            msg = e["msg"][0].lower() + e["msg"][1:]
        if kind not in ("missing", "extra_forbidden", "union_tag_not_found") and "input" in e \
                and not isinstance(e["input"], (dict, list)):
            msg += f", got {e['input']!r}"
        out.append((loc, msg))
    return out


_TAGS = {"circle", "polygon", "line", "wedge", "offsets", "sequence"}


def parse_config(data: Any, source: str = "<config>", lines: _Lines | None = None) -> SwarmConfig:
    """Validate a loaded mapping; raises ConfigError with one line per problem."""
    lines = lines or _Lines(None)

    def fmt(loc, msg):
        ln = lines.line(loc)
        return f"{source}{':' + str(ln) if ln else ''}: {format_path(loc)}: {msg}"

    problems = [fmt(p, f"duplicate key (first defined above line {ln})") for p, ln in lines.duplicates]
    if not isinstance(data, dict):
        raise ConfigError(problems + [f"{source}: expected a mapping of sections at the top level, "
                                      f"got {type(data).__name__}"])
    try:
        cfg = SwarmConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(problems + [fmt(loc, msg) for loc, msg in _pydantic_lines(exc)]) from None
    problems += [fmt(loc, msg) for loc, msg in _cross_check(cfg)]
    if problems:
        raise ConfigError(problems)
    return cfg


def read_text(path: str | Path) -> str:
    """A config file's text; ConfigError naming the file when it is missing or unreadable."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError([f"{path}: no such file"]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError([f"{path}: cannot read: {exc}"]) from None


def load_config(path: str | Path) -> SwarmConfig:
    """Read and validate a swarm.yaml; raises ConfigError naming what is wrong."""
    path = Path(path)
    cfg = parse_config_text(read_text(path), path.name)
    keys = Path(cfg.security.keys)
    if not keys.is_absolute():  # relative to the config file, wherever the process runs
        cfg = cfg.model_copy(update={"security": cfg.security.model_copy(
            update={"keys": str((path.parent / keys).resolve())})})
    return cfg


def yaml_data(text: str, source: str = "<config>") -> tuple[Any, yaml.Node | None]:
    """The loaded YAML and its node tree (for line numbers); ConfigError with the line when it is not YAML."""
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        return yaml.safe_load(text), node
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f":{mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError([f"{source}{where}: not valid YAML: {problem}"]) from None


def parse_config_text(text: str, source: str = "<config>") -> SwarmConfig:
    data, node = yaml_data(text, source)
    return parse_config(data, source, _Lines(node))


def json_schema() -> dict:
    return SwarmConfig.model_json_schema()


def samples(seconds: float, T: float) -> int:
    return int(round(seconds / T))

