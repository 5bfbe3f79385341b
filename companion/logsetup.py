"""Logging set-up for the companion daemon: one handler on stderr.

Two line formats:

* under systemd (``$JOURNAL_STREAM`` set, i.e. stderr is connected to the
  journal): ``<6>companion[3]: message`` -- an sd-daemon(3) syslog-priority
  prefix and no timestamp, since journald records its own. Every line of a
  multi-line record (tracebacks) carries the prefix so journald keeps the
  priority for each of them.
* otherwise: ``2026-01-02T03:04:05.678Z INFO companion[3]: message`` with a
  UTC timestamp.

The tag is the logger name (``companion`` for the daemon's own loggers,
``companion.wire`` for a module logger, ...), followed by ``[agent id]`` when
an agent id is given.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import time
from collections.abc import Mapping
from datetime import UTC, datetime
from typing import TextIO

__all__ = ["DropLog", "JournalFormatter", "PlainFormatter", "Throttle", "setup_logging", "syslog_priority"]

_HANDLER_MARK = "_companion_logsetup"


def syslog_priority(levelno: int) -> int:
    """sd-daemon / syslog priority for a logging level:
    CRITICAL 2, ERROR 3, WARNING 4, INFO 6, DEBUG (and below) 7."""
    if levelno >= logging.CRITICAL:
        return 2
    if levelno >= logging.ERROR:
        return 3
    if levelno >= logging.WARNING:
        return 4
    if levelno >= logging.INFO:
        return 6
    return 7


def _tag(name: str, agent_id: int | None) -> str:
    return name if agent_id is None else f"{name}[{agent_id}]"


class _TaggedFormatter(logging.Formatter):
    def __init__(self, agent_id: int | None) -> None:
        super().__init__()
        self.agent_id = agent_id

    def _body(self, record: logging.LogRecord) -> str:
        """Message plus any exception traceback and stack info."""
        text = record.getMessage()
        if record.exc_info and not record.exc_text:
            record.exc_text = self.formatException(record.exc_info)
        if record.exc_text:
            text = f"{text}\n{record.exc_text}"
        if record.stack_info:
            text = f"{text}\n{self.formatStack(record.stack_info)}"
        return text


class JournalFormatter(_TaggedFormatter):
    """``<N>tag: message``; every line of the record gets the ``<N>`` prefix."""

    def format(self, record: logging.LogRecord) -> str:
        text = f"{_tag(record.name, self.agent_id)}: {self._body(record)}"
        prefix = f"<{syslog_priority(record.levelno)}>"
        return "\n".join(prefix + line for line in text.splitlines() or [""])


class PlainFormatter(_TaggedFormatter):
    """``2026-01-02T03:04:05.678Z LEVEL tag: message`` (UTC)."""

    def format(self, record: logging.LogRecord) -> str:
        ts = datetime.fromtimestamp(record.created, tz=UTC)
        stamp = ts.strftime("%Y-%m-%dT%H:%M:%S.") + f"{ts.microsecond // 1000:03d}Z"
        return f"{stamp} {record.levelname} {_tag(record.name, self.agent_id)}: {self._body(record)}"


def _stream_is_journal(stream: TextIO, environ: Mapping[str, str]) -> bool:
    """True when ``$JOURNAL_STREAM`` is set. If the stream has a real file
    descriptor, also require it to be the journal stream named there
    (``device:inode``), as systemd.exec(5) recommends, so that a redirected
    stderr of a child process is not mistaken for the journal."""
    value = environ.get("JOURNAL_STREAM")
    if not value:
        return False
    try:
        fd = stream.fileno()
    except (AttributeError, OSError, ValueError):
        return True  # no real fd (e.g. a test capture): trust the variable
    try:
        dev_text, ino_text = value.split(":", 1)
        st = os.fstat(fd)
        return (st.st_dev, st.st_ino) == (int(dev_text), int(ino_text))
    except (ValueError, OSError):
        return False


def _parse_level(level: str) -> int:
    name = level.strip().upper()
    if name == "WARN":
        name = "WARNING"
    mapping = logging.getLevelNamesMapping()
    if name in mapping:
        return mapping[name]
    raise ValueError(f"unknown log level {level!r}; use one of debug, info, warning, error, critical")


def setup_logging(level: str, *, agent_id: int | None, stream: TextIO | None = None,
                  environ: Mapping[str, str] | None = None) -> logging.Handler:
    """Configure the root logger to write to stderr at ``level`` (a name such
    as ``"info"``, case-insensitive).

    Picks the journald form when running under systemd, the plain form
    otherwise (see the module docstring). ``stream`` (default: the current
    ``sys.stderr``) and ``environ`` (default: ``os.environ``) exist for tests.
    Calling it again replaces the handler installed by the previous call.
    Returns the installed handler.
    """
    levelno = _parse_level(level)
    out = sys.stderr if stream is None else stream
    env = os.environ if environ is None else environ

    handler = logging.StreamHandler(out)
    handler.setFormatter(JournalFormatter(agent_id) if _stream_is_journal(out, env)
                         else PlainFormatter(agent_id))
    setattr(handler, _HANDLER_MARK, True)

    root = logging.getLogger()
    for old in list(root.handlers):
        if getattr(old, _HANDLER_MARK, False):
            root.removeHandler(old)
            old.close()
    root.addHandler(handler)
    root.setLevel(levelno)
    return handler


class Throttle:
    """At most one log line per ``key`` every ``period`` s; the next line says how many were held back.

    For what the network can send at any rate (malformed or unauthorised commands): a flood costs one line
    per period, not one per message, and nothing is lost from the count (the drop counters keep every one)."""

    def __init__(self, period: float = 5.0, clock=time.monotonic) -> None:
        self.period = float(period)
        self.clock = clock
        self._state: dict[str, tuple[float, int]] = {}

    def log(self, logger: logging.Logger, level: int, key: str, msg: str, *args) -> bool:
        """Log ``msg % args`` unless ``key`` was logged less than ``period`` ago; True when it was logged."""
        now = self.clock()
        last, held = self._state.get(key, (-math.inf, 0))
        if now - last < self.period:
            self._state[key] = (last, held + 1)
            return False
        if held:
            msg += f" ({held} more like it in the previous {self.period:g} s not logged)"
        logger.log(level, msg, *args)
        self._state[key] = (now, 0)
        return True


class DropLog:
    """Log lines about dropped network input: per reason, at most one line of its own per ``period`` s, and
    the rest summed into one summary line per kind and period, e.g.
    ``dropped 412 STATE samples in the last 1.0 s: implausible_jump 400, rate_limited 12``.

    The first drop of a reason after a quiet period is logged at once with its detail (what was wrong with a
    one-off bad command is seen at once); the ones after it, until ``period`` has passed, are counted and
    summed up when it has (by the next drop of that kind or by :meth:`flush`, which the owner calls now and
    then). Pure: the caller passes the time. It only logs; the drop counters are the caller's."""

    def __init__(self, period: float = 1.0, level: int = logging.WARNING) -> None:
        self.period = float(period)
        self.level = level
        self._last: dict[tuple[str, str], float] = {}  # (kind, reason) -> time of its last line
        self._pending: dict[str, dict[str, int]] = {}  # kind -> reason -> drops not logged yet
        self._since: dict[str, float] = {}  # kind -> start of the window the pending drops are in

    def drop(self, logger: logging.Logger, kind: str, reason: str, now: float, msg: str, *args) -> bool:
        """One drop of a ``kind`` sample (e.g. ``"STATE"``) for ``reason``; logs ``msg % args`` when the
        reason had no line within ``period``, else counts it. True when it logged a line of its own."""
        pending = self._pending.setdefault(kind, {})
        last = self._last.get((kind, reason), -math.inf)
        if reason not in pending and now - last >= self.period:
            logger.log(self.level, msg, *args)
            self._last[(kind, reason)] = now
            return True
        if not pending:
            self._since[kind] = last
        pending[reason] = pending.get(reason, 0) + 1
        self._flush_kind(logger, kind, now, force=False)
        return False

    def flush(self, logger: logging.Logger, now: float, force: bool = False) -> None:
        """Log the summary of every kind whose window is ``period`` old (all of them with ``force``)."""
        for kind in list(self._pending):
            self._flush_kind(logger, kind, now, force)

    def _flush_kind(self, logger: logging.Logger, kind: str, now: float, force: bool) -> None:
        pending = self._pending.get(kind)
        if not pending:
            return
        since = self._since.get(kind, now)
        if not force and now - since < self.period:
            return
        total = sum(pending.values())
        parts = ", ".join(f"{r} {n}" for r, n in sorted(pending.items(), key=lambda kv: (-kv[1], kv[0])))
        logger.log(self.level, "dropped %d %s sample%s in the last %.1f s: %s", total, kind,
                   "" if total == 1 else "s", max(now - since, 0.0), parts)
        for r in pending:
            self._last[(kind, r)] = now
        self._pending[kind] = {}
