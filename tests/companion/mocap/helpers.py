"""Shared pieces of the mocap bridge tests: configs, a recording transport, a scripted source."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import yaml

from companion.config import parse_config_text
from companion.mocap.bridge import Body, Sink, Source
from tests.ports import free_port

ROOT = Path(__file__).resolve().parents[3]


def swarm_dict(bridge: dict, *, agents=None, frame: str = "enu", listen_port: int | None = None) -> dict:
    agents = agents or [{"id": 1, "name": "uav1"}, {"id": 2, "name": "uav2"}]
    port = listen_port or free_port()
    return {
        "swarm": "mb", "T": 0.05, "gains": {"k11": 0.0, "k12": -1.0, "k21": 0.2, "k22": 0.4},
        "agents": agents,
        "formation": {"type": "circle", "radius": 1.0, "omega": 0.5},
        "topology": {"graphs": {"G": {"kind": "complete"}}, "graph": "G"},
        "delays": {"tau_max": 2},
        "transport": {"mode": "peer", "listen": [f"tcp/127.0.0.1:{port}"]},
        "mocap": {"driver": "zenoh", "frame": frame, "bridge": bridge},
        "logging": {"level": "info", "record": False},
    }


def write_config(tmp_path: Path, data: dict, name: str = "swarm.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def config(bridge: dict, **kw):
    return parse_config_text(yaml.safe_dump(swarm_dict(bridge, **kw), sort_keys=False))


class RecordingTransport:
    """Stands in for ZenohTransport inside the process: keeps every publication (the ground heartbeat
    apart, in ``heartbeats``)."""

    def __init__(self) -> None:
        self.published: list[tuple[float, str, bytes]] = []
        self.heartbeats: list[tuple[float, str, bytes]] = []
        self.stats = {"publish_errors": 0}
        self.started = self.closed = False
        self._lock = threading.Lock()

    async def start(self) -> None:
        self.started = True

    async def close(self) -> None:
        self.closed = True

    def publish(self, key: str, payload: bytes) -> None:
        with self._lock:
            (self.heartbeats if key.endswith("/ground/health") else self.published).append((time.time(), key, payload))


class ScriptedSource(Source):
    """Frames every ``period`` s; ``script(k)`` gives frame k's poses as {agent: (position, quaternion)};
    ``clock`` dates each frame's capture (the swarm clock, ``time.time``, unless given)."""

    def __init__(self, cfg, script, period: float = 0.01, frames: int | None = None, clock=time.time):
        super().__init__(cfg, [Body(a.id, a.id, f"body {a.id}") for a in cfg.agents], clock)
        self.script, self.period, self.frames = script, period, frames

    @classmethod
    def resolve(cls, cfg):
        return []

    def open(self) -> None:
        pass

    def run(self, sink: Sink, stop: threading.Event) -> None:
        k = 0
        while not stop.is_set() and (self.frames is None or k < self.frames):
            t = self.clock()
            sink.on_frame(t)
            for agent, (p, q) in self.script(k).items():
                sink.on_pose(agent, t, p, q)
            k += 1
            stop.wait(self.period)
