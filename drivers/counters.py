"""Per-device health counters: what a driver saw, dropped and survived, and what it says.

A device in trouble (cannot be opened, or open but silent) is a WARNING naming the
device, where it is and why: at once, then at most every :data:`TROUBLE_REPEAT_S` while it
lasts, and one line when it recovers, so the first hour on a real car shows what is
wrong at the default log level without flooding it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger("sungate.devices")

TROUBLE_REPEAT_S = 60.0  # host seconds between two warnings of one lasting trouble


@dataclass(slots=True)
class Gap:
    """A span without a connected device (unplug, stall, reopen)."""

    start_ns: int
    end_ns: int | None = None


@dataclass
class DeviceCounters:
    """Counters one driver thread updates; :meth:`snapshot` is safe from other threads."""

    device: str
    frames: int = 0
    records: int = 0
    errors: Counter[str] = field(default_factory=Counter)
    skipped_bytes: int = 0
    reconnects: int = 0
    drops: int = 0
    connected: bool = False
    gaps: list[Gap] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)
    monotonic: Callable[[], float] = field(default=time.monotonic, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _trouble_since: float | None = field(default=None, repr=False)
    _trouble_said: float = field(default=0.0, repr=False)
    _trouble_times: int = field(default=0, repr=False)

    def trouble(self, reason: str) -> None:
        """The device cannot be used now (``reason`` names where and why): warn at once,
        then at most every :data:`TROUBLE_REPEAT_S` while it lasts."""
        now = self.monotonic()
        if self._trouble_since is None:
            self._trouble_since, self._trouble_said, self._trouble_times = now, now, 1
            log.warning("%s: %s", self.device, reason)
            return
        self._trouble_times += 1
        if now - self._trouble_said >= TROUBLE_REPEAT_S:
            self._trouble_said = now
            log.warning("%s: %s (for %.0f s now, %d times)", self.device, reason,
                        now - self._trouble_since, self._trouble_times)

    def fine(self, what: str = "recovered") -> None:
        """The device works (again): one line when it had been in trouble."""
        if self._trouble_since is None:
            return
        log.warning("%s: %s after %.1f s", self.device, what,
                    self.monotonic() - self._trouble_since)
        self._trouble_since = None

    def stall(self, reason: str) -> None:
        """Open but silent: flagged in health, counted once per stall, reported."""
        if not self.extra.get("stalled"):
            self.extra["stalled"] = True  # visible in /gateway/health
            self.error("stall")
        self.trouble(reason)

    def unstall(self) -> None:
        """Data again after a stall."""
        if self.extra.get("stalled"):
            self.extra["stalled"] = False
            self.fine("data again")

    def error(self, kind: str, n: int = 1) -> None:
        """Count ``n`` errors of ``kind``."""
        with self._lock:
            self.errors[kind] += n

    def disconnected(self, t_ns: int) -> None:
        """The device went away at ``t_ns``: open a gap."""
        with self._lock:
            if self.connected:
                self.gaps.append(Gap(t_ns))
                del self.gaps[:-16]  # bounded: the last 16 gaps are enough for health
            self.connected = False

    def connected_at(self, t_ns: int, *, first: bool) -> None:
        """The device is (back) at ``t_ns``: close the open gap, count a reconnect."""
        with self._lock:
            if not first:
                self.reconnects += 1
            if self.gaps and self.gaps[-1].end_ns is None:
                self.gaps[-1].end_ns = t_ns
            self.connected = True

    def snapshot(self) -> dict[str, Any]:
        """A JSON-able copy for ``/gateway/health``."""
        with self._lock:
            last = self.gaps[-1] if self.gaps else None
            return {
                "frames": self.frames,
                "records": self.records,
                "errors": sum(self.errors.values()),
                "errors_by_kind": dict(self.errors),
                "skipped_bytes": self.skipped_bytes,
                "reconnects": self.reconnects,
                "drops": self.drops,
                "connected": self.connected,
                "gaps": len(self.gaps),
                "last_gap": None if last is None else {"start_ns": last.start_ns,
                                                       "end_ns": last.end_ns},
                **self.extra,
            }
