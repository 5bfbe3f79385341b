"""Helpers for the ground-station tests: a config on a free loopback port, processes whose output is
read as it comes, a router process, and publishing wire messages into zenoh from a thread."""

from __future__ import annotations

import asyncio
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import yaml

from companion import wire
from companion.config import TransportConfig
from companion.transport.zenoh_transport import ZenohTransport
from sim_harness.swarm import free_port, harness_transport, wait_port
from tests.companion.daemon_harness import make_config

ROOT = Path(__file__).resolve().parents[2]


def write_config(tmp_path: Path, port: int, tls: bool = False, **top) -> Path:
    """The tests' swarm (daemon_harness.make_config: 4 agents, prefix paper4) as a client of a router on
    loopback ``port``; with ``tls`` the swarm's keys in tmp_path/keys (made by companion keys init's code)."""
    data = harness_transport(make_config().model_dump(mode="json", exclude_none=True), tmp_path, port, tls=tls)
    data.update(top)
    path = tmp_path / "swarm.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


class Proc:
    """A process whose stdout and stderr lines are collected by threads as they come."""

    def __init__(self, argv: list[str], cwd: Path | None = None, env: dict | None = None):
        self.p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd,
                                  env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})
        self.out: list[str] = []
        self.err: list[str] = []
        self._lines: queue.Queue[str] = queue.Queue()
        self._threads = [threading.Thread(target=self._read, args=(s, dst), daemon=True)
                         for s, dst in ((self.p.stdout, self.out), (self.p.stderr, self.err))]
        for t in self._threads:
            t.start()

    def _read(self, stream, dst) -> None:
        for line in stream:
            dst.append(line.rstrip("\n"))
            self._lines.put(line)

    @property
    def stdout(self) -> str:
        return "\n".join(self.out)

    @property
    def stderr(self) -> str:
        return "\n".join(self.err)

    def wait_for(self, pattern: str, timeout: float = 15.0, after: int = 0) -> re.Match:
        """The first match of ``pattern`` in the output (stdout then stderr, line by line) from line
        ``after`` of stdout + stderr on; AssertionError with the output after ``timeout``."""
        rx = re.compile(pattern)
        end = time.monotonic() + timeout
        while True:
            for line in (self.out + self.err)[after:] if after else self.out + self.err:
                m = rx.search(line)
                if m:
                    return m
            if time.monotonic() > end or (self.p.poll() is not None and self._lines.empty()):
                if self.p.poll() is not None:
                    for t in self._threads:
                        t.join(2)
                    for line in self.out + self.err:
                        m = rx.search(line)
                        if m:
                            return m
                raise AssertionError(f"{pattern!r} not seen within {timeout:g} s; stdout:\n{self.stdout}\n"
                                     f"stderr:\n{self.stderr}")
            try:
                self._lines.get(timeout=0.1)
            except queue.Empty:
                pass

    def wait(self, timeout: float = 20.0) -> int:
        rc = self.p.wait(timeout)
        for t in self._threads:
            t.join(5)
        return rc

    def close(self) -> None:
        """End it (and any child it reported as 'started NAME (pid N)') whatever state it is in."""
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(15)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()
        for pid in self.pids():
            if alive(pid):
                os.kill(pid, signal.SIGKILL)

    def child_pids(self) -> dict[str, list[int]]:
        """Name -> the pids a ``companion ground`` reported starting it with, in order."""
        found: dict[str, list[int]] = {}
        for line in self.out:
            m = re.search(r"started (\S+) \(pid (\d+)\)", line)
            if m:
                found.setdefault(m.group(1), []).append(int(m.group(2)))
        return found

    def pids(self) -> list[int]:
        return [pid for pids in self.child_pids().values() for pid in pids]


def alive(pid: int) -> bool:
    """Whether a process ``pid`` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False


def companion(*args: str, cwd: Path | None = None, env: dict | None = None) -> Proc:
    return Proc([sys.executable, "-m", "companion.cli", *args], cwd=cwd, env=env)


class Router:
    """``python -m companion.transport.router`` on a free loopback port."""

    def __init__(self, port: int | None = None):
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.proc = Proc([sys.executable, "-m", "companion.transport.router", "--listen", self.endpoint])
        wait_port(self.port, 15.0)

    def close(self) -> None:
        self.proc.close()


class Publisher(threading.Thread):
    """A zenoh client of ``endpoint`` publishing ``messages()`` (a callable returning [(key, bytes)]) every
    ``period`` s until stop(); ``sent`` counts the rounds."""

    def __init__(self, endpoint: str, messages, period: float = 0.1):
        super().__init__(daemon=True)
        self.endpoint, self.messages, self.period = endpoint, messages, period
        self.halt = threading.Event()
        self.ready = threading.Event()
        self.sent = 0
        self.error: BaseException | None = None

    def run(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        tr = ZenohTransport(TransportConfig(mode="client", connect=[self.endpoint]))
        try:
            await tr.start()
        except Exception as exc:  # noqa: BLE001 - reported through .error
            self.error = exc
            self.ready.set()
            return
        try:
            self.ready.set()
            while not self.halt.is_set():
                for key, data in self.messages():
                    tr.publish(key, data)
                self.sent += 1
                await asyncio.sleep(self.period)
        finally:
            await tr.close()

    def stop(self) -> None:
        self.halt.set()
        self.join(10)


def state(agent: int, position=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0), k: int = 1,
          mode=wire.FlightMode.HOVER, dim: int = 2) -> bytes:
    now = time.time()
    return wire.State(sender=agent, seq=k & 0xFFFFFFFF, send_time=now, k=k, meas_time=now, dim=dim,
                      position=tuple(position), velocity=tuple(velocity), mode=mode).encode()


def health(agent: int, clock_offset_s: float = 0.0, flags=wire.HealthFlag.NONE, mode=wire.FlightMode.HOVER) -> bytes:
    return wire.Health(sender=agent, seq=0, send_time=time.time(), mode=mode, flags=flags, jitter_p99_ms=1.5,
                       loop_rate_hz=20.0, clock_offset_s=clock_offset_s).encode()
