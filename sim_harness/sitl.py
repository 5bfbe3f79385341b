"""The real-PX4 test tier: a whole swarm on PX4 SITL (SIH) instances on this machine.

    PX4_SITL=<px4 build dir> sim-harness sitl --config FILE --out DIR [--duration S]

The project never builds PX4: it runs the stock ``px4_sitl_default`` build it
is pointed at (``PX4_SITL`` or ``--px4``: the build directory holding
``bin/px4`` and ``etc/``). For each agent i it starts SIH instance i - 1
(``bin/px4 -i <i-1> -d etc``, airframe 10040 ``sihsim_quadx``, headless) in
its own working directory ``DIR/px4/<i-1>`` with a pid file, at its own
spawn point (``PX4_HOME_LAT/LON/ALT``: each EKF's local frame starts there),
with EKF2 fusing vision and GNSS off, as a mocap lab flies. Then the zenoh
router, ``companion mocap-bridge`` with its ``px4-sitl`` source (PX4's
ground truth, ``HIL_STATE_QUATERNION``, as MOCAP in one shared ENU frame,
forwarded by each daemon to its EKF2 as a vision pose), and one daemon per
agent on the ``mavsdk`` driver. It flies the mission as an operator would
(take-off, hover, START, formation, land) and scores it from the ground truth
it hears on the mocap keys:

* hover wander: rms distance from the mean position while the daemons stream
  their own hover setpoints in OFFBOARD (between START and the formation's
  epoch);
* Df(t) = ||x(t) - h(t)|| over all agents (positions and velocities, eq. (20)),
  and the relative error with the mean offset removed, from the truth;
* the hover's floor for Df: the same sum while the agents hover before the
  epoch, each about its own mean point (what the vehicles do holding still);
* each daemon's tick compute time (p50/p99; without its wait for the
  neighbours' sample k, which is the gather wait beside it) and missed deadlines from its exit
  line, and every transition from its log.

It writes DIR/summary.json, DIR/truth.csv and figures, and leaves no PX4
process behind.
"""

from __future__ import annotations

import asyncio
import csv
import json
import math
import os
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from companion import keys, wire
from companion.config import ConfigError, SwarmConfig, parse_config, read_text, yaml_data
from companion.core.formation import sample
from companion.scenario import build

from .paper_flights import record_numbers
from .swarm import Swarm, daemon_log_facts, failsafes_of, harness_transport, in_mode

AIRFRAME = "10040"  # sihsim_quadx
SIM_MODEL = "sihsim_quadx"
EARTH_RADIUS = 6378137.0  # m, WGS-84 equatorial (a local tangent plane: mm over a lab's few metres)

#: PX4 parameters for the mocap path (EKF2 fuses vision; no GNSS, magnetometer or barometer), and for SITL
#: without RC. Set at start through PX4's PX4_PARAM_<NAME> environment variables.
MOCAP_PARAMS: dict[str, float] = {
    "EKF2_EV_CTRL": 11,  # horizontal + vertical position + yaw from vision
    "EKF2_HGT_REF": 3,  # height reference: vision
    "EKF2_GPS_CTRL": 0,
    "EKF2_MAG_TYPE": 5,  # no magnetometer fusion (vision yaw)
    "EKF2_BARO_CTRL": 0,
    "EKF2_EV_DELAY": 5,  # ms: the bridge -> daemon -> MAVLink latency measured here (docs/flying.md, section 2)
    "EKF2_EVP_NOISE": 0.01,  # m: the bridge's de-quantized truth is good to ~1 mm; 0.01 is the parameter's minimum
    # SIH's simulated IMU noise (simulator_sih/sih.cpp, armed: accelerometer std 0.5 / 1.7 / 1.4 m/s^2, gyro
    # 0.14 / 0.07 / 0.03 rad/s per body axis, at 250 Hz) is 3-10 times what EKF2's defaults (0.35, 0.015) assume:
    # at EKF2's 100 Hz that is about 1.0 m/s^2 and 0.1 rad/s, the parameters' maxima. With the defaults EKF2
    # trusted its IMU over the vision and its velocity estimate was 0.12-0.13 m/s rms off the mocap's (0.08-0.10
    # with these; docs/sitl_history.md)
    "EKF2_ACC_NOISE": 1.0,
    "EKF2_GYR_NOISE": 0.1,
    "EKF2_EVA_NOISE": 0.05,  # rad
    "IMU_GYRO_CAL_EN": 0,  # a SITL timer race froze one instance's sensors at arming
    "COM_RC_IN_MODE": 4,  # no RC in SITL
    "NAV_RCL_ACT": 0,
    "COM_RCL_EXCEPT": 4,
}


class SitlError(RuntimeError):
    """The SITL tier cannot run (no PX4 build, an instance died, ...)."""


def px4_build(path: str | os.PathLike | None = None) -> Path:
    """The PX4 build directory from ``path`` or ``$PX4_SITL``; SitlError naming what is missing."""
    raw = path or os.environ.get("PX4_SITL")
    if not raw:
        raise SitlError("no PX4 SITL build: set PX4_SITL to a px4_sitl_default build directory "
                        "(the one holding bin/px4 and etc/), or pass --px4 DIR")
    build_dir = Path(raw).expanduser().resolve()
    for need in ("bin/px4", "etc/init.d-posix/rcS"):
        if not (build_dir / need).exists():
            raise SitlError(f"{build_dir} is not a PX4 SITL build directory: {need} is missing")
    return build_dir


def enu_to_geodetic(enu, origin) -> tuple[float, float, float]:
    """ENU metres from ``origin`` (lat deg, lon deg, alt m) -> (lat, lon, alt), local tangent plane."""
    lat0, lon0, alt0 = (float(x) for x in origin)
    e, n, u = (float(x) for x in enu)
    lat = lat0 + math.degrees(n / EARTH_RADIUS)
    lon = lon0 + math.degrees(e / (EARTH_RADIUS * math.cos(math.radians(lat0))))
    return lat, lon, alt0 + u


def spawn_points(cfg: SwarmConfig, spacing: float = 1.0, y: float = -2.0) -> np.ndarray:
    """(N, 3) ENU spawn points: each agent's ``initial.p`` when the config gives one, else a
    line along x ``spacing`` apart at ``y`` (where a user would lay drones out)."""
    n = cfg.n
    pts = np.zeros((n, 3))
    pts[:, 0] = (np.arange(n) - (n - 1) / 2) * spacing
    pts[:, 1] = y
    for m, a in enumerate(cfg.agents):
        if a.initial is not None and len(a.initial.p) >= 2:
            pts[m, :2] = a.initial.p[:2]
    return pts


@dataclass
class Px4Instance:
    """One SIH instance: ``bin/px4 -i <index>`` in its own working directory."""

    build_dir: Path
    index: int
    workdir: Path
    home: tuple[float, float, float]
    params: dict[str, float]
    proc: subprocess.Popen | None = None
    _logs: list = field(default_factory=list)

    def start(self) -> None:
        if self.workdir.exists():
            shutil.rmtree(self.workdir)  # fresh: no stale parameters.bson from an earlier run
        self.workdir.mkdir(parents=True)
        env = {**os.environ, "PX4_SYS_AUTOSTART": AIRFRAME, "PX4_SIM_MODEL": SIM_MODEL,
               "PX4_HOME_LAT": f"{self.home[0]:.8f}", "PX4_HOME_LON": f"{self.home[1]:.8f}",
               "PX4_HOME_ALT": f"{self.home[2]:.3f}"}
        env.update({f"PX4_PARAM_{k}": f"{v:g}" for k, v in self.params.items()})
        out = open(self.workdir / "out.log", "w")
        self._logs.append(out)
        self.proc = subprocess.Popen([str(self.build_dir / "bin/px4"), "-i", str(self.index), "-d",
                                      str(self.build_dir / "etc")], cwd=self.workdir, env=env, stdout=out,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
        (self.workdir / "px4.pid").write_text(f"{self.proc.pid}\n")

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            try:  # the whole process group: px4 starts its own helpers
                os.killpg(self.proc.pid, signal.SIGTERM)
                self.proc.wait(10)
            except (subprocess.TimeoutExpired, ProcessLookupError):
                try:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                self.proc.wait()
        for f in self._logs:
            f.close()
        self._logs.clear()


def _merged(base: dict, over: dict) -> dict:
    """``over`` on ``base``: a mapping goes into the mapping it meets, anything else replaces."""
    out = dict(base)
    for key, value in over.items():
        out[key] = _merged(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def apply_overlay(cfg: SwarmConfig, path: str | os.PathLike) -> SwarmConfig:
    """``cfg`` with the sections of the YAML file ``path`` laid over it (``sim-harness sitl --overlay``:
    a vehicle's settings, such as SIH's drag, for a config written for another vehicle), validated as
    a whole. ConfigError naming the file and what is wrong."""
    path = Path(path)
    data, _ = yaml_data(read_text(path), str(path))
    if data is None:
        return cfg
    if not isinstance(data, dict):
        raise ConfigError([f"{path}: an overlay is a mapping of config sections, got {type(data).__name__}"])
    return parse_config(_merged(cfg.model_dump(mode="json", exclude_none=True), data),
                        f"{path.name} over the config")


def derive_sitl_config(cfg: SwarmConfig, out: Path, port: int, origin, tls: bool = True) -> dict:
    """The swarm config every process reads: mavsdk vehicles on SITL's instance ports, mocap
    over zenoh from the bridge's px4-sitl source in one ENU frame around ``origin``."""
    data = harness_transport(cfg.model_dump(mode="json", exclude_none=True), out, port, tls)
    data["vehicle"] = {**data.get("vehicle", {}), "driver": "mavsdk", "connection": "udpin://0.0.0.0:14540",
                       "instance_ports": True}
    # VISION_POSITION_ESTIMATE unless the config asks for the pose with its velocity
    if data["vehicle"].get("mocap_forward") != "vision_odometry":
        data["vehicle"]["mocap_forward"] = "vision_position"
    # the EKF origin at SIH's home, but at altitude 0 (EkfOrigin.altitude): with SIH's 489 m, a mocap outage
    # reset EKF2's local z by +489 m and PX4's Hold climbed to 5-7 m (docs/sitl_history.md)
    data["vehicle"]["ekf_origin"] = {**data["vehicle"].get("ekf_origin", {}), "mode": "auto",
                                     "latitude": origin[0], "longitude": origin[1], "altitude": 0.0}
    for a in data["agents"]:
        a.get("vehicle", {}).pop("driver", None)
        a.get("vehicle", {}).pop("connection", None)
        a.get("vehicle", {}).pop("origin", None)
    mocap = data.get("mocap", {})
    bridge = {**mocap.get("bridge", {}), "source": "px4-sitl", "connection": "udpin:0.0.0.0:14550",
              "origin": [origin[0], origin[1], origin[2]]}
    data["mocap"] = {**mocap, "driver": "zenoh", "frame": "enu", "bridge": bridge}
    data["logging"] = {**data.get("logging", {}), "record": True, "record_dir": str(out / "records")}
    return data


class Truth:
    """The ground truth the bridge publishes (MOCAP, ENU), kept per agent as (t, p).

    The poses are kept as they arrive and decoded when :attr:`samples` is read (after the flight):
    decoding 4 x 100 poses a second as they came cost the harness about 13 % of a core on a machine that
    four SIH instances and their daemons already saturate."""

    def __init__(self, cfg: SwarmConfig):
        self.cfg = cfg
        self._samples: dict[int, list[tuple[float, float, float, float]]] = {a.id: [] for a in cfg.agents}
        self._raw: list[tuple[str, bytes, float]] = []

    def on_mocap(self, key: str, payload: bytes, recv: float) -> None:
        self._raw.append((key, payload, recv))

    @property
    def samples(self) -> dict[int, list[tuple[float, float, float, float]]]:
        raw, self._raw = self._raw, []
        for key, payload, recv in raw:
            j = keys.agent_id(key)
            msg, _ = wire.safe_decode(wire.Kind.MOCAP, payload, expected_id=j, now=recv)
            if msg is not None and j in self._samples and msg.frame == wire.Frame.ENU:
                self._samples[j].append((msg.meas_time, *msg.position))
        return self._samples

    def arrays(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        s = np.asarray(self.samples[j], dtype=float).reshape(-1, 4)
        return s[:, 0], s[:, 1:]


def hover_wander(t: np.ndarray, p: np.ndarray, t0: float, t1: float, axes: int = 3) -> float:
    """rms distance from the mean position over [t0, t1] (m)."""
    m = (t >= t0) & (t <= t1)
    if m.sum() < 10:
        return math.nan
    q = p[m, :axes]
    return float(np.sqrt(np.mean(np.sum((q - q.mean(axis=0)) ** 2, axis=1))))


def truth_on_grid(truth: Truth, ids: list[int], grid: np.ndarray, span: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Positions of each agent interpolated on ``grid`` (evenly spaced), and velocities as central
    differences over +-``span`` grid steps: (N, K, 3). Differences of the raw samples would not do:
    they arrive with jitter and in 1 cm steps (HIL_STATE_QUATERNION's 1e-7 deg)."""
    P = np.full((len(ids), grid.size, 3), np.nan)
    V = np.full_like(P, np.nan)
    for m, j in enumerate(ids):
        t, p = truth.arrays(j)
        if t.size < 10:
            continue
        order = np.argsort(t)
        t, p = t[order], p[order]
        for ax in range(3):
            P[m, :, ax] = np.interp(grid, t, p[:, ax], left=np.nan, right=np.nan)
        if grid.size > 2 * span:
            dt = grid[2 * span:] - grid[:-2 * span]
            V[m, span:-span] = (P[m, 2 * span:] - P[m, :-2 * span]) / dt[:, None]
    return P, V


def hover_floor(cfg: SwarmConfig, truth: Truth, t0: float, t1: float) -> dict:
    """The hover's floor for Df (20): the same sum over the agents while they hold still over [t0, t1],
    each against its own mean point and zero velocity, on the control grid. Df in formation cannot be
    expected to beat what the same vehicles do hovering (docs/sitl_history.md). {"mean", "max"}; NaN
    without enough truth."""
    d = cfg.axes
    grid = np.arange(t0, t1, cfg.T)
    P, V = truth_on_grid(truth, [a.id for a in cfg.agents], grid)
    if np.isfinite(P).sum() < 10 * len(cfg.agents):
        return {"mean": math.nan, "max": math.nan}
    ep = P[:, :, :d] - np.nanmean(P[:, :, :d], axis=1, keepdims=True)
    floor = np.sqrt(np.sum(ep ** 2, axis=(0, 2)) + np.sum(V[:, :, :d] ** 2, axis=(0, 2)))
    ok = np.isfinite(floor)  # the grid's ends have no central difference
    if ok.sum() < 10:
        return {"mean": math.nan, "max": math.nan}
    return {"mean": float(np.mean(floor[ok])), "max": float(np.max(floor[ok]))}


def formation_errors(cfg: SwarmConfig, truth: Truth, epoch: float, t_end: float, slots: list[int]):
    """Df(t) from the truth on the control grid t = epoch + kappa T: absolute (eq. (20)) and relative
    (the mean offset removed: what k11 = 0 converges to). ``slots[m]``: agent m's formation slot."""
    sc = build(cfg)
    d = cfg.axes
    kappa = np.arange(0, int((t_end - epoch) / cfg.T))
    grid = epoch + kappa * cfg.T
    P, V = truth_on_grid(truth, [a.id for a in cfg.agents], grid)
    h = sample(sc.formation, kappa, cfg.T, exact=sc.exact)
    hp = h.hp[:, slots, :d].transpose(1, 0, 2)
    hv = h.hv[:, slots, :d].transpose(1, 0, 2)
    ep, ev = P[:, :, :d] - hp, V[:, :, :d] - hv
    df = np.sqrt(np.sum(ep ** 2, axis=(0, 2)) + np.sum(ev ** 2, axis=(0, 2)))
    epr, evr = ep - ep.mean(axis=0), ev - ev.mean(axis=0)
    dfr = np.sqrt(np.sum(epr ** 2, axis=(0, 2)) + np.sum(evr ** 2, axis=(0, 2)))
    return kappa * cfg.T, df, dfr, P, hp


class SitlSwarm(Swarm):
    """The harness's processes plus the PX4 instances and the mocap bridge; close() ends all."""

    def __init__(self, cfg: SwarmConfig, out: Path, build_dir: Path, origin, spawn: np.ndarray,
                 params: dict[str, float] | None = None, **kw):
        self.build_dir, self.origin, self.spawn = build_dir, origin, spawn
        self.params = {**MOCAP_PARAMS, **(params or {})}
        super().__init__(cfg, out, keep_vehicles=True, **kw)
        data = derive_sitl_config(cfg, out, self.port, origin, self.tls)
        self.config_path.write_text(yaml.safe_dump(data, sort_keys=False))
        self.px4: list[Px4Instance] = []
        self.bridge: subprocess.Popen | None = None

    def start_px4(self) -> None:
        for m, a in enumerate(self.cfg.agents):
            inst = Px4Instance(self.build_dir, a.id - 1, self.out / "px4" / str(a.id - 1),
                               enu_to_geodetic(self.spawn[m], self.origin), dict(self.params))
            inst.start()
            self.px4.append(inst)

    def start(self, ids=None) -> None:
        self.start_px4()
        super().start(ids)

    def start_ground(self) -> None:
        """The mocap bridge (px4-sitl source), after the router and before the daemons."""
        blog = open(self.out / "bridge.log", "w")
        self._logs.append(blog)
        self.bridge = subprocess.Popen([self.python, "-m", "companion.cli", "mocap-bridge", "--config",
                                        str(self.config_path)], stdout=blog, stderr=subprocess.STDOUT, env=self.env,
                                       preexec_fn=self.infra_preexec())

    async def start_command(self, epoch: float) -> dict:
        """START as ``companion ctl start`` sends it: the way in planned from where the agents hover
        (slots with ``formation.assign: auto``), refused when it breaks ``safety.min_separation``."""
        from companion.ctl import plan_entry, watch

        cfg = self.load()
        view = await watch(cfg, 1.5, connect=self.connect())
        plan = plan_entry(cfg, {j: s.position for j, (s, _) in view.states.items()})
        if plan.clearance.distance < cfg.safety.min_separation:
            raise SitlError(f"START refused: {plan.describe()} < min_separation {cfg.safety.min_separation:g} m")
        await self.command(wire.Command.START, epoch=epoch, payload=plan.payload)
        slots = [s - 1 for s in plan.slots] if plan.slots is not None else list(range(cfg.n))
        return {"slots": slots, "entry": plan.describe(), "entry_clearance_m": float(plan.clearance.distance)}

    def check_alive(self) -> None:
        """SitlError naming each PX4 instance or the bridge that has exited, with the bridge's last log line
        (its error: a port already taken, no origin, ...), at once rather than after a wait's timeout."""
        dead = [f"px4 instance {p.index}" for p in self.px4 if not p.alive()]
        if self.bridge is not None and self.bridge.poll() is not None:
            try:
                last = (self.out / "bridge.log").read_text(errors="replace").strip().splitlines()[-1:]
            except OSError:
                last = []
            dead.append(f"mocap bridge (exit {self.bridge.returncode}{': ' + last[0] if last else ''})")
        if dead:
            raise SitlError(f"died during the run: {', '.join(dead)} (logs in {self.out})")

    def close(self) -> None:
        if self.bridge is not None and self.bridge.poll() is None:
            self.bridge.terminate()
            try:
                self.bridge.wait(10)
            except subprocess.TimeoutExpired:
                self.bridge.kill()
        try:
            super().close()
        finally:
            for p in self.px4:
                p.stop()


async def _record_truth(swarm: SitlSwarm, truth: Truth, stop: asyncio.Event) -> None:
    from companion.ctl import _transport

    cfg = swarm.load()
    prefix = cfg.transport.key_prefix or cfg.swarm
    tr = _transport(cfg, swarm.connect())
    async with tr:
        tr.subscribe(f"{prefix}/mocap/*", truth.on_mocap)
        await stop.wait()


async def sitl_mission(swarm: SitlSwarm, truth: Truth, duration: float, *, hover: float = 8.0,
                       timeout: float = 90.0) -> dict:
    """Take-off, hover in PX4's hold, START with ``hover`` s of the daemons' own hover setpoints in
    OFFBOARD before the epoch, ``duration`` s of formation, land. Returns the timeline."""
    from companion.ctl import start_epoch

    F = wire.FlightMode
    stop = asyncio.Event()
    rec = asyncio.ensure_future(_record_truth(swarm, truth, stop))
    tl: dict = {"t_start": time.time()}
    try:
        await swarm.wait_for(lambda v: len(v.states) == v.cfg.n, timeout)  # (each wait checks PX4 and the bridge)
        tl["t_all_heard"] = time.time()
        await asyncio.sleep(6.0)  # EKF2 fuses vision, the daemons set the EKF origin
        await swarm.command(wire.Command.TAKEOFF, arg=swarm.cfg.vehicle.takeoff_altitude)
        tl["t_takeoff"] = time.time()
        await swarm.wait_for(in_mode(F.HOVER), timeout)
        tl["t_hover"] = time.time()
        await asyncio.sleep(2.0)
        epoch = start_epoch(swarm.cfg.T, hover + 1.5, time.time())
        tl["entry"] = await swarm.start_command(epoch)
        await swarm.wait_for(in_mode(F.FORMATION), timeout)
        tl["epoch"] = epoch
        while time.time() < epoch + duration:
            swarm.check_alive()
            await asyncio.sleep(1.0)
        tl["t_land"] = time.time()
        await swarm.command(wire.Command.LAND)
        await swarm.wait_for(in_mode(F.LANDED, F.IDLE), timeout)
        tl["t_landed"] = time.time()
    finally:
        stop.set()
        await rec
    return tl


def score(cfg: SwarmConfig, truth: Truth, tl: dict, slots: list[int], hover: float, df_from: float = 10.0) -> dict:
    """The run's numbers from the ground truth: hover wander per agent, Df over [df_from, end] of the
    formation, and the truth itself for the figures."""
    ids = [a.id for a in cfg.agents]
    epoch = tl.get("epoch")
    out: dict = {"hover_wander_rms_m": {}, "samples": {j: len(truth.samples[j]) for j in ids}}
    if epoch is None:
        return out
    # the daemons stream their own hover setpoints in OFFBOARD from START to the epoch; skip the
    # first 2 s (the switch into OFFBOARD)
    h0, h1 = 2.0 - hover, -0.1
    for j in ids:
        t, p = truth.arrays(j)
        out["hover_wander_rms_m"][j] = hover_wander(t, p, epoch + h0, epoch + h1)
    out["Df_hover"] = {"from_s": h0, "to_s": h1, **hover_floor(cfg, truth, epoch + h0, epoch + h1)}
    t_end = tl.get("t_land", epoch)
    tk, df, dfr, P, hp = formation_errors(cfg, truth, epoch, t_end, slots)
    m = tk >= df_from
    out["Df"] = {"from_s": df_from, "to_s": float(tk[-1]) if tk.size else math.nan,
                 "mean": float(np.nanmean(df[m])) if m.any() else math.nan,
                 "max": float(np.nanmax(df[m])) if m.any() else math.nan,
                 "relative_mean": float(np.nanmean(dfr[m])) if m.any() else math.nan,
                 "relative_max": float(np.nanmax(dfr[m])) if m.any() else math.nan}
    err = np.linalg.norm(P[:, :, :cfg.axes] - hp, axis=2)
    out["tracking_error_m"] = {j: {"mean": float(np.nanmean(err[mm, m])), "max": float(np.nanmax(err[mm, m]))}
                               for mm, j in enumerate(ids)} if m.any() else {}
    out["_series"] = (tk, df, dfr, P, hp)
    return out


def figures(cfg: SwarmConfig, result: dict, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tk, df, dfr, P, hp = result["_series"]
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    fig, ax = plt.subplots(figsize=(6, 6))
    for m, a in enumerate(cfg.agents):
        ax.plot(P[m, :, 0], P[m, :, 1], label=f"agent {a.id} (truth)")
        ax.plot(hp[m, :, 0], hp[m, :, 1], "k:", lw=0.8)
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.legend(fontsize=8)
    ax.set_title("PX4 SITL: positions (ground truth) and h_i (dotted)")
    paths.append(out / "sitl_positions.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(tk, df, label="Df (20)")
    ax.plot(tk, dfr, label="Df, mean offset removed")
    ax.set_xlabel("formation time t (s)")
    ax.set_ylabel("Df")
    ax.set_yscale("log")
    ax.legend()
    ax.grid(True, alpha=0.3)
    paths.append(out / "sitl_df.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def write_truth_csv(truth: Truth, path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["agent", "t", "x", "y", "z"])
        for j, rows in truth.samples.items():
            for r in rows:
                w.writerow([j, f"{r[0]:.6f}", f"{r[1]:.4f}", f"{r[2]:.4f}", f"{r[3]:.4f}"])


def run(cfg: SwarmConfig, out: Path, duration: float, *, px4: str | None = None, hover: float = 8.0,
        origin=(47.397742, 8.545594, 489.4), make_figures: bool = True,
        params: dict[str, float] | None = None, tls: bool = True, profile: bool = False,
        rt_priority: int | None = None) -> dict:
    """One SITL mission; returns (and writes to DIR/summary.json) its numbers. ``profile``: each daemon
    writes DIR/agentN.prof (companion --profile); ``rt_priority``: the daemons at SCHED_FIFO (Swarm)."""
    build_dir = px4_build(px4)
    out.mkdir(parents=True, exist_ok=True)
    spawn = spawn_points(cfg)
    swarm = SitlSwarm(cfg, out, build_dir, origin, spawn, params, tls=tls, profile=profile, rt_priority=rt_priority)
    truth = Truth(cfg)
    summary: dict = {"config": cfg.swarm, "agents": cfg.n, "duration_s": duration, "px4_build": build_dir.name,
                     "daemons_sched_fifo": rt_priority,
                     "spawn_enu": spawn.tolist(), "px4_params": swarm.params, "ok": False}
    tl: dict = {}
    try:
        swarm.start()
        try:
            tl = asyncio.run(sitl_mission(swarm, truth, duration, hover=hover))
            summary["ok"] = True
        except (TimeoutError, SitlError) as exc:
            summary["error"] = str(exc)
        swarm.signal_all(signal.SIGTERM)
        summary["exit_codes"] = swarm.wait_exit(60.0)
    finally:
        swarm.close()
    summary["timeline"] = {k: v for k, v in tl.items() if not isinstance(v, (list, dict))}
    summary["entry"] = {k: v for k, v in tl.get("entry", {}).items() if k != "slots"}
    slots = tl.get("entry", {}).get("slots") or list(range(cfg.n))
    summary["slots"] = [int(s) + 1 for s in slots]
    result = score(cfg, truth, tl, slots, hover)
    series = result.pop("_series", None)
    summary.update(result)
    facts = {a.id: daemon_log_facts(out / f"agent{a.id}.log") for a in cfg.agents}
    summary["transitions"] = {j: f["transitions"] for j, f in facts.items()}
    summary["timing"] = {j: (f["exit"] or {}) for j, f in facts.items()}
    summary["failsafes"] = failsafes_of(summary["transitions"], times={j: f["times"] for j, f in facts.items()},
                                        land_at=tl.get("t_land"))
    summary["ok"] = summary["ok"] and not summary["failsafes"] and all(
        c == 0 for c in summary.get("exit_codes", {}).values())
    summary["flight"] = record_numbers(out / "records", cfg)  # as `sim-harness paper-flights` reports them
    write_truth_csv(truth, out / "truth.csv")
    if make_figures and series is not None:
        summary["figures"] = [p.name for p in figures(cfg, {"_series": series}, out / "figures")]
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    return summary
