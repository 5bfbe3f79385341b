"""How good this machine's own system clock is, read from the system (issue 9).

The swarm ticks on UNIX time, so every drone's clock must be disciplined
(chrony, following the ground station: ``deploy/chrony-*.conf``). This module
reads the clock's state, the daemon raises CLOCK_UNSYNCED from it and the
ground refuses a START (docs/deploy.md, *Clock quality on each drone*).

Two sources:

- **chrony**: ``chronyc -c tracking``, one CSV line, the fields of
  ``chronyc tracking`` in order (chrony's ``client.c``, ``process_cmd_tracking``).
  Its *System time* field is chrony's ``current_correction``: the amount still
  to be applied to the system clock, positive when the clock is **slow** (the
  human form prints "seconds slow of NTP time" for a positive value). The
  error bound is chrony's maximum error, ``|offset| + root dispersion + root
  delay / 2``.
- **adjtimex**: the kernel's NTP state (``adjtimex(2)`` with ``modes = 0``,
  read only, no privilege needed). STA_UNSYNC or a TIME_ERROR state means not
  synchronised. ``offset`` is the kernel PLL's remaining correction (ntpd and
  systemd-timesyncd set it from server - local, so positive is a slow clock;
  chrony leaves it 0). ``maxerror`` is reported but is not a usable bound: the
  kernel adds 500 us to it every second between two updates of the time daemon.
  Under ``companion@.service`` the call is refused (``ProtectClock=yes``, and
  ``~@clock`` in its system-call filter, block even a read), so there only
  chrony can be read.

Everywhere here ``offset_s`` is the system clock minus true time: positive
means this clock is **ahead**.

Nothing here blocks the event loop: ``poll_time_quality`` and
``TimeQualityMonitor`` run the readers in a thread.
"""

from __future__ import annotations

import asyncio
import ctypes
import logging
import math
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from typing import Callable, Literal

log = logging.getLogger("companion")

Source = Literal["chrony", "adjtimex", "none"]
METHODS = ("auto", "chrony", "adjtimex", "off")


@dataclass(frozen=True)
class TimeQuality:
    """One reading of the system clock's state.

    ``synced`` None: unknown (nothing could be read). ``offset_s``: the system
    clock minus true time, s (positive: ahead). ``error_bound_s``: chrony's
    maximum error, or the kernel's ``maxerror`` for adjtimex. ``detail``: one
    line for a human."""

    source: Source
    synced: bool | None
    offset_s: float | None
    error_bound_s: float | None
    detail: str


def unknown(source: Source, detail: str) -> TimeQuality:
    """A reading that says nothing about the clock, with the reason in ``detail``."""
    return TimeQuality(source=source, synced=None, offset_s=None, error_bound_s=None, detail=detail)


# ------------------------------------------------------------------ chrony

# ``chronyc -c tracking``: one value per field of ``chronyc tracking``, in this order
CHRONY_TRACKING_FIELDS = (
    "reference ID", "reference name", "stratum", "ref time", "system time", "last offset", "RMS offset",
    "frequency", "residual freq", "skew", "root delay", "root dispersion", "update interval", "leap status",
)
_LEAP = ("Normal", "Insert second", "Delete second", "Not synchronised")
_LOCAL_REFID = 0x7F7F0101  # chronyd's reference ID when its 'local' directive took over (no source)


def _field(values: list[str], i: int, parse: Callable[[str], int | float], what: str):
    name, raw = CHRONY_TRACKING_FIELDS[i], values[i].strip()
    try:
        v = parse(raw)
    except ValueError:
        raise ValueError(f"chronyc -c tracking: field {i + 1} ({name}) is not {what}: {raw!r}") from None
    if isinstance(v, float) and not math.isfinite(v):
        raise ValueError(f"chronyc -c tracking: field {i + 1} ({name}) is not finite: {raw!r}")
    return v


def parse_chrony_tracking(text: str) -> TimeQuality:
    """Parse the output of ``chronyc -c tracking`` (its last non-empty line).

    Not synchronised: leap status "Not synchronised", reference ID 0, stratum
    0 or 16, or chronyd's local reference (its ``local`` directive serving its
    own free-running clock). Raises ValueError naming the field that is wrong."""
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if not lines:
        raise ValueError("chronyc -c tracking: no output")
    values = lines[-1].split(",")
    if len(values) != len(CHRONY_TRACKING_FIELDS):
        raise ValueError(f"chronyc -c tracking: expected {len(CHRONY_TRACKING_FIELDS)} comma-separated fields "
                         f"(reference ID, ..., leap status), got {len(values)}: {lines[-1][:120]!r}")
    ref_id = _field(values, 0, lambda v: int(v, 16), "a hexadecimal number")
    name = values[1].strip()
    stratum = _field(values, 2, int, "a whole number")
    correction = _field(values, 4, float, "a number")  # > 0: the system clock is slow
    root_delay = _field(values, 10, float, "a number")
    root_dispersion = _field(values, 11, float, "a number")
    leap = values[13].strip()
    if leap not in _LEAP:
        raise ValueError(f"chronyc -c tracking: field 14 (leap status) is not one of {', '.join(_LEAP)}: {leap!r}")
    ref = f"{ref_id:08X}"
    if leap == "Not synchronised" or ref_id == 0 or stratum in (0, 16):
        return TimeQuality("chrony", False, None, None,
                           f"chrony: not synchronised (leap status {leap}, reference {ref}, stratum {stratum})")
    if ref_id == _LOCAL_REFID:
        return TimeQuality("chrony", False, None, None,
                           f"chrony: not synchronised: no time source, it serves its own clock "
                           f"(the 'local' directive, stratum {stratum})")
    offset = -correction
    bound = abs(offset) + root_dispersion + root_delay / 2
    leap_note = "" if leap == "Normal" else f", leap status {leap}"
    return TimeQuality("chrony", True, offset, bound,
                       f"chrony: synced to {name or ref} (stratum {stratum}), offset {offset:+.6f} s, "
                       f"bound {bound:.4f} s{leap_note}")


def read_chrony(chronyc: str = "chronyc", timeout: float = 2.0) -> TimeQuality:
    """Run ``chronyc -c tracking``; a failure is an unknown reading saying why."""
    try:
        p = subprocess.run([chronyc, "-c", "tracking"], stdin=subprocess.DEVNULL, capture_output=True,
                           text=True, errors="replace", timeout=timeout)
    except FileNotFoundError:
        return unknown("chrony", f"chrony: {chronyc} not found")
    except subprocess.TimeoutExpired:
        return unknown("chrony", f"chrony: {chronyc} did not answer within {timeout:g} s")
    except OSError as exc:
        return unknown("chrony", f"chrony: cannot run {chronyc}: {exc.strerror or exc}")
    if p.returncode != 0:
        said_lines = [ln.strip() for ln in (p.stdout + "\n" + p.stderr).splitlines() if ln.strip()]
        said = next((ln for ln in said_lines if ln.startswith("506")), said_lines[-1] if said_lines else "")
        if said.startswith("506"):
            return unknown("chrony", f"chrony: chronyd not running or not reachable (chronyc: {said})")
        return unknown("chrony", f"chrony: chronyc exited {p.returncode}" + (f" ({said})" if said else ""))
    try:
        return parse_chrony_tracking(p.stdout)
    except ValueError as exc:
        return unknown("chrony", f"chrony: unreadable output: {exc}")


# ---------------------------------------------------------------- adjtimex

STA_UNSYNC = 0x0040
STA_NANO = 0x2000
TIME_ERROR = 5


class Timex(ctypes.Structure):
    """``struct timex`` (glibc, ``<bits/timex.h>``): ``long`` fields, so it fits 64-bit Linux (x86_64,
    aarch64) and the 32-bit ``adjtimex`` symbol alike; 208 bytes on 64-bit."""

    _fields_ = [
        ("modes", ctypes.c_uint), ("offset", ctypes.c_long), ("freq", ctypes.c_long),
        ("maxerror", ctypes.c_long), ("esterror", ctypes.c_long), ("status", ctypes.c_int),
        ("constant", ctypes.c_long), ("precision", ctypes.c_long), ("tolerance", ctypes.c_long),
        ("time_sec", ctypes.c_long), ("time_usec", ctypes.c_long), ("tick", ctypes.c_long),
        ("ppsfreq", ctypes.c_long), ("jitter", ctypes.c_long), ("shift", ctypes.c_int),
        ("stabil", ctypes.c_long), ("jitcnt", ctypes.c_long), ("calcnt", ctypes.c_long),
        ("errcnt", ctypes.c_long), ("stbcnt", ctypes.c_long), ("tai", ctypes.c_int),
        ("_reserved", ctypes.c_int * 11),
    ]


def timex_quality(ret: int, tx: Timex) -> TimeQuality:
    """A TimeQuality from what ``adjtimex`` returned (the clock state) and filled in."""
    maxerror = tx.maxerror / 1e6
    if tx.status & STA_UNSYNC or ret == TIME_ERROR:
        why = "STA_UNSYNC" if tx.status & STA_UNSYNC else "TIME_ERROR"
        return TimeQuality("adjtimex", False, None, maxerror,
                           f"adjtimex: kernel clock not synchronised ({why}, status 0x{tx.status:04x}, maxerror "
                           f"{maxerror:g} s): no time daemon keeps it synchronised")
    offset = -tx.offset / (1e9 if tx.status & STA_NANO else 1e6)  # kernel: server - local, i.e. > 0 slow
    return TimeQuality("adjtimex", True, offset, maxerror,
                       f"adjtimex: kernel clock synchronised, offset {offset:+.6f} s, maxerror {maxerror:.4f} s")


def read_adjtimex() -> TimeQuality:
    """The kernel's NTP state, read only; not Linux, or the call refused: an unknown reading."""
    if not sys.platform.startswith("linux"):
        return unknown("none", f"adjtimex: not on Linux ({sys.platform})")
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.adjtimex
    except (OSError, AttributeError) as exc:
        return unknown("none", f"adjtimex: not available: {exc}")
    fn.argtypes = [ctypes.POINTER(Timex)]
    fn.restype = ctypes.c_int
    tx = Timex()  # zeroed: modes 0 reads only
    ret = fn(ctypes.byref(tx))
    if ret < 0:
        err = ctypes.get_errno()
        hint = " (companion@.service forbids it: ProtectClock)" if err == 1 else ""
        return unknown("none", f"adjtimex: refused: {os.strerror(err)}{hint}")
    return timex_quality(ret, tx)


# ------------------------------------------------------------------ either


def read_time_quality(method: str = "auto", chronyc: str = "chronyc", timeout: float = 2.0) -> TimeQuality:
    """Read the clock's state with ``method``: "chrony", "adjtimex", "auto" (chrony when ``chronyc`` is on the
    PATH, else adjtimex) or "off". Blocks up to ``timeout`` s (chronyc): call it from a thread."""
    if method == "off":
        return unknown("none", "time sync check off")
    if method == "auto":
        method = "chrony" if shutil.which(chronyc) else "adjtimex"
    if method == "chrony":
        return read_chrony(chronyc, timeout)
    if method == "adjtimex":
        return read_adjtimex()
    raise ValueError(f"time sync check: unknown method {method!r}; expected one of {', '.join(METHODS)}")


async def poll_time_quality(method: str = "auto", chronyc: str = "chronyc", timeout: float = 2.0) -> TimeQuality:
    """``read_time_quality`` in a thread, so that the control loop never waits for chronyc."""
    return await asyncio.to_thread(read_time_quality, method, chronyc, timeout)


# ----------------------------------------------------------------- monitor


class TimeQualityMonitor:
    """Keeps ``latest`` fresh (``run``: every ``period_s``) and says whether it is bad (``bad``).

    ``reader(method)`` returns a TimeQuality (default ``read_time_quality``); it runs in a thread. Bad:
    not synchronised, ``|offset_s|`` beyond ``bound_s``, or (chrony) the error bound beyond it. Unknown is
    not bad with "auto" (a bench without chrony flies in sim), nor is what auto read from adjtimex (a
    machine without chrony: a bench, or an unsynchronised host clock that every simulated agent shares):
    both are logged once at INFO. With "chrony" or "adjtimex" named, a reading that failed is bad too:
    whoever named it said this machine has that source. "off": never bad.

    Logs (logger "companion") a WARNING when the clock becomes bad, INFO when it is good again."""

    BOUND_NAME = "safety.clock_offset_max"

    def __init__(self, method: str, bound_s: float, period_s: float = 10.0,
                 reader: Callable[[str], TimeQuality] = read_time_quality):
        if method not in METHODS:
            raise ValueError(f"time sync check: unknown method {method!r}; expected one of {', '.join(METHODS)}")
        self.method = method
        self.bound_s = bound_s
        self.period_s = period_s
        self.reader = reader
        self.latest: TimeQuality | None = None
        self._state: str | None = None  # "good" / "bad" / "unknown" / "advisory", as last logged

    def bad(self) -> str | None:
        """Why this clock must not fly now, with the numbers; None: fine, unknown, or not checked."""
        q = self.latest
        if q is None or self.method == "off":
            return None
        strict = self.method != "auto"
        if q.synced is None:
            return f"{q.source}: clock state unknown ({q.detail})" if strict else None
        if not strict and q.source != "chrony":
            return None
        if q.synced is False:
            return f"{q.source}: not synchronised"
        if q.offset_s is not None and abs(q.offset_s) > self.bound_s:
            return f"{q.source}: offset {q.offset_s:+.4f} s beyond {self.BOUND_NAME} {self.bound_s:g} s"
        if q.source == "chrony" and q.error_bound_s is not None and q.error_bound_s > self.bound_s:
            return f"{q.source}: error bound {q.error_bound_s:.4f} s beyond {self.BOUND_NAME} {self.bound_s:g} s"
        return None

    def update(self, q: TimeQuality) -> str | None:
        """Take one reading, log a change of state, and return ``bad()``."""
        self.latest = q
        why = self.bad()
        if why:
            state = "bad"
        elif q.synced is None:
            state = "unknown"
        elif self.method == "auto" and q.source != "chrony":
            state = "advisory"
        else:
            state = "good"
        if state != self._state:
            if state == "bad":
                log.warning("clock quality bad: %s (%s): START is refused while it lasts (CLOCK_UNSYNCED; "
                            "safety.clock_sync_check %s)", why, q.detail, self.method)
            elif state == "good":
                log.info("clock quality%s: %s", " good again" if self._state == "bad" else "", q.detail)
            elif state == "unknown":
                log.info("clock quality unknown, not checked: %s", q.detail)
            else:
                log.info("clock quality: %s (not enforced: safety.clock_sync_check auto without chrony)",
                         q.detail)
            self._state = state
        return why

    async def refresh(self) -> TimeQuality:
        """One reading in a thread (a reader that raises gives an unknown reading), then ``update``."""
        try:
            q = await asyncio.to_thread(self.reader, self.method)
        except Exception as exc:  # noqa: BLE001 - the monitor must outlive any reader failure
            q = unknown("none", f"clock quality read failed: {exc!r}")
        self.update(q)
        return q

    async def run(self) -> None:
        """Refresh every ``period_s`` until cancelled."""
        while True:
            await self.refresh()
            await asyncio.sleep(self.period_s)
