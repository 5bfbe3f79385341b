"""Versioned, compact, little-endian binary wire format for companion messages.

Every message starts with an 18-byte common header followed by a per-kind body.
Each layout is declared once, as a field table (:class:`Layout`, a tuple of
:class:`Field`: name, struct format, check, one-line description) next to its
message class, e.g. :data:`STATE_LAYOUT` above :class:`State`. The structs
(:data:`HEADER`, :data:`STATE_BODY`, ...), encoding, decoding, per-field
validation and the layout tables of ``docs/wire_format.md`` all come from those
tables (``python -m companion.wire docs/wire_format.md`` rewrites the tables;
a test fails while they differ). Rules that tie two fields together (a 2-D
STATE has z = 0, a TIMESYNC response has t2 >= t1, ...) are each class's
``_check_rules``.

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

import dataclasses
import logging
import math
import re
import struct
import sys
import threading
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from enum import IntEnum, IntFlag
from typing import Any, ClassVar, Final, TypeAlias

__all__ = [
    "ANY",
    "CMD_BODY",
    "CMD_LAYOUT",
    "CMD_PAYLOAD_MAX",
    "Cmd",
    "Command",
    "DropCounter",
    "EDGE_ENTRY",
    "EDGE_LAYOUT",
    "EdgeStats",
    "Field",
    "FlightMode",
    "Frame",
    "HEADER",
    "HEADER_LAYOUT",
    "HEALTH_BODY",
    "HEALTH_LAYOUT",
    "Health",
    "HealthFlag",
    "Kind",
    "LAYOUTS",
    "Layout",
    "MAGIC",
    "MOCAP_BODY",
    "MOCAP_LAYOUT",
    "Message",
    "Mocap",
    "REASONS",
    "STATE_BODY",
    "STATE_LAYOUT",
    "SeqCounter",
    "State",
    "TIMESYNC_BODY",
    "TIMESYNC_REQUEST_LAYOUT",
    "TIMESYNC_RESPONSE_LAYOUT",
    "Tail",
    "TimeSyncRequest",
    "TimeSyncResponse",
    "VERSION",
    "WireError",
    "decode",
    "doc_tables",
    "format_assignment",
    "format_start_payload",
    "render_docs",
    "safe_decode_detail",
    "parse_start_payload",
    "parse_assignment",
    "safe_decode",
    "seq_newer",
]

_log = logging.getLogger(__name__)

# --------------------------------------------------------------------------
# Constants (the layouts are the field tables below, one per kind)
# --------------------------------------------------------------------------

MAGIC: Final = b"CP"
VERSION: Final = 1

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
        t = tuple(map(float, v))
    except (TypeError, ValueError):
        return v
    return t if len(t) == n else v


def _as_enum(enum: type[IntEnum], v: Any) -> Any:
    if type(v) is enum:  # already one (enum(v) would return v itself)
        return v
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



def _not_future(name: str, t: float, now: float | None, tolerance: float) -> None:
    if now is not None and t > now + tolerance:
        raise WireError("future", f"{name}={t!r} is {t - now:.3f} s ahead of now (tolerance {tolerance:g} s)")


# --------------------------------------------------------------------------
# Field tables
# --------------------------------------------------------------------------
#
# A Layout is one kind's fields in wire order. Each Field names a struct format
# ("d", or "3d" for a vector of three f64) and a Check, the kind of validation:
# UINT, TIME / STAMP, Range, Member (an enum), Flags, Choice, BOOL, UnitNorm,
# Finite, plus three for bytes that are no attribute of the message: FRAMING
# (the header's magic, version and kind), ZERO_IN_REQUEST and Length. A Check validates a
# value (encode, and decode after the message is built), may check and convert
# the raw value at decode (``from_wire``), converts for struct (``to_wire``)
# and on construction (``normalise``), and writes the range column of the docs.

_TYPE_NAMES: Final = {"B": "u8", "H": "u16", "I": "u32", "q": "i64", "f": "f32", "d": "f64", "s": "bytes"}
_INT_MAX: Final = {"B": 0xFF, "H": _U16_MAX, "I": _U32_MAX, "q": _I64_MAX}


def _num(x: float) -> str:
    """A bound as the docs write it: ``1e4``, ``100``, ``0``, ``1e-3``."""
    if x != 0 and math.isfinite(x):
        e = round(math.log10(abs(x)))
        if (e >= 4 or e <= -3) and abs(x) == 10.0 ** e:
            return f"{'-' if x < 0 else ''}1e{e}"
    return f"{x:g}"


class Check:
    """How a field is validated; this base accepts any value and converts nothing."""

    #: False for bytes that are not an attribute of the message class.
    stored: ClassVar[bool] = True

    def validate(self, name: str, value: Any, code: str) -> None:
        """Raise WireError unless ``value`` (a scalar, or one component of a vector) is valid.
        ``code`` is the field's struct character."""

    def validate_vector(self, name: str, value: tuple) -> None:
        """A vector as a whole, after each component passed :meth:`validate`."""

    def from_wire(self, name: str, raw: Any) -> Any:
        """The raw unpacked value, checked and converted at decode before the message is built."""
        return raw

    def to_wire(self, value: Any) -> Any:
        """What struct packs for ``value``."""
        return value

    def normalise(self, value: Any) -> Any:
        """The value the message stores when constructed with ``value``."""
        return value

    def note(self, f: Field) -> str:
        """The range part of the docs table's last column."""
        return ""


class _Framing(Check):
    """The header's magic, version and kind: decode() checks them first, each with its own reason."""

    stored = False


class _UInt(Check):
    """An integer from 0 to the largest value of its struct type (an i64 must not be negative)."""

    def validate(self, name: str, value: Any, code: str) -> None:
        _int(name, value, 0, _INT_MAX[code])

    def note(self, f: Field) -> str:
        return "`>= 0`" if f.code == "q" else ""


class Finite(Check):
    """A finite number. With ``nan_is_none``, NaN on the wire is ``None`` in Python (absent)."""

    def __init__(self, *, nan_is_none: bool = False) -> None:
        self.nan_is_none = nan_is_none

    def validate(self, name: str, value: Any, code: str) -> None:
        if not (self.nan_is_none and value is None):
            _finite(name, value)

    def to_wire(self, value: Any) -> Any:
        return math.nan if self.nan_is_none and value is None else value

    def normalise(self, value: Any) -> Any:
        if self.nan_is_none and isinstance(value, float) and math.isnan(value):
            return None
        return value


class _Time(Check):
    """A time in (0, TIME_LIMIT_S] s. A ``stamp`` must also not be ahead of the receiver's clock
    when decode() is given ``now``."""

    def __init__(self, *, stamp: bool) -> None:
        self.stamp = stamp

    def validate(self, name: str, value: Any, code: str) -> None:
        _time(name, value)


class Range(Check):
    """A finite number in [lo, hi] (each component of a vector)."""

    def __init__(self, lo: float, hi: float, *, note: str | None = None) -> None:
        self.lo, self.hi, self._note = lo, hi, note

    def validate(self, name: str, value: Any, code: str) -> None:
        _bounded(name, value, self.lo, self.hi)

    def note(self, f: Field) -> str:
        if self._note is not None:
            return self._note
        return ("each in " if f.count > 1 else "") + f"`[{_num(self.lo)}, {_num(self.hi)}]`"


class Member(Check):
    """A value of an IntEnum."""

    def __init__(self, enum: type[IntEnum]) -> None:
        self.enum = enum

    def validate(self, name: str, value: Any, code: str) -> None:
        _enum(name, self.enum, value)

    def to_wire(self, value: Any) -> Any:
        return int(value)

    def normalise(self, value: Any) -> Any:
        return _as_enum(self.enum, value)

    def note(self, f: Field) -> str:
        return f"`{self.enum.__name__}`"


class Flags(Check):
    """An IntFlag bit field; bits outside ``known`` are reserved and must be 0."""

    def __init__(self, flags: type[IntFlag], known: int) -> None:
        self.flags, self.known = flags, known

    def validate(self, name: str, value: Any, code: str) -> None:
        v = _int(name, value, 0, _INT_MAX[code])
        if v & ~self.known:
            raise WireError("range", f"{name}=0x{v:04x} sets reserved bits 0x{v & ~self.known:04x}")

    def to_wire(self, value: Any) -> Any:
        return int(value)

    def normalise(self, value: Any) -> Any:
        return _as_enum(self.flags, value)

    def note(self, f: Field) -> str:
        return f"`{self.flags.__name__}` bit field"


class Choice(Check):
    """One of a few integers."""

    def __init__(self, *values: int) -> None:
        self.values = values

    def validate(self, name: str, value: Any, code: str) -> None:
        if isinstance(value, bool) or not isinstance(value, int) or value not in self.values:
            raise WireError("range", f"{name}={value!r} must be {' or '.join(map(str, self.values))}")

    def note(self, f: Field) -> str:
        return " or ".join(f"`{v}`" for v in self.values)


class _Bool(Check):
    """A bool, one byte 0 or 1 on the wire."""

    def validate(self, name: str, value: Any, code: str) -> None:
        if not isinstance(value, bool):
            raise WireError("range", f"{name}={value!r} must be a bool")

    def from_wire(self, name: str, raw: Any) -> Any:
        if raw not in (0, 1):
            raise WireError("range", f"{name}={raw} must be 0 or 1")
        return bool(raw)

    def to_wire(self, value: Any) -> Any:
        return int(value)

    def normalise(self, value: Any) -> Any:
        return bool(value) if type(value) is int and value in (0, 1) else value

    def note(self, f: Field) -> str:
        return "`0` or `1`"


class UnitNorm(Check):
    """A vector of finite components whose Euclidean norm is 1 within ``tolerance`` (reason ``quaternion``)."""

    def __init__(self, tolerance: float) -> None:
        self.tolerance = tolerance

    def validate(self, name: str, value: Any, code: str) -> None:
        _finite(name, value)

    def validate_vector(self, name: str, value: tuple) -> None:
        norm = math.sqrt(math.fsum(c * c for c in value))
        if abs(norm - 1.0) > self.tolerance:
            raise WireError("quaternion", f"{name} norm {norm:.6f} is not 1 within {self.tolerance:g}")

    def note(self, f: Field) -> str:
        return f"`abs(norm - 1) <= {_num(self.tolerance)}`"


class _ZeroInRequest(Check):
    """Bytes a TIMESYNC_REQUEST does not use (it shares the response's layout): exactly 0."""

    stored = False

    def from_wire(self, name: str, raw: Any) -> Any:
        _finite(name, raw)
        if raw != 0.0:
            raise WireError("range", f"{name}={raw!r} must be 0 in a request")
        return raw

    def to_wire(self, value: Any) -> Any:
        return 0.0


class Length(Check):
    """The number of items of the kind's :class:`Tail`: packed and read by the message class."""

    stored = False

    def __init__(self, limit: int, what: str) -> None:
        self.limit, self.what = limit, what

    def from_wire(self, name: str, raw: Any) -> Any:
        if raw > self.limit:
            raise WireError("range", f"{name.rpartition('.')[0]}.{self.what} {raw} exceeds {self.limit}")
        return raw

    def note(self, f: Field) -> str:
        return f"`<= {self.limit}`"


FRAMING: Final = _Framing()
UINT: Final = _UInt()
#: an absolute time; a STAMP is also checked against the receiver's clock (``now``)
TIME: Final = _Time(stamp=False)
STAMP: Final = _Time(stamp=True)
BOOL: Final = _Bool()
ZERO_IN_REQUEST: Final = _ZeroInRequest()


@dataclass(frozen=True)
class Field:
    """One field of a layout: ``fmt`` is its struct format (``"d"``, or ``"3d"`` for a vector of
    three); ``parts`` optionally names a vector's components (``"wxyz"``; default ``[0]``, ``[1]``, ...)."""

    name: str
    fmt: str
    check: Check
    doc: str = ""
    parts: str = ""
    code: str = field(init=False, repr=False)
    count: int = field(init=False, repr=False)
    size: int = field(init=False, repr=False)

    def __post_init__(self) -> None:
        code = self.fmt[-1]
        object.__setattr__(self, "code", code)
        object.__setattr__(self, "count", 1 if code == "s" else int(self.fmt[:-1] or 1))
        object.__setattr__(self, "size", struct.calcsize("<" + self.fmt))

    @property
    def type_name(self) -> str:
        name = _TYPE_NAMES[self.code]
        return f"{name}[{self.count}]" if self.count > 1 else name

    def normalise(self, value: Any) -> Any:
        if self.count > 1:
            value = _vec(value, self.count)
        elif self.code == "f":
            value = _f32(value)
        return self.check.normalise(value)

    def validate(self, name: str, value: Any) -> None:
        if self.count == 1:
            self.check.validate(name, value, self.code)
            return
        if not isinstance(value, tuple) or len(value) != self.count:
            raise WireError("range", f"{name} must have {self.count} components")
        for i, c in enumerate(value):
            self.check.validate(f"{name}.{self.parts[i]}" if self.parts else f"{name}[{i}]", c, self.code)
        self.check.validate_vector(name, value)

    def doc_cell(self) -> str:
        return ", ".join(p for p in (self.doc, self.check.note(self)) if p)


@dataclass(frozen=True)
class Tail:
    """The variable part after a kind's fields: as many items of ``item_size`` bytes as its
    :class:`Length` field says. Only documented here; the message class packs and parses it
    (a UTF-8 string and a list of sub-records share nothing a table would capture)."""

    name: str
    type_name: str
    item_size: int
    max_count: int
    size_text: str  # the docs' Size column, e.g. "n"
    total_text: str  # the docs' Kinds table, e.g. "payload length"
    doc: str


class Layout:
    """One kind's fields in wire order (and its Tail): the struct, pack, unpack, check, docs."""

    def __init__(self, name: str, fields: Iterable[Field], *, tail: Tail | None = None) -> None:
        self.name = name
        self.fields: tuple[Field, ...] = tuple(fields)
        self.tail = tail
        self.struct = struct.Struct("<" + "".join(f.fmt for f in self.fields))
        self.size = self.struct.size
        #: the fields that are attributes of the message class
        self.stored: tuple[Field, ...] = tuple(f for f in self.fields if f.check.stored)
        #: the time stamps decode(now=...) checks
        self.stamps: tuple[str, ...] = tuple(f.name for f in self.fields
                                             if isinstance(f.check, _Time) and f.check.stamp)
        self._pack_plan = tuple((f.name, f.check.stored, f.count > 1, f.check.to_wire) for f in self.fields)

    def __repr__(self) -> str:
        return f"Layout({self.name!r}, {self.struct.format!r})"

    def pack(self, msg: Any, **wire_only: Any) -> bytes:
        """The bytes of ``msg``'s fields; ``wire_only`` gives the fields that are not attributes."""
        values: list[Any] = []
        for name, stored, vector, to_wire in self._pack_plan:
            v = to_wire(getattr(msg, name) if stored else wire_only.get(name))
            if vector:
                values.extend(v)
            else:
                values.append(v)
        return self.struct.pack(*values)

    def unpack(self, data: bytes, offset: int, prefix: str | None = None) -> dict[str, Any]:
        """Every field's value at ``offset`` (a vector as a tuple), past its ``from_wire`` check."""
        prefix = prefix or self.name
        raw = self.struct.unpack_from(data, offset)
        out: dict[str, Any] = {}
        i = 0
        for f in self.fields:
            v = raw[i] if f.count == 1 else raw[i:i + f.count]
            i += f.count
            out[f.name] = f.check.from_wire(f"{prefix}.{f.name}", v)
        return out

    def attributes(self, values: Mapping[str, Any]) -> dict[str, Any]:
        """The stored fields of an :meth:`unpack` result: keyword arguments of the message class."""
        return {f.name: values[f.name] for f in self.stored}

    def normalise(self, msg: Any) -> None:
        for f in self.stored:
            object.__setattr__(msg, f.name, f.normalise(getattr(msg, f.name)))

    def check(self, msg: Any, prefix: str | None = None) -> None:
        prefix = prefix or self.name
        for f in self.stored:
            f.validate(f"{prefix}.{f.name}", getattr(msg, f.name))

    def markdown(self, start: int = 0, *, relative: bool = False) -> str:
        """The docs table: offsets from ``start`` (``+n`` when ``relative``)."""
        rows = [["Offset", "Size", "Type", "Field", "Units / range"]]
        offset = start
        for f in self.fields:
            rows.append([f"+{offset}" if relative else str(offset), str(f.size), f.type_name, f.name, f.doc_cell()])
            offset += f.size
        if self.tail is not None:
            t = self.tail
            rows.append([str(offset), t.size_text, t.type_name, t.name, t.doc])
        return _markdown(rows, right=2)


def _markdown(rows: list[list[str]], right: int) -> str:
    """A markdown table, columns padded but the last; the first ``right`` columns right-aligned."""
    width = [max(len(r[c]) for r in rows) for c in range(len(rows[0]) - 1)]

    def line(cells: list[str]) -> str:
        return "| " + " | ".join([*(c.ljust(w) for c, w in zip(cells, width)), cells[-1]]) + " |"

    rule = "".join("|" + ("-" * (w + 1) + ":" if c < right else "-" * (w + 2)) for c, w in enumerate(width))
    return "\n".join([line(rows[0]), f"{rule}|{'-' * (len(rows[0][-1]) + 2)}|", *map(line, rows[1:])])


# --------------------------------------------------------------------------
# Messages: each kind's field table, then its class
# --------------------------------------------------------------------------

HEADER_LAYOUT: Final = Layout("header", (
    Field("magic", "2s", FRAMING, f'`b"{MAGIC.decode()}"` ({" ".join(f"0x{b:02x}" for b in MAGIC)})'),
    Field("version", "B", FRAMING, f"`{VERSION}`"),
    Field("kind", "B", FRAMING, "see *Kinds*"),
    Field("sender", "H", UINT, "agent id of the sender; must equal the id in the Zenoh key it arrived on "
                               "when the receiver passes `expected_id`"),
    Field("seq", "I", UINT, "per-sender, per-kind counter, starts at 0, wraps at 2^32 (compare with `seq_newer`)"),
    Field("send_time", "d", STAMP, "s, swarm clock, time the frame was encoded"),
))
HEADER: Final = HEADER_LAYOUT.struct  # 18 bytes


@dataclass(frozen=True, kw_only=True)
class _Base:
    """Common header fields. ``send_time`` is seconds on the swarm clock
    (UNIX time of the sender); ``seq`` is a per-sender, per-kind u32 counter."""

    KIND: ClassVar[Kind]
    LAYOUT: ClassVar[Layout]
    #: TIMESYNC kinds skip the future-stamp check: the clocks are not yet known to agree.
    FUTURE_EXEMPT: ClassVar[bool] = False

    sender: int
    seq: int
    send_time: float

    def __post_init__(self) -> None:
        self.LAYOUT.normalise(self)

    def validate(self, *, now: float | None = None,
                 future_tolerance: float = DEFAULT_FUTURE_TOLERANCE_S) -> None:
        """Raise :class:`WireError` unless every field is valid. With ``now``
        (receiver's swarm-clock time), also reject time stamps more than
        ``future_tolerance`` seconds ahead of it."""
        name = self.KIND.name
        HEADER_LAYOUT.check(self, name)
        self.LAYOUT.check(self, name)
        self._check_rules()
        if now is not None and not self.FUTURE_EXEMPT:
            for layout in (HEADER_LAYOUT, self.LAYOUT):
                for stamp in layout.stamps:
                    _not_future(f"{name}.{stamp}", getattr(self, stamp), now, future_tolerance)

    def _check_rules(self) -> None:
        """Rules across fields, after every field passed its own check. None by default."""

    def encode(self) -> bytes:
        """Validate and serialise. Raises :class:`WireError` if invalid."""
        fast = _FAST.get(self.KIND)
        if fast is not None:  # fixed-size kinds: one struct call, checked by decode's fast path
            data = fast.encode(self)
            if data is not None:
                return data
        self.validate()
        return HEADER_LAYOUT.pack(self, magic=MAGIC, version=VERSION, kind=int(self.KIND)) + self._body()

    def _body(self) -> bytes:
        return self.LAYOUT.pack(self)

    @classmethod
    def _decode(cls, header: dict[str, Any], data: bytes) -> _Base:
        _need(data, HEADER.size + cls.LAYOUT.size, cls.KIND.name)
        return cls(**header, **cls.LAYOUT.attributes(cls.LAYOUT.unpack(data, HEADER.size)))


STATE_LAYOUT: Final = Layout("STATE", (
    Field("k", "q", UINT, "sample index"),
    Field("meas_time", "d", STAMP, "s, swarm clock: time of the measurement the state refers to"),
    Field("dim", "B", Choice(2, 3)),
    Field("position", "3d", Range(-POSITION_LIMIT_M, POSITION_LIMIT_M), "m, ENU"),
    Field("velocity", "3d", Range(-VELOCITY_LIMIT_MPS, VELOCITY_LIMIT_MPS), "m/s, ENU"),
    Field("mode", "B", Member(FlightMode)),
    Field("flags", "H", Flags(HealthFlag, _HEALTH_FLAGS_KNOWN)),
))
STATE_BODY: Final = STATE_LAYOUT.struct  # 68 bytes


@dataclass(frozen=True, kw_only=True)
class State(_Base):
    """Estimated state of the sender at sample index ``k``.

    ``position`` / ``velocity`` are ENU metres and m/s; with ``dim == 2`` the
    z components must be 0. ``meas_time`` is the swarm-clock time of the
    measurement the state refers to.
    """

    KIND: ClassVar[Kind] = Kind.STATE
    LAYOUT: ClassVar[Layout] = STATE_LAYOUT

    k: int
    meas_time: float
    dim: int
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    mode: FlightMode = FlightMode.UNKNOWN
    flags: HealthFlag = HealthFlag.NONE

    def _check_rules(self) -> None:
        for vec_name, vec in (("position", self.position), ("velocity", self.velocity)):
            if self.dim == 2 and vec[2] != 0.0:
                raise WireError("range", f"STATE.{vec_name}[2]={vec[2]!r} must be 0 when dim=2")


MOCAP_LAYOUT: Final = Layout("MOCAP", (
    Field("frame", "B", Member(Frame)),
    Field("meas_time", "d", STAMP, "s, swarm clock: capture time"),
    Field("position", "3d", Range(-POSITION_LIMIT_M, POSITION_LIMIT_M), "m, in `frame`"),
    Field("quaternion", "4d", UnitNorm(QUATERNION_TOLERANCE),
          "(w, x, y, z), Hamilton convention, rotates body-frame vectors into `frame`", parts="wxyz"),
))
MOCAP_BODY: Final = MOCAP_LAYOUT.struct  # 65 bytes


@dataclass(frozen=True, kw_only=True)
class Mocap(_Base):
    """A motion-capture sample of one rigid body. ``sender`` is the id of the
    drone the body belongs to (the id in the zenoh key), even when the ground
    station relays it.

    ``quaternion`` is (w, x, y, z), Hamilton convention, rotating body-frame
    vectors into ``frame``; it must be unit length within 1e-3.
    """

    KIND: ClassVar[Kind] = Kind.MOCAP
    LAYOUT: ClassVar[Layout] = MOCAP_LAYOUT

    frame: Frame
    meas_time: float
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]


CMD_LAYOUT: Final = Layout("CMD", (
    Field("command", "B", Member(Command)),
    Field("target", "H", UINT, "agent id, `0` = all agents"),
    Field("epoch", "d", Finite(nan_is_none=True),
          "s, swarm clock: common start time; required (finite, `(0, 1e10]`) for START; optional for "
          "SET_FORMATION (when the blend into the new formation starts; NaN: one second after receipt); "
          "**NaN** for every other command"),
    Field("arg", "d", Range(-CMD_ARG_LIMIT, CMD_ARG_LIMIT),
          "command argument (TAKEOFF: target height in m, `> 0`)"),
    Field("payload_len", "H", Length(CMD_PAYLOAD_MAX, "payload length"), "`n`"),
), tail=Tail(
    "payload", "bytes", 1, CMD_PAYLOAD_MAX, "n", "payload length",
    "UTF-8 text (strict). SET_FORMATION: formation name or YAML snippet, must be non-empty. START: empty "
    "(agent i takes formation slot i), or up to two fields joined by `;` in this order: "
    "`assign=s_1,s_2,...,s_N`, agent i takes slot s_i: decimal, comma-separated, no spaces, a permutation of "
    "1..N; and `from=x_1,y_1[,z_1]/.../x_N,y_N[,z_N]`, where each agent hovers (ENU m, the ground writes 2 "
    "decimals), for `formation.entry`: 2 or 3 finite numbers each within 1e4 m, all with the same axes, as many "
    "as slots; anything else is `range` (the daemon also rejects a START whose N is not the swarm's, with a log "
    "line); 1024 bytes hold `assign=` for up to 281 agents, or both fields for 60 agents in 2-D (46 in 3-D) "
    "with positions beyond 10 m"))
CMD_BODY: Final = CMD_LAYOUT.struct  # 21 bytes, then the payload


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
    LAYOUT: ClassVar[Layout] = CMD_LAYOUT

    command: Command
    target: int = 0
    epoch: float | None = None
    arg: float = 0.0
    payload: str = ""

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

    def _check_rules(self) -> None:
        if self.command == Command.START:
            if self.epoch is None:
                raise WireError("nonfinite", "CMD.epoch is NaN but START requires an epoch")
            _time("CMD.epoch", self.epoch)
        elif self.command == Command.SET_FORMATION and self.epoch is not None:
            _time("CMD.epoch", self.epoch)  # optional: when the blend into the new formation starts
        elif self.epoch is not None:
            raise WireError("range", f"CMD.epoch={self.epoch!r} must be NaN for {Command(self.command).name}")
        if self.command == Command.TAKEOFF and not self.arg > 0.0:
            raise WireError("range", f"CMD.arg={self.arg!r} (takeoff height) must be > 0")
        raw = self._payload_bytes()
        if len(raw) > CMD_PAYLOAD_MAX:
            raise WireError("range", f"CMD.payload is {len(raw)} bytes, max {CMD_PAYLOAD_MAX}")
        if self.command == Command.SET_FORMATION and not raw:
            raise WireError("range", "CMD.payload must name a formation for SET_FORMATION")
        if self.command == Command.START:
            parse_start_payload(self.payload)

    # The payload is the Tail: its length goes in payload_len, its bytes follow the fields.
    def _body(self) -> bytes:
        raw = self._payload_bytes()
        return CMD_LAYOUT.pack(self, payload_len=len(raw)) + raw

    @classmethod
    def _decode(cls, header: dict[str, Any], data: bytes) -> Cmd:
        fixed = HEADER.size + CMD_LAYOUT.size
        if len(data) < fixed:
            raise WireError("short", f"CMD needs at least {fixed} bytes, got {len(data)}")
        body = CMD_LAYOUT.unpack(data, HEADER.size)
        n = body["payload_len"]
        _need(data, fixed + n, f"CMD with a {n}-byte payload")
        try:
            payload = data[fixed:].decode("utf-8")
        except UnicodeDecodeError as exc:
            raise WireError("utf8", f"CMD.payload is not valid UTF-8 at byte {exc.start}") from None
        return cls(**header, **CMD_LAYOUT.attributes(body), payload=payload)


EDGE_LAYOUT: Final = Layout("HEALTH.edges", (
    Field("neighbour", "H", UINT, "neighbour agent id; not the sender, no duplicates"),
    Field("mean_ms", "f", Range(-DELAY_LIMIT_MS, DELAY_LIMIT_MS),
          "ms, mean one-way delay (small negatives possible with imperfect sync)"),
    Field("p95_ms", "f", Range(-DELAY_LIMIT_MS, DELAY_LIMIT_MS), "ms, 95th percentile delay"),
    Field("max_ms", "f", Range(-DELAY_LIMIT_MS, DELAY_LIMIT_MS), "ms, maximum delay"),
    Field("tau_samples", "B", UINT, "current delay compensation, in sample periods"),
    Field("loss", "f", Range(0.0, 1.0), "loss fraction"),
    Field("active", "B", BOOL),
))
EDGE_ENTRY: Final = EDGE_LAYOUT.struct  # 20 bytes


@dataclass(frozen=True, kw_only=True)
class EdgeStats:
    """Link statistics of one neighbour edge as seen by the HEALTH sender.

    Delays are in milliseconds (receive minus send time, both on the swarm
    clock, so small negative values are possible with imperfect sync).
    ``loss`` is a fraction in [0, 1]; ``tau_samples`` is the edge's current
    delay compensation in sample periods.
    """

    LAYOUT: ClassVar[Layout] = EDGE_LAYOUT

    neighbour: int
    mean_ms: float
    p95_ms: float
    max_ms: float
    tau_samples: int
    loss: float
    active: bool

    def __post_init__(self) -> None:
        EDGE_LAYOUT.normalise(self)

    def _check(self, i: int, sender: int) -> None:
        p = f"HEALTH.edges[{i}]"
        EDGE_LAYOUT.check(self, p)
        if self.neighbour == sender:
            raise WireError("range", f"{p}.neighbour={self.neighbour} is the sender itself")


HEALTH_LAYOUT: Final = Layout("HEALTH", (
    Field("mode", "B", Member(FlightMode)),
    Field("flags", "H", Flags(HealthFlag, _HEALTH_FLAGS_KNOWN)),
    Field("missed_deadlines", "I", UINT, "control ticks that missed their deadline (cumulative)"),
    Field("jitter_p99_ms", "f", Range(0.0, DELAY_LIMIT_MS), "ms, tick jitter 99th percentile"),
    Field("loop_rate_hz", "f", Range(0.0, LOOP_RATE_LIMIT_HZ), "Hz, measured control loop rate"),
    # Any finite float32: a wildly wrong clock is exactly what HEALTH must report.
    Field("clock_offset_s", "f", Range(-_F32_MAX, _F32_MAX, note="any finite value"),
          "s, estimate of (swarm clock − local clock)"),
    Field("edge_count", "B", Length(HEALTH_MAX_EDGES, "edge count"), "`c`, number of entries that follow"),
), tail=Tail("edges", "", EDGE_LAYOUT.size, HEALTH_MAX_EDGES, f"{EDGE_LAYOUT.size}·c",
             f"{EDGE_LAYOUT.size} × edge count", "`c` edge entries (below)"))
HEALTH_BODY: Final = HEALTH_LAYOUT.struct  # 20 bytes, then the edges


@dataclass(frozen=True, kw_only=True)
class Health(_Base):
    """Periodic health report of one drone's daemon.

    ``jitter_p99_ms`` / ``loop_rate_hz`` describe the control tick loop;
    ``clock_offset_s`` is the sender's estimate of (swarm clock - local clock).
    float32 fields are rounded to float32 on construction so a message
    compares equal to its decoded copy.
    """

    KIND: ClassVar[Kind] = Kind.HEALTH
    LAYOUT: ClassVar[Layout] = HEALTH_LAYOUT

    mode: FlightMode
    flags: HealthFlag = HealthFlag.NONE
    missed_deadlines: int = 0
    jitter_p99_ms: float = 0.0
    loop_rate_hz: float = 0.0
    clock_offset_s: float = 0.0
    edges: tuple[EdgeStats, ...] = field(default=())

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.edges, tuple) and isinstance(self.edges, Iterable):
            object.__setattr__(self, "edges", tuple(self.edges))

    def _check_rules(self) -> None:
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

    # The edges are the Tail: edge_count entries of EDGE_LAYOUT after the fields.
    def _body(self) -> bytes:
        return HEALTH_LAYOUT.pack(self, edge_count=len(self.edges)) + b"".join(map(EDGE_LAYOUT.pack, self.edges))

    @classmethod
    def _decode(cls, header: dict[str, Any], data: bytes) -> Health:
        fixed = HEADER.size + HEALTH_LAYOUT.size
        if len(data) < fixed:
            raise WireError("short", f"HEALTH needs at least {fixed} bytes, got {len(data)}")
        body = HEALTH_LAYOUT.unpack(data, HEADER.size)
        count = body["edge_count"]
        _need(data, fixed + count * EDGE_LAYOUT.size, f"HEALTH with {count} edges")
        edges = tuple(EdgeStats(**EDGE_LAYOUT.attributes(
            EDGE_LAYOUT.unpack(data, fixed + i * EDGE_LAYOUT.size, f"HEALTH.edges[{i}]"))) for i in range(count))
        return cls(**header, **HEALTH_LAYOUT.attributes(body), edges=edges)


TIMESYNC_RESPONSE_LAYOUT: Final = Layout("TIMESYNC_RESPONSE", (
    Field("peer", "H", UINT, "request: id of the server asked (`0` = any); response: id of the client the "
                             "answer is for"),
    Field("t0", "d", TIME, "s, client clock: client send time (echoed in the response)"),
    Field("t1", "d", TIME, "s, server clock: server receive time; exactly `0` in a request"),
    Field("t2", "d", TIME, "s, server clock: server send time (`>= t1`); exactly `0` in a request"),
))
#: The response's layout, so that a server answers by filling in t1 / t2; a request has no
#: t1 / t2 attributes, they are 0 on the wire.
TIMESYNC_REQUEST_LAYOUT: Final = Layout("TIMESYNC_REQUEST", (
    *TIMESYNC_RESPONSE_LAYOUT.fields[:2],
    *(dataclasses.replace(f, check=ZERO_IN_REQUEST) for f in TIMESYNC_RESPONSE_LAYOUT.fields[2:]),
))
TIMESYNC_BODY: Final = TIMESYNC_RESPONSE_LAYOUT.struct  # 26 bytes
assert TIMESYNC_REQUEST_LAYOUT.struct.format == TIMESYNC_BODY.format


@dataclass(frozen=True, kw_only=True)
class TimeSyncRequest(_Base):
    """NTP-style clock offset probe from a client (``sender``).

    ``peer`` is the server the request is for (0 = any time server). ``t0`` is
    the client's send time on its own clock; t1 and t2 are 0 on the wire.
    """

    KIND: ClassVar[Kind] = Kind.TIMESYNC_REQUEST
    LAYOUT: ClassVar[Layout] = TIMESYNC_REQUEST_LAYOUT
    FUTURE_EXEMPT: ClassVar[bool] = True

    peer: int = 0
    t0: float


@dataclass(frozen=True, kw_only=True)
class TimeSyncResponse(_Base):
    """Server (``sender``) reply to a :class:`TimeSyncRequest`.

    ``peer`` is the client the reply is for; ``t0`` is echoed from the request
    (client clock); ``t1`` / ``t2`` are the server's receive / send times on
    the server clock (``t2 >= t1``).
    """

    KIND: ClassVar[Kind] = Kind.TIMESYNC_RESPONSE
    LAYOUT: ClassVar[Layout] = TIMESYNC_RESPONSE_LAYOUT
    FUTURE_EXEMPT: ClassVar[bool] = True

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

    def _check_rules(self) -> None:
        if self.t2 < self.t1:
            raise WireError("range", f"TIMESYNC_RESPONSE.t2={self.t2!r} is before t1={self.t1!r}")


Message: TypeAlias = State | Mocap | Cmd | Health | TimeSyncRequest | TimeSyncResponse

_CLASSES: Final[Mapping[Kind, type[_Base]]] = {
    Kind.STATE: State,
    Kind.MOCAP: Mocap,
    Kind.CMD: Cmd,
    Kind.HEALTH: Health,
    Kind.TIMESYNC_REQUEST: TimeSyncRequest,
    Kind.TIMESYNC_RESPONSE: TimeSyncResponse,
}

#: Every kind's body layout.
LAYOUTS: Final[Mapping[Kind, Layout]] = {kind: cls.LAYOUT for kind, cls in _CLASSES.items()}


# --------------------------------------------------------------------------
# The fast path of decode(): fixed-size kinds in one struct call
# --------------------------------------------------------------------------


class _FastCodec:
    """:func:`decode` (and :meth:`_Base.encode`) of one fixed-size kind (STATE, MOCAP, TIMESYNC_RESPONSE) in
    one ``struct`` call and one pass of comparisons over the raw values, planned once from the kind's
    :class:`Layout` tables.

    It only ever *accepts*: :meth:`decode` returns the message that the table-driven path would return,
    or None for anything it does not accept at once, which :func:`decode` then hands to the table-driven
    path for its verdict and its error text. So a rejection and its reason come from one place, and the
    tables stay the one definition of the format (tests/companion/test_wire.py checks the two paths agree
    on valid, mutated and random payloads). A STATE from a neighbour costs about 7 us here instead of 35.
    """

    _MAX = sys.float_info.max
    _TINY = math.nextafter(0.0, 1.0)  # (0, ...]: the smallest positive float

    def __init__(self, cls: type[_Base]) -> None:
        self.cls, self.kind = cls, int(cls.KIND)
        self.struct = struct.Struct("<" + HEADER_LAYOUT.struct.format[1:] + cls.LAYOUT.struct.format[1:])
        self.bounds: list[tuple[int, float, float]] = []  # raw[i] in [lo, hi] (NaN is outside)
        self.members: list[tuple[int, Any]] = []  # raw[i] in the set
        self.flags: list[tuple[int, int]] = []  # raw[i] sets no bit outside the known ones
        self.units: list[tuple[int, int, float]] = []  # raw[i:i+n] has norm 1 within tol
        self.nan_none: list[int] = []  # NaN is None, else finite
        self.stamps: list[int] = []
        #: each attribute: (name, index, count, the type decode gives it, convert the raw value or None,
        #: NaN is None, a vector of an integer type stored as floats (Field.normalise))
        self.fields: list[tuple[str, int, int, type, Any, bool, bool]] = []
        self.sender = -1
        i = 0
        for layout in (HEADER_LAYOUT, cls.LAYOUT):
            for f in layout.fields:
                c, n = f.check, f.count
                if not self._plan(c, f, i, n):
                    raise TypeError(f"{cls.KIND.name}.{f.name}: no fast path for {type(c).__name__}")
                if f.name == "sender" and layout is HEADER_LAYOUT:
                    self.sender = i
                if c.stored:
                    convert = (c.enum if isinstance(c, Member) else c.flags if isinstance(c, Flags)
                               else bool if isinstance(c, _Bool) else None)
                    real = f.code in "df"
                    self.fields.append((f.name, i, n, convert or (float if real else int), convert,
                                        type(c) is Finite and c.nan_is_none, n > 1 and not real))
                i += n

    def _plan(self, c: Check, f: Field, i: int, n: int) -> bool:
        idx = range(i, i + n)
        if type(c) is _Framing:
            return True  # checked first, in decode
        if type(c) is _UInt:
            self.bounds += [(j, 0, _INT_MAX[f.code]) for j in idx]
        elif type(c) is _Time:
            self.bounds += [(j, self._TINY, TIME_LIMIT_S) for j in idx]
            if c.stamp:
                self.stamps += list(idx)
        elif type(c) is Range:  # and finite, as _bounded checks first
            self.bounds += [(j, max(c.lo, -self._MAX), min(c.hi, self._MAX)) for j in idx]
        elif type(c) is Finite and c.nan_is_none:
            self.nan_none += list(idx)
        elif type(c) is Finite:
            self.bounds += [(j, -self._MAX, self._MAX) for j in idx]
        elif type(c) is Member:
            self.members += [(j, c.enum._value2member_map_) for j in idx]
        elif type(c) is Choice:
            self.members += [(j, frozenset(c.values)) for j in idx]
        elif type(c) is _Bool:
            self.members += [(j, (0, 1)) for j in idx]
        elif type(c) is Flags:
            self.bounds += [(j, 0, _INT_MAX[f.code]) for j in idx]
            self.flags += [(j, c.known) for j in idx]
        elif type(c) is UnitNorm:
            self.bounds += [(j, -self._MAX, self._MAX) for j in idx]
            self.units.append((i, n, c.tolerance))
        else:
            return False
        return True

    def decode(self, data: bytes, expected_id: int | None, now: float | None, tolerance: float) -> _Base | None:
        if len(data) != self.struct.size:
            return None
        raw = self.struct.unpack(data)
        if raw[0] != MAGIC or raw[1] != VERSION or raw[2] != self.kind:
            return None
        if expected_id is not None and raw[self.sender] != expected_id:
            return None
        for j, lo, hi in self.bounds:
            if not lo <= raw[j] <= hi:
                return None
        for j, allowed in self.members:
            if raw[j] not in allowed:
                return None
        for j, known in self.flags:
            if raw[j] & ~known:
                return None
        for j in self.nan_none:
            if not (math.isnan(raw[j]) or -self._MAX <= raw[j] <= self._MAX):
                return None
        for j, n, tol in self.units:
            if abs(math.sqrt(math.fsum(x * x for x in raw[j:j + n])) - 1.0) > tol:
                return None
        if now is not None and not self.cls.FUTURE_EXEMPT:
            for j in self.stamps:
                if raw[j] > now + tolerance:
                    return None
        msg = object.__new__(self.cls)
        values = msg.__dict__
        for name, j, n, _, convert, nan_none, int_vector in self.fields:
            if n > 1:
                values[name] = tuple(map(float, raw[j:j + n])) if int_vector else raw[j:j + n]
            elif convert is not None:
                values[name] = convert(raw[j])
            elif nan_none and math.isnan(raw[j]):
                values[name] = None
            else:
                values[name] = raw[j]
        try:
            msg._check_rules()
        except WireError:
            return None
        return msg

    def encode(self, msg: _Base) -> bytes | None:
        """``msg``'s bytes if every attribute has exactly the type decode gives it and its bytes pass
        :meth:`decode`; None otherwise (then :meth:`_Base.encode` validates field by field and says why)."""
        values = msg.__dict__
        flat: list[Any] = [MAGIC, VERSION, self.kind]
        for name, _, n, t, _, none_ok, _ in self.fields:
            v = values[name]
            if n > 1:
                if type(v) is not tuple or len(v) != n or any(type(x) is not t for x in v):
                    return None
                flat.extend(v)
            elif type(v) is t:
                flat.append(v)
            elif none_ok and v is None:
                flat.append(math.nan)
            else:
                return None
        try:
            data = self.struct.pack(*flat)
        except (struct.error, OverflowError):
            return None
        return data if self.decode(data, None, None, 0.0) is not None else None


_FAST: Final[Mapping[Kind, _FastCodec]] = {
    kind: _FastCodec(cls) for kind, cls in _CLASSES.items() if cls.LAYOUT.tail is None
    and all(type(f.check) is not _ZeroInRequest for f in cls.LAYOUT.fields)}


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
    fast = _FAST.get(want) if want is not None else None  # type: ignore[call-overload]
    if fast is not None and type(data) is bytes:
        msg = fast.decode(data, expected_id, now, future_tolerance)
        if msg is not None:
            return msg  # type: ignore[return-value]
    return _decode_tables(want, data, expected_id, now, future_tolerance)


def _decode_tables(want: Kind | None, data: bytes, expected_id: int | None, now: float | None,
                   future_tolerance: float) -> Message:
    """:func:`decode` field by field from the layout tables: every kind, every verdict, every error text."""
    if not isinstance(data, bytes):
        # memoryview() accepts only buffers; bytes(int) would allocate zeros.
        data = memoryview(data).tobytes()
    if len(data) < HEADER.size:
        raise WireError("short", f"header needs {HEADER.size} bytes, got {len(data)}")
    h = HEADER_LAYOUT.unpack(data, 0)
    magic, version, kind_raw, sender = h["magic"], h["version"], h["kind"], h["sender"]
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
    msg = _CLASSES[kind]._decode(HEADER_LAYOUT.attributes(h), data)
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


# --------------------------------------------------------------------------
# The layout tables of docs/wire_format.md
# --------------------------------------------------------------------------


def _kinds_table() -> str:
    rows = [["Value", "Kind", "Total size"], ["0", "reserved (invalid)", "–"]]
    for kind, layout in LAYOUTS.items():
        size = HEADER.size + layout.size
        t = layout.tail
        rows.append([str(int(kind)), kind.name, str(size) if t is None else
                     f"{size} + {t.total_text} (max {size + t.item_size * t.max_count})"])
    return _markdown(rows, right=1)


def doc_tables() -> dict[str, str]:
    """The markdown tables of docs/wire_format.md, by the name of their block there."""
    return {
        "header": HEADER_LAYOUT.markdown(0),
        "kinds": _kinds_table(),
        "STATE": STATE_LAYOUT.markdown(HEADER.size),
        "MOCAP": MOCAP_LAYOUT.markdown(HEADER.size),
        "CMD": CMD_LAYOUT.markdown(HEADER.size),
        "HEALTH": HEALTH_LAYOUT.markdown(HEADER.size),
        "EDGE": EDGE_LAYOUT.markdown(0, relative=True),
        "TIMESYNC": TIMESYNC_RESPONSE_LAYOUT.markdown(HEADER.size),
    }


_DOC_BLOCK: Final = re.compile(r"^<!-- begin wire\.py (\S+) -->\n.*?^<!-- end wire\.py \1 -->$", re.M | re.S)


def render_docs(text: str) -> str:
    """``text`` (docs/wire_format.md) with each generated block, from ``<!-- begin wire.py NAME -->``
    to ``<!-- end wire.py NAME -->``, holding the current table of :func:`doc_tables`.
    Raises ValueError for an unknown block or a table without one."""
    tables, seen = doc_tables(), []

    def block(m: re.Match[str]) -> str:
        name = m.group(1)
        if name not in tables:
            raise ValueError(f"unknown generated block {name!r}")
        seen.append(name)
        return f"<!-- begin wire.py {name} -->\n\n{tables[name]}\n\n<!-- end wire.py {name} -->"

    out = _DOC_BLOCK.sub(block, text)
    if missing := sorted(tables.keys() - set(seen)):
        raise ValueError(f"no generated block for {', '.join(missing)}")
    return out


def _main(argv: list[str]) -> int:
    """``python -m companion.wire [--check] docs/wire_format.md``: rewrite the generated
    tables (with ``--check``: exit 1 if they are not current)."""
    check = "--check" in argv
    paths = [a for a in argv if a != "--check"]
    if len(paths) != 1:
        print(_main.__doc__, file=sys.stderr)
        return 2
    with open(paths[0], encoding="utf-8") as fh:
        text = fh.read()
    new = render_docs(text)
    if new == text:
        return 0
    if check:
        print(f"{paths[0]}: the layout tables are not current; run python -m companion.wire {paths[0]}",
              file=sys.stderr)
        return 1
    with open(paths[0], "w", encoding="utf-8") as fh:
        fh.write(new)
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
