"""McapSink: segments, metadata, durability points, rotation and the fsyncgate rule."""

from __future__ import annotations

import builtins
import errno
import json
import os
import signal
import stat
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from gateway.core import topics
from gateway.core.bus import Bus
from gateway.core.clock import NS_PER_S, Clock
from gateway.core.errors import ConfigError
from gateway.core.record import Record, dumps_data
from gateway.mcaplog import layout
from gateway.mcaplog import reader as log_reader
from gateway.mcaplog import sink as mcap_log
from gateway.mcaplog.layout import new_session_id, session_dir
from gateway.mcaplog.sink import McapSink
from tests.fake_time import FakeTime

UTC0 = 1_796_000_000 * NS_PER_S



@pytest.fixture
def ft() -> FakeTime:
    return FakeTime(UTC0)


@pytest.fixture
def clock(ft: FakeTime) -> Clock:
    return Clock(monotonic_ns=ft.monotonic_ns, time_ns=ft.time_ns)


def make_sink(tmp_path: Path, clock: Clock, **kw: Any) -> McapSink:
    kw.setdefault("fsync", True)
    return McapSink(tmp_path / "data", "car1", "sess1", clock=clock, **kw)


def record(clock: Clock, topic: str, **data: Any) -> Record:
    """A record measured 1 ms before it was received, as a driver would stamp it."""
    now = clock.now_ns()
    return Record(topic, now - 1_000_000, data, recv_ns=now)


def read_indexed(path: Path) -> tuple[Any, list[tuple[Any, Any, Any]]]:
    """Summary and messages through mcap's own indexed (seeking) reader, CRCs checked."""
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        messages = list(reader.iter_messages(log_time_order=False))
    return summary, messages


@pytest.fixture
def fsync_calls(monkeypatch: pytest.MonkeyPatch) -> list[tuple[int, int, bool]]:
    """Spy on os.fsync: (inode, size at fsync, is directory) per call; fsyncs for real."""
    calls: list[tuple[int, int, bool]] = []
    real = os.fsync

    def spy(fd: int) -> None:
        st = os.fstat(fd)
        calls.append((st.st_ino, st.st_size, stat.S_ISDIR(st.st_mode)))
        real(fd)

    monkeypatch.setattr(os, "fsync", spy)
    return calls


# -- ids and paths -------------------------------------------------------------------------


@pytest.mark.parametrize("bad", ["", "-car", "car 1", "car/1", "a" * 65, "car\n", "é"])
def test_bad_ids_are_refused_naming_the_value(tmp_path: Path, clock: Clock, bad: str) -> None:
    with pytest.raises(ConfigError, match="vehicle_id") as err:
        McapSink(tmp_path, bad, "s1", clock=clock)
    assert repr(bad) in str(err.value)
    with pytest.raises(ConfigError, match="session_id"):
        McapSink(tmp_path, "car1", bad, clock=clock)


def test_good_ids_and_session_dir(tmp_path: Path) -> None:
    assert session_dir(tmp_path, "Car_1.b-2", "x" * 64) == tmp_path / "Car_1.b-2" / ("x" * 64)
    with pytest.raises(ConfigError):
        session_dir(tmp_path, "car1", "../etc")


def test_new_session_id_is_utc_second_plus_unique_suffix() -> None:
    t = 1_797_192_900 * NS_PER_S + 123  # 2026-12-13T20:15:00Z
    sid = new_session_id(t)
    assert sid.startswith("20261213T201500Z-")
    assert layout.ID_PATTERN.fullmatch(sid)
    assert len({new_session_id(t) for _ in range(50)}) > 40  # same second, distinct ids
    assert new_session_id(t, suffix="ab") == "20261213T201500Z-ab"


@pytest.mark.parametrize(
    "kw",
    [
        {"compression": "gzip"},
        {"flush_interval_s": 0},
        {"segment_max_bytes": 0},
        {"segment_max_s": -1},
        {"metadata": {"vehicle_id": "x"}},
        {"metadata": {"k": 1}},
        {"attachments": [("a", "text/plain", "not bytes")]},
    ],
)
def test_bad_options_are_config_errors(tmp_path: Path, clock: Clock, kw: dict) -> None:
    with pytest.raises(ConfigError):
        make_sink(tmp_path, clock, **kw)


# -- a sealed segment, read back with mcap's own reader ---------------------------------------


def test_sealed_segment_reads_back_indexed(tmp_path: Path, ft: FakeTime, clock: Clock) -> None:
    sink = make_sink(tmp_path, clock)
    sink.start()
    written: list[Record] = []
    for i in range(50):
        ft.advance(0.01)
        written.append(record(clock, "/imu/accel", x_m_s2=i * 0.1, y_m_s2=0.0, z_m_s2=9.81))
        if i % 5 == 0:
            written.append(record(clock, "/gps/fix", latitude=52.0 + i, longitude=4.0,
                                  altitude=1.0, frame_id="gps"))
        if i % 10 == 0:
            written.append(record(clock, "/motor/MotorDriveCommand", motor_current=0.5))
    for r in written:
        sink.handle(r)
        sink.tick()
    ft.advance(0.01)
    untimed = Record("/env/wind", None, {"speed_m_s": 3.0})
    sink.handle(untimed)
    sink.handle(Record("/not/in/catalogue", 5, {"a": 1}))
    sink.stop()

    path = sink.segments[0]
    assert path == tmp_path / "data/car1/sess1/seg-000001.mcap"
    summary, messages = read_indexed(path)
    stats = summary.statistics
    assert stats.message_count == len(written) + 2
    by_topic = {c.topic: c for c in summary.channels.values()}
    counts = {summary.channels[cid].topic: n for cid, n in stats.channel_message_counts.items()}
    assert counts == {"/imu/accel": 50, "/gps/fix": 10, "/motor/MotorDriveCommand": 5,
                      "/env/wind": 1, "/not/in/catalogue": 1}
    for topic, channel in by_topic.items():
        assert channel.message_encoding == "json"
        if topic == "/not/in/catalogue":
            assert channel.schema_id == 0
            continue
        schema = summary.schemas[channel.schema_id]
        assert schema.encoding == "jsonschema"
        assert schema.name == topics.lookup(topic).schema_name
        assert schema.data == topics.lookup(topic).schema_bytes()
    assert summary.schemas[by_topic["/gps/fix"].schema_id].name == "foxglove.LocationFix"

    per_topic: dict[str, list[Any]] = {}
    for _schema, channel, message in messages:
        per_topic.setdefault(channel.topic, []).append(message)
    for topic, msgs in per_topic.items():
        assert [m.sequence for m in msgs] == list(range(1, len(msgs) + 1)), topic
    got = [(c.topic, m) for _s, c, m in messages if c.topic in {r.topic for r in written}]
    for r, (topic, m) in zip(written, got, strict=True):
        assert topic == r.topic
        assert m.log_time == r.recv_ns
        assert m.publish_time == r.t_ns
        assert m.data == dumps_data(r.data)
    wind = per_topic["/env/wind"][0]
    assert wind.log_time == wind.publish_time == clock.now_ns()  # no times: the clock's now
    assert per_topic["/not/in/catalogue"][0].log_time == 5  # t_ns stands in for recv_ns

    status = sink.status()
    assert status["messages"] == len(written) + 2
    assert status["messages_per_topic"]["/imu/accel"] == 50
    assert status["unknown_topic_messages"] == 1
    assert status["unknown_topics"] == ["/not/in/catalogue"]
    assert status["failed_segments"] == 0 and status["last_error"] is None
    assert status["segments_sealed"] == 1
    json.dumps(status)  # JSON-able for /gateway/health


def test_each_compression_reads_back(tmp_path: Path, ft: FakeTime, clock: Clock) -> None:
    for i, compression in enumerate(("zstd", "lz4", "none")):
        sink = McapSink(tmp_path, "car1", f"s{i}", clock=clock, compression=compression,
                        fsync=False)
        sink.start()
        for k in range(20):
            ft.advance(0.1)
            sink.handle(record(clock, "/env/temperature", celsius=20 + k))
            sink.tick()
        sink.stop()
        summary, messages = read_indexed(sink.segments[0])
        assert len(messages) == 20
        stored = {"zstd": "zstd", "lz4": "lz4", "none": ""}[compression]
        assert {ci.compression for ci in summary.chunk_indexes} == {stored}


# -- metadata, attachments, durability points -----------------------------------------------


def test_metadata_in_every_segment_attachments_in_the_first(
    tmp_path: Path, ft: FakeTime, clock: Clock
) -> None:
    sink = make_sink(
        tmp_path, clock, segment_max_s=10.0, fsync=False,
        attachments=[("car.toml", "application/toml", b"[vehicle]\nmass_kg = 200\n")],
        metadata={"config_hash": "sha256:abc"},
    )
    sink.start()
    for _ in range(25):
        ft.advance(1.0)
        sink.handle(record(clock, "/baro", pressure_pa=101325.0, height_m=1.0))
        sink.tick()
    sink.stop()
    paths = sink.segments
    assert [p.name for p in paths] == ["seg-000001.mcap", "seg-000002.mcap", "seg-000003.mcap"]
    for index, path in enumerate(paths, start=1):
        with open(path, "rb") as f:
            reader = make_reader(f)
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
            attachments = list(reader.iter_attachments())
        seg = meta["sungate.segment"]
        assert seg["vehicle_id"] == "car1" and seg["session_id"] == "sess1"
        assert seg["segment"] == str(index)
        assert seg["config_hash"] == "sha256:abc"
        assert seg["software_version"] == layout.software_version()
        assert seg["clock_speedup"] == "1.0"
        assert int(seg["sync_utc_ns"]) - int(seg["sync_monotonic_ns"]) == UTC0
        assert int(seg["sync_host_utc_ns"]) == UTC0 + int(seg["sync_monotonic_ns"])
        catalogue = {k: json.loads(v) for k, v in meta["sungate.topics"].items()}
        assert catalogue["/gps/fix"]["schema"] == "foxglove.LocationFix"
        assert catalogue["/baro"]["units"] == {"pressure_pa": "Pa", "height_m": "m"}
        if index == 1:
            assert [(a.name, a.media_type) for a in attachments] == [
                ("car.toml", "application/toml")
            ]
            assert attachments[0].data == b"[vehicle]\nmass_kg = 200\n"
        else:
            assert attachments == []


def test_a_file_attached_while_running_goes_into_the_next_segment(
    tmp_path: Path, ft: FakeTime, clock: Clock
) -> None:
    sink = make_sink(tmp_path, clock, segment_max_s=10.0, fsync=False)
    sink.start()
    for k in range(25):
        ft.advance(1.0)
        if k == 3:  # a twin model swapped in during the first segment
            sink.attach("twin-model-m2.json", "application/json", b'{"model_id": "m2"}')
        sink.handle(record(clock, "/baro", pressure_pa=101325.0, height_m=1.0))
        sink.tick()
    sink.stop()
    found = []
    for path in sink.segments:
        with open(path, "rb") as f:
            found.append([(a.name, a.data) for a in make_reader(f).iter_attachments()])
    assert found[0] == [] and found[2] == []
    assert found[1] == [("twin-model-m2.json", b'{"model_id": "m2"}')]


def test_first_bytes_are_durable_at_start(
    tmp_path: Path, clock: Clock, fsync_calls: list[tuple[int, int, bool]]
) -> None:
    sink = make_sink(tmp_path, clock)
    sink.start()
    path = sink.segments[0]
    size = path.stat().st_size
    assert size > 0
    assert sink.status()["durable_bytes"] == size
    file_syncs = [c for c in fsync_calls if not c[2]]
    assert file_syncs == [(path.stat().st_ino, size, False)]
    assert any(c[2] and c[0] == path.parent.stat().st_ino for c in fsync_calls)  # its directory
    info = log_reader.segment_info(path)  # readable while still open: torn, no messages yet
    assert not info.sealed and info.message_count == 0
    assert info.metadata["sungate.segment"]["segment"] == "1"
    assert "sungate.topics" in info.metadata
    sink.stop()


def test_a_new_channel_is_durable_with_its_first_message(
    tmp_path: Path, ft: FakeTime, clock: Clock, fsync_calls: list[tuple[int, int, bool]]
) -> None:
    sink = make_sink(tmp_path, clock)
    sink.start()
    path = sink.segments[0]
    ft.advance(0.001)
    sink.handle(record(clock, "/power/bus", voltage_v=100.0, current_a=2.0, power_w=200.0))
    sink.handle(record(clock, "/power/bus", voltage_v=100.0, current_a=2.0, power_w=200.0))
    on_disk = list(log_reader.iter_messages(path, on_tear=lambda tear: None))
    assert [(m.topic, m.sequence) for m in on_disk] == [("/power/bus", 1)]  # 2nd still buffered
    assert fsync_calls[-1][1] == path.stat().st_size
    sink.stop()


def test_tick_flushes_and_fsyncs_on_the_interval(
    tmp_path: Path, ft: FakeTime, clock: Clock, fsync_calls: list[tuple[int, int, bool]]
) -> None:
    sink = make_sink(tmp_path, clock, flush_interval_s=1.0)
    sink.start()
    path = sink.segments[0]
    sink.handle(record(clock, "/env/light", lux=1000.0, irradiance_w_m2=8.0))
    durable = sink.status()["durable_bytes"]
    for _ in range(9):
        ft.advance(0.1)
        sink.handle(record(clock, "/env/light", lux=1000.0, irradiance_w_m2=8.0))
        sink.tick()
    assert sink.status()["durable_bytes"] == durable  # 0.9 s: nothing flushed yet
    n_syncs = len(fsync_calls)
    ft.advance(0.1)
    sink.tick()
    assert len(fsync_calls) == n_syncs + 1
    durable = sink.status()["durable_bytes"]
    assert durable == path.stat().st_size == fsync_calls[-1][1]
    assert len(list(log_reader.iter_messages(path, on_tear=lambda tear: None))) == 10
    ft.advance(5)
    sink.tick()  # nothing new: no needless fsync
    assert len(fsync_calls) == n_syncs + 1
    sink.stop()


# -- rotation ----------------------------------------------------------------------------------


def test_rotation_by_size(tmp_path: Path, ft: FakeTime, clock: Clock) -> None:
    sink = make_sink(tmp_path, clock, segment_max_bytes=6000, fsync=False,
                     flush_interval_s=0.2)
    sink.start()
    n = 600
    for i in range(n):
        ft.advance(0.01)
        sink.handle(record(clock, "/daq/volts", first_index=i * 10, rate_hz=200.0,
                           channels=[0, 1, 2, 3], volts=[[i * 0.001, 1.0, 2.0, 3.0]] * 3))
        sink.tick()
    sink.stop()
    paths = sink.segments
    assert len(paths) >= 3
    assert [p.name for p in paths] == [f"seg-{k:06d}.mcap" for k in range(1, len(paths) + 1)]
    sequences: list[int] = []
    for path in paths:
        summary, messages = read_indexed(path)  # each one a complete, indexed file
        assert summary.statistics.message_count == len(messages) > 0
        assert path.stat().st_size < 6000 + 4000  # rotated within about one flush
        sequences += [m.sequence for _s, _c, m in messages]
        assert log_reader.segment_info(path).sealed
    assert sequences == list(range(1, n + 1))  # per topic over the session: no gap, no dup
    assert sink.status()["segments_sealed"] == len(paths)


def test_rotation_by_time_and_lazy_next_segment(tmp_path: Path, ft: FakeTime,
                                                clock: Clock) -> None:
    sink = make_sink(tmp_path, clock, segment_max_s=60.0, fsync=False)
    sink.start()
    sink.handle(record(clock, "/env/wind", speed_m_s=1.0))
    ft.advance(59.0)
    sink.tick()
    assert len(sink.segments) == 1
    ft.advance(1.0)
    sink.tick()
    assert sink.status()["segment_path"] is None  # sealed; the next opens on a record
    assert log_reader.segment_info(sink.segments[0]).sealed
    ft.advance(100.0)
    sink.tick()
    assert len(sink.segments) == 1  # idle: no empty segments
    sink.handle(record(clock, "/env/wind", speed_m_s=2.0))
    assert [p.name for p in sink.segments] == ["seg-000001.mcap", "seg-000002.mcap"]
    sink.stop()
    assert [m.sequence for m in log_reader.iter_messages(sink.segments[1])] == [2]


def test_never_overwrites_an_existing_segment(tmp_path: Path, clock: Clock) -> None:
    directory = session_dir(tmp_path / "data", "car1", "sess1")
    directory.mkdir(parents=True)
    (directory / "seg-000001.mcap").write_bytes(b"keep me")
    (directory / "seg-000003.mcap").write_bytes(b"and me")
    sink = make_sink(tmp_path, clock, fsync=False)
    sink.start()
    sink.stop()
    assert sink.segments == [directory / "seg-000004.mcap"]
    assert (directory / "seg-000001.mcap").read_bytes() == b"keep me"


# -- failures ---------------------------------------------------------------------------------


def test_fsync_failure_fails_the_segment_and_is_never_retried(
    tmp_path: Path, ft: FakeTime, clock: Clock, monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    calls: list[tuple[int, bool]] = []  # (inode, succeeded) for regular files
    armed = {"fail_next": False}
    real = os.fsync

    def fsync(fd: int) -> None:
        st = os.fstat(fd)
        if stat.S_ISREG(st.st_mode):
            if armed["fail_next"]:
                armed["fail_next"] = False
                calls.append((st.st_ino, False))
                raise OSError(errno.EIO, "Input/output error")
            calls.append((st.st_ino, True))
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    sink = make_sink(tmp_path, clock)
    sink.start()
    first = sink.segments[0]
    for _ in range(5):
        ft.advance(0.1)
        sink.handle(record(clock, "/env/temperature", celsius=21.0))
    durable_before = sink.status()["durable_bytes"]
    armed["fail_next"] = True
    ft.advance(1.0)
    sink.tick()

    status = sink.status()
    assert status["failed_segments"] == 1
    assert status["failed_segment_paths"] == [str(first)]
    assert "EIO" in status["last_error"] and str(first) in status["last_error"]
    assert status["segment_path"] is None
    assert status["durable_bytes"] == durable_before  # nothing past the last good fsync
    assert any("failed during flush/fsync" in r.getMessage() for r in caplog.records)

    ft.advance(0.1)
    sink.handle(record(clock, "/env/temperature", celsius=22.0))  # opens a new segment
    assert [p.name for p in sink.segments] == ["seg-000001.mcap", "seg-000002.mcap"]
    for _ in range(3):
        ft.advance(1.0)
        sink.tick()
    sink.stop()
    failed_inode = first.stat().st_ino
    after = calls[calls.index((failed_inode, False)) + 1:]
    assert all(inode != failed_inode for inode, _ in after)  # fsyncgate: never retried
    assert log_reader.segment_info(sink.segments[1]).sealed
    second = list(log_reader.iter_messages(sink.segments[1]))
    assert [(m.topic, m.sequence) for m in second] == [("/env/temperature", 6)]  # gap shows
    info = log_reader.segment_info(first)  # the failed one still reads as a torn prefix
    assert not info.sealed and info.message_counts["/env/temperature"] >= 1


class FlakyFile:
    """A file whose writes fail with ENOSPC once ``fail`` is set (a full disk)."""

    def __init__(self, f: Any) -> None:
        self._f = f
        self.fail = False

    def write(self, data: bytes) -> int:
        if self.fail:
            raise OSError(errno.ENOSPC, "No space left on device")
        return self._f.write(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._f, name)


def test_write_failure_enospc_moves_to_a_new_segment(
    tmp_path: Path, ft: FakeTime, clock: Clock, monkeypatch: pytest.MonkeyPatch
) -> None:
    opened: list[FlakyFile] = []

    def flaky_open(path: Path, mode: str) -> FlakyFile:
        f = FlakyFile(builtins.open(path, mode))  # noqa: SIM115 - the sink closes it
        opened.append(f)
        return f

    monkeypatch.setattr(mcap_log, "open", flaky_open, raising=False)
    sink = make_sink(tmp_path, clock, fsync=False)
    sink.start()
    sink.handle(record(clock, "/env/wind", speed_m_s=1.0))
    opened[0].fail = True
    sink.handle(record(clock, "/env/wind", speed_m_s=2.0))  # into the chunk, in memory
    ft.advance(1.0)
    sink.tick()  # the flush hits ENOSPC
    status = sink.status()
    assert status["failed_segments"] == 1 and "ENOSPC" in status["last_error"]
    sink.handle(record(clock, "/env/wind", speed_m_s=3.0))
    assert len(opened) == 2 and not opened[1].fail
    sink.stop()
    messages = list(log_reader.iter_messages(sink.segments[1]))
    assert [m.data["speed_m_s"] for m in messages] == [3.0]


def test_repeated_failures_back_off_and_count_drops(
    tmp_path: Path, ft: FakeTime, clock: Clock, monkeypatch: pytest.MonkeyPatch
) -> None:
    def fsync(fd: int) -> None:
        if stat.S_ISREG(os.fstat(fd).st_mode):
            raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(os, "fsync", fsync)
    sink = make_sink(tmp_path, clock, flush_interval_s=1.0)
    sink.start()  # the first segment fails at its first fsync
    for _ in range(100):
        ft.advance(0.01)
        sink.handle(record(clock, "/env/wind", speed_m_s=1.0))
    # the start's segment fails, the first record retries at once and fails too; then
    # the sink waits (1 s, 2 s, 4 s ... up to 60 s) instead of spinning on a bad disk
    assert sink.status()["failed_segments"] == len(sink.segments) == 2
    assert sink.status()["dropped_records"] == 100
    ft.advance(0.5)
    sink.handle(record(clock, "/env/wind", speed_m_s=1.0))
    assert len(sink.segments) == 3
    ft.advance(1.9)
    sink.handle(record(clock, "/env/wind", speed_m_s=1.0))
    assert len(sink.segments) == 3
    ft.advance(0.1)
    sink.handle(record(clock, "/env/wind", speed_m_s=1.0))
    assert len(sink.segments) == 4
    status = sink.status()
    assert status["failed_segments"] == 4 and status["dropped_records"] == 103
    assert status["segments_sealed"] == 0
    sink.stop()


def test_bad_records_are_rejected_without_poisoning_the_segment(
    tmp_path: Path, ft: FakeTime, clock: Clock
) -> None:
    sink = make_sink(tmp_path, clock, fsync=False)
    sink.start()
    sink.handle(Record("/env/wind", -5, {"speed_m_s": 1.0}))  # before the epoch: not a u64
    sink.handle(Record("/env/wind", 2**64, {"speed_m_s": 1.0}))
    sink.handle(Record("/env/wind", 10, {"speed_m_s": object()}))  # not JSON-able
    sink.handle(Record("", 10, {}))
    sink.handle(Record("/env/wind", 10, {"speed_m_s": float("nan")}))  # becomes null
    sink.stop()
    assert sink.status()["rejected_records"] == 4
    messages = list(log_reader.iter_messages(sink.segments[0]))
    assert [m.data for m in messages] == [{"speed_m_s": None}]
    assert log_reader.segment_info(sink.segments[0]).sealed


def test_sequence_wraps_to_one(tmp_path: Path, clock: Clock) -> None:
    sink = make_sink(tmp_path, clock, fsync=False)
    sink.start()
    sink._sequences["/env/wind"] = mcap_log.SEQUENCE_LIMIT - 2  # as after ~49 days at 1 kHz
    for _ in range(3):
        sink.handle(record(clock, "/env/wind", speed_m_s=1.0))
    sink.stop()
    got = [m.sequence for m in log_reader.iter_messages(sink.segments[0])]
    assert got == [2**32 - 1, 1, 2]


def test_stop_is_idempotent_and_final(tmp_path: Path, clock: Clock) -> None:
    sink = make_sink(tmp_path, clock, fsync=False)
    sink.stop()  # never started: nothing to do
    assert sink.segments == []
    sink = make_sink(tmp_path, clock, fsync=False)
    sink.start()
    sink.stop()
    sink.stop()
    sink.tick()
    with pytest.raises(RuntimeError, match="stopped"):
        sink.handle(record(clock, "/env/wind", speed_m_s=1.0))
    assert log_reader.segment_info(sink.segments[0]).sealed


def test_runs_as_a_bus_sink(tmp_path: Path) -> None:
    clock = Clock()
    sink = McapSink(tmp_path, "car1", new_session_id(clock.now_ns()), clock=clock,
                    flush_interval_s=0.05)
    bus = Bus(tick_s=0.01)
    bus.add_sink(sink)
    bus.start()
    for i in range(200):
        bus.publish(Record("/imu/gyro", clock.now_ns(),
                           {"x_rad_s": i, "y_rad_s": 0.0, "z_rad_s": 0.0}))
    bus.stop()
    assert bus.stats()["mcap"]["delivered"] == 200
    messages = list(log_reader.iter_messages(sink.segments[0]))
    assert [m.data["x_rad_s"] for m in messages] == list(range(200))


# -- a real crash ----------------------------------------------------------------------------

_CHILD = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from gateway.core.clock import Clock
    from gateway.mcaplog.sink import McapSink
    from gateway.core.record import Record

    mono = [0]
    clock = Clock(monotonic_ns=lambda: mono[0], time_ns=lambda: 1_796_000_000 * 10**9)
    sink = McapSink(Path(sys.argv[1]), "car1", "s1", clock=clock)
    sink.start()

    def write(i):
        mono[0] += 1_000_000
        sink.handle(Record("/imu/accel", clock.now_ns(),
                           {"x_m_s2": i, "y_m_s2": 0.0, "z_m_s2": 9.81}))

    for i in range(300):
        write(i)
    mono[0] += 2 * 10**9
    sink.tick()                      # flush + fsync: 300 messages durable
    for i in range(300, 400):
        write(i)                     # these sit in the open chunk, in memory
    print(sink.status()["durable_bytes"], flush=True)
    time.sleep(60)
    """
)


def test_sigkill_loses_only_the_open_chunk(tmp_path: Path) -> None:
    child = subprocess.Popen([sys.executable, "-c", _CHILD, str(tmp_path)],
                             stdout=subprocess.PIPE, text=True)
    try:
        durable = int(child.stdout.readline())  # type: ignore[union-attr]
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(10)
        child.stdout.close()  # type: ignore[union-attr]
    path = tmp_path / "car1/s1/seg-000001.mcap"
    assert path.stat().st_size == durable
    tears: list[log_reader.Tear] = []
    messages = list(log_reader.iter_messages(path, on_tear=tears.append))
    assert [m.data["x_m_s2"] for m in messages] == list(range(300))
    assert [m.sequence for m in messages] == list(range(1, 301))
    assert len(tears) == 1 and tears[0].offset == durable and "no footer" in tears[0].reason
    started = time.monotonic()
    info = log_reader.segment_info(path)
    assert not info.sealed and info.message_count == 300 and time.monotonic() - started < 1


def test_handle_many_writes_what_handle_writes(tmp_path: Path, ft: FakeTime) -> None:
    """One batch with new channels, bad records, NaN and an unknown topic mid-way gives
    the same messages, sequences and counters as the records one by one."""

    def batch(clock: Clock) -> list[Record]:
        now = clock.now_ns()
        return [
            Record("/env/wind", now, {"speed_m_s": 1.0}, now + 1),
            Record("/env/wind", now + 2, {"speed_m_s": 2.0}),
            Record("/env/temperature", now + 3, {"temp_c": 20.0}, now + 4),  # new channel
            Record("/env/wind", -5, {"speed_m_s": 3.0}),  # rejected
            Record("/env/wind", now + 5, {"speed_m_s": object()}),  # rejected
            Record("/env/wind", now + 6, {"speed_m_s": float("nan")}),  # null
            Record("/bench/unknown", now + 7, {"x": 1}),  # schemaless
            Record("/env/wind", None, {"speed_m_s": 4.0}, now + 8),
            Record("/env/wind", True, {"speed_m_s": 5.0}),  # bool: the general path decides
            *(Record("/env/wind", now + 10 + i, {"speed_m_s": float(i)}) for i in range(50)),
        ]

    results = []
    for name, many in (("one", False), ("many", True)):
        clock = Clock(monotonic_ns=ft.monotonic_ns, time_ns=ft.time_ns)
        sink = McapSink(tmp_path / name, "car1", "sess1", clock=clock, fsync=False)
        sink.start()
        records = batch(clock)
        if many:
            sink.handle_many(records)
        else:
            for r in records:
                sink.handle(r)
        sink.stop()
        _summary, messages = read_indexed(sink.segments[0])
        got = [(c.topic, m.sequence, m.log_time, m.publish_time, m.data)
               for _s, c, m in messages]
        status = sink.status()
        for key in ("session_dir", "segment_path"):
            status.pop(key)
        results.append((got, status))
    assert results[0] == results[1]
    got, status = results[1]
    assert status["messages"] == 57 and status["rejected_records"] == 2
    assert status["unknown_topic_messages"] == 1
    assert [s for t, s, *_ in got if t == "/env/wind"] == list(range(1, 56))


def test_handle_many_after_a_write_failure_opens_a_new_segment(
    tmp_path: Path, ft: FakeTime, clock: Clock, monkeypatch: pytest.MonkeyPatch
) -> None:
    sink = make_sink(tmp_path, clock, fsync=False)
    sink.start()
    sink.handle(record(clock, "/env/wind", speed_m_s=0.0))
    seg = sink._segment
    assert seg is not None
    monkeypatch.setattr(seg.writer, "chunk_size", 0)  # the next message closes a chunk

    def broken_write(data: bytes) -> int:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(seg.file, "write", broken_write)
    sink.handle_many([record(clock, "/env/wind", speed_m_s=float(i)) for i in range(5)])
    sink.stop()
    status = sink.status()
    assert status["failed_segments"] == 1 and len(sink.segments) == 2
    assert "ENOSPC" in status["last_error"]
    second = [m.data["speed_m_s"] for m in log_reader.iter_messages(sink.segments[1])]
    assert second == [1.0, 2.0, 3.0, 4.0]  # the record whose write failed is not retried


def test_the_bus_may_hold_records_until_the_next_flush(tmp_path: Path, ft: FakeTime,
                                                       clock: Clock) -> None:
    """batch_linger_s: the time left to the next flush (records reach the disk only then),
    capped; 0 without an open segment, so the crash window stays one flush interval."""
    sink = make_sink(tmp_path, clock, fsync=False, flush_interval_s=1.0, max_linger_s=0.5)
    assert sink.batch_linger_s == 0.0  # not started
    sink.start()
    assert sink.batch_linger_s == 0.5
    ft.advance(0.7)
    assert sink.batch_linger_s == pytest.approx(0.3)
    ft.advance(0.4)
    assert sink.batch_linger_s == 0.0  # flush overdue: deliver now
    sink.tick()  # flushes
    assert sink.batch_linger_s == 0.5
    sink.stop()
    assert sink.batch_linger_s == 0.0
    fast = McapSink(tmp_path / "x", "car1", "s", clock=ft.clock(speedup=4.0),
                    flush_interval_s=1.0)
    fast.start()
    assert fast.batch_linger_s == pytest.approx(0.25)  # 1 s of clock time = 0.25 s of host
    fast.stop()
