"""The uplink to several destinations at once (e.g. the chase car's receiver and the cloud).

Each destination is an :class:`gateway.uplink.client.UplinkClient` of its own: its own
thread and event loop, session, acked offsets, backlog, backoff and confirmation markers,
so one that is down or black-holed never stalls another. :class:`Uplinks` gives them the
one client's API the runtime uses (start, notify, drain, stop, status).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from gateway.mcaplog.sink import SegmentState
from gateway.uplink.client import UplinkClient


@dataclass
class Uplinks:
    """Every destination's client, in the configured order; ``required``: the names
    retention waits for (and ``drain`` answers for)."""

    clients: Sequence[UplinkClient]
    required: frozenset[str]

    def __post_init__(self) -> None:
        if not self.clients:
            raise ValueError("Uplinks needs at least one destination")

    def start(self) -> None:
        """Start every destination's thread."""
        for c in self.clients:
            c.start()

    def notify(self, state: SegmentState | None = None) -> None:
        """New durable bytes: every destination ships them now."""
        for c in self.clients:
            c.notify(state)

    def drain(self, timeout_s: float, poll_s: float = 0.1) -> bool:
        """Ship what is left, up to ``timeout_s``; True when every required destination
        confirmed everything. The wait ends early once the required ones are done and
        every other one is done too or not connected (a chase car out of range is not
        waited for; one in range gets the rest of the time)."""
        for c in self.clients:
            c.begin_drain()
        end = time.monotonic() + timeout_s
        while True:
            if all(c.shipped_everything or (c.name not in self.required and not c.connected)
                   for c in self.clients):
                break
            left = end - time.monotonic()
            if left <= 0:
                break
            time.sleep(min(poll_s, left))
            self.notify()
        return self.shipped_required

    def stop(self, timeout_s: float = 5.0) -> None:
        """Close every connection and end the threads (together: one dead link does not
        hold the others' stop back)."""
        for c in self.clients:
            c.request_stop()
        for c in self.clients:
            c.stop(timeout_s)

    @property
    def shipped_required(self) -> bool:
        """Every required destination confirmed every segment it knows."""
        return all(c.shipped_everything for c in self.clients if c.name in self.required)

    @property
    def shipped_everything(self) -> bool:
        """Every destination confirmed every segment it knows."""
        return all(c.shipped_everything for c in self.clients)

    def client(self, name: str) -> UplinkClient:
        """The client of destination ``name`` (KeyError when there is none)."""
        for c in self.clients:
            if c.name == name:
                return c
        raise KeyError(name)

    def status(self) -> dict[str, Any]:
        """The ``uplink`` section of ``/gateway/health``: the first destination's fields at
        the top (as with one destination), and with several, ``destinations``: each one's,
        named by ``destination``, with ``required``."""
        first = self.clients[0].status()
        if len(self.clients) == 1:
            return first
        first["destinations"] = [{**c.status(), "required": c.name in self.required}
                                 for c in self.clients]
        return first
