"""log_reader: sealed and torn segments, cut at every offset, garbled tails, bad paths."""

from __future__ import annotations

import io
import json
import logging
import math
import struct
import tempfile
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk
from mcap.writer import Writer

from gateway.core.clock import NS_PER_S, Clock
from gateway.core.errors import LogError
from gateway.core.record import Record
from gateway.mcaplog.reader import LogMessage, Tear, iter_messages, segment_info
from gateway.mcaplog.sink import McapSink
from tests.fake_time import FakeTime

UTC0 = 1_796_000_000 * NS_PER_S



TOPICS = ("/imu/accel", "/gps/fix", "/power/bus")


def write_session(
    directory: Path, n: int, *, every_s: float = 0.01, flush_s: float = 0.05,
    finish: bool = True, payload: int = 3, **kw: Any
) -> tuple[McapSink, FakeTime]:
    """n records over three topics, a flush every ``flush_s`` (many small chunks)."""
    ft = FakeTime(UTC0)
    clock = Clock(monotonic_ns=ft.monotonic_ns, time_ns=ft.time_ns)
    sink = McapSink(directory, "car1", "s1", clock=clock, fsync=False,
                    flush_interval_s=flush_s, **kw)
    sink.start()
    for i in range(n):
        ft.advance(every_s)
        now = clock.now_ns()
        sink.handle(Record(TOPICS[i % 3], now - 500, {"i": i, "v": [0.5] * payload},
                           recv_ns=now))
        sink.tick()
    if finish:
        sink.stop()
    return sink, ft


def chunk_table(path: Path) -> list[tuple[int, list[tuple[str, int, int]]]]:
    """Oracle from mcap's own indexed reader: (end offset, messages) per chunk."""
    out = []
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            f.seek(ci.chunk_start_offset + 9)
            chunk = Chunk.read(ReadDataStream(f))
            msgs = [
                (summary.channels[r.channel_id].topic, r.sequence, r.log_time)
                for r in breakup_chunk(chunk, validate_crc=True)
                if isinstance(r, Message)
            ]
            out.append((ci.chunk_start_offset + ci.chunk_length, msgs))
    return out


def expected_at(table: list[tuple[int, list[tuple[str, int, int]]]], cut: int) -> list:
    return [m for end, msgs in table if end <= cut for m in msgs]


def key(m: LogMessage) -> tuple[str, int, int]:
    return (m.topic, m.sequence, m.log_time_ns)


def read_all(path: Path, **kw: Any) -> tuple[list[LogMessage], list[Tear]]:
    tears: list[Tear] = []
    return list(iter_messages(path, on_tear=tears.append, **kw)), tears


@pytest.fixture(scope="module")
def sealed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    sink, _ = write_session(tmp_path_factory.mktemp("sealed"), 240,
                            attachments=[("car.toml", "application/toml", b"a = 1\n")])
    assert len(sink.segments) == 1
    return sink.segments[0]


# -- sealed ------------------------------------------------------------------------------------


def test_sealed_segment_messages_and_info(sealed: Path) -> None:
    messages, tears = read_all(sealed)
    assert tears == []
    assert len(messages) == 240
    assert [m.data["i"] for m in messages] == list(range(240))
    first = messages[0]
    assert first.topic == "/imu/accel" and first.schema_name == "sungate.imu.accel"
    assert first.publish_time_ns == first.log_time_ns - 500
    assert messages[1].schema_name == "foxglove.LocationFix"
    for topic in TOPICS:
        assert [m.sequence for m in messages if m.topic == topic] == list(range(1, 81))

    info = segment_info(sealed)
    assert info.sealed and info.torn_offset is None and info.torn_reason is None
    assert info.bytes == info.readable_bytes == sealed.stat().st_size
    assert info.message_count == 240
    assert dict(info.message_counts) == {t: 80 for t in TOPICS}
    assert info.topic_schemas["/gps/fix"] == "foxglove.LocationFix"
    assert info.first_log_time_ns == messages[0].log_time_ns
    assert info.last_log_time_ns == messages[-1].log_time_ns
    assert info.attachments == ("car.toml",)
    assert info.metadata["sungate.segment"]["vehicle_id"] == "car1"
    assert "sungate.topics" in info.metadata
    assert info.chunk_count == len(chunk_table(sealed)) > 40
    json.dumps(info.to_json_obj())


def test_torn_info_agrees_with_sealed_info(sealed: Path, tmp_path: Path) -> None:
    """The linear scan (torn path) counts what the summary says, on the same bytes."""
    table = chunk_table(sealed)
    cut = table[-1][0]  # right after the last chunk: no message lost, no footer
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(sealed.read_bytes()[:cut])
    a, b = segment_info(sealed), segment_info(torn)
    assert not b.sealed and b.torn_offset is not None and b.torn_offset >= cut
    for name in ("message_count", "message_counts", "topic_schemas", "first_log_time_ns",
                 "last_log_time_ns", "metadata", "attachments", "chunk_count"):
        assert getattr(a, name) == getattr(b, name), name


# -- torn: every cut point ---------------------------------------------------------------------


@pytest.mark.slow  # a whole simulated run or many cut points
def test_every_cut_point_gives_exactly_the_complete_chunks(sealed: Path, tmp_path: Path) -> None:
    data = sealed.read_bytes()
    table = chunk_table(sealed)
    cut_path = tmp_path / "cut.mcap"
    cuts = [*range(0, len(data), 53), *(end + d for end, _ in table for d in (-1, 0, 1)),
            len(data) - 1]
    for n, cut in enumerate(sorted(set(c for c in cuts if 0 <= c <= len(data)))):
        cut_path.write_bytes(data[:cut])
        messages, tears = read_all(cut_path)
        assert [key(m) for m in messages] == expected_at(table, cut), cut
        assert len(tears) == 1 and 0 <= tears[0].offset <= cut, cut
        if n % 5 == 0:
            info = segment_info(cut_path)
            assert not info.sealed and info.message_count == len(messages)
            assert info.torn_offset == tears[0].offset and info.torn_reason
            ordered, _ = read_all(cut_path, log_time_order=True)
            assert [key(m) for m in ordered] == [key(m) for m in messages]


def test_flushed_but_never_finished(tmp_path: Path) -> None:
    sink, ft = write_session(tmp_path, 90, finish=False)
    ft.advance(1.0)
    sink.tick()
    path = sink.segments[0]
    messages, tears = read_all(path)
    assert [m.data["i"] for m in messages] == list(range(90))
    assert tears[0].offset == path.stat().st_size
    assert "no footer" in tears[0].reason
    info = segment_info(path)
    assert not info.sealed and info.message_count == 90
    sink.stop()
    assert segment_info(path).sealed


def test_default_tear_report_is_a_warning(sealed: Path, tmp_path: Path,
                                          caplog: pytest.LogCaptureFixture) -> None:
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(sealed.read_bytes()[:5000])
    with caplog.at_level(logging.WARNING, logger="gateway.mcaplog.reader"):
        list(iter_messages(torn))
    assert any("torn at byte" in r.getMessage() and str(torn) in r.getMessage()
               for r in caplog.records)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n=st.integers(min_value=0, max_value=60),
    every_s=st.sampled_from([0.003, 0.02, 0.3]),
    payload=st.integers(min_value=0, max_value=40),
    compression=st.sampled_from(["zstd", "lz4", "none"]),
    cut_fraction=st.floats(min_value=0.0, max_value=1.0),
)
def test_any_cut_of_any_session_reads_a_prefix(
    n: int, every_s: float, payload: int, compression: str, cut_fraction: float
) -> None:
    with tempfile.TemporaryDirectory() as d:
        sink, _ = write_session(Path(d), n, every_s=every_s, payload=payload,
                                compression=compression)
        path = sink.segments[0]
        data = path.read_bytes()
        cut = int(len(data) * cut_fraction)
        table = chunk_table(path)
        path.write_bytes(data[:cut])
        messages, tears = read_all(path)
        assert [key(m) for m in messages] == expected_at(table, cut)
        assert (tears == []) == (cut == len(data))


# -- garbled ------------------------------------------------------------------------------------


def test_a_corrupt_chunk_is_stepped_over_and_the_rest_read(sealed: Path, tmp_path: Path,
                                                           caplog) -> None:
    data = bytearray(sealed.read_bytes())
    table = chunk_table(sealed)
    with open(sealed, "rb") as f:
        summary = make_reader(f).get_summary()
    starts = sorted(ci.chunk_start_offset for ci in summary.chunk_indexes)
    # chunks 0-2 each define a channel (the first message of each topic); chunk 5 does not
    bad_start = starts[5]
    data[bad_start + 60] ^= 0xFF  # inside the compressed records
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING, logger="gateway.mcaplog.reader"):
        messages, tears = read_all(bad)
    expected = [k for i, (_start, keys) in enumerate(table) if i != 5 for k in keys]
    assert [key(m) for m in messages] == expected  # every intact chunk, before and after
    assert tears == []
    assert any(f"corrupt chunk at byte {bad_start}" in r.getMessage() for r in caplog.records)


def test_a_corrupt_chunk_that_defined_a_channel_takes_that_channel_with_it(sealed, tmp_path):
    """The limit of skipping: a channel is defined once, in the chunk of its first message;
    when that chunk is lost no reader can tell what the later messages of it are."""
    data = bytearray(sealed.read_bytes())
    table = chunk_table(sealed)
    with open(sealed, "rb") as f:
        summary = make_reader(f).get_summary()
    starts = sorted(ci.chunk_start_offset for ci in summary.chunk_indexes)
    data[starts[2] + 60] ^= 0xFF  # the chunk holding the third topic's channel
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    messages, tears = read_all(bad)
    lost_topic = table[2][1][0][0]
    assert tears == [] and lost_topic not in {m.topic for m in messages}
    others = [k for i, (_s, keys) in enumerate(table) if i != 2 for k in keys
              if k[0] != lost_topic]
    assert [key(m) for m in messages] == others


def test_absurd_lengths_stop_cleanly(sealed: Path, tmp_path: Path) -> None:
    table = chunk_table(sealed)
    prefix = sealed.read_bytes()[: table[3][0]]
    for garbage in (
        b"\x06" + struct.pack("<Q", 2**63),  # a record claiming 8 EiB (foxglove/mcap#1220)
        b"\x06" + struct.pack("<Q", 40) + struct.pack("<QQQI", 0, 0, 0, 0)
        + struct.pack("<I", 2**31) + b"zstd",  # a string length past the end
        b"\x05" + struct.pack("<Q", 3) + b"abc",  # a message shorter than its header
        b"\x05",  # a lone opcode
        b"\xff" * 9,
    ):
        path = tmp_path / "garbage.mcap"
        path.write_bytes(prefix + garbage)
        messages, tears = read_all(path)
        assert [key(m) for m in messages] == expected_at(table, len(prefix))
        assert tears and tears[0].offset == len(prefix)
        assert not segment_info(path).sealed


def test_bad_paths_raise_log_error_with_path_and_offset(tmp_path: Path) -> None:
    missing = tmp_path / "nope.mcap"
    with pytest.raises(LogError, match=r"nope\.mcap.*no such file.*byte 0"):
        list(iter_messages(missing))
    with pytest.raises(LogError, match="no such file"):
        segment_info(missing)
    text = tmp_path / "notes.txt"
    text.write_text("hello, this is not an MCAP file\n")
    for fn in (segment_info, lambda p: list(iter_messages(p))):
        with pytest.raises(LogError, match=r"notes\.txt: not an MCAP file \(bad magic at byte 0\)"):
            fn(text)
    with pytest.raises(LogError, match="is a directory"):
        segment_info(tmp_path)


@pytest.mark.parametrize("content", [b"", b"\x89MC", b"\x89MCAP0\r\n"])
def test_files_cut_before_the_header_are_torn_and_empty(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "seg-000001.mcap"
    path.write_bytes(content)
    messages, tears = read_all(path)
    assert messages == [] and len(tears) == 1 and tears[0].offset <= len(content)
    info = segment_info(path)
    assert not info.sealed and info.message_count == 0 and info.first_log_time_ns is None


# -- ordering and foreign files ------------------------------------------------------------------


def test_log_time_order_merges_chunks(tmp_path: Path) -> None:
    """Receive times out of order across chunks: log-time order sorts, ties in file order."""
    ft = FakeTime(UTC0)
    clock = Clock(monotonic_ns=ft.monotonic_ns, time_ns=ft.time_ns)
    sink = McapSink(tmp_path, "car1", "s1", clock=clock, fsync=False, flush_interval_s=0.5)
    sink.start()
    recv = [50, 10, 30, 30, 20, 60, 5, 30, 40, 70, 15, 30]
    for i, r in enumerate(recv):
        sink.handle(Record("/env/wind", r, {"i": i}, recv_ns=UTC0 + r))
        ft.advance(0.2)  # a flush every ~3 records
        sink.tick()
    sink.stop()
    path = sink.segments[0]
    in_file, _ = read_all(path)
    assert [m.data["i"] for m in in_file] == list(range(len(recv)))
    ordered, _ = read_all(path, log_time_order=True)
    expect = sorted(range(len(recv)), key=lambda i: (recv[i], i))
    assert [m.data["i"] for m in ordered] == expect
    with open(path, "rb") as f:  # the indexed reader agrees
        lib = [json.loads(m.data)["i"] for _s, _c, m in make_reader(f).iter_messages()]
    assert lib == expect


def test_select_filters_before_decoding(sealed: Path) -> None:
    seen: list[tuple[str, int, int]] = []

    def select(topic: str, log_ns: int, publish_ns: int) -> bool:
        seen.append((topic, log_ns, publish_ns))
        return topic == "/gps/fix"

    messages = list(iter_messages(sealed, select=select))
    assert len(seen) == 240 and {m.topic for m in messages} == {"/gps/fix"}


def test_a_topics_filter_keeps_exactly_those_messages(sealed: Path, tmp_path: Path) -> None:
    everything = list(iter_messages(sealed))
    only = list(iter_messages(sealed, topics={"/gps/fix"}))
    assert only == [m for m in everything if m.topic == "/gps/fix"] and only
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(sealed.read_bytes()[: sealed.stat().st_size * 2 // 3])
    tears: list[object] = []
    cut = list(iter_messages(torn, topics={"/gps/fix"}, on_tear=tears.append))
    full: list[object] = []
    assert cut == [m for m in iter_messages(torn, on_tear=full.append) if m.topic == "/gps/fix"]
    assert tears == full and tears  # the same tear, at the same byte


def _foreign(path: Path, *, encoding: str = "json", chunking: bool = True,
             payloads: list[bytes] | None = None) -> None:
    if payloads is None:
        payloads = [json.dumps({"i": i}).encode() for i in range(3)]
    with open(path, "wb") as f:
        w = Writer(f, use_chunking=chunking)
        w.start()
        cid = w.register_channel("/x", encoding, 0)
        for i, data in enumerate(payloads):
            w.add_message(cid, log_time=i, data=data, publish_time=i)
        w.finish()


def test_other_writers_json_reads_as_json_reads_it(tmp_path: Path) -> None:
    """NaN/Infinity literals, huge numbers and non-ASCII escapes (Python's json writes
    them; the fast decoder refuses some) read as the standard library reads them."""
    data = [{"nan": float("nan"), "inf": float("-inf")}, {"big": 2**70, "e": 1e-7},
            {"s": "\u00e9\u2603", "raw": "é"}]
    path = tmp_path / "foreign.mcap"
    _foreign(path, payloads=[json.dumps(d, ensure_ascii=i != 2).encode()
                             for i, d in enumerate(data)])
    got = [m.data for m in read_all(path)[0]]
    assert math.isnan(got[0]["nan"]) and got[0]["inf"] == float("-inf")
    assert got[1:] == data[1:] and type(got[1]["big"]) is int


@pytest.mark.parametrize("payload, match", [
    (b"[1, 2]", "not a JSON object"), (b'{"a": 1', "not JSON"),
    (b'{"a": "\xff"}', "not JSON"), (b"", "not JSON")])
def test_bad_payloads_are_log_errors_naming_the_topic(tmp_path: Path, payload: bytes,
                                                       match: str) -> None:
    path = tmp_path / "bad.mcap"
    _foreign(path, payloads=[payload])
    with pytest.raises(LogError, match=f"topic /x: payload is {match}"):
        list(iter_messages(path))


def test_loose_messages_without_chunks(tmp_path: Path) -> None:
    path = tmp_path / "loose.mcap"
    _foreign(path, chunking=False)
    messages, tears = read_all(path)
    assert [m.data for m in messages] == [{"i": 0}, {"i": 1}, {"i": 2}] and tears == []
    assert [m.data for m in read_all(path, log_time_order=True)[0]] == [{"i": i} for i in range(3)]
    info = segment_info(path)
    assert info.sealed and info.message_counts == {"/x": 3}


def test_non_json_channel_is_a_log_error_naming_topic(tmp_path: Path) -> None:
    path = tmp_path / "proto.mcap"
    _foreign(path, encoding="protobuf")
    with pytest.raises(LogError, match=r"/x.*protobuf"):
        list(iter_messages(path))
    assert segment_info(path).message_count == 3  # describing it still works


def test_mcap_indexed_reader_fails_on_a_torn_file() -> None:
    """Why the linear path exists: make_reader cannot read a file without footer.

    See docs/LOGGING.md, "Reading a torn segment".
    """
    buf = io.BytesIO()
    w = Writer(buf)
    w.start()
    cid = w.register_channel("/x", "json", 0)
    w.add_message(cid, log_time=1, data=b"{}", publish_time=1)
    w.flush()
    with pytest.raises((McapError, struct.error)):
        list(make_reader(io.BytesIO(buf.getvalue())).iter_messages())


def test_garbled_summary_is_not_sealed(sealed: Path, tmp_path: Path) -> None:
    data = bytearray(sealed.read_bytes())
    data[-40] ^= 0x01  # inside the summary offsets, covered by the summary CRC
    bad = tmp_path / "bad-summary.mcap"
    bad.write_bytes(bytes(data))
    info = segment_info(bad)
    assert not info.sealed and "summary CRC mismatch" in (info.torn_reason or "")
    assert info.message_count == 240  # the data section is intact


def test_the_topics_filter_holds_in_log_time_order_too(sealed):
    for order in (False, True):
        got = {m.topic for m in iter_messages(sealed, log_time_order=order,
                                              topics=[TOPICS[1]])}
        assert got == {TOPICS[1]}, order
