"""The bridge's ``motioncapture`` source: a lab's mocap system through libmotioncapture.

libmotioncapture's Python package (``motioncapture``) puts Vicon, OptiTrack,
Qualisys, VRPN, ... behind one ``motioncapture.connect(type, options)``;
``waitForNextFrame()`` blocks until the system's next frame (it releases the
GIL) and ``rigidBodies`` is then a name -> pose dict of the bodies tracked in
that frame (occluded bodies are left out). Positions are metres and
quaternions (w, x, y, z) body-to-world, both in the system's own frame, which
the bridge publishes as is under ``mocap.frame``.

Two things of the binding shape this module:

* ``connect`` holds the GIL and, for Vicon and OptiTrack, never returns when
  no server answers: no Python thread, signal handler or timeout would run
  again. So for every type but ``mock`` the connection is first tried in a
  child process, killed after ``connect_timeout``; only a type that connects
  there is connected in this process.
* The package is imported only when this source is opened (it is not needed
  on a drone, and there is no aarch64 wheel; docs/mocap_bridge.md).
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading

from ..config import SwarmConfig
from .bridge import FRAMES, Body, BridgeError, Sink, Source, check_unique

#: the backends built into the PyPI wheel motioncapture 1.1 (the others answer "Unknown motion capture type!")
WHEEL_BACKENDS = ("mock", "vicon", "optitrack", "qualisys", "vrpn")

_PROBE = """
import json, os, sys
try:
    import motioncapture
    motioncapture.connect(sys.argv[1], json.loads(sys.argv[2]))
except BaseException as exc:
    print(exc, flush=True)
    os._exit(3)
os._exit(0)
"""


def _text(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return str(v)


def _import():
    try:
        import motioncapture
    except ImportError as exc:
        raise BridgeError(f"the motioncapture package is not installed ({exc}); 'pip install motioncapture' "
                          f"(wheels for x86_64 Linux and Windows; elsewhere pip builds it, which needs a C++ "
                          f"compiler, cmake, boost and eigen)") from None
    return motioncapture


class MotionCaptureSource(Source):
    """libmotioncapture; see the module docstring."""

    def __init__(self, cfg: SwarmConfig, bodies: list[Body], **kw):
        super().__init__(cfg, bodies, **kw)
        self.frame = FRAMES[cfg.mocap.frame]
        self.type = self.bcfg.type
        self.options = {str(k): _text(v) for k, v in self.bcfg.options.items()}
        if self.bcfg.hostname is not None:
            self.options["hostname"] = self.bcfg.hostname
        self._mc = None
        self._probe: subprocess.Popen | None = None
        self._lock = threading.Lock()
        self._closed = False
        self._names: object = {}  # the newest frame's rigid bodies (only the keys are read)
        self._wanted = [(str(b.ref), b.agent) for b in bodies]

    @classmethod
    def resolve(cls, cfg: SwarmConfig) -> list[Body]:
        out = []
        for a in cfg.agents:
            rb = a.mocap.rigid_body
            name = str(rb) if rb is not None else (a.name or str(a.id))
            out.append(Body(a.id, name, f"rigid body {name!r}"))
        return check_unique(out, "the motioncapture source matches rigid bodies by name")

    def describe(self) -> str:
        host = self.options.get("hostname")
        return f"motioncapture {self.type}" + (f" at {host}" if host else "")

    def diagnose(self) -> str:
        names = sorted(self._names)
        return ("rigid bodies " + ", ".join(repr(n) for n in names[:20]) + (" ..." if len(names) > 20 else "")
                if names else "no rigid bodies in its frames")

    def _explain(self, message: str) -> str:
        if "Unknown motion capture type" in message:
            return (f"mocap.bridge.type {self.type!r} is not built into the installed motioncapture package "
                    f"(its PyPI wheel has {', '.join(WHEEL_BACKENDS)})")
        return f"{self.describe()}: {message}"

    def open(self) -> None:
        if self.type is None:
            raise BridgeError("mocap.bridge.type: required for the motioncapture source: the mocap system, one of "
                              f"{', '.join(WHEEL_BACKENDS)} ('mock' serves fixed poses, for tests)")
        mc = _import()
        if self.type != "mock":
            self._try_in_child()
        try:
            m = mc.connect(self.type, self.options)
        except Exception as exc:  # noqa: BLE001 - RuntimeError from the C++ side, anything else alike
            raise BridgeError(self._explain(str(exc))) from None
        with self._lock:
            self._mc = m

    def _try_in_child(self) -> None:
        timeout = self.bcfg.connect_timeout
        with self._lock:
            if self._closed:
                raise BridgeError("stopped while connecting")
            probe = self._probe = subprocess.Popen(
                [sys.executable, "-c", _PROBE, self.type, json.dumps(self.options)], stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        try:
            out, _ = probe.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            probe.kill()
            probe.communicate()
            raise BridgeError(f"{self.describe()}: no answer within {timeout:g} s (mocap.bridge.hostname, "
                              f"mocap.bridge.connect_timeout; is the mocap server running and reachable?)") from None
        finally:
            with self._lock:
                self._probe = None
        if self._closed:
            raise BridgeError("stopped while connecting")
        if probe.returncode != 0:
            lines = (out or "").strip().splitlines()
            raise BridgeError(self._explain(lines[-1] if lines else f"the connection attempt exited {probe.returncode}"))

    def run(self, sink: Sink, stop: threading.Event) -> None:
        m = self._mc
        if m is None:
            return
        wanted = self._wanted
        clock = self.clock
        while not stop.is_set():
            m.waitForNextFrame()
            t = clock()
            bodies = m.rigidBodies
            self._names = bodies
            sink.on_frame(t)
            for name, agent in wanted:
                rb = bodies.get(name)
                if rb is None:
                    continue
                r = rb.rotation
                sink.on_pose(agent, t, rb.position.tolist(), (r.w, r.x, r.y, r.z))

    def close(self) -> None:
        with self._lock:
            self._closed = True
            if self._probe is not None and self._probe.poll() is None:
                self._probe.kill()
