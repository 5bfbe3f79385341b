"""The flight record: one MCAP file per agent per run (see docs/record.md).

Writing::

    rec = FlightRecorder(record_path(cfg.logging.record_dir, cfg.swarm, agent_id, time.time()),
                         agent_id=agent_id, swarm=cfg.swarm, T=cfg.T, axes=cfg.axes,
                         config_text=yaml_text, metadata={"host": socket.gethostname()})
    rec.tick(k=k, t=t, mode="formation", own={...}, h={...}, u=u, ...)   # every control tick
    rec.event("mode", "takeoff -> formation", t)                         # transitions, failsafes
    rec.health({...}, t)                                                 # once per second
    rec.close()                                                          # footer + summary

Messages are JSON (``message_encoding`` "json") with a JSON Schema per
channel, so Foxglove Studio opens the file and plots any numeric field. The
swarm clock (UNIX time) of each message is its MCAP log time.

Design, for a record that survives what a flight can do to it:

* ``tick``/``event``/``health`` only check and encode the message (in the
  caller's thread, about 20 us) and queue the bytes; a writer thread puts
  them in the file, so a slow SD card never stalls the control loop.
* An event or a health message wakes the writer at once; ticks wait for it
  to wake on its own, every ``batch_interval`` (0.25 s: 5 ticks at 20 Hz).
  Each wake-up of a thread costs 0.1-0.3 ms of CPU on a virtual machine:
  waking the writer for every tick was about a fifth of a daemon's CPU
  samples in a profile (README, Benchmarks). Each batch becomes its own
  uncompressed MCAP chunk, handed to the OS at once: a process killed with
  SIGKILL loses at most the last ``batch_interval`` of ticks, and no event.
  The file is also fsync'ed every ``fsync_interval`` seconds (power loss).
* Disk trouble (any OSError, e.g. a full or removed card) is logged once at
  error level and every later message is dropped and counted: nothing is
  ever raised into the control loop. ``ok``, ``error`` and ``dropped`` tell.
* ``read_record`` reads the file front to back with mcap's stream reader
  (no index needed) and, on a truncated file, keeps every complete message
  before the cut.
"""

from __future__ import annotations

import io
import json
import logging
import math
import os
import re
import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__

__all__ = [
    "CHANNELS", "EVENT_TOPIC", "FORMAT", "HEALTH_TOPIC", "TICK_TOPIC",
    "FlightRecorder", "Record", "RecordError", "open_flight_record", "prune_records", "read_record", "record_path",
]

log = logging.getLogger("companion.record")

FORMAT = "companion-record/1"
TICK_TOPIC = "/companion/tick"
EVENT_TOPIC = "/companion/event"
HEALTH_TOPIC = "/companion/health"
METADATA_NAME = "companion"

#: metadata keys the recorder owns (the caller's ``metadata`` may not use them)
RESERVED_META = ("format", "agent_id", "swarm", "T", "axes", "config", "software_version", "created_utc")

_MCAP_MAGIC = b"\x89MCAP0\r\n"


# --------------------------------------------------------------------------- schemas
# Foxglove's JSON Schema reader wants "type": "object" with "properties" on every
# object and a single type name per field (no ["number", "null"] unions), so a
# number that was NaN/inf appears as null under "type": "number".

def _num(desc: str) -> dict:
    return {"type": "number", "description": desc}


def _vec(desc: str) -> dict:
    return {"type": "array", "items": {"type": "number"}, "description": desc}


def _obj(desc: str, props: dict, required: tuple = ()) -> dict:
    out = {"type": "object", "description": desc, "properties": props}
    if required:
        out["required"] = list(required)
    return out


TICK_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "companion.Tick",
    "description": "One control tick of protocol (5). ENU frame (x east, y north, z up); SI units; "
                   "a number that was NaN or infinite is null.",
    "type": "object",
    "properties": {
        "k": {"type": "integer", "description": "sample index of this tick"},
        "t": _num("s, swarm clock (UNIX time) of this tick"),
        "mode": {"type": "string", "description": "daemon mode"},
        "own": _obj("own state used for this tick", {
            "p": _vec("m, ENU position [x, y, z]"),
            "v": _vec("m/s, ENU velocity [x, y, z]"),
            "meas_time": _num("s, swarm clock: capture time of the measurement"),
        }),
        "vehicle": _obj("the autopilot's own estimate at this tick, in its local frame (ENU), to compare with own", {
            "p": _vec("m, ENU position [x, y, z]"),
            "v": _vec("m/s, ENU velocity [x, y, z]"),
            "mode": {"type": "string", "description": "autopilot mode"},
        }),
        "h": _obj("formation vector h_i(k) used, per control axis", {
            "p": _vec("m, h_ip"), "v": _vec("m/s, h_iv"), "a": _vec("m/s^2, h_ia (eq. 6)"),
        }),
        "eps": _obj("local formation error x_i(k) - h_i(k), per control axis", {
            "p": _vec("m"), "v": _vec("m/s"),
        }),
        "u": _vec("m/s^2, formation input u_i(k), per control axis"),
        "ref": _obj("control.mode reference: the reference r_i(k) the vehicle tracks, per control axis", {
            "p": _vec("m, p_r"), "v": _vec("m/s, v_r"),
            "anchored": {"type": "boolean", "description": "(R3) pulled the reference back to the vehicle"},
        }),
        "setpoint": _obj("setpoint sent to the autopilot", {
            "v": _vec("m/s, ENU velocity [x, y, z]"),
            "a": _vec("m/s^2, ENU acceleration [x, y, z]; null when velocity only"),
            "clamped": {"type": "boolean", "description": "the safety limits changed the setpoint"},
        }),
        "neighbours": {"type": "array", "description": "latest state heard from each neighbour", "items": _obj(
            "one neighbour", {
                "id": {"type": "integer", "description": "agent id"},
                "k": {"type": "integer", "description": "sample index of the state"},
                "tau": {"type": "integer", "description": "samples, delay tau_ij of this state (k - its k_j)"},
                "tau_injected": {"type": "integer", "description": "samples of tau added by delays.inject "
                                                                  "(the rest is the link's); only with inject"},
                "meas_time": _num("s, swarm clock: capture time of the state"),
                "delay_ms": _num("ms, receive time - meas_time"),
                "p": _vec("m, ENU position"), "v": _vec("m/s, ENU velocity"),
                "used": {"type": "boolean", "description": "the state entered the sum in u_i(k)"},
                "a": _num("a_ij(k), the edge weight"),
                "why": {"type": "string", "description": "why the state was not used"},
            })},
        "kappa": {"type": "integer", "description": "sample index since the formation epoch"},
        "Df_local": _num("m (mixed p/v units), ||x_i(k) - h_i(k)||_2"),
        "timing": _obj("loop timing", {
            "wake_late_ms": _num("ms, how late the tick woke"),
            "compute_ms": _num("ms, the tick's own time, from waking to the setpoint out, less gather_ms"),
            "gather_ms": _num("ms, the tick's wait for its in-neighbours' sample k (at most the gather window)"),
            "cpu_ms": _num("ms, the loop thread's CPU time in compute_ms (the rest: the host ran others)"),
            "mocap_age_ms": _num("ms, age of the own measurement at the tick"),
        }),
    },
    "required": ["k", "t"],
}

EVENT_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "companion.Event",
    "description": "A mode transition, failsafe or error.",
    "type": "object",
    "properties": {
        "t": _num("s, swarm clock"),
        "kind": {"type": "string", "description": "e.g. mode, failsafe, error"},
        "detail": {"type": "string", "description": "free text"},
    },
    "required": ["t", "kind", "detail"],
}

HEALTH_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "companion.Health",
    "description": "Daemon health, once per second; any JSON fields besides t.",
    "type": "object",
    "properties": {"t": _num("s, swarm clock")},
    "additionalProperties": True,
    "required": ["t"],
}

#: topic -> (schema name, JSON Schema)
CHANNELS = {
    TICK_TOPIC: ("companion.Tick", TICK_SCHEMA),
    EVENT_TOPIC: ("companion.Event", EVENT_SCHEMA),
    HEALTH_TOPIC: ("companion.Health", HEALTH_SCHEMA),
}


# --------------------------------------------------------------------------- JSON encoding

def _default(o: Any) -> Any:
    """json ``default``: numpy arrays and scalars to Python (NaN is caught after)."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"{type(o).__name__} is not JSON-able")


_ENCODER = json.JSONEncoder(allow_nan=False, separators=(",", ":"), default=_default)


def _sanitize(o: Any, where: str, depth: int = 0) -> Any:
    """The slow path: a JSON-ready copy with non-finite floats as None; TypeError names the field."""
    if depth > 32:
        raise TypeError(f"{where}: nested too deeply (a reference cycle?)")
    if o is None or isinstance(o, (str, bool)):
        return o
    if isinstance(o, (int, np.integer)) and not isinstance(o, np.bool_):
        return int(o)
    if isinstance(o, (float, np.floating)):
        f = float(o)
        return f if math.isfinite(f) else None
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, np.ndarray):
        o = o.tolist()
    if isinstance(o, Mapping):
        out = {}
        for key, val in o.items():
            if not isinstance(key, str):
                raise TypeError(f"{where}: key {key!r} is not a string")
            out[key] = _sanitize(val, f"{where}.{key}" if where else key, depth + 1)
        return out
    if isinstance(o, (list, tuple)):
        return [_sanitize(v, f"{where}[{i}]", depth + 1) for i, v in enumerate(o)]
    raise TypeError(f"{where or 'value'}: {type(o).__name__} is not JSON-able")


def encode(obj: Mapping) -> bytes:
    """Compact JSON of a mapping: numpy converted, NaN/inf as null; TypeError if not JSON-able."""
    try:
        return _ENCODER.encode(obj).encode()
    except (ValueError, TypeError):  # NaN/inf somewhere, or a bad value: find it the slow way
        return _ENCODER.encode(_sanitize(obj, "")).encode()


# --------------------------------------------------------------------------- file naming

def record_path(record_dir: str | os.PathLike, swarm: str, agent_id: int, now: float | datetime) -> Path:
    """``<record_dir>/<swarm>-agent<id>-<UTC timestamp>.mcap``, e.g.
    ``records/paper-agent1-20260101T000000.000Z.mcap``. ``now``: UNIX seconds or a datetime
    (a naive datetime is taken as UTC). Milliseconds keep a quick restart from reusing a name."""
    if isinstance(now, datetime):
        dt = now.replace(tzinfo=UTC) if now.tzinfo is None else now.astimezone(UTC)
    else:
        dt = datetime.fromtimestamp(float(now), UTC)
    stamp = dt.strftime("%Y%m%dT%H%M%S") + f".{dt.microsecond // 1000:03d}Z"
    return Path(record_dir) / f"{_file_swarm(swarm)}-agent{int(agent_id)}-{stamp}.mcap"


def _file_swarm(swarm: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]", "_", str(swarm)) or "swarm"


# --------------------------------------------------------------------------- disk space

def _free_bytes(path: str | os.PathLike) -> int | None:
    try:
        st = os.statvfs(path)
    except OSError:
        return None
    return st.f_bavail * st.f_frsize


def prune_records(record_dir: str | os.PathLike, swarm: str, *, max_total_mb: float | None = None,
                  max_age_days: float | None = None, min_free_mb: float = 0.0, keep=(),
                  keep_active: float = 60.0, now: float | None = None) -> list[Path]:
    """Delete this swarm's oldest records in ``record_dir`` (oldest created first, by the UTC time in
    the name) until they take at most ``max_total_mb`` (MB, 10^6 bytes), none was last written more
    than ``max_age_days`` ago, and the file system has ``min_free_mb`` free. Called before a new record
    starts (``logging.record_max_total_mb`` etc., docs/record.md). Only files named as ``record_path``
    names them for this swarm are considered; the paths in ``keep`` and any record written to within
    ``keep_active`` seconds (another daemon may be writing it) are never deleted. Each deletion is
    logged; caps that cannot be met are warned about. Returns the deleted paths; never raises OSError."""
    now = time.time() if now is None else float(now)
    record_dir = Path(record_dir)
    pattern = re.compile(re.escape(_file_swarm(swarm)) + r"-agent\d+-(\d{8}T\d{6}\.\d{3}Z)\.mcap")
    kept = {os.path.abspath(p) for p in ([keep] if isinstance(keep, (str, os.PathLike)) else keep)}
    found = []
    try:
        with os.scandir(record_dir) as it:
            for entry in it:
                m = pattern.fullmatch(entry.name)
                if m is None:
                    continue
                try:
                    if not entry.is_file(follow_symlinks=False):
                        continue
                    st = entry.stat(follow_symlinks=False)
                except OSError:
                    continue
                found.append((m.group(1), entry.name, Path(entry.path), st.st_size, st.st_mtime))
    except OSError as exc:
        log.warning("cannot list %s to delete old flight records: %s", record_dir, exc)
        return []
    found.sort()
    total = sum(f[3] for f in found)
    cap = None if max_total_mb is None else float(max_total_mb) * 1e6
    min_free = float(min_free_mb or 0.0) * 1e6
    deleted: list[Path] = []
    for _, _, path, size, mtime in found:
        if os.path.abspath(path) in kept or now - mtime < keep_active:
            continue
        why = []
        if cap is not None and total > cap:
            why.append(f"this swarm's records take {total / 1e6:.1f} MB > record_max_total_mb {max_total_mb:g}")
        if max_age_days is not None and now - mtime > float(max_age_days) * 86400.0:
            why.append(f"last written {(now - mtime) / 86400.0:.1f} days ago > record_max_age_days {max_age_days:g}")
        if min_free > 0:
            free = _free_bytes(record_dir)
            if free is not None and free < min_free:
                why.append(f"{free / 1e6:.1f} MB free < record_min_free_mb {min_free_mb:g}")
        if not why:
            continue
        try:
            path.unlink()
        except FileNotFoundError:
            total -= size
            continue
        except OSError as exc:
            log.warning("cannot delete old flight record %s: %s", path, exc)
            continue
        total -= size
        deleted.append(path)
        log.info("deleted old flight record %s (%.1f MB): %s", path, size / 1e6, "; ".join(why))
    if deleted:
        log.info("deleted %d old flight record(s) of swarm %s in %s; %d left, %.1f MB",
                 len(deleted), swarm, record_dir, len(found) - len(deleted), total / 1e6)
    if cap is not None and total > cap:
        log.warning("this swarm's flight records in %s still take %.1f MB > record_max_total_mb %g "
                    "(the rest are kept or in use)", record_dir, total / 1e6, max_total_mb)
    if min_free > 0:
        free = _free_bytes(record_dir)
        if free is not None and free < min_free:
            log.warning("only %.1f MB free for flight records in %s (record_min_free_mb %g) and no old record of "
                        "swarm %s left to delete: if the disk fills, recording stops and the flight goes on",
                        free / 1e6, record_dir, min_free_mb, swarm)
    return deleted


# --------------------------------------------------------------------------- writer

class _RecordFile(io.BufferedWriter):
    """A plain buffered file; a Python subclass so a test can stand in a failing ``write``."""


def _ns(t: Any) -> int:
    """MCAP log time (ns) from a swarm-clock time; the wall clock if t is unusable."""
    try:
        f = float(t)
    except (TypeError, ValueError):
        return time.time_ns()
    if not math.isfinite(f) or f < 0 or f > 1.8e10:
        return time.time_ns()
    return int(round(f * 1e9))


_STOP = object()


class FlightRecorder:
    """Write one agent's flight record (see the module docstring and docs/record.md).

    ``FlightRecorder(path, *, agent_id, swarm, T, axes, metadata={}, config_text=None)``.
    The file is created exclusively (an existing record is never overwritten); the
    directory must exist. Failing to create it is logged, not raised: check ``ok``.

    ``threaded=False`` writes in the caller's thread (tools, tests); ``max_pending``
    bounds the queue (messages beyond it are dropped and counted, never blocked on);
    ``batch_interval``: how long ticks may wait in the queue (events and health never wait).
    """

    def __init__(self, path: str | os.PathLike, *, agent_id: int, swarm: str, T: float, axes: int | str,
                 metadata: Mapping[str, Any] | None = None, config_text: str | None = None,
                 threaded: bool = True, fsync_interval: float | None = 1.0, max_pending: int = 4096,
                 batch_interval: float = 0.25) -> None:
        self.path = Path(path)
        self.agent_id = int(agent_id)
        self.swarm = str(swarm)
        self.dropped = 0          # messages not written (disk failure, full queue, after close)
        self.written = 0          # messages handed to the file
        self.error: BaseException | None = None
        self._failed = False
        self._closed = False
        self._lock = threading.Lock()
        self._fsync_interval = fsync_interval
        self._last_fsync = time.monotonic()
        self._max_pending = int(max_pending)
        self._seq = {TICK_TOPIC: 0, EVENT_TOPIC: 0, HEALTH_TOPIC: 0}
        self._file = None
        self._writer = None
        self._thread: threading.Thread | None = None
        self._queue: deque | None = None  # what the writer thread has still to write (deque: thread-safe ends)
        self._wake = threading.Event()  # set: the writer should not wait out its batch_interval
        if not batch_interval > 0:
            raise ValueError(f"batch_interval must be > 0 s, got {batch_interval!r}")
        self._batch_interval = float(batch_interval)

        metadata = dict(metadata or {})
        clash = sorted(set(metadata) & set(RESERVED_META))
        if clash:
            raise ValueError(f"metadata keys {clash} are reserved by the recorder")
        meta = {
            "format": FORMAT,
            "agent_id": str(self.agent_id),
            "swarm": self.swarm,
            "T": repr(float(T)),
            "axes": str(axes),
            "software_version": __version__,
            "created_utc": datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z"),
        }
        if config_text is not None:
            meta["config"] = str(config_text)
        for key, val in metadata.items():
            meta[str(key)] = val if isinstance(val, str) else _ENCODER.encode(_sanitize(val, str(key)))
        self.meta = meta

        try:
            self._open(meta)
        except OSError as exc:
            self._fail(exc, "cannot create the flight record")
            return
        if threaded:
            self._queue = deque()
            self._thread = threading.Thread(target=self._run, name=f"record-agent{self.agent_id}", daemon=True)
            self._thread.start()

    # ----------------------------------------------------------------- public API
    @property
    def ok(self) -> bool:
        """True while messages reach the file (no disk error so far)."""
        return not self._failed

    def tick(self, **fields: Any) -> None:
        """Record one control tick (``k`` and ``t`` required; see docs/record.md for the fields).
        numpy arrays/scalars are accepted, NaN/inf become null. TypeError if a value is not
        JSON-able (a programming error); disk trouble never raises."""
        if "k" not in fields or "t" not in fields:
            raise TypeError("tick() needs k and t")
        self._put(TICK_TOPIC, fields, fields["t"])

    def event(self, kind: str, detail: str, t: float) -> None:
        """Record a mode transition, failsafe or error."""
        self._put(EVENT_TOPIC, {"t": t, "kind": str(kind), "detail": str(detail)}, t)

    def health(self, health: Mapping[str, Any], t: float) -> None:
        """Record the daemon's health (any JSON-able mapping); ``t`` is stored as its "t"."""
        msg = dict(health)
        msg["t"] = t
        self._put(HEALTH_TOPIC, msg, t)

    def flush(self, timeout: float = 5.0) -> bool:
        """Wait until everything recorded so far is in the file (not fsync'ed); True if so.
        Not needed for durability (each message is written at once): for tools and tests."""
        if self._failed or self._closed:
            return False
        if self._queue is None:
            return self._safe(self._sync_flush)
        done = threading.Event()
        self._queue.append(done)
        self._wake.set()
        return done.wait(timeout) and not self._failed

    def close(self, timeout: float = 5.0) -> None:
        """Write the MCAP footer and summary and close the file. Idempotent; never raises
        OSError (a disk error is logged)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        if self._thread is not None:
            self._queue.append(_STOP)
            self._wake.set()
            self._thread.join(timeout)
            if self._thread.is_alive():
                self._fail(TimeoutError(f"writer thread still busy after {timeout:g} s"), "cannot close")
                return
        if not self._failed and self._writer is not None:
            self._safe(self._finish)
        if self._file is not None:
            try:
                self._file.close()
            except OSError as exc:
                self._fail(exc, "cannot close")
        if self.dropped:
            log.warning("flight record %s: %d messages were not recorded", self.path, self.dropped)

    def __enter__(self) -> FlightRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ----------------------------------------------------------------- internals
    def _open(self, meta: dict) -> None:
        from mcap.writer import CompressionType, IndexType, Writer

        raw = io.FileIO(self.path, "xb")
        self._file = _RecordFile(raw, buffer_size=64 * 1024)
        # every index (Foxglove's indexed reader finds messages through the message indexes)
        self._writer = Writer(self._file, compression=CompressionType.NONE, chunk_size=1 << 30,
                              index_types=IndexType.ALL)
        w = self._writer
        w.start(profile="", library=f"companion {__version__}")
        w.add_metadata(METADATA_NAME, meta)
        self._channel = {}
        for topic, (name, schema) in CHANNELS.items():
            sid = w.register_schema(name, "jsonschema", json.dumps(schema).encode())
            self._channel[topic] = w.register_channel(topic, "json", sid)
        self._file.flush()

    def _put(self, topic: str, msg: Mapping, t: Any) -> None:
        data = encode(msg)  # TypeError here is the caller's bug and is raised
        if self._failed or self._closed:
            self.dropped += 1
            return
        seq = self._seq[topic]
        self._seq[topic] = seq + 1
        item = (topic, _ns(t), seq, data)
        if self._queue is None:
            self._safe(self._write_batch, [item])
            return
        if len(self._queue) >= self._max_pending:
            self.dropped += 1
            return
        self._queue.append(item)
        if topic != TICK_TOPIC:  # an event (a transition, a failsafe) or health: into the file now
            self._wake.set()

    def _run(self) -> None:
        q, wake = self._queue, self._wake
        stop = False
        while not stop:
            wake.wait(self._batch_interval)
            wake.clear()  # before taking the batch: a message queued from here on sets it again
            batch, waiters = [], []
            while q:
                item = q.popleft()
                if item is _STOP:
                    stop = True
                elif isinstance(item, threading.Event):
                    waiters.append(item)
                else:
                    batch.append(item)
            if batch:
                if self._failed:
                    self.dropped += len(batch)
                else:
                    self._safe(self._write_batch, batch)
            if waiters and not self._failed:
                self._safe(self._file.flush)
            for ev in waiters:
                ev.set()

    def _write_batch(self, batch: list) -> None:
        """One chunk per batch, handed to the OS at once; fsync now and then."""
        w = self._writer
        for topic, ns, seq, data in batch:
            w.add_message(self._channel[topic], log_time=ns, data=data, publish_time=ns, sequence=seq)
        w.flush()
        self.written += len(batch)
        if self._fsync_interval is not None:
            now = time.monotonic()
            if now - self._last_fsync >= self._fsync_interval:
                self._last_fsync = now
                os.fsync(self._file.fileno())

    def _sync_flush(self) -> None:
        self._file.flush()

    def _finish(self) -> None:
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())

    def _safe(self, fn, *args) -> bool:
        if self._failed:
            return False
        try:
            fn(*args)
            return True
        except OSError as exc:
            self._fail(exc, "disk error")
        except Exception as exc:  # an mcap bug must not reach the control loop either
            self._fail(exc, "internal error", exc_info=True)
        if args and isinstance(args[0], list):
            self.dropped += len(args[0])
        return False

    def _fail(self, exc: BaseException, what: str, exc_info: bool = False) -> None:
        with self._lock:
            first = not self._failed
            self._failed = True
            if self.error is None:
                self.error = exc
        if first:
            log.error("flight record %s: %s (%s); recording stopped, the flight goes on", self.path, what, exc,
                      exc_info=exc if exc_info else None)


# --------------------------------------------------------------------------- reader

class RecordError(ValueError):
    """The file is not a flight record (not MCAP at all)."""


@dataclass
class Record:
    """A flight record read back. ``ticks``/``events``/``health`` are the decoded JSON
    messages in file order; ``truncated`` is True when the file ends before the MCAP
    footer (the writer was killed), ``stop_reason`` says where reading stopped."""

    path: Path
    meta: dict = field(default_factory=dict)
    ticks: list[dict] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)
    health: list[dict] = field(default_factory=list)
    channels: dict[str, dict] = field(default_factory=dict)
    library: str = ""
    truncated: bool = False
    stop_reason: str | None = None
    undecodable: int = 0

    @property
    def agent_id(self) -> int | None:
        return self.meta.get("agent_id")

    @property
    def axes(self) -> int | None:
        return self.meta.get("axes")

    @property
    def T(self) -> float | None:
        return self.meta.get("T")

    @property
    def t(self) -> np.ndarray:
        """Swarm-clock time of each tick, s."""
        return self.array("t")

    @property
    def k(self) -> np.ndarray:
        """Sample index of each tick (int64; ticks without k are dropped by ``array``)."""
        return np.array([tk["k"] for tk in self.ticks], dtype=np.int64)

    def array(self, key: str, source: str = "ticks") -> np.ndarray:
        """A float array of a dotted field over the messages of ``source`` ("ticks", "events",
        "health"): ``array("t")`` has shape (n,), ``array("own.p")`` (n, 3). A missing field or
        null is NaN; lists of unequal length are padded with NaN. ``array("u.0")`` picks item 0."""
        msgs = getattr(self, source)
        parts = key.split(".")
        vals = []
        for m in msgs:
            v: Any = m
            for part in parts:
                if isinstance(v, Mapping):
                    v = v.get(part)
                elif isinstance(v, list) and part.lstrip("-").isdigit() and -len(v) <= int(part) < len(v):
                    v = v[int(part)]
                else:
                    v = None
                if v is None:
                    break
            vals.append(v)
        width = max((len(v) for v in vals if isinstance(v, list)), default=None)
        if width is None:
            out = np.full(len(vals), np.nan)
            for i, v in enumerate(vals):
                if v is not None:
                    out[i] = _as_float(v, key)
            return out
        out = np.full((len(vals), width), np.nan)
        for i, v in enumerate(vals):
            if isinstance(v, list):
                for j, x in enumerate(v):
                    if x is not None:
                        out[i, j] = _as_float(x, key)
            elif v is not None:
                raise TypeError(f"{key}: mixes lists and scalars")
        return out


def _as_float(x: Any, key: str) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise TypeError(f"{key}: {type(x).__name__} is not a number")
    return float(x)


class _ExactStream:
    """Byte reader whose short reads raise mcap's EndOfFile, so a record cut in the
    middle is never parsed from partial bytes."""

    def __init__(self, data: bytes) -> None:
        self._buf = io.BytesIO(data)

    def read(self, n: int = -1) -> bytes:
        from mcap.exceptions import EndOfFile

        data = self._buf.read(n)
        if n is not None and n >= 0 and len(data) < n:
            raise EndOfFile()
        return data


_META_TYPES = {"agent_id": int, "T": float, "axes": int}


def _decode_meta(raw: Mapping[str, str]) -> dict:
    out: dict[str, Any] = dict(raw)
    for key, typ in _META_TYPES.items():
        if key in out:
            try:
                out[key] = typ(out[key])
            except (TypeError, ValueError):
                pass
    return out


def read_record(path: str | os.PathLike) -> Record:
    """Read a flight record, complete or cut short (a writer killed with SIGKILL, a full
    disk): every complete message before the cut is returned. OSError if the file cannot
    be read, RecordError if it is not an MCAP file."""
    from mcap.records import Channel, Footer, Header, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    path = Path(path)
    data = path.read_bytes()
    rec = Record(path=path)
    if len(data) < len(_MCAP_MAGIC):
        if _MCAP_MAGIC.startswith(data):
            rec.truncated, rec.stop_reason = True, f"file ends after {len(data)} bytes, in the MCAP magic"
            return rec
        raise RecordError(f"{path}: not an MCAP file")
    if not data.startswith(_MCAP_MAGIC):
        raise RecordError(f"{path}: not an MCAP file (bad magic)")

    sinks = {TICK_TOPIC: rec.ticks, EVENT_TOPIC: rec.events, HEALTH_TOPIC: rec.health}
    schemas: dict[int, Schema] = {}
    channels: dict[int, tuple[Channel, list | None]] = {}
    reader = StreamReader(_ExactStream(data), validate_crcs=True, record_size_limit=len(data))
    footer = False
    try:
        for r in reader.records:
            if isinstance(r, Message):
                ch = channels.get(r.channel_id)
                if ch is None or ch[1] is None or ch[0].message_encoding != "json":
                    continue
                try:
                    ch[1].append(json.loads(r.data))
                except ValueError:
                    rec.undecodable += 1
            elif isinstance(r, Channel):
                if r.id not in channels:
                    channels[r.id] = (r, sinks.get(r.topic))
                    sc = schemas.get(r.schema_id)
                    rec.channels[r.topic] = {"message_encoding": r.message_encoding,
                                             "schema": sc.name if sc else None,
                                             "schema_encoding": sc.encoding if sc else None}
            elif isinstance(r, Schema):
                schemas.setdefault(r.id, r)
            elif isinstance(r, Metadata):
                if r.name == METADATA_NAME:
                    rec.meta = _decode_meta(r.metadata)
            elif isinstance(r, Header):
                rec.library = r.library
            elif isinstance(r, Footer):
                footer = True
    except Exception as exc:  # EndOfFile, CRC mismatch, struct errors: the cut
        rec.truncated = True
        rec.stop_reason = f"{type(exc).__name__} {exc}".strip()
    else:
        if not footer:
            rec.truncated, rec.stop_reason = True, "no footer"
    return rec



def open_flight_record(cfg, agent_id: int, config_text: str | None = None, now: float | None = None
                       ) -> FlightRecorder:
    """The daemon's record for this flight under ``logging.record_dir``, after deleting this swarm's oldest
    records beyond the configured caps (records that cannot fill the disk: docs/record.md). A record_dir that
    cannot be created is logged as an error: the recorder then fails on its own, and the daemon flies."""
    record_dir = Path(cfg.logging.record_dir)
    try:
        record_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # fly without a record rather than not at all; say so loudly
        log.error("cannot create record_dir %s: %s", record_dir, exc)
    path = record_path(record_dir, cfg.swarm, agent_id, time.time() if now is None else now)
    lc = cfg.logging
    prune_records(record_dir, cfg.swarm, keep=[path], max_total_mb=lc.record_max_total_mb,
                  max_age_days=lc.record_max_age_days, min_free_mb=lc.record_min_free_mb,
                  keep_active=lc.record_keep_active)
    return FlightRecorder(path, agent_id=agent_id, swarm=cfg.swarm, T=cfg.T, axes=cfg.axes, metadata={},
                          config_text=config_text)
