"""Segment bytes in NATS JetStream, so any receiver of a fleet can resume any car.

Each vehicle has a stream ``SEG_<vehicle>`` (file storage) on subjects
``sgseg.<vehicle>.<session>.<segment>``. An APPEND's new bytes become one or more
messages, each carrying its offset (``Sungate-Offset``) and end (``Sungate-End``) and the
message id ``<key>@<offset>``, which the server deduplicates. The PubAck comes after the
server stored the message; with ``sync_interval: always`` that means fsynced, which is what
an ACK to the car needs (docs/FLEET.md).

**One vehicle, one writer.** Every publish carries ``Nats-Expected-Last-Sequence``: the
stream's last sequence as this writer knows it. Taking a vehicle over publishes a lease
message (receiver, epoch) first, so an older writer's next publish is refused by the
server itself (:class:`Fenced`): there is no window between checking a lease and writing.

Sealed, verified segments are compacted: put whole into the object store bucket
``sungate-segments`` as ``<vehicle>/<key>``, then purged from the stream. A crash between
the two leaves both; the object wins and the purge is repeated next time.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import logging
import ssl
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import nats
import nats.errors
import nats.js.errors
import orjson
from nats.aio.client import Client
from nats.js import JetStreamContext, api
from nats.js.object_store import ObjectStore

from cloud.storage import OffsetError
from gateway.core.errors import ProtocolError
from gateway.uplink.protocol import check_id, check_segment

log = logging.getLogger(__name__)

BUCKET = "sungate-segments"
SUBJECT_ROOT = "sgseg"
LEASE_TOKEN = "_lease"  # not a session id: those start with a letter or digit
WRONG_LAST_SEQUENCE = 10071  # JetStream's error code for a failed expected-last-sequence
OP_TIMEOUT_S = 5.0  # every JetStream request is bounded; a dead server is an error, not a hang
CONNECT_TIMEOUT_S = 10.0  # a receiver that cannot reach NATS at start says so
PIECE_MARGIN = 4096  # room for headers under the server's max_payload

T = TypeVar("T")


class SegmentsUnavailable(OSError):
    """JetStream did not answer (down, restarting, or refused for a reason not ours)."""


class Fenced(ProtocolError):
    """Another receiver took the vehicle over: this writer may not write any more."""


def token(ident: str) -> str:
    """A vehicle or session id as one subject token (ids may hold dots; '~' they may not)."""
    return check_id(ident, "id").replace(".", "~")


def subject(vehicle: str, key: str) -> str:
    """The subject of segment ``key`` of ``vehicle``."""
    session, name = check_segment(key).split("/")
    return f"{SUBJECT_ROOT}.{token(vehicle)}.{token(session)}.{name.removesuffix('.mcap')}"


def stream_name(vehicle: str) -> str:
    """The stream of ``vehicle``'s segments."""
    return f"SEG_{token(vehicle)}"


def object_name(vehicle: str, key: str) -> str:
    """A sealed segment's name in the object store."""
    return f"{vehicle}/{check_segment(key)}"


def _key_of(subj: str) -> str | None:
    """The segment key of a stream subject (None for the lease subject)."""
    parts = subj.split(".")
    if len(parts) != 4 or parts[2] == LEASE_TOKEN:
        return None
    return f"{parts[2].replace('~', '.')}/{parts[3]}.mcap"


async def _bounded(what: str, op: Awaitable[T]) -> T:
    """``op`` within OP_TIMEOUT_S; NATS failures become SegmentsUnavailable."""
    try:
        async with asyncio.timeout(OP_TIMEOUT_S):
            return await op
    except nats.js.errors.APIError as exc:
        if exc.err_code == WRONG_LAST_SEQUENCE:
            raise  # the fence: the caller decides
        raise SegmentsUnavailable(f"JetStream: {what}: {exc}") from None
    except (nats.errors.Error, TimeoutError, ConnectionError) as exc:
        raise SegmentsUnavailable(f"JetStream: {what}: {type(exc).__name__}: {exc}") from None


@dataclass(frozen=True, slots=True)
class Lease:
    """Who holds a vehicle: the receiver that took it over last, and the epoch it took."""

    receiver: str
    epoch: int
    t_ns: int


class JetStreamSegments:
    """The fleet's segment store on one NATS connection."""

    def __init__(self, nc: Client, *, replicas: int = 1) -> None:
        self.nc = nc
        self.js: JetStreamContext = nc.jetstream(timeout=OP_TIMEOUT_S)
        self.replicas = replicas
        self._objects: ObjectStore | None = None
        self._streams: set[str] = set()

    @property
    def piece_bytes(self) -> int:
        """The most bytes one message carries (the server's max_payload, less headers)."""
        return max(4096, min(1 << 20, self.nc.max_payload - PIECE_MARGIN))

    async def objects(self) -> ObjectStore:
        """The bucket of sealed segments (made on first use)."""
        if self._objects is None:
            async def make() -> ObjectStore:
                try:
                    return await self.js.object_store(BUCKET)
                except nats.js.errors.BucketNotFoundError:
                    return await self.js.create_object_store(
                        BUCKET, storage=api.StorageType.FILE, replicas=self.replicas,
                        description="sealed sungate segments, byte-identical to the car's")
            self._objects = await _bounded("object store", make())
        return self._objects

    async def ensure_stream(self, vehicle: str) -> str:
        """The vehicle's stream, made when it does not exist; its name."""
        name = stream_name(vehicle)
        if name in self._streams:
            return name
        cfg = api.StreamConfig(
            name=name, subjects=[f"{SUBJECT_ROOT}.{token(vehicle)}.>"],
            storage=api.StorageType.FILE, num_replicas=self.replicas,
            duplicate_window=120.0, discard=api.DiscardPolicy.NEW, allow_direct=True,
            description=f"segment bytes of vehicle {vehicle} not yet sealed")

        async def make() -> None:
            try:
                await self.js.stream_info(name)
            except nats.js.errors.NotFoundError:
                try:
                    await self.js.add_stream(cfg)
                except nats.js.errors.BadRequestError:  # another receiver made it first
                    await self.js.stream_info(name)
        await _bounded(f"stream {name}", make())
        self._streams.add(name)
        return name

    def vehicle(self, vehicle: str) -> VehicleSegments:
        """One vehicle's segments as seen by this receiver (a writer once it took over)."""
        return VehicleSegments(self, check_id(vehicle, "vehicle id"))

    async def vehicles(self) -> list[str]:
        """Vehicles with a stream or sealed segments."""
        out: set[str] = set()

        async def names() -> None:
            for info in await self.js.streams_info():
                n = info.config.name or ""
                if n.startswith("SEG_"):
                    out.add(n[4:].replace("~", "."))
            store = await self.objects()
            try:
                for obj in await store.list():
                    if obj.name and "/" in obj.name and not obj.deleted:
                        out.add(obj.name.split("/", 1)[0])
            except nats.js.errors.NotFoundError:
                pass
        await _bounded("list vehicles", names())
        return sorted(out)


class VehicleSegments:
    """Reads, appends (fenced) and compacts one vehicle's segments."""

    def __init__(self, store: JetStreamSegments, vehicle: str) -> None:
        self.store = store
        self.vehicle = vehicle
        self.stream = stream_name(vehicle)
        self.lease: Lease | None = None  # held by this writer since take_over
        self._last_seq = 0
        self._lengths: dict[str, int] = {}  # key -> durable length, valid while we hold it

    # -- the lease ---------------------------------------------------------------------

    async def holder(self) -> Lease | None:
        """The last lease taken on this vehicle (None: never)."""
        await self.store.ensure_stream(self.vehicle)

        async def last() -> Lease | None:
            try:
                msg = await self.store.js.get_last_msg(self.stream, self._lease_subject)
            except nats.js.errors.NotFoundError:
                return None
            d = orjson.loads(msg.data or b"{}")
            return Lease(str(d.get("receiver", "")), int(d.get("epoch", 0)),
                         int(d.get("t_ns", 0)))
        return await _bounded("lease", last())

    @property
    def _lease_subject(self) -> str:
        return f"{SUBJECT_ROOT}.{token(self.vehicle)}.{LEASE_TOKEN}"

    async def take_over(self, receiver: str) -> Lease:
        """Become the vehicle's only writer: publish a lease with the next epoch, fenced on
        the stream's last sequence (retried while others race)."""
        await self.store.ensure_stream(self.vehicle)
        js = self.store.js
        for _ in range(20):
            info = await _bounded("stream info", js.stream_info(self.stream))
            last_seq = int(info.state.last_seq or 0)
            held = await self.holder()
            lease = Lease(receiver, (held.epoch if held else 0) + 1, time.time_ns())
            body = orjson.dumps({"receiver": lease.receiver, "epoch": lease.epoch,
                                 "t_ns": lease.t_ns})
            try:
                ack = await _bounded("lease", js.publish(
                    self._lease_subject, body, stream=self.stream,
                    headers={"Nats-Expected-Last-Sequence": str(last_seq)}))
            except nats.js.errors.APIError:  # the wrong last sequence: someone raced us
                await asyncio.sleep(0.01)
                continue
            self._last_seq = ack.seq
            self.lease = lease
            self._lengths.clear()
            with contextlib.suppress(SegmentsUnavailable):  # older leases are history
                await _bounded("lease purge", js.purge_stream(
                    self.stream, subject=self._lease_subject, keep=1))
            return lease
        raise SegmentsUnavailable(f"vehicle {self.vehicle}: could not take the lease "
                                  "(other receivers keep racing for it)")

    async def _still_ours(self) -> bool:
        """After a refused publish: is the lease still ours (our own late publish moved the
        sequence), or did another receiver take over?"""
        held = await self.holder()
        return held is not None and self.lease is not None and held == self.lease

    # -- reading ----------------------------------------------------------------------

    async def sealed_length(self, key: str) -> int | None:
        """The size of ``key`` in the object store (None: not compacted)."""
        objects = await self.store.objects()

        async def size() -> int | None:
            try:
                info = await objects.get_info(object_name(self.vehicle, key))
            except nats.js.errors.ObjectNotFoundError:
                return None
            except nats.js.errors.NotFoundError:
                return None
            return None if info.deleted else int(info.size or 0)
        return await _bounded("object info", size())

    async def length(self, key: str) -> int:
        """Durable length of ``key`` (0 when absent): the object's, else the end of the last
        message on its subject."""
        known = self._lengths.get(key)
        if known is not None:
            return known
        await self.store.ensure_stream(self.vehicle)
        sealed = await self.sealed_length(key)
        if sealed is not None:
            n = sealed
        else:
            async def last_end() -> int:
                try:
                    msg = await self.store.js.get_last_msg(self.stream,
                                                           subject(self.vehicle, key))
                except nats.js.errors.NotFoundError:
                    return 0
                return int((msg.headers or {}).get("Sungate-End", 0))
            n = await _bounded("last message", last_end())
        if self.lease is not None:
            self._lengths[key] = n
        return n

    async def keys(self) -> dict[str, int]:
        """Every segment of the vehicle (in the stream or sealed) with its length."""
        await self.store.ensure_stream(self.vehicle)
        out: dict[str, int] = {}
        info = await _bounded("stream info", self.store.js.stream_info(
            self.stream, subjects_filter=f"{SUBJECT_ROOT}.{token(self.vehicle)}.>"))
        for subj in (info.state.subjects or {}):
            key = _key_of(subj)
            if key is not None:
                out[key] = 0
        objects = await self.store.objects()

        async def listed() -> list[Any]:
            try:
                return list(await objects.list())
            except nats.js.errors.NotFoundError:
                return []
        for obj in await _bounded("object list", listed()):
            name = obj.name or ""
            if name.startswith(self.vehicle + "/") and not obj.deleted:
                out[name.split("/", 1)[1]] = 0
        for key in list(out):
            out[key] = await self.length(key)
        return dict(sorted(out.items()))

    async def read(self, key: str, start: int = 0, end: int | None = None) -> bytes:
        """Bytes ``[start, end)`` of ``key`` (to its durable length when ``end`` is None)."""
        objects = await self.store.objects()

        async def sealed() -> bytes | None:
            try:
                res = await objects.get(object_name(self.vehicle, key))
            except (nats.js.errors.ObjectNotFoundError, nats.js.errors.NotFoundError):
                return None
            return bytes(res.data or b"")
        whole = await _bounded("object get", sealed())
        if whole is not None:
            return whole[start:end]
        await self.store.ensure_stream(self.vehicle)
        subj = subject(self.vehicle, key)
        parts: list[bytes] = []
        have, seq = 0, 1
        while end is None or have < end:
            async def nxt(seq: int = seq) -> Any:
                try:
                    return await self.store.js.get_msg(self.stream, seq, subject=subj,
                                                       next=True)
                except nats.js.errors.NotFoundError:
                    return None
            msg = await _bounded("read", nxt())
            if msg is None:
                break
            seq = int(msg.seq) + 1
            off = int((msg.headers or {}).get("Sungate-Offset", -1))
            data = bytes(msg.data or b"")
            if off > have:
                raise SegmentsUnavailable(f"{self.vehicle}/{key}: a gap in the stream at "
                                          f"{have} B (next message at {off} B)")
            if off + len(data) > have:
                parts.append(data[have - off:])
                have = off + len(data)
        blob = b"".join(parts)
        return blob[start:end]

    # -- writing ----------------------------------------------------------------------

    async def append(self, key: str, offset: int, data: bytes) -> tuple[int, int]:
        """Store ``data`` at ``offset`` (fenced by the lease); (durable length, new bytes).
        Accepted at the current length, or overlapping bytes equal to what is stored."""
        if self.lease is None:
            raise Fenced(f"vehicle {self.vehicle}: not taken over by this receiver")
        current = await self.length(key)
        if offset > current:
            raise OffsetError(f"{key}: APPEND at offset {offset} but the cloud holds "
                              f"{current} B (gap)")
        overlap = min(current - offset, len(data))
        if overlap:
            stored = await self.read(key, offset, offset + overlap)
            if stored != data[:overlap]:
                raise OffsetError(f"{key}: APPEND at offset {offset} differs from the "
                                  f"{overlap} B the cloud already holds there")
        tail = data[overlap:]
        piece = self.store.piece_bytes
        pos = 0
        while pos < len(tail):  # a failure forgets the length: it is read again
            chunk = tail[pos:pos + piece]
            await self._publish(key, current + pos, chunk)
            pos += len(chunk)
            self._lengths[key] = current + pos
        return current + len(tail), len(tail)

    async def _publish(self, key: str, offset: int, chunk: bytes) -> None:
        """One fenced message; retried once when the refusal was our own late publish."""
        js = self.store.js
        for attempt in range(2):
            headers = {"Nats-Msg-Id": f"{key}@{offset}",
                       "Nats-Expected-Last-Sequence": str(self._last_seq),
                       "Sungate-Offset": str(offset), "Sungate-End": str(offset + len(chunk))}
            try:
                ack = await _bounded("publish", js.publish(
                    subject(self.vehicle, key), chunk, stream=self.stream, headers=headers))
            except nats.js.errors.APIError:  # the wrong last sequence
                if attempt == 0 and await self._still_ours():
                    info = await _bounded("stream info", js.stream_info(self.stream))
                    self._last_seq = int(info.state.last_seq or 0)
                    self._lengths.pop(key, None)
                    if await self.length(key) != offset:  # our late message was this one
                        raise SegmentsUnavailable(
                            f"{key}: the stream moved under this writer; retry") from None
                    continue
                self.lease = None
                raise Fenced(f"vehicle {self.vehicle}: another receiver took it over; this "
                             "connection may not write any more") from None
            except (SegmentsUnavailable, Fenced):
                self._lengths.pop(key, None)  # a late delivery may still store it
                raise
            if not ack.duplicate:
                self._last_seq = ack.seq
            return

    async def verify(self, key: str, length: int, sha256: str) -> str:
        """"" when the stored bytes have exactly this length and digest, else the reason."""
        current = await self.length(key)
        if current != length:
            return f"length mismatch: cloud holds {current} B, seal says {length} B"
        digest = hashlib.sha256(await self.read(key)).hexdigest()
        if digest != sha256:
            return f"sha256 mismatch: cloud copy is {digest}"
        return ""

    async def compact(self, key: str) -> None:
        """A verified sealed segment: put whole into the object store, then purge it from
        the stream (idempotent)."""
        if await self.sealed_length(key) is None:
            data = await self.read(key)
            objects = await self.store.objects()
            await _bounded("object put", objects.put(object_name(self.vehicle, key), data))
        await _bounded("purge", self.store.js.purge_stream(
            self.stream, subject=subject(self.vehicle, key)))


def tls_context(ca_file: Path | None = None, cert_file: Path | None = None,
                key_file: Path | None = None) -> ssl.SSLContext:
    """The client TLS context for ``tls://`` servers: the system's CAs or ``ca_file``,
    and a client certificate when the cluster asks for one (mTLS)."""
    ctx = ssl.create_default_context(cafile=str(ca_file) if ca_file else None)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    if cert_file is not None:
        ctx.load_cert_chain(str(cert_file), str(key_file) if key_file else None)
    return ctx


async def connect(url: str, *, name: str, on_state: Callable[[str], None] | None = None,
                  tls: ssl.SSLContext | None = None) -> Client:
    """A NATS connection that reconnects for ever (a receiver outlives server restarts);
    several URLs (comma-separated: the cluster's seeds) are tried in turn."""
    async def disconnected() -> None:
        if on_state:
            on_state("disconnected")

    async def reconnected() -> None:
        if on_state:
            on_state("reconnected")

    last = [0.0]

    async def error(exc: Exception) -> None:  # every failed reconnect: said once a minute
        now = time.monotonic()
        if now - last[0] >= 60.0:
            last[0] = now
            log.warning("NATS: %s (retrying)", exc)
    extra: dict[str, Any] = {"tls": tls} if tls is not None else {}
    try:
        async with asyncio.timeout(CONNECT_TIMEOUT_S):  # the first connect is bounded
            return await nats.connect(url.split(","), name=name, max_reconnect_attempts=-1,
                                      reconnect_time_wait=0.5, connect_timeout=5,
                                      allow_reconnect=True, disconnected_cb=disconnected,
                                      reconnected_cb=reconnected, error_cb=error,
                                      pending_size=8 * 1024 * 1024, **extra)
    except (nats.errors.Error, OSError, TimeoutError) as exc:
        raise SegmentsUnavailable(f"cannot connect to NATS at {url}: "
                                  f"{exc or type(exc).__name__}") from None
