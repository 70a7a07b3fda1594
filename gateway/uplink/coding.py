"""APPEND_CODED pieces for MCAP segments: zstd chunks travel as their content.

The logger compresses each MCAP chunk on its own (one chunk per flush, ~1 s of data),
so every chunk starts with an empty zstd window and compresses poorly; the uplink's
zstd stream cannot squeeze already-compressed bytes further. So the client walks the
MCAP records of each range it ships and, for a zstd chunk whose compressed bytes it can
re-create exactly (``zstandard.compress(content, 3)``, what the mcap writer does), sends
the chunk's content instead, which the connection's long-window zstd stream compresses
well; the receiver re-creates the identical bytes (checked by length and CRC-32, then by
the segment's sha256 at SEAL). Everything else goes as literal bytes, so a range that is
not MCAP, or a chunk this zstd does not reproduce, still ships byte for byte.

Sans-IO apart from the ``pread`` callable it is given to skip to a record boundary.
"""

from __future__ import annotations

import logging
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field

import zstandard

from gateway.uplink import protocol as p

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
_OP_CHUNK = 0x06
_CHUNK_FIXED = struct.Struct("<QQQI")  # start, end, uncompressed size, uncompressed crc
_HEAD_BOUND = 10  # APPEND head (key length u16, offset u64) without the key
MAX_CHUNK_CONTENT = 16 << 20  # larger chunks go literal (bounded inflation on the car)

Pread = Callable[[int, int], bytes]  # (offset, n) -> bytes of the segment file


@dataclass
class _Walk:
    """Where the next MCAP record of one segment starts (None: not MCAP, go literal)."""

    next_record: int | None = len(MCAP_MAGIC)
    checked_magic: bool = False


@dataclass
class McapCoder:
    """Per-client state: the record walk of each segment; :meth:`pieces` codes a range."""

    recoded_chunks: int = 0
    literal_chunks: int = 0
    _walks: dict[str, _Walk] = field(default_factory=dict)
    _zc: zstandard.ZstdCompressor = field(
        default_factory=lambda: zstandard.ZstdCompressor(level=p.RECODE_LEVEL))
    _zd: zstandard.ZstdDecompressor = field(default_factory=zstandard.ZstdDecompressor)

    def forget(self, key: str) -> None:
        """Drop the walk of a segment (confirmed, or no longer shipped)."""
        self._walks.pop(key, None)

    def pieces(self, key: str, offset: int, data: bytes, pread: Pread,
               budget: int) -> tuple[tuple[p.Piece, ...], int]:
        """Pieces standing for a prefix of ``data`` (which starts at ``offset``).

        Returns the pieces and how many bytes of ``data`` they cover: all of it, unless
        the coded payload would pass ``budget`` bytes (the frame limit), in which case
        the range stops at a record boundary and the rest goes in the next frame.
        """
        walk = self._walks.setdefault(key, _Walk())
        if not walk.checked_magic:
            walk.checked_magic = True
            if pread(0, len(MCAP_MAGIC)) != MCAP_MAGIC:
                walk.next_record = None
        if walk.next_record is not None and walk.next_record < offset:
            walk.next_record = self._skip(walk.next_record, offset, pread)
        out: list[p.Piece] = []
        size = 4 + _HEAD_BOUND + len(key.encode())  # count, head, key
        lit_from = 0  # start of the literal bytes not yet emitted
        pos = len(data) if walk.next_record is None else walk.next_record - offset
        while pos + _RECORD_HEAD.size <= len(data):
            op, length = _RECORD_HEAD.unpack_from(data, pos)
            end = pos + _RECORD_HEAD.size + length
            if end > len(data):
                break
            coded = self._chunk(data, pos, end) if op == _OP_CHUNK else None
            if coded is not None:
                head_end, piece = coded
                lit = head_end - lit_from
                add = (p.Literal.HEAD.size + lit if lit else 0) + \
                    p.Recompress.HEAD.size + len(piece.content)
                if size + add <= budget:
                    if lit:
                        out.append(p.Literal(data[lit_from:head_end]))
                    out.append(piece)
                    size += add
                    lit_from = end
                elif pos > 0:  # the frame is full: stop before this record
                    if size + p.Literal.HEAD.size + (pos - lit_from) <= budget:
                        if pos > lit_from:
                            out.append(p.Literal(data[lit_from:pos]))
                        walk.next_record = offset + pos
                        return tuple(out), pos
                    walk.next_record = offset + lit_from
                    return tuple(out), lit_from
                # else: a first record too big to code goes literal
            pos = end
        tail = len(data) - lit_from
        if tail and size + p.Literal.HEAD.size + tail > budget:  # only after a coded piece
            walk.next_record = offset + lit_from
            return tuple(out), lit_from
        if walk.next_record is not None:
            walk.next_record = offset + pos
        if tail:
            out.append(p.Literal(data[lit_from:]))
        return tuple(out), len(data)

    @staticmethod
    def literal_capacity(key: str, budget: int) -> int:
        """Data bytes a frame may carry so that, sent literal, it fits ``budget``."""
        return budget - 4 - _HEAD_BOUND - p.Literal.HEAD.size - len(key.encode())

    def _chunk(self, data: bytes, start: int, end: int) -> tuple[int, p.Recompress] | None:
        """(where the compressed bytes start, the piece) of a zstd chunk record, if it
        re-creates exactly; else None (it is sent literal)."""
        body = start + _RECORD_HEAD.size
        try:
            _s, _e, raw_size, _crc = _CHUNK_FIXED.unpack_from(data, body)
            q = body + _CHUNK_FIXED.size
            (clen,) = struct.unpack_from("<I", data, q)
            compression = data[q + 4 : q + 4 + clen]
            q += 4 + clen
            (dlen,) = struct.unpack_from("<Q", data, q)
            q += 8
        except struct.error:
            return None
        if compression != b"zstd" or q + dlen != end or raw_size > MAX_CHUNK_CONTENT:
            return None
        frame = data[q:end]
        try:
            content = self._zd.decompress(frame, max_output_size=raw_size)
        except zstandard.ZstdError:
            content = None
        if content is None or len(content) != raw_size or \
                self._zc.compress(content) != frame:
            self.literal_chunks += 1
            return None
        self.recoded_chunks += 1
        return q, p.Recompress(content, len(frame), zlib.crc32(frame))

    @staticmethod
    def _skip(at: int, offset: int, pread: Pread) -> int | None:
        """The first record boundary at or after ``offset``, walking headers from ``at``."""
        while at < offset:
            head = pread(at, _RECORD_HEAD.size)
            if len(head) < _RECORD_HEAD.size:
                return None
            _op, length = _RECORD_HEAD.unpack(head)
            at += _RECORD_HEAD.size + length
        return at
