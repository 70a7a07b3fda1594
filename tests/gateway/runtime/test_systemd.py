"""The notify protocol against a real datagram socket, as systemd binds it."""

from __future__ import annotations

import os
import socket
from pathlib import Path

from gateway.runtime.systemd import Notifier


def _bound(path: Path) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.settimeout(2.0)
    return s


def test_ready_watchdog_stopping_reach_the_socket(tmp_path: Path):
    sock = _bound(tmp_path / "notify")
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "notify"), "WATCHDOG_USEC": "4000000"})
    assert n.enabled and n.watchdog_s == 4.0
    assert n.ready("2 devices") and n.watchdog() and n.stopping()
    got = [sock.recv(4096).decode() for _ in range(3)]
    assert got == ["READY=1\nSTATUS=2 devices", "WATCHDOG=1", "STOPPING=1"]
    sock.close()


def test_an_abstract_socket_name_works():
    name = f"sungate-test-{os.getpid()}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    s.settimeout(2.0)
    assert Notifier({"NOTIFY_SOCKET": "@" + name}).ready()
    assert s.recv(100) == b"READY=1"
    s.close()


def test_outside_systemd_nothing_is_sent_and_nothing_fails(tmp_path: Path):
    n = Notifier({})
    assert not n.enabled and n.watchdog_s is None and not n.ready() and n.sent == []
    gone = Notifier({"NOTIFY_SOCKET": str(tmp_path / "nobody")})
    assert not gone.ready()  # a socket nobody listens on: a warning, no exception


def test_a_watchdog_meant_for_another_process_is_not_ours():
    assert Notifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "1000",
                     "WATCHDOG_PID": "1"}).watchdog_s is None
