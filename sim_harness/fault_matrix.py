"""The fault matrix: every network fault and attack of issue [4 of 5], on real processes over real zenoh.

    sim-harness faults [--config FILE] --out DIR [--case NAME ...] [--no-figures]

Each case flies its own swarm (``sim_harness.swarm.Swarm``: a router, one daemon process per agent on
the sim vehicle, mutual TLS, access control and signed commands on). The ground takes off and STARTs as
an operator would, injects the fault once the formation runs, watches ``observe`` s, then lands what
still flies and stops every process. The harness's ground publishes the ground heartbeat; an observer on
the ground (identity ``ground``) keeps a snapshot of every agent's mode and position every 0.1 s, and the
daemons' logs give each agent's phases.

A case passes when its own check holds *and* no daemon wrote a traceback, every daemon that was not
killed on purpose exited 0, and every one left its flight record. The table goes to
``DIR/faults.md`` and ``DIR/faults.json``, one figure per case to ``DIR/<case>.png`` (modes and the
least distance between two agents over time). Exit status 0 when every row passes.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime
import json
import re
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Awaitable, Callable

import numpy as np

from companion import keys, security, wire
from companion.config import SwarmConfig
from companion.ctl import SwarmView, _transport

from .swarm import Swarm, daemon_log_facts, in_mode, to_formation

F = wire.FlightMode
SCENARIO = Path(__file__).parent / "scenarios" / "faults.yaml"
FLYING = {"TAKING_OFF", "HOVER", "FORMATION", "HOLD", "LANDING", "FAILSAFE", "FAILSAFE_LAND", "STANDDOWN"}  # in the air


# ------------------------------------------------------------------ observing
@dataclass
class Observer:
    """The ground's view during a case: snapshots of (time, {agent: (mode name, position)})."""

    swarm: Swarm
    cfg: SwarmConfig
    snapshots: list[tuple[float, dict[int, tuple[str, np.ndarray]]]] = field(default_factory=list)
    commands: list[bytes] = field(default_factory=list)  # every CMD heard, as sent (signed)
    flags: dict[int, int] = field(default_factory=dict)  # every HEALTH flag each agent raised, OR-ed

    async def run(self, stop: asyncio.Event) -> None:
        prefix = self.cfg.transport.key_prefix or self.cfg.swarm
        view = SwarmView(self.cfg)
        tr = _transport(self.cfg, self.swarm.connect())
        async with tr:
            tr.subscribe(keys.all_states(prefix), view.on_state)
            tr.subscribe(keys.cmd(prefix), lambda k, p, t: (self.commands.append(p), view.on_cmd(k, p, t)))

            def on_health(k, p, t):
                view.on_health(k, p, t)
                for j, (h, _) in view.health.items():
                    self.flags[j] = self.flags.get(j, 0) | int(h.flags)

            tr.subscribe(keys.all_health(prefix), on_health)
            while not stop.is_set():
                now = time.time()
                self.snapshots.append((now, {j: (F(s.mode).name, np.array(s.position, float))
                                             for j, (s, recv) in view.states.items() if now - recv < 0.5}))
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(stop.wait(), 0.1)

    def min_distance(self, t0: float, t1: float = float("inf")) -> float:
        """The least horizontal distance between two flying agents in [t0, t1] (inf when fewer than two fly)."""
        best = float("inf")
        for t, snap in self.snapshots:
            if not t0 <= t <= t1:
                continue
            p = [pos for m, pos in snap.values() if m in FLYING]
            for a in range(len(p)):
                for b in range(a + 1, len(p)):
                    best = min(best, float(np.linalg.norm(p[a][:2] - p[b][:2])))
        return best


# ------------------------------------------------------------------ cases
@dataclass
class Ctx:
    swarm: Swarm
    obs: Observer
    cfg: SwarmConfig
    t_fault: float = 0.0
    t_end: float = 0.0  # the end of the observation (the ground then lands what flies)
    killed: set[int] = field(default_factory=set)
    notes: dict = field(default_factory=dict)

    @property
    def prefix(self) -> str:
        return self.cfg.transport.key_prefix or self.cfg.swarm

    @property
    def ids(self) -> list[int]:
        return [a.id for a in self.cfg.agents]


_TRANSITION = re.compile(r"^(\S+Z) \w+ companion\[\d+\]: transition: (\w+) -> (\w+): (.*)$")


def transitions(ctx: "Ctx", j: int) -> list[tuple[float, str, str, str]]:
    """Agent j's logged transitions: (time, from, to, why)."""
    out = []
    try:
        text = (ctx.swarm.out / f"agent{j}.log").read_text(errors="replace")
    except OSError:
        return out
    for line in text.splitlines():
        m = _TRANSITION.match(line)
        if m:
            t = datetime.datetime.strptime(m.group(1), "%Y-%m-%dT%H:%M:%S.%fZ").replace(
                tzinfo=datetime.timezone.utc).timestamp()
            out.append((t, m.group(2), m.group(3), m.group(4)))
    return out


def phase_at(ctx: "Ctx", j: int, t: float) -> str:
    """Agent j's flight phase at time t, from its log."""
    phase = "BOOT"
    for tt, _, to, _ in transitions(ctx, j):
        if tt <= t:
            phase = to
    return phase


def phases_after_fault(ctx: "Ctx", j: int) -> list[str]:
    """The phases agent j went through from the fault to the end of the observation."""
    return [to for tt, _, to, _ in transitions(ctx, j) if ctx.t_fault <= tt <= ctx.t_end]


@dataclass(frozen=True)
class Case:
    name: str
    fault: str
    expected: str
    inject: Callable[[Ctx], Awaitable[None]]
    check: Callable[[Ctx], tuple[bool, str]]
    observe: float = 8.0
    before_start: bool = False  # inject after take-off, before START
    configure: Callable[[SwarmConfig], SwarmConfig] | None = None  # the case's own changes to the config
    swarm_kw: dict = field(default_factory=dict)  # for Swarm(): routers, mode


def _fmt_modes(m: dict[int, str]) -> str:
    return "; ".join(f"{j}: {v}" for j, v in sorted(m.items()))


async def _no_cert(ctx: Ctx) -> None:
    from companion.config import TransportConfig
    from companion.transport.base import TransportError
    from companion.transport.zenoh_transport import ZenohTransport

    tr = ZenohTransport(TransportConfig(mode="client", connect=ctx.swarm.connect()))
    try:
        await tr.start()
        ctx.notes["connected"] = True
        kill = wire.Cmd(sender=0, seq=1, send_time=time.time(), command=wire.Command.KILL).encode()
        tr.publish(keys.cmd(ctx.prefix), kill)
    except TransportError as exc:
        ctx.notes["connected"] = False
        ctx.notes["error"] = str(exc)[:120]
    finally:
        await tr.close()


def _stays_in_formation(ctx: Ctx, extra: str = "") -> tuple[bool, str]:
    flying = [j for j in ctx.ids if j not in ctx.killed]
    ok = all(phase_at(ctx, j, ctx.t_fault) == "FORMATION" and not phases_after_fault(ctx, j) for j in flying)
    seen = {j: "FORMATION throughout" if not phases_after_fault(ctx, j) else " -> ".join(phases_after_fault(ctx, j))
            for j in flying}
    return ok, f"{_fmt_modes(seen)}{extra}"


def _check_no_cert(ctx: Ctx) -> tuple[bool, str]:
    ok, seen = _stays_in_formation(ctx)
    return ok and ctx.notes.get("connected") is False, f"connect refused: {not ctx.notes.get('connected')}; {seen}"


async def _forged_state(ctx: Ctx) -> None:
    """drone-3's certificate publishes agent 2's state 3 m off, 20 Hz for 3 s."""
    from companion.transport.zenoh_transport import for_swarm

    cfg = ctx.swarm.load()
    async with for_swarm(cfg, security.drone(3), ctx.swarm.connect()) as tr:
        seq = 1 << 30
        end = time.time() + 3.0
        while time.time() < end:
            now = time.time()
            msg = wire.State(sender=2, seq=seq, send_time=now, k=int(now / cfg.T) + 1, meas_time=now, dim=2,
                             position=(3.0, 3.0, 0.0), velocity=(0.0, 0.0, 0.0), mode=F.FORMATION)
            tr.publish(keys.state(ctx.prefix, 2), msg.encode())
            seq += 1
            await asyncio.sleep(cfg.T)


def _check_forged_state(ctx: Ctx) -> tuple[bool, str]:
    ok, seen = _stays_in_formation(ctx)
    forged = [pos for _, snap in ctx.obs.snapshots for j, (_, pos) in snap.items()
              if j == 2 and np.linalg.norm(pos[:2] - (3.0, 3.0)) < 0.5]
    return ok and not forged, f"forged positions the ground saw for agent 2: {len(forged)}; {seen}"


async def _forged_commands(ctx: Ctx) -> None:
    """What a compromised router could inject on the command key: an unsigned KILL and a KILL signed by a
    drone's key (published here with the ground's certificate, which access control lets through)."""
    cfg = ctx.swarm.load()
    tr = _transport(cfg, ctx.swarm.connect())
    async with tr:
        await asyncio.sleep(0.5)
        kill = wire.Cmd(sender=0, seq=7, send_time=time.time(), command=wire.Command.KILL).encode()
        drone = security.CommandSigner(security.load_identity(cfg.security.keys, security.drone(2)), ctx.prefix)
        for data in (kill, drone.sign(kill)):
            tr.publish(keys.cmd(ctx.prefix), data)
            await asyncio.sleep(0.2)


def _refusals(ctx: Ctx, text: str) -> int:
    return sum((ctx.swarm.out / f"agent{j}.log").read_text(errors="replace").count(text) for j in ctx.ids)


def _check_commands_refused(ctx: Ctx) -> tuple[bool, str]:
    """Every agent refused what came in (logged) and stayed in FORMATION."""
    ok, seen = _stays_in_formation(ctx)
    n = _refusals(ctx, "command refused")
    return ok and n >= len(ctx.ids), f"'command refused' logged {n} times; {seen}"


async def _replayed_command(ctx: Ctx) -> None:
    """A LAND signed by the ground's key 5 s ago, published now (a recorded command delayed), and the
    START heard at the beginning, replayed."""
    cfg = ctx.swarm.load()
    signer = security.CommandSigner(security.load_identity(cfg.security.keys, security.GROUND), ctx.prefix,
                                    clock=lambda: time.time_ns() - 5_000_000_000)
    land = signer.sign(wire.Cmd(sender=0, seq=9, send_time=time.time() - 5.0, command=wire.Command.LAND).encode())
    tr = _transport(cfg, ctx.swarm.connect())
    async with tr:
        await asyncio.sleep(0.5)
        for data in [land] + ctx.obs.commands[:1]:
            tr.publish(keys.cmd(ctx.prefix), data)
            await asyncio.sleep(0.2)


async def _kill_agent(ctx: Ctx) -> None:
    j = ctx.ids[-1]
    ctx.swarm.agents[j].send_signal(signal.SIGKILL)
    ctx.killed.add(j)


def _others_hover(ctx: Ctx, j: int) -> tuple[bool, str]:
    """Every agent but j left FORMATION for HOVER (PeerHold) and nothing else; the least distance kept."""
    others = [i for i in ctx.ids if i != j and i not in ctx.killed]
    seen = {i: phases_after_fault(ctx, i) for i in others}
    hover = all(p == ["HOVER"] for p in seen.values())
    d = ctx.obs.min_distance(ctx.t_fault, ctx.t_end)
    ok = hover and d >= ctx.cfg.safety.min_separation
    return ok, (f"others: {_fmt_modes({i: ' -> '.join(p) or 'no change' for i, p in seen.items()})}; "
                f"least distance {d:.2f} m (min_separation {ctx.cfg.safety.min_separation:g})")


def _check_kill_agent(ctx: Ctx) -> tuple[bool, str]:
    j = ctx.ids[-1]
    ok, seen = _others_hover(ctx, j)
    logged = sum((ctx.swarm.out / f"agent{i}.log").read_text(errors="replace").count(f"agent {j}: silent")
                 for i in ctx.ids if i != j)
    return ok and logged >= 1, f"{seen}; 'agent {j}: silent' logged {logged} times"


async def _kill_router(ctx: Ctx, outage: float = 5.0) -> None:
    ctx.swarm.kill_router(0)
    await asyncio.sleep(outage)
    log = open(ctx.swarm.out / "router-restarted.log", "w")
    ctx.swarm._logs.append(log)
    ctx.swarm.routers[0] = ctx.swarm.router = subprocess.Popen(
        ctx.swarm.router_args(0), stdout=log, stderr=subprocess.STDOUT, env=ctx.swarm.env)


async def _kill_one_of_two_routers(ctx: Ctx) -> None:
    ctx.swarm.kill_router(0)


async def _stop_ground(ctx: Ctx) -> None:
    ctx.swarm.stop_ground()


def _check_ground(ctx: Ctx) -> tuple[bool, str]:
    held = [j for j in ctx.ids if any(to == "HOLD" and why.startswith("GroundLost") for t, _, to, why in
                                      transitions(ctx, j) if ctx.t_fault <= t <= ctx.t_end)]
    landed = [j for j in ctx.ids if "FAILSAFE_LAND" in phases_after_fault(ctx, j)]
    ok = len(held) == len(ctx.ids) and len(landed) == len(ctx.ids)
    return ok, f"held on GroundLost: {held}; landed after ground_land_after: {landed}"


def _short_ground_land(cfg: SwarmConfig) -> SwarmConfig:
    return cfg.model_copy(update={"safety": cfg.safety.model_copy(update={"ground_timeout": 2.0,
                                                                          "ground_land_after": 4.0})})


def _check_router(ctx: Ctx) -> tuple[bool, str]:
    text = {j: (ctx.swarm.out / f"agent{j}.log").read_text(errors="replace") for j in ctx.ids}
    held = [j for j, t in text.items() if "-> HOLD: NetworkLost" in t or "-> HOLD: GroundLost" in t]
    landed = [j for j, t in text.items() if "-> FAILSAFE_LAND" in t]
    ok = len(held) == len(ctx.ids) and len(landed) == len(ctx.ids)
    return ok, f"held (network/ground lost): {held}; landed after the hold: {landed}"


def _sim_fault(name: str, agent: int = 2) -> Callable[[Ctx], Awaitable[None]]:
    """Inject the simulator fault ``name`` (Daemon._on_sim_fault) into ``agent``'s daemon."""

    async def inject(ctx: Ctx) -> None:
        tr = _transport(ctx.swarm.load(), ctx.swarm.connect())
        async with tr:
            await asyncio.sleep(0.5)
            tr.publish(keys.sim_fault(ctx.prefix, agent), name.encode())
            await asyncio.sleep(0.2)

    return inject


def _check_one_down(ctx: Ctx, j: int = 2, lands: bool = True) -> tuple[bool, str]:
    own = phases_after_fault(ctx, j)
    ok_own = own[:1] == ["HOLD"] and (("FAILSAFE_LAND" in own) if lands else True)
    ok, seen = _others_hover(ctx, j)
    return ok and ok_own, f"agent {j}: {' -> '.join(own) or 'no change'}; {seen}"


def _check_stall(ctx: Ctx) -> tuple[bool, str]:
    return _check_one_down(ctx, 2, lands=False)


async def _flood(ctx: Ctx) -> None:
    """drone-3's own key (what access control allows it), 6000 STATEs a second for 3 s, stamped 1 s ahead."""
    from companion.transport.zenoh_transport import for_swarm

    cfg = ctx.swarm.load()
    async with for_swarm(cfg, security.drone(3), ctx.swarm.connect()) as tr:
        end, seq = time.time() + 3.0, 1 << 30
        while time.time() < end:
            now = time.time() + 1.0
            for _ in range(60):
                msg = wire.State(sender=3, seq=seq, send_time=now, k=int(now / cfg.T), meas_time=now, dim=2,
                                 position=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0), mode=F.FORMATION)
                tr.publish(keys.state(ctx.prefix, 3), msg.encode())
                seq += 1
            await asyncio.sleep(0.01)


def _check_flood(ctx: Ctx) -> tuple[bool, str]:
    facts = {j: daemon_log_facts(ctx.swarm.out / f"agent{j}.log")["exit"] or {} for j in ctx.ids}
    missed = {j: f.get("missed_deadlines") for j, f in facts.items()}
    ticks = {j: f.get("ticks") or 0 for j, f in facts.items()}
    limited = _refusals(ctx, "rate_limited")
    landed = [j for j in ctx.ids if any(p in ("FAILSAFE_LAND", "LANDING") for p in phases_after_fault(ctx, j))]
    d = ctx.obs.min_distance(ctx.t_fault, ctx.t_end)
    keeps_rate = all(m is not None and m <= 0.02 * ticks[j] for j, m in missed.items())
    ok = limited >= 1 and not landed and keeps_rate and d >= ctx.cfg.safety.min_separation
    return ok, (f"rate_limited logged {limited} times; missed deadlines {missed} of {ticks} ticks; landed: "
                f"{landed or 'none'}; phases: "
                f"{_fmt_modes({j: ' -> '.join(phases_after_fault(ctx, j)) or 'no change' for j in ctx.ids})}; "
                f"least distance {d:.2f} m")


def _skewed(cfg: SwarmConfig) -> SwarmConfig:
    return cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"clock_offsets": {cfg.agents[-1].id: 0.3}})})


async def _start_anyway(ctx: Ctx) -> None:
    """START as the harness always does (no ctl start check), with one agent's clock 0.3 s off."""
    from companion.ctl import plan_entry, start_epoch

    await asyncio.sleep(4.0)  # clock sync: a few samples per peer
    view = await ctx.swarm.wait_for(lambda v: len(v.states) == v.cfg.n, 30)
    plan = plan_entry(ctx.swarm.load(), {j: s.position for j, (s, _) in view.states.items()})
    await ctx.swarm.command(wire.Command.START, epoch=start_epoch(ctx.cfg.T, 2.0, time.time()),
                            payload=plan.payload)


def _check_skew(ctx: Ctx) -> tuple[bool, str]:
    j = ctx.ids[-1]
    log = (ctx.swarm.out / f"agent{j}.log").read_text(errors="replace")
    refused = "START refused: this agent's clock" in log
    flagged = bool(ctx.obs.flags.get(j, 0) & wire.HealthFlag.CLOCK_UNSYNCED)
    formation = [i for i in ctx.ids if "FORMATION" in phases_after_fault(ctx, i) and
                 phase_at(ctx, i, ctx.t_end) == "FORMATION"]
    landed = [i for i in ctx.ids if any(p in ("FAILSAFE_LAND", "LANDING") for p in phases_after_fault(ctx, i))]
    d = ctx.obs.min_distance(ctx.t_fault, ctx.t_end)
    ok = refused and flagged and not formation and not landed and d >= ctx.cfg.safety.min_separation
    return ok, (f"agent {j} refused START: {refused}; CLOCK_UNSYNCED raised: {flagged}; in formation at the end: "
                f"{formation or 'none'}; landed: {landed or 'none'}; least distance {d:.2f} m")


CASES: list[Case] = [
    Case("no_certificate", "a client without a certificate connects and sends KILL",
         "cannot connect; the swarm keeps flying", _no_cert, _check_no_cert, observe=4.0),
    Case("forged_state", "drone 3's certificate publishes agent 2's state 3 m off for 3 s",
         "refused by access control; the swarm keeps flying", _forged_state, _check_forged_state, observe=5.0),
    Case("forged_command", "unsigned KILL and a KILL signed by a drone's key on the command key",
         "refused (signature); the swarm keeps flying", _forged_commands, _check_commands_refused, observe=4.0),
    Case("replayed_command", "a LAND signed 5 s ago, and the START replayed",
         "refused (stale, replayed); the swarm keeps flying", _replayed_command, _check_commands_refused, observe=4.0),
    Case("neighbour_killed", "SIGKILL of the last agent's daemon (its vehicle left where it was)",
         "the others log it and hover where they are (PeerHold: nobody knows where it is); nobody lands",
         _kill_agent, _check_kill_agent, observe=5.0),
    Case("router_killed", "SIGKILL of the only router for 5 s",
         "every agent holds (NetworkLost), then lands after hold_before_land", _kill_router, _check_router,
         observe=8.0),
    Case("router_failover", "two routers, daemons in peer mode connected to both; SIGKILL of one",
         "nothing changes: every agent stays in FORMATION", _kill_one_of_two_routers,
         lambda ctx: _stays_in_formation(ctx), observe=5.0, swarm_kw={"routers": 2}),
    Case("ground_lost", "the ground heartbeat stops",
         "every agent holds after safety.ground_timeout (2 s), lands after ground_land_after (4 s)",
         _stop_ground, _check_ground, observe=8.0, configure=_short_ground_land),
    Case("mocap_lost", "agent 2's mocap stops",
         "agent 2 holds, then lands; the others hover where they are (PeerHold); separation kept", _sim_fault("mocap_off"),
         _check_one_down, observe=8.0),
    Case("stalled_agent", "agent 2's loop blocks for 1 s",
         "agent 2 holds (watchdog), then lands after hold_before_land; the others hover where they are; "
         "separation kept", _sim_fault("stall"),
         _check_stall, observe=5.0),
    Case("clock_skew", "the last agent's clock runs 0.3 s off; START sent anyway",
         "it refuses START and raises CLOCK_UNSYNCED; the others hover with it instead of flying into it; "
         "nobody lands", _start_anyway, _check_skew, observe=8.0, before_start=True, configure=_skewed),
    Case("state_flood", "drone 3's key floods its own state key, 6000/s stamped 1 s ahead, for 3 s",
         "rate-limited before decode and counted (if agent 3's own states are crowded out, the others hover); "
         "nobody lands; every loop keeps its rate", _flood, _check_flood, observe=5.0),
]


# ------------------------------------------------------------------ running
def _tracebacks(out: Path) -> list[str]:
    return [p.name for p in sorted(out.glob("*.log")) if "Traceback (most recent call last)" in
            p.read_text(errors="replace")]


async def _fly(case: Case, ctx: Ctx) -> None:
    stop = asyncio.Event()
    watcher = asyncio.ensure_future(ctx.obs.run(stop))
    try:
        if case.before_start:
            await ctx.swarm.wait_for(lambda v: len(v.states) == v.cfg.n, 60)
            await ctx.swarm.command(wire.Command.TAKEOFF, arg=ctx.cfg.vehicle.takeoff_altitude)
            await ctx.swarm.wait_for(in_mode(F.HOVER), 60)
            ctx.t_fault = time.time()
            await case.inject(ctx)
        else:
            epoch = await to_formation(ctx.swarm, lead=2.0, timeout=60.0)
            await asyncio.sleep(max(0.0, epoch + 3.0 - time.time()))
            ctx.t_fault = time.time()
            await case.inject(ctx)
        await asyncio.sleep(max(0.0, ctx.t_fault + case.observe - time.time()))
        ctx.t_end = time.time()
        await ctx.swarm.command(wire.Command.LAND)
        with contextlib.suppress(TimeoutError):
            await ctx.swarm.wait_for(lambda v: all(F(s.mode) in (F.LANDED, F.IDLE, F.KILLED) for s, _ in
                                                   v.states.values()), 20.0)
    finally:
        stop.set()
        await watcher


def run_case(case: Case, cfg: SwarmConfig, out: Path, figures: bool = True) -> dict:
    swarm = Swarm(case.configure(cfg) if case.configure else cfg, out / case.name, **case.swarm_kw)
    ctx = Ctx(swarm, Observer(swarm, swarm.load()), swarm.load())
    row = {"case": case.name, "fault": case.fault, "expected": case.expected}
    try:
        swarm.start()
        asyncio.run(_fly(case, ctx))
        swarm.signal_all(signal.SIGTERM)
        codes = swarm.wait_exit(30.0)
    except Exception as exc:  # noqa: BLE001 - a case that cannot run is a failed row, not a crash
        codes = {j: p.poll() for j, p in swarm.agents.items()}
        ctx.notes["verdict"] = (False, f"the case did not run: {type(exc).__name__}: {exc}")
    finally:
        swarm.close()
    if "verdict" not in ctx.notes:
        ctx.notes["verdict"] = case.check(ctx)
    ok, observed = ctx.notes["verdict"]
    bad_exit = {j: c for j, c in codes.items() if j not in ctx.killed and c != 0}
    tracebacks = _tracebacks(swarm.out)
    records = {int(p.name.split("-agent")[1].split("-")[0]) for p in swarm.records()}
    lost = [j for j in ctx.ids if j not in ctx.killed and j not in records]
    problems = ([f"exit codes {bad_exit}"] if bad_exit else []) + \
               ([f"tracebacks in {tracebacks}"] if tracebacks else []) + ([f"no record from {lost}"] if lost else [])
    row.update(observed="; ".join([observed] + problems), ok=bool(ok and not problems),
               least_distance_m=round(ctx.obs.min_distance(ctx.t_fault), 3))
    if figures:
        _figure(case, ctx, out / f"{case.name}.png")
    return row


_MODE_ORDER = [m.name for m in F]  # the wire's flight modes, in their order


def _figure(case: Case, ctx: Ctx, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    snaps = ctx.obs.snapshots
    if not snaps:
        return
    t0 = snaps[0][0]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for j in ctx.ids:
        ts = [t - t0 for t, s in snaps if j in s]
        ms = [_MODE_ORDER.index(s[j][0]) + 0.08 * (j - 1) for _, s in snaps if j in s]  # apart, to see each
        a1.step(ts, ms, where="post", label=f"agent {j}")
    a1.set_yticks(range(len(_MODE_ORDER)), _MODE_ORDER, fontsize=7)
    a1.legend(fontsize=7, loc="upper left")
    dist = [ctx.obs.min_distance(t, t) for t, _ in snaps]
    a2.plot([t - t0 for t, _ in snaps], [d if np.isfinite(d) else np.nan for d in dist], color="k")
    a2.axhline(ctx.cfg.safety.min_separation, color="r", ls="--", lw=0.8, label="min_separation")
    a2.set_ylabel("least distance (m)")
    a2.set_xlabel("s")
    a2.legend(fontsize=7)
    for a in (a1, a2):
        a.axvline(ctx.t_fault - t0, color="tab:orange", lw=1)
    a1.set_title(f"{case.name}: {case.fault}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def run(cfg: SwarmConfig, out: Path, names: list[str] | None = None, figures: bool = True) -> list[dict]:
    known = {c.name: c for c in CASES}
    unknown = [n for n in names or [] if n not in known]
    if unknown:
        raise ValueError(f"unknown case(s) {unknown}; the cases are {list(known)}")
    out.mkdir(parents=True, exist_ok=True)
    rows = [run_case(known[n], cfg, out, figures) for n in (names or list(known))]
    (out / "faults.json").write_text(json.dumps(rows, indent=2))
    lines = ["| case | fault | expected safe behaviour | observed | pass |", "|---|---|---|---|---|"]
    lines += [f"| {r['case']} | {r['fault']} | {r['expected']} | {r['observed']} | {'yes' if r['ok'] else 'NO'} |"
              for r in rows]
    (out / "faults.md").write_text("\n".join(lines) + "\n")
    return rows
