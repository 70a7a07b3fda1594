"""Seal a torn MCAP segment in place: keep every complete record, append a new summary.

A writer that died leaves a file without summary and footer, which indexed readers
reject. Repair keeps the file's bytes up to the end of its last complete, CRC-valid
record, cuts the torn tail, and appends Data End, a summary rebuilt from what was kept
(schemas, channels, statistics, chunk/attachment/metadata indexes, summary offsets),
the footer and the closing magic (docs/LOGGING.md, "Repair in place"). Bytes before
the cut are never rewritten, so a prefix already shipped to the cloud stays
byte-identical.
"""

from __future__ import annotations

import io
import logging
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import LIBRARY_IDENTIFIER, MCAP0_MAGIC

from gateway.core.errors import LogError

log = logging.getLogger(__name__)

_PREFIX = struct.Struct("<BQ")
_MAGIC = bytes(MCAP0_MAGIC)


@dataclass
class RepairReport:
    """What a repair found and did."""

    path: Path
    original_bytes: int = 0
    kept_bytes: int = 0
    sealed_before: bool = False
    repaired: bool = False
    messages: int = 0
    chunks: int = 0
    dropped_tail_bytes: int = 0
    reason: str = ""
    final_bytes: int = 0
    skipped_chunks: list[SkippedChunk] = field(default_factory=list)

    def to_json_obj(self) -> dict[str, object]:
        """JSON form for `sungate log recover --json` and health events."""
        return {"path": str(self.path), "original_bytes": self.original_bytes,
                "kept_bytes": self.kept_bytes, "sealed_before": self.sealed_before,
                "repaired": self.repaired, "messages": self.messages, "chunks": self.chunks,
                "dropped_tail_bytes": self.dropped_tail_bytes, "reason": self.reason,
                "final_bytes": self.final_bytes,
                "skipped_chunks": [c.to_json_obj() for c in self.skipped_chunks]}


@dataclass
class SkippedChunk:
    """A corrupt chunk stepped over: where, why, and how many messages it held (from its
    MessageIndex records, when they survived)."""

    offset: int
    length: int
    reason: str
    lost_messages: int = 0

    def to_json_obj(self) -> dict[str, object]:
        """JSON form."""
        return {"offset": self.offset, "length": self.length, "reason": self.reason,
                "lost_messages": self.lost_messages}


_DATA_OPCODES = frozenset({Opcode.CHUNK, Opcode.MESSAGE_INDEX, Opcode.SCHEMA, Opcode.CHANNEL,
                           Opcode.MESSAGE, Opcode.ATTACHMENT, Opcode.METADATA,
                           Opcode.DATA_END})


def _plausible_record_at(f: io.BufferedRandom, pos: int, size: int) -> bool:
    """A data-section record header at ``pos`` whose length fits the file (or the end)."""
    if pos == size:
        return True
    if size - pos < 9:
        return False
    f.seek(pos)
    opcode, length = _PREFIX.unpack(f.read(9))
    return opcode in _DATA_OPCODES and length <= size - pos - 9


@dataclass
class _Scan:
    """Everything the summary needs, collected from the kept records."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    chunk_indexes: list[ChunkIndex] = field(default_factory=list)
    skipped: list[SkippedChunk] = field(default_factory=list)
    attachment_indexes: list[AttachmentIndex] = field(default_factory=list)
    metadata_indexes: list[MetadataIndex] = field(default_factory=list)
    channel_counts: dict[int, int] = field(default_factory=dict)
    message_count: int = 0
    start: int | None = None
    end: int = 0
    good_end: int = 0  # offset just after the last complete, valid record
    data_end: int | None = None  # offset of an existing Data End record
    reason: str = ""


def _decompress(chunk: Chunk) -> bytes:
    if chunk.compression == "":
        return chunk.data
    if chunk.compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(chunk.data, chunk.uncompressed_size)
    if chunk.compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(chunk.data)
    raise LogError(f"unsupported chunk compression {chunk.compression!r}")


def _chunk_records(chunk: Chunk, scan: _Scan) -> None:
    """Schemas, channels and message counts inside a (CRC-checked) chunk."""
    data = _decompress(chunk)
    if len(data) != chunk.uncompressed_size:
        raise ValueError("uncompressed size mismatch")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError("chunk CRC mismatch")
    pos = 0
    found: list[tuple[str, object]] = []
    while pos < len(data):
        if len(data) - pos < 9:
            raise ValueError("short record inside chunk")
        opcode, length = _PREFIX.unpack_from(data, pos)
        body = data[pos + 9 : pos + 9 + length]
        if len(body) != length:
            raise ValueError("record overruns chunk")
        stream = ReadDataStream(io.BytesIO(body))
        if opcode == Opcode.SCHEMA:
            found.append(("schema", Schema.read(stream)))
        elif opcode == Opcode.CHANNEL:
            found.append(("channel", Channel.read(stream)))
        elif opcode == Opcode.MESSAGE:
            found.append(("message", Message.read(stream, length)))
        pos += 9 + length
    for kind, rec in found:  # only once the whole chunk parsed
        if kind == "schema":
            scan.schemas[rec.id] = rec  # type: ignore[attr-defined]
        elif kind == "channel":
            scan.channels[rec.id] = rec  # type: ignore[attr-defined]
        else:
            m: Message = rec  # type: ignore[assignment]
            scan.message_count += 1
            scan.channel_counts[m.channel_id] = scan.channel_counts.get(m.channel_id, 0) + 1
            scan.start = m.log_time if scan.start is None else min(scan.start, m.log_time)
            scan.end = max(scan.end, m.log_time)


def _scan(f: io.BufferedRandom, size: int) -> _Scan:
    scan = _Scan(good_end=len(_MAGIC))
    f.seek(0)
    if f.read(len(_MAGIC)) != _MAGIC:
        raise LogError(f"{f.name}: not an MCAP file (bad magic at byte 0)")
    pos = len(_MAGIC)
    open_chunk: ChunkIndex | None = None
    skipped_open: SkippedChunk | None = None  # a skipped chunk whose indexes follow
    while True:
        if size - pos < 9:
            scan.reason = "" if size == pos else f"torn record header at byte {pos}"
            break
        f.seek(pos)
        opcode, length = _PREFIX.unpack(f.read(9))
        if length > size - pos - 9:
            scan.reason = f"record at byte {pos} (opcode 0x{opcode:02x}) runs past the end"
            break
        body = f.read(length)
        stream = ReadDataStream(io.BytesIO(body))
        end = pos + 9 + length
        try:
            if opcode == Opcode.CHUNK:
                chunk = Chunk.read(stream)
                _chunk_records(chunk, scan)
                open_chunk = ChunkIndex(
                    message_start_time=chunk.message_start_time,
                    message_end_time=chunk.message_end_time, chunk_start_offset=pos,
                    chunk_length=9 + length, message_index_offsets={},
                    message_index_length=0, compression=chunk.compression,
                    compressed_size=len(chunk.data), uncompressed_size=chunk.uncompressed_size)
                scan.chunk_indexes.append(open_chunk)
            elif opcode == Opcode.MESSAGE_INDEX:
                idx = MessageIndex.read(stream)
                if skipped_open is not None:  # the index of a skipped chunk: what it held
                    skipped_open.lost_messages += len(idx.records)
                if open_chunk is not None:
                    open_chunk.message_index_offsets[idx.channel_id] = pos
                    open_chunk.message_index_length = end - (
                        open_chunk.chunk_start_offset + open_chunk.chunk_length)
            elif opcode == Opcode.SCHEMA:
                s = Schema.read(stream)
                scan.schemas[s.id] = s
            elif opcode == Opcode.CHANNEL:
                c = Channel.read(stream)
                scan.channels[c.id] = c
            elif opcode == Opcode.ATTACHMENT:
                a = Attachment.read(stream)
                scan.attachment_indexes.append(AttachmentIndex(
                    offset=pos, length=9 + length, log_time=a.log_time,
                    create_time=a.create_time, data_size=len(a.data), name=a.name,
                    media_type=a.media_type))
            elif opcode == Opcode.METADATA:
                md = Metadata.read(stream)
                scan.metadata_indexes.append(MetadataIndex(offset=pos, length=9 + length,
                                                           name=md.name))
            elif opcode == Opcode.DATA_END:
                scan.data_end = pos
                scan.good_end = pos
                break
            elif opcode in (Opcode.FOOTER,):
                scan.reason = f"footer without data end at byte {pos}"
                break
            if opcode != Opcode.MESSAGE_INDEX:
                open_chunk = None if opcode != Opcode.CHUNK else open_chunk
                skipped_open = None
        except Exception as exc:  # a garbled record ends what can be kept...
            if opcode == Opcode.CHUNK and scan.chunk_indexes and \
                    scan.chunk_indexes[-1].chunk_start_offset == pos:
                scan.chunk_indexes.pop()
            if opcode == Opcode.CHUNK and _plausible_record_at(f, end, size):
                # ...unless it is a chunk whose framing held: step over it, unindexed, so
                # the intact chunks after it stay in the summary (its bytes stay too)
                scan.skipped.append(SkippedChunk(pos, 9 + length, str(exc)))
                open_chunk = None
                skipped_open = scan.skipped[-1]
                scan.good_end = end
                pos = end
                continue
            scan.reason = f"bad record at byte {pos} (opcode 0x{opcode:02x}): {exc}"
            break
        scan.good_end = end
        pos = end
    return scan


def is_sealed(path: Path) -> bool:
    """True when the file ends in a valid footer whose summary CRC matches."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            tail = 8 + 9 + 20
            if size < len(_MAGIC) * 2 + tail - 8:
                return False
            f.seek(size - tail)
            raw = f.read(tail)
            if raw[-8:] != _MAGIC or raw[0] != Opcode.FOOTER:
                return False
            summary_start, _offsets_start, crc = struct.unpack_from("<QQI", raw, 9)
            if crc == 0:
                return True
            start = summary_start or (size - tail)
            if not 0 < start <= size - tail:  # a summary that is not where it says
                return False
            f.seek(start)
            summary = f.read(size - tail - start)
            got = zlib.crc32(summary)
            got = zlib.crc32(raw[:9 + 16], got)
            return got == crc
    except OSError:
        return False


def _summary(scan: _Scan, summary_start: int) -> tuple[bytes, int]:
    b = RecordBuilder()
    offsets: list[SummaryOffset] = []

    def group(opcode: int, records: list) -> None:
        if not records:
            return
        start = b.count
        for r in records:
            r.write(b)
        offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                     group_length=b.count - start))

    group(Opcode.SCHEMA, list(scan.schemas.values()))
    group(Opcode.CHANNEL, list(scan.channels.values()))
    stats = Statistics(
        attachment_count=len(scan.attachment_indexes), channel_count=len(scan.channels),
        channel_message_counts=dict(scan.channel_counts), chunk_count=len(scan.chunk_indexes),
        message_count=scan.message_count, message_end_time=scan.end,
        message_start_time=scan.start or 0, metadata_count=len(scan.metadata_indexes),
        schema_count=len(scan.schemas))
    group(Opcode.STATISTICS, [stats])
    group(Opcode.CHUNK_INDEX, scan.chunk_indexes)
    group(Opcode.ATTACHMENT_INDEX, scan.attachment_indexes)
    group(Opcode.METADATA_INDEX, scan.metadata_indexes)
    offset_start = summary_start + b.count
    for o in offsets:
        o.write(b)
    return b.end(), offset_start


def repair(path: str | os.PathLike[str], *, protect_bytes: int = 0,
           dry_run: bool = False) -> RepairReport:
    """Seal a torn segment in place (a sealed one is left alone).

    ``protect_bytes`` is a prefix known to be shipped or durable: a repair that would cut
    into it is refused with :class:`LogError` instead of rewriting shipped bytes.
    """
    p = Path(path)
    report = RepairReport(p)
    try:
        f = open(p, "r+b")  # noqa: SIM115 - closed below, after the fsync
    except OSError as exc:
        raise LogError(f"{p}: cannot open: {exc.strerror or exc}") from None
    with f:
        f.seek(0, os.SEEK_END)
        size = report.original_bytes = f.tell()
        if is_sealed(p):
            report.sealed_before = True
            report.kept_bytes = report.final_bytes = size
            return report
        if size < len(_MAGIC):
            raise LogError(f"{p}: {size} bytes, shorter than the MCAP magic: nothing to keep")
        scan = _scan(f, size)  # type: ignore[arg-type]
        cut = scan.good_end
        if cut < protect_bytes:
            raise LogError(f"{p}: the last complete record ends at byte {cut}, inside the "
                           f"{protect_bytes} bytes already shipped; refusing to cut")
        report.kept_bytes = cut
        report.dropped_tail_bytes = size - cut
        report.messages = scan.message_count
        report.chunks = len(scan.chunk_indexes)
        report.skipped_chunks = list(scan.skipped)
        for c in scan.skipped:
            log.warning("%s: corrupt chunk at byte %d (%d bytes, %d messages) left out of "
                        "the index: %s", p, c.offset, c.length, c.lost_messages, c.reason)
        report.reason = scan.reason or ("summary torn" if scan.data_end is not None else
                                        "no summary")
        if dry_run:
            return report
        tail = RecordBuilder()
        if cut == len(_MAGIC):  # torn inside its Header: readers need one, so it gets one
            Header(profile="", library=f"sungate repair; {LIBRARY_IDENTIFIER}").write(tail)
        DataEnd(data_section_crc=0).write(tail)  # the cut is where Data End belongs
        data_end_bytes = tail.end()
        summary_start = cut + len(data_end_bytes)
        summary, offset_start = _summary(scan, summary_start)
        footer_prefix = struct.pack("<BQQQ", Opcode.FOOTER, 20,
                                    summary_start if summary else 0, offset_start)
        crc = zlib.crc32(footer_prefix, zlib.crc32(summary))
        fb = RecordBuilder()
        Footer(summary_start=summary_start if summary else 0,
               summary_offset_start=offset_start, summary_crc=crc).write(fb)
        f.truncate(cut)
        f.seek(cut)
        f.write(data_end_bytes + summary + fb.end() + _MAGIC)
        f.flush()
        os.fsync(f.fileno())
        report.final_bytes = f.tell()
    report.repaired = True
    log.info("%s: sealed in place: kept %d of %d bytes (%d messages, %d chunks); %s", p,
             report.kept_bytes, report.original_bytes, report.messages, report.chunks,
             report.reason)
    return report


def recover_torn(vehicle_dir: Path) -> list[RepairReport]:
    """Seal every torn segment of every session of a vehicle (at gateway start).

    A segment that cannot be repaired is reported and left as it is: nothing recorded
    is ever deleted here.
    """
    reports: list[RepairReport] = []
    if not vehicle_dir.is_dir():
        return reports
    for seg in sorted(vehicle_dir.glob("*/seg-*.mcap")):
        if is_sealed(seg):
            continue
        try:
            reports.append(repair(seg))
        except LogError as exc:
            log.error("cannot recover %s: %s", seg, exc)
            reports.append(RepairReport(seg, reason=str(exc)))
    return reports


def verify(path: str | os.PathLike[str]) -> list[str]:
    """Problems found in one segment (empty when it is sound).

    Checks: sealed with a valid summary CRC; an indexed read with chunk CRCs validated
    returns exactly the counts the statistics claim; every message decodes as JSON with
    its catalogue fields; per-channel sequences never repeat or go back.
    """
    import json

    from mcap.reader import make_reader

    from gateway.core import topics

    p = Path(path)
    problems: list[str] = []
    if not p.is_file():
        return [f"{p}: no such file"]
    if not is_sealed(p):
        problems.append(f"{p}: torn: no valid footer/summary (run `sungate log recover`)")
        return problems
    try:
        with open(p, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                return [f"{p}: sealed but without statistics"]
            counts: dict[int, int] = {}
            last_seq: dict[int, int] = {}
            for _schema, channel, message in reader.iter_messages(log_time_order=False):
                counts[channel.id] = counts.get(channel.id, 0) + 1
                try:
                    data = json.loads(message.data)
                except ValueError as exc:
                    problems.append(f"{p}: {channel.topic} message at log time "
                                    f"{message.log_time}: not JSON ({exc})")
                    continue
                if topics.is_known(channel.topic):
                    missing = topics.lookup(channel.topic).missing_fields(data)
                    if missing:
                        problems.append(f"{p}: {channel.topic}: missing fields {missing}")
                seq = message.sequence
                prev = last_seq.get(channel.id)
                if seq and prev is not None and seq <= prev and not (prev > 2**31 > seq):
                    problems.append(f"{p}: {channel.topic}: sequence {seq} after {prev} "
                                    "(duplicate or reordered)")
                last_seq[channel.id] = seq
            stats = summary.statistics
            if sum(counts.values()) != stats.message_count:
                problems.append(f"{p}: statistics say {stats.message_count} messages, "
                                f"read {sum(counts.values())}")
            for cid, n in stats.channel_message_counts.items():
                if counts.get(cid, 0) != n:
                    problems.append(f"{p}: channel {cid}: statistics {n}, read "
                                    f"{counts.get(cid, 0)}")
    except Exception as exc:  # any reader failure is a finding, not a crash
        problems.append(f"{p}: unreadable: {type(exc).__name__}: {exc}")
    return problems[:50]
