"""The local multi-process harness: a whole swarm of real daemons on this machine.

    sim-harness swarm --config FILE --out DIR [--duration S]

Starts a zenoh router (``python -m companion.transport.router``) on a free
loopback port, one ``companion --id i`` process per agent on the sim vehicle
(each with its own in-process plant and mocap), then flies the mission from
the ground like an operator: takeoff, wait for every agent to hover, start
with a common epoch, fly ``duration`` seconds of formation, land, SIGTERM.
Leaves DIR/swarm.yaml (the derived config), DIR/agent<i>.log, the flight
records in DIR/records/ and, with figures, DIR/figures/.

The harness's ground publishes the ground heartbeat (companion.ground) from a
thread for as long as it runs, as ``ctl monitor`` and the mocap bridge do in
the field. With ``--routers 2`` it starts two routers (the second connected
to the first) and the daemons run in peer mode, listening on loopback and
connected to both (docs/keys.md, *Router redundancy*): killing either router
changes nothing the agents hear.
"""

from __future__ import annotations

import asyncio
import functools
import json
import os
import random
import re
import signal
import socket
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import yaml

from companion import wire
from companion.config import SwarmConfig
from companion.ctl import SwarmView, plan_entry, send, start_epoch, watch


#: Listener ports are picked at random from here: below the kernel's ephemeral range (32768 and up on Linux),
#: where it picks the local port of every outgoing connection, so that none can take the port between the
#: pick and the router's bind.
LISTEN_PORTS = (20000, 32767)


def _ephemeral_low() -> int:
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def free_port() -> int:
    """A free TCP port for a listener (a router), below the ephemeral range."""
    low, high = LISTEN_PORTS[0], min(LISTEN_PORTS[1], _ephemeral_low() - 1)
    rng = random.SystemRandom()
    for _ in range(200):
        port = rng.randint(low, high) if high > low else 0
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return s.getsockname()[1]
    raise RuntimeError(f"no free TCP port in {low}..{high} for a listener")


def harness_transport(data: dict, out: Path, port: int, tls: bool = True) -> dict:
    """Client mode to the harness's router on ``port``. With ``tls`` (the default), mutual TLS with the swarm's
    own keys (made once in out/keys by ``companion keys init``'s code), access control on the router and
    signed commands: the harness flies the security a field swarm runs (docs/security.md)."""
    scheme = "tls" if tls else "tcp"
    data["transport"] = {**data.get("transport", {}), "mode": "client",
                         "connect": [f"{scheme}/127.0.0.1:{port}"], "listen": []}
    if tls:
        keydir = out / "keys"
        if not (keydir / "ca.pem").exists():
            from companion.security import init_keys

            init_keys(keydir, [a["id"] for a in data["agents"]],
                      prefix=data["transport"].get("key_prefix") or data["swarm"])
        data["security"] = {**data.get("security", {}), "enabled": True, "keys": str(keydir.resolve())}
    else:
        data["security"] = {**data.get("security", {}), "enabled": False}
    return data


def redundant_transport(data: dict, endpoints: list[str], mode: str = "peer") -> dict:
    """Every router in ``endpoints`` in ``transport.connect``. In peer mode (the default) each daemon also
    listens on a loopback port of the routers' scheme (tcp or tls), so that the daemons link to each other
    directly (gossip) and no router is on the path between two agents (docs/keys.md, *Router redundancy*)."""
    scheme = endpoints[0].split("/", 1)[0]
    data["transport"] = {**data.get("transport", {}), "mode": mode, "connect": list(endpoints),
                         "listen": [f"{scheme}/127.0.0.1:0"] if mode == "peer" else []}
    return data


def derive_config(cfg: SwarmConfig, out: Path, port: int, *, keep_vehicles: bool = False, tls: bool = True,
                  endpoints: list[str] | None = None, mode: str | None = None) -> Path:
    """The config every process of the harness reads: client mode to the local router (TLS unless
    ``tls`` is off), records under out/records, and (unless keep_vehicles) sim vehicles and mocap.
    ``endpoints``: more than one router (peer mode unless ``mode`` says otherwise, see redundant_transport)."""
    data = harness_transport(cfg.model_dump(mode="json", exclude_none=True), out, port, tls)
    if endpoints and (len(endpoints) > 1 or mode):
        data = redundant_transport(data, endpoints, mode or "peer")
    if not keep_vehicles:
        data["vehicle"] = {**data.get("vehicle", {}), "driver": "sim"}
        for a in data["agents"]:
            a.get("vehicle", {}).pop("driver", None)
            a.get("vehicle", {}).pop("connection", None)
        data["mocap"] = {**data.get("mocap", {}), "driver": "sim"}
    data["logging"] = {**data.get("logging", {}), "record": True, "record_dir": str(out / "records")}
    path = out / "swarm.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def subset(cfg: SwarmConfig, n: int) -> SwarmConfig:
    """The same swarm cut down to agents 1..n (edges and delays among them kept;
    a graph left without edges becomes complete)."""
    from companion.config import parse_config

    if n >= cfg.n:
        return cfg
    data = cfg.model_dump(mode="json", exclude_none=True)
    data["agents"] = [a for a in data["agents"] if a["id"] <= n]
    data["delays"]["tau"] = [e for e in data["delays"].get("tau", []) if max(e[:2]) <= n]
    for g in data["topology"]["graphs"].values():
        if "edges" in g:
            g["edges"] = [e for e in g["edges"] if max(e[:2]) <= n]
            if not g["edges"]:
                g.pop("edges")
                g["kind"] = "complete"
    f = data["formation"]
    if f.get("type") == "circle" and "phases" in f:
        f["phases"] = f["phases"][:n]
    return parse_config(data)


def _enter_fifo(priority: int) -> None:
    """In a child, before exec (preexec_fn): SCHED_FIFO ``priority``; every thread it makes inherits it."""
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))


def check_realtime(priority: int) -> None:
    """ValueError naming the problem unless a child can be run at SCHED_FIFO ``priority`` here."""
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not lo <= priority <= hi:
        raise ValueError(f"real-time priority {priority}: SCHED_FIFO priorities are {lo}..{hi}")
    try:
        subprocess.run(["true"], check=True, timeout=10, preexec_fn=functools.partial(_enter_fifo, priority))
    except (subprocess.SubprocessError, OSError) as exc:
        raise ValueError(f"cannot run the daemons at SCHED_FIFO {priority} here (needs root or CAP_SYS_NICE): "
                         f"{exc}") from None


class Swarm:
    """Processes of one harness run; ``close()`` always ends every one of them."""

    def __init__(self, cfg: SwarmConfig, out: Path, *, python: str = sys.executable, env: dict | None = None,
                 keep_vehicles: bool = False, tls: bool = True, routers: int = 1, mode: str | None = None,
                 profile: bool = False, rt_priority: int | None = None):
        """``routers``: how many routers (2: redundant, see redundant_transport); ``mode``: the daemons'
        zenoh mode (default client with one router, peer with more); ``rt_priority``: run the daemons at
        SCHED_FIFO with this priority, set before exec as ``companion@.service`` does
        (``CPUSchedulingPolicy=fifo``; needs root or CAP_SYS_NICE)."""
        self.cfg = cfg
        self.out = out
        out.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        self.ports = [self.port] + [free_port() for _ in range(max(1, routers) - 1)]
        self.tls = tls
        self.config_path = derive_config(cfg, out, self.port, keep_vehicles=keep_vehicles, tls=tls,
                                         endpoints=self.connect(), mode=mode)
        self.routers: list[subprocess.Popen] = []
        self.ground = None  # the ground heartbeat thread (start_ground)
        self.python = python
        self.env = {**os.environ, **(env or {})}
        self.router: subprocess.Popen | None = None
        self.agents: dict[int, subprocess.Popen] = {}
        self.profile = profile  # each daemon writes OUT/agentN.prof (companion --profile)
        if rt_priority is not None:
            check_realtime(rt_priority)
        self.rt_priority = rt_priority
        self._logs = []

    def infra_preexec(self):
        """preexec_fn for the processes that stand in for other machines (the routers, SITL's mocap bridge):
        with ``rt_priority``, SCHED_FIFO at the daemons' priority, so that neither starves nor preempts the
        other. On a real swarm they run on the ground and the daemons cannot starve them; here, at SCHED_OTHER
        beside FIFO daemons and PX4's FIFO threads, the bridge lost 2-27 % of the SITL truth on a busy 2-core
        machine (docs/sitl_history.md)."""
        return None if self.rt_priority is None else functools.partial(_enter_fifo, self.rt_priority)

    def connect(self) -> list[str]:
        """Every router's endpoint (the first is the one a single-router harness has)."""
        return [f"{'tls' if self.tls else 'tcp'}/127.0.0.1:{port}" for port in self.ports]

    def router_args(self, i: int = 0) -> list[str]:
        """Router ``i``'s command line (it connects to the routers before it): the TLS + access-control
        router.json5 of out/keys when TLS is on."""
        args = [self.python, "-m", "companion.transport.router", "--listen", self.connect()[i]]
        for other in self.connect()[:i]:
            args += ["--connect", other]
        if self.tls:
            args += ["--zenoh-config", str(self.out / "keys" / "router.json5")]
        return args

    def start(self, ids=None) -> None:
        for i in range(len(self.ports)):
            self.start_router(i)
        self.start_ground()
        for i in ids or [a.id for a in self.cfg.agents]:
            self.start_agent(i)

    def start_router(self, i: int = 0) -> subprocess.Popen:
        """Router ``i`` (its log: router.log for the first, router<i + 1>.log for the others)."""
        log = open(self.out / ("router.log" if i == 0 else f"router{i + 1}.log"), "w")
        self._logs.append(log)
        p = subprocess.Popen(self.router_args(i), stdout=log, stderr=subprocess.STDOUT, env=self.env,
                             preexec_fn=self.infra_preexec())
        self.routers.append(p)
        if i == 0:
            self.router = p
        wait_port(self.ports[i], 10.0)
        return p

    def kill_router(self, i: int, sig=signal.SIGKILL) -> None:
        """A router fault: router ``i`` killed (SIGKILL: its sockets close without a goodbye) or hung
        (SIGSTOP: its links stay open and forward nothing, as when its host vanishes; close() resumes it)."""
        p = self.routers[i]
        if p.poll() is None:
            p.send_signal(sig)
            if sig == signal.SIGKILL:
                p.wait(10)

    def start_ground(self) -> None:
        """What the ground runs once the routers are up, before the daemons: the ground heartbeat, from a
        thread of this process with its own session (companion.ground)."""
        from companion.ctl import _transport
        from companion.ground import HeartbeatThread

        cfg = self.load()
        self.ground = HeartbeatThread(_transport(cfg, self.connect()), cfg.transport.key_prefix or cfg.swarm)
        self.ground.start()
        if not self.ground.ready.wait(30.0) or self.ground.error is not None:
            raise RuntimeError(f"the harness's ground heartbeat could not start: {self.ground.error}")

    def stop_ground(self) -> None:
        """The ground heartbeat stops (a ground fault: the daemons that heard it hold, then land)."""
        if self.ground is not None:
            self.ground.stop()
            self.ground = None

    def start_agent(self, i: int) -> subprocess.Popen:
        log = open(self.out / f"agent{i}.log", "w")
        self._logs.append(log)
        extra = ["--profile", str(self.out / f"agent{i}.prof")] if self.profile else []
        p = subprocess.Popen([self.python, "-m", "companion.cli", "--id", str(i), "--config", str(self.config_path),
                              *extra], stdout=log, stderr=subprocess.STDOUT, env=self.env,
                             preexec_fn=None if self.rt_priority is None
                             else functools.partial(_enter_fifo, self.rt_priority))
        self.agents[i] = p
        return p

    async def command(self, command: wire.Command, **kw) -> None:
        await send(self.load(), command, connect=self.connect(), **kw)

    def load(self) -> SwarmConfig:
        from companion.config import load_config

        return load_config(self.config_path)

    async def wait_for(self, predicate, timeout: float, poll: float = 1.0) -> SwarmView:
        """Listen until predicate(view) holds; raise TimeoutError with what was seen."""
        end = time.time() + timeout
        view = None
        while time.time() < end:
            self.check_alive()
            view = await watch(self.load(), poll, connect=self.connect())
            if predicate(view):
                return view
        seen = {} if view is None else {j: wire.FlightMode(s.mode).name for j, (s, _) in view.states.items()}
        raise TimeoutError(f"timed out after {timeout:.0f} s; agents seen: {seen}")

    def check_alive(self) -> None:
        """Raise if a process the run cannot go on without has died (checked on every wait_for poll). Here,
        none: the fault tests end daemons and routers on purpose; SitlSwarm checks PX4 and the bridge."""

    def signal_all(self, sig=signal.SIGTERM) -> None:
        for p in self.agents.values():
            if p.poll() is None:
                p.send_signal(sig)

    def wait_exit(self, timeout: float) -> dict[int, int | None]:
        end = time.time() + timeout
        for p in self.agents.values():
            try:
                p.wait(max(0.1, end - time.time()))
            except subprocess.TimeoutExpired:
                pass
        return {i: p.poll() for i, p in self.agents.items()}

    def close(self) -> None:
        self.stop_ground()
        for p in list(self.agents.values()) + self.routers:
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)  # one hung by kill_router(SIGSTOP) must run to end
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        for f in self._logs:
            f.close()

    def records(self) -> list[Path]:
        return sorted((self.out / "records").glob("*.mcap"))


def wait_port(port: int, timeout: float) -> None:
    """Until something listens on loopback ``port`` (a router started); TimeoutError after ``timeout`` s."""
    end = time.time() + timeout
    while time.time() < end:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise TimeoutError(f"the zenoh router did not listen on port {port} within {timeout:.0f} s")


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of process ``pid`` (s), from /proc; None once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_mb(pid: int) -> float | None:
    """Resident memory of process ``pid`` (MB), from /proc; None once it is gone."""
    try:
        m = re.search(r"VmRSS:\s+(\d+) kB", Path(f"/proc/{pid}/status").read_text())
    except OSError:
        return None
    return int(m.group(1)) / 1024 if m else None


def in_mode(*modes):
    names = {m.name for m in modes}
    return lambda view: len(view.states) == view.cfg.n and all(
        wire.FlightMode(s.mode).name in names for s, _ in view.states.values())


async def to_formation(swarm: Swarm, *, lead: float = 2.0, timeout: float = 60.0,
                       altitude: float | None = None) -> float:
    """As an operator would: wait for every agent, take off, wait for the hover,
    start with a common epoch, wait for FORMATION; returns the epoch."""
    F = wire.FlightMode
    await swarm.wait_for(lambda v: len(v.states) == v.cfg.n, timeout)
    await swarm.command(wire.Command.TAKEOFF, arg=altitude or swarm.cfg.vehicle.takeoff_altitude)
    view = await swarm.wait_for(in_mode(F.HOVER), timeout)
    plan = plan_entry(swarm.load(), {j: s.position for j, (s, _) in view.states.items()})  # formation.assign
    epoch = start_epoch(swarm.cfg.T, lead, time.time())
    await swarm.command(wire.Command.START, epoch=epoch, payload=plan.payload)
    await swarm.wait_for(in_mode(F.FORMATION), timeout)
    return epoch


async def mission(swarm: Swarm, duration: float, *, lead: float = 2.0, timeout: float = 60.0) -> dict:
    """Takeoff, hover, start, formation for ``duration`` s, land; returns timings."""
    F = wire.FlightMode
    t0 = time.time()
    epoch = await to_formation(swarm, lead=lead, timeout=timeout)
    await asyncio.sleep(max(0.0, epoch + duration - time.time()))
    land_at = time.time()
    await swarm.command(wire.Command.LAND)
    await swarm.wait_for(in_mode(F.LANDED, F.IDLE), timeout)
    return {"epoch": epoch, "k0": int(epoch / swarm.cfg.T + 1e-9), "land_at": land_at,
            "elapsed": time.time() - t0}


_EXIT = re.compile(r"exit: (\{.*\})\s*$")
_TRANSITION = re.compile(r"transition: (\S+ -> \S+: .*)$")
_STAMP = re.compile(r"^(\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d+)Z ")


def _stamp(line: str) -> float | None:
    """The UTC time (s since the epoch) of a plain log line, None when it has none (journal format)."""
    m = _STAMP.match(line)
    if m is None:
        return None
    return datetime.fromisoformat(m.group(1)).replace(tzinfo=UTC).timestamp()


def daemon_log_facts(path: Path) -> dict:
    """The exit summary (timing), the transitions a daemon logged and when (``times``, None where the
    line had no time stamp)."""
    facts: dict = {"transitions": [], "times": [], "exit": None}
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return facts
    for line in text.splitlines():
        m = _TRANSITION.search(line)
        if m:
            facts["transitions"].append(m.group(1)[:300])
            facts["times"].append(_stamp(line))
        m = _EXIT.search(line)
        if m:
            try:
                facts["exit"] = json.loads(m.group(1))
            except ValueError:
                pass
    return facts


def failsafes_of(transitions: dict, *, times: dict | None = None, land_at: float | None = None) -> dict:
    """Per agent, the logged transitions into or out of a failsafe (HOLD, FAILSAFE_LAND, STANDDOWN), and out
    of the formation into a hover (PeerHold: another agent's failure stopped this one); only agents that had
    one.

    With ``times`` (per agent, as ``daemon_log_facts`` gives them) and ``land_at`` (when the operator's LAND
    was sent), a formation-to-hover from that time on is the end of the mission, not a failsafe: a peer
    that heard LAND first is LANDING, and its STATE can reach an agent before the LAND command does. Real
    failsafes after the land still count."""
    def peer_hold_after_land(t: str, at: float | None) -> bool:
        return (land_at is not None and at is not None and at >= land_at
                and "FORMATION -> HOVER" in t and "PeerHold" in t)

    def failsafe(t: str, at: float | None) -> bool:
        if peer_hold_after_land(t, at):
            return False
        return (any(f"{p} ->" in t or f"-> {p}" in t for p in ("HOLD", "FAILSAFE_LAND", "STANDDOWN"))
                or "FORMATION -> HOVER" in t)
    times = times or {}
    out = {j: [t for t, at in zip(tr, times.get(j) or [None] * len(tr), strict=True) if failsafe(t, at)]
           for j, tr in transitions.items()}
    return {j: f for j, f in out.items() if f}


def logged_failsafes(cfg: SwarmConfig, out: Path, land_at: float | None = None) -> dict:
    """failsafes_of the transitions each daemon logged in ``out``/agent<id>.log."""
    facts = {a.id: daemon_log_facts(out / f"agent{a.id}.log") for a in cfg.agents}
    return failsafes_of({j: f["transitions"] for j, f in facts.items()},
                        times={j: f["times"] for j, f in facts.items()}, land_at=land_at)


def run(cfg: SwarmConfig, out: Path, duration: float, figures: bool = True, tls: bool = True,
        routers: int = 1) -> dict:
    swarm = Swarm(cfg, out, tls=tls, routers=routers)
    try:
        swarm.start()
        info = asyncio.run(mission(swarm, duration))
        swarm.signal_all(signal.SIGTERM)
        codes = swarm.wait_exit(30.0)
    finally:
        swarm.close()
    info["exit_codes"] = codes
    info["failsafes"] = logged_failsafes(cfg, out, land_at=info.get("land_at"))
    if figures and swarm.records():
        from companion.plot import plot_records

        plot_records(swarm.records(), out / "figures")
    (out / "mission.json").write_text(json.dumps(info, indent=2))
    return info
