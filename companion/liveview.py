"""The live view: the swarm in Foxglove, served over the Foxglove WebSocket protocol.

    python -m companion.liveview --config swarm.yaml [--port 8765] [--host 127.0.0.1]
                                 [--connect ENDPOINT]... [--rate HZ] [--duration S]

``companion ground`` starts it as one of its children (``--view-port``, ``--view-host``, ``--no-view``);
it also runs on its own, on any machine that reaches the swarm's router. It needs the optional
``foxglove-sdk`` package: ``pip install 'companion[view]'`` (without it: one error line, exit 2).

It joins the swarm's zenoh network as the ground does (``companion ctl``'s transport: the ``ground``
identity, a client of the config's routers; with ``security.enabled`` the ground's key and certificate),
subscribes to every agent's STATE and HEALTH, to the MOCAP poses and to the commands (only to learn the
epoch and the slots of a START), decodes everything with :func:`companion.wire.safe_decode` (bad bytes
are counted and dropped, never raised) and serves, on ``ws://HOST:PORT`` (default ``127.0.0.1:8765``,
Foxglove's default connection):

``/swarm/scene`` (``foxglove.SceneUpdate``, at ``--rate``, default 10 Hz)
    Frame ``world``: the swarm's ENU frame (x east, y north, z up, metres). One entity ``agent-N`` per
    agent heard: a 15 cm cube at its STATE position coloured by its flight mode (green formation,
    yellow hover, blue taking off / landing, grey idle / landed, red every failsafe: hold, failsafe land,
    standdown, failsafe, killed; dark grey once no STATE came for 1 s), a label ``N name: mode``, while
    it flies the formation a translucent green sphere at its formation target h_i with a line to it,
    and a small white sphere at its newest MOCAP pose (converted to ENU from the frame the pose names).
``/agent/N/state`` (JSON, every STATE)
    ``mode``, ``mode_code``, ``k``, ``meas_time``, ``age_ms`` (receive minus measurement time),
    ``position`` and ``velocity`` (``{x, y, z}``), ``flags`` (names), ``target`` (h_i) and ``error``
    (position minus h_i), both null when h_i is not known.
``/agent/N/health`` (JSON, every HEALTH, 1 Hz)
    ``flags`` decoded as names, ``missed_deadlines``, ``jitter_p99_ms``, ``loop_rate_hz``,
    ``clock_offset_s`` and ``clock_offset_over_max`` (beyond ``safety.clock_offset_max``), ``edges``
    (per neighbour: mean / p95 / max delay in ms, tau in samples, loss, active).
``/agent/N/mocap`` (JSON, at ``--rate``)
    The newest MOCAP pose: its own ``frame``, ``position`` and ``quaternion`` converted to ENU, ``age_ms``.
``/swarm/df`` (JSON, at ``--rate``)
    ``df``: Df = ||x - h||_2 over every agent, both channels (position, velocity) and every axis, each
    agent at the sample of its newest STATE (as ``ctl monitor``); ``df_rel``: the same about the agents'
    mean error (the common offset taken out: what a free formation centre, k11 = 0, leaves); ``heard``,
    ``in_formation``, ``epoch_known``, ``drops`` (dropped messages by reason), and ``reason`` when Df is
    null: it needs every agent heard within 1 s, all in formation, and the START seen.
``/swarm/log`` (``foxglove.Log``, at ``--rate``)
    The swarm's events, for a Log panel: each agent's mode changes (a failsafe mode at level warning), a
    HEALTH flag raised (warning) or cleared, an agent silent for 1 s and heard again, and every command
    heard on the command key (its name, its target, a START's epoch), named by agent or ``ground``.

``deploy/foxglove-layout.json`` (made by :func:`layout`, ``--write-layout FILE``) arranges these in a
"live" tab and a flight record's channels (``/companion/tick``, ``/companion/event``,
``/companion/health``) in a "record" tab: Foxglove, Layouts, Import from file.

What it does not know, and does not do:

* h_i (and so Df) needs the START's epoch (and its ``assign=`` slots and ``from=`` hover points). The
  view learns them from the START it hears. A view started (or restarted) after the START does not know
  them: it draws no target and publishes ``df: null`` with the reason until the next START. The daemons
  do not publish their epoch.
* A 2-D swarm (``axes: 2``) sends no height: STATE carries z = 0, so the agents are drawn in the z = 0
  plane; the MOCAP markers show the measured height.
* It publishes no ground heartbeat (companion.ground): closing the view changes nothing for the daemons.
* The WebSocket has no authentication: it binds to 127.0.0.1 by default; ``--host 0.0.0.0`` serves the
  swarm's telemetry to the whole network (or use an SSH tunnel: ``ssh -L 8765:localhost:8765 ground``).

Foxglove: "Open connection", "Foxglove WebSocket", ``ws://HOST:8765``; a 3D panel with the display frame
``world`` shows ``/swarm/scene``, a Raw Messages or Plot panel the JSON channels (e.g.
``/agent/1/state.position.x``, ``/swarm/df.df``). foxglove-sdk 0.30 speaks the subprotocol
``foxglove.sdk.v1``: a current Foxglove app connects, an old Foxglove Studio that offers only
``foxglove.websocket.v1`` is refused.

SIGINT / SIGTERM (or ``--duration``) close the zenoh session and the server and exit 0. Exit 1 when the
router cannot be reached or the port cannot be bound, 2 for a bad config or a missing foxglove-sdk.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import json
import logging
import math
import signal
import socket
import sys
import time
from collections import OrderedDict, deque

import numpy as np

from . import frames, keys, wire
from .config import ConfigError, SwarmConfig, load_config
from .core.formation import sample
from .ctl import FAILSAFE_MODES, MODE_LABELS, SwarmView

log = logging.getLogger("companion.liveview")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
DEFAULT_RATE = 10.0  # Hz: the scene, the mocap and the Df channels
LOG_KEEP = 1000  # log entries kept for /swarm/log between two publishes (the oldest go first)
STALE_AFTER = 1.0  # s without a STATE (or a MOCAP pose): drawn as stale, left out of Df
INSTALL_HINT = "pip install 'companion[view]'"

_F = wire.FlightMode
MODE_COLOURS: dict[wire.FlightMode, tuple[float, float, float]] = {
    _F.UNKNOWN: (0.85, 0.85, 0.85), _F.IDLE: (0.6, 0.6, 0.6), _F.LANDED: (0.6, 0.6, 0.6),
    _F.TAKING_OFF: (0.25, 0.55, 1.0), _F.LANDING: (0.25, 0.55, 1.0), _F.HOVER: (1.0, 0.8, 0.1),
    _F.FORMATION: (0.15, 0.8, 0.3), **{m: (0.9, 0.1, 0.1) for m in FAILSAFE_MODES},
}
STALE_COLOUR = (0.3, 0.3, 0.3)
CUBE = 0.15  # m
TARGET = 0.12  # m, the sphere at h_i
MARKER = 0.06  # m, the sphere at the MOCAP pose


def available() -> bool:
    """Whether foxglove-sdk is installed (``companion[view]``)."""
    return importlib.util.find_spec("foxglove") is not None


def flag_names(flags: int) -> list[str]:
    """The names of the HealthFlag bits set in ``flags``."""
    return [m.name for m in wire.HealthFlag if m.value and int(flags) & m.value]


def _vec(p) -> dict[str, float]:
    p = [float(x) for x in p]
    return {"x": p[0], "y": p[1], "z": p[2] if len(p) > 2 else 0.0}


def _xyz(p) -> np.ndarray:
    """A position of ``axes`` (2 or 3) components as an ENU 3-vector (z = 0 in 2-D)."""
    p = np.asarray(p, dtype=float)
    return p[:3] if p.size >= 3 else np.concatenate([p, np.zeros(3 - p.size)])


class LiveModel:
    """What the view has heard (a :class:`~companion.ctl.SwarmView`, plus the MOCAP poses), and what it
    publishes, as plain data (no foxglove): the JSON of each channel and the scene's contents."""

    def __init__(self, cfg: SwarmConfig, clock=time.time):
        self.cfg, self.clock = cfg, clock
        self.view = SwarmView(cfg)
        self.names = {a.id: a.name or f"agent {a.id}" for a in cfg.agents}
        self.mocap: dict[int, tuple[wire.Mocap, np.ndarray, np.ndarray, float]] = {}
        self._h: OrderedDict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self.logs: deque[dict] = deque(maxlen=LOG_KEEP)  # what /swarm/log has still to publish
        self._modes: dict[int, int] = {}  # each agent's mode at its last STATE
        self._flags: dict[int, int] = {}  # each agent's flags at its last HEALTH
        self._stale: set[int] = set()  # agents reported silent

    def _log(self, level: str, name: str, message: str, t: float | None = None) -> None:
        self.logs.append({"time": self.clock() if t is None else t, "level": level, "name": name,
                          "message": message})

    # ------------------------------------------------------------ network input (never raises)
    def on_state(self, key, payload, recv) -> int | None:
        """The agent whose newest STATE this is, or None when it was dropped. A mode change is logged."""
        agent = self._changed(self.view.states, self.view.on_state, key, payload, recv)
        if agent is not None:
            mode = int(self.view.states[agent][0].mode)
            before = self._modes.get(agent)
            self._modes[agent] = mode
            if agent in self._stale:
                self._stale.discard(agent)
                self._log("info", self._who(agent), "heard again", recv)
            if mode != before:
                label = MODE_LABELS[_F(mode)]
                text = f"mode {label}" if before is None else f"mode {MODE_LABELS[_F(before)]} -> {label}"
                self._log("warning" if _F(mode) in FAILSAFE_MODES else "info", self._who(agent), text, recv)
        return agent

    def on_health(self, key, payload, recv) -> int | None:
        """The agent whose newest HEALTH this is, or None. A flag raised or cleared is logged."""
        agent = self._changed(self.view.health, self.view.on_health, key, payload, recv)
        if agent is not None:
            flags = int(self.view.health[agent][0].flags)
            before = self._flags.get(agent, 0)
            self._flags[agent] = flags
            raised, cleared = flag_names(flags & ~before), flag_names(before & ~flags)
            if raised:
                self._log("warning", self._who(agent), "raised " + ", ".join(raised), recv)
            if cleared:
                self._log("info", self._who(agent), "cleared " + ", ".join(cleared), recv)
        return agent

    def _who(self, agent: int) -> str:
        name = self.names.get(agent, "")
        return f"agent {agent}" + (f" {name}" if name and name != f"agent {agent}" else "")

    def check_stale(self, now: float) -> None:
        """Log an agent that was heard and has gone silent (once, until it is heard again)."""
        for agent, (_s, recv) in self.view.states.items():
            if agent not in self._stale and now - recv > STALE_AFTER:
                self._stale.add(agent)
                self._log("warning", self._who(agent), f"no STATE for {STALE_AFTER:g} s", now)

    def on_cmd(self, key, payload, recv) -> None:
        before = (self.view.k0, tuple(self.view.sigma), id(self.view.formation))
        msg = self.view.on_cmd(key, payload, recv)
        if msg is not None:
            target = "every agent" if not msg.target else f"agent {msg.target}"
            extra = f" at epoch {msg.epoch:.3f}" if msg.command == wire.Command.START and msg.epoch is not None else ""
            self._log("info", "ground" if msg.sender == 0 else f"sender {msg.sender}",
                      f"{wire.Command(msg.command).name} to {target}{extra}", recv)
        if (self.view.k0, tuple(self.view.sigma), id(self.view.formation)) != before:
            self._h.clear()
            log.info("START heard: formation epoch sample k0 = %s, slots %s", self.view.k0,
                     [int(s) + 1 for s in self.view.sigma])

    def on_mocap(self, key, payload, recv) -> int | None:
        msg, _ = wire.safe_decode(wire.Kind.MOCAP, payload, expected_id=keys.agent_id(key), now=recv,
                                  drops=self.view.drops)
        if msg is None or not 1 <= msg.sender <= self.cfg.n:
            return None
        frame = wire.Frame(msg.frame).name.lower()
        try:
            p = frames.position_to_enu(msg.position, frame)
            q = frames.quaternion_to_enu(msg.quaternion, frame)
        except ValueError:
            self.view.drops.record("frame")
            return None
        self.mocap[msg.sender] = (msg, np.asarray(p, dtype=float), np.asarray(q, dtype=float), recv)
        return msg.sender

    @staticmethod
    def _changed(store, handler, key, payload, recv) -> int | None:
        agent = keys.agent_id(key)
        before = store.get(agent)
        handler(key, payload, recv)
        after = store.get(agent)
        return agent if after is not None and after is not before else None

    # ------------------------------------------------------------ the formation
    def _samples(self, kk: int) -> tuple[np.ndarray, np.ndarray]:
        key = (kk, id(self.view.formation))
        h = self._h.get(key)
        if h is None:
            s = sample(self.view.formation, [kk], self.cfg.T, exact=self.view.sc.exact)
            h = self._h[key] = (s.hp[0], s.hv[0])
            while len(self._h) > 64:
                self._h.popitem(last=False)
        return h

    def target(self, agent: int) -> tuple[np.ndarray, np.ndarray] | None:
        """(h_ip, h_iv) of ``agent`` at the sample of its newest STATE (``axes`` components each), while it
        flies the formation and the START is known; else None."""
        st = self.view.states.get(agent)
        if st is None or self.view.k0 is None or st[0].mode != _F.FORMATION:
            return None
        hp, hv = self._samples(max(st[0].k - self.view.k0, 0))
        slot = int(self.view.sigma[agent - 1])
        return hp[slot], hv[slot]

    def fresh(self, agent: int, now: float) -> bool:
        st = self.view.states.get(agent)
        return st is not None and now - st[1] <= STALE_AFTER

    # ------------------------------------------------------------ what is published
    def state_json(self, agent: int, now: float | None = None) -> dict:
        s, recv = self.view.states[agent]
        h = self.target(agent)
        d = self.cfg.axes
        return {
            "agent": agent, "name": self.names.get(agent, ""), "mode": MODE_LABELS[_F(s.mode)],
            "mode_code": int(s.mode), "k": s.k, "meas_time": s.meas_time,
            "age_ms": (recv - s.meas_time) * 1e3, "position": _vec(s.position), "velocity": _vec(s.velocity),
            "flags": flag_names(s.flags),
            "target": None if h is None else _vec(_xyz(h[0])),
            "error": None if h is None else _vec(_xyz(np.asarray(s.position[:d]) - h[0])),
        }

    def health_json(self, agent: int) -> dict:
        h, _recv = self.view.health[agent]
        return {
            "agent": agent, "name": self.names.get(agent, ""), "mode": MODE_LABELS[_F(h.mode)],
            "flags": flag_names(h.flags), "missed_deadlines": h.missed_deadlines,
            "jitter_p99_ms": h.jitter_p99_ms, "loop_rate_hz": h.loop_rate_hz, "clock_offset_s": h.clock_offset_s,
            "clock_offset_over_max": abs(h.clock_offset_s) > self.cfg.safety.clock_offset_max,
            "edges": [{"neighbour": e.neighbour, "mean_ms": e.mean_ms, "p95_ms": e.p95_ms, "max_ms": e.max_ms,
                       "tau_samples": e.tau_samples, "loss": e.loss, "active": bool(e.active)} for e in h.edges],
        }

    def mocap_json(self, agent: int, now: float) -> dict:
        msg, p, q, _recv = self.mocap[agent]
        return {"agent": agent, "frame": wire.Frame(msg.frame).name, "meas_time": msg.meas_time,
                "age_ms": (now - msg.meas_time) * 1e3, "position": _vec(p),
                "quaternion": {"w": float(q[0]), "x": float(q[1]), "y": float(q[2]), "z": float(q[3])}}

    def df_json(self, now: float) -> dict:
        """Df and Df_rel over the newest states (null with a reason when they cannot be had)."""
        v, d = self.view, self.cfg.axes
        fresh = [a.id for a in self.cfg.agents if self.fresh(a.id, now)]
        flying = [j for j in fresh if v.states[j][0].mode == _F.FORMATION]
        out = {"df": None, "df_rel": None, "heard": len(fresh), "agents": self.cfg.n, "in_formation": len(flying),
               "epoch_known": v.k0 is not None, "k0": v.k0, "drops": dict(sorted(v.drops.as_dict().items())),
               "reason": None}
        if v.k0 is None:
            out["reason"] = "no START heard since the view started: the formation's epoch is not known"
        elif len(fresh) < self.cfg.n:
            out["reason"] = f"{self.cfg.n - len(fresh)} of {self.cfg.n} agents not heard within {STALE_AFTER:g} s"
        elif len(flying) < self.cfg.n:
            out["reason"] = f"{self.cfg.n - len(flying)} agents not in formation"
        if out["reason"] is not None:
            return out
        errors = []
        for j in flying:
            s = v.states[j][0]
            hp, hv = self.target(j)
            errors.append(np.concatenate([np.asarray(s.position[:d]) - hp, np.asarray(s.velocity[:d]) - hv]))
        e = np.array(errors)
        out["df"] = float(np.sqrt((e ** 2).sum()))
        out["df_rel"] = float(np.sqrt(((e - e.mean(axis=0)) ** 2).sum()))
        return out

    def scene(self, now: float) -> list[dict]:
        """One description per agent heard: ``position``, ``colour``, ``label``, ``target``, ``mocap``."""
        out = []
        for a in self.cfg.agents:
            j = a.id
            st = self.view.states.get(j)
            mc = self.mocap.get(j)
            if st is None and mc is None:
                continue
            item = {"agent": j, "position": None, "colour": STALE_COLOUR, "label": f"{j} {self.names[j]}",
                    "target": None, "mocap": None, "time": now}
            if st is not None:
                s, recv = st
                item["position"] = _xyz(s.position)
                item["time"] = s.meas_time
                stale = now - recv > STALE_AFTER
                item["colour"] = STALE_COLOUR if stale else MODE_COLOURS[_F(s.mode)]
                item["label"] += f": {MODE_LABELS[_F(s.mode)]}" + (" (not heard)" if stale else "")
                h = self.target(j)
                if h is not None and not stale:
                    item["target"] = _xyz(h[0])
                    if self.cfg.axes == 2:
                        item["target"][2] = item["position"][2]
            if mc is not None and now - mc[3] <= STALE_AFTER:
                item["mocap"] = (mc[1], mc[2])
            out.append(item)
        return out


def _vec_schema() -> dict:
    n = {"type": "number"}
    return {"type": "object", "properties": {"x": n, "y": n, "z": n}}


def _nullable(schema: dict) -> dict:
    return {**schema, "type": [schema["type"], "null"]}


_NUM, _INT, _STR = {"type": "number"}, {"type": "integer"}, {"type": "string"}
_FLAGS = {"type": "array", "items": _STR}
STATE_SCHEMA = {"title": "companion.AgentState", "type": "object", "properties": {
    "agent": _INT, "name": _STR, "mode": _STR, "mode_code": _INT, "k": _INT, "meas_time": _NUM, "age_ms": _NUM,
    "position": _vec_schema(), "velocity": _vec_schema(), "flags": _FLAGS,
    "target": _nullable(_vec_schema()), "error": _nullable(_vec_schema())}}
HEALTH_SCHEMA = {"title": "companion.AgentHealth", "type": "object", "properties": {
    "agent": _INT, "name": _STR, "mode": _STR, "flags": _FLAGS, "missed_deadlines": _INT, "jitter_p99_ms": _NUM,
    "loop_rate_hz": _NUM, "clock_offset_s": _NUM, "clock_offset_over_max": {"type": "boolean"},
    "edges": {"type": "array", "items": {"type": "object", "properties": {
        "neighbour": _INT, "mean_ms": _NUM, "p95_ms": _NUM, "max_ms": _NUM, "tau_samples": _INT, "loss": _NUM,
        "active": {"type": "boolean"}}}}}}
MOCAP_SCHEMA = {"title": "companion.AgentMocap", "type": "object", "properties": {
    "agent": _INT, "frame": _STR, "meas_time": _NUM, "age_ms": _NUM, "position": _vec_schema(),
    "quaternion": {"type": "object", "properties": {"w": _NUM, "x": _NUM, "y": _NUM, "z": _NUM}}}}
DF_SCHEMA = {"title": "companion.SwarmDf", "type": "object", "properties": {
    "df": {"type": ["number", "null"]}, "df_rel": {"type": ["number", "null"]}, "heard": _INT, "agents": _INT,
    "in_formation": _INT, "epoch_known": {"type": "boolean"}, "k0": {"type": ["integer", "null"]},
    "drops": {"type": "object"}, "reason": {"type": ["string", "null"]}}}


class FoxglovePublisher:
    """The view's channels on one foxglove Context (every channel is made at start, so a client that
    connects sees them all advertised before any data)."""

    def __init__(self, cfg: SwarmConfig, context):
        import foxglove
        from foxglove.channels import LogChannel, SceneUpdateChannel

        self.m = importlib.import_module("foxglove.messages")
        self.scene = SceneUpdateChannel("/swarm/scene", context=context)
        def ch(topic: str, schema: dict):
            return foxglove.Channel(topic, schema=schema, context=context)

        self.state = {a.id: ch(f"/agent/{a.id}/state", STATE_SCHEMA) for a in cfg.agents}
        self.health = {a.id: ch(f"/agent/{a.id}/health", HEALTH_SCHEMA) for a in cfg.agents}
        self.mocap = {a.id: ch(f"/agent/{a.id}/mocap", MOCAP_SCHEMA) for a in cfg.agents}
        self.df = ch("/swarm/df", DF_SCHEMA)
        self.log = LogChannel("/swarm/log", context=context)
        self._levels = {"info": self.m.LogLevel.Info, "warning": self.m.LogLevel.Warning,
                        "error": self.m.LogLevel.Error}

    def publish_log(self, entry: dict) -> None:
        m = self.m
        self.log.log(m.Log(timestamp=m.Timestamp.from_epoch_secs(max(float(entry["time"]), 0.0)),
                           level=self._levels[entry["level"]], message=entry["message"], name=entry["name"]))

    def _pose(self, p, q=(1.0, 0.0, 0.0, 0.0)):
        m = self.m
        return m.Pose(position=m.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                      orientation=m.Quaternion(w=float(q[0]), x=float(q[1]), y=float(q[2]), z=float(q[3])))

    def entity(self, item: dict):
        m = self.m
        cubes, spheres, lines, texts = [], [], [], []
        p = item["position"]
        if p is not None:
            r, g, b = item["colour"]
            cubes.append(m.CubePrimitive(pose=self._pose(p), size=m.Vector3(x=CUBE, y=CUBE, z=CUBE),
                                         color=m.Color(r=r, g=g, b=b, a=1.0)))
            texts.append(m.TextPrimitive(pose=self._pose((p[0], p[1], p[2] + 0.2)), billboard=True, font_size=14.0,
                                         scale_invariant=True, color=m.Color(r=1.0, g=1.0, b=1.0, a=1.0),
                                         text=item["label"]))
        h = item["target"]
        if h is not None:
            spheres.append(m.SpherePrimitive(pose=self._pose(h), size=m.Vector3(x=TARGET, y=TARGET, z=TARGET),
                                             color=m.Color(r=0.15, g=0.8, b=0.3, a=0.35)))
            lines.append(m.LinePrimitive(type=m.LinePrimitiveLineType.LineStrip, thickness=2.0, scale_invariant=True,
                                         points=[m.Point3(x=float(x[0]), y=float(x[1]), z=float(x[2])) for x in (p, h)],
                                         color=m.Color(r=0.15, g=0.8, b=0.3, a=0.6)))
        if item["mocap"] is not None:
            mp, mq = item["mocap"]
            spheres.append(m.SpherePrimitive(pose=self._pose(mp, mq), size=m.Vector3(x=MARKER, y=MARKER, z=MARKER),
                                             color=m.Color(r=1.0, g=1.0, b=1.0, a=0.8)))
        return m.SceneEntity(timestamp=m.Timestamp.from_epoch_secs(max(float(item["time"]), 0.0)), frame_id="world",
                             id=f"agent-{item['agent']}", cubes=cubes, spheres=spheres, lines=lines, texts=texts)

    def publish_scene(self, items: list[dict]) -> None:
        self.scene.log(self.m.SceneUpdate(entities=[self.entity(i) for i in items]))


class LiveView:
    """The model fed from a transport, published through a :class:`FoxglovePublisher`."""

    def __init__(self, cfg: SwarmConfig, publisher: FoxglovePublisher, clock=time.time):
        self.cfg, self.pub, self.clock = cfg, publisher, clock
        self.model = LiveModel(cfg, clock)
        self.prefix = cfg.transport.key_prefix or cfg.swarm
        self._errors = 0

    def attach(self, transport) -> None:
        transport.subscribe(keys.all_states(self.prefix), self.on_state, latest=True)
        transport.subscribe(keys.all_health(self.prefix), self.on_health)
        transport.subscribe(keys.cmd(self.prefix), self.model.on_cmd)
        transport.subscribe(f"{self.prefix}/mocap/*", self.model.on_mocap, latest=True)

    def on_state(self, key, payload, recv) -> None:
        agent = self.model.on_state(key, payload, recv)
        if agent is not None:
            self._guard(lambda: self.pub.state[agent].log(self.model.state_json(agent)))

    def on_health(self, key, payload, recv) -> None:
        agent = self.model.on_health(key, payload, recv)
        if agent is not None:
            self._guard(lambda: self.pub.health[agent].log(self.model.health_json(agent)))

    def tick(self) -> None:
        """The periodic channels: the scene, the MOCAP poses, Df."""
        now = self.clock()
        self._guard(lambda: self.pub.publish_scene(self.model.scene(now)))
        for agent, (_m, _p, _q, recv) in list(self.model.mocap.items()):
            if now - recv <= STALE_AFTER:
                self._guard(lambda agent=agent: self.pub.mocap[agent].log(self.model.mocap_json(agent, now)))
        self._guard(lambda: self.pub.df.log(self.model.df_json(now)))
        self.model.check_stale(now)
        while self.model.logs:
            entry = self.model.logs.popleft()
            self._guard(lambda entry=entry: self.pub.publish_log(entry))

    def _guard(self, fn) -> None:
        try:
            fn()
        except Exception:  # noqa: BLE001 - one bad message must not end the view
            self._errors += 1
            if self._errors == 1 or self._errors % 100 == 0:
                log.exception("live view: publishing failed (%d so far)", self._errors)


def layout(agents: list[int]) -> str:
    """The Foxglove layout (JSON, made with foxglove-sdk's ``foxglove.layouts``) for a swarm of ``agents``:
    a "live" tab on this view's channels and a "record" tab on a flight record's (companion.record).

    live: the 3D scene (``/swarm/scene``, frame ``world``); Df and Df_rel (``/swarm/df``); each agent's
    mode over time (``/agent/N/state.mode``); its mean delay per edge and its loop jitter
    (``/agent/N/health``); the event log (``/swarm/log``). record: the agent's own Df_local and
    |eps| per axis, its mode, its neighbours' delays (``/companion/tick``), its health and its events
    (``/companion/event``)."""
    import foxglove.layouts as fl

    def split(direction, *items):
        return fl.SplitContainer(direction=direction, items=[fl.SplitItem(proportion=w, content=c) for w, c in items])

    def plot(title, *paths):
        return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=[fl.PlotSeries(value=v) for v in paths],
                                                              show_legend=True))

    def modes(title, *paths):
        return fl.StateTransitionsPanel(title=title, config=fl.StateTransitionsConfig(
            paths=[fl.StateTransitionsSeries(value=v, label=label) for label, v in paths]))

    live = split(
        "row",
        (2, split("column",
                  (3, fl.ThreeDeePanel(title="swarm (ENU, frame world)", config=fl.ThreeDeeConfig(
                      follow_tf="world", topics={"/swarm/scene": fl.BaseRendererSceneUpdateTopicSettings(
                          visible=True)}))),
                  (2, fl.LogPanel(title="events", config=fl.LogConfig(topic_to_render="/swarm/log",
                                                                      show_level=True))))),
        (2, split("column",
                  (1, plot("Df, Df_rel", "/swarm/df.df", "/swarm/df.df_rel")),
                  (1, modes("modes", *((f"agent {a}", f"/agent/{a}/state.mode") for a in agents))),
                  (1, plot("edge delay, mean ms", *(f"/agent/{a}/health.edges[:].mean_ms" for a in agents))),
                  (1, plot("tick jitter p99, ms", *(f"/agent/{a}/health.jitter_p99_ms" for a in agents))))),
    )
    record = split(
        "row",
        (1, split("column",
                  (1, plot("Df_local", "/companion/tick.Df_local")),
                  (1, plot("eps_p per axis", *(f"/companion/tick.eps.p[{i}]" for i in range(3)))),
                  (1, modes("mode", ("daemon", "/companion/tick.mode"), ("autopilot", "/companion/tick.vehicle.mode"))))),
        (1, split("column",
                  (1, plot("neighbour delay, ms", "/companion/tick.neighbours[:].delay_ms")),
                  (1, plot("compute, wake lateness, ms", "/companion/tick.timing.compute_ms",
                           "/companion/tick.timing.wake_late_ms")),
                  (1, fl.RawMessagesPanel(title="events", config=fl.RawMessagesConfig(
                      topic_path="/companion/event", expansion="all"))),
                  (1, fl.RawMessagesPanel(title="health", config=fl.RawMessagesConfig(
                      topic_path="/companion/health"))))),
    )
    made = fl.Layout(content=fl.TabContainer(tabs=[fl.TabItem(title="live", content=live),
                                                   fl.TabItem(title="record", content=record)])).to_json()
    return json.dumps(json.loads(made), indent=1)


class ViewError(Exception):
    """The view cannot run: one line, exit 1."""


def url(host: str, port: int) -> str:
    """What to type into Foxglove."""
    shown = socket.gethostname() if host in ("0.0.0.0", "::", "") else host
    if shown in ("127.0.0.1", "::1"):
        shown = "localhost"
    return f"ws://{shown}:{port}"


async def serve(cfg: SwarmConfig, *, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, rate: float = DEFAULT_RATE,
                duration: float | None = None, connect: list[str] | None = None) -> int:
    """Run the view until SIGINT / SIGTERM or ``duration``; the zenoh session and the server are closed on
    every way out. Raises ViewError, TransportError or SecurityError (one line each) when it cannot start."""
    import foxglove

    from .ctl import _transport

    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
        except (NotImplementedError, RuntimeError):  # not the main thread
            pass
    tr = _transport(cfg, connect)
    server = None
    try:
        await tr.start()
        context = foxglove.Context()
        try:
            server = foxglove.start_server(name=f"companion: swarm {cfg.swarm}", host=host, port=port,
                                           context=context)
        except Exception as exc:  # noqa: BLE001 - FoxgloveError (a RuntimeError): port taken, bad address
            raise ViewError(f"cannot serve the live view on {host}:{port}: {exc}") from None
        view = LiveView(cfg, FoxglovePublisher(cfg, context))
        view.attach(tr)
        print(f"live view of swarm {cfg.swarm!r} ({cfg.n} agents) on {url(host, server.port)}: in Foxglove, "
              f"Open connection -> Foxglove WebSocket -> that URL", flush=True)
        end = None if duration is None else loop.time() + duration
        period = 1.0 / rate
        while not stop.is_set():
            view.tick()
            left = period if end is None else min(period, end - loop.time())
            if left <= 0:
                break
            try:
                await asyncio.wait_for(stop.wait(), left)
            except TimeoutError:
                pass
        drops = view.model.view.drops.as_dict()
        print("live view stopped" + (f"; dropped {drops}" if drops else ""), flush=True)
        return 0
    finally:
        await tr.close()
        if server is not None:
            server.stop()


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m companion.liveview",
                                 description="The swarm live in Foxglove (Foxglove WebSocket server).")
    ap.add_argument("--config", required=True, metavar="FILE", help="swarm.yaml")
    ap.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"WebSocket port (default {DEFAULT_PORT})")
    ap.add_argument("--host", default=DEFAULT_HOST,
                    help=f"address to serve on (default {DEFAULT_HOST}; 0.0.0.0: every interface, no authentication)")
    ap.add_argument("--connect", action="append", metavar="ENDPOINT", help="zenoh endpoint (overrides the config)")
    ap.add_argument("--rate", type=float, default=DEFAULT_RATE, help=f"scene rate, Hz (default {DEFAULT_RATE:g})")
    ap.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until SIGTERM)")
    ap.add_argument("--write-layout", metavar="FILE",
                    help="write the Foxglove layout for the config's agents to FILE ('-': stdout) and exit")
    return ap


def _err(msg: str, code: int) -> int:
    print(f"companion: error: liveview: {msg}", file=sys.stderr, flush=True)
    return code


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not 0 <= args.port <= 65535:
        return _err(f"--port {args.port}: expected 0..65535", 2)
    if not (math.isfinite(args.rate) and 0 < args.rate <= 100):
        return _err(f"--rate {args.rate:g}: expected 0 < rate <= 100 Hz", 2)
    if args.duration is not None and not args.duration > 0:
        return _err(f"--duration {args.duration:g}: expected a positive number of seconds", 2)
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        return _err(exc.first(), 2)
    if not available():
        return _err(f"the live view needs the foxglove-sdk package: {INSTALL_HINT}", 2)
    if args.write_layout:
        text = layout([a.id for a in cfg.agents]) + "\n"
        if args.write_layout == "-":
            sys.stdout.write(text)
            return 0
        try:
            with open(args.write_layout, "w") as fh:
                fh.write(text)
        except OSError as exc:
            return _err(f"cannot write the layout to {args.write_layout}: {exc.strerror or exc}", 1)
        print(f"Foxglove layout for {cfg.n} agents written to {args.write_layout}: in Foxglove, Layouts -> "
              f"Import from file", flush=True)
        return 0
    from .logsetup import setup_logging
    from .security import SecurityError
    from .transport.base import TransportError

    setup_logging(cfg.logging.level, agent_id=None)
    try:
        return asyncio.run(serve(cfg, host=args.host, port=args.port, rate=args.rate, duration=args.duration,
                                 connect=args.connect))
    except KeyboardInterrupt:
        return 0
    except SecurityError as exc:
        return _err(str(exc), 2)
    except (ViewError, TransportError, OSError) as exc:
        return _err(str(exc), 1)


if __name__ == "__main__":
    sys.exit(main())
