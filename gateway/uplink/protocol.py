"""The uplink wire protocol (docs/protocols/uplink.md): a sans-IO codec for both sides.

Bytes in, messages out (:class:`FrameDecoder`); messages in, bytes out (:func:`encode`).
A frame is ``"SG" | version u8 | type u8 | flags u16 | length u32 | payload | crc32 u32``.
The announced length is checked against ``max_frame`` before any payload is buffered,
so a hostile peer cannot make either side allocate more than one frame. A malformed
frame puts the decoder in a failed state that carries the reason: the connection is
then closed, nothing is acked.

Transport compression (protocol 2, negotiated in HELLO/WELCOME): the gateway's frames
may carry a payload compressed by one of two zstd streams of the connection (flags
``FLAG_ZSTD`` for live data at a high level, ``FLAG_ZSTD_BULK`` for catch-up at a fast
one), each flushed per frame, so its window spans frames. The decoder inflates such a payload into
at most ``max_frame`` bytes, refusing more before it is allocated (a zip bomb is a
:class:`FrameLimitError`). APPEND_CODED carries an APPEND's data as pieces: literal bytes
and zstd frames the receiver re-creates from their content (MCAP chunks; see
:class:`Recompress`), so already-compressed chunks go over the wire as their content.
"""

from __future__ import annotations

import json
import re
import struct
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import zstandard

from gateway.core.errors import ProtocolError

MAGIC = b"SG"
VERSION = 1  # of the framing (the header's version byte)
PROTOCOL = 2  # of the messages, in HELLO: 2 adds compression and APPEND_CODED
FLAG_ZSTD = 0x0001  # the payload is the next piece of the connection's live zstd stream
FLAG_ZSTD_BULK = 0x0002  # ... of its bulk (catch-up) zstd stream
KNOWN_FLAGS = FLAG_ZSTD | FLAG_ZSTD_BULK
COMPRESSION_ZSTD = "zstd"
ZSTD_WINDOW_LOG_MAX = 18  # 256 KiB per stream: the receiver's memory per car stays small
DEFAULT_LEVEL = 16  # live stream: ~1.3 % of a core at the reference car's rate
DEFAULT_BULK_LEVEL = 3  # bulk stream: >1 GB/s on incompressible data, ~250 MB/s on MCAP
# A Recompress piece is re-created with zstandard.compress(content, 3) (what the mcap
# writer does); the recipe names the zstd library so both sides produce the same bytes.
RECODE_LEVEL = 3
RECODE_RECIPE = "zstd-{}.{}.{}-l3".format(*zstandard.ZSTD_VERSION)
HEADER = struct.Struct("<2sBBHI")  # magic, version, type, flags, payload length
TRAILER = struct.Struct("<I")
OVERHEAD = HEADER.size + TRAILER.size
DEFAULT_MAX_FRAME = 1 << 20  # 1 MiB, announced in HELLO/WELCOME
ABSOLUTE_MAX_FRAME = 16 << 20
ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
SEGMENT_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}/seg-\d{6}\.mcap")
_APPEND_HEAD = struct.Struct("<HQ")  # key length, offset


class FrameLimitError(ProtocolError):
    """A frame over a size limit: its announced length, or its inflated payload."""


class CodingError(ProtocolError):
    """A coded piece the receiver cannot re-create exactly (ERROR code ``coding``)."""


def check_id(value: object, what: str) -> str:
    """A vehicle or session id, or ProtocolError (no path traversal, ever)."""
    if not isinstance(value, str) or not ID_RE.fullmatch(value):
        raise ProtocolError(f"bad {what} {value!r}: must match {ID_RE.pattern}")
    return value


def check_segment(value: object) -> str:
    """A segment key ``<session>/seg-NNNNNN.mcap``, or ProtocolError."""
    if not isinstance(value, str) or not SEGMENT_RE.fullmatch(value):
        raise ProtocolError(f"bad segment key {value!r}: must be <session>/seg-NNNNNN.mcap")
    return value


def _int(d: Mapping[str, Any], key: str, lo: int = 0, hi: int = 2**63 - 1) -> int:
    v = d.get(key)
    if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
        raise ProtocolError(f"field {key!r} must be an integer in [{lo}, {hi}], got {v!r}")
    return v


def _str(d: Mapping[str, Any], key: str, *, optional: bool = False, max_len: int = 4096
         ) -> str | None:
    v = d.get(key)
    if v is None and optional:
        return None
    if not isinstance(v, str) or len(v) > max_len:
        raise ProtocolError(f"field {key!r} must be a string of at most {max_len} chars")
    return v


def _sha(d: Mapping[str, Any], key: str, *, optional: bool = False) -> str | None:
    v = _str(d, key, optional=optional, max_len=64)
    if v is not None and not re.fullmatch(r"[0-9a-f]{64}", v):
        raise ProtocolError(f"field {key!r} must be a lowercase hex sha256")
    return v


# -- messages ------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SegmentOffer:
    """What the gateway holds of one segment: durable length, sealed, final digest."""

    segment: str
    durable: int
    sealed: bool = False
    sha256: str | None = None

    def to_obj(self) -> dict[str, Any]:
        """JSON form."""
        return {"segment": self.segment, "durable": self.durable, "sealed": self.sealed,
                "sha256": self.sha256}

    @classmethod
    def from_obj(cls, d: Any) -> SegmentOffer:
        """Validated from JSON."""
        if not isinstance(d, dict):
            raise ProtocolError("a segment entry must be an object")
        sealed = d.get("sealed", False)
        if not isinstance(sealed, bool):
            raise ProtocolError("field 'sealed' must be a boolean")
        return cls(check_segment(d.get("segment")), _int(d, "durable"), sealed,
                   _sha(d, "sha256", optional=True))


class Message:
    """Base of the protocol's messages; ``TYPE`` is the frame type byte."""

    TYPE: ClassVar[int]

    def payload(self) -> bytes:
        """The frame payload."""
        return json.dumps(self._obj(), separators=(",", ":")).encode()

    def _obj(self) -> dict[str, Any]:
        raise NotImplementedError

    @classmethod
    def parse(cls, payload: bytes) -> Message:
        """The message from a frame payload, validated."""
        try:
            obj = json.loads(payload)
        except (ValueError, UnicodeDecodeError) as exc:
            raise ProtocolError(f"{cls.__name__}: payload is not JSON: {exc}") from None
        if not isinstance(obj, dict):
            raise ProtocolError(f"{cls.__name__}: payload must be a JSON object")
        return cls._from(obj)

    @classmethod
    def _from(cls, d: dict[str, Any]) -> Message:
        raise NotImplementedError


@dataclass(frozen=True, slots=True)
class Hello(Message):
    """Gateway → cloud: who I am, what I hold, how big my frames may be."""

    TYPE: ClassVar[int] = 1
    vehicle: str
    token: str | None = None
    boot_id: str = ""
    software: str = ""
    max_frame: int = DEFAULT_MAX_FRAME
    segments: tuple[SegmentOffer, ...] = ()
    compression: tuple[str, ...] = ()  # offered, e.g. ("zstd",); protocol 2
    recode: str = ""  # the client's RECODE_RECIPE when it would send APPEND_CODED

    def _obj(self) -> dict[str, Any]:
        return {"protocol": PROTOCOL, "vehicle": self.vehicle, "token": self.token,
                "boot_id": self.boot_id, "software": self.software,
                "max_frame": self.max_frame, "segments": [s.to_obj() for s in self.segments],
                "compression": list(self.compression), "recode": self.recode}

    @classmethod
    def _from(cls, d: dict[str, Any]) -> Hello:
        segs = d.get("segments", [])
        if not isinstance(segs, list) or len(segs) > 100_000:
            raise ProtocolError("field 'segments' must be a list (at most 100000)")
        comp = d.get("compression", [])
        if not isinstance(comp, list) or len(comp) > 8 or not all(
                isinstance(c, str) and len(c) <= 32 for c in comp):
            raise ProtocolError("field 'compression' must be a list of at most 8 names")
        return cls(check_id(d.get("vehicle"), "vehicle id"), _str(d, "token", optional=True,
                   max_len=512), _str(d, "boot_id", max_len=64) or "",
                   _str(d, "software", max_len=128) or "",
                   _int(d, "max_frame", 64, ABSOLUTE_MAX_FRAME),
                   tuple(SegmentOffer.from_obj(s) for s in segs), tuple(comp),
                   _str(d, "recode", optional=True, max_len=64) or "")


@dataclass(frozen=True, slots=True)
class Welcome(Message):
    """Cloud → gateway: where each segment stands, limits, heartbeat, the prompt."""

    TYPE: ClassVar[int] = 2
    server: str = ""
    max_frame: int = DEFAULT_MAX_FRAME
    heartbeat_s: float = 20.0
    segments: Mapping[str, int] = field(default_factory=dict)  # key → durable length
    complete: tuple[str, ...] = ()  # sealed and verified in the cloud
    prompt: str = ""
    compression: str = ""  # chosen from HELLO's offer ("" = none); protocol 2
    recode: bool = False  # APPEND_CODED accepted (same RECODE_RECIPE on both sides)

    def _obj(self) -> dict[str, Any]:
        return {"server": self.server, "max_frame": self.max_frame,
                "heartbeat_s": self.heartbeat_s, "segments": dict(self.segments),
                "complete": list(self.complete), "prompt": self.prompt,
                "compression": self.compression, "recode": self.recode}

    @classmethod
    def _from(cls, d: dict[str, Any]) -> Welcome:
        segs = d.get("segments", {})
        if not isinstance(segs, dict):
            raise ProtocolError("field 'segments' must be an object")
        hb = d.get("heartbeat_s")
        if not isinstance(hb, (int, float)) or isinstance(hb, bool) or not 1 <= hb <= 3600:
            raise ProtocolError("field 'heartbeat_s' must be a number in [1, 3600]")
        complete = d.get("complete", [])
        if not isinstance(complete, list):
            raise ProtocolError("field 'complete' must be a list")
        comp = _str(d, "compression", optional=True, max_len=32) or ""
        if comp not in ("", COMPRESSION_ZSTD):
            raise ProtocolError(f"field 'compression': unknown {comp!r}")
        recode = d.get("recode", False)
        if not isinstance(recode, bool):
            raise ProtocolError("field 'recode' must be a boolean")
        return cls(_str(d, "server", max_len=128) or "", _int(d, "max_frame", 64,
                   ABSOLUTE_MAX_FRAME), float(hb),
                   {check_segment(k): _int(segs, k) for k in segs},
                   tuple(check_segment(c) for c in complete),
                   _str(d, "prompt", max_len=4096) or "", comp, recode)


@dataclass(frozen=True, slots=True)
class Append(Message):
    """Gateway → cloud: ``data`` of ``segment`` starting at byte ``offset``."""

    TYPE: ClassVar[int] = 3
    segment: str
    offset: int
    data: bytes

    def payload(self) -> bytes:
        key = self.segment.encode()
        return _APPEND_HEAD.pack(len(key), self.offset) + key + self.data

    @classmethod
    def parse(cls, payload: bytes) -> Append:
        key, offset, start = _append_head(payload, "APPEND")
        return cls(key, offset, bytes(payload[start:]))


def _append_head(payload: bytes, what: str) -> tuple[str, int, int]:
    """(segment key, offset, where the rest starts) of an APPEND-like payload."""
    if len(payload) < _APPEND_HEAD.size:
        raise ProtocolError(f"{what} payload shorter than its header")
    n, offset = _APPEND_HEAD.unpack_from(payload)
    start = _APPEND_HEAD.size
    if n > 128 or start + n > len(payload):
        raise ProtocolError(f"{what} segment key of {n} bytes does not fit")
    try:
        key = bytes(payload[start : start + n]).decode()
    except UnicodeDecodeError:
        raise ProtocolError(f"{what} segment key is not UTF-8") from None
    if offset > 2**63 - 1:
        raise ProtocolError(f"{what} offset out of range")
    return check_segment(key), offset, start + n


@dataclass(frozen=True, slots=True)
class Literal:
    """A piece of APPEND_CODED: these bytes, as they are."""

    data: bytes

    KIND: ClassVar[int] = 0
    HEAD: ClassVar[struct.Struct] = struct.Struct("<BI")

    @property
    def out_len(self) -> int:
        """Bytes of segment data this piece stands for."""
        return len(self.data)

    def wire(self) -> bytes:
        """Encoded piece."""
        return self.HEAD.pack(self.KIND, len(self.data)) + self.data


@dataclass(frozen=True, slots=True)
class Recompress:
    """A piece of APPEND_CODED: the zstd frame ``zstandard.compress(content, 3)``.

    ``out_len`` and ``out_crc`` (CRC-32 of the frame) let the receiver check that it
    re-created exactly the bytes the car holds; a mismatch is a :class:`CodingError`.
    """

    content: bytes
    out_len: int
    out_crc: int

    KIND: ClassVar[int] = 1
    HEAD: ClassVar[struct.Struct] = struct.Struct("<BIII")  # kind, out_len, crc, len

    def wire(self) -> bytes:
        """Encoded piece."""
        return self.HEAD.pack(self.KIND, self.out_len, self.out_crc,
                              len(self.content)) + self.content

    def expand(self, zc: Any = None) -> bytes:
        """The zstd frame, re-created and checked; ``zc`` a reusable
        ``ZstdCompressor(level=RECODE_LEVEL)`` (not shared between threads)."""
        out = (zc or zstandard.ZstdCompressor(level=RECODE_LEVEL)).compress(self.content)
        if len(out) != self.out_len or zlib.crc32(out) != self.out_crc:
            raise CodingError(f"re-compressing {len(self.content)} B gave {len(out)} B "
                              f"(crc {zlib.crc32(out):08x}), the car's frame is "
                              f"{self.out_len} B (crc {self.out_crc:08x}): different zstd")
        return out


Piece = Literal | Recompress
_PIECE_KIND = struct.Struct("<B")


@dataclass(frozen=True, slots=True)
class AppendCoded(Message):
    """Gateway → cloud: like APPEND, with ``data`` given as pieces (protocol 2, recode).

    Binary: ``key_len u16 | offset u64 | key | count u32 | pieces``; a piece is
    ``0 | len u32 | bytes`` (literal) or ``1 | out_len u32 | crc32 u32 | len u32 |
    content`` (the zstd frame ``zstandard.compress(content, 3)``).
    """

    TYPE: ClassVar[int] = 12
    segment: str
    offset: int
    pieces: tuple[Piece, ...]

    @property
    def data_len(self) -> int:
        """Length of the segment data the pieces stand for."""
        return sum(x.out_len for x in self.pieces)

    def payload(self) -> bytes:
        key = self.segment.encode()
        return b"".join([_APPEND_HEAD.pack(len(key), self.offset), key,
                         struct.pack("<I", len(self.pieces)),
                         *(x.wire() for x in self.pieces)])

    @classmethod
    def parse(cls, payload: bytes) -> AppendCoded:
        key, offset, pos = _append_head(payload, "APPEND_CODED")
        view = memoryview(payload)
        if pos + 4 > len(payload):
            raise ProtocolError("APPEND_CODED: piece count missing")
        (count,) = struct.unpack_from("<I", payload, pos)
        pos += 4
        if count > len(payload):  # every piece takes at least one byte
            raise ProtocolError(f"APPEND_CODED: {count} pieces cannot fit")
        pieces: list[Piece] = []
        total = 0
        for i in range(count):
            if pos + 1 > len(payload):
                raise ProtocolError(f"APPEND_CODED: piece {i} missing")
            (kind,) = _PIECE_KIND.unpack_from(payload, pos)
            piece: Piece
            if kind == Literal.KIND and pos + Literal.HEAD.size <= len(payload):
                _, n = Literal.HEAD.unpack_from(payload, pos)
                pos += Literal.HEAD.size
                if pos + n > len(payload):
                    raise ProtocolError(f"APPEND_CODED: literal piece {i} of {n} B does "
                                        "not fit")
                piece = Literal(bytes(view[pos : pos + n]))
            elif kind == Recompress.KIND and pos + Recompress.HEAD.size <= len(payload):
                _, out_len, crc, n = Recompress.HEAD.unpack_from(payload, pos)
                pos += Recompress.HEAD.size
                if pos + n > len(payload):
                    raise ProtocolError(f"APPEND_CODED: recompress piece {i} of {n} B "
                                        "does not fit")
                piece = Recompress(bytes(view[pos : pos + n]), out_len, crc)
            else:
                raise ProtocolError(f"APPEND_CODED: piece {i}: bad kind {kind} or short "
                                    "header")
            pos += n
            total += piece.out_len
            if total > ABSOLUTE_MAX_FRAME:  # before anything is re-created
                raise FrameLimitError(f"APPEND_CODED stands for more than "
                                      f"{ABSOLUTE_MAX_FRAME} B of data")
            pieces.append(piece)
        if pos != len(payload):
            raise ProtocolError(f"APPEND_CODED: {len(payload) - pos} B after the last piece")
        return cls(key, offset, tuple(pieces))

    def expand(self, max_data: int = ABSOLUTE_MAX_FRAME, zc: Any = None) -> Append:
        """The plain APPEND; CodingError when a piece cannot be re-created exactly.

        ``zc``: a reusable ``ZstdCompressor(level=RECODE_LEVEL)`` of the caller's thread.
        """
        if self.data_len > max_data:
            raise FrameLimitError(f"APPEND_CODED stands for {self.data_len} B of data, "
                                  f"more than {max_data} B")
        if zc is None and any(isinstance(x, Recompress) for x in self.pieces):
            zc = zstandard.ZstdCompressor(level=RECODE_LEVEL)
        data = b"".join(x.data if isinstance(x, Literal) else x.expand(zc)
                        for x in self.pieces)
        return Append(self.segment, self.offset, data)


@dataclass(frozen=True, slots=True)
class Ack(Message):
    """Cloud → gateway: ``segment`` is fsynced in the cloud up to ``durable`` (cumulative)."""

    TYPE: ClassVar[int] = 4
    segment: str
    durable: int

    def _obj(self) -> dict[str, Any]:
        return {"segment": self.segment, "durable": self.durable}

    @classmethod
    def _from(cls, d: dict[str, Any]) -> Ack:
        return cls(check_segment(d.get("segment")), _int(d, "durable"))


@dataclass(frozen=True, slots=True)
class Seal(Message):
    """Gateway → cloud: ``segment`` is closed at ``length`` bytes with this sha256."""

    TYPE: ClassVar[int] = 5
    segment: str
    length: int
    sha256: str

    def _obj(self) -> dict[str, Any]:
        return {"segment": self.segment, "length": self.length, "sha256": self.sha256}

    @classmethod
    def _from(cls, d: dict[str, Any]) -> Seal:
        return cls(check_segment(d.get("segment")), _int(d, "length"),
                   _sha(d, "sha256") or "")


@dataclass(frozen=True, slots=True)
class Sealed(Message):
    """Cloud → gateway: the seal was checked (``ok``) or refused (``reason``)."""

    TYPE: ClassVar[int] = 6
    segment: str
    ok: bool
    reason: str = ""

    def _obj(self) -> dict[str, Any]:
        return {"segment": self.segment, "ok": self.ok, "reason": self.reason}

    @classmethod
    def _from(cls, d: dict[str, Any]) -> Sealed:
        ok = d.get("ok")
        if not isinstance(ok, bool):
            raise ProtocolError("field 'ok' must be a boolean")
        return cls(check_segment(d.get("segment")), ok, _str(d, "reason", max_len=1024) or "")


@dataclass(frozen=True, slots=True)
class Ping(Message):
    """Either way: a heartbeat carrying the sender's clock."""

    TYPE: ClassVar[int] = 7
    t_ns: int

    def _obj(self) -> dict[str, Any]:
        return {"t_ns": self.t_ns}

    @classmethod
    def _from(cls, d: dict[str, Any]) -> Ping:
        return cls(_int(d, "t_ns"))


@dataclass(frozen=True, slots=True)
class Pong(Message):
    """The answer to a PING: its time echoed, and the answerer's clock."""

    TYPE: ClassVar[int] = 8
    echo_t_ns: int
    t_ns: int

    def _obj(self) -> dict[str, Any]:
        return {"echo_t_ns": self.echo_t_ns, "t_ns": self.t_ns}

    @classmethod
    def _from(cls, d: dict[str, Any]) -> Pong:
        return cls(_int(d, "echo_t_ns"), _int(d, "t_ns"))


@dataclass(frozen=True, slots=True)
class Error(Message):
    """Either way: why the connection is about to close (or a request was refused)."""

    TYPE: ClassVar[int] = 9
    code: str
    reason: str = ""
    segment: str | None = None  # the segment an ``offset``/``seal`` error is about

    def _obj(self) -> dict[str, Any]:
        obj: dict[str, Any] = {"code": self.code, "reason": self.reason}
        if self.segment is not None:
            obj["segment"] = self.segment
        return obj

    @classmethod
    def _from(cls, d: dict[str, Any]) -> Error:
        seg = d.get("segment")
        return cls(_str(d, "code", max_len=64) or "", _str(d, "reason", max_len=1024) or "",
                   None if seg is None else check_segment(seg))


@dataclass(frozen=True, slots=True)
class Command(Message):
    """Cloud → gateway: a command, delivered at least once, applied once (by ``id``)."""

    TYPE: ClassVar[int] = 10
    id: str
    kind: str
    args: Mapping[str, Any] = field(default_factory=dict)
    expires_ns: int = 0  # 0: never

    def _obj(self) -> dict[str, Any]:
        return {"id": self.id, "kind": self.kind, "args": dict(self.args),
                "expires_ns": self.expires_ns}

    @classmethod
    def _from(cls, d: dict[str, Any]) -> Command:
        args = d.get("args", {})
        if not isinstance(args, dict):
            raise ProtocolError("field 'args' must be an object")
        return cls(check_id(d.get("id"), "command id"),
                   check_id(d.get("kind"), "command kind"), args, _int(d, "expires_ns"))


@dataclass(frozen=True, slots=True)
class CommandResult(Message):
    """Gateway → cloud: the answer to command ``id``."""

    TYPE: ClassVar[int] = 11
    id: str
    ok: bool
    result: Mapping[str, Any] = field(default_factory=dict)

    def _obj(self) -> dict[str, Any]:
        return {"id": self.id, "ok": self.ok, "result": dict(self.result)}

    @classmethod
    def _from(cls, d: dict[str, Any]) -> CommandResult:
        ok = d.get("ok")
        result = d.get("result", {})
        if not isinstance(ok, bool) or not isinstance(result, dict):
            raise ProtocolError("fields 'ok' (boolean) and 'result' (object) required")
        return cls(check_id(d.get("id"), "command id"), ok, result)


MESSAGES: Mapping[int, type[Message]] = {
    m.TYPE: m for m in (Hello, Welcome, Append, Ack, Seal, Sealed, Ping, Pong, Error,
                        Command, CommandResult, AppendCoded)
}


# -- framing -------------------------------------------------------------------------------


def encode(message: Message, *, max_frame: int = ABSOLUTE_MAX_FRAME) -> bytes:
    """The frame bytes of ``message``; refuses a payload over ``max_frame``."""
    return _frame(message.TYPE, 0, message.payload(), max_frame, type(message).__name__)


def _frame(ftype: int, flags: int, payload: bytes, max_frame: int, name: str) -> bytes:
    if len(payload) > max_frame:
        raise FrameLimitError(f"{name} payload of {len(payload)} B exceeds max_frame "
                              f"{max_frame} B")
    head = HEADER.pack(MAGIC, VERSION, ftype, flags, len(payload))
    return head + payload + TRAILER.pack(zlib.crc32(payload, zlib.crc32(head)))


def append_capacity(segment: str, max_frame: int) -> int:
    """How many data bytes one APPEND frame of ``segment`` may carry."""
    return max_frame - _APPEND_HEAD.size - len(segment.encode())


def compressed_budget(max_frame: int) -> int:
    """The largest payload whose zstd form surely fits ``max_frame`` (ZSTD_compressBound)."""
    return max_frame - (max_frame >> 7) - 1024


class ZstdContexts:
    """The zstd compression contexts of one peer, kept across its connections.

    The live (level 16) context is ~5 MiB; made and freed per connection, glibc keeps
    the freed memory in the thread's arena, where other allocations split it, and the
    car's RSS moved by megabytes with each reconnect. Each connection starts a new
    stream on the same context (:meth:`FrameEncoder.close` ends it), one at a time.
    """

    def __init__(self) -> None:
        self._made: dict[tuple[int, int], zstandard.ZstdCompressor] = {}

    def __len__(self) -> int:
        return len(self._made)

    def compressor(self, level: int, window_log: int) -> zstandard.ZstdCompressor:
        """The context for ``level`` and ``window_log`` (made on first use)."""
        z = self._made.get((level, window_log))
        if z is None:
            # tables sized for the window, not for the level's default (4 MiB, not 33)
            base = zstandard.ZstdCompressionParameters.from_level(level)
            params = zstandard.ZstdCompressionParameters.from_level(
                level, window_log=window_log, hash_log=min(base.hash_log, window_log + 1),
                chain_log=min(base.chain_log, window_log + 1))
            z = self._made[(level, window_log)] = zstandard.ZstdCompressor(
                compression_params=params)
        return z


class FrameEncoder:
    """Messages in, frame bytes out, with the connection's zstd streams when negotiated.

    One encoder per connection and direction: compressed frames must reach the peer in
    the order they were encoded (a stream's window spans frames). ``level`` is the live
    stream's zstd level (None: no compression); the bulk stream (``bulk_level``) is made
    on first use, on a context of ``contexts`` (a private one when None).
    """

    def __init__(self, level: int | None = None, bulk_level: int = DEFAULT_BULK_LEVEL,
                 window_log: int = ZSTD_WINDOW_LOG_MAX,
                 contexts: ZstdContexts | None = None) -> None:
        self.level = level
        self.bulk_level = bulk_level
        self.window_log = min(window_log, ZSTD_WINDOW_LOG_MAX)
        self._own_contexts = contexts is None
        self._contexts = ZstdContexts() if contexts is None else contexts
        self._streams: dict[int, Any] = {}
        self.payload_bytes = 0  # before compression
        self.wire_bytes = 0  # frames as sent

    @property
    def compressing(self) -> bool:
        """True when this connection's frames may be compressed."""
        return self.level is not None

    def _stream(self, flag: int) -> Any:
        z = self._streams.get(flag)
        if z is None:
            assert self.level is not None
            level = self.level if flag == FLAG_ZSTD else self.bulk_level
            # a new frame on the kept context (compressobj resets its session)
            z = self._streams[flag] = self._contexts.compressor(
                level, self.window_log).compressobj()
        return z

    def close(self) -> None:
        """End the streams (the connection is over; no more frames); a private context
        goes now, not at the next full GC."""
        self._streams.clear()
        self.level = None
        if self._own_contexts:
            self._contexts = ZstdContexts()

    def encode(self, message: Message, *, max_frame: int = ABSOLUTE_MAX_FRAME,
               compress: bool = False, bulk: bool = False) -> bytes:
        """The frame of ``message``; compressed (live or ``bulk`` stream) when asked and
        negotiated.

        A compressed payload must be at most :func:`compressed_budget` before
        compression, so its frame fits ``max_frame`` whatever the data.
        """
        payload = message.payload()
        self.payload_bytes += len(payload)
        flags = 0
        if compress and self.level is not None:
            budget = compressed_budget(max_frame)
            if len(payload) > budget:
                raise FrameLimitError(f"{type(message).__name__} payload of {len(payload)} B "
                                      f"exceeds the compressed-frame budget {budget} B")
            flags = FLAG_ZSTD_BULK if bulk else FLAG_ZSTD
            z = self._stream(flags)
            payload = z.compress(payload) + z.flush(zstandard.COMPRESSOBJ_FLUSH_BLOCK)
        frame = _frame(message.TYPE, flags, payload, max_frame, type(message).__name__)
        self.wire_bytes += len(frame)
        return frame


class _BoundedSink:
    """Collects inflated bytes; refuses to grow past ``limit`` (raises before allocating)."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.buf = bytearray()

    def write(self, data: bytes) -> int:
        if len(self.buf) + len(data) > self.limit:
            raise FrameLimitError(f"compressed payload inflates to more than max_frame "
                                  f"{self.limit} B")
        self.buf += data
        return len(data)


@dataclass
class FrameDecoder:
    """Bytes in, messages out; the first malformed frame fails the decoder for good."""

    max_frame: int = DEFAULT_MAX_FRAME
    frames: int = 0
    error: ProtocolError | None = None
    wire_bytes: int = 0  # of the complete frames decoded
    payload_bytes: int = 0  # the same, payloads after inflation
    _buf: bytearray = field(default_factory=bytearray)
    _sink: _BoundedSink | None = None
    _inflate: dict[int, Any] | None = None  # flag -> that stream's decompressor

    def enable_decompression(self) -> None:
        """Accept ``FLAG_ZSTD``/``FLAG_ZSTD_BULK`` frames from now on (after WELCOME
        chose ``zstd``)."""
        if self._inflate is None:
            self._sink = _BoundedSink(self.max_frame)
            self._inflate = {}

    def close(self) -> None:
        """Free the zstd contexts now; the decoder accepts nothing more."""
        self._inflate = {} if self._inflate is not None else None
        self.error = self.error or ProtocolError("decoder closed")

    def _inflater(self, flag: int) -> Any:
        assert self._inflate is not None and self._sink is not None
        w = self._inflate.get(flag)
        if w is None:
            w = self._inflate[flag] = zstandard.ZstdDecompressor(
                max_window_size=1 << ZSTD_WINDOW_LOG_MAX).stream_writer(
                    # one output buffer holds a whole honest frame: the writer hands
                    # over everything it inflated before write() returns (no lag)
                    self._sink, write_size=self.max_frame + (1 << 18),
                    write_return_read=True)
        return w

    def feed(self, data: bytes) -> list[Message]:
        """Consume ``data``; return the complete messages in it (none once failed)."""
        if self.error is not None:
            return []
        self._buf += data
        out: list[Message] = []
        while len(self._buf) >= HEADER.size:
            magic, version, ftype, flags, length = HEADER.unpack_from(self._buf)
            problem = None
            if magic != MAGIC:
                problem = f"bad magic {bytes(magic)!r}"
            elif version != VERSION:
                problem = f"unsupported protocol version {version}"
            elif ftype not in MESSAGES:
                problem = f"unknown frame type {ftype}"
            elif flags & ~KNOWN_FLAGS:
                problem = f"unknown frame flags 0x{flags:04x}"
            elif flags == KNOWN_FLAGS:
                problem = "frame flags name both zstd streams"
            elif flags and self._inflate is None:
                problem = "compressed frame, but compression was not negotiated"
            elif length > self.max_frame:  # before any payload is buffered
                return self._fail(out, f"frame of {length} B exceeds max_frame "
                                  f"{self.max_frame} B", FrameLimitError)
            if problem is not None:
                return self._fail(out, problem)
            total = HEADER.size + length + TRAILER.size
            if len(self._buf) < total:
                break
            frame = bytes(self._buf[:total])
            (crc,) = TRAILER.unpack_from(frame, total - TRAILER.size)
            if zlib.crc32(frame[: total - TRAILER.size]) != crc:
                return self._fail(out, f"CRC mismatch in frame {self.frames + 1}")
            payload = frame[HEADER.size : total - TRAILER.size]
            try:
                if flags:
                    payload = self._inflated(flags, payload)
                out.append(MESSAGES[ftype].parse(payload))
            except ProtocolError as exc:
                return self._fail(out, str(exc), type(exc))
            self.frames += 1
            self.wire_bytes += total
            self.payload_bytes += len(payload)
            del self._buf[:total]
        return out

    def _inflated(self, flag: int, payload: bytes) -> bytes:
        assert self._sink is not None
        self._sink.buf.clear()
        try:
            self._inflater(flag).write(payload)
        except zstandard.ZstdError as exc:
            raise ProtocolError(f"compressed payload is not a valid zstd stream: {exc}"
                                ) from None
        out = bytes(self._sink.buf)
        self._sink.buf.clear()
        return out

    @property
    def buffered(self) -> int:
        """Bytes waiting for the rest of a frame."""
        return len(self._buf)

    def _fail(self, out: list[Message], reason: str,
              kind: type[ProtocolError] = ProtocolError) -> list[Message]:
        self.error = kind(reason)
        self._buf.clear()
        return out
