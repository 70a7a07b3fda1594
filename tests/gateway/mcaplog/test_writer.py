"""ChunkWriter: the same bytes as mcap's Writer for the same calls, read by mcap's readers."""

from __future__ import annotations

import io
import random
from typing import Any

import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from gateway.mcaplog import reader as log_reader
from gateway.mcaplog.writer import ChunkWriter


def drive(w: Any, seed: int, *, batched: bool = False) -> None:
    """One script of writer calls: metadata, attachment, schema, channels registered
    inside chunks, messages out of time order, flushes (one with nothing open), rollover."""
    rng = random.Random(seed)
    w.start(profile="", library="test")
    w.add_metadata("sungate.segment", {"a": "b"})
    w.add_attachment(create_time=0, log_time=5, name="car.toml", media_type="text/plain",
                     data=b"[car]\n")
    schema = w.register_schema(name="s", encoding="jsonschema", data=b"{}")
    a = w.register_channel(topic="/a", message_encoding="json", schema_id=schema)
    b = 0
    pending: list[tuple[int, int, int, int, bytes]] = []
    for i in range(3000):
        if i == 500:
            if batched:
                w.add_messages(pending)
                pending.clear()
            b = w.register_channel(topic="/b", message_encoding="json", schema_id=0)
        channel = a if i < 500 or rng.random() < 0.5 else b
        t = 1_000 + 10 * i + rng.randint(-50, 50)
        data = bytes(rng.randint(0, 200))
        if batched:
            pending.append((channel, i, t, t - 3, data))
        else:
            w.add_message(channel_id=channel, log_time=t, data=data, publish_time=t - 3,
                          sequence=i)
        if i % 700 == 0:
            if batched:
                w.add_messages(pending)
                pending.clear()
            w.flush()
    if batched:
        w.add_messages(pending)
    w.flush()
    w.flush()  # nothing open: writes nothing
    w.register_channel(topic="/never", message_encoding="json", schema_id=0)
    w.finish()


@pytest.mark.parametrize("compression", list(CompressionType))
def test_bytes_equal_mcap_writer(compression: CompressionType) -> None:
    theirs, ours, batched = io.BytesIO(), io.BytesIO(), io.BytesIO()
    drive(Writer(theirs, chunk_size=20_000, compression=compression), 1)
    drive(ChunkWriter(ours, chunk_size=20_000, compression=compression), 1)
    drive(ChunkWriter(batched, chunk_size=20_000, compression=compression), 1, batched=True)
    assert ours.getvalue() == theirs.getvalue()
    assert batched.getvalue() == theirs.getvalue()


def test_reads_back_indexed_and_linear() -> None:
    buf = io.BytesIO()
    drive(ChunkWriter(buf, chunk_size=20_000), 2)
    data = buf.getvalue()
    reader = make_reader(io.BytesIO(data), validate_crcs=True)
    summary = reader.get_summary()
    assert summary is not None and summary.statistics is not None
    messages = list(reader.iter_messages(log_time_order=False))
    assert len(messages) == 3000 == summary.statistics.message_count
    assert sum(summary.statistics.channel_message_counts.values()) == 3000
    assert summary.statistics.chunk_count == len(summary.chunk_indexes) > 5
    assert [m.sequence for _s, _c, m in messages] == list(range(3000))
    times = [m.log_time for _s, _c, m in messages]
    assert summary.statistics.message_start_time == min(times)
    assert summary.statistics.message_end_time == max(times)
    assert [c.topic for c in summary.channels.values()] == ["/a", "/b", "/never"]
    ordered = [m.log_time for _s, _c, m in
               make_reader(io.BytesIO(data)).iter_messages(log_time_order=True)]
    assert ordered == sorted(times)
    records = list(StreamReader(io.BytesIO(data), skip_magic=False).records)
    assert sum(type(r).__name__ == "Message" for r in records) == 3000


def test_unfinished_file_reads_up_to_the_last_flush(tmp_path) -> None:
    path = tmp_path / "torn.mcap"
    with path.open("wb") as f:
        w = ChunkWriter(f, chunk_size=1 << 20)
        w.start()
        ch = w.register_channel(topic="/env/wind", message_encoding="json", schema_id=0)
        for i in range(10):
            w.add_message(ch, 100 + i, b'{"speed_m_s":1.0}', 100 + i, i + 1)
        w.flush()
        w.add_message(ch, 200, b'{"speed_m_s":2.0}', 200, 11)  # never flushed: lost
    got = list(log_reader.iter_messages(path))
    assert [m.sequence for m in got] == list(range(1, 11))


def test_one_zstd_context_for_every_chunk(monkeypatch) -> None:
    """Chunks are compressed on the writer's one context (zstandard.compress made and
    freed ~1 MiB per chunk); the bytes stay mcap's Writer's (the test above)."""
    import zstandard

    made: list[str] = []
    real_compressor, real_compress = zstandard.ZstdCompressor, zstandard.compress

    def compressor(*args: Any, **kwargs: Any) -> Any:
        made.append("ZstdCompressor")
        return real_compressor(*args, **kwargs)

    def compress(*args: Any, **kwargs: Any) -> bytes:
        made.append("compress")
        return real_compress(*args, **kwargs)

    monkeypatch.setattr(zstandard, "ZstdCompressor", compressor)
    monkeypatch.setattr(zstandard, "compress", compress)
    w = ChunkWriter(io.BytesIO(), chunk_size=1000)
    w.start()
    channel = w.register_channel(topic="/a", message_encoding="json", schema_id=0)
    for i in range(50):
        w.add_message(channel_id=channel, log_time=i, data=b"{}" * 100, publish_time=i)
        w.flush()
    w.finish()
    assert w.statistics().chunk_count == 50
    assert made == ["ZstdCompressor"]


def test_open_segment_keeps_a_compact_chunk_index() -> None:
    """What the writer holds per closed chunk (its summary's Chunk Index) is the record's
    bytes, not objects: a 10-minute segment of 30 channels held ~1.5 MiB, now ~0.25."""
    import tracemalloc

    w = ChunkWriter(io.BytesIO())
    w.start()
    channels = [w.register_channel(topic=f"/t{i}", message_encoding="json", schema_id=0)
                for i in range(30)]
    t = 1_800_000_000_000_000_000
    tracemalloc.start()
    try:
        w.flush()
        before = tracemalloc.get_traced_memory()[0]
        for _ in range(300):
            for channel in channels:
                t += 1000
                w.add_message(channel_id=channel, log_time=t, data=b"{}", publish_time=t)
            w.flush()
        w._stream = io.BytesIO()  # the file's bytes are not the writer's state
        per_chunk = (tracemalloc.get_traced_memory()[0] - before) / 300
    finally:
        tracemalloc.stop()
    assert per_chunk < 800, per_chunk
