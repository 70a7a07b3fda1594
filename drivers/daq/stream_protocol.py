"""The sungate DAQ streaming protocol: a sans-IO codec shared by the driver and emulator.

This protocol is the project's own invention (the real USB-2000's wire protocol is
unknown: docs/devices/daq.md, "The board: what is not known");
docs/protocols/usb2000-stream.md specifies it. Host → device:
DAQFlex-style ASCII command lines (``?DEV:MFGSER``, ``AISCAN:RATE=200``,
``AISCAN:START``). Device → host: binary frames, each with a sync word, a kind, a length
protected by a header check, and a CRC-32, so that a lost or corrupted frame is detected
and never glued onto its neighbours. Data frames carry the run number and the index of
their first scan, so every sample keeps its scan index. Layouts are declared once as
tables (:data:`FRAME_HEADER`, :data:`BLOCK_HEADER`, :data:`FRAME_TRAILER`) that both the
encoder and the decoder read.
"""

from __future__ import annotations

import re
import struct
import zlib
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.frame_buffer import FrameBuffer

SYNC = b"\xa5\x5a"
KIND_DATA, KIND_REPLY, KIND_EVENT = 0x01, 0x02, 0x03
KIND_NAMES = {KIND_DATA: "data", KIND_REPLY: "reply", KIND_EVENT: "event"}
MAX_TEXT = 255  # longest reply/event text
MAX_LINE = 128  # longest command line the device accepts
SAMPLE_DTYPE = np.dtype("<u2")  # offset-binary codes, little-endian


@dataclass(frozen=True, slots=True)
class LayoutField:
    """One field of a packed layout: name, struct code, what it holds."""

    name: str
    code: str
    meaning: str


@dataclass(frozen=True, slots=True)
class Layout:
    """A little-endian packed layout declared as a table of fields."""

    name: str
    fields: tuple[LayoutField, ...]

    @property
    def struct(self) -> struct.Struct:
        """The compiled struct."""
        return struct.Struct("<" + "".join(f.code for f in self.fields))

    @property
    def size(self) -> int:
        """Bytes."""
        return self.struct.size

    def pack(self, **values: Any) -> bytes:
        """Bytes from field values by name."""
        return self.struct.pack(*(values[f.name] for f in self.fields))

    def unpack_from(self, buf: bytes | bytearray, offset: int = 0) -> dict[str, Any]:
        """Field values by name."""
        return dict(zip((f.name for f in self.fields), self.struct.unpack_from(buf, offset),
                        strict=True))


FRAME_HEADER = Layout("frame header", (
    LayoutField("sync", "2s", "A5 5A"),
    LayoutField("kind", "B", "01 data block, 02 reply, 03 event"),
    LayoutField("length", "H", "bytes of body that follow the header"),
    LayoutField("check", "B", "0xFF − ((kind + length_lo + length_hi) mod 256)"),
))
BLOCK_HEADER = Layout("data block header", (
    LayoutField("first_scan", "Q", "index of the block's first scan since AISCAN:START"),
    LayoutField("n_scans", "H", "scans in the block"),
    LayoutField("run", "H", "AISCAN:START count since power-up (mod 65536)"),
    LayoutField("n_channels", "B", "samples per scan (the queue length)"),
    LayoutField("flags", "B", "reserved, 0"),
    LayoutField("backlog", "H", "scans still in the device FIFO after this block"),
))
FRAME_TRAILER = Layout("frame trailer", (
    LayoutField("crc32", "I", "CRC-32 (zlib) of kind..end of body"),
))
HEADER_LEN = FRAME_HEADER.size
BLOCK_HEADER_LEN = BLOCK_HEADER.size
TRAILER_LEN = FRAME_TRAILER.size
MAX_BODY = 0xFFFF
_HDR = FRAME_HEADER.struct
_BLK = BLOCK_HEADER.struct
_CRC = FRAME_TRAILER.struct


def max_block_scans(n_channels: int) -> int:
    """Largest block (in scans) that fits one frame."""
    return (MAX_BODY - BLOCK_HEADER_LEN) // (2 * max(1, n_channels))


def header_check(kind: int, length: int) -> int:
    """The header check byte: any single bit flip in kind or length changes it."""
    return 0xFF - ((kind + (length & 0xFF) + (length >> 8)) & 0xFF)


# -- encoding (the device side, and tests) ----------------------------------------------


def encode_frame(kind: int, body: bytes) -> bytes:
    """One frame: header, body, CRC-32 of kind..body."""
    if not 0 <= len(body) <= MAX_BODY:
        raise ValueError(f"frame body of {len(body)} bytes; at most {MAX_BODY}")
    header = FRAME_HEADER.pack(sync=SYNC, kind=kind, length=len(body),
                               check=header_check(kind, len(body)))
    crc = zlib.crc32(body, zlib.crc32(header[2:]))
    return header + body + FRAME_TRAILER.pack(crc32=crc)


def encode_block(first_scan: int, run: int, counts: np.ndarray, *, backlog: int = 0,
                 flags: int = 0) -> bytes:
    """A data frame of ``counts`` (scans × channels, uint16 codes)."""
    codes = np.ascontiguousarray(counts, dtype=SAMPLE_DTYPE)
    if codes.ndim != 2 or not 1 <= codes.shape[1] <= 255:
        raise ValueError(f"counts must be scans × 1..255 channels, got shape {codes.shape}")
    n_scans, n_ch = codes.shape
    header = BLOCK_HEADER.pack(first_scan=first_scan, n_scans=n_scans, run=run & 0xFFFF,
                               n_channels=n_ch, flags=flags, backlog=min(backlog, 0xFFFF))
    return encode_frame(KIND_DATA, header + codes.tobytes())


def encode_reply(text: str) -> bytes:
    """A reply frame (the answer to one command line)."""
    return encode_frame(KIND_REPLY, _text(text))


def encode_event(text: str) -> bytes:
    """An unsolicited event frame, e.g. ``AISCAN:STATUS=OVERRUN``."""
    return encode_frame(KIND_EVENT, _text(text))


def _text(text: str) -> bytes:
    data = text.encode("ascii")
    if len(data) > MAX_TEXT:
        raise ValueError(f"reply text of {len(data)} bytes; at most {MAX_TEXT}")
    return data


# -- decoding (the host side) -----------------------------------------------------------


@dataclass(frozen=True, slots=True)
class DataBlock:
    """A data frame: scans × channels codes with the first scan's index and the run."""

    first_scan: int
    run: int
    counts: np.ndarray
    flags: int = 0
    backlog: int = 0
    offset: int = 0

    @property
    def n_scans(self) -> int:
        """Scans in the block."""
        return int(self.counts.shape[0])

    @property
    def n_channels(self) -> int:
        """Samples per scan."""
        return int(self.counts.shape[1])


@dataclass(frozen=True, slots=True)
class Reply:
    """A reply frame's text (the answer to one command line)."""

    text: str
    offset: int = 0


@dataclass(frozen=True, slots=True)
class Event:
    """An event frame's text, sent without being asked (``AISCAN:STATUS=OVERRUN``)."""

    text: str
    offset: int = 0


Frame = DataBlock | Reply | Event

_MAX_BODY_BY_KIND = {KIND_DATA: MAX_BODY, KIND_REPLY: MAX_TEXT, KIND_EVENT: MAX_TEXT}


@dataclass
class StreamDecoder(FrameBuffer):
    """Bytes in, frames out; never raises on bad input, counts what it skipped and why.

    A candidate frame is accepted only when its header check and its CRC-32 hold; after
    a failure exactly one byte is dropped and the search for the sync word restarts, so
    a good frame right behind garbage is never stepped over. The buffer holds at most one
    frame's worth of unconsumed bytes between calls.
    """

    frames: int = 0
    by_kind: Counter[str] = field(default_factory=Counter)
    errors: Counter[str] = field(default_factory=Counter)

    def feed(self, data: bytes) -> list[Frame]:
        """Consume ``data``; return every complete valid frame in it, in order."""
        buf = self._buf
        buf += data
        out: list[Frame] = []
        i = 0
        n = len(buf)
        while True:
            j = buf.find(SYNC, i)
            if j < 0:
                # Keep a trailing first sync byte: the second may be in the next read.
                end = n - 1 if n > i and buf[n - 1] == SYNC[0] else n
                self.skipped_bytes += end - i
                i = end
                break
            self.skipped_bytes += j - i
            i = j
            if n - i < HEADER_LEN:
                break
            _sync, kind, length, check = _HDR.unpack_from(buf, i)
            if (check != header_check(kind, length) or kind not in _MAX_BODY_BY_KIND
                    or length > _MAX_BODY_BY_KIND[kind]
                    or (kind == KIND_DATA and length < BLOCK_HEADER_LEN)):
                self.errors["bad_header"] += 1
                self.skipped_bytes += 1
                i += 1
                continue
            total = HEADER_LEN + length + TRAILER_LEN
            if n - i < total:
                break
            body_end = i + HEADER_LEN + length
            (crc,) = _CRC.unpack_from(buf, body_end)
            if zlib.crc32(buf[i + 2 : body_end]) != crc:
                self.errors["bad_crc"] += 1
                self.skipped_bytes += 1
                i += 1
                continue
            frame = self._frame(kind, bytes(buf[i + HEADER_LEN : body_end]), self._offset + i)
            if frame is None:  # CRC fine but the content is inconsistent: drop it whole
                self.skipped_bytes += total
            else:
                out.append(frame)
                self.frames += 1
                self.by_kind[KIND_NAMES[kind]] += 1
            i += total
        if i:
            del buf[:i]
            self._offset += i
        return out

    def _frame(self, kind: int, body: bytes, offset: int) -> Frame | None:
        if kind == KIND_DATA:
            first, n_scans, run, n_ch, flags, backlog = _BLK.unpack_from(body, 0)
            if n_ch == 0 or n_scans == 0 or len(body) != BLOCK_HEADER_LEN + 2 * n_scans * n_ch:
                self.errors["bad_block"] += 1
                return None
            counts = np.frombuffer(body, dtype=SAMPLE_DTYPE, offset=BLOCK_HEADER_LEN)
            return DataBlock(first, run, counts.reshape(n_scans, n_ch), flags, backlog, offset)
        try:
            text = body.decode("ascii")
        except UnicodeDecodeError:
            self.errors["bad_text"] += 1
            return None
        return Reply(text, offset) if kind == KIND_REPLY else Event(text, offset)

    def stats(self) -> dict[str, Any]:
        """Counters in the contract's decode-stats form."""
        return {"frames": self.frames, "errors": dict(self.errors),
                "skipped_bytes": self.skipped_bytes, "frames_by_kind": dict(self.by_kind)}


# -- commands (host → device) -----------------------------------------------------------

_COMMAND = re.compile(
    r"(?P<query>\?)?(?P<component>[A-Z]+)(?:\{(?P<index>\d{1,3})\})?"
    r"(?::(?P<prop>[A-Z]+))?(?:=(?P<value>[A-Z0-9.+\-]+))?")


@dataclass(frozen=True, slots=True)
class Command:
    """One parsed command line: ``[?]COMPONENT[{i}][:PROPERTY][=VALUE]``."""

    component: str
    prop: str = ""
    index: int | None = None
    value: str | None = None
    query: bool = False

    @property
    def path(self) -> str:
        """``COMPONENT[{i}][:PROPERTY]`` as it appears in the reply."""
        idx = f"{{{self.index}}}" if self.index is not None else ""
        return f"{self.component}{idx}{':' + self.prop if self.prop else ''}"

    def line(self) -> str:
        """The command as sent (without the line end)."""
        value = f"={self.value}" if self.value is not None else ""
        return f"{'?' if self.query else ''}{self.path}{value}"


def parse_command(line: str) -> Command | None:
    """Parse a command line (case-insensitive); None when it is not well formed."""
    m = _COMMAND.fullmatch(line.strip().upper())
    if m is None or (m["query"] and m["value"] is not None):
        return None
    return Command(m["component"], m["prop"] or "", int(m["index"]) if m["index"] else None,
                   m["value"], bool(m["query"]))


def command_bytes(line: str) -> bytes:
    """A command line as the host sends it (ASCII, ``\\n``-terminated)."""
    data = line.encode("ascii") + b"\n"
    if len(data) > MAX_LINE:
        raise ValueError(f"command {line!r} longer than {MAX_LINE} bytes")
    return data


def nak(line: str) -> str:
    """The reply to a command the device rejects."""
    return f"NAK:{line.strip().upper()}"


def reply_for(sent: str, reply: str) -> bool:
    """True when ``reply`` answers the command line ``sent``.

    ``?X`` is answered by ``X=value``; ``X=v`` by ``X=applied``; ``X`` by ``X`` or
    ``X=value``; any of them by ``NAK:<command>``.
    """
    cmd = parse_command(sent)
    if cmd is None:
        return False
    if reply == nak(sent):
        return True
    path = cmd.path
    return reply == path or reply.startswith(path + "=")


def reply_value(reply: str) -> str:
    """The value part of a ``PATH=VALUE`` reply (empty when there is none)."""
    return reply.partition("=")[2]


@dataclass
class LineDecoder:
    """The device side: host bytes → command lines (bounded; overlong lines dropped)."""

    overlong: int = 0
    _buf: bytearray = field(default_factory=bytearray)

    def feed(self, data: bytes) -> list[str]:
        """Complete lines in ``data`` (``\\n`` or ``\\r\\n``), without their ends."""
        self._buf += data
        lines: list[str] = []
        while True:
            j = self._buf.find(b"\n")
            if j < 0:
                if len(self._buf) > MAX_LINE:
                    self.overlong += 1
                    self._buf.clear()
                return lines
            raw = bytes(self._buf[:j]).rstrip(b"\r")
            del self._buf[: j + 1]
            if len(raw) > MAX_LINE:
                self.overlong += 1
                continue
            text = raw.decode("ascii", errors="replace").strip()
            if text:
                lines.append(text)
