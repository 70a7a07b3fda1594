"""Sealing torn segments in place, verification, recovery at start, power-cut loss."""

from __future__ import annotations

import os
import random
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from gateway.core.clock import NS_PER_S
from gateway.core.errors import LogError
from gateway.core.record import Record
from gateway.mcaplog import reader as log_reader
from gateway.mcaplog.repair import is_sealed, recover_torn, repair, verify
from gateway.mcaplog.sink import McapSink
from tests.fake_time import FakeTime


def _write_session(tmp: Path, n: int = 2000, *, compression: str = "zstd", flush_every: int = 150,
                   finish: bool = True, ft: FakeTime | None = None, **kw: Any) -> McapSink:
    ft = ft or FakeTime()
    clock = ft.clock()
    sink = McapSink(tmp, "car1", "s1", clock=clock, compression=compression,
                    attachments=[("car.toml", "application/toml", b"[vehicle]\nid='car1'\n")],
                    **kw)
    sink.start()
    for i in range(n):
        ft.advance(0.01)
        t = clock.now_ns()
        topic, data = ((("/imu/accel", {"x_m_s2": i, "y_m_s2": 0.0, "z_m_s2": 9.8}),
                        ("/env/temperature", {"celsius": 20.0 + i / 1000}),
                        ("/env/wind", {"speed_m_s": i / 100}))[i % 3])
        sink.handle(Record(topic, t, data, t))
        if i % flush_every == 0:
            sink.tick()
    if finish:
        sink.stop()
    return sink


def _indexed(path: Path) -> tuple[Any, int]:
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        n = sum(1 for _ in reader.iter_messages())
    return summary, n


@pytest.mark.slow  # a whole simulated run or many cut points
@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_repair_at_many_cut_points_keeps_every_complete_chunk(tmp_path, compression):
    sink = _write_session(tmp_path / "d", compression=compression)
    data = sink.segments[0].read_bytes()
    # The oracle: how many messages lie in chunks that end before each cut.
    cuts = [*sorted(random.Random(3).sample(range(8, len(data)), 60)), len(data) - 1]
    for cut in cuts:
        torn = tmp_path / f"cut-{cut}.mcap"
        torn.write_bytes(data[:cut])
        expected = sum(1 for _ in log_reader.iter_messages(torn, on_tear=lambda _t: None))
        report = repair(torn)
        assert report.repaired and not report.sealed_before
        assert is_sealed(torn)
        summary, n = _indexed(torn)
        assert n == report.messages == expected == summary.statistics.message_count
        assert torn.read_bytes()[: report.kept_bytes] == data[: report.kept_bytes]
        assert not verify(torn), verify(torn)


def test_unfinished_writer_is_sealed_with_everything_flushed(tmp_path):
    sink = _write_session(tmp_path / "d", finish=False)
    seg = sink.segments[0]
    flushed = seg.stat().st_size
    assert not is_sealed(seg)
    report = repair(seg)
    assert report.kept_bytes == flushed  # the flushed prefix is kept whole
    summary, n = _indexed(seg)
    assert n == report.messages > 0
    assert summary.attachment_indexes and summary.metadata_indexes  # indexes rebuilt


def test_sealed_file_left_alone_and_repair_is_idempotent(tmp_path):
    sink = _write_session(tmp_path / "d")
    seg = sink.segments[0]
    before = seg.read_bytes()
    assert repair(seg).sealed_before and seg.read_bytes() == before
    torn = tmp_path / "t.mcap"
    torn.write_bytes(before[: len(before) // 2])
    first = repair(torn)
    after = torn.read_bytes()
    second = repair(torn)
    assert second.sealed_before and torn.read_bytes() == after and first.repaired


def _chunk_middle(path: Path, k: int) -> int:
    """Offset of a byte inside the body of chunk ``k`` (from the sealed file's index)."""
    summary, _ = _indexed(path)
    ci = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[k]
    return ci.chunk_start_offset + ci.chunk_length // 2


def test_a_corrupt_chunk_inside_is_left_out_and_every_intact_chunk_kept(tmp_path):
    sink = _write_session(tmp_path / "d")
    seg = sink.segments[0]
    summary, total = _indexed(seg)
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    bad = chunks[5]  # after the chunks that define the channels
    data = bytearray(seg.read_bytes())
    data[bad.chunk_start_offset + bad.chunk_length // 2] ^= 0x40
    torn = tmp_path / "t.mcap"
    cut = len(data) - 300
    torn.write_bytes(bytes(data[:cut]))  # torn, with a garbled chunk inside
    shipped = bytes(data[:bad.chunk_start_offset + bad.chunk_length + 10])
    report = repair(torn, protect_bytes=len(shipped))
    assert report.repaired and torn.read_bytes()[:len(shipped)] == shipped  # not rewritten
    [skipped] = report.skipped_chunks
    assert skipped.offset == bad.chunk_start_offset and skipped.length == bad.chunk_length
    assert skipped.lost_messages > 0 and skipped.reason
    after, n = _indexed(torn)  # mcap's own indexed reader, CRCs on
    kept = sorted(c.chunk_start_offset for c in after.chunk_indexes)
    assert bad.chunk_start_offset not in kept
    assert [c.chunk_start_offset for c in chunks if c.chunk_start_offset != bad.chunk_start_offset
            and c.chunk_start_offset + c.chunk_length <= report.kept_bytes] == kept
    assert n == report.messages and n + skipped.lost_messages <= total
    assert n > total // 2  # the chunks after the bad one are still there
    assert report.to_json_obj()["skipped_chunks"][0]["offset"] == bad.chunk_start_offset


def test_refuses_to_cut_into_shipped_bytes(tmp_path):
    sink = _write_session(tmp_path / "d")
    data = sink.segments[0].read_bytes()
    torn = tmp_path / "t.mcap"
    torn.write_bytes(data[: len(data) - 200])
    kept = repair(torn, dry_run=True).kept_bytes
    with pytest.raises(LogError, match="already shipped"):
        repair(torn, protect_bytes=kept + 1)
    assert torn.read_bytes() == data[: len(data) - 200]  # untouched


def test_not_mcap_is_a_clear_error(tmp_path):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"hello world, not mcap at all")
    with pytest.raises(LogError, match="bad magic at byte 0"):
        repair(bad)


def test_verify_finds_torn_and_garbled(tmp_path):
    sink = _write_session(tmp_path / "d")
    seg = sink.segments[0]
    assert verify(seg) == []
    data = bytearray(seg.read_bytes())
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(bytes(data[:-100]))
    assert "torn" in verify(torn)[0]
    data[_chunk_middle(seg, 3)] ^= 0x01
    garbled = tmp_path / "garbled.mcap"
    garbled.write_bytes(bytes(data))
    assert verify(garbled)


def test_recover_torn_over_a_vehicle_dir(tmp_path):
    data = tmp_path / "data"
    a = _write_session(data, finish=True)
    ft = FakeTime()
    b = McapSink(data, "car1", "s2", clock=ft.clock())
    b.start()
    for i in range(300):
        ft.advance(0.01)
        b.handle(Record("/env/wind", ft.clock().now_ns(), {"speed_m_s": i}))
        if i % 50 == 0:
            ft.advance(1.0)
            b.tick()
    reports = recover_torn(data / "car1")
    assert [r.path for r in reports] == b.segments  # the sealed one is skipped
    assert all(is_sealed(p) for p in a.segments + b.segments)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 400), st.integers(0, 2**32 - 1))
def test_power_cut_loses_at_most_one_flush_interval(n_after, seed):
    """Unsynced bytes vanish (plus garbage where a page was half written): ≤ 1 interval lost."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        synced: dict[int, int] = {}

        def fsync(fd: int) -> None:
            os.fsync(fd)
            synced[os.fstat(fd).st_ino] = os.fstat(fd).st_size

        ft = FakeTime()
        clock = ft.clock()
        sink = McapSink(Path(tmp), "car1", "s1", clock=clock, flush_interval_s=1.0,
                        fsync_fn=fsync)
        sink.start()
        last_t = 0
        for _ in range(200 + n_after):
            ft.advance(0.02)  # 50 records/s
            last_t = clock.now_ns()
            sink.handle(Record("/env/wind", last_t, {"speed_m_s": 1.0}, last_t))
            sink.tick()
        seg = sink.segments[0]
        # The power cut: the file is what was fsynced, plus a half-written page of junk.
        size = synced[seg.stat().st_ino]
        rng = random.Random(seed)
        with open(seg, "r+b") as f:
            f.truncate(size)
            f.seek(size)
            f.write(bytes(rng.randrange(256) for _ in range(rng.randrange(0, 600))))
        report = repair(seg)
        messages = list(log_reader.iter_messages(seg))
        assert len(messages) == report.messages
        lost_s = (last_t - messages[-1].log_time_ns) / NS_PER_S
        assert lost_s <= 1.0 + 0.02
        assert [m.sequence for m in messages] == list(range(1, len(messages) + 1))
