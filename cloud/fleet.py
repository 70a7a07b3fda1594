"""A receiver's part in a fleet: segment bytes in JetStream, live records over NATS, and
the local cache the decoder reads.

With ``--db``/``--nats`` a receiver keeps nothing another receiver would need: bytes are
in JetStream (:mod:`cloud.segments_js`), catalog, commands, series and alerts in
PostgreSQL. What it keeps locally is a cache of the segments it decodes (the decoder
follows files); it is wiped at start and rebuilt from JetStream when a car is taken over.
Live records go out on ``sungate.<vehicle>.<topic>`` and come back to every receiver's
hub, so a browser on receiver B sees a car connected to A.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import re
import shutil
import ssl
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import psycopg
from nats.aio.client import Client
from nats.aio.msg import Msg

from cloud.segments_js import JetStreamSegments, SegmentsUnavailable, VehicleSegments, connect
from gateway.uplink.protocol import check_id, check_segment

log = logging.getLogger(__name__)

CACHE_NAME = ".fleet-cache"  # under --data; no vehicle id starts with a dot
LIVE_ROOT = "sungate"
_BAD_TOKEN = re.compile(r"[^A-Za-z0-9_\-~]")


def live_subject(vehicle: str, topic: str) -> str:
    """``sungate.<vehicle>.<topic>``: the topic's path segments become subject tokens
    (ids keep their dots as '~'; other characters a subject cannot hold become '_')."""
    parts = [_BAD_TOKEN.sub("_", t) or "_" for t in topic.strip("/").split("/")] or ["_"]
    return ".".join([LIVE_ROOT, check_id(vehicle, "vehicle id").replace(".", "~"), *parts])


class SegmentCache:
    """Plain copies of segments for the decoder and for serving files (not durable: the
    truth is JetStream; a copy out of step is rewritten from it)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def wipe(self) -> None:
        """Start empty (what a killed receiver left may be torn)."""
        shutil.rmtree(self.root, ignore_errors=True)
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, vehicle: str, key: str) -> Path:
        """Where ``key`` of ``vehicle`` is cached (the data directory's layout)."""
        session, name = check_segment(key).split("/")
        return self.root / check_id(vehicle, "vehicle id") / session / name

    def length(self, vehicle: str, key: str) -> int:
        """Bytes cached (0 when absent)."""
        try:
            return self.path(vehicle, key).stat().st_size
        except FileNotFoundError:
            return 0

    def put(self, vehicle: str, key: str, offset: int, data: bytes) -> bool:
        """Write ``data`` at ``offset`` when the copy ends there; False when it does not
        (the caller rewrites it whole)."""
        path = self.path(vehicle, key)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "ab") as f:
            if f.tell() != offset:
                return False
            f.write(data)
        return True

    def replace(self, vehicle: str, key: str, data: bytes) -> Path:
        """The whole copy of ``key`` (written beside it, then renamed into place)."""
        path = self.path(vehicle, key)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_bytes(data)
        tmp.replace(path)
        return path


class FleetLink:
    """The receiver's NATS connection: the segment store and the live fan-out."""

    def __init__(self, url: str, receiver_id: str, cache_root: Path, *,
                 replicas: int = 1, tls: ssl.SSLContext | None = None) -> None:
        self.url = url
        self.tls = tls
        self.receiver_id = receiver_id
        self.replicas = replicas
        self.cache = SegmentCache(cache_root)
        self.nc: Client | None = None
        self.segments: JetStreamSegments | None = None
        self.connected = False
        self.live_in = 0  # live messages received from NATS
        self.live_out = 0
        self.live_errors = 0
        self._pending: set[asyncio.Task[None]] = set()

    async def start(self, on_live: Callable[[str, str, bytes], None]) -> None:
        """Connect (reconnecting for ever after this) and subscribe to every car's live
        subjects; ``on_live(vehicle, topic, json)`` feeds the hub."""
        self.cache.wipe()

        def state(what: str) -> None:
            self.connected = what == "reconnected"
            log.warning("NATS %s (%s)", what, self.url)
        self.nc = await connect(self.url, name=self.receiver_id, on_state=state, tls=self.tls)
        self.connected = True
        self.segments = JetStreamSegments(self.nc, replicas=self.replicas)

        async def deliver(msg: Msg) -> None:
            headers = msg.headers or {}
            vehicle, topic = headers.get("Sungate-Vehicle"), headers.get("Sungate-Topic")
            if not vehicle or not topic:
                self.live_errors += 1
                return
            self.live_in += 1
            on_live(vehicle, topic, msg.data)
        await self.nc.subscribe(f"{LIVE_ROOT}.>", cb=deliver, pending_msgs_limit=200_000)
        await self.segments.objects()  # the bucket exists before the first seal

    async def stop(self) -> None:
        """Close the connection (pending publishes are flushed first)."""
        if self.nc is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self.nc.drain(), 5)
            with contextlib.suppress(Exception):
                await self.nc.close()

    def health(self) -> dict[str, Any]:
        """This receiver's part of the fleet, for ``/api/v1/health``."""
        return {"receiver": self.receiver_id, "nats_connected": self.connected,
                "live_in": self.live_in, "live_out": self.live_out,
                "live_errors": self.live_errors}

    async def take_over(self, vehicle: str) -> VehicleSegments:
        """The vehicle's segments with this receiver as their only writer."""
        assert self.segments is not None
        segs = self.segments.vehicle(vehicle)
        lease = await segs.take_over(self.receiver_id)
        log.info("vehicle %s: lease epoch %d taken by %s", vehicle, lease.epoch,
                 self.receiver_id)
        return segs

    def reader(self, vehicle: str) -> VehicleSegments:
        """Read-only access to a vehicle's segments (no lease)."""
        assert self.segments is not None
        return self.segments.vehicle(vehicle)

    async def cache_to(self, segs: VehicleSegments, key: str, length: int) -> None:
        """Make the cached copy of ``key`` hold its first ``length`` bytes."""
        vehicle = segs.vehicle
        have = await asyncio.to_thread(self.cache.length, vehicle, key)
        if have == length:
            return
        data = await segs.read(key, 0, length)
        await asyncio.to_thread(self.cache.replace, vehicle, key, data)

    async def cached_file(self, vehicle: str, key: str) -> Path | None:
        """A file holding every durable byte of ``key`` (fetched from JetStream when the
        cache is behind); None when the segment does not exist."""
        segs = self.reader(vehicle)
        length = await segs.length(key)
        if length == 0:
            return None
        served = self.cache.root / ".served"
        copy = SegmentCache(served)
        if await asyncio.to_thread(copy.length, vehicle, key) != length:
            data = await segs.read(key, 0, length)
            await asyncio.to_thread(copy.replace, vehicle, key, data)
        return copy.path(vehicle, key)

    def publish_live(self, vehicle: str, items: Sequence[tuple[str, bytes]]) -> None:
        """Records decoded here, out to every receiver (best effort, as live is: the
        stored series are the record)."""
        if self.nc is None or self.nc.is_closed or not items:
            return
        task = asyncio.get_running_loop().create_task(self._send(vehicle, list(items)))
        self._pending.add(task)
        task.add_done_callback(self._pending.discard)

    async def _send(self, vehicle: str, items: list[tuple[str, bytes]]) -> None:
        assert self.nc is not None
        for topic, body in items:
            try:
                await self.nc.publish(live_subject(vehicle, topic), body, headers={
                    "Sungate-Vehicle": vehicle, "Sungate-Topic": topic})
                self.live_out += 1
            except Exception as exc:  # reconnecting with a full buffer, closed
                self.live_errors += 1
                log.debug("live publish failed: %s", exc)
                return


class UpkeepLeader:
    """Which receiver of a fleet runs the fleet-wide upkeep (the offline rule, retention):
    the one holding a PostgreSQL session advisory lock, so an alert is raised once, not
    once per receiver. The lock goes with its connection: a dead leader is replaced at
    the next tick."""

    LOCK_ID = 7400219  # not the schema (7400211) nor the partitions (7400212) lock

    def __init__(self, url: str) -> None:
        self.url = url
        self._db: psycopg.Connection[Any] | None = None

    def held(self) -> bool:
        """Try (again) to be the leader; True while this receiver is (a thread)."""
        try:
            if self._db is None or self._db.closed or self._db.broken:
                self._db = psycopg.connect(self.url, autocommit=True, connect_timeout=5)
                self._leader = False
            if not self._leader:
                row = self._db.execute("SELECT pg_try_advisory_lock(%s)",
                                       (self.LOCK_ID,)).fetchone()
                self._leader = bool(row and row[0])
            else:
                self._db.execute("SELECT 1")  # still connected, so still holding it
            return self._leader
        except psycopg.Error as exc:
            log.info("upkeep leadership unknown (%s): not leading", exc)
            self.close()
            return False

    def close(self) -> None:
        """Give the lock back (closing the connection)."""
        if self._db is not None:
            with contextlib.suppress(Exception):
                self._db.close()
        self._db = None
        self._leader = False

    _leader = False


__all__ = ["CACHE_NAME", "FleetLink", "SegmentCache", "SegmentsUnavailable", "UpkeepLeader",
           "live_subject"]
