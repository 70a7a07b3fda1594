"""Reading sungate segments, sealed or torn: their messages and what they hold.

A torn segment (a writer killed or a power cut: no summary, no footer, maybe a partial
last record) is read on the linear path (``mcap.stream_reader.StreamReader``): every
message of every complete, CRC-valid chunk, then a clean stop with the byte offset and
the reason (docs/LOGGING.md, "Reading a torn segment"). A short or absurd length never
turns into a crash or a huge allocation: reads are bounded by the file's size.
"""

from __future__ import annotations

import dataclasses
import heapq
import io
import json
import logging
import os
import re
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import lz4.frame
import orjson
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    Footer,
    Header,
    McapRecord,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import StreamReader
from mcap.summary import Summary

from gateway.core.errors import LogError
from gateway.core.slots import slot_setter

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, content length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary_start, summary_offset_start, crc
_FOOTER_CONTENT_LENGTH = 20
MAX_CHUNK_BYTES = 4 * 2**30  # the readers' own record_size_limit default
# What a reader catches at a torn or garbled tail: the library's own errors plus the
# ones a short read or bad bytes surface as (struct.error is not an McapError).
_READ_ERRORS = (McapError, struct.error, ValueError, OverflowError)


@dataclass(frozen=True, slots=True)
class Tear:
    """Where a linear read stopped before a clean end, and why."""

    offset: int  # end of the last complete record read: everything before it is good
    reason: str


@dataclass(frozen=True, slots=True)
class LogMessage:
    """One logged message: MCAP times, per-channel sequence and the decoded JSON data."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    schema_name: str
    data: dict[str, Any]


@dataclass(frozen=True, slots=True)
class SegmentInfo:
    """What a segment holds; for a torn one, counted over its readable prefix."""

    path: Path
    sealed: bool
    bytes: int
    message_count: int
    message_counts: Mapping[str, int]
    topic_schemas: Mapping[str, str]
    first_log_time_ns: int | None
    last_log_time_ns: int | None
    metadata: Mapping[str, Mapping[str, str]]
    attachments: tuple[str, ...]
    chunk_count: int
    readable_bytes: int
    torn_offset: int | None = None
    torn_reason: str | None = None
    orphaned_messages: int = 0

    def to_json_obj(self) -> dict[str, Any]:
        """A JSON-able form (``sungate log info --json``)."""
        return {
            "path": str(self.path),
            "sealed": self.sealed,
            "bytes": self.bytes,
            "readable_bytes": self.readable_bytes,
            "message_count": self.message_count,
            "chunk_count": self.chunk_count,
            "first_log_time_ns": self.first_log_time_ns,
            "last_log_time_ns": self.last_log_time_ns,
            "topics": {
                t: {"count": n, "schema": self.topic_schemas.get(t, "")}
                for t, n in sorted(self.message_counts.items())
            },
            "metadata": {k: dict(v) for k, v in self.metadata.items()},
            "attachments": list(self.attachments),
            "torn_offset": self.torn_offset,
            "torn_reason": self.torn_reason,
            "orphaned_messages": self.orphaned_messages,
        }


# -- linear scan ------------------------------------------------------------------------


class _Truncated(Exception):
    """A read ran past the end of the file."""

    def __init__(self, offset: int, wanted: int, available: int) -> None:
        super().__init__(f"needs {wanted} bytes at byte {offset}, {available} left")
        self.offset = offset
        self.wanted = wanted
        self.available = available


class _Corrupt(Exception):
    """Bytes that are there but do not make a valid record."""


class _BoundedFile:
    """A read-only file view that refuses short reads and reads past its size.

    StreamReader's own stream returns short data silently and would allocate whatever a
    garbled length asks for (foxglove/mcap#1220); here both become a clean stop.
    """

    def __init__(self, f: BinaryIO, size: int, position: int) -> None:
        self._f = f
        self._size = size
        self.position = position

    def read(self, n: int = -1) -> bytes:
        if n < 0:
            raise _Corrupt(f"negative length {n} at byte {self.position}")
        available = self._size - self.position
        if n > available:
            raise _Truncated(self.position, n, available)
        data = self._f.read(n)
        if len(data) != n:  # the file shrank under us
            raise _Truncated(self.position, n, len(data))
        self.position += n
        return data


@dataclass(slots=True)
class _Raw:
    """A message before decoding, with its place in the file for stable ordering."""

    channel_id: int
    sequence: int
    log_time: int
    publish_time: int
    payload: bytes
    block_offset: int
    index: int


@dataclass(slots=True)
class _Block:
    """A complete, valid chunk (or one loose message) and its messages."""

    offset: int
    start_time: int
    end_time: int
    messages: list[_Raw]
    loose: bool = False


@dataclass(slots=True)
class _Defs:
    """Schemas and channels seen so far."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)


def _open(path: Path) -> tuple[BinaryIO, int]:
    """Open ``path`` for reading; LogError when it is missing or not a file."""
    path = Path(path)
    try:
        f = open(path, "rb")  # noqa: SIM115 - closed by the callers
    except FileNotFoundError:
        raise LogError(f"{path}: no such file (byte 0)") from None
    except IsADirectoryError:
        raise LogError(f"{path}: is a directory, not a segment file (byte 0)") from None
    except OSError as exc:
        raise LogError(f"{path}: cannot open: {exc.strerror or exc} (byte 0)") from None
    try:
        size = os.fstat(f.fileno()).st_size
    except OSError as exc:
        f.close()
        raise LogError(f"{path}: cannot stat: {exc}") from None
    return f, size


def _decompress(chunk: Chunk) -> bytes:
    """The chunk's records, decompressed and CRC-checked; _Corrupt when they are not."""
    if chunk.uncompressed_size > MAX_CHUNK_BYTES:
        raise _Corrupt(f"chunk claims {chunk.uncompressed_size} uncompressed bytes")
    try:
        if chunk.compression == "zstd":
            data = zstandard.ZstdDecompressor().decompress(
                chunk.data, max_output_size=chunk.uncompressed_size
            )
        elif chunk.compression == "lz4":
            data = lz4.frame.decompress(chunk.data)
        elif chunk.compression == "":
            data = chunk.data
        else:
            raise _Corrupt(f"unsupported chunk compression {chunk.compression!r}")
    except _Corrupt:
        raise
    except Exception as exc:  # zstd/lz4 raise their own types on garbled data
        raise _Corrupt(f"{chunk.compression} decompression failed: {exc}") from None
    if len(data) != chunk.uncompressed_size:
        raise _Corrupt(
            f"chunk decompressed to {len(data)} bytes, header says {chunk.uncompressed_size}"
        )
    if chunk.uncompressed_crc != 0:
        crc = zlib.crc32(data)
        if crc != chunk.uncompressed_crc:
            raise _Corrupt(f"chunk CRC mismatch (stored {chunk.uncompressed_crc:#010x}, "
                           f"computed {crc:#010x})")
    return data


def _parse_chunk(data: bytes, offset: int, defs: _Defs, want_messages: bool,
                 topics: frozenset[str] | None = None) -> list[_Raw]:
    """Walk the records inside a decompressed chunk; defs are updated in place. With
    ``topics``, messages of other topics' channels are stepped over unbuilt."""
    out: list[_Raw] = []
    channels = defs.channels
    pos, n = 0, len(data)
    try:
        while pos < n:
            if n - pos < _RECORD_HEAD.size:
                raise _Corrupt(f"partial record header inside the chunk at byte {offset}")
            opcode, length = _RECORD_HEAD.unpack_from(data, pos)
            start = pos + _RECORD_HEAD.size
            end = start + length
            if end > n:
                raise _Corrupt(f"record overruns the chunk at byte {offset}")
            if opcode == Opcode.MESSAGE:
                if length < _MESSAGE_HEAD.size:
                    raise _Corrupt(f"short message record inside the chunk at byte {offset}")
                if want_messages:
                    cid, seq, log_time, publish_time = _MESSAGE_HEAD.unpack_from(data, start)
                    if topics is not None:
                        ch = channels.get(cid)
                        if ch is not None and ch.topic not in topics:
                            pos = end
                            continue
                    payload = data[start + _MESSAGE_HEAD.size:end]
                    out.append(_Raw(cid, seq, log_time, publish_time, payload, offset, len(out)))
            elif opcode == Opcode.SCHEMA:
                schema = Schema.read(_content(data, start, end))
                defs.schemas[schema.id] = schema
            elif opcode == Opcode.CHANNEL:
                channel = Channel.read(_content(data, start, end))
                defs.channels[channel.id] = channel
            pos = end
    except (struct.error, McapError, UnicodeDecodeError, _Truncated) as exc:
        raise _Corrupt(f"garbled record inside the chunk at byte {offset}: {exc}") from None
    return out


def _content(data: bytes, start: int, end: int) -> ReadDataStream:
    """A bounded stream over one record's content (for the mcap record parsers)."""
    body = data[start:end]
    return ReadDataStream(_BoundedFile(io.BytesIO(body), len(body), 0))  # type: ignore[arg-type]


class _SkippedIndex:
    """Stands for a MessageIndex record stepped over unparsed (its bytes were read)."""

    __slots__ = ()


_SKIPPED_INDEX = _SkippedIndex()


class _IndexSkippingReader(StreamReader):
    """A StreamReader that steps over MessageIndex records unparsed: a pass that reads
    the messages themselves has no use for them, and mcap parses every entry in Python
    (a third of the time of reading a log). It still yields a marker, so the scan keeps
    its byte positions (tears are reported where they are)."""

    def _read_record(self, opcode: int, length: int) -> Any:
        if opcode == Opcode.MESSAGE_INDEX:
            self._stream.read(length)
            return _SKIPPED_INDEX
        return super()._read_record(opcode, length)


class _Scan:
    """One linear pass over a segment file, stopping cleanly at a torn or garbled tail."""

    def __init__(self, path: Path, *, want_messages: bool = True,
                 topics: frozenset[str] | None = None, index_records: bool = True) -> None:
        self.path = Path(path)
        self.want_messages = want_messages
        self.topics = topics
        self.index_records = index_records  # False: MessageIndex records are skipped
        self.defs = _Defs()
        self.tear: Tear | None = None
        self.skipped: list[Tear] = []  # corrupt chunks stepped over (the file goes on)
        self.footer: Footer | None = None
        self.readable_bytes = 0
        self.size = 0

    def items(self) -> Iterator[_Block | McapRecord]:
        """Complete blocks and top-level records, in file order; sets ``tear`` at the end."""
        f, self.size = _open(self.path)
        with f:
            yield from self._items(f)

    def _stop(self, offset: int, reason: str) -> None:
        self.tear = Tear(offset, reason)
        self.readable_bytes = offset

    def _items(self, f: BinaryIO) -> Iterator[_Block | McapRecord]:
        size = self.size
        head = f.read(len(MAGIC))
        if head != MAGIC:
            if MAGIC.startswith(head):  # an empty file or a cut inside the magic
                self._stop(0, "file ends inside the leading magic" if head else "empty file")
                return
            raise LogError(f"{self.path}: not an MCAP file (bad magic at byte 0)")
        bounded = _BoundedFile(f, size, len(MAGIC))
        reader = (StreamReader if self.index_records else _IndexSkippingReader)(
            bounded,  # type: ignore[arg-type]
            skip_magic=True,
            emit_chunks=True,
            record_size_limit=max(size, 1),  # no record is larger than the file
        )
        records = reader.records
        end = len(MAGIC)
        self.readable_bytes = end
        first = True
        while True:
            start = end
            try:
                record = next(records)
            except StopIteration:
                self.readable_bytes = bounded.position  # footer and closing magic read
                break
            except _Truncated:
                if self.footer is not None:
                    self._stop(start, "file ends inside the closing magic")
                else:
                    self._stop(start, self._truncation_reason(f, start))
                return
            except (_Corrupt, *_READ_ERRORS) as exc:
                if self.footer is not None:
                    self._stop(start, f"bad closing magic at byte {start}")
                else:
                    self._stop(start, f"unreadable record at byte {start}: {exc}")
                return
            end = bounded.position
            if record is _SKIPPED_INDEX:
                self.readable_bytes = end
                continue
            if first and not isinstance(record, Header):
                self._stop(start, f"expected a Header record at byte {start}")
                return
            first = False
            if isinstance(record, Chunk):
                try:
                    data = _decompress(record)
                    messages = _parse_chunk(data, start, self.defs, self.want_messages,
                                            self.topics)
                except _Corrupt as exc:
                    # Its framing held (the record was read whole): step over it, so the
                    # intact chunks after it stay readable; its messages are lost.
                    self.skipped.append(Tear(start, f"bad chunk at byte {start}: {exc}"))
                    log.warning("%s: skipped a corrupt chunk at byte %d (%s); its messages "
                                "are lost", self.path, start, exc)
                    self.readable_bytes = end
                    continue
                self.readable_bytes = end
                yield _Block(start, record.message_start_time, record.message_end_time, messages)
                continue
            self.readable_bytes = end
            if isinstance(record, Schema):
                self.defs.schemas[record.id] = record
            elif isinstance(record, Channel):
                self.defs.channels[record.id] = record
            elif isinstance(record, Message):
                raw = _Raw(record.channel_id, record.sequence, record.log_time,
                           record.publish_time, record.data, start, 0)
                yield _Block(start, record.log_time, record.log_time, [raw], loose=True)
                continue
            elif isinstance(record, Footer):
                self.footer = record  # StreamReader checks the closing magic on resume
            yield record

    def _truncation_reason(self, f: BinaryIO, start: int) -> str:
        """Why the record at ``start`` could not be read: a clean end or a partial record."""
        if start >= self.size:
            return (f"no footer: the file ends after the last complete record at byte {start} "
                    "(the writer did not finish)")
        f.seek(start)
        head = f.read(_RECORD_HEAD.size)
        if len(head) < _RECORD_HEAD.size:
            return f"file ends inside a record header at byte {start}"
        opcode, length = _RECORD_HEAD.unpack(head)
        try:
            kind = Opcode(opcode).name
        except ValueError:
            kind = f"opcode {opcode:#04x}"
        return (f"truncated {kind} record at byte {start}: needs {length} content bytes, "
                f"{self.size - start - _RECORD_HEAD.size} left")


# -- messages -----------------------------------------------------------------------------


_JSON_DECODE = json.JSONDecoder().decode  # stateless
_ORJSON_LOADS = orjson.loads
_TWENTY_DIGITS = re.compile(rb"[0-9]{20}").search


def _where(path: Path, raw: _Raw) -> str:
    return f"{path}: message {raw.index} of the chunk at byte {raw.block_offset}"


def _decode(path: Path, defs: _Defs, channel: Channel, raw: _Raw) -> LogMessage:
    """A LogMessage from a raw message; LogError when the payload is not a JSON object.

    orjson first (3x json here: decoding was a fifth of ``twin replay``); what it refuses
    (NaN/Infinity literals other writers use, numbers beyond a double) is read by json,
    whose error message is the one reported. So is any payload with a run of 20 digits:
    orjson reads integers beyond 64 bits as floats, json exactly.
    """
    schema = defs.schemas.get(channel.schema_id) if channel.schema_id else None
    if channel.message_encoding != "json":
        raise LogError(f"{_where(path, raw)}: topic {channel.topic} uses message encoding "
                       f"{channel.message_encoding!r}; only json channels can be decoded")
    payload = raw.payload
    try:
        if _TWENTY_DIGITS(payload) is not None:
            raise ValueError("maybe an integer beyond 64 bits: orjson would round it")
        data = _ORJSON_LOADS(payload)
    except ValueError:  # orjson.JSONDecodeError
        try:  # the decoder itself: json.loads would sniff the encoding of every payload
            data = _JSON_DECODE(raw.payload.decode("utf-8"))
        except (ValueError, UnicodeDecodeError) as exc:
            raise LogError(f"{_where(path, raw)}: topic {channel.topic}: payload is not "
                           f"JSON: {exc}") from None
    if type(data) is not dict:
        raise LogError(f"{_where(path, raw)}: topic {channel.topic}: payload is not a JSON "
                       "object")
    return _new_message(channel.topic, raw.log_time, raw.publish_time, raw.sequence,
                        schema.name if schema is not None else "", data)


def _new_message(topic: str, log_time_ns: int, publish_time_ns: int, sequence: int,
                 schema_name: str, data: dict[str, Any]) -> LogMessage:
    """A LogMessage through the slots' own setters: a third of the frozen __init__'s cost
    (one per message read)."""
    m = _NEW_MESSAGE(LogMessage)
    _SET_TOPIC(m, topic)
    _SET_LOG_TIME(m, log_time_ns)
    _SET_PUBLISH_TIME(m, publish_time_ns)
    _SET_SEQUENCE(m, sequence)
    _SET_SCHEMA_NAME(m, schema_name)
    _SET_MESSAGE_DATA(m, data)
    return m


_NEW_MESSAGE = object.__new__
_SET_TOPIC = slot_setter(LogMessage, "topic")
_SET_LOG_TIME = slot_setter(LogMessage, "log_time_ns")
_SET_PUBLISH_TIME = slot_setter(LogMessage, "publish_time_ns")
_SET_SEQUENCE = slot_setter(LogMessage, "sequence")
_SET_SCHEMA_NAME = slot_setter(LogMessage, "schema_name")
_SET_MESSAGE_DATA = slot_setter(LogMessage, "data")


Select = Callable[[str, int, int], bool]
"""A pre-decoding filter: (topic, log_time_ns, publish_time_ns) → keep?"""


def _default_on_tear(path: Path, tear: Tear) -> None:
    log.warning("%s: torn at byte %d: %s", path, tear.offset, tear.reason)


def iter_messages(
    path: Path,
    *,
    log_time_order: bool = False,
    select: Select | None = None,
    on_tear: Callable[[Tear], None] | None = None,
    topics: Iterable[str] | None = None,
) -> Iterator[LogMessage]:
    """Every readable message of a segment, sealed or torn, in file order (or log-time
    order, ties in file order). A torn tail ends the iteration cleanly and is reported
    to ``on_tear`` (default: a logged warning). LogError for a missing or non-MCAP file.
    ``topics`` (a fast filter, applied before ``select``) keeps only those topics.
    """
    path = Path(path)
    wanted = frozenset(topics) if topics is not None else None
    scan = _Scan(path, topics=wanted, index_records=False)
    orphans = 0
    if log_time_order:
        source = _ordered(scan)
    else:
        source = (raw for item in scan.items() if isinstance(item, _Block)
                  for raw in item.messages)
    for raw in source:
        channel = scan.defs.channels.get(raw.channel_id)
        if channel is None:
            orphans += 1
            continue
        # (the scan skips other topics where it can; log-time order re-reads chunks whole)
        if wanted is not None and channel.topic not in wanted:
            continue
        if select is not None and not select(channel.topic, raw.log_time, raw.publish_time):
            continue
        yield _decode(path, scan.defs, channel, raw)
    if orphans:
        log.warning("%s: %d messages skipped: their channel definition is missing", path,
                    orphans)
    if scan.tear is not None:
        if on_tear is None:
            _default_on_tear(path, scan.tear)
        else:
            on_tear(scan.tear)


def _ordered(scan: _Scan) -> Iterator[_Raw]:
    """Log-time order with bounded memory: pass 1 finds the valid chunks and every
    definition, pass 2 merges chunks by start time (as the indexed reader does)."""
    scan.want_messages = False
    blocks: list[_Block] = []
    for item in scan.items():
        if isinstance(item, _Block):
            blocks.append(item)
    # heap entries: (log_time, block offset, index in block, kind, payload)
    heap: list[tuple[int, int, int, int, object]] = []
    for b in blocks:
        if b.loose:
            raw = b.messages[0]
            heap.append((raw.log_time, b.offset, 0, 1, raw))
        else:
            heap.append((b.start_time, b.offset, -1, 0, b))
    heapq.heapify(heap)
    if not heap:
        return
    f, size = _open(scan.path)
    with f:
        while heap:
            _, _, _, kind, item = heapq.heappop(heap)
            if kind == 1:
                yield item  # type: ignore[misc]
                continue
            block: _Block = item  # type: ignore[assignment]
            for raw in _read_block(scan.path, f, size, block.offset):
                heapq.heappush(heap, (raw.log_time, raw.block_offset, raw.index, 1, raw))


def _read_block(path: Path, f: BinaryIO, size: int, offset: int) -> list[_Raw]:
    """Re-read the chunk at ``offset`` (validated in pass 1) and return its messages."""
    f.seek(offset)
    bounded = _BoundedFile(f, size, offset)
    stream = ReadDataStream(bounded)  # type: ignore[arg-type]
    try:
        opcode = stream.read1()
        stream.read8()
        if opcode != Opcode.CHUNK:
            raise _Corrupt(f"expected a chunk at byte {offset}")
        chunk = Chunk.read(stream)
        return _parse_chunk(_decompress(chunk), offset, _Defs(), True)
    except (_Corrupt, _Truncated, *_READ_ERRORS) as exc:  # changed since pass 1
        raise LogError(f"{path}: chunk at byte {offset} changed while reading: {exc}") from None


# -- segment info ---------------------------------------------------------------------------


def _check_footer(f: BinaryIO, size: int) -> tuple[Footer | None, str | None]:
    """The footer if the file ends with a valid one (magic, footer, summary CRC)."""
    tail_size = _FOOTER.size + len(MAGIC)
    if size < len(MAGIC) + tail_size:
        return None, "too short for a footer"
    f.seek(size - tail_size)
    tail = f.read(tail_size)
    if tail[-len(MAGIC):] != MAGIC:
        return None, "no closing magic"
    opcode, length, summary_start, summary_offset_start, crc = _FOOTER.unpack_from(tail)
    if opcode != Opcode.FOOTER or length != _FOOTER_CONTENT_LENGTH:
        return None, "no footer record before the closing magic"
    footer_start = size - tail_size
    if summary_start and not len(MAGIC) <= summary_start < footer_start:
        return None, f"footer points the summary at byte {summary_start}, outside the file"
    if crc != 0:
        begin = summary_start or footer_start
        f.seek(begin)
        covered = f.read(footer_start + _FOOTER.size - 4 - begin)
        computed = zlib.crc32(covered)
        if computed != crc:
            return None, f"summary CRC mismatch (stored {crc:#010x}, computed {computed:#010x})"
    return Footer(summary_start, summary_offset_start, crc), None


def segment_info(path: Path) -> SegmentInfo:
    """What a segment holds: from its summary when sealed, by a linear scan when torn."""
    path = Path(path)
    f, size = _open(path)
    with f:
        head = f.read(len(MAGIC))
        if head != MAGIC and not MAGIC.startswith(head):
            raise LogError(f"{path}: not an MCAP file (bad magic at byte 0)")
        footer, problem = _check_footer(f, size) if head == MAGIC else (None, "no footer")
        if footer is not None and footer.summary_start:
            try:
                return _info_from_summary(path, f, size)
            except (_Corrupt, *_READ_ERRORS) as exc:
                problem = f"summary unreadable: {exc}"
                footer = None
    info = _info_from_scan(path, sealed=footer is not None)
    if footer is None and info.torn_reason is None:
        # The linear read reached a footer, but the footer itself does not check out.
        return _replace_tear(info, info.readable_bytes, problem or "invalid footer")
    return info


def _replace_tear(info: SegmentInfo, offset: int, reason: str) -> SegmentInfo:
    return dataclasses.replace(info, torn_offset=offset, torn_reason=reason, sealed=False)


def _info_from_summary(path: Path, f: BinaryIO, size: int) -> SegmentInfo:
    f.seek(0)
    reader = SeekingReader(f, record_size_limit=size)
    summary: Summary | None = reader.get_summary()
    if summary is None or summary.statistics is None:
        raise _Corrupt("no statistics in the summary")
    stats = summary.statistics
    counts: dict[str, int] = {}
    schemas: dict[str, str] = {}
    for cid, channel in summary.channels.items():
        counts[channel.topic] = counts.get(channel.topic, 0) + stats.channel_message_counts.get(
            cid, 0
        )
        schema = summary.schemas.get(channel.schema_id)
        schemas[channel.topic] = schema.name if schema is not None else ""
    metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return SegmentInfo(
        path=path,
        sealed=True,
        bytes=size,
        message_count=stats.message_count,
        message_counts=counts,
        topic_schemas=schemas,
        first_log_time_ns=stats.message_start_time if stats.message_count else None,
        last_log_time_ns=stats.message_end_time if stats.message_count else None,
        metadata=metadata,
        attachments=tuple(a.name for a in summary.attachment_indexes),
        chunk_count=stats.chunk_count,
        readable_bytes=size,
    )


def _info_from_scan(path: Path, *, sealed: bool) -> SegmentInfo:
    scan = _Scan(path)
    counts: dict[str, int] = {}
    schemas: dict[str, str] = {}
    metadata: dict[str, dict[str, str]] = {}
    attachments: list[str] = []
    first: int | None = None
    last: int | None = None
    chunks = orphans = total = 0
    for item in scan.items():
        if isinstance(item, _Block):
            chunks += 0 if item.loose else 1
            for raw in item.messages:
                channel = scan.defs.channels.get(raw.channel_id)
                if channel is None:
                    orphans += 1
                    continue
                total += 1
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
                first = raw.log_time if first is None else min(first, raw.log_time)
                last = raw.log_time if last is None else max(last, raw.log_time)
        elif isinstance(item, Metadata):
            metadata[item.name] = dict(item.metadata)
        elif isinstance(item, Attachment):
            attachments.append(item.name)
    for channel in scan.defs.channels.values():
        schema = scan.defs.schemas.get(channel.schema_id)
        schemas[channel.topic] = schema.name if schema is not None else ""
        counts.setdefault(channel.topic, 0)
    tear = scan.tear
    return SegmentInfo(
        path=path,
        sealed=sealed and tear is None,
        bytes=scan.size,
        message_count=total,
        message_counts=counts,
        topic_schemas=schemas,
        first_log_time_ns=first,
        last_log_time_ns=last,
        metadata=metadata,
        attachments=tuple(attachments),
        chunk_count=chunks,
        readable_bytes=scan.readable_bytes,
        torn_offset=tear.offset if tear else None,
        torn_reason=tear.reason if tear else None,
        orphaned_messages=orphans,
    )


# -- following a growing segment ------------------------------------------------------------


# The records a follower parses; every other one (indexes, statistics, attachments,
# metadata, Data End, unknown opcodes) is stepped over by its length, unread.
_FOLLOWED = frozenset({Opcode.HEADER, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE,
                       Opcode.CHUNK, Opcode.FOOTER})


class SegmentFollower:
    """Reads a growing segment incrementally: each read returns the messages of the complete
    records that arrived since the last one (never reading past the limit it is given)."""

    def __init__(self, path: Path, offset: int = 0) -> None:
        # offset: where an earlier follower stopped (its .offset), 0 = the file's start.
        if offset < 0:
            raise ValueError(f"offset must be >= 0, got {offset}")
        self.path = Path(path)
        self.offset = offset  # end of the last complete top-level record consumed
        self.done = False  # the Footer (and the closing magic) was read: sealed
        self.error: str | None = None  # the bytes at offset can never become a record
        self.skipped: list[Tear] = []  # corrupt chunks stepped over; their messages are lost
        self.bad_messages = 0  # not decoded: not a JSON object, not json, no channel
        self._defs = _Defs()
        self._primed = offset == 0  # definitions of [0, offset) rebuilt

    def read(self, limit: int) -> list[LogMessage]:
        """The messages of the complete records in ``[offset, limit)``, in file order;
        ``offset`` moves past them. A record cut by ``limit`` waits for the next call."""
        if self.done or self.error is not None:
            return []
        try:
            f, size = _open(self.path)
        except LogError:
            if self.path.exists():
                raise
            return []  # not created yet
        with f:
            bound = min(limit, size)
            if not self._primed:
                if bound < self.offset:
                    return []
                self._prime(f)
                if self.done or self.error is not None:
                    return []
            out: list[LogMessage] = []
            self.offset = self._advance(f, self.offset, bound, out)
        return out

    def _prime(self, f: BinaryIO) -> None:
        """Rebuild the definitions of ``[0, offset)`` (no messages): a restarted follower."""
        self._primed = True
        reached = self._advance(f, 0, self.offset, None)
        if self.error is None and reached != self.offset:
            self.error = (f"offset {self.offset} is not the end of a record (the record at "
                          f"byte {reached} runs past it)")

    def _advance(self, f: BinaryIO, pos: int, bound: int, out: list[LogMessage] | None) -> int:
        """Consume the complete records in ``[pos, bound)``; returns where it stopped.
        ``out`` None: definitions only (no messages built, nothing counted)."""
        if pos == 0:
            f.seek(0)
            head = f.read(min(len(MAGIC), max(bound, 0)))
            if head != MAGIC:
                if not MAGIC.startswith(head):
                    self.error = "not an MCAP file (bad magic at byte 0)"
                return 0
            pos = len(MAGIC)
        while bound - pos >= _RECORD_HEAD.size:
            f.seek(pos)
            head = f.read(_RECORD_HEAD.size)
            if len(head) < _RECORD_HEAD.size:  # the file shrank under us
                break
            opcode, length = _RECORD_HEAD.unpack(head)
            self.error = _framing_problem(pos, opcode, length)
            if self.error is not None:
                break
            end = pos + _RECORD_HEAD.size + length
            after = end + len(MAGIC) if opcode == Opcode.FOOTER else end
            if after > bound:
                break  # not all here yet
            wanted = opcode in _FOLLOWED and (out is not None or opcode != Opcode.MESSAGE)
            if wanted and not self._take(f, pos, end, length, out):
                break
            pos = after
            if self.done:
                break
        return pos

    def _take(self, f: BinaryIO, start: int, end: int, length: int,
              out: list[LogMessage] | None) -> bool:
        """Parse the complete record at ``[start, end)`` and use it; False on an error."""
        f.seek(start)
        reader = StreamReader(_BoundedFile(f, end, start),  # type: ignore[arg-type]
                              skip_magic=True, emit_chunks=True, record_size_limit=length)
        try:
            record = next(reader.records)
        except (StopIteration, _Truncated, _Corrupt, *_READ_ERRORS) as exc:
            self.error = f"unreadable record at byte {start}: {str(exc) or type(exc).__name__}"
            return False
        defs = self._defs
        if isinstance(record, Chunk):
            try:
                raws = _parse_chunk(_decompress(record), start, defs, out is not None)
            except _Corrupt as exc:
                if out is not None:  # (a restart's definitions pass reports nothing again)
                    self.skipped.append(Tear(start, f"bad chunk at byte {start}: {exc}"))
                    log.warning("%s: stepped over a corrupt chunk at byte %d, its messages "
                                "are lost: %s", self.path, start, exc)
                return True
            if out is not None:
                self._decode_into(raws, out)
        elif isinstance(record, Message):
            if out is not None:
                self._decode_into([_Raw(record.channel_id, record.sequence, record.log_time,
                                        record.publish_time, record.data, start, 0)], out)
        elif isinstance(record, Schema):
            defs.schemas[record.id] = record
        elif isinstance(record, Channel):
            defs.channels[record.id] = record
        elif isinstance(record, Footer):
            if f.read(len(MAGIC)) != MAGIC:  # the bound let the closing magic in
                self.error = f"bad closing magic at byte {end}"
                return False
            self.done = True
        return True

    def _decode_into(self, raws: list[_Raw], out: list[LogMessage]) -> None:
        """Decode ``raws`` onto ``out``; the ones that do not decode are counted."""
        channels = self._defs.channels
        bad = 0
        for raw in raws:
            channel = channels.get(raw.channel_id)
            if channel is None:
                bad += 1
                continue
            try:
                out.append(_decode(self.path, self._defs, channel, raw))
            except LogError as exc:
                bad += 1
                log.debug("%s", exc)
        if bad:
            self.bad_messages += bad
            log.warning("%s: %d messages not decoded (no channel definition, or not a JSON "
                        "object)", self.path, bad)


def _framing_problem(start: int, opcode: int, length: int) -> str | None:
    """Why a record head at ``start`` can never begin a readable record, or None."""
    if start == len(MAGIC) and opcode != Opcode.HEADER:
        return f"expected a Header record at byte {start}, found opcode {opcode:#04x}"
    if opcode == 0:
        return f"opcode 0x00 at byte {start} is not a record"
    if length > MAX_CHUNK_BYTES:
        return f"the record at byte {start} claims {length} bytes"
    return None
