"""The live stream's fan-out: each WebSocket client has a bounded queue of its own.

Publishing never waits: a record is put on every matching client's queue, and a client
whose queue is full (it reads slower than the cars write) is dropped with close code
4008, so one slow pit laptop never slows ingest or the other clients. Records arrive
here only once they are durable in the cloud and decoded.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from aiohttp import web

log = logging.getLogger(__name__)

CLOSE_TOO_SLOW = 4008
DEFAULT_QUEUE = 2000  # messages: several seconds of a car's records


@dataclass(eq=False)
class LiveClient:
    """One WebSocket subscriber: which vehicle and topics, and its queue."""

    ws: web.WebSocketResponse
    vehicle: str | None  # None: every vehicle
    topics: frozenset[str] | None  # None: every topic but raw device bytes
    queue: asyncio.Queue[str] = field(default_factory=lambda: asyncio.Queue(DEFAULT_QUEUE))
    transport: asyncio.BaseTransport | None = None  # aborted when a close cannot get out
    sent: int = 0
    dropped: bool = False

    def wants(self, topic: str) -> bool:
        """Does this client take records of ``topic``?"""
        if self.topics is None:
            return not topic.startswith("/raw/")
        return topic in self.topics

    async def pump(self) -> None:
        """Send queued messages until the socket closes."""
        ws, queue = self.ws, self.queue
        with contextlib.suppress(ConnectionError, RuntimeError):
            while not ws.closed:
                text = await queue.get()
                if self.dropped:
                    return
                await ws.send_str(text)
                self.sent += 1


class LiveHub:
    """Every live client; publish from the event loop thread."""

    def __init__(self, queue_size: int = DEFAULT_QUEUE) -> None:
        self.queue_size = queue_size
        self._clients: set[LiveClient] = set()
        self._watched: dict[str | None, int] = {}  # vehicle (None: all) -> clients
        self.dropped_clients = 0
        self.messages = 0
        self._tasks: set[asyncio.Task[Any]] = set()

    def client(self, ws: web.WebSocketResponse, vehicle: str | None,
               topics: frozenset[str] | None,
               transport: asyncio.BaseTransport | None = None) -> LiveClient:
        """A new subscriber, registered."""
        c = LiveClient(ws, vehicle, topics, asyncio.Queue(self.queue_size), transport)
        self._clients.add(c)
        self._watched[vehicle] = self._watched.get(vehicle, 0) + 1
        return c

    def remove(self, c: LiveClient) -> None:
        """Forget a subscriber (its socket closed)."""
        if c in self._clients:
            self._clients.discard(c)
            self._watched[c.vehicle] -= 1
            if not self._watched[c.vehicle]:
                del self._watched[c.vehicle]

    def __len__(self) -> int:
        return len(self._clients)

    def watching(self, vehicle: str) -> bool:
        """Is anyone subscribed to ``vehicle``'s records?"""
        return vehicle in self._watched or None in self._watched

    def publish(self, vehicle: str, items: Iterable[tuple[str, bytes]]) -> None:
        """Queue (topic, JSON message) pairs of ``vehicle`` for every matching client."""
        targets = [c for c in self._clients
                   if not c.dropped and (c.vehicle is None or c.vehicle == vehicle)]
        if not targets:
            return
        for topic, message in items:
            text: str | None = None
            for c in targets:
                if c.dropped or not c.wants(topic):
                    continue
                if text is None:
                    text = message.decode("utf-8")
                    self.messages += 1
                try:
                    c.queue.put_nowait(text)
                except asyncio.QueueFull:
                    self._drop(c)

    def _drop(self, c: LiveClient) -> None:
        """Close a client that cannot keep up; its queue goes with it."""
        c.dropped = True
        self.dropped_clients += 1
        log.warning("live client dropped: %d messages queued and unread", c.queue.qsize())
        task = asyncio.get_running_loop().create_task(self._close(c))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    @staticmethod
    async def _close(c: LiveClient) -> None:
        while not c.queue.empty():  # the memory goes now, not when the peer reads
            c.queue.get_nowait()
        try:
            await asyncio.wait_for(c.ws.close(code=CLOSE_TOO_SLOW,
                                              message=b"client too slow: queue full"), 2)
        except (TimeoutError, ConnectionError, RuntimeError):
            if c.transport is not None:  # its buffers are full: the close frame is stuck
                c.transport.abort()

    async def close(self) -> None:
        """Close every client (the receiver stops)."""
        for c in list(self._clients):
            with contextlib.suppress(Exception):
                await asyncio.wait_for(c.ws.close(code=1001, message=b"receiver stopping"), 2)
