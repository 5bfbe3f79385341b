"""``companion ground --config FILE``: the ground station in one command.

    companion ground --config swarm.yaml [--no-router] [--no-bridge] [--no-view] [--view-port 8765]
                     [--view-host 127.0.0.1] [--log-dir ground-logs] [--wait 3] [--duration S]

A supervisor. It starts, as child processes of the same Python (``python -m companion...``), what the
config asks of the ground station:

* **the zenoh router(s)**: one per ``transport.connect`` endpoint that names this machine (a loopback
  address, or an address of one of its interfaces), listening on that endpoint's port (on every
  interface, or on the loopback address itself when the endpoint is one) and connected to the config's
  other routers; ``python -m companion.transport.router``. With ``security.enabled`` each runs the TLS and
  access-control ``router.json5`` that ``companion keys init`` wrote next to the keys (``security.keys``);
  a missing one is an error naming it (exit 2). A port already taken (``companion-router.service``?) is an
  error too (exit 1); ``--no-router`` uses the router that runs there instead. Endpoints on other machines
  are their routers: none is started for them;
* **the mocap bridge** (``companion mocap-bridge --config FILE``) when the daemons read their poses from
  the ground (``mocap.driver: zenoh``) and ``mocap.bridge`` names a source, unless ``--no-bridge``;
* **the live view** (``python -m companion.liveview``: the swarm in Foxglove on ``ws://HOST:PORT``),
  unless ``--no-view``; without the optional ``foxglove-sdk`` package one line says
  ``pip install 'companion[view]'`` and the rest runs without it.

Then it listens ``--wait`` seconds (default 3) to the swarm as ``companion ctl status`` does and reports
each agent heard (its mode, its HEALTH's ``clock_offset_s``), warns naming every agent whose clock is off
by more than ``safety.clock_offset_max`` (those would refuse ``ctl start``), lists the agents not heard
(not an error: the drones may not be up yet), prints what to run next, and supervises: a child that exits
unexpectedly is logged with its exit code and started again after 1, 2, then 4 s, at most
:data:`MAX_RESTARTS` times in a row (a child that then ran :data:`STABLE_AFTER` seconds has its count
reset); after that it is left stopped, and when no child is left the supervisor exits 1.

SIGINT / SIGTERM / SIGHUP (or ``--duration``) stop every child (SIGTERM, then SIGKILL after 10 s), last
started first, and exit 0. The children run in their own process groups (a Ctrl-C reaches the supervisor
only, which stops them in order) and get SIGTERM should the supervisor itself die (Linux's
PR_SET_PDEATHSIG). Each child's output goes to ``LOG_DIR/<name>.log`` (appended, one header line per
start), the supervisor's own lines to the terminal and ``LOG_DIR/ground.log``.

It publishes no ground heartbeat itself: the mocap bridge does while poses flow, ``ctl monitor`` does
while it runs (companion.ground). Errors are one line on stderr, never a traceback: exit 2 for a config
(or a key file) it cannot use, 1 when the ground station cannot run.

The systemd units (``systemd/companion-router.service``, ``companion-mocap-bridge.service``) are the
service path; this command is the interactive one (docs/deploy.md, *The ground station in one command*).
"""

from __future__ import annotations

import asyncio
import ctypes
import ipaddress
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import security, wire
from .config import ConfigError, SwarmConfig, load_config

MAX_RESTARTS = 3
BACKOFF = 1.0  # s before the first restart; doubled for each further one
STABLE_AFTER = 60.0  # s: a child that ran this long since its last start has its restart count reset
STOP_TIMEOUT = 10.0  # s between SIGTERM and SIGKILL
START_TIMEOUT = 15.0  # s for a router to listen
DEFAULT_LOG_DIR = "ground-logs"
ROUTER_SCHEMES = ("tcp", "tls", "udp", "quic")

_ENDPOINT = re.compile(r"^(?P<scheme>[A-Za-z0-9-]+)/(?P<addr>[^?#]+)")


class GroundError(Exception):
    """The ground station cannot run: one line on stderr, exit ``code``."""

    def __init__(self, msg: str, code: int = 1):
        super().__init__(msg)
        self.code = code


# ---------------------------------------------------------------------------------------- endpoints
@dataclass(frozen=True)
class Endpoint:
    text: str  # as the config writes it
    scheme: str
    host: str  # without brackets
    port: int

    @property
    def tcp(self) -> bool:
        return self.scheme in ("tcp", "tls")


def parse_endpoint(text: str) -> Endpoint | None:
    """``tcp/192.168.1.10:7447`` (``tls/[::1]:7447``, metadata after ``?`` or ``#`` ignored); None for an
    endpoint that is not host:port."""
    m = _ENDPOINT.match(text.strip())
    if not m:
        return None
    addr = m.group("addr")
    host, sep, port = addr.rpartition(":")
    if not sep or not port.isdigit() or not host:
        return None
    return Endpoint(text, m.group("scheme").lower(), host.strip("[]"), int(port))


def is_local(host: str) -> bool:
    """Whether ``host`` names this machine: a loopback or unspecified address, or one its interfaces
    have (an address this machine can bind to)."""
    if host in ("localhost", "0.0.0.0", "::", ""):
        return True
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_DGRAM)
    except OSError:
        return False
    for family, _t, _p, _c, addr in infos:
        try:
            ip = ipaddress.ip_address(str(addr[0]).split("%")[0])
        except ValueError:
            continue
        if ip.is_loopback or ip.is_unspecified:
            return True
        try:
            with socket.socket(family, socket.SOCK_DGRAM) as s:
                s.bind((addr[0], 0))
            return True
        except OSError:
            continue
    return False


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def listen_endpoint(ep: Endpoint) -> Endpoint:
    """Where the router for ``ep`` listens: the loopback address itself, else every interface."""
    if _is_loopback(ep.host):
        host = "127.0.0.1" if ep.host == "localhost" else ep.host
    else:
        host = "::" if ":" in ep.host else "0.0.0.0"
    shown = f"[{host}]" if ":" in host else host
    return Endpoint(f"{ep.scheme}/{shown}:{ep.port}", ep.scheme, host, ep.port)


def port_free(host: str, port: int, tcp: bool = True) -> bool:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM if tcp else socket.SOCK_DGRAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # what the router's listener does too
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def port_open(host: str, port: int) -> bool:
    """Whether something accepts TCP connections on host:port (an unspecified address: on loopback)."""
    if host in ("0.0.0.0", ""):
        host = "127.0.0.1"
    elif host == "::":
        host = "::1"
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.settimeout(0.5)
        return s.connect_ex((host, port)) == 0


# ---------------------------------------------------------------------------------------- children
_PRCTL = None
if sys.platform.startswith("linux"):
    try:
        _PRCTL = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):  # pragma: no cover
        _PRCTL = None
_PR_SET_PDEATHSIG = 1


def _in_child() -> None:  # between fork and exec: the child gets SIGTERM should the supervisor die
    if _PRCTL is not None:
        _PRCTL(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)


@dataclass
class Child:
    name: str  # router, router-2, mocap-bridge, liveview (and its log file's name)
    argv: list[str]
    log_path: Path
    wait_for: tuple[str, int] | None = None  # a TCP port it listens on once up
    proc: subprocess.Popen | None = None
    started: float = 0.0  # time.monotonic() of the last start
    restarts: int = 0  # restarts in a row
    due: float | None = None  # when the next restart is due (monotonic)
    gave_up: bool = False
    exits: list[int] = field(default_factory=list)

    def start(self, env: dict) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "ab") as log:
            log.write(f"--- {time.strftime('%Y-%m-%dT%H:%M:%S')} {' '.join(self.argv)}\n".encode())
            log.flush()
            # preexec_fn only calls prctl(2) through ctypes between fork and exec: nothing that takes a lock
            self.proc = subprocess.Popen(self.argv, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                         env=env, process_group=0,
                                         preexec_fn=_in_child if _PRCTL else None)  # noqa: PLW1509
        self.started = time.monotonic()
        self.due = None

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def tail(self) -> str:
        """The last line the child wrote (for the one line that reports its exit)."""
        try:
            with open(self.log_path, "rb") as f:
                f.seek(0, os.SEEK_END)
                f.seek(max(0, f.tell() - 4096))
                lines = [ln.strip() for ln in f.read().decode("utf-8", "replace").splitlines()]
        except OSError:
            return ""
        lines = [ln for ln in lines if ln and not ln.startswith("--- ")]
        return lines[-1][:300] if lines else ""


@dataclass
class Plan:
    routers: list[Child]
    others: list[Child]  # bridge, view
    notes: list[str]  # what is not started, and why
    warnings: list[str]
    view_url: str | None = None

    @property
    def children(self) -> list[Child]:
        return self.routers + self.others


def router_children(cfg: SwarmConfig, log_dir: Path, python: str,
                    config_path: str = "FILE") -> tuple[list[Child], list[str]]:
    """The routers ``transport.connect`` needs on this machine; raises GroundError for one that cannot
    start (its router.json5 missing, its port taken)."""
    notes: list[str] = []
    eps = list(cfg.transport.connect)
    if not eps:
        return [], ["no router: transport.connect is empty (the sessions find each other as peers)"]
    parsed = [(text, parse_endpoint(text)) for text in eps]
    local, remote = [], []
    for text, ep in parsed:
        if ep is None or ep.scheme not in ROUTER_SCHEMES:
            notes.append(f"no router for {text}: only {'/'.join(ROUTER_SCHEMES)} host:port endpoints are run here")
        elif is_local(ep.host):
            local.append(ep)
        else:
            remote.append(ep)
    if remote:
        notes.append(f"router{'s' * (len(remote) > 1)} on other machines (not started here): "
                     + ", ".join(e.text for e in remote))
    if not local:
        return [], notes
    zconf = None
    if cfg.security.enabled:
        zconf = Path(cfg.security.keys) / "router.json5"
        if not zconf.is_file():
            raise GroundError(f"security.enabled is on but {zconf} is missing: the router needs the TLS and "
                              f"access-control config that 'companion keys init --config {config_path}' writes next to "
                              f"the keys (security.keys)", 2)
    children = []
    for i, ep in enumerate(local):
        lep = listen_endpoint(ep)
        if not port_free(lep.host, lep.port, lep.tcp):
            raise GroundError(f"cannot start the router for {ep.text}: port {ep.port} is already in use on this "
                              f"machine (companion-router.service? 'systemctl stop companion-router', or pass "
                              f"--no-router to use the router that runs there)")
        argv = [python, "-m", "companion.transport.router", "--listen", lep.text]
        for other in [e.text for e in local[:i]] + [e.text for e in remote]:
            argv += ["--connect", other]
        if zconf is not None:
            argv += ["--zenoh-config", str(zconf)]
        name = "router" if i == 0 else f"router-{i + 1}"
        children.append(Child(name, argv, log_dir / f"{name}.log", wait_for=(lep.host, lep.port) if lep.tcp else None))
    return children, notes


def bridge_child(cfg: SwarmConfig, config_path: str, log_dir: Path, python: str) -> tuple[Child | None, str]:
    """The mocap bridge, or None and why not."""
    b = cfg.mocap.bridge
    if cfg.mocap.driver != "zenoh":
        return None, (f"no mocap bridge: mocap.driver is {cfg.mocap.driver} (the daemons do not read MOCAP from "
                      f"the ground)")
    if b.source == "motioncapture" and b.type is None:
        return None, ("WARNING: no mocap bridge: mocap.driver is zenoh but mocap.bridge.type is not set "
                      "(docs/mocap_bridge.md): the daemons will get no poses")
    if cfg.security.enabled:
        security.load_identity(cfg.security.keys, security.MOCAP_BRIDGE)  # SecurityError names the file
    argv = [python, "-m", "companion.cli", "mocap-bridge", "--config", config_path]
    return Child("mocap-bridge", argv, log_dir / "mocap-bridge.log"), f"mocap bridge: source {b.source}"


def make_plan(cfg: SwarmConfig, args, config_path: str, log_dir: Path, python: str = sys.executable) -> Plan:
    from . import liveview

    routers, notes = ([], ["--no-router: using the router(s) already running"]) if args.no_router else \
        router_children(cfg, log_dir, python, args.config)
    warnings: list[str] = []
    others: list[Child] = []
    if args.no_bridge:
        notes.append("--no-bridge: no mocap bridge")
    else:
        child, why = bridge_child(cfg, config_path, log_dir, python)
        if child is not None:
            others.append(child)
        elif why.startswith("WARNING: "):
            warnings.append(why[len("WARNING: "):])
        else:
            notes.append(why)
    view_url = None
    if args.no_view:
        notes.append("--no-view: no live view")
    elif not liveview.available():
        warnings.append(f"the live view needs the foxglove-sdk package: {liveview.INSTALL_HINT}; running without it")
    elif not port_free(args.view_host, args.view_port):
        warnings.append(f"no live view: port {args.view_port} is in use on {args.view_host} (or {args.view_host} is "
                        f"not an address of this machine): choose another with --view-port, --view-host")
    else:
        argv = [python, "-m", "companion.liveview", "--config", config_path, "--port", str(args.view_port),
                "--host", args.view_host]
        others.append(Child("liveview", argv, log_dir / "liveview.log", wait_for=(args.view_host, args.view_port)))
        view_url = liveview.url(args.view_host, args.view_port)
    return Plan(routers, others, notes, warnings, view_url)


# ---------------------------------------------------------------------------------------- time sync
async def _listen(cfg: SwarmConfig, seconds: float, stopped):
    """A SwarmView of what the swarm said in ``seconds`` (or until ``stopped()``)."""
    from . import keys
    from .ctl import SwarmView, _transport

    view = SwarmView(cfg)
    prefix = cfg.transport.key_prefix or cfg.swarm
    tr = _transport(cfg, None)
    async with tr:
        tr.subscribe(keys.all_states(prefix), view.on_state)
        tr.subscribe(keys.all_health(prefix), view.on_health)
        end = time.monotonic() + seconds
        while time.monotonic() < end and not stopped():
            await asyncio.sleep(0.1)
    return view


def sync_report(cfg: SwarmConfig, view) -> tuple[list[str], list[str]]:
    """What ``ctl status`` would say about the clocks: (lines, warnings)."""
    from .ctl import mode_label

    limit = cfg.safety.clock_offset_max
    lines, off = [], []
    for a in cfg.agents:
        st, hl = view.states.get(a.id), view.health.get(a.id)
        if st is None and hl is None:
            continue
        mode = mode_label((st or hl)[0].mode)
        name = f" ({a.name})" if a.name else ""
        if hl is None:
            lines.append(f"  agent {a.id}{name}: {mode}, clock offset: no HEALTH heard yet")
            continue
        h = hl[0]
        over = abs(h.clock_offset_s) > limit or bool(h.flags & wire.HealthFlag.CLOCK_UNSYNCED)
        if over:
            off.append(a.id)
        lines.append(f"  agent {a.id}{name}: {mode}, clock offset {h.clock_offset_s * 1e3:+.1f} ms"
                     + (f"  <- beyond safety.clock_offset_max = {limit * 1e3:g} ms" if over else ""))
    missing = [a.id for a in cfg.agents if a.id not in view.states and a.id not in view.health]
    if missing:
        lines.append(f"  not heard: agent{'s' * (len(missing) > 1)} {', '.join(map(str, missing))}")
    warnings = []
    if off:
        warnings.append(f"agent{'s' * (len(off) > 1)} {', '.join(map(str, off))}: clock off the swarm's by more "
                        f"than safety.clock_offset_max = {limit:g} s (or CLOCK_UNSYNCED): 'ctl start' would be "
                        f"refused; fix their time sync (chrony) first")
    return lines, warnings


# ---------------------------------------------------------------------------------------- supervisor
class Supervisor:
    def __init__(self, cfg: SwarmConfig, args, config_path: str, log_dir: Path, out=None, err=None):
        self.cfg, self.args, self.config_path, self.log_dir = cfg, args, config_path, log_dir
        self.out, self.err = out or sys.stdout, err or sys.stderr
        self.stop = threading.Event()
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.plan: Plan | None = None
        self._log = None

    # ------------------------------------------------------------ output
    def say(self, msg: str) -> None:
        print(f"ground: {msg}", file=self.out, flush=True)
        self._record(msg)

    def warn(self, msg: str) -> None:
        print(f"companion: warning: {msg}", file=self.err, flush=True)
        self._record(f"WARNING: {msg}")

    def _record(self, msg: str) -> None:
        if self._log is not None:
            try:
                self._log.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} {msg}\n")
                self._log.flush()
            except (OSError, ValueError):
                pass

    # ------------------------------------------------------------ run
    def run(self) -> int:
        t0 = time.monotonic()
        end = None if self.args.duration is None else t0 + self.args.duration
        try:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            self._log = open(self.log_dir / "ground.log", "a", encoding="utf-8")  # noqa: SIM115 - closed in run()
        except OSError as exc:
            raise GroundError(f"--log-dir {self.log_dir}: cannot write there: {exc.strerror or exc}") from None
        old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
        try:
            self.plan = make_plan(self.cfg, self.args, self.config_path, self.log_dir)
            for note in self.plan.notes:
                self.say(note)
            for w in self.plan.warnings:
                self.warn(w)
            self._start_routers()
            if not self.stop.is_set():
                for c in self.plan.others:
                    self._start(c)
                self._check_sync()
            if not self.stop.is_set():
                self._next_steps()
            return self._supervise(end)
        finally:
            self._stop_all()
            for s, h in old.items():
                signal.signal(s, h)
            if self._log is not None:
                self._log.close()

    def _on_signal(self, signum, _frame) -> None:
        self.stop.set()

    def _start(self, c: Child) -> None:
        try:
            c.start(self.env)
        except OSError as exc:
            raise GroundError(f"cannot start {c.name} ({c.argv[0]}): {exc.strerror or exc}") from None
        self.say(f"started {c.name} (pid {c.proc.pid}): {' '.join(c.argv[1:])}; log {c.log_path}")

    def _start_routers(self) -> None:
        for c in self.plan.routers:
            self._start(c)
            if c.wait_for is None:
                continue
            deadline = time.monotonic() + START_TIMEOUT
            while not port_open(*c.wait_for):
                rc = c.proc.poll()
                if rc is not None:
                    raise GroundError(f"{c.name} exited at start with code {rc}: {c.tail() or 'no output'} "
                                      f"(log {c.log_path})")
                if self.stop.is_set():
                    return
                if time.monotonic() > deadline:
                    raise GroundError(f"{c.name} did not listen on port {c.wait_for[1]} within {START_TIMEOUT:g} s "
                                      f"(log {c.log_path})")
                time.sleep(0.05)
            self.say(f"{c.name} is up: listening on port {c.wait_for[1]}")

    def _check_sync(self) -> None:
        from .transport.base import TransportError

        wait = self.args.wait
        if wait <= 0:
            self.say("time sync: not checked (--wait 0)")
            return
        self.say(f"time sync: listening {wait:g} s to the swarm (as 'companion ctl status')")
        try:
            view = asyncio.run(_listen(self.cfg, wait, self.stop.is_set))
        except (TransportError, security.SecurityError, OSError) as exc:
            self.warn(f"time sync: cannot listen to the swarm: {exc}")
            return
        lines, warnings = sync_report(self.cfg, view)
        print("\n".join(lines), file=self.out, flush=True)
        for ln in lines:
            self._record(ln)
        for w in warnings:
            self.warn(w)

    def _next_steps(self) -> None:
        cfg = self.config_path_shown
        lines = ["next:",
                 f"  companion ctl status  --config {cfg}     # every agent heard? modes, edges, flags",
                 f"  companion ctl takeoff --config {cfg}",
                 f"  companion ctl start   --config {cfg}     # the formation, from a common epoch",
                 f"  companion ctl monitor --config {cfg}     # live table, Df; sends the ground heartbeat",
                 f"  companion ctl land    --config {cfg}"]
        if self.plan.view_url:
            lines.append(f"  live view: {self.plan.view_url} (Foxglove: Open connection -> Foxglove WebSocket)")
        lines.append(f"  logs: {self.log_dir}/ ; Ctrl-C stops the ground station")
        print("\n".join(lines), file=self.out, flush=True)

    @property
    def config_path_shown(self) -> str:
        return self.args.config

    def _supervise(self, end: float | None) -> int:
        children = self.plan.children
        if not children:
            self.say("nothing to supervise")
            return 0
        while not self.stop.is_set():
            now = time.monotonic()
            if end is not None and now >= end:
                self.say(f"--duration {self.args.duration:g} s over")
                break
            for c in children:
                if c.gave_up:
                    continue
                if c.proc is not None:
                    rc = c.proc.poll()
                    if rc is None:
                        if c.restarts and now - c.started >= STABLE_AFTER:
                            c.restarts = 0
                        continue
                    if self.stop.is_set():
                        break
                    c.exits.append(rc)
                    c.proc = None
                    tail = c.tail()
                    why = f"{c.name} exited unexpectedly with code {rc}" + (f": {tail}" if tail else "")
                    if c.restarts >= MAX_RESTARTS:
                        c.gave_up = True
                        self.warn(f"{why}; not restarting it again ({MAX_RESTARTS} restarts in a row; log "
                                  f"{c.log_path})")
                        continue
                    delay = BACKOFF * 2 ** c.restarts
                    c.due = now + delay
                    self.warn(f"{why}; restarting it in {delay:g} s (restart {c.restarts + 1} of {MAX_RESTARTS})")
                elif c.due is not None and now >= c.due:
                    c.restarts += 1
                    try:
                        self._start(c)
                    except GroundError as exc:
                        self.warn(str(exc))
                        c.gave_up = True
            if all(c.gave_up for c in children):
                print("companion: error: ground: every child has stopped for good; see the logs in "
                      f"{self.log_dir}", file=self.err, flush=True)
                return 1
            self.stop.wait(0.2)
        return 0

    def _stop_all(self) -> None:
        if self.plan is None:
            return
        live = [c for c in reversed(self.plan.children) if c.running]
        for c in live:
            try:
                c.proc.send_signal(signal.SIGCONT)
                c.proc.terminate()
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + STOP_TIMEOUT
        for c in live:
            try:
                rc = c.proc.wait(max(0.1, deadline - time.monotonic()))
                self.say(f"stopped {c.name} (exit code {rc})")
            except subprocess.TimeoutExpired:
                c.proc.kill()
                c.proc.wait()
                self.warn(f"{c.name} did not stop within {STOP_TIMEOUT:g} s of SIGTERM: killed")
        for c in self.plan.children:  # reap one that exited meanwhile
            if c.proc is not None:
                c.proc.poll()


def main(args) -> int:
    """``companion ground``'s entry (args from companion.cli's parser)."""
    def err(msg: str, code: int) -> int:
        print(f"companion: error: {msg}", file=sys.stderr, flush=True)
        return code

    if args.duration is not None and not args.duration > 0:
        return err(f"--duration {args.duration:g}: expected a positive number of seconds", 2)
    if not args.wait >= 0:
        return err(f"--wait {args.wait:g}: expected seconds >= 0", 2)
    if not 1 <= args.view_port <= 65535:
        return err(f"--view-port {args.view_port}: expected 1..65535", 2)
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        return err(exc.first(), 2)
    except OSError as exc:
        return err(f"{args.config}: {exc.strerror or exc}", 2)
    config_path = str(Path(args.config).resolve())
    try:
        if cfg.security.enabled and (not args.no_view or args.wait > 0):
            security.load_identity(cfg.security.keys, security.GROUND)  # the clock check and the view need it
        return Supervisor(cfg, args, config_path, Path(args.log_dir)).run()
    except GroundError as exc:
        return err(str(exc), exc.code)
    except security.SecurityError as exc:
        return err(str(exc), 2)
    except KeyboardInterrupt:  # a second Ctrl-C while stopping
        return 0
    except Exception as exc:  # noqa: BLE001 - never a traceback; the children are stopped by then
        return err(f"ground: {type(exc).__name__}: {exc}", 1)
