"""``sungate cloud serve``: the asyncio receiver that stores what cars ship, byte for byte.

One task per connection, a loop around the sans-IO
:class:`gateway.uplink.session.CloudSession`, which decides: nothing is accepted before an
authenticated HELLO; a new HELLO for a vehicle evicts its older connection, which then may
not write (a per-vehicle lock plus the session's ``evicted`` flag checked under it);
APPENDs are written and fsynced before the ACK; SEAL is checked against length and sha256.
With a protocol-2 car the APPENDs come through one zstd stream per connection (inflated
within ``max_frame``) and MCAP chunks as their content (APPEND_CODED, re-created exactly
or refused with ERROR ``coding``). Queued commands go out on connect and again until
answered or expired.

Once an APPEND is durable the segment is handed to the decode worker (:mod:`cloud.indexer`,
off the ACK path); what it stores feeds the live stream and the alerts. ``--http`` serves
the API (:mod:`cloud.api`) on aiohttp, on this event loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import socket
import ssl
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import orjson
import zstandard
from aiohttp import web

from cloud.alerts import AlertConfig, AlertEvent, OfflineAlerts, default_alerts
from cloud.api import Api, ApiSettings, lag_bytes
from cloud.auth import ApiTokens, RateLimit
from cloud.catalog import Catalog, CatalogStore
from cloud.catalog_pg import PgCatalog
from cloud.decode_worker import LOCK_WAIT_S, JobResult, take_lock
from cloud.decoded_pg import PostgresStore
from cloud.decoded_sqlite import SqliteStore
from cloud.decoded_store import DecodedStore
from cloud.fleet import CACHE_NAME, FleetLink, UpkeepLeader
from cloud.indexer import Indexer
from cloud.live import DEFAULT_QUEUE, LiveHub
from cloud.metrics import Snapshot, VehicleFigures, exposition, registry
from cloud.segments_js import Fenced, SegmentsUnavailable, VehicleSegments, tls_context
from cloud.storage import LimitError, OffsetError, VehicleStore
from cloud.tomlfile import read_toml
from gateway.core.errors import ConfigError, ProtocolError, ServiceUnavailable
from gateway.uplink import protocol as p
from gateway.uplink.session import (
    Admit,
    Answered,
    Close,
    CloudPolicy,
    CloudSession,
    Send,
    Store,
    Verify,
)
from gateway.uplink.stream import is_loopback, read_frame

log = logging.getLogger(__name__)

CATALOG_LAG_S = 1.0  # the catalog notes stored lengths at most this often per connection
TICK_S = 1.0  # the offline rule and the upkeep run this often
PRUNE_EVERY_S = 600.0
HTTP_IDLE_S = 5.0  # an idle or unfinished HTTP connection is closed after this long


def load_tokens(path: Path) -> dict[str, str]:
    """The ``[vehicles]`` table of a tokens TOML file: vehicle id → token."""
    data = read_toml(path)
    table = data.get("vehicles")
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: needs a [vehicles] table mapping vehicle id to token")
    out: dict[str, str] = {}
    for vehicle, token in table.items():
        if not p.ID_RE.fullmatch(vehicle):
            raise ConfigError(f"{path}: vehicles.{vehicle}: not a valid vehicle id")
        if not isinstance(token, str) or not token:
            raise ConfigError(f"{path}: vehicles.{vehicle}: the token must be a non-empty "
                              "string")
        out[vehicle] = token
    return out


@dataclass
class ReceiverConfig:
    """Where to listen and store, and the limits."""

    data_dir: Path
    host: str = "127.0.0.1"
    port: int = 0
    tls_cert: Path | None = None
    tls_key: Path | None = None
    tls_client_ca: Path | None = None  # accept client certificates issued by this CA
    tokens: Mapping[str, str] | None = None  # None: any valid vehicle id is accepted
    max_frame: int = p.DEFAULT_MAX_FRAME
    handshake_timeout_s: float = 10.0
    heartbeat_s: float = 20.0
    max_vehicle_bytes: int | None = None
    prompt: str = ""
    command_poll_s: float = 0.5
    command_resend_s: float = 10.0
    http_host: str | None = None
    http_port: int = 0
    server_name: str = "sungate-cloud"
    compression: bool = True  # accept the zstd stream and APPEND_CODED (protocol 2)
    decode: bool = True  # decode what arrives (the API, the live stream, the alerts)
    decode_workers: int = 1  # worker processes; vehicles are spread over them
    alerts: AlertConfig | None = field(default_factory=default_alerts)
    api_tokens: ApiTokens | None = None  # None: the HTTP port is loopback only
    http_rate: float = 50.0  # requests/s per caller (bursts of 4x)
    live_queue: int = DEFAULT_QUEUE  # messages a live client may fall behind before it is dropped
    decoded_retention_s: float | None = None  # series points older than this are dropped
    lap_gate: tuple[float, float, float] | None = None  # start/finish (lat, lon, radius_m)
    # the fleet (docs/FLEET.md): catalog, commands, series and alerts in PostgreSQL, segment
    # bytes and live fan-out in NATS JetStream; --data then only holds a local cache
    db_url: str | None = None
    nats_url: str | None = None
    receiver_id: str = ""  # this receiver's name in leases and the catalog
    nats_replicas: int = 1  # JetStream replicas of the segment streams (3 in production)
    nats_ca: Path | None = None  # CA of a tls:// NATS cluster (default: the system's)
    nats_cert: Path | None = None  # client certificate and key, when the cluster asks (mTLS)
    nats_key: Path | None = None

    @property
    def fleet(self) -> bool:
        """Shared state in PostgreSQL and JetStream (not the embedded --data)."""
        return self.db_url is not None or self.nats_url is not None


@dataclass
class _Conn:
    """One authenticated connection: its session and its socket."""

    session: CloudSession
    peer: str
    writer: asyncio.StreamWriter
    appended_bytes: int = 0
    recompressor: Any = None  # for APPEND_CODED; used under the vehicle lock only
    # the catalog's lengths lag the files (the truth) by at most CATALOG_LAG_S
    pending: list[Any] = field(default_factory=list)  # its unanswered commands, as polled
    commands_polled: asyncio.Event = field(default_factory=asyncio.Event)
    segments: VehicleSegments | None = None  # fleet: the vehicle's segments, leased to us

    @property
    def vehicle(self) -> str:
        """The vehicle this connection authenticated as."""
        return self.session.vehicle

    @property
    def evicted(self) -> bool:
        """A newer connection of the vehicle took over."""
        return self.session.evicted


class Receiver:
    """The receiver; run it on an asyncio loop (:meth:`start`, :meth:`stop`)."""

    def __init__(self, cfg: ReceiverConfig) -> None:
        self.cfg = cfg
        self.ssl_context()  # refuse plaintext off loopback before touching any state
        self._check_http()
        self.fleet: FleetLink | None = None
        if cfg.fleet:
            if not (cfg.db_url and cfg.nats_url):
                raise ConfigError("a fleet receiver needs both --db postgresql://... and "
                                  "--nats nats://... (or neither: everything in --data)")
            self.receiver_id = cfg.receiver_id or f"{socket.gethostname()}-{os.getpid()}"
            self.data_dir = cfg.data_dir / CACHE_NAME
            try:
                self.catalog: CatalogStore = PgCatalog(cfg.db_url)
                self.store: DecodedStore = PostgresStore(cfg.db_url)
            except ConnectionError as exc:  # said, not a traceback; systemd restarts us
                raise ServiceUnavailable(str(exc)) from None
            tls = None
            if cfg.nats_ca or cfg.nats_cert or cfg.nats_url.startswith("tls://"):
                try:
                    tls = tls_context(cfg.nats_ca, cfg.nats_cert, cfg.nats_key)
                except (OSError, ssl.SSLError) as exc:
                    raise ConfigError(f"NATS TLS files: cannot load: {exc}") from None
            self.fleet = FleetLink(cfg.nats_url, self.receiver_id, self.data_dir,
                                   replicas=cfg.nats_replicas, tls=tls)
            self.leader: UpkeepLeader | None = UpkeepLeader(cfg.db_url)
        else:
            self.receiver_id = cfg.receiver_id
            self.leader = None
            self.data_dir = cfg.data_dir
            self.catalog = Catalog(cfg.data_dir)
            self.store = SqliteStore(cfg.data_dir)
        self.hub = LiveHub(cfg.live_queue)
        # a fleet's live records go out to every receiver, watched here or not
        watching = (lambda vehicle: True) if self.fleet else self.hub.watching
        self.indexer = Indexer(self.data_dir, cfg.alerts, self._decoded, watching,
                               cfg.decode_workers, db_url=cfg.db_url)
        self._fleet_online: set[str] = set()  # online at any receiver, by the catalog
        self._due: dict[str, dict[str, int]] = {}  # vehicle -> key -> length to note
        self._catalog_down = ""  # why the last catalog write failed ("" = it works)
        self._catalog_t = 0.0  # monotonic time of the last note
        self._decode_lock: IO[Any] | None = None
        active = [(a.event.vehicle, a.event.rule) for a in self.store.active_alerts()]
        self.offline_alerts = OfflineAlerts(cfg.alerts, active) if cfg.alerts else None
        self.alerts_raised = 0
        self._snapshot = Snapshot()
        self._registry = registry(lambda: self._snapshot)
        self._runner: web.AppRunner | None = None
        self._http_port: int | None = None
        self.policy = CloudPolicy(cfg.tokens, cfg.server_name, cfg.max_frame, cfg.heartbeat_s,
                                  cfg.handshake_timeout_s, cfg.prompt, cfg.compression,
                                  cfg.command_resend_s)
        self._live: dict[str, _Conn] = {}
        self._locks: dict[str, asyncio.Lock] = {}
        self._stores: dict[str, VehicleStore] = {}
        self._server: asyncio.Server | None = None
        self._tasks: set[asyncio.Task[Any]] = set()
        self.rejections: list[str] = []  # logged reasons, for health and tests
        self.wire_bytes_in = 0  # frames received from cars, as on the wire
        self.data_bytes_in = 0  # segment bytes carried by their APPENDs

    # -- life cycle -----------------------------------------------------------------

    def ssl_context(self) -> ssl.SSLContext | None:
        """The server TLS context, or None for plaintext (loopback only)."""
        cfg = self.cfg
        if cfg.tls_cert is None and cfg.tls_key is None:
            if not is_loopback(cfg.host):
                raise ConfigError(f"refusing to listen in plaintext on {cfg.host}: give "
                                  "--tls-cert and --tls-key (plaintext only on loopback)")
            return None
        if cfg.tls_cert is None or cfg.tls_key is None:
            raise ConfigError("--tls-cert and --tls-key go together")
        ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
        ctx.minimum_version = ssl.TLSVersion.TLSv1_2
        try:
            ctx.load_cert_chain(str(cfg.tls_cert), str(cfg.tls_key))
        except (OSError, ssl.SSLError) as exc:
            raise ConfigError(f"{cfg.tls_cert}/{cfg.tls_key}: cannot load: {exc}") from None
        if cfg.tls_client_ca is not None:
            try:
                ctx.load_verify_locations(str(cfg.tls_client_ca))
            except (OSError, ssl.SSLError) as exc:
                raise ConfigError(f"{cfg.tls_client_ca}: cannot load: {exc}") from None
            ctx.verify_mode = ssl.CERT_OPTIONAL  # a car without a certificate uses its token
        return ctx

    def _check_http(self) -> None:
        """The API off loopback only with tokens and TLS (tokens never travel in clear)."""
        cfg = self.cfg
        if cfg.http_host is None or is_loopback(cfg.http_host):
            return
        if cfg.api_tokens is None:
            raise ConfigError(f"refusing to serve the API on {cfg.http_host} without "
                              "--api-tokens (without it the HTTP port is loopback only)")
        if cfg.tls_cert is None:
            raise ConfigError(f"refusing to serve the API on {cfg.http_host} in plaintext: "
                              "give --tls-cert and --tls-key")

    async def start(self) -> None:
        """Listen (and serve HTTP when configured); resume decoding where it stopped."""
        ctx = self.ssl_context()
        if self.fleet is not None:
            self.data_dir.mkdir(parents=True, exist_ok=True)
        if self.cfg.decode:
            try:  # a killed receiver's lock is gone with it
                self._decode_lock = take_lock(self.data_dir, LOCK_WAIT_S)
            except BlockingIOError:
                raise ConfigError(f"{self.cfg.data_dir}: another receiver decodes in this "
                                  "directory; give each its own --data") from None
        if self.fleet is not None:  # cars held by other receivers stay online
            await asyncio.to_thread(self.catalog.all_offline, self.receiver_id)
            try:
                await self.fleet.start(self._live_from_fleet)
            except SegmentsUnavailable as exc:
                raise ServiceUnavailable(str(exc)) from None
        else:
            self.catalog.all_offline()
        if self.cfg.decode and self.fleet is None:  # before any car connects
            n = self.indexer.resume(await asyncio.to_thread(self._undecoded),
                                    await asyncio.to_thread(self.store.all_progress))
            if n:
                log.info("decoding resumes in %d segments", n)
        self._server = await asyncio.start_server(
            self._handle, self.cfg.host, self.cfg.port, ssl=ctx,
            ssl_handshake_timeout=self.cfg.handshake_timeout_s if ctx else None)
        if self.cfg.http_host is not None:
            await self._start_http(ctx)
        self._spawn(self._ticker())
        self._spawn(self._catalog_writer())
        self._spawn(self._command_poller())
        log.info("cloud receiver on %s:%d (%s), %s", self.cfg.host, self.port,
                 "TLS" if ctx else "plaintext, loopback",
                 f"fleet member {self.receiver_id}" if self.fleet else
                 f"data in {self.cfg.data_dir}")

    @property
    def port(self) -> int:
        """The bound port."""
        assert self._server is not None
        return int(self._server.sockets[0].getsockname()[1])

    @property
    def http_port(self) -> int | None:
        """The bound HTTP port, when serving HTTP."""
        return self._http_port

    async def _start_http(self, ctx: ssl.SSLContext | None) -> None:
        cfg = self.cfg
        settings = ApiSettings(cfg.api_tokens, RateLimit(cfg.http_rate, 4 * cfg.http_rate),
                               lap_gate=cfg.lap_gate)
        # keepalive_timeout: an unfinished request (an HTTP/0.9 line, a client gone
        # quiet) would hold its connection for aiohttp's default of an hour
        self._runner = web.AppRunner(Api(self, settings).app(), access_log=None,
                                     handle_signals=False, shutdown_timeout=2.0,
                                     keepalive_timeout=HTTP_IDLE_S)
        await self._runner.setup()
        site = web.TCPSite(self._runner, cfg.http_host, cfg.http_port, ssl_context=ctx)
        await site.start()
        self._http_port = int(self._runner.addresses[0][1])
        log.info("cloud API on %s://%s:%d/api/v1/", "https" if ctx else "http",
                 cfg.http_host, self._http_port)

    def _spawn(self, coro: Any) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def stop(self) -> None:
        """Stop listening and close every connection."""
        if self._server is not None:
            self._server.close()
        await self.hub.close()
        if self._runner is not None:
            with contextlib.suppress(Exception):
                await self._runner.cleanup()
        for conn in list(self._live.values()):
            with contextlib.suppress(Exception):
                conn.writer.write(p.encode(p.Error("shutdown", "receiver stopping")))
            conn.writer.close()
        for task in list(self._tasks):
            task.cancel()
        if self._tasks:
            await asyncio.wait(self._tasks, timeout=5)
        with contextlib.suppress(Exception):
            await self._note_lengths()  # the last lengths
        await self.indexer.stop()
        if self.fleet is not None:
            await self.fleet.stop()
        if self.leader is not None:
            self.leader.close()
        if self._decode_lock is not None:
            self._decode_lock.close()
        self.store.close()
        self.catalog.close()

    def online(self) -> list[str]:
        """Vehicles connected now (in a fleet: to any receiver, as the catalog said at the
        last tick)."""
        return sorted(self._live.keys() | self._fleet_online)

    def _store(self, vehicle: str) -> VehicleStore:
        store = self._stores.get(vehicle)
        if store is None:
            store = self._stores[vehicle] = VehicleStore(
                self.cfg.data_dir, vehicle, max_bytes=self.cfg.max_vehicle_bytes)
        return store

    def _lock(self, vehicle: str) -> asyncio.Lock:
        return self._locks.setdefault(vehicle, asyncio.Lock())

    # -- one connection --------------------------------------------------------------

    async def _read(self, reader: asyncio.StreamReader, dec: p.FrameDecoder,
                    timeout_s: float) -> p.Message:
        before = dec.wire_bytes
        try:
            return await read_frame(reader, dec, timeout_s)
        finally:
            self.wire_bytes_in += dec.wire_bytes - before

    def _refuse(self, writer: asyncio.StreamWriter, peer: str, close: Close) -> None:
        """Send the session's refusal (an ERROR), counted for health; the caller closes."""
        if close.refusal is None:
            return
        log.warning("rejected %s: %s", peer, close.reason)
        self.rejections.append(close.reason)
        del self.rejections[:-100]
        with contextlib.suppress(Exception):
            writer.write(p.encode(close.refusal))

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
                      ) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._tasks.add(task)
        peername = writer.get_extra_info("peername")
        peer = f"{peername[0]}:{peername[1]}" if peername else "?"
        session = CloudSession(self.policy, writer.get_extra_info("peercert"))
        conn: _Conn | None = None
        helpers: list[asyncio.Task[Any]] = []
        dec = p.FrameDecoder(self.cfg.max_frame)
        try:
            try:
                hello = await self._read(reader, dec, self.cfg.handshake_timeout_s)
            except TimeoutError:
                self._refuse(writer, peer, session.timed_out(self.cfg.handshake_timeout_s))
                return
            except ProtocolError as exc:
                self._refuse(writer, peer, session.frame_error(exc))
                return
            actions = session.receive(hello, time.time_ns())
            if not isinstance(actions[0], Admit):
                for a in actions:
                    if isinstance(a, Close):
                        self._refuse(writer, peer, a)
                return
            conn = _Conn(session, peer, writer)
            await self._admit(conn, actions[0].hello, dec)
            helpers = [asyncio.create_task(self._pinger(conn)),
                       asyncio.create_task(self._commander(conn))]
            await self._serve(conn, reader, dec)
        except (ConnectionError, asyncio.IncompleteReadError, ssl.SSLError, OSError) as exc:
            log.info("connection %s (%s) ended: %s", peer, conn.vehicle if conn else "-",
                     exc or type(exc).__name__)
        except asyncio.CancelledError:
            pass
        finally:
            for h in helpers:
                h.cancel()
            dec.close()  # its zstd contexts go now
            if conn is not None and self._live.get(conn.vehicle) is conn:
                del self._live[conn.vehicle]
                fenced = conn.segments is not None and conn.segments.lease is None
                if not fenced:  # a fenced one's car is online at another receiver
                    with contextlib.suppress(Exception):
                        await asyncio.to_thread(self.catalog.vehicle_seen, conn.vehicle,
                                                online=False, receiver=self.receiver_id)
            writer.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(writer.wait_closed(), 2)
            self._tasks.discard(task)

    async def _admit(self, conn: _Conn, hello: p.Hello, dec: p.FrameDecoder) -> None:
        """Evict an older connection of the vehicle; answer WELCOME; send the commands."""
        vehicle = conn.vehicle
        old = self._live.get(vehicle)
        self._live[vehicle] = conn
        if old is not None:
            close = old.session.evict()
            log.warning("vehicle %s: new connection from %s evicts %s", vehicle, conn.peer,
                        old.peer)
            with contextlib.suppress(Exception):
                assert close.refusal is not None
                old.writer.write(p.encode(close.refusal))
            old.writer.close()
        async with self._lock(vehicle):  # an evicted connection's write finishes first
            if self.fleet is not None:
                complete, lengths = await self._take_over(conn, hello)
            else:
                store = self._store(vehicle)
                complete = self.catalog.complete_lengths(vehicle)
                # synced lengths; a key met first after a restart is fsynced (a thread)
                lengths = await asyncio.to_thread(
                    lambda: {o.segment: store.length(o.segment) for o in hello.segments})
        await asyncio.to_thread(self._seen, conn, hello, lengths)
        welcome = conn.session.welcome(lengths, complete)
        if conn.session.zstd:
            dec.enable_decompression()  # the car's next frame may be compressed
        await self._send(conn, welcome)
        log.info("vehicle %s connected from %s (%d segments offered)", vehicle, conn.peer,
                 len(hello.segments))

    def _seen(self, conn: _Conn, hello: p.Hello, lengths: Mapping[str, int]) -> None:
        """The catalog notes the connection and what the car offers (a thread)."""
        self.catalog.vehicle_seen(conn.vehicle, online=True, peer=conn.peer,
                                  software=hello.software, boot_id=hello.boot_id,
                                  receiver=self.receiver_id)
        for o in hello.segments:
            self.catalog.segment_update(conn.vehicle, o.segment, lengths[o.segment],
                                        offered=o.durable)

    async def _take_over(self, conn: _Conn, hello: p.Hello
                         ) -> tuple[dict[str, int], dict[str, int]]:
        """Fleet: lease the vehicle (fencing any older writer anywhere), read its lengths
        from JetStream, bring the decoder's cache up to them; (complete, lengths)."""
        assert self.fleet is not None
        vehicle = conn.vehicle
        conn.segments = segs = await self.fleet.take_over(vehicle)
        complete = await asyncio.to_thread(self.catalog.complete_lengths, vehicle)
        lengths = {o.segment: await segs.length(o.segment) for o in hello.segments}
        if self.cfg.decode:
            for key, n in lengths.items():
                await self.fleet.cache_to(segs, key, n)
                self.indexer.notify(vehicle, key, n)
            self._spawn(self._resume_decoding(segs, set(lengths)))
        return complete, lengths

    async def _resume_decoding(self, segs: VehicleSegments, offered: set[str]) -> None:
        """Fleet: segments of the vehicle that another receiver stored but did not finish
        decoding (it died) are decoded here (from JetStream, through the cache)."""
        assert self.fleet is not None
        try:
            rows = await asyncio.to_thread(self.catalog.segments, segs.vehicle)
            progress = await asyncio.to_thread(self.store.all_progress)
            for r in rows:
                key = r["segment"]
                done = progress.get((segs.vehicle, key))
                if key in offered or (done is not None and (done.done or done.error)):
                    continue
                n = await segs.length(key)
                if n and (done is None or done.offset < n):
                    await self.fleet.cache_to(segs, key, n)
                    self.indexer.notify(segs.vehicle, key, n)
        except (OSError, ProtocolError) as exc:
            log.warning("vehicle %s: resuming decoding failed: %s", segs.vehicle, exc)

    async def _send(self, conn: _Conn, msg: p.Message) -> None:
        conn.writer.write(p.encode(msg, max_frame=conn.session.peer_max_frame))
        async with asyncio.timeout(3 * self.cfg.heartbeat_s):  # (wait_for swallows cancels)
            await conn.writer.drain()

    async def _serve(self, conn: _Conn, reader: asyncio.StreamReader,
                     dec: p.FrameDecoder) -> None:
        idle_s = 3 * self.cfg.heartbeat_s
        store = self._store(conn.vehicle)
        session = conn.session
        while not session.evicted:
            try:
                msg = await self._read(reader, dec, idle_s)
            except TimeoutError:
                self._refuse(conn.writer, conn.peer, session.timed_out(idle_s))
                return
            except ProtocolError as exc:
                self._refuse(conn.writer, conn.peer, session.frame_error(exc))
                return
            for action in session.receive(msg, time.time_ns()):
                if isinstance(action, Store):
                    if not await self._append(conn, store, action.append):
                        return
                elif isinstance(action, Verify):
                    await self._seal(conn, store, action.seal)
                elif isinstance(action, Send):
                    await self._send(conn, action.message)
                elif isinstance(action, Answered):
                    result = action.result
                    if self.catalog.command_answered(conn.vehicle, result.id, result.ok,
                                                     dict(result.result)):
                        log.info("vehicle %s answered command %s: ok=%s %s", conn.vehicle,
                                 result.id, result.ok, json.dumps(dict(result.result))[:200])
                elif isinstance(action, Close):
                    if action.refusal is None:
                        log.info("%s", action.reason)
                    self._refuse(conn.writer, conn.peer, action)
                    return

    async def _append(self, conn: _Conn, store: VehicleStore,
                      msg: p.Append | p.AppendCoded) -> bool:
        """Store, fsync, then ACK; False when the connection must close."""
        async with self._lock(conn.vehicle):
            if conn.evicted:
                return False
            if self._catalog_down:  # no ACK while the catalog is down: back-pressure
                self._refuse(conn.writer, conn.peer, conn.session.refuse(
                    "shutdown", f"cloud catalog unavailable ({self._catalog_down}); retry"))
                return False
            try:
                if conn.segments is not None:
                    durable, written, carried = await self._fleet_append(conn, msg)
                else:
                    durable, written, carried = await asyncio.to_thread(
                        self._store_append, conn, store, msg)
                self.data_bytes_in += carried
                if written:
                    conn.appended_bytes += written
                    self._due.setdefault(conn.vehicle, {})[msg.segment] = durable
                    if time.monotonic() - self._catalog_t >= CATALOG_LAG_S:
                        await self._note_lengths()  # else the writer does, within 1 s
            except Fenced as exc:
                log.warning("vehicle %s: %s", conn.vehicle, exc)
                self._refuse(conn.writer, conn.peer, conn.session.evict())
                return False
            except (p.CodingError, p.FrameLimitError, OffsetError, LimitError, OSError) as exc:
                self._refuse(conn.writer, conn.peer, self._store_failure(conn, msg, exc))
                return False
            if written and self.cfg.decode:
                self.indexer.notify(conn.vehicle, msg.segment, durable)
        await self._send(conn, conn.session.stored(msg.segment, durable).message)
        return True

    @staticmethod
    def _store_failure(conn: _Conn, msg: p.Append | p.AppendCoded, exc: Exception) -> Close:
        """What a failed store tells the car, by what failed."""
        s = conn.session
        if isinstance(exc, p.CodingError):
            return s.refuse("coding", str(exc), msg.segment)
        if isinstance(exc, OffsetError):
            return s.refuse("offset", str(exc), msg.segment)
        if isinstance(exc, (p.FrameLimitError, LimitError)):
            return s.refuse("limit", str(exc))
        log.error("vehicle %s: storing %s failed: %s", conn.vehicle, msg.segment, exc)
        return s.refuse("shutdown", f"cloud storage failed: {exc}")

    async def _note_lengths(self) -> None:
        """Write the lengths stored since the last note to the catalog, every car's in one
        transaction; while that fails the cars are refused (see _append)."""
        due, self._due = self._due, {}
        self._catalog_t = time.monotonic()
        if not due:
            return
        try:
            await asyncio.to_thread(self.catalog.note_lengths, due)
        except Exception as exc:
            for vehicle, keys in due.items():  # newer lengths, noted meanwhile, win
                self._due[vehicle] = {**keys, **self._due.get(vehicle, {})}
            if not self._catalog_down:
                log.error("catalog writes failing (refusing data until they work): %s", exc)
            self._catalog_down = str(exc) or type(exc).__name__
            return
        if self._catalog_down:
            log.warning("catalog writes work again")
        self._catalog_down = ""

    async def _catalog_writer(self) -> None:
        """The lengths every CATALOG_LAG_S (the files, or JetStream, are the truth)."""
        while True:
            await asyncio.sleep(CATALOG_LAG_S)
            if time.monotonic() - self._catalog_t >= CATALOG_LAG_S:
                await self._note_lengths()

    async def _command_poller(self) -> None:
        """Every connected car's pending commands in one query per poll (not one per car),
        handed to each connection's sender."""
        while True:
            await asyncio.sleep(self.cfg.command_poll_s)
            conns = list(self._live.values())
            if not conns:
                continue
            try:
                pending = await asyncio.to_thread(self.catalog.pending_for,
                                                  [c.vehicle for c in conns])
            except Exception as exc:  # the catalog is down: next poll
                log.info("pending commands not read: %s", exc)
                continue
            for c in conns:
                c.pending = pending.get(c.vehicle, [])
                c.commands_polled.set()

    def _expand(self, conn: _Conn, msg: p.Append | p.AppendCoded) -> p.Append:
        """A coded APPEND's data re-created exactly (under the vehicle lock)."""
        if isinstance(msg, p.AppendCoded):
            if conn.recompressor is None:
                conn.recompressor = zstandard.ZstdCompressor(level=p.RECODE_LEVEL)
            return msg.expand(self.cfg.max_frame, conn.recompressor)
        return msg

    def _store_append(self, conn: _Conn, store: VehicleStore,
                      msg: p.Append | p.AppendCoded) -> tuple[int, int, int]:
        """(durable, written, bytes carried) after re-creating a coded APPEND's data (a
        worker thread, under the vehicle lock)."""
        msg = self._expand(conn, msg)
        return (*store.append(msg.segment, msg.offset, msg.data), len(msg.data))

    async def _fleet_append(self, conn: _Conn, msg: p.Append | p.AppendCoded
                            ) -> tuple[int, int, int]:
        """Fleet: into JetStream (fenced; acknowledged once stored and synced), then into
        the decoder's cache; (durable, written, bytes carried)."""
        assert conn.segments is not None and self.fleet is not None
        plain = await asyncio.to_thread(self._expand, conn, msg) \
            if isinstance(msg, p.AppendCoded) else msg
        durable, written = await conn.segments.append(plain.segment, plain.offset, plain.data)
        if written and self.cfg.decode:
            tail = plain.data[len(plain.data) - written:]
            cache = self.fleet.cache
            if not await asyncio.to_thread(cache.put, conn.vehicle, plain.segment,
                                           durable - written, tail):
                await self.fleet.cache_to(conn.segments, plain.segment, durable)
        return durable, written, len(plain.data)

    async def _seal(self, conn: _Conn, store: VehicleStore, msg: p.Seal) -> None:
        async with self._lock(conn.vehicle):
            if conn.evicted:
                return
            if conn.segments is not None:
                why = await conn.segments.verify(msg.segment, msg.length, msg.sha256)
            else:
                why = await asyncio.to_thread(store.verify, msg.segment, msg.length,
                                              msg.sha256)
            if not why:
                self._due.get(conn.vehicle, {}).pop(msg.segment, None)
                await asyncio.to_thread(self.catalog.segment_complete, conn.vehicle,
                                        msg.segment, msg.length, msg.sha256)
                if self.cfg.decode:
                    self.indexer.notify(conn.vehicle, msg.segment, msg.length)
                if conn.segments is not None:  # the stream keeps only unsealed bytes
                    try:
                        await conn.segments.compact(msg.segment)
                    except OSError as exc:
                        log.warning("vehicle %s: compacting %s failed (kept in the "
                                    "stream): %s", conn.vehicle, msg.segment, exc)
        if why:
            log.warning("vehicle %s: seal of %s refused: %s", conn.vehicle, msg.segment, why)
        else:
            log.info("vehicle %s: %s complete (%d B)", conn.vehicle, msg.segment, msg.length)
        await self._send(conn, conn.session.verified(msg, why).message)

    async def _pinger(self, conn: _Conn) -> None:
        with contextlib.suppress(Exception):
            while not conn.evicted:
                await asyncio.sleep(self.cfg.heartbeat_s)
                await self._send(conn, p.Ping(time.time_ns()))

    async def _commander(self, conn: _Conn) -> None:
        """Send pending commands now and again until they are answered or expire."""
        try:
            with contextlib.suppress(Exception):  # on connect: its own, at once
                conn.pending = await asyncio.to_thread(self.catalog.pending_commands,
                                                       conn.vehicle)
            while not conn.evicted:
                for cmd in conn.session.commands_due(conn.pending, time.monotonic()):
                    await self._send(conn, cmd)
                    with contextlib.suppress(Exception):
                        await asyncio.to_thread(self.catalog.command_sent, cmd.id)
                    log.info("sent command %s (%s) to %s", cmd.id, cmd.kind, conn.vehicle)
                await conn.commands_polled.wait()  # the poller's next round
                conn.commands_polled.clear()
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            log.info("command sender for %s stopped: %s", conn.vehicle, exc)

    # -- decoding, alerts, the service ------------------------------------------------

    def _undecoded(self) -> list[tuple[str, str, int]]:
        """Every segment the catalog knows with its durable length (a thread: fsyncs)."""
        out = []
        for v in self.catalog.vehicles():
            store = self._store(v["id"])
            for seg in self.catalog.segments(v["id"]):
                with contextlib.suppress(OSError):
                    out.append((v["id"], seg["segment"], store.length(seg["segment"])))
        return out

    def _decoded(self, result: JobResult) -> None:
        """A decode job's records and events: the live stream, the counters."""
        if result.live:
            if self.fleet is not None:
                self.fleet.publish_live(result.vehicle, result.live)
            else:
                self.hub.publish(result.vehicle, result.live)
        if result.events:
            self._alerted(result.events)

    def _live_from_fleet(self, vehicle: str, topic: str, body: bytes) -> None:
        """A record some receiver of the fleet decoded: to this receiver's live clients."""
        self.hub.publish(vehicle, [(topic, body)])

    def _alerted(self, events: list[AlertEvent]) -> None:
        """Alert events (already stored): counted, logged, pushed live."""
        for e in events:
            if e.state == "raised":
                self.alerts_raised += 1
            log.log(logging.WARNING if e.state == "raised" else logging.INFO,
                    "alert %s %s: %s", e.state, e.rule, e.message)
            item = [("/alerts", orjson.dumps({"vehicle": e.vehicle, "topic": "/alerts",
                                              "t_ns": e.t_ns, "data": e.to_obj()}))]
            if self.fleet is not None:
                self.fleet.publish_live(e.vehicle, item)
            else:
                self.hub.publish(e.vehicle, item)

    async def _ticker(self) -> None:
        """The offline rule every second; retention now and then."""
        last_prune = 0.0
        while True:
            await asyncio.sleep(TICK_S)
            try:
                if self.offline_alerts is not None or self.fleet is not None:
                    vehicles = await asyncio.to_thread(self.catalog.vehicles)
                    if self.fleet is not None:
                        self._fleet_online = {v["id"] for v in vehicles if v["online"]}
                leading = self.leader is None or await asyncio.to_thread(self.leader.held)
                if self.offline_alerts is not None and leading:
                    online = set(self.online())
                    events = self.offline_alerts.tick(
                        {v["id"]: (v["id"] in online, v["last_seen_ns"]) for v in vehicles},
                        time.time_ns())
                    if events:
                        await asyncio.to_thread(self.store.add_events, events)
                        self._alerted(events)
                keep = self.cfg.decoded_retention_s
                if keep and self.cfg.decode and leading and \
                        time.monotonic() - last_prune > PRUNE_EVERY_S:
                    last_prune = time.monotonic()
                    gone = await self.indexer.prune(time.time_ns() - int(keep * 1e9))
                    if gone:
                        log.info("retention: %d series points older than %g s dropped",
                                 gone, keep)
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                log.warning("receiver upkeep failed: %s", exc)

    def health(self) -> dict[str, Any]:
        """Connections, rejections and decoding, for ``/api/v1/health``."""
        ix = self.indexer
        return {"online": self.online(), "rejections": self.rejections[-20:],
                "decode": {"enabled": self.cfg.decode, "backlog_bytes": ix.backlog_bytes,
                           "jobs": ix.jobs, "records": ix.records,
                           "failures": ix.failures, "worker_restarts": ix.restarts},
                "live": {"clients": len(self.hub), "dropped": self.hub.dropped_clients},
                **({"fleet": self.fleet.health()} if self.fleet is not None else {})}

    def _stored_figures(self) -> tuple[list[dict[str, Any]], dict[str, int],
                                       dict[str, int | None], int]:
        """The catalog's and the store's part of a scrape (a thread: SQLite)."""
        vehicles = self.catalog.vehicles()
        lags = {v["id"]: lag_bytes(self.store.latest(v["id"])) for v in vehicles}
        return vehicles, self.store.record_counts(), lags, len(self.store.active_alerts())

    async def metrics_text(self) -> bytes:
        """The Prometheus text exposition: the loop's figures here, the stored ones read
        in a thread, so a scrape never blocks the cars."""
        online = set(self._live)
        ix = self.indexer
        snap = Snapshot({}, len(online), len(self.rejections), self.wire_bytes_in,
                        ix.backlog_bytes, ix.jobs, ix.failures, ix.restarts,
                        self.alerts_raised, 0, len(self.hub), self.hub.dropped_clients,
                        self.hub.messages)
        vehicles, counts, lags, snap.alerts_active = await asyncio.to_thread(
            self._stored_figures)
        now = time.time_ns()
        for v in vehicles:
            vid, seen = v["id"], v["last_seen_ns"]
            snap.vehicles[vid] = VehicleFigures(
                vid in online, v["bytes"], counts.get(vid, 0), lags.get(vid),
                0.0 if vid in online else (now - seen) / 1e9 if seen else None)
        self._snapshot = snap
        return await asyncio.to_thread(exposition, self._registry)


class ReceiverThread:
    """A receiver on its own event loop thread (for tests and ``sungate demo``)."""

    def __init__(self, cfg: ReceiverConfig) -> None:
        self.cfg = cfg
        self.loop = asyncio.new_event_loop()
        self.receiver: Receiver | None = None
        self._thread = threading.Thread(target=self.loop.run_forever, name="cloud-receiver",
                                        daemon=True)

    def start(self) -> ReceiverThread:
        """Start listening; returns self once the port is bound."""
        self._thread.start()
        self.receiver = Receiver(self.cfg)
        asyncio.run_coroutine_threadsafe(self.receiver.start(), self.loop).result(10)
        return self

    @property
    def port(self) -> int:
        """The bound port."""
        assert self.receiver is not None
        return self.receiver.port

    def call(self, fn: Any, *args: Any) -> Any:
        """Run ``fn(*args)`` on the loop thread and return its result."""
        async def run() -> Any:
            return fn(*args)

        return asyncio.run_coroutine_threadsafe(run(), self.loop).result(10)

    def stop(self) -> None:
        """Close everything and end the thread."""
        if self.receiver is not None and self._thread.is_alive():
            with contextlib.suppress(Exception):
                asyncio.run_coroutine_threadsafe(self.receiver.stop(), self.loop).result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(10)
        if not self._thread.is_alive():
            self.loop.close()


def serve(cfg: ReceiverConfig) -> int:
    """Run the receiver until SIGINT/SIGTERM (the ``cloud serve`` command)."""
    import signal

    async def main() -> None:
        receiver = Receiver(cfg)
        await receiver.start()
        print(json.dumps({"listen": f"{cfg.host}:{receiver.port}",
                          "http": receiver.http_port}), flush=True)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for s in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(s, stop.set)
        await stop.wait()
        log.info("cloud receiver stopping")
        await receiver.stop()

    asyncio.run(main())
    return 0
