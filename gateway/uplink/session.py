"""The uplink session as sans-IO state machines, one per side, in the manner of h11's
``Connection``: messages and events go in, actions come out. No socket, file, thread or
clock inside; the asyncio client (:mod:`gateway.uplink.client`) and the cloud receiver
(:mod:`cloud.receiver`) are thin loops that carry the actions out.

:class:`CarSession` knows which bytes of which segment go next (live segment first, then
the backlog oldest first, within a window of unacked bytes), what the cloud holds, and
when a segment is confirmed. :class:`CloudSession` admits an authenticated HELLO, orders
every APPEND to be stored before it is acked, checks SEALs, and refuses what breaks the
protocol. See docs/protocols/uplink.md.
"""

from __future__ import annotations

import hmac
import logging
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gateway.uplink import protocol as p

log = logging.getLogger(__name__)

MAX_OFFERS = 2000  # segments listed in HELLO (about 300 kB of JSON)


# -- actions --------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class Send:
    """Encode ``message`` and write it to the peer."""

    message: p.Message


@dataclass(frozen=True, slots=True)
class Close:
    """End the connection; ``refusal`` (an ERROR) goes out first when there is one."""

    reason: str
    refusal: p.Error | None = None


@dataclass(frozen=True, slots=True)
class Confirm:
    """Car: the cloud holds segment ``key`` sealed and verified; mark it confirmed on disk
    (then :meth:`CarSession.confirmed`)."""

    key: str
    path: Path
    sha256: str


@dataclass(frozen=True, slots=True)
class RunCommand:
    """Car: apply ``command`` (the runtime's command handler) and send its result."""

    command: p.Command


@dataclass(frozen=True, slots=True)
class Admit:
    """Cloud: the HELLO is authenticated; evict an older connection of the vehicle, look up
    the stored lengths, then answer with :meth:`CloudSession.welcome`."""

    hello: p.Hello


@dataclass(frozen=True, slots=True)
class Store:
    """Cloud: write and fsync this APPEND, then :meth:`CloudSession.stored` (the ACK)."""

    append: p.Append | p.AppendCoded


@dataclass(frozen=True, slots=True)
class Verify:
    """Cloud: check this SEAL against the copy, then :meth:`CloudSession.verified`."""

    seal: p.Seal


@dataclass(frozen=True, slots=True)
class Answered:
    """Cloud: the car answered a command; record it."""

    result: p.CommandResult


Action = Send | Close | Confirm | RunCommand | Admit | Store | Verify | Answered


# -- the car's side -------------------------------------------------------------------------

@dataclass
class SegmentView:
    """What the car knows of one segment: its local state and the cloud's."""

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


@dataclass(frozen=True, slots=True)
class AppendPlan:
    """The next range to ship: ``n`` bytes of ``key`` from ``offset`` (``n`` at most; the
    loop may send fewer and says how many with :meth:`CarSession.appended`)."""

    key: str
    path: Path
    offset: int
    n: int
    bulk: bool  # far behind: the fast compression stream


def segment_key(path: Path) -> str:
    """``<session>/seg-NNNNNN.mcap`` of a segment path."""
    return f"{path.parent.name}/{path.name}"


@dataclass
class CarSession:
    """The car's side of one vehicle's uplink, across its connections."""

    vehicle_id: str
    window_bytes: int = 4 << 20
    bulk_threshold_bytes: int = 1 << 20
    segments: dict[str, SegmentView] = field(default_factory=dict)
    connected: bool = False
    healthy: bool = False  # the cloud acked something on this connection
    recode_refused: bool = False  # the cloud could not re-create a coded piece
    acked_bytes: int = 0
    rtt_ms: float | None = None
    prompt: str = ""
    gone: set[str] = field(default_factory=set)  # deleted before this destination had them

    def __post_init__(self) -> None:
        p.check_id(self.vehicle_id, "vehicle id")

    # -- what the car holds ---------------------------------------------------------

    def track(self, path: Path, durable: int, sealed: bool, sha256: str | None, *,
              live: bool = False) -> None:
        """A segment's local state: new, grown, or sealed (a sealed one stays sealed)."""
        key = segment_key(path)
        if key in self.gone:
            return
        g = self.segments.get(key)
        if g is None:
            self.segments[key] = SegmentView(key, path, durable, sealed, sha256, live)
            return
        if g.sealed and not sealed:
            return
        g.durable, g.sealed, g.sha256, g.live = durable, sealed, sha256, live or g.live

    def pending(self) -> list[SegmentView]:
        """Segments still to ship: the live unsealed one first, then the rest oldest first."""
        todo = [g for g in self.segments.values() if not g.confirmed and not g.conflict]
        return sorted(todo, key=lambda g: (not (g.live and not g.sealed), g.key))

    def inflight(self) -> int:
        """Bytes sent and not yet acked."""
        return sum(g.sent - g.acked for g in self.segments.values() if g.sent > g.acked)

    def drained(self, live_sealed: bool) -> bool:
        """Everything confirmed, and the logger's live segments sealed."""
        return live_sealed and all(g.confirmed for g in self.segments.values())

    # -- a connection ---------------------------------------------------------------

    def hello(self, *, token: str | None, boot_id: str, software: str, max_frame: int,
              compression: bool, recode: bool) -> p.Hello:
        """The HELLO that opens a connection: the first :data:`MAX_OFFERS` segments in
        shipping order (one not offered starts at 0; the cloud's cumulative ACK skips it
        ahead)."""
        self.connected = self.healthy = False
        offers = tuple(p.SegmentOffer(g.key, g.durable, g.sealed,
                                      g.sha256 if g.sealed else None)
                       for g in self.pending()[:MAX_OFFERS])
        return p.Hello(self.vehicle_id, token, boot_id, software, max_frame, offers,
                       (p.COMPRESSION_ZSTD,) if compression else (),
                       p.RECODE_RECIPE if recode and not self.recode_refused else "")

    def handshake(self, msg: p.Message) -> list[Action]:
        """The cloud's answer to HELLO: WELCOME (resume at its lengths), or a refusal."""
        if isinstance(msg, p.Error):
            return [Close(f"cloud refused the connection: {msg.code}: {msg.reason}")]
        if not isinstance(msg, p.Welcome):
            return [Close(f"expected WELCOME, got {type(msg).__name__}")]
        self.prompt = msg.prompt or self.prompt
        out: list[Action] = []
        for g in self.segments.values():
            g.acked = g.sent = msg.segments.get(g.key, 0)
            g.seal_sent = False
            if g.conflict or g.confirmed:
                continue
            if g.acked > g.durable and g.sealed:
                g.conflict = (f"the cloud holds {g.acked} B of {g.key} but the car's sealed "
                              f"copy has {g.durable} B")
                log.error("uplink: %s", g.conflict)
            elif g.key in msg.complete and g.sealed and g.acked == g.durable and g.sha256:
                out.append(Confirm(g.key, g.path, g.sha256))
        self.connected = True
        return out

    def disconnected(self) -> None:
        """The connection ended; what was in flight is resent after the next WELCOME."""
        self.connected = False

    # -- shipping -------------------------------------------------------------------

    def next_append(self, capacity_for: Callable[[str], int]) -> AppendPlan | None:
        """The next range to send within the window, or None. ``capacity_for(key)`` gives
        the data bytes one frame of that key may carry on this connection."""
        room = self.window_bytes - self.inflight()
        if room <= 0:
            return None
        order = self.pending()
        behind = sum(max(0, g.durable - g.sent) for g in order)
        for g in order:
            if g.sent < g.durable:
                n = min(capacity_for(g.key), g.durable - g.sent, room)
                if n > 0:
                    return AppendPlan(g.key, g.path, g.sent, n,
                                      behind > self.bulk_threshold_bytes)
        return None

    def appended(self, key: str, n: int) -> None:
        """``n`` bytes of ``key`` from its sent offset went out."""
        self.segments[key].sent += n

    def short_read(self, key: str, got: int) -> None:
        """The segment file is shorter than its durable length: not shipped any more."""
        g = self.segments[key]
        g.conflict = (f"{g.path} is shorter ({g.sent + got} B) than its durable length "
                      f"{g.durable} B")
        log.error("uplink: %s", g.conflict)

    def next_seal(self) -> p.Seal | None:
        """A SEAL for a sealed segment the cloud holds whole, once per connection."""
        for g in self.pending():
            if g.sealed and not g.seal_sent and g.acked == g.durable and g.sha256:
                g.seal_sent = True
                return p.Seal(g.key, g.durable, g.sha256)
        return None

    # -- what the cloud says --------------------------------------------------------

    def receive(self, msg: p.Message, now_ns: int) -> list[Action]:
        """One message from the cloud after the handshake."""
        if isinstance(msg, p.Ack):
            g = self.segments.get(msg.segment)
            if g is not None and msg.durable > g.acked:
                self.acked_bytes += msg.durable - g.acked
                g.acked = msg.durable
                g.sent = max(g.sent, g.acked)
                self.healthy = True
            return []
        if isinstance(msg, p.Sealed):
            g = self.segments.get(msg.segment)
            if g is not None and msg.ok and g.sha256:
                return [Confirm(g.key, g.path, g.sha256)]
            if g is not None:
                g.conflict = f"cloud refused the seal of {g.key}: {msg.reason}"
                log.error("uplink: %s", g.conflict)
            return []
        if isinstance(msg, p.Ping):
            return [Send(p.Pong(msg.t_ns, now_ns))]
        if isinstance(msg, p.Pong):
            self.rtt_ms = max(0.0, (now_ns - msg.echo_t_ns) / 1e6)
            return []
        if isinstance(msg, p.Command):
            return [RunCommand(msg)]
        if isinstance(msg, p.Error):
            g = self.segments.get(msg.segment) if msg.segment else None
            if g is not None and msg.code == "offset":
                g.offset_errors += 1
                if g.offset_errors >= 3:
                    g.conflict = f"cloud keeps refusing {g.key}: {msg.reason}"
                    log.error("uplink: %s; not shipping it any more", g.conflict)
            if msg.code == "coding":  # its zstd differs: plain compressed APPENDs
                self.recode_refused = True
            return [Close(f"cloud closed the connection: {msg.code}: {msg.reason}")]
        return [Close(f"unexpected {type(msg).__name__} from the cloud")]

    def confirmed(self, key: str) -> None:
        """The loop marked ``key`` confirmed on disk: it is done."""
        self.segments[key].confirmed = True

    def deleted(self, key: str) -> None:
        """The segment file is gone (retention, once the required destinations had it):
        not shipped, not tracked again."""
        self.gone.add(key)
        self.segments.pop(key, None)

    def status(self) -> dict[str, Any]:
        """The session's part of the uplink status."""
        segs = list(self.segments.values())
        pending = [g for g in segs if not g.confirmed]
        return {"connected": self.connected,
                "backlog_bytes": sum(max(0, g.durable - g.acked) for g in pending),
                "acked_bytes": self.acked_bytes,
                "segments_confirmed": len(segs) - len(pending),
                "segments_pending": len(pending),
                "conflicts": [g.conflict for g in segs if g.conflict],
                "segments_deleted_unshipped": len(self.gone),
                "rtt_ms": self.rtt_ms, "prompt": self.prompt}


# -- the cloud's side -----------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class CloudPolicy:
    """What every cloud session of a receiver shares: who may connect, and the limits."""

    tokens: Mapping[str, str] | None = None  # None: any valid vehicle id is accepted
    server_name: str = "sungate-cloud"
    max_frame: int = p.DEFAULT_MAX_FRAME
    heartbeat_s: float = 20.0
    handshake_timeout_s: float = 10.0
    prompt: str = ""
    compression: bool = True  # accept the zstd stream and APPEND_CODED (protocol 2)
    command_resend_s: float = 10.0


def authenticate(policy: CloudPolicy, hello: p.Hello, peercert: Any = None) -> str:
    """"" when ``hello`` may proceed, else the reason.

    A verified client certificate must name the HELLO vehicle (DNS SAN or CN) and then
    stands for the token; without one the token decides.
    """
    if peercert:
        names = {v for k, v in peercert.get("subjectAltName", ()) if k == "DNS"}
        names |= {v for rdn in peercert.get("subject", ()) for k, v in rdn
                  if k == "commonName"}
        if hello.vehicle not in names:
            return (f"client certificate for {sorted(names)} does not match vehicle "
                    f"{hello.vehicle!r}")
        return ""
    if policy.tokens is None:
        return ""
    expected = policy.tokens.get(hello.vehicle)
    if expected is None:
        return f"unknown vehicle {hello.vehicle!r}"
    if hello.token is None or not hmac.compare_digest(hello.token.encode(),
                                                      expected.encode()):
        return f"wrong token for vehicle {hello.vehicle!r}"
    return ""


@dataclass
class CloudSession:
    """The cloud's side of one connection: ``hello`` → ``open`` → ``closed``."""

    policy: CloudPolicy
    peercert: Any = None
    state: str = "hello"
    hello_msg: p.Hello | None = None
    evicted: bool = False
    zstd: bool = False  # the car's frames after WELCOME may be compressed
    sent_commands: dict[str, float] = field(default_factory=dict)  # id -> when (s)

    @property
    def vehicle(self) -> str:
        """The authenticated vehicle ("" before HELLO)."""
        return self.hello_msg.vehicle if self.hello_msg is not None else ""

    @property
    def peer_max_frame(self) -> int:
        """The largest frame the car takes."""
        return self.hello_msg.max_frame if self.hello_msg is not None else p.DEFAULT_MAX_FRAME

    def refuse(self, code: str, reason: str, segment: str | None = None) -> Close:
        """End the connection with an ERROR saying why."""
        self.state = "closed"
        return Close(f"{code}: {reason}", p.Error(code, reason, segment))

    def receive(self, msg: p.Message, now_ns: int) -> list[Action]:
        """One message from the car (``now_ns``: UTC, for PONG)."""
        if self.state == "hello":
            if not isinstance(msg, p.Hello):
                return [self.refuse("protocol", f"expected HELLO, got {type(msg).__name__}")]
            why = authenticate(self.policy, msg, self.peercert)
            if why:
                return [self.refuse("auth", why)]
            self.hello_msg = msg
            self.state = "admitting"
            return [Admit(msg)]
        if self.state != "open":
            return [self.refuse("protocol", f"{type(msg).__name__} before WELCOME")]
        if isinstance(msg, (p.Append, p.AppendCoded)):
            return [Close("evicted")] if self.evicted else [Store(msg)]
        if isinstance(msg, p.Seal):
            return [] if self.evicted else [Verify(msg)]
        if isinstance(msg, p.Ping):
            return [Send(p.Pong(msg.t_ns, now_ns))]
        if isinstance(msg, p.Pong):
            return []
        if isinstance(msg, p.CommandResult):
            return [Answered(msg)]
        if isinstance(msg, p.Error):
            self.state = "closed"
            return [Close(f"vehicle {self.vehicle} closes: {msg.code}: {msg.reason}")]
        return [self.refuse("protocol", f"vehicle {self.vehicle}: unexpected "
                            f"{type(msg).__name__} after the handshake")]

    def frame_error(self, exc: p.ProtocolError) -> Close:
        """The car's bytes did not make a frame."""
        if self.state == "hello":
            return self.refuse("protocol", f"bad HELLO frame: {exc}")
        code = "limit" if isinstance(exc, p.FrameLimitError) else "protocol"
        return self.refuse(code, f"vehicle {self.vehicle}: {exc}")

    def timed_out(self, idle_s: float) -> Close:
        """Nothing arrived for ``idle_s`` (the handshake timeout before HELLO)."""
        if self.state == "hello":
            return self.refuse("limit", "no HELLO within the handshake timeout of "
                               f"{self.policy.handshake_timeout_s:g} s")
        return self.refuse("limit", f"vehicle {self.vehicle}: nothing received for "
                           f"{idle_s:g} s")

    def welcome(self, lengths: Mapping[str, int], complete: Mapping[str, int]) -> p.Welcome:
        """The WELCOME once the stored (synced) ``lengths`` of the offered segments and the
        catalog's ``complete`` (sealed) lengths are known; the session is open."""
        hello = self.hello_msg
        assert hello is not None and self.state == "admitting"
        self.zstd = self.policy.compression and p.COMPRESSION_ZSTD in hello.compression
        self.state = "open"
        return p.Welcome(self.policy.server_name, self.policy.max_frame,
                         self.policy.heartbeat_s, {k: v for k, v in lengths.items() if v},
                         # complete only when the copy really has the sealed length
                         tuple(sorted(k for k, n in lengths.items()
                                      if n and complete.get(k) == n)),
                         self.policy.prompt, p.COMPRESSION_ZSTD if self.zstd else "",
                         self.zstd and hello.recode == p.RECODE_RECIPE)

    def stored(self, segment: str, durable: int) -> Send:
        """The APPEND is durable: ACK the segment's durable length."""
        return Send(p.Ack(segment, durable))

    def verified(self, seal: p.Seal, why: str) -> Send:
        """The SEAL was checked (``why`` empty when the copy matches)."""
        return Send(p.Sealed(seal.segment, not why, why))

    def evict(self) -> Close:
        """A newer connection of the same vehicle took over: this one may not write."""
        self.evicted = True
        return self.refuse("busy", "evicted by a newer connection")

    def commands_due(self, pending: Iterable[Any], now_s: float) -> list[p.Command]:
        """Of the vehicle's pending commands (objects with id, kind, args, expires_ns), the
        ones to send now: never sent on this connection, or not answered for
        ``command_resend_s``."""
        out: list[p.Command] = []
        for cmd in pending:
            last = self.sent_commands.get(cmd.id)
            if last is not None and now_s - last < self.policy.command_resend_s:
                continue
            self.sent_commands[cmd.id] = now_s
            out.append(p.Command(cmd.id, cmd.kind, cmd.args, cmd.expires_ns))
        return out

