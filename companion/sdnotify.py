"""systemd service notification (sd_notify protocol) without libsystemd.

systemd passes the notification socket in ``$NOTIFY_SOCKET``: either a
filesystem path (absolute) or an abstract-namespace socket written with a
leading ``@``. Each notification is one ``AF_UNIX``/``SOCK_DGRAM`` datagram of
newline-separated ``KEY=VALUE`` assignments, e.g. ``b"READY=1\\nSTATUS=flying"``.

Outside systemd (``$NOTIFY_SOCKET`` unset) every call is a no-op returning
False. Send errors never raise: the first one is logged at WARNING, later ones
at DEBUG, and the call returns False.

Typical use::

    notifier = SdNotifier()
    notifier.ready(status="waiting for PX4")
    period = notifier.watchdog_interval()   # None if no watchdog configured
    ...
    notifier.watchdog()                      # every `period` seconds
    notifier.stopping()
"""

from __future__ import annotations

import logging
import os
import re
import socket
import threading
from collections.abc import Mapping

__all__ = ["SdNotifier", "watchdog_interval"]

_log = logging.getLogger(__name__)

_KEY = re.compile(r"[A-Z][A-Z0-9_]*\Z")


def _socket_address(value: str | None) -> str | None:
    """Map a $NOTIFY_SOCKET value to a socket address, or None if unusable."""
    if not value:
        return None
    if value.startswith("@"):
        return "\0" + value[1:]  # Linux abstract namespace
    if value.startswith("/"):
        return value
    # vsock:..., relative paths, ...: not supported here.
    _log.warning("ignoring unsupported NOTIFY_SOCKET=%r (need an absolute path or @abstract)", value)
    return None


def watchdog_interval(environ: Mapping[str, str] | None = None, *, pid: int | None = None) -> float | None:
    """Recommended watchdog ping period in seconds (half of ``$WATCHDOG_USEC``),
    or None when no watchdog is configured for this process.

    If ``$WATCHDOG_PID`` is set, the watchdog applies only when it equals
    ``pid`` (default ``os.getpid()``). Malformed or non-positive values give None.
    """
    env = os.environ if environ is None else environ
    usec_text = env.get("WATCHDOG_USEC")
    if not usec_text:
        return None
    pid_text = env.get("WATCHDOG_PID")
    if pid_text:
        try:
            if int(pid_text) != (os.getpid() if pid is None else pid):
                return None
        except ValueError:
            return None
    try:
        usec = int(usec_text)
    except ValueError:
        return None
    if usec <= 0:
        return None
    return usec / 1e6 / 2.0


class SdNotifier:
    """Sends sd_notify datagrams to the socket named by ``$NOTIFY_SOCKET``.

    ``environ`` defaults to ``os.environ`` and is read once, at construction.
    Methods return True when the datagram was sent, False otherwise (no socket
    configured, or the send failed). Safe to use from several threads.
    """

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        self._env: Mapping[str, str] = os.environ if environ is None else environ
        self._address = _socket_address(self._env.get("NOTIFY_SOCKET"))
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self._warned = False

    # -- properties ----------------------------------------------------------

    @property
    def enabled(self) -> bool:
        """True when a notification socket is configured."""
        return self._address is not None

    # -- protocol messages ---------------------------------------------------

    def ready(self, status: str | None = None) -> bool:
        """Tell systemd start-up is complete (``READY=1``), optionally with a status."""
        return self._send_fields([("READY", "1")] + self._status_field(status))

    def stopping(self, status: str | None = None) -> bool:
        """Tell systemd the service is shutting down (``STOPPING=1``)."""
        return self._send_fields([("STOPPING", "1")] + self._status_field(status))

    def watchdog(self) -> bool:
        """Ping the service watchdog (``WATCHDOG=1``)."""
        return self._send_fields([("WATCHDOG", "1")])

    def status(self, text: str) -> bool:
        """Set the free-form status line shown by ``systemctl status``."""
        return self._send_fields(self._status_field(text))

    def notify(self, **fields: object) -> bool:
        """Send arbitrary assignments, e.g. ``notify(EXTEND_TIMEOUT_USEC=5_000_000)``.

        Keys are upper-cased and must then match ``[A-Z][A-Z0-9_]*``
        (``ValueError`` otherwise). Values are converted with ``str()``
        (booleans to ``1``/``0``); newlines in values become spaces so a value
        cannot inject another assignment.
        """
        items: list[tuple[str, str]] = []
        for key, value in fields.items():
            k = key.upper()
            if not _KEY.match(k):
                raise ValueError(f"invalid sd_notify key {key!r}")
            if isinstance(value, bool):
                v = "1" if value else "0"
            else:
                v = str(value)
            items.append((k, v))
        return self._send_fields(items)

    def watchdog_interval(self) -> float | None:
        """See :func:`watchdog_interval`; uses this notifier's environment."""
        return watchdog_interval(self._env)

    # -- lifecycle -------------------------------------------------------------

    def close(self) -> None:
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None

    def __enter__(self) -> SdNotifier:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals -------------------------------------------------------------

    @staticmethod
    def _status_field(text: str | None) -> list[tuple[str, str]]:
        return [] if text is None else [("STATUS", str(text))]

    def _send_fields(self, items: list[tuple[str, str]]) -> bool:
        if self._address is None or not items:
            return False
        text = "\n".join(f"{k}={v.replace(chr(13), ' ').replace(chr(10), ' ')}" for k, v in items)
        return self._send(text.encode("utf-8", errors="replace"))

    def _send(self, payload: bytes) -> bool:
        assert self._address is not None
        with self._lock:
            try:
                if self._sock is None:
                    self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                    self._sock.setblocking(False)  # a full receiver queue must never stall the control loop
                self._sock.sendto(payload, self._address)
                return True
            except OSError as exc:
                level = logging.DEBUG if self._warned else logging.WARNING
                self._warned = True
                _log.log(level, "sd_notify to %r failed: %s", self._display_address(), exc)
                return False

    def _display_address(self) -> str:
        a = self._address or ""
        return "@" + a[1:] if a.startswith("\0") else a
