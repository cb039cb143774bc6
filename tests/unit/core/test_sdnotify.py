from __future__ import annotations

import os
import socket
from pathlib import Path

from marted.sdnotify import Notifier


def _listener(path: Path) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.settimeout(2.0)
    return s


def test_ready_watchdog_status_reach_the_socket(tmp_path: Path) -> None:
    path = tmp_path / "notify"
    sock = _listener(path)
    try:
        n = Notifier({"NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())})
        assert n.enabled and n.watchdog_interval_s == 1.0
        assert n.ready("drivers up")
        assert sock.recv(256) == b"READY=1\nSTATUS=drivers up"
        assert n.watchdog()
        assert sock.recv(256) == b"WATCHDOG=1"
        assert n.status("mission: drive")
        assert sock.recv(256) == b"STATUS=mission: drive"
        assert n.stopping()
        assert sock.recv(256) == b"STOPPING=1"
        n.close()
    finally:
        sock.close()


def test_abstract_socket_address() -> None:
    name = f"marted-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    try:
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        assert n.watchdog()
        assert sock.recv(64) == b"WATCHDOG=1"
        n.close()
    finally:
        sock.close()


def test_outside_systemd_is_a_no_op() -> None:
    n = Notifier({})
    assert not n.enabled and n.watchdog_interval_s is None
    assert not n.ready() and not n.watchdog()


def test_watchdog_for_another_pid_is_ignored() -> None:
    n = Notifier({"NOTIFY_SOCKET": "/nonexistent", "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"})
    assert n.watchdog_interval_s is None
    assert not n.watchdog()  # the socket does not exist: False, no exception
