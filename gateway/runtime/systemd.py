"""systemd's notify protocol, in plain socket code: READY, WATCHDOG pings, STOPPING.

Under ``Type=notify`` systemd passes a datagram socket in ``NOTIFY_SOCKET`` (a path, or an
abstract name starting with ``@``) and, with ``WatchdogSec=``, the interval in
``WATCHDOG_USEC``. Outside systemd there is no socket and every call does nothing.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

log = logging.getLogger(__name__)


class Notifier:
    """Messages to the service manager; a no-op when not run by systemd."""

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        self.address = env.get("NOTIFY_SOCKET", "")
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        mine = not pid or pid == str(os.getpid())
        self.watchdog_s = int(usec) / 1e6 if usec.isdigit() and mine else None
        self.sent: list[str] = []  # what went out (health and tests read it)

    @property
    def enabled(self) -> bool:
        """True under systemd (a notify socket was given)."""
        return bool(self.address)

    def notify(self, message: str) -> bool:
        """Send ``message`` (``KEY=VALUE`` lines); False when it could not go."""
        if not self.address:
            return False
        target = "\0" + self.address[1:] if self.address.startswith("@") else self.address
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
                s.connect(target)
                s.sendall(message.encode())
        except OSError as exc:
            log.warning("systemd notify %s failed: %s", message.split("\n")[0], exc)
            return False
        self.sent.append(message)
        return True

    def ready(self, status: str = "") -> bool:
        """The gateway is up (drivers started, logger writing)."""
        return self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def watchdog(self) -> bool:
        """The gateway is alive and logging."""
        return self.notify("WATCHDOG=1")

    def stopping(self) -> bool:
        """The gateway is shutting down (sealing the log, draining the uplink)."""
        return self.notify("STOPPING=1")
