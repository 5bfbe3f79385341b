"""Ground control: ``companion ctl {takeoff,start,land,hold,kill,formation,status,monitor} --config FILE``.

Commands go out as CMD messages on <prefix>/cmd with sender id 0 (the ground
station; daemons ignore commands from anyone else). ``start`` sends a common
epoch, a tick boundary ``--lead`` seconds ahead, so that every agent's
formation starts at the same sample. Before it, ``start`` listens to the
agents' STATE and plans the way in (:func:`plan_entry`): with
``formation.assign: auto`` it assigns the slots (sent as ``assign=...`` in the
START, so that every daemon uses the same), and it refuses to start when the
straight-line paths from where the agents hover to their slots come closer
than ``safety.min_separation`` (unless ``--force``). ``status`` prints one
table of what the agents publish; ``monitor`` keeps it live (modes, delays
per edge, Df) and publishes the ground heartbeat meanwhile (companion.ground:
once the daemons have heard it, closing the monitor in the air holds, then
lands the swarm, unless another ground process such as the mocap bridge
still sends it).
"""

from __future__ import annotations

import asyncio
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from . import keys, security, wire
from .config import SwarmConfig
from .core.assignment import Clearance, assign_slots, entry_clearance, path_clearance
from .core.formation import RigidEntry, entry, entry_from_hover, sample, started_formation
from .scenario import build

GROUND = 0

_F = wire.FlightMode
#: what ``status`` and ``monitor`` print for each wire mode: a hover and a failsafe hold, a landing, a failsafe
#: landing and a stand-down are different things to an operator
MODE_LABELS: dict[wire.FlightMode, str] = {
    _F.UNKNOWN: "unknown", _F.IDLE: "idle", _F.TAKING_OFF: "taking off", _F.HOVER: "hover",
    _F.FORMATION: "formation", _F.LANDING: "landing", _F.LANDED: "landed", _F.HOLD: "hold (failsafe)",
    _F.FAILSAFE_LAND: "failsafe land", _F.STANDDOWN: "standdown", _F.FAILSAFE: "failsafe", _F.KILLED: "killed",
}
FAILSAFE_MODES = frozenset({_F.HOLD, _F.FAILSAFE_LAND, _F.STANDDOWN, _F.FAILSAFE, _F.KILLED})


def mode_label(mode: int, markup: bool = False) -> str:
    """The operator's name of a wire mode; with ``markup``, failsafes in red (rich markup)."""
    m = wire.FlightMode(mode)
    label = MODE_LABELS[m]
    return f"[bold red]{label}[/bold red]" if markup and m in FAILSAFE_MODES else label


def _transport(cfg: SwarmConfig, connect: list[str] | None, identity: str = security.GROUND):
    from .transport.zenoh_transport import for_swarm

    return for_swarm(cfg, identity, connect)


@dataclass(frozen=True)
class EntryPlan:
    """How the agents enter the formation at START: ``slots`` (1-based slot of agent
    i at index i - 1; None: agent i takes slot i, no payload) and the straight-line
    ``clearance`` of the way in (its ``i``, ``j`` are 0-based agent indices)."""

    slots: tuple[int, ...] | None
    clearance: Clearance
    positions: tuple[tuple[float, ...], ...] | None = None  # where each agent hovers, with formation.entry

    @property
    def payload(self) -> str:
        return wire.format_start_payload(self.slots, self.positions)

    def describe(self) -> str:
        c = self.clearance
        text = "" if self.slots is None else "slots " + ", ".join(
            f"{i}->{s}" for i, s in enumerate(self.slots, 1)) + "; "
        if math.isinf(c.distance):
            return text + "no pair to check"
        return text + f"entry clearance {c.distance:.2f} m (agents {c.i + 1} and {c.j + 1}, {c.s:.0%} of the way in)"


def plan_entry(cfg: SwarmConfig, positions: Mapping[int, Sequence[float]], target: int = 0) -> EntryPlan:
    """Slots and the straight-line clearance from ``positions`` (agent id -> where it
    hovers, ENU) to the slots' positions at the formation's sample kappa = 0.

    With k11 = 0 the formation's centre is free, so the slots are taken about the
    agents' own centroid. With ``target`` only that agent moves. Raises ValueError
    (a message for the operator) when an agent's position is missing."""
    n, d = cfg.n, cfg.axes
    missing = [a.id for a in cfg.agents if a.id not in positions]
    if missing:
        raise ValueError(f"agent{'s' * (len(missing) > 1)} {', '.join(map(str, missing))} not heard: every "
                         "position is needed to plan the way in")
    p = np.array([np.asarray(positions[i], dtype=float)[:d] for i in range(1, n + 1)])
    sc = build(cfg)
    slots = sample(sc.formation, [0], cfg.T, exact=sc.exact).hp[0]
    if cfg.formation.entry > 0 and not target:
        probe = entry(sc.formation, p, cfg.formation.entry)
        if isinstance(probe, RigidEntry):  # the entry's frame starts turned back: assign in that frame
            slots = probe.start_slots()
    auto = cfg.formation.assign == "auto"
    if auto and target:
        raise ValueError("formation.assign: auto assigns the slots of the whole swarm: start it without --target")
    perm = assign_slots(p, slots) if auto else np.arange(n)
    assigned = tuple(int(s) + 1 for s in perm) if auto else None
    if cfg.formation.entry > 0 and not target:
        # the formation starts where the agents hover and blends into the shape: check the paths h gives
        shape = entry_from_hover(sc.formation, p, perm, cfg.formation.entry)
        kk = np.arange(int(math.ceil((cfg.formation.entry + 1.0) / cfg.T)) + 1)
        c = path_clearance(sample(shape, kk, cfg.T, exact=sc.exact).hp)
        agent_of = np.argsort(perm)  # slot -> agent index
        c = Clearance(c.distance, int(agent_of[c.i]), int(agent_of[c.j]), c.s)
        rounded = tuple(tuple(round(float(x), 2) for x in row) for row in p)
        return EntryPlan(assigned, c, rounded)
    goal = slots[perm]
    if target:
        goal = np.where(np.arange(n)[:, None] == target - 1, goal, p)  # the others stay where they are
    elif cfg.gains.k11 == 0:
        goal = goal + (p.mean(axis=0) - goal.mean(axis=0))
    return EntryPlan(assigned, entry_clearance(p, goal))


def start_epoch(T: float, lead: float, now: float) -> float:
    """The first tick boundary at least ``lead`` seconds from now."""
    return math.ceil((now + lead) / T) * T


async def send(cfg: SwarmConfig, command: wire.Command, *, target: int = 0, epoch: float | None = None,
               arg: float = 0.0, payload: str = "", connect=None, repeat: int = 3) -> wire.Cmd:
    """Publish a command (a few times, 50 ms apart: zenoh best-effort; daemons act on it once)."""
    tr = _transport(cfg, connect)
    prefix = cfg.transport.key_prefix or cfg.swarm
    seq = wire.SeqCounter()
    signer = (security.CommandSigner(security.load_identity(cfg.security.keys, security.GROUND), prefix)
              if cfg.security.enabled else None)
    async with tr:
        await asyncio.sleep(0.5)  # let the session find its peers before publishing
        msg = wire.Cmd(sender=GROUND, seq=seq.next(wire.Kind.CMD), send_time=time.time(), command=command,
                       target=target, epoch=epoch, arg=arg, payload=payload)
        data = msg.encode() if signer is None else signer.sign(msg.encode())
        for _ in range(repeat):
            tr.publish(keys.cmd(prefix), data)
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.2)
    return msg


class SwarmView:
    """What the ground hears: the newest STATE and HEALTH of each agent, and Df."""

    def __init__(self, cfg: SwarmConfig):
        self.cfg = cfg
        self.sc = build(cfg)
        self.states: dict[int, tuple[wire.State, float]] = {}
        self.health: dict[int, tuple[wire.Health, float]] = {}
        self.k0: int | None = None
        self.sigma = np.arange(cfg.n)  # the slot of each agent (0-based), from the START heard
        self.formation = self.sc.formation  # and the formation it started (with its entry)
        self.drops = wire.DropCounter()

    def on_state(self, key, payload, recv):
        msg, _ = wire.safe_decode(wire.Kind.STATE, payload, expected_id=keys.agent_id(key), now=recv,
                                  drops=self.drops)
        if msg is not None and 1 <= msg.sender <= self.cfg.n:
            self.states[msg.sender] = (msg, recv)

    def on_health(self, key, payload, recv):
        msg, _ = wire.safe_decode(wire.Kind.HEALTH, payload, expected_id=keys.agent_id(key), now=recv,
                                  drops=self.drops)
        if msg is not None and 1 <= msg.sender <= self.cfg.n:
            self.health[msg.sender] = (msg, recv)

    def on_cmd(self, key, payload, recv) -> wire.Cmd | None:
        """Learn a START's epoch and slots; returns the decoded command (None: not one)."""
        msg, _ = wire.safe_decode(wire.Kind.CMD, security.strip_signature(payload), now=recv)
        if msg is not None and msg.command == wire.Command.START and msg.epoch is not None:
            self.k0 = math.floor(msg.epoch / self.cfg.T + 1e-9)
            slots = msg.assignment
            self.sigma = np.arange(self.cfg.n) if slots is None or len(slots) != self.cfg.n else np.array(slots) - 1
            try:  # the formation the daemons fly: entered from where they hovered
                self.formation = started_formation(self.sc.formation, msg.hover_positions, self.sigma,
                                                   self.cfg.formation.entry)
            except ValueError:  # the daemons reject such a START too
                self.formation = self.sc.formation
        return msg

    def formation_error(self) -> float | None:
        """Df over the agents' newest states (each at its own sample), when the start is known."""
        if self.k0 is None or not self.states:
            return None
        d = self.cfg.axes
        total = 0.0
        for j, (s, _) in self.states.items():
            if s.mode != wire.FlightMode.FORMATION:
                return None
            h = sample(self.formation, [max(s.k - self.k0, 0)], self.cfg.T, exact=self.sc.exact)
            m = self.sigma[j - 1]
            e = np.concatenate([np.array(s.position[:d]) - h.hp[0, m], np.array(s.velocity[:d]) - h.hv[0, m]])
            total += float(e @ e)
        return math.sqrt(total)

    def table(self):
        from rich.table import Table

        now = time.time()
        t = Table(title=f"swarm {self.cfg.swarm}: {len(self.states)}/{self.cfg.n} agents heard")
        for col in ("agent", "mode", "k", "age ms", "position", "clock ms", "edges (id: mean/p95 ms, tau, loss)",
                    "flags"):
            t.add_column(col)
        for a in self.cfg.agents:
            st = self.states.get(a.id)
            hl = self.health.get(a.id)
            if st is None:
                t.add_row(str(a.id), "[red]not heard[/red]", "", "", "", "", "", "")
                continue
            s, recv = st
            edges = flags = clock = ""
            if hl is not None:
                h = hl[0]
                edges = " ".join(f"{e.neighbour}:{e.mean_ms:.0f}/{e.p95_ms:.0f},{e.tau_samples},{e.loss:.0%}"
                                 + ("" if e.active else "*") for e in h.edges)
                flags = str(h.flags.name or "") if h.flags else ""
                clock = f"{h.clock_offset_s * 1e3:+.1f}"  # the peer clock furthest off this agent's
            pos = ", ".join(f"{x:+.2f}" for x in s.position[: self.cfg.axes])
            t.add_row(str(a.id), mode_label(s.mode, markup=True), str(s.k), f"{(now - recv) * 1e3:.0f}", pos, clock,
                      edges, flags)
        df = self.formation_error()
        t.caption = f"Df = {df:.3f}" if df is not None else "Df: needs every agent in FORMATION and a START seen"
        return t


async def watch(cfg: SwarmConfig, seconds: float | None, connect=None, live: bool = False,
                heartbeat: bool | None = None) -> SwarmView:
    """Listen for ``seconds`` (None: until interrupted); ``live``: a live table (``ctl monitor``).
    ``heartbeat`` (default: with ``live``) publishes the ground heartbeat meanwhile (companion.ground); the
    one-shot listens of ``status`` and ``start`` do not, or the daemons would miss it once they exit."""
    from .ground import heartbeat as ground_heartbeat

    view = SwarmView(cfg)
    prefix = cfg.transport.key_prefix or cfg.swarm
    tr = _transport(cfg, connect)
    async with tr, ground_heartbeat(tr, prefix, enabled=live if heartbeat is None else heartbeat):
        tr.subscribe(keys.all_states(prefix), view.on_state)
        tr.subscribe(keys.all_health(prefix), view.on_health)
        tr.subscribe(keys.cmd(prefix), view.on_cmd)
        if live:
            from rich.live import Live

            end = None if seconds is None else time.time() + seconds
            with Live(view.table(), refresh_per_second=4) as lv:
                while end is None or time.time() < end:
                    await asyncio.sleep(0.25)
                    lv.update(view.table())
        else:
            await asyncio.sleep(seconds or 2.0)
    return view


def _refused(msg: str, force: bool) -> bool:
    """Print why a START is refused and return True; with --force, print a warning and return False."""
    if not force:
        print(f"companion: start refused: {msg} (--force starts anyway)", file=sys.stderr)
        return True
    print(f"companion: warning: {msg}; starting anyway (--force)", file=sys.stderr)
    return False


def _start_plan(args, cfg: SwarmConfig, connect) -> EntryPlan | None | int:
    """Listen to the agents and plan the way in; an exit status when the start is refused."""
    force = getattr(args, "force", False)
    view = asyncio.run(watch(cfg, args.wait, connect))
    unsynced = sorted(j for j, (h, _) in view.health.items() if h.flags & wire.HealthFlag.CLOCK_UNSYNCED)
    if unsynced:
        which = ", ".join(f"{j} (peer clock up to {view.health[j][0].clock_offset_s * 1e3:+.1f} ms off)"
                          for j in unsynced)
        msg = (f"agent(s) {which} report CLOCK_UNSYNCED: a peer's clock is off theirs by more than "
               f"safety.clock_offset_warn = {cfg.safety.clock_offset_warn:g} s, or their own time sync (chrony) is "
               f"unsynchronised or off by more than safety.clock_offset_max = {cfg.safety.clock_offset_max:g} s "
               f"(their log says which); they would refuse the START and the others would fly around them: fix "
               f"their time sync first")
        if _refused(msg, force):
            return 1
    try:
        plan = plan_entry(cfg, {j: s.position for j, (s, _) in view.states.items()}, args.target)
    except ValueError as exc:
        if not force:
            print(f"companion: start refused: {exc} (--force starts without the check)", file=sys.stderr)
            return 1
        print(f"companion: warning: {exc}; starting anyway (--force), agent i takes slot i", file=sys.stderr)
        return None
    c, sep = plan.clearance, cfg.safety.min_separation
    if c.distance < sep:
        how = ("even with formation.assign: auto" if plan.slots is not None else
               "set formation.assign: auto to let the ground assign the slots")
        msg = (f"flying straight in from where they hover to their slots, agents {c.i + 1} and {c.j + 1} come "
               f"within {c.distance:.2f} m of each other ({c.s:.0%} of the way in), closer than "
               f"safety.min_separation = {sep:g} m; {how}, or move them")
        if _refused(msg, force):
            return 1
    return plan


def main(args, cfg: SwarmConfig) -> int:
    from rich.console import Console

    C = wire.Command
    connect = args.connect or None
    try:
        if args.action == "takeoff":
            asyncio.run(send(cfg, C.TAKEOFF, target=args.target, arg=args.altitude or cfg.vehicle.takeoff_altitude,
                             connect=connect))
        elif args.action == "start":
            plan = _start_plan(args, cfg, connect)
            if isinstance(plan, int):
                return plan
            epoch = start_epoch(cfg.T, args.lead, time.time())
            asyncio.run(send(cfg, C.START, target=args.target, epoch=epoch, connect=connect,
                             payload=plan.payload if plan is not None else ""))
            print(f"start: formation epoch {epoch:.3f} (in {epoch - time.time():.1f} s), "
                  f"sample k0 = {math.floor(epoch / cfg.T + 1e-9)}" + (f"; {plan.describe()}" if plan else ""))
        elif args.action in ("land", "hold", "kill"):
            asyncio.run(send(cfg, {"land": C.LAND, "hold": C.HOLD, "kill": C.KILL}[args.action], target=args.target,
                             connect=connect))
        elif args.action == "formation":
            text = open(args.file, encoding="utf-8").read()
            at = time.time() + args.lead
            asyncio.run(send(cfg, C.SET_FORMATION, target=args.target, epoch=at, payload=text, connect=connect))
        elif args.action == "status":
            view = asyncio.run(watch(cfg, args.wait, connect))
            Console().print(view.table())
            return 0 if len(view.states) == cfg.n else 1
        elif args.action == "monitor":
            asyncio.run(watch(cfg, args.duration, connect, live=True))
    except KeyboardInterrupt:
        return 0
    except (OSError, wire.WireError) as exc:
        print(f"companion: error: {exc}", file=sys.stderr)
        return 2
    return 0
