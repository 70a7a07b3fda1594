"""A chunked MCAP writer with a fast message path, byte-compatible with mcap's ``Writer``.

:class:`ChunkWriter` writes what ``mcap.writer.Writer`` writes with its defaults (chunks,
CRC-32 of every chunk, message indexes, chunk/attachment/metadata indexes, statistics,
summary offsets, schemas and channels repeated in the summary), record for record and
byte for byte, so every MCAP reader (mcap's, Foxglove, ``gateway.mcaplog.reader``) and the
torn-segment repair read it alike. The difference is the cost of a message: one
``struct`` pack appended to the open chunk plus two list appends for the chunk's message
index. Chunk and file statistics are summed when a chunk closes, not per message.
Rare records (header, schema, channel, metadata, attachment, summary) go through mcap's
own record classes.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterable, Mapping
from typing import BinaryIO

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import LIBRARY_IDENTIFIER, MCAP0_MAGIC, CompressionType

try:
    import zstandard
except ImportError:  # pragma: no cover - zstandard is a dependency of sungate
    zstandard = None  # type: ignore[assignment]
try:
    import lz4.frame as lz4_frame
except ImportError:  # pragma: no cover - lz4 is optional
    lz4_frame = None  # type: ignore[assignment]

#: opcode, record length, channel id, sequence, log time, publish time (MCAP spec, 0x05).
MESSAGE_HEADER = struct.Struct("<BQHIQQ")
MESSAGE_HEADER_CONTENT = MESSAGE_HEADER.size - 9  # the record length counts no opcode/length
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, length, start, end, uncompressed size, crc
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, length, channel id, entries byte length
_FOOTER_CRC_HEAD = struct.Struct("<BQQQ")
_COMPRESSION_NAME = {CompressionType.ZSTD: "zstd", CompressionType.LZ4: "lz4",
                     CompressionType.NONE: ""}


class ChunkWriter:
    """Writes one MCAP file to ``stream``: explicit :meth:`start`, :meth:`finish`.

    :meth:`add_message` appends to the open chunk; :meth:`flush` closes that chunk (if it
    holds a message) and flushes the stream, as ``mcap.writer.Writer.flush`` does.
    """

    def __init__(self, stream: BinaryIO, *, chunk_size: int = 1024 * 1024,
                 compression: CompressionType = CompressionType.ZSTD) -> None:
        if compression is CompressionType.ZSTD and zstandard is None:
            raise RuntimeError("zstd compression needs the zstandard package")
        if compression is CompressionType.LZ4 and lz4_frame is None:
            raise RuntimeError("lz4 compression needs the lz4 package")
        self._stream = stream
        self.chunk_size = chunk_size
        self._compression = compression
        self._compression_name = _COMPRESSION_NAME[compression]
        # one context for every chunk: zstandard.compress() makes (and frees) one of
        # ~1 MiB per chunk, once a second; the bytes are the same (level 3, content size)
        self._zstd = zstandard.ZstdCompressor(level=3) \
            if compression is CompressionType.ZSTD else None
        self._chunk = bytearray()
        # channel id -> [log_time, offset, log_time, offset, ...] of the open chunk
        self._index: dict[int, list[int]] = {}
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        # the summary's Chunk Index records, serialised as each chunk closes: ~0.4 kB a
        # chunk instead of ~2.5 kB of objects (a 10-minute segment held ~1.5 MiB)
        self._chunk_index_records = bytearray()
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._channel_counts: dict[int, int] = {}
        self._message_count = 0
        self._start_time = 0
        self._end_time = 0
        self._chunk_count = 0
        self._metadata_count = 0
        self._attachment_count = 0

    # -- the hot path ----------------------------------------------------------------

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        """Append one Message record to the open chunk (closed when over ``chunk_size``)."""
        chunk = self._chunk
        index = self._index.get(channel_id)
        if index is None:
            index = self._index[channel_id] = []
        index.append(log_time)
        index.append(len(chunk))
        chunk += MESSAGE_HEADER.pack(5, MESSAGE_HEADER_CONTENT + len(data), channel_id,
                                     sequence, log_time, publish_time)
        chunk += data
        if len(chunk) > self.chunk_size:
            self._finalize_chunk()

    def add_messages(self, messages: Iterable[tuple[int, int, int, int, bytes]]) -> None:
        """Append ``(channel_id, sequence, log_time, publish_time, data)`` messages."""
        chunk = self._chunk
        indexes = self._index
        pack = MESSAGE_HEADER.pack
        limit = self.chunk_size
        for channel_id, sequence, log_time, publish_time, data in messages:
            index = indexes.get(channel_id)
            if index is None:
                index = indexes[channel_id] = []
            index.append(log_time)
            index.append(len(chunk))
            chunk += pack(5, MESSAGE_HEADER_CONTENT + len(data), channel_id, sequence,
                          log_time, publish_time)
            chunk += data
            if len(chunk) > limit:
                self._finalize_chunk()
                chunk = self._chunk
                indexes = self._index

    @property
    def chunk_bytes(self) -> int:
        """Uncompressed bytes in the open chunk."""
        return len(self._chunk)

    # -- life cycle and rare records ---------------------------------------------------

    def start(self, profile: str = "", library: str = LIBRARY_IDENTIFIER) -> None:
        """Write the magic and the Header."""
        self._stream.write(MCAP0_MAGIC)
        self._write_record(Header(profile, library))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Add a Schema record to the open chunk; returns its id (1, 2, ...)."""
        schema_id = len(self._schemas) + 1
        schema = Schema(id=schema_id, data=data, encoding=encoding, name=name)
        self._schemas[schema_id] = schema
        self._chunk += _record_bytes(schema)
        self._maybe_finalize_chunk()
        return schema_id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: Mapping[str, str] | None = None) -> int:
        """Add a Channel record to the open chunk; returns its id (1, 2, ...)."""
        channel_id = len(self._channels) + 1
        channel = Channel(id=channel_id, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata=dict(metadata or {}))
        self._channels[channel_id] = channel
        self._chunk += _record_bytes(channel)
        self._maybe_finalize_chunk()
        return channel_id

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write a Metadata record to the data section (never inside a chunk)."""
        offset = self._stream.tell()
        self._metadata_count += 1
        length = self._write_record(Metadata(name=name, metadata=dict(data)))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str,
                       data: bytes) -> None:
        """Write an Attachment record to the data section (never inside a chunk)."""
        offset = self._stream.tell()
        self._attachment_count += 1
        length = self._write_record(Attachment(create_time=create_time, log_time=log_time,
                                               name=name, media_type=media_type, data=data))
        self._attachment_indexes.append(AttachmentIndex(
            offset=offset, length=length, create_time=create_time, log_time=log_time,
            data_size=len(data), name=name, media_type=media_type))

    def flush(self) -> None:
        """Close the open chunk (when it holds a message) and flush the stream."""
        self._finalize_chunk()
        self._stream.flush()

    def finish(self) -> None:
        """Close the open chunk; write Data End, the summary, the Footer and the magic."""
        self._finalize_chunk()
        stream = self._stream
        stream.write(_record_bytes(DataEnd(0)))
        summary_start = stream.tell()
        builder = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: Iterable[Schema | Channel | Statistics
                                                    | AttachmentIndex | MetadataIndex]
                  | bytes) -> None:
            start = builder.count
            if isinstance(records, bytes):
                builder.write(records)
            else:
                for record in records:
                    record.write(builder)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=builder.count - start))

        group(Opcode.SCHEMA, self._schemas.values())
        group(Opcode.CHANNEL, self._channels.values())
        group(Opcode.STATISTICS, [self.statistics()])
        group(Opcode.CHUNK_INDEX, bytes(self._chunk_index_records))
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + builder.count
        for offset in offsets:
            offset.write(builder)
        summary = builder.end()
        summary_crc = zlib.crc32(summary)
        summary_crc = zlib.crc32(_FOOTER_CRC_HEAD.pack(Opcode.FOOTER, 8 + 8 + 4, summary_start,
                                                       summary_offset_start), summary_crc)
        stream.write(summary)
        self._write_record(Footer(summary_start=summary_start,
                                  summary_offset_start=summary_offset_start,
                                  summary_crc=summary_crc))
        stream.write(MCAP0_MAGIC)

    def statistics(self) -> Statistics:
        """The Statistics record as of the last closed chunk."""
        return Statistics(
            attachment_count=self._attachment_count,
            channel_count=len(self._channels),
            channel_message_counts=dict(self._channel_counts),
            chunk_count=self._chunk_count,
            message_count=self._message_count,
            message_end_time=self._end_time,
            message_start_time=self._start_time,
            metadata_count=self._metadata_count,
            schema_count=len(self._schemas),
        )

    # -- chunks ------------------------------------------------------------------------

    def _maybe_finalize_chunk(self) -> None:
        if len(self._chunk) > self.chunk_size:
            self._finalize_chunk()

    def _finalize_chunk(self) -> None:
        """Write the open chunk and its message indexes; fold its counts into the stats."""
        indexes = self._index
        if not indexes:  # schemas/channels alone stay buffered, as in mcap's Writer
            return
        data = bytes(self._chunk)
        start = min(min(ix[0::2]) for ix in indexes.values())
        end = max(max(ix[0::2]) for ix in indexes.values())
        if self._zstd is not None:
            compressed = self._zstd.compress(data)
        elif self._compression is CompressionType.LZ4:
            compressed = lz4_frame.compress(data)
        else:
            compressed = data
        name = self._compression_name.encode()
        content = 8 + 8 + 8 + 4 + 4 + len(name) + 8 + len(compressed)
        stream = self._stream
        chunk_offset = stream.tell()
        stream.write(b"".join((
            _CHUNK_HEAD.pack(Opcode.CHUNK, content, start, end, len(data), zlib.crc32(data)),
            _U32.pack(len(name)), name, _U64.pack(len(compressed)), compressed)))
        chunk_length = 9 + content
        index_offsets: dict[int, int] = {}
        position = chunk_offset + chunk_length
        pieces: list[bytes] = []
        message_count = self._message_count
        counts = self._channel_counts
        for channel_id, entries in indexes.items():
            index_offsets[channel_id] = position
            n = len(entries)
            pieces.append(_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 2 + 4 + 8 * n, channel_id,
                                           8 * n))
            pieces.append(struct.pack(f"<{n}Q", *entries))
            position += 9 + 2 + 4 + 8 * n
            counts[channel_id] = counts.get(channel_id, 0) + n // 2
            message_count += n // 2
        index_bytes = b"".join(pieces)
        stream.write(index_bytes)
        self._chunk_index_records += _record_bytes(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=chunk_offset,
            chunk_length=chunk_length, message_index_offsets=index_offsets,
            message_index_length=len(index_bytes), compression=self._compression_name,
            compressed_size=len(compressed), uncompressed_size=len(data)))
        if self._message_count == 0:
            self._start_time = start
        else:
            self._start_time = min(self._start_time, start)
        self._end_time = max(self._end_time, end)
        self._message_count = message_count
        self._chunk_count += 1
        self._chunk = bytearray()
        self._index = {}

    def _write_record(self, record: Header | Metadata | Attachment | Footer) -> int:
        """Write one record outside any chunk; returns its length in bytes."""
        data = _record_bytes(record)
        self._stream.write(data)
        return len(data)


def _record_bytes(record: Header | Schema | Channel | Metadata | Attachment | Footer
                  | DataEnd | ChunkIndex) -> bytes:
    """One record serialised by mcap's own record class."""
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()
