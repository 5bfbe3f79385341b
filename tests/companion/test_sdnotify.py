"""Tests for companion.sdnotify against real AF_UNIX datagram sockets."""

from __future__ import annotations

import logging
import os
import socket
import sys
import tempfile
import uuid
from collections.abc import Iterator

import pytest

from companion.sdnotify import SdNotifier, watchdog_interval


@pytest.fixture
def path_socket() -> Iterator[tuple[str, socket.socket]]:
    # A short directory: AF_UNIX paths are limited to ~107 bytes.
    with tempfile.TemporaryDirectory(prefix="sdn") as d:
        path = os.path.join(d, "notify.sock")
        server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        server.bind(path)
        server.settimeout(2.0)
        try:
            yield path, server
        finally:
            server.close()


@pytest.fixture
def abstract_socket() -> Iterator[tuple[str, socket.socket]]:
    if not sys.platform.startswith("linux"):
        pytest.skip("abstract sockets are Linux-only")
    name = f"companion-test-{uuid.uuid4().hex}"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind("\0" + name)
    server.settimeout(2.0)
    try:
        yield "@" + name, server
    finally:
        server.close()


def notifier_for(address: str) -> SdNotifier:
    return SdNotifier({"NOTIFY_SOCKET": address})


def test_ready_with_status_sends_exact_datagram(path_socket):
    path, server = path_socket
    with notifier_for(path) as n:
        assert n.ready(status="waiting for PX4") is True
    assert server.recv(4096) == b"READY=1\nSTATUS=waiting for PX4"


def test_ready_without_status_sends_ready_only(path_socket):
    path, server = path_socket
    with notifier_for(path) as n:
        n.ready()
    assert server.recv(4096) == b"READY=1"


def test_stopping_sends_stopping(path_socket):
    path, server = path_socket
    with notifier_for(path) as n:
        assert n.stopping() is True
    assert server.recv(4096) == b"STOPPING=1"


def test_watchdog_sends_watchdog(path_socket):
    path, server = path_socket
    with notifier_for(path) as n:
        assert n.watchdog() is True
    assert server.recv(4096) == b"WATCHDOG=1"


def test_status_sends_status_line(path_socket):
    path, server = path_socket
    with notifier_for(path) as n:
        n.status("formation vee, 4/4 neighbours")
    assert server.recv(4096) == b"STATUS=formation vee, 4/4 neighbours"


def test_status_newlines_cannot_inject_fields(path_socket):
    path, server = path_socket
    with notifier_for(path) as n:
        n.status("line one\nREADY=1")
    assert server.recv(4096) == b"STATUS=line one READY=1"


def test_notify_sends_fields_in_order_with_upper_case_keys(path_socket):
    path, server = path_socket
    with notifier_for(path) as n:
        assert n.notify(extend_timeout_usec=5_000_000, STATUS="slow start", ERRNO=0) is True
    assert server.recv(4096) == b"EXTEND_TIMEOUT_USEC=5000000\nSTATUS=slow start\nERRNO=0"


def test_notify_sends_utf8_status(path_socket):
    path, server = path_socket
    with notifier_for(path) as n:
        n.status("höhe 1.5 m")
    assert server.recv(4096) == "STATUS=höhe 1.5 m".encode()


def test_notify_rejects_invalid_key():
    with pytest.raises(ValueError):
        SdNotifier({"NOTIFY_SOCKET": "@x"}).notify(**{"BAD KEY": 1})


def test_consecutive_notifications_are_separate_datagrams(path_socket):
    path, server = path_socket
    with notifier_for(path) as n:
        n.ready()
        n.watchdog()
    assert [server.recv(4096), server.recv(4096)] == [b"READY=1", b"WATCHDOG=1"]


def test_abstract_socket_receives_ready(abstract_socket):
    address, server = abstract_socket
    with notifier_for(address) as n:
        assert n.enabled
        assert n.ready(status="up") is True
    assert server.recv(4096) == b"READY=1\nSTATUS=up"


def test_unset_notify_socket_is_a_noop():
    n = SdNotifier({})
    assert not n.enabled
    assert [n.ready(), n.stopping(), n.watchdog(), n.status("x"), n.notify(A=1)] == [False] * 5


def test_reads_process_environment_by_default(monkeypatch, path_socket):
    path, server = path_socket
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    with SdNotifier() as n:
        n.watchdog()
    assert server.recv(4096) == b"WATCHDOG=1"


def test_missing_socket_path_does_not_raise(tmp_path):
    n = notifier_for(str(tmp_path / "absent.sock"))
    assert n.ready() is False


def test_send_error_is_logged_once_at_warning(tmp_path, caplog):
    n = notifier_for(str(tmp_path / "absent.sock"))
    with caplog.at_level(logging.DEBUG, logger="companion.sdnotify"):
        n.ready()
        n.watchdog()
        n.watchdog()
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1


def test_relative_socket_path_is_disabled():
    n = notifier_for("relative/notify.sock")
    assert not n.enabled and n.ready() is False


def test_watchdog_interval_is_half_of_watchdog_usec():
    assert watchdog_interval({"WATCHDOG_USEC": "2000000"}) == 1.0


def test_watchdog_interval_none_when_unset():
    assert watchdog_interval({}) is None


def test_watchdog_interval_honours_matching_pid():
    env = {"WATCHDOG_USEC": "500000", "WATCHDOG_PID": str(os.getpid())}
    assert watchdog_interval(env) == 0.25


def test_watchdog_interval_none_for_other_pid():
    env = {"WATCHDOG_USEC": "500000", "WATCHDOG_PID": str(os.getpid() + 1)}
    assert watchdog_interval(env) is None


@pytest.mark.parametrize("usec", ["0", "-5", "abc", ""])
def test_watchdog_interval_none_for_invalid_usec(usec):
    assert watchdog_interval({"WATCHDOG_USEC": usec}) is None


def test_notifier_watchdog_interval_uses_its_environment():
    assert SdNotifier({"WATCHDOG_USEC": "3000000"}).watchdog_interval() == 1.5


def test_a_full_receiver_queue_never_blocks_the_sender(tmp_path):
    import socket as _socket
    import threading

    from companion.sdnotify import SdNotifier

    path = tmp_path / "full.sock"
    rx = _socket.socket(_socket.AF_UNIX, _socket.SOCK_DGRAM)
    rx.bind(str(path))  # never read: the queue fills up
    n = SdNotifier({"NOTIFY_SOCKET": str(path)})
    results = []
    sender = threading.Thread(target=lambda: results.extend(n.watchdog() for _ in range(2000)), daemon=True)
    sender.start()
    sender.join(60)  # only so that a blocking send fails the test instead of hanging it: the queue is never read
    try:
        assert not sender.is_alive(), "a send blocked on the full queue"
        assert len(results) == 2000
        assert results[0] is True and results[-1] is False  # the send that found the queue full failed at once
    finally:
        n.close()
        rx.close()
