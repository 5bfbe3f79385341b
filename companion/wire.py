"""Versioned, compact, little-endian binary wire format for companion messages.

Every message starts with an 18-byte common header followed by a per-kind body.
The layout is documented field by field in ``docs/wire_format.md``; the
``struct.Struct`` objects below are the single source of truth and the docs and
tests are checked against them.

Decoding is strict: anything that is not a well-formed, plausible message of a
known version and kind raises :class:`WireError` (a ``ValueError``) whose
``reason`` attribute is a short stable code suitable for drop counters:

=============  ===============================================================
reason         meaning
=============  ===============================================================
``short``      fewer bytes than the kind requires (truncated datagram)
``size``       more bytes than the kind requires (trailing bytes)
``magic``      the first two bytes are not ``b"CP"``
``version``    unknown wire version
``kind``       unknown message kind, or not the kind the caller expected
``nonfinite``  NaN or +-inf in a float field that must be finite
``range``      a value outside its plausible range, or an unknown enum value
``id_mismatch`` sender id differs from the id of the key it arrived on
``quaternion`` MOCAP quaternion is not unit length within 1e-3
``utf8``       CMD payload is not valid UTF-8
``future``     a time stamp is too far ahead of the receiver's clock
``type``       (``safe_decode`` only) the input was not bytes-like
``internal``   (``safe_decode`` only) an unexpected error; this is a bug
=============  ===============================================================

``encode()`` runs the same validation (minus the receiver-side ``now`` and
``expected_id`` checks), so a node never sends what its peers would drop.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from enum import IntEnum, IntFlag
from typing import Any, ClassVar, Final, TypeAlias

__all__ = [
    "ANY",
    "CMD_BODY",
    "CMD_PAYLOAD_MAX",
    "Cmd",
    "Command",
    "DropCounter",
    "EDGE_ENTRY",
    "EdgeStats",
    "FlightMode",
    "Frame",
    "HEADER",
    "HEALTH_BODY",
    "Health",
    "HealthFlag",
    "Kind",
    "MAGIC",
    "MOCAP_BODY",
    "Message",
    "Mocap",
    "REASONS",
    "STATE_BODY",
    "SeqCounter",
    "State",
    "TIMESYNC_BODY",
    "TimeSyncRequest",
    "TimeSyncResponse",
    "VERSION",
    "WireError",
    "decode",
    "format_assignment",
    "format_start_payload",
    "safe_decode_detail",
    "parse_start_payload",
    "parse_assignment",
    "safe_decode",
    "seq_newer",
]

_log = logging.getLogger(__name__)

# --------------------------------------------------------------------------
# Constants and layouts
# --------------------------------------------------------------------------

MAGIC: Final = b"CP"
VERSION: Final = 1

#: magic, version, kind, sender id, seq, send time
HEADER: Final = struct.Struct("<2sBBHId")  # 18 bytes
#: k, meas time, dim, position[3], velocity[3], mode, flags
STATE_BODY: Final = struct.Struct("<qdB3d3dBH")  # 68 bytes
#: frame, meas time, position[3], quaternion[4] (w, x, y, z)
MOCAP_BODY: Final = struct.Struct("<Bd3d4d")  # 65 bytes
#: command, target id, epoch, arg, payload length (payload bytes follow)
CMD_BODY: Final = struct.Struct("<BHddH")  # 21 bytes
#: mode, flags, missed deadlines, jitter p99, loop rate, clock offset, count
HEALTH_BODY: Final = struct.Struct("<BHIfffB")  # 20 bytes
#: neighbour id, mean, p95, max delay, tau samples, loss fraction, active
EDGE_ENTRY: Final = struct.Struct("<HfffBfB")  # 20 bytes
#: peer id, t0, t1, t2
TIMESYNC_BODY: Final = struct.Struct("<Hddd")  # 26 bytes

CMD_PAYLOAD_MAX: Final = 1024
HEALTH_MAX_EDGES: Final = 255

POSITION_LIMIT_M: Final = 1.0e4
VELOCITY_LIMIT_MPS: Final = 100.0
#: Upper bound for any absolute time stamp (about year 2286). Times must be > 0.
TIME_LIMIT_S: Final = 1.0e10
QUATERNION_TOLERANCE: Final = 1.0e-3
#: Bound for CMD ``arg`` (e.g. a takeoff height in metres).
CMD_ARG_LIMIT: Final = 1.0e4
#: Bound for delay / jitter statistics in milliseconds.
DELAY_LIMIT_MS: Final = 1.0e6
LOOP_RATE_LIMIT_HZ: Final = 1.0e4
DEFAULT_FUTURE_TOLERANCE_S: Final = 0.5

_U16_MAX: Final = 0xFFFF
_U32_MAX: Final = 0xFFFF_FFFF
_I64_MAX: Final = 0x7FFF_FFFF_FFFF_FFFF
_F32: Final = struct.Struct("<f")
_F32_MAX: Final = 3.4028234663852886e38

REASONS: Final = frozenset(
    {
        "short",
        "size",
        "magic",
        "version",
        "kind",
        "nonfinite",
        "range",
        "id_mismatch",
        "quaternion",
        "utf8",
        "future",
        "type",
        "internal",
    }
)


class Kind(IntEnum):
    """Message kind (header byte 3). 0 is reserved and never valid."""

    STATE = 1
    MOCAP = 2
    CMD = 3
    HEALTH = 4
    TIMESYNC_REQUEST = 5
    TIMESYNC_RESPONSE = 6


class FlightMode(IntEnum):
    """Flight mode as carried on the wire (STATE and HEALTH ``mode``).

    One value per flight phase, so that the ground tells a hover from a failsafe
    hold and a failsafe landing from a stand-down. 9..11 were added within
    version 1 (one byte, existing values unchanged); before them HOVER was sent
    as HOLD and the three failsafe phases as FAILSAFE.
    """

    UNKNOWN = 0
    IDLE = 1  # on the ground, disarmed
    TAKING_OFF = 2
    HOLD = 3  # failsafe hold: the autopilot holds in place
    FORMATION = 4  # formation controller active
    LANDING = 5  # commanded landing
    LANDED = 6
    FAILSAFE = 7  # a failsafe without a value of its own (no phase sends it now)
    KILLED = 8
    HOVER = 9  # streaming a position hold: after takeoff, before the formation starts
    FAILSAFE_LAND = 10  # landing because of a failsafe
    STANDDOWN = 11  # a pilot or PX4 took over: the daemon commands nothing


class HealthFlag(IntFlag):
    """Health bit field (STATE and HEALTH ``flags``). Bits 9..15 are reserved
    in version 1 and must be zero (bit 8, GROUND_LOST, was added within
    version 1; see docs/wire_format.md, *Versioning*)."""

    NONE = 0
    MOCAP_STALE = 1 << 0
    NEIGHBOUR_LOST = 1 << 1
    DEADLINE_MISSED = 1 << 2
    CLOCK_UNSYNCED = 1 << 3
    PX4_LINK_LOST = 1 << 4
    BATTERY_LOW = 1 << 5
    GEOFENCE_BREACH = 1 << 6
    ESTIMATOR_DEGRADED = 1 << 7
    GROUND_LOST = 1 << 8  # the ground heartbeat, heard before, is silent past safety.ground_timeout


_HEALTH_FLAGS_KNOWN: Final = 0x01FF


class Frame(IntEnum):
    """World frame of a MOCAP sample."""

    ENU = 0  # x east, y north, z up
    NED = 1  # x north, y east, z down
    OPTITRACK_YUP = 2  # Motive default: right-handed, y up


class Command(IntEnum):
    """CMD command code. 0 is reserved and never valid."""

    TAKEOFF = 1
    START = 2
    LAND = 3
    KILL = 4
    SET_FORMATION = 5
    HOLD = 6
    STATUS_REQUEST = 7


# --------------------------------------------------------------------------
# Errors and drop accounting
# --------------------------------------------------------------------------


class WireError(ValueError):
    """A message failed to decode or validate.

    ``reason`` is one of :data:`REASONS`; the message text names the field.
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason


class DropCounter:
    """Thread-safe count of dropped messages per reason."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}

    def record(self, reason: str, n: int = 1) -> None:
        with self._lock:
            self._counts[reason] = self._counts.get(reason, 0) + n

    def get(self, reason: str) -> int:
        with self._lock:
            return self._counts.get(reason, 0)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def as_dict(self) -> dict[str, int]:
        """A snapshot copy of the counts, keyed by reason."""
        with self._lock:
            return dict(self._counts)

    def reset(self) -> dict[str, int]:
        """Clear the counts, returning the snapshot taken just before."""
        with self._lock:
            snapshot, self._counts = self._counts, {}
            return snapshot

    def __repr__(self) -> str:
        return f"DropCounter({self.as_dict()!r})"


# --------------------------------------------------------------------------
# Sequence numbers
# --------------------------------------------------------------------------


class SeqCounter:
    """Per-kind u32 sequence counters for one sender (wraps at 2**32)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._next: dict[Kind, int] = {}

    def next(self, kind: Kind) -> int:
        with self._lock:
            value = self._next.get(kind, 0)
            self._next[kind] = (value + 1) & _U32_MAX
            return value


def seq_newer(a: int, b: int) -> bool:
    """True when u32 sequence number ``a`` is newer than ``b`` (RFC 1982
    serial arithmetic, so the comparison survives wrap-around)."""
    d = (a - b) & _U32_MAX
    return 0 < d < 0x8000_0000


# --------------------------------------------------------------------------
# Validation helpers
# --------------------------------------------------------------------------


def _f32(x: Any) -> Any:
    """Round a float to the nearest float32 so that messages compare equal
    after a round trip. Values float32 cannot hold are left alone (validation
    rejects them)."""
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return x
    try:
        return _F32.unpack(_F32.pack(x))[0]
    except (OverflowError, struct.error):
        return x


def _vec(v: Any, n: int) -> Any:
    try:
        t = tuple(float(c) for c in v)
    except (TypeError, ValueError):
        return v
    return t if len(t) == n else v


def _as_enum(enum: type[IntEnum], v: Any) -> Any:
    try:
        return enum(v)
    except (ValueError, TypeError):
        return v


def _finite(name: str, x: Any) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise WireError("range", f"{name} must be a number, got {type(x).__name__}")
    if not math.isfinite(x):
        raise WireError("nonfinite", f"{name} is {x!r}")
    return float(x)


def _bounded(name: str, x: Any, lo: float, hi: float) -> float:
    v = _finite(name, x)
    if not lo <= v <= hi:
        raise WireError("range", f"{name}={v!r} outside [{lo:g}, {hi:g}]")
    return v


def _time(name: str, x: Any) -> float:
    v = _finite(name, x)
    if not 0.0 < v <= TIME_LIMIT_S:
        raise WireError("range", f"{name}={v!r} must be in (0, {TIME_LIMIT_S:g}] s")
    return v


def _int(name: str, x: Any, lo: int, hi: int) -> int:
    if isinstance(x, bool) or not isinstance(x, int):
        raise WireError("range", f"{name} must be an int, got {type(x).__name__}")
    if not lo <= x <= hi:
        raise WireError("range", f"{name}={x} outside [{lo}, {hi}]")
    return x


def _enum(name: str, enum: type[IntEnum], x: Any) -> None:
    if isinstance(x, bool) or not isinstance(x, int) or x not in enum._value2member_map_:
        raise WireError("range", f"{name}={x!r} is not a known {enum.__name__}")


#: START's optional payload: fields joined by ``;``, each at most once, in this order:
#: ``assign=s_1,s_2,...,s_N`` each agent's formation slot (1-based, agent i takes slot s_i; a permutation of
#: 1..N; absent: agent i takes slot i), and ``from=x_1,y_1[,z_1]/.../x_N,y_N[,z_N]`` where each agent hovers
#: (ENU m, agent i's at place i; with ``formation.entry`` > 0 the formation starts there). Empty: neither.
ASSIGN_PREFIX: Final = "assign="
FROM_PREFIX: Final = "from="


def parse_start_payload(text: str) -> tuple[tuple[int, ...] | None, tuple[tuple[float, ...], ...] | None]:
    """A START payload -> (slots, hover positions), each None when absent; WireError('range') otherwise.
    Whether N is the swarm's size is the receiver's check."""
    if text == "":
        return None, None
    fields = text.split(";")
    if len(fields) > 2 or (len(fields) == 2 and not (fields[0].startswith(ASSIGN_PREFIX)
                                                     and fields[1].startswith(FROM_PREFIX))):
        raise WireError("range", f"CMD.payload of START must be [{ASSIGN_PREFIX}s1,...,sN][;][{FROM_PREFIX}x,y/...],"
                                 f" got {text[:40]!r}")
    slots = positions = None
    for f in fields:
        if f.startswith(FROM_PREFIX):
            positions = _parse_positions(f[len(FROM_PREFIX):], text)
        else:
            slots = parse_assignment(f)
    if slots is not None and positions is not None and len(slots) != len(positions):
        raise WireError("range", f"CMD.payload {text[:40]!r}: {len(slots)} slots but {len(positions)} positions")
    return slots, positions


def _parse_positions(body: str, text: str) -> tuple[tuple[float, ...], ...]:
    out = []
    for item in body.split("/"):
        parts = item.split(",")
        try:
            vals = tuple(float(p) for p in parts)
        except ValueError:
            vals = ()
        if len(vals) not in (2, 3) or not all(math.isfinite(v) and abs(v) <= POSITION_LIMIT_M for v in vals) \
                or any(p.strip() != p or p.lower() in ("nan", "inf", "-inf") for p in parts):
            raise WireError("range", f"CMD.payload {text[:40]!r}: each hover position must be 2 or 3 finite "
                                     f"numbers within {POSITION_LIMIT_M:g} m")
        out.append(vals)
    if len({len(v) for v in out}) != 1:
        raise WireError("range", f"CMD.payload {text[:40]!r}: the hover positions must all have the same axes")
    return tuple(out)


def format_start_payload(slots=None, positions=None) -> str:
    """The START payload for 1-based ``slots`` and/or hover ``positions`` (agent i's at [i - 1], cm); validated."""
    fields = []
    if slots is not None:
        fields.append(ASSIGN_PREFIX + ",".join(str(int(s)) for s in slots))
    if positions is not None:
        fields.append(FROM_PREFIX + "/".join(",".join(f"{float(c):.2f}" for c in p) for p in positions))
    text = ";".join(fields)
    parse_start_payload(text)
    return text


def parse_assignment(text: str) -> tuple[int, ...] | None:
    """An ``assign=`` field -> the slot of each agent (1-based, agent i's at index i - 1), None when empty.

    Raises WireError('range') unless it is exactly ``assign=`` and a comma-separated
    permutation of 1..N (no spaces); whether N is the swarm's size is the receiver's check."""
    if text == "":
        return None
    if not text.startswith(ASSIGN_PREFIX):
        raise WireError("range", f"CMD.payload of START must be empty or {ASSIGN_PREFIX}s1,...,sN, got {text[:40]!r}")
    parts = text[len(ASSIGN_PREFIX):].split(",")
    if not all(p.isascii() and p.isdigit() and len(p) <= 5 for p in parts):
        raise WireError("range", f"CMD.payload {text[:40]!r}: the slots must be comma-separated whole numbers")
    slots = tuple(int(p) for p in parts)
    if sorted(slots) != list(range(1, len(slots) + 1)):
        raise WireError("range", f"CMD.payload {text[:40]!r}: the slots are not a permutation of 1..{len(slots)}")
    return slots


def format_assignment(slots) -> str:
    """The START payload for 1-based ``slots`` (agent i takes slots[i - 1]); validated."""
    text = ASSIGN_PREFIX + ",".join(str(int(s)) for s in slots)
    parse_assignment(text)
    return text


def _flags(name: str, x: Any) -> None:
    v = _int(name, x, 0, _U16_MAX)
    if v & ~_HEALTH_FLAGS_KNOWN:
        raise WireError("range", f"{name}=0x{v:04x} sets reserved bits 0x{v & ~_HEALTH_FLAGS_KNOWN:04x}")


def _not_future(name: str, t: float, now: float | None, tolerance: float) -> None:
    if now is not None and t > now + tolerance:
        raise WireError("future", f"{name}={t!r} is {t - now:.3f} s ahead of now (tolerance {tolerance:g} s)")


# --------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class _Base:
    """Common header fields. ``send_time`` is seconds on the swarm clock
    (UNIX time of the sender); ``seq`` is a per-sender, per-kind u32 counter."""

    KIND: ClassVar[Kind]

    sender: int
    seq: int
    send_time: float

    def _check_header(self) -> None:
        name = self.KIND.name
        _int(f"{name}.sender", self.sender, 0, _U16_MAX)
        _int(f"{name}.seq", self.seq, 0, _U32_MAX)
        _time(f"{name}.send_time", self.send_time)

    def validate(self, *, now: float | None = None,
                 future_tolerance: float = DEFAULT_FUTURE_TOLERANCE_S) -> None:
        """Raise :class:`WireError` unless every field is valid. With ``now``
        (receiver's swarm-clock time), also reject time stamps more than
        ``future_tolerance`` seconds ahead of it."""
        self._check_header()
        self._check_body()
        if now is not None:
            self._check_future(now, future_tolerance)

    def _check_body(self) -> None:
        raise NotImplementedError

    def _check_future(self, now: float, tolerance: float) -> None:
        _not_future(f"{self.KIND.name}.send_time", self.send_time, now, tolerance)

    def _header(self) -> bytes:
        return HEADER.pack(MAGIC, VERSION, int(self.KIND), self.sender, self.seq, self.send_time)

    def encode(self) -> bytes:
        """Validate and serialise. Raises :class:`WireError` if invalid."""
        self.validate()
        return self._header() + self._body()

    def _body(self) -> bytes:
        raise NotImplementedError


@dataclass(frozen=True, kw_only=True)
class State(_Base):
    """Estimated state of the sender at sample index ``k``.

    ``position`` / ``velocity`` are ENU metres and m/s; with ``dim == 2`` the
    z components must be 0. ``meas_time`` is the swarm-clock time of the
    measurement the state refers to.
    """

    KIND: ClassVar[Kind] = Kind.STATE

    k: int
    meas_time: float
    dim: int
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    mode: FlightMode = FlightMode.UNKNOWN
    flags: HealthFlag = HealthFlag.NONE

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _vec(self.position, 3))
        object.__setattr__(self, "velocity", _vec(self.velocity, 3))
        object.__setattr__(self, "mode", _as_enum(FlightMode, self.mode))
        object.__setattr__(self, "flags", _as_enum(HealthFlag, self.flags))

    def _check_body(self) -> None:
        _int("STATE.k", self.k, 0, _I64_MAX)
        _time("STATE.meas_time", self.meas_time)
        if isinstance(self.dim, bool) or not isinstance(self.dim, int) or self.dim not in (2, 3):
            raise WireError("range", f"STATE.dim={self.dim!r} must be 2 or 3")
        for vec_name, vec, limit in (("position", self.position, POSITION_LIMIT_M),
                                     ("velocity", self.velocity, VELOCITY_LIMIT_MPS)):
            if not isinstance(vec, tuple) or len(vec) != 3:
                raise WireError("range", f"STATE.{vec_name} must have 3 components")
            for i, c in enumerate(vec):
                _bounded(f"STATE.{vec_name}[{i}]", c, -limit, limit)
            if self.dim == 2 and vec[2] != 0.0:
                raise WireError("range", f"STATE.{vec_name}[2]={vec[2]!r} must be 0 when dim=2")
        _enum("STATE.mode", FlightMode, self.mode)
        _flags("STATE.flags", self.flags)

    def _check_future(self, now: float, tolerance: float) -> None:
        super()._check_future(now, tolerance)
        _not_future("STATE.meas_time", self.meas_time, now, tolerance)

    def _body(self) -> bytes:
        return STATE_BODY.pack(self.k, self.meas_time, self.dim, *self.position, *self.velocity,
                               int(self.mode), int(self.flags))


@dataclass(frozen=True, kw_only=True)
class Mocap(_Base):
    """A motion-capture sample of one rigid body. ``sender`` is the id of the
    drone the body belongs to (the id in the zenoh key), even when the ground
    station relays it.

    ``quaternion`` is (w, x, y, z), Hamilton convention, rotating body-frame
    vectors into ``frame``; it must be unit length within 1e-3.
    """

    KIND: ClassVar[Kind] = Kind.MOCAP

    frame: Frame
    meas_time: float
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]

    def __post_init__(self) -> None:
        object.__setattr__(self, "frame", _as_enum(Frame, self.frame))
        object.__setattr__(self, "position", _vec(self.position, 3))
        object.__setattr__(self, "quaternion", _vec(self.quaternion, 4))

    def _check_body(self) -> None:
        _enum("MOCAP.frame", Frame, self.frame)
        _time("MOCAP.meas_time", self.meas_time)
        if not isinstance(self.position, tuple) or len(self.position) != 3:
            raise WireError("range", "MOCAP.position must have 3 components")
        for i, c in enumerate(self.position):
            _bounded(f"MOCAP.position[{i}]", c, -POSITION_LIMIT_M, POSITION_LIMIT_M)
        if not isinstance(self.quaternion, tuple) or len(self.quaternion) != 4:
            raise WireError("range", "MOCAP.quaternion must have 4 components")
        for i, c in zip("wxyz", self.quaternion):
            _finite(f"MOCAP.quaternion.{i}", c)
        norm = math.sqrt(math.fsum(c * c for c in self.quaternion))
        if abs(norm - 1.0) > QUATERNION_TOLERANCE:
            raise WireError("quaternion", f"MOCAP.quaternion norm {norm:.6f} is not 1 within {QUATERNION_TOLERANCE:g}")

    def _check_future(self, now: float, tolerance: float) -> None:
        super()._check_future(now, tolerance)
        _not_future("MOCAP.meas_time", self.meas_time, now, tolerance)

    def _body(self) -> bytes:
        return MOCAP_BODY.pack(int(self.frame), self.meas_time, *self.position, *self.quaternion)


@dataclass(frozen=True, kw_only=True)
class Cmd(_Base):
    """A command from the ground station (or an operator tool).

    ``target`` 0 addresses every drone. ``epoch`` is the common swarm-clock
    start time, required for START and ``None`` (NaN on the wire) otherwise.
    ``arg`` is a command argument (TAKEOFF: height in metres, > 0). ``payload``
    is UTF-8 text of at most 1024 encoded bytes (SET_FORMATION: a formation
    name or a YAML snippet; required non-empty for SET_FORMATION; START: empty or
    ``assign=s_1,...,s_N``, see :func:`parse_assignment`).
    """

    KIND: ClassVar[Kind] = Kind.CMD

    command: Command
    target: int = 0
    epoch: float | None = None
    arg: float = 0.0
    payload: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "command", _as_enum(Command, self.command))
        if isinstance(self.epoch, float) and math.isnan(self.epoch):
            object.__setattr__(self, "epoch", None)

    def addressed_to(self, agent_id: int) -> bool:
        """True when this command is for ``agent_id`` (or for everyone)."""
        return self.target == 0 or self.target == agent_id

    @property
    def assignment(self) -> tuple[int, ...] | None:
        """START: the slot of each agent (1-based, agent i's at index i - 1), None without one."""
        return parse_start_payload(self.payload)[0] if self.command == Command.START else None

    @property
    def hover_positions(self) -> tuple[tuple[float, ...], ...] | None:
        """START: where each agent hovers (agent i's at index i - 1), None without ``from=``."""
        return parse_start_payload(self.payload)[1] if self.command == Command.START else None

    def _payload_bytes(self) -> bytes:
        if not isinstance(self.payload, str):
            raise WireError("utf8", f"CMD.payload must be str, got {type(self.payload).__name__}")
        try:
            return self.payload.encode("utf-8")
        except UnicodeEncodeError as exc:
            raise WireError("utf8", f"CMD.payload is not encodable as UTF-8: {exc.reason}") from None

    def _check_body(self) -> None:
        _enum("CMD.command", Command, self.command)
        _int("CMD.target", self.target, 0, _U16_MAX)
        if self.command == Command.START:
            if self.epoch is None:
                raise WireError("nonfinite", "CMD.epoch is NaN but START requires an epoch")
            _time("CMD.epoch", self.epoch)
        elif self.command == Command.SET_FORMATION and self.epoch is not None:
            _time("CMD.epoch", self.epoch)  # optional: when the blend into the new formation starts
        elif self.epoch is not None:
            raise WireError("range", f"CMD.epoch={self.epoch!r} must be NaN for {Command(self.command).name}")
        _bounded("CMD.arg", self.arg, -CMD_ARG_LIMIT, CMD_ARG_LIMIT)
        if self.command == Command.TAKEOFF and not self.arg > 0.0:
            raise WireError("range", f"CMD.arg={self.arg!r} (takeoff height) must be > 0")
        raw = self._payload_bytes()
        if len(raw) > CMD_PAYLOAD_MAX:
            raise WireError("range", f"CMD.payload is {len(raw)} bytes, max {CMD_PAYLOAD_MAX}")
        if self.command == Command.SET_FORMATION and not raw:
            raise WireError("range", "CMD.payload must name a formation for SET_FORMATION")
        if self.command == Command.START:
            parse_start_payload(self.payload)

    def _body(self) -> bytes:
        raw = self._payload_bytes()
        epoch = math.nan if self.epoch is None else self.epoch
        return CMD_BODY.pack(int(self.command), self.target, epoch, self.arg, len(raw)) + raw


@dataclass(frozen=True, kw_only=True)
class EdgeStats:
    """Link statistics of one neighbour edge as seen by the HEALTH sender.

    Delays are in milliseconds (receive minus send time, both on the swarm
    clock, so small negative values are possible with imperfect sync).
    ``loss`` is a fraction in [0, 1]; ``tau_samples`` is the edge's current
    delay compensation in sample periods.
    """

    neighbour: int
    mean_ms: float
    p95_ms: float
    max_ms: float
    tau_samples: int
    loss: float
    active: bool

    def __post_init__(self) -> None:
        for name in ("mean_ms", "p95_ms", "max_ms", "loss"):
            object.__setattr__(self, name, _f32(getattr(self, name)))
        if type(self.active) is int and self.active in (0, 1):
            object.__setattr__(self, "active", bool(self.active))

    def _check(self, i: int, sender: int) -> None:
        p = f"HEALTH.edges[{i}]"
        _int(f"{p}.neighbour", self.neighbour, 0, _U16_MAX)
        if self.neighbour == sender:
            raise WireError("range", f"{p}.neighbour={self.neighbour} is the sender itself")
        for name in ("mean_ms", "p95_ms", "max_ms"):
            _bounded(f"{p}.{name}", getattr(self, name), -DELAY_LIMIT_MS, DELAY_LIMIT_MS)
        _int(f"{p}.tau_samples", self.tau_samples, 0, 0xFF)
        _bounded(f"{p}.loss", self.loss, 0.0, 1.0)
        if not isinstance(self.active, bool):
            raise WireError("range", f"{p}.active={self.active!r} must be a bool")


@dataclass(frozen=True, kw_only=True)
class Health(_Base):
    """Periodic health report of one drone's daemon.

    ``jitter_p99_ms`` / ``loop_rate_hz`` describe the control tick loop;
    ``clock_offset_s`` is the sender's estimate of (swarm clock - local clock).
    float32 fields are rounded to float32 on construction so a message
    compares equal to its decoded copy.
    """

    KIND: ClassVar[Kind] = Kind.HEALTH

    mode: FlightMode
    flags: HealthFlag = HealthFlag.NONE
    missed_deadlines: int = 0
    jitter_p99_ms: float = 0.0
    loop_rate_hz: float = 0.0
    clock_offset_s: float = 0.0
    edges: tuple[EdgeStats, ...] = field(default=())

    def __post_init__(self) -> None:
        object.__setattr__(self, "mode", _as_enum(FlightMode, self.mode))
        object.__setattr__(self, "flags", _as_enum(HealthFlag, self.flags))
        for name in ("jitter_p99_ms", "loop_rate_hz", "clock_offset_s"):
            object.__setattr__(self, name, _f32(getattr(self, name)))
        if not isinstance(self.edges, tuple) and isinstance(self.edges, Iterable):
            object.__setattr__(self, "edges", tuple(self.edges))

    def _check_body(self) -> None:
        _enum("HEALTH.mode", FlightMode, self.mode)
        _flags("HEALTH.flags", self.flags)
        _int("HEALTH.missed_deadlines", self.missed_deadlines, 0, _U32_MAX)
        _bounded("HEALTH.jitter_p99_ms", self.jitter_p99_ms, 0.0, DELAY_LIMIT_MS)
        _bounded("HEALTH.loop_rate_hz", self.loop_rate_hz, 0.0, LOOP_RATE_LIMIT_HZ)
        # Any finite float32: a wildly wrong clock is exactly what HEALTH must report.
        _bounded("HEALTH.clock_offset_s", self.clock_offset_s, -_F32_MAX, _F32_MAX)
        if not isinstance(self.edges, tuple) or len(self.edges) > HEALTH_MAX_EDGES:
            raise WireError("range", f"HEALTH.edges must be a tuple of at most {HEALTH_MAX_EDGES} entries")
        seen: set[int] = set()
        for i, e in enumerate(self.edges):
            if not isinstance(e, EdgeStats):
                raise WireError("range", f"HEALTH.edges[{i}] must be EdgeStats")
            e._check(i, self.sender)
            if e.neighbour in seen:
                raise WireError("range", f"HEALTH.edges[{i}].neighbour={e.neighbour} is listed twice")
            seen.add(e.neighbour)

    def _body(self) -> bytes:
        parts = [HEALTH_BODY.pack(int(self.mode), int(self.flags), self.missed_deadlines,
                                  self.jitter_p99_ms, self.loop_rate_hz, self.clock_offset_s,
                                  len(self.edges))]
        parts.extend(EDGE_ENTRY.pack(e.neighbour, e.mean_ms, e.p95_ms, e.max_ms, e.tau_samples,
                                     e.loss, int(e.active)) for e in self.edges)
        return b"".join(parts)


@dataclass(frozen=True, kw_only=True)
class TimeSyncRequest(_Base):
    """NTP-style clock offset probe from a client (``sender``).

    ``peer`` is the server the request is for (0 = any time server). ``t0`` is
    the client's send time on its own clock; t1 and t2 are 0 on the wire.
    """

    KIND: ClassVar[Kind] = Kind.TIMESYNC_REQUEST

    peer: int = 0
    t0: float

    def _check_body(self) -> None:
        _int("TIMESYNC_REQUEST.peer", self.peer, 0, _U16_MAX)
        _time("TIMESYNC_REQUEST.t0", self.t0)

    def _check_future(self, now: float, tolerance: float) -> None:
        # Exempt: clocks are not yet known to agree; measuring that is the point.
        return

    def _body(self) -> bytes:
        return TIMESYNC_BODY.pack(self.peer, self.t0, 0.0, 0.0)


@dataclass(frozen=True, kw_only=True)
class TimeSyncResponse(_Base):
    """Server (``sender``) reply to a :class:`TimeSyncRequest`.

    ``peer`` is the client the reply is for; ``t0`` is echoed from the request
    (client clock); ``t1`` / ``t2`` are the server's receive / send times on
    the server clock (``t2 >= t1``).
    """

    KIND: ClassVar[Kind] = Kind.TIMESYNC_RESPONSE

    peer: int
    t0: float
    t1: float
    t2: float

    def offset_and_delay(self, t3: float) -> tuple[float, float]:
        """Given the client's receive time ``t3`` (client clock), return
        ``(offset, round_trip_delay)`` in seconds, where offset = server clock
        - client clock (standard NTP formulas)."""
        offset = ((self.t1 - self.t0) + (self.t2 - t3)) / 2.0
        delay = (t3 - self.t0) - (self.t2 - self.t1)
        return offset, delay

    def _check_body(self) -> None:
        _int("TIMESYNC_RESPONSE.peer", self.peer, 0, _U16_MAX)
        _time("TIMESYNC_RESPONSE.t0", self.t0)
        _time("TIMESYNC_RESPONSE.t1", self.t1)
        _time("TIMESYNC_RESPONSE.t2", self.t2)
        if self.t2 < self.t1:
            raise WireError("range", f"TIMESYNC_RESPONSE.t2={self.t2!r} is before t1={self.t1!r}")

    def _check_future(self, now: float, tolerance: float) -> None:
        # Exempt: see TimeSyncRequest.
        return

    def _body(self) -> bytes:
        return TIMESYNC_BODY.pack(self.peer, self.t0, self.t1, self.t2)


Message: TypeAlias = State | Mocap | Cmd | Health | TimeSyncRequest | TimeSyncResponse

_CLASSES: Final[Mapping[Kind, type[_Base]]] = {
    Kind.STATE: State,
    Kind.MOCAP: Mocap,
    Kind.CMD: Cmd,
    Kind.HEALTH: Health,
    Kind.TIMESYNC_REQUEST: TimeSyncRequest,
    Kind.TIMESYNC_RESPONSE: TimeSyncResponse,
}


# --------------------------------------------------------------------------
# Decoding
# --------------------------------------------------------------------------


class _AnyKind:
    __slots__ = ()

    def __repr__(self) -> str:
        return "ANY"


#: Pass as the first argument of :func:`decode` to accept any kind.
ANY: Final = _AnyKind()

KindSpec: TypeAlias = Kind | int | type[_Base] | _AnyKind | None


def _expected_kind(spec: KindSpec) -> Kind | None:
    if spec is None or isinstance(spec, _AnyKind):
        return None
    if isinstance(spec, type) and issubclass(spec, _Base) and spec is not _Base:
        return spec.KIND
    if isinstance(spec, int) and not isinstance(spec, bool):
        return Kind(spec)  # ValueError for an unknown kind: a programming error
    raise TypeError(f"expected a Kind, a message class or ANY, got {spec!r}")


def _need(data: bytes, size: int, name: str) -> None:
    if len(data) < size:
        raise WireError("short", f"{name} needs {size} bytes, got {len(data)}")
    if len(data) > size:
        raise WireError("size", f"{name} is {size} bytes, got {len(data)} ({len(data) - size} trailing)")


def _decode_state(h: dict[str, Any], data: bytes) -> State:
    _need(data, HEADER.size + STATE_BODY.size, "STATE")
    k, t, dim, px, py, pz, vx, vy, vz, mode, flags = STATE_BODY.unpack_from(data, HEADER.size)
    return State(**h, k=k, meas_time=t, dim=dim, position=(px, py, pz), velocity=(vx, vy, vz),
                 mode=mode, flags=flags)


def _decode_mocap(h: dict[str, Any], data: bytes) -> Mocap:
    _need(data, HEADER.size + MOCAP_BODY.size, "MOCAP")
    frame, t, px, py, pz, qw, qx, qy, qz = MOCAP_BODY.unpack_from(data, HEADER.size)
    return Mocap(**h, frame=frame, meas_time=t, position=(px, py, pz), quaternion=(qw, qx, qy, qz))


def _decode_cmd(h: dict[str, Any], data: bytes) -> Cmd:
    fixed = HEADER.size + CMD_BODY.size
    if len(data) < fixed:
        raise WireError("short", f"CMD needs at least {fixed} bytes, got {len(data)}")
    command, target, epoch, arg, n = CMD_BODY.unpack_from(data, HEADER.size)
    if n > CMD_PAYLOAD_MAX:
        raise WireError("range", f"CMD.payload length {n} exceeds {CMD_PAYLOAD_MAX}")
    _need(data, fixed + n, f"CMD with a {n}-byte payload")
    try:
        payload = data[fixed:].decode("utf-8")
    except UnicodeDecodeError as exc:
        raise WireError("utf8", f"CMD.payload is not valid UTF-8 at byte {exc.start}") from None
    if not math.isnan(epoch):
        _finite("CMD.epoch", epoch)  # +-inf is nonfinite, not "epoch present"
    return Cmd(**h, command=command, target=target, epoch=epoch, arg=arg, payload=payload)


def _decode_health(h: dict[str, Any], data: bytes) -> Health:
    fixed = HEADER.size + HEALTH_BODY.size
    if len(data) < fixed:
        raise WireError("short", f"HEALTH needs at least {fixed} bytes, got {len(data)}")
    mode, flags, missed, jitter, rate, offset, count = HEALTH_BODY.unpack_from(data, HEADER.size)
    _need(data, fixed + count * EDGE_ENTRY.size, f"HEALTH with {count} edges")
    edges = []
    for i in range(count):
        nid, mean, p95, mx, tau, loss, active = EDGE_ENTRY.unpack_from(data, fixed + i * EDGE_ENTRY.size)
        if active not in (0, 1):
            raise WireError("range", f"HEALTH.edges[{i}].active={active} must be 0 or 1")
        edges.append(EdgeStats(neighbour=nid, mean_ms=mean, p95_ms=p95, max_ms=mx, tau_samples=tau,
                               loss=loss, active=bool(active)))
    return Health(**h, mode=mode, flags=flags, missed_deadlines=missed, jitter_p99_ms=jitter,
                  loop_rate_hz=rate, clock_offset_s=offset, edges=tuple(edges))


def _decode_timesync_request(h: dict[str, Any], data: bytes) -> TimeSyncRequest:
    _need(data, HEADER.size + TIMESYNC_BODY.size, "TIMESYNC_REQUEST")
    peer, t0, t1, t2 = TIMESYNC_BODY.unpack_from(data, HEADER.size)
    for name, v in (("t1", t1), ("t2", t2)):
        _finite(f"TIMESYNC_REQUEST.{name}", v)
        if v != 0.0:
            raise WireError("range", f"TIMESYNC_REQUEST.{name}={v!r} must be 0 in a request")
    return TimeSyncRequest(**h, peer=peer, t0=t0)


def _decode_timesync_response(h: dict[str, Any], data: bytes) -> TimeSyncResponse:
    _need(data, HEADER.size + TIMESYNC_BODY.size, "TIMESYNC_RESPONSE")
    peer, t0, t1, t2 = TIMESYNC_BODY.unpack_from(data, HEADER.size)
    return TimeSyncResponse(**h, peer=peer, t0=t0, t1=t1, t2=t2)


_DECODERS: Final = {
    Kind.STATE: _decode_state,
    Kind.MOCAP: _decode_mocap,
    Kind.CMD: _decode_cmd,
    Kind.HEALTH: _decode_health,
    Kind.TIMESYNC_REQUEST: _decode_timesync_request,
    Kind.TIMESYNC_RESPONSE: _decode_timesync_response,
}


def decode(kind_or_any: KindSpec, data: bytes, *, expected_id: int | None = None,
           now: float | None = None,
           future_tolerance: float = DEFAULT_FUTURE_TOLERANCE_S) -> Message:
    """Decode and fully validate one message.

    ``kind_or_any``: the expected :class:`Kind` (or message class), or
    :data:`ANY`/``None`` to accept any kind. ``expected_id``: the sender id
    taken from the zenoh key the sample arrived on. ``now``: the receiver's
    swarm-clock time; when given, time stamps more than ``future_tolerance``
    seconds ahead of it are rejected (TIMESYNC kinds are exempt).

    Raises :class:`WireError` on any problem with ``data``; raises
    ``TypeError``/``ValueError`` only for an invalid ``kind_or_any``.
    """
    want = _expected_kind(kind_or_any)
    if not isinstance(data, bytes):
        # memoryview() accepts only buffers; bytes(int) would allocate zeros.
        data = memoryview(data).tobytes()
    if len(data) < HEADER.size:
        raise WireError("short", f"header needs {HEADER.size} bytes, got {len(data)}")
    magic, version, kind_raw, sender, seq, send_time = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise WireError("magic", f"header.magic={magic!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise WireError("version", f"header.version={version}, this node speaks {VERSION}")
    if kind_raw not in Kind._value2member_map_:
        raise WireError("kind", f"header.kind={kind_raw} is unknown")
    kind = Kind(kind_raw)
    if want is not None and kind != want:
        raise WireError("kind", f"header.kind={kind.name}, expected {want.name}")
    if expected_id is not None and sender != expected_id:
        raise WireError("id_mismatch", f"header.sender={sender} but the key says {expected_id}")
    msg = _DECODERS[kind]({"sender": sender, "seq": seq, "send_time": send_time}, data)
    msg.validate(now=now, future_tolerance=future_tolerance)
    return msg  # type: ignore[return-value]


def safe_decode(kind_or_any: KindSpec, data: bytes, *, expected_id: int | None = None,
                now: float | None = None,
                future_tolerance: float = DEFAULT_FUTURE_TOLERANCE_S,
                drops: DropCounter | None = None) -> tuple[Message | None, str | None]:
    """Like :func:`decode` but never raises for any input: returns
    ``(message, None)`` or ``(None, reason)``. When ``drops`` is given, each
    rejection is recorded there under its reason."""
    msg, reason, _detail = safe_decode_detail(kind_or_any, data, expected_id=expected_id, now=now,
                                              future_tolerance=future_tolerance, drops=drops)
    return msg, reason


def safe_decode_detail(kind_or_any: KindSpec, data: bytes, *, expected_id: int | None = None,
                       now: float | None = None,
                       future_tolerance: float = DEFAULT_FUTURE_TOLERANCE_S,
                       drops: DropCounter | None = None) -> tuple[Message | None, str | None, str | None]:
    """:func:`safe_decode` with the rejection's text too (for a log line): ``(message, None, None)``
    or ``(None, reason, detail)``; one decode, never raises."""
    try:
        msg = decode(kind_or_any, data, expected_id=expected_id, now=now,
                     future_tolerance=future_tolerance)
        return msg, None, None
    except WireError as exc:
        reason, detail = exc.reason, str(exc)
    except struct.error as exc:
        reason, detail = "short", f"short: {exc}"
    except TypeError as exc:
        reason, detail = "type", f"type: {exc}"
    except Exception:  # noqa: BLE001 - the contract is "never raises"
        _log.debug("unexpected error decoding %d bytes", len(data) if hasattr(data, "__len__") else -1,
                   exc_info=True)
        reason = detail = "internal"
    if drops is not None:
        drops.record(reason)
    return None, reason, detail
