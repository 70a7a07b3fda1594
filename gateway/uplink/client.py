"""The gateway's uplink client: ships the MCAP segments to the cloud, takes commands back.

An asyncio loop on its own thread, owned by the runtime. Per connection: HELLO with
the token and every unconfirmed segment, resume from the WELCOME lengths, APPEND up to
the logger's durable length (never further) within a window of unacked bytes, live
segment first and the backlog oldest first, SEAL once a sealed segment is fully acked,
and ``mark_confirmed`` on ``SEALED ok``. Heartbeats both ways, TCP keepalive and
``TCP_USER_TIMEOUT`` detect a dead link; reconnects use capped exponential backoff.
With a protocol-2 cloud the APPENDs go through one zstd stream per connection, MCAP
chunks as their content (APPEND_CODED, :mod:`gateway.uplink.coding`).
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import hashlib
import json
import logging
import os
import socket
import ssl
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gateway.core.backoff import Backoff
from gateway.core.errors import ConfigError, ProtocolError, SungateError
from gateway.core.record import Record
from gateway.mcaplog.layout import file_sha256, software_version
from gateway.mcaplog.repair import is_sealed
from gateway.mcaplog.retention import list_segments, mark_confirmed
from gateway.mcaplog.sink import SegmentState
from gateway.uplink import protocol as p
from gateway.uplink.coding import McapCoder
from gateway.uplink.stream import is_loopback
from gateway.uplink.stream import read_frame as _read

log = logging.getLogger(__name__)

APPLIED_FILE = ".uplink-commands.jsonl"  # in the vehicle directory; ids applied, answers
MAX_OFFERS = 2000  # segments listed in HELLO (about 300 kB of JSON)


@dataclass
class UplinkSettings:
    """Where the cloud is, how to authenticate, and the link's timers."""

    host: str
    port: int
    token: str | None = None
    cafile: str | None = None  # pins the cloud's CA; implies TLS
    tls: bool = False  # TLS with the system CAs when no cafile is given
    server_hostname: str | None = None  # checked against the certificate (default: host)
    client_cert: str | None = None  # optional client certificate (PEM chain) for mTLS
    client_key: str | None = None
    heartbeat_s: float = 20.0
    window_bytes: int = 4 << 20
    rate_bytes_s: float = 0.0  # optional bandwidth cap for APPEND data (0: none)
    connect_timeout_s: float = 10.0
    backoff_initial_s: float = 0.5
    backoff_cap_s: float = 30.0
    max_frame: int = p.DEFAULT_MAX_FRAME
    compression: str = "zstd"  # offered in HELLO: "zstd" or "none"
    compression_level: int = p.DEFAULT_LEVEL  # zstd level of the live stream (1..19)
    bulk_level: int = p.DEFAULT_BULK_LEVEL  # zstd level of the catch-up stream
    bulk_threshold_bytes: int = 1 << 20  # this far behind (all segments): the bulk stream
    recode: bool = True  # send zstd MCAP chunks as their content (APPEND_CODED)

    def ssl_context(self) -> ssl.SSLContext | None:
        """The client TLS context (pinned CA, host name checked), or None for plaintext."""
        if self.cafile or self.tls:
            try:
                ctx = ssl.create_default_context(cafile=self.cafile or None)
            except (OSError, ssl.SSLError) as exc:
                raise ConfigError(f"uplink cafile {self.cafile}: cannot load: {exc}") from None
            ctx.minimum_version = ssl.TLSVersion.TLSv1_2
            if self.client_cert:
                try:
                    ctx.load_cert_chain(self.client_cert, self.client_key or None)
                except (OSError, ssl.SSLError) as exc:
                    raise ConfigError(f"uplink client certificate {self.client_cert}: "
                                      f"cannot load: {exc}") from None
            return ctx
        if not is_loopback(self.host):
            raise ConfigError(f"uplink to {self.host}: plaintext is allowed only to loopback; "
                              "give a cafile (or tls = true)")
        return None


@dataclass
class _Seg:
    """What the client knows of one segment: local state and the cloud's."""

    key: str
    path: Path
    durable: int
    sealed: bool
    sha256: str | None
    live: bool = False
    acked: int = 0  # the cloud's durable length (this connection's view)
    sent: int = 0
    seal_sent: bool = False
    confirmed: bool = False
    conflict: str = ""
    offset_errors: int = 0


def segment_key(path: Path) -> str:
    """``<session>/seg-NNNNNN.mcap`` of a segment path."""
    return f"{path.parent.name}/{path.name}"


CommandHandler = Callable[[p.Command], tuple[bool, dict[str, Any]]]


@dataclass
class UplinkClient:
    """The uplink of one vehicle; :meth:`start`, :meth:`notify`, :meth:`drain`, :meth:`stop`."""

    settings: UplinkSettings
    data_dir: Path
    vehicle_id: str
    live_states: Callable[[], list[SegmentState]] = list
    live_session: str | None = None
    publish: Callable[[Record], None] | None = None
    on_set_config: Callable[[str, Any], dict[str, Any]] | None = None
    # The twin: a pushed model file's bytes to hot-swap, and a reload of the configured
    # one; each returns what it swapped in, or raises ValueError saying why not.
    on_twin_model: Callable[[bytes], dict[str, Any]] | None = None
    on_reload_twin: Callable[[], dict[str, Any]] | None = None
    now_ns: Callable[[], int] = time.time_ns
    boot_id: str = ""
    _segs: dict[str, _Seg] = field(default_factory=dict)
    _applied: dict[str, dict[str, Any]] = field(default_factory=dict)
    _status: dict[str, Any] = field(default_factory=dict)
    _status_lock: threading.Lock = field(default_factory=threading.Lock)
    _drained: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None
    _loop: asyncio.AbstractEventLoop | None = None
    _wake: asyncio.Event | None = None
    _task: asyncio.Task[None] | None = None
    _stopping: bool = False
    _connected: bool = False
    _connections: int = 0
    _acked_bytes: int = 0
    _last_error: str = ""
    _prompt: str = ""
    _rtt_ms: float | None = None
    _config_changes: dict[str, Any] = field(default_factory=dict)
    _unsealed_warned: set[str] = field(default_factory=set)
    _allowance: float = 0.0
    _refill_t: float = 0.0
    _coder: McapCoder = field(default_factory=McapCoder)
    _recode_refused: bool = False  # the cloud could not re-create a coded piece
    _compression: str = ""  # of the current connection
    _wire_bytes: int = 0  # APPEND frames as sent (after compression)
    _data_bytes: int = 0  # segment bytes those frames carried

    def __post_init__(self) -> None:
        p.check_id(self.vehicle_id, "vehicle id")
        self.settings.ssl_context()  # fail early on a bad CA or a plaintext remote
        self.vehicle_dir = Path(self.data_dir) / self.vehicle_id
        self._load_applied()
        self._publish_status()

    # -- threads' API ------------------------------------------------------------------

    def start(self) -> None:
        """Start the uplink thread (connects in the background)."""
        self._thread = threading.Thread(target=self._run, name="uplink", daemon=True)
        self._thread.start()

    def notify(self, _state: SegmentState | None = None) -> None:
        """New durable bytes (the logger's ``on_durable`` hook): ship them now."""
        loop, wake = self._loop, self._wake
        if loop is not None and wake is not None:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(wake.set)

    def drain(self, timeout_s: float) -> bool:
        """Wait until every known segment is confirmed by the cloud; False on timeout."""
        self._drained.clear()
        self.notify()
        end = time.monotonic() + timeout_s
        while True:
            if self._drained.wait(min(0.2, max(0.0, end - time.monotonic()))):
                return True
            if time.monotonic() >= end:
                return False
            self.notify()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Close the connection and end the thread."""
        self._stopping = True
        loop, task = self._loop, self._task
        if loop is not None and task is not None:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(task.cancel)
        if self._thread is not None:
            self._thread.join(timeout_s)

    def status(self) -> dict[str, Any]:
        """The ``uplink`` section of ``/gateway/health``; safe from any thread."""
        with self._status_lock:
            return dict(self._status)

    @property
    def shipped_everything(self) -> bool:
        """True when every segment known to the uplink is confirmed."""
        return self._drained.is_set()

    # -- the loop thread ---------------------------------------------------------------

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        self._task = loop.create_task(self._main())
        try:
            with contextlib.suppress(asyncio.CancelledError):
                loop.run_until_complete(self._task)
        finally:
            self._loop = None
            loop.close()

    async def _main(self) -> None:
        self._wake = asyncio.Event()
        s = self.settings
        backoff = Backoff(s.backoff_initial_s, s.backoff_cap_s, jitter=0.5)
        while not self._stopping:
            healthy = [False]
            try:
                await self._connection(healthy)
            except (OSError, EOFError, ssl.SSLError, ProtocolError, TimeoutError,
                    asyncio.IncompleteReadError) as exc:
                self._last_error = f"{type(exc).__name__}: {exc}"
                log.warning("uplink to %s:%d: %s", s.host, s.port, self._last_error)
            except ConfigError as exc:
                self._last_error = str(exc)
                log.error("uplink: %s", exc)
            self._connected = False
            self._publish_status()
            if self._stopping:
                break
            if healthy[0]:
                backoff.reset()
            delay = backoff.next_delay()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(delay):
                    await self._until_stopping()

    async def _until_stopping(self) -> None:
        assert self._wake is not None
        while not self._stopping:
            await self._wake.wait()
            self._wake.clear()

    async def _connection(self, healthy: list[bool]) -> None:
        s = self.settings
        ctx = s.ssl_context()
        await asyncio.to_thread(self._rescan)  # hashing a backlog is slow: before connecting
        async with asyncio.timeout(s.connect_timeout_s):
            reader, writer = await asyncio.open_connection(
                s.host, s.port, ssl=ctx, server_hostname=(s.server_hostname or s.host) if ctx
                else None, ssl_handshake_timeout=s.connect_timeout_s if ctx else None)
        enc: p.FrameEncoder | None = None
        dec = p.FrameDecoder(s.max_frame)
        try:
            _tune_socket(writer.get_extra_info("socket"), s.heartbeat_s)
            for st in self.live_states():
                self._track(st.path, st.durable_bytes, st.sealed, st.sha256, live=True)
            # HELLO must fit one frame: offer the first MAX_OFFERS in shipping order; a
            # segment not offered starts at 0 and the cloud's (cumulative) ACK skips ahead.
            offers = tuple(p.SegmentOffer(g.key, g.durable, g.sealed, g.sha256 if g.sealed
                                          else None)
                           for g in self._order()[:MAX_OFFERS])
            compression = (p.COMPRESSION_ZSTD,) if s.compression == p.COMPRESSION_ZSTD \
                else ()
            recode = p.RECODE_RECIPE if s.recode and not self._recode_refused else ""
            writer.write(p.encode(p.Hello(self.vehicle_id, s.token, self.boot_id,
                                          f"sungate {software_version()}", s.max_frame,
                                          offers, compression, recode)))
            await writer.drain()
            welcome = await _read(reader, dec, s.connect_timeout_s)
            if isinstance(welcome, p.Error):
                raise ProtocolError(f"cloud refused the connection: {welcome.code}: "
                                    f"{welcome.reason}")
            if not isinstance(welcome, p.Welcome):
                raise ProtocolError(f"expected WELCOME, got {type(welcome).__name__}")
            self._welcome(welcome)
            zstd = welcome.compression == p.COMPRESSION_ZSTD and bool(compression)
            enc = p.FrameEncoder(s.compression_level if zstd else None, s.bulk_level)
            coded = zstd and welcome.recode and bool(recode)
            self._compression = ("zstd+recode" if coded else "zstd") if zstd else ""
            self._connected = True
            self._connections += 1
            self._last_error = ""
            self._publish_status()
            heartbeat = min(s.heartbeat_s, welcome.heartbeat_s)
            out_max = min(welcome.max_frame, s.max_frame)
            log.info("uplink connected to %s:%d (%s)%s", s.host, s.port, welcome.server,
                     f"; prompt: {welcome.prompt}" if welcome.prompt else "")
            tasks = [asyncio.create_task(self._receive(reader, writer, enc, dec, heartbeat,
                                                       healthy)),
                     asyncio.create_task(self._ship(writer, enc, out_max, coded)),
                     asyncio.create_task(self._heartbeat(writer, enc, heartbeat))]
            t0 = time.monotonic()
            try:
                done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            finally:
                if time.monotonic() - t0 > 2 * heartbeat:  # a long, quiet link was healthy too
                    healthy[0] = True
                await _cancel_all(tasks, writer)
            errors = [t.exception() for t in done if not t.cancelled()]
            tasks.clear()  # no cycle (exception -> frame -> tasks) keeps enc alive
            for exc in errors:
                if exc is not None:
                    raise exc
        finally:
            if enc is not None:
                enc.close()  # its zstd contexts go now, not at the next full GC
            dec.close()
            writer.close()
            with contextlib.suppress(Exception):
                async with asyncio.timeout(1):
                    await writer.wait_closed()

    # -- segments ----------------------------------------------------------------------

    def _rescan(self) -> None:
        """Track the live session's states and every unconfirmed segment on disk."""
        for st in self.live_states():
            self._track(st.path, st.durable_bytes, st.sealed, st.sha256, live=True)
        for sf in list_segments(self.vehicle_dir):
            key = segment_key(sf.path)
            if sf.confirmed or key in self._segs or sf.path.parent.name == self.live_session:
                continue
            if not is_sealed(sf.path):
                if key not in self._unsealed_warned:
                    self._unsealed_warned.add(key)
                    log.warning("uplink: %s is not sealed (torn?); not shipped until it is "
                                "recovered", sf.path)
                continue
            self._track(sf.path, sf.bytes, True, file_sha256(sf.path))

    def _track(self, path: Path, durable: int, sealed: bool, sha: str | None, *,
               live: bool = False) -> None:
        key = segment_key(path)
        g = self._segs.get(key)
        if g is None:
            self._segs[key] = _Seg(key, path, durable, sealed, sha, live)
            return
        if g.sealed and not sealed:
            return
        g.durable, g.sealed, g.sha256, g.live = durable, sealed, sha, live or g.live

    def _welcome(self, w: p.Welcome) -> None:
        self._prompt = w.prompt or self._prompt
        for g in self._segs.values():
            g.acked = g.sent = w.segments.get(g.key, 0)
            g.seal_sent = False
            if g.conflict or g.confirmed:
                continue
            if g.acked > g.durable and g.sealed:
                g.conflict = (f"the cloud holds {g.acked} B of {g.key} but the car's sealed "
                              f"copy has {g.durable} B")
                log.error("uplink: %s", g.conflict)
            elif g.key in w.complete and g.sealed and g.acked == g.durable and g.sha256:
                self._confirm(g)

    def _confirm(self, g: _Seg) -> None:
        assert g.sha256 is not None
        try:
            mark_confirmed(g.path, g.sha256)
        except OSError as exc:
            log.error("uplink: cannot mark %s confirmed: %s", g.path, exc)
            return
        g.confirmed = True
        self._coder.forget(g.key)
        log.info("uplink: %s confirmed by the cloud (%d B)", g.key, g.durable)

    def _order(self) -> list[_Seg]:
        """Live unsealed segment first, then the rest oldest first."""
        pending = [g for g in self._segs.values() if not g.confirmed and not g.conflict]
        return sorted(pending, key=lambda g: (not (g.live and not g.sealed), g.key))

    def _inflight(self) -> int:
        return sum(g.sent - g.acked for g in self._segs.values() if g.sent > g.acked)

    async def _ship(self, writer: asyncio.StreamWriter, enc: p.FrameEncoder,
                    max_frame: int, coded: bool) -> None:
        assert self._wake is not None
        # a compressed payload must fit the frame whatever the data (ZSTD_compressBound)
        budget = p.compressed_budget(max_frame) if enc.compressing else max_frame
        last_scan = time.monotonic()
        while True:
            for st in self.live_states():
                self._track(st.path, st.durable_bytes, st.sealed, st.sha256, live=True)
            if time.monotonic() - last_scan > 10:
                last_scan = time.monotonic()
                self._rescan()
            window = self.settings.window_bytes
            order = self._order()
            behind = sum(max(0, g.durable - g.sent) for g in order)  # unsent, all segments
            for g in order:
                cap = McapCoder.literal_capacity(g.key, budget) if coded else \
                    p.append_capacity(g.key, budget)
                while g.sent < g.durable and (room := window - self._inflight()) > 0:
                    n = min(cap, g.durable - g.sent, room)
                    n = await self._throttle(n)
                    data = _pread(g.path, g.sent, n)
                    if len(data) < n:
                        g.conflict = (f"{g.path} is shorter ({g.sent + len(data)} B) than its "
                                      f"durable length {g.durable} B")
                        log.error("uplink: %s", g.conflict)
                        break
                    msg: p.Message
                    if coded:
                        path = g.path
                        pieces, n = self._coder.pieces(
                            g.key, g.sent, data, lambda o, k, f=path: _pread(f, o, k), budget)
                        msg = p.AppendCoded(g.key, g.sent, pieces)
                    else:
                        msg = p.Append(g.key, g.sent, data)
                    # far behind (catching up): the fast stream, so the compressor is
                    # not the bottleneck; else the live stream's better ratio
                    bulk = behind > self.settings.bulk_threshold_bytes
                    behind -= n
                    frame = enc.encode(msg, max_frame=max_frame, compress=True, bulk=bulk)
                    self._wire_bytes += len(frame)
                    self._data_bytes += n
                    writer.write(frame)
                    g.sent += n
                    await writer.drain()
                if g.sealed and not g.seal_sent and g.acked == g.durable and g.sha256:
                    writer.write(enc.encode(p.Seal(g.key, g.durable, g.sha256)))
                    g.seal_sent = True
                    await writer.drain()
            self._publish_status()  # before drained is set: drain() callers read status
            self._check_drained()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(0.5):  # not wait_for: see _cancel_all
                    await self._wake.wait()
            self._wake.clear()

    async def _throttle(self, n: int) -> int:
        """Bytes that may go now under ``rate_bytes_s`` (a token bucket, 1 s burst)."""
        rate = self.settings.rate_bytes_s
        if rate <= 0:
            return n
        n = min(n, max(1024, int(rate)))
        while True:
            now = time.monotonic()
            self._allowance = min(rate, self._allowance + (now - self._refill_t) * rate)
            self._refill_t = now
            if self._allowance >= n:
                self._allowance -= n
                return n
            await asyncio.sleep((n - self._allowance) / rate)

    def _check_drained(self) -> None:
        live = self.live_states()
        done = all(st.sealed for st in live) and all(
            g.confirmed for g in self._segs.values())
        if done:
            self._drained.set()
        else:
            self._drained.clear()

    # -- incoming ----------------------------------------------------------------------

    async def _receive(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                       enc: p.FrameEncoder, dec: p.FrameDecoder, heartbeat_s: float,
                       healthy: list[bool]) -> None:
        assert self._wake is not None
        while True:
            try:
                msg = await _read(reader, dec, 3 * heartbeat_s)
            except TimeoutError:
                raise TimeoutError(f"no frame from the cloud for {3 * heartbeat_s:g} s "
                                   "(dead link)") from None
            if isinstance(msg, p.Ack):
                g = self._segs.get(msg.segment)
                if g is not None and msg.durable > g.acked:
                    self._acked_bytes += msg.durable - g.acked
                    g.acked = msg.durable
                    g.sent = max(g.sent, g.acked)
                    healthy[0] = True
                self._wake.set()
            elif isinstance(msg, p.Sealed):
                g = self._segs.get(msg.segment)
                if g is not None and msg.ok:
                    self._confirm(g)
                elif g is not None:
                    g.conflict = f"cloud refused the seal of {g.key}: {msg.reason}"
                    log.error("uplink: %s", g.conflict)
                self._wake.set()
            elif isinstance(msg, p.Ping):
                writer.write(enc.encode(p.Pong(msg.t_ns, self.now_ns())))
            elif isinstance(msg, p.Pong):
                self._rtt_ms = max(0.0, (self.now_ns() - msg.echo_t_ns) / 1e6)
            elif isinstance(msg, p.Command):
                result = self._command(msg)
                self._publish_status()
                writer.write(enc.encode(result))
                await writer.drain()
            elif isinstance(msg, p.Error):
                g = self._segs.get(msg.segment) if msg.segment else None
                if g is not None and msg.code == "offset":
                    g.offset_errors += 1
                    if g.offset_errors >= 3:
                        g.conflict = f"cloud keeps refusing {g.key}: {msg.reason}"
                        log.error("uplink: %s; not shipping it any more", g.conflict)
                if msg.code == "coding":  # its zstd differs: plain compressed APPENDs
                    self._recode_refused = True
                raise ProtocolError(f"cloud closed the connection: {msg.code}: {msg.reason}")
            else:
                raise ProtocolError(f"unexpected {type(msg).__name__} from the cloud")

    async def _heartbeat(self, writer: asyncio.StreamWriter, enc: p.FrameEncoder,
                         heartbeat_s: float) -> None:
        while True:
            writer.write(enc.encode(p.Ping(self.now_ns())))
            async with asyncio.timeout(3 * heartbeat_s):
                await writer.drain()
            await asyncio.sleep(heartbeat_s)

    # -- commands ----------------------------------------------------------------------

    def _load_applied(self) -> None:
        path = self.vehicle_dir / APPLIED_FILE
        try:
            lines = path.read_text(encoding="utf-8").splitlines()
        except FileNotFoundError:
            return
        except OSError as exc:
            log.warning("uplink: cannot read %s: %s", path, exc)
            return
        for line in lines[-1000:]:
            with contextlib.suppress(ValueError, KeyError, TypeError):
                entry = json.loads(line)
                self._applied[entry["id"]] = entry

    def _remember(self, entry: dict[str, Any]) -> None:
        self._applied[entry["id"]] = entry
        path = self.vehicle_dir / APPLIED_FILE
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path, "a", encoding="utf-8") as f:
                f.write(json.dumps(entry, separators=(",", ":")) + "\n")
                f.flush()
                os.fsync(f.fileno())
        except OSError as exc:
            log.error("uplink: cannot record applied command %s: %s", entry["id"], exc)

    def _command(self, cmd: p.Command) -> p.CommandResult:
        """Apply ``cmd`` once (by id), log it on /uplink/commands, and answer."""
        entry = self._applied.get(cmd.id)
        if entry is None:
            now = self.now_ns()
            if cmd.expires_ns and now > cmd.expires_ns:
                ok, result = False, {"error": "expired before delivery; not applied"}
            else:
                try:
                    ok, result = self._apply(cmd)
                except Exception as exc:  # a failing command is an answer, not a crash
                    log.exception("uplink: command %s (%s) failed", cmd.id, cmd.kind)
                    ok, result = False, {"error": f"{type(exc).__name__}: {exc}"}
            entry = {"id": cmd.id, "kind": cmd.kind, "args": dict(cmd.args), "ok": ok,
                     "result": result, "t_ns": now}
            self._remember(entry)
            if self.publish is not None:
                self.publish(Record("/uplink/commands", now,
                                    {"id": cmd.id, "kind": cmd.kind, "args": dict(cmd.args),
                                     "ok": ok, "result": result}))
            log.info("uplink: command %s (%s) applied: ok=%s", cmd.id, cmd.kind, ok)
        return p.CommandResult(cmd.id, bool(entry["ok"]), entry["result"])

    def _apply(self, cmd: p.Command) -> tuple[bool, dict[str, Any]]:
        args: Mapping[str, Any] = cmd.args
        if cmd.kind == "ping":
            return True, {"pong": True, "t_ns": self.now_ns()}
        if cmd.kind == "show_prompt":
            text = args.get("text")
            if not isinstance(text, str):
                return False, {"error": "show_prompt needs a string 'text'"}
            self._prompt = text
            log.warning("prompt from the cloud: %s", text)
            return True, {"shown": True}
        if cmd.kind == "set_config":
            key, value = args.get("key"), args.get("value")
            if not isinstance(key, str):
                return False, {"error": "set_config needs a string 'key'"}
            return True, self._set_config(key, value)
        if cmd.kind == "reload_twin":
            if self.on_reload_twin is None:
                return False, {"error": "this gateway runs no twin"}
            try:
                return True, self.on_reload_twin()
            except (OSError, ValueError, SungateError) as exc:
                return False, {"error": f"twin model not reloaded: {exc}"}
        if cmd.kind == "twin-model":
            return self._twin_model(args)
        return False, {"error": f"unknown command kind {cmd.kind!r}"}

    def _twin_model(self, args: Mapping[str, Any]) -> tuple[bool, dict[str, Any]]:
        """A model file pushed from the cloud: checked against its sha256, then swapped."""
        if self.on_twin_model is None:
            return False, {"error": "this gateway runs no twin"}
        encoded, digest = args.get("model_b64"), args.get("sha256")
        if not isinstance(encoded, str) or not isinstance(digest, str):
            return False, {"error": "twin-model needs 'model_b64' and 'sha256' strings"}
        try:
            data = base64.b64decode(encoded, validate=True)
        except ValueError as exc:
            return False, {"error": f"model_b64 is not base64: {exc}"}
        if hashlib.sha256(data).hexdigest() != digest.lower():
            return False, {"error": "the model's sha256 does not match; not swapped"}
        try:
            return True, self.on_twin_model(data)
        except (ValueError, SungateError) as exc:
            return False, {"error": f"not a usable twin model: {exc}"}

    def _set_config(self, key: str, value: Any) -> dict[str, Any]:
        self._config_changes[key] = value
        s = self.settings
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if key == "uplink.heartbeat_s" and number and 1 <= value <= 3600:
            s.heartbeat_s = float(value)
            return {"key": key, "applied": True, "note": "from the next connection"}
        if key == "uplink.window_bytes" and number and value >= 1024:
            s.window_bytes = int(value)
            return {"key": key, "applied": True}
        if self.on_set_config is not None:
            return self.on_set_config(key, value)
        return {"key": key, "applied": False, "recorded": True, "restart_required": True}

    # -- status ------------------------------------------------------------------------

    def _publish_status(self) -> None:
        segs = list(self._segs.values())
        pending = [g for g in segs if not g.confirmed]
        st = {"configured": True, "server": f"{self.settings.host}:{self.settings.port}",
              "connected": self._connected, "reconnects": max(0, self._connections - 1),
              "connections": self._connections,
              "backlog_bytes": sum(max(0, g.durable - g.acked) for g in pending),
              "acked_bytes": self._acked_bytes,
              "segments_confirmed": len(segs) - len(pending),
              "segments_pending": len(pending),
              "conflicts": [g.conflict for g in segs if g.conflict],
              "rtt_ms": self._rtt_ms, "prompt": self._prompt,
              "compression": self._compression, "wire_bytes": self._wire_bytes,
              "data_bytes": self._data_bytes,
              "config_changes": dict(self._config_changes), "last_error": self._last_error}
        with self._status_lock:
            self._status = st


async def _cancel_all(tasks: list[asyncio.Task[Any]], writer: asyncio.StreamWriter) -> None:
    """End a connection's tasks for sure.

    CPython 3.11's ``asyncio.wait_for`` swallows a cancellation that arrives just as the
    awaited future completes (the heartbeat's ``drain`` finishing in the same loop turn
    as the dead-peer deadline, which is exactly 3 heartbeats): the task then runs on, and
    a plain ``gather`` after ``cancel`` waits for it forever, the client "connected"
    behind a dead link. So the transport is aborted (every further read/write fails) and
    the cancel is repeated until every task is done.
    """
    pending = {t for t in tasks if not t.done()}
    if pending:
        writer.transport.abort()
    while pending:
        for t in pending:
            t.cancel()
        _, pending = await asyncio.wait(pending, timeout=0.5)
        if pending:
            log.warning("uplink: %d task(s) survived a cancel; cancelling again", len(pending))
    for t in tasks:  # retrieved here: an unretrieved one is logged from the GC, anywhere
        if not t.cancelled():
            t.exception()


def _pread(path: Path, offset: int, n: int) -> bytes:
    fd = os.open(path, os.O_RDONLY)
    try:
        return os.pread(fd, n, offset)
    finally:
        os.close(fd)


def _tune_socket(sock: socket.socket | None, heartbeat_s: float) -> None:
    """TCP keepalive and TCP_USER_TIMEOUT so a dead 4G link fails in about a minute."""
    if sock is None:
        return
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
        for opt, value in (("TCP_KEEPIDLE", 30), ("TCP_KEEPINTVL", 10), ("TCP_KEEPCNT", 3),
                           ("TCP_USER_TIMEOUT", int(max(30.0, 3 * heartbeat_s) * 1000))):
            if hasattr(socket, opt):
                sock.setsockopt(socket.IPPROTO_TCP, getattr(socket, opt), value)
