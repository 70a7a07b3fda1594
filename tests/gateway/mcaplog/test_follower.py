"""SegmentFollower: a growing segment read in steps, restarts, bytes past the limit, fuzz."""

from __future__ import annotations

import json
import random
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import IO, Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import Writer

from gateway.core.errors import LogError
from gateway.core.record import Record
from gateway.mcaplog import reader as log_reader
from gateway.mcaplog.reader import LogMessage, SegmentFollower, iter_messages
from gateway.mcaplog.sink import McapSink
from tests.fake_time import FakeTime

TOPICS = ("/imu/accel", "/gps/fix", "/power/bus")
FAST = settings(max_examples=60, deadline=None,
                suppress_health_check=[HealthCheck.too_slow])

Key = tuple[str, int, int, str]


def _sink(directory: Path, n: int, *, compression: str = "zstd", finish: bool = True,
          ft: FakeTime | None = None) -> McapSink:
    """A session of ``n`` records over three topics, flushed every 50 ms (small chunks)."""
    ft = ft or FakeTime()
    clock = ft.clock()
    sink = McapSink(directory, "car1", "s1", clock=clock, fsync=False, flush_interval_s=0.05,
                    compression=compression,
                    attachments=[("car.toml", "application/toml", b"a = 1\n")])
    sink.start()
    for i in range(n):
        ft.advance(0.01)
        t = clock.now_ns()
        sink.handle(Record(TOPICS[i % 3], t - 100, {"i": i, "v": [0.25] * (i % 5)}, recv_ns=t))
        sink.tick()
    if finish:
        sink.stop()
    return sink


def key(m: LogMessage) -> Key:
    return (m.topic, m.log_time_ns, m.sequence, json.dumps(m.data, sort_keys=True))


def keys(path: Path) -> list[Key]:
    """The oracle: what the linear reader reads of the whole file."""
    return [key(m) for m in iter_messages(path, on_tear=lambda _t: None)]


def follow(follower: SegmentFollower, limits: Iterable[int]) -> list[Key]:
    return [key(m) for limit in limits for m in follower.read(limit)]


def is_subsequence(part: Sequence[Key], whole: Sequence[Key]) -> bool:
    it = iter(whole)
    return all(any(k == w for w in it) for k in part)


def chunk_starts(path: Path) -> list[int]:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return sorted(ci.chunk_start_offset for ci in summary.chunk_indexes)


def limits_from(cuts: Iterable[int], size: int) -> list[int]:
    """Increasing limits from arbitrary draws, ending at the whole file."""
    return [*sorted({c % (size + 1) for c in cuts}), size]


@pytest.fixture(scope="module")
def segments(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    """Sealed segments (one per compression) and an unsealed one, as bytes."""
    out = {}
    for compression in ("zstd", "lz4", "none"):
        sink = _sink(tmp_path_factory.mktemp(compression), 150, compression=compression)
        assert len(sink.segments) == 1
        out[compression] = sink.segments[0].read_bytes()
    ft = FakeTime()
    sink = _sink(tmp_path_factory.mktemp("unsealed"), 90, finish=False, ft=ft)
    ft.advance(1.0)
    sink.tick()  # everything flushed, no footer
    out["unsealed"] = sink.segments[0].read_bytes()
    sink.stop()
    return out


@pytest.fixture(scope="module")
def sealed(segments: dict[str, bytes], tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("sealed") / "seg.mcap"
    path.write_bytes(segments["zstd"])
    return path


def _file(directory: str, data: bytes, name: str = "seg.mcap") -> Path:
    path = Path(directory) / name
    path.write_bytes(data)
    return path


# -- a growing file ----------------------------------------------------------------------------


@FAST
@given(kind=st.sampled_from(["zstd", "lz4", "none", "unsealed"]),
       cuts=st.lists(st.integers(min_value=0, max_value=2**20), max_size=40),
       over=st.booleans())
def test_growing_file_read_in_steps_gives_every_message_once(
        segments: dict[str, bytes], kind: str, cuts: list[int], over: bool) -> None:
    data = segments[kind]
    with tempfile.TemporaryDirectory() as d:
        path = _file(d, b"")
        follower = SegmentFollower(path)
        got: list[Key] = []
        with open(path, "ab") as grow:
            for limit in limits_from(cuts, len(data)):
                grow.write(data[grow.tell():limit])
                grow.flush()
                # a limit past the file's end reads what is there
                got += [key(m) for m in follower.read(limit + 4096 if over else limit)]
                assert follower.error is None and follower.offset <= limit
        assert got == keys(path)
        assert follower.done == (kind != "unsealed")
        assert follower.offset == len(data)
        assert follower.skipped == [] and follower.bad_messages == 0
        assert follower.read(len(data) + 10) == []


def test_every_prefix_length_of_a_small_segment(tmp_path: Path) -> None:
    path = _sink(tmp_path, 20).segments[0]
    size = path.stat().st_size
    follower = SegmentFollower(path)
    got = follow(follower, range(size + 1))
    assert got == keys(path) and len(got) == 20
    assert follower.done and follower.offset == size and follower.error is None


def test_the_offset_stops_at_record_ends(sealed: Path) -> None:
    starts = chunk_starts(sealed)
    follower = SegmentFollower(sealed)
    assert follower.read(5) == [] and follower.offset == 0  # inside the magic: wait
    follower.read(starts[3] + 1)
    assert follower.offset == starts[3]  # the chunk cut by the limit waits
    follower.read(starts[3])
    assert follower.offset == starts[3]


def test_a_live_sink_followed_at_its_durable_length(tmp_path: Path) -> None:
    """The receiver's case: a read each time the durable length grows, then the seal."""
    ft = FakeTime()
    clock = ft.clock()
    sink = McapSink(tmp_path, "car1", "s1", clock=clock, fsync=False, flush_interval_s=0.3)
    sink.start()
    follower: SegmentFollower | None = None
    got: list[Key] = []
    for i in range(200):
        ft.advance(0.01)
        t = clock.now_ns()
        sink.handle(Record(TOPICS[i % 3], t, {"i": i}, recv_ns=t))
        sink.tick()
        (state,) = sink.segment_states()
        follower = follower or SegmentFollower(state.path)
        got += [key(m) for m in follower.read(state.durable_bytes)]
    sink.stop()
    (state,) = sink.segment_states()
    assert state.sealed and follower is not None and not follower.done
    got += [key(m) for m in follower.read(state.durable_bytes)]
    assert follower.done and got == keys(state.path) and len(got) == 200


# -- restarts ------------------------------------------------------------------------------------


@FAST
@given(kind=st.sampled_from(["zstd", "lz4", "unsealed"]),
       steps=st.lists(st.tuples(st.integers(min_value=0, max_value=2**20), st.booleans()),
                      max_size=30))
def test_a_restarted_follower_continues_without_gaps_or_duplicates(
        segments: dict[str, bytes], kind: str, steps: list[tuple[int, bool]]) -> None:
    data = segments[kind]
    with tempfile.TemporaryDirectory() as d:
        path = _file(d, data)
        follower = SegmentFollower(path)
        got: list[Key] = []
        restarts = {c % (len(data) + 1) for c, restart in steps if restart}
        for limit in limits_from((c for c, _ in steps), len(data)):
            if limit in restarts:  # a process restart: only the stored offset survives
                follower = SegmentFollower(path, follower.offset)
            got += [key(m) for m in follower.read(limit)]
            assert follower.error is None
        assert got == keys(path)
        assert follower.done == (kind != "unsealed") and follower.offset == len(data)


def test_restart_at_every_record_end(sealed: Path) -> None:
    size = sealed.stat().st_size
    whole = keys(sealed)
    first = SegmentFollower(sealed)
    offsets = []
    for limit in range(0, size + 1, 97):
        first.read(limit)
        offsets.append(first.offset)
    for offset in sorted(set(offsets))[::3]:
        before = follow(SegmentFollower(sealed), [offset])
        after = SegmentFollower(sealed, offset)
        rest = follow(after, [offset - 1, size])  # a limit short of the offset waits
        assert before + rest == whole, offset
        assert after.done and after.error is None


def test_restart_after_the_footer_is_done_at_once(sealed: Path) -> None:
    size = sealed.stat().st_size
    old = SegmentFollower(sealed)
    old.read(size)
    assert old.done and old.offset == size
    again = SegmentFollower(sealed, old.offset)
    assert again.read(size) == [] and again.done and again.error is None


@pytest.mark.parametrize("offset", [3, 9, 1000])
def test_a_stored_offset_inside_a_record_is_an_error(sealed: Path, offset: int) -> None:
    follower = SegmentFollower(sealed, offset)
    assert follower.read(sealed.stat().st_size) == []
    assert follower.error and "not the end of a record" in follower.error
    assert follower.read(sealed.stat().st_size) == []


def test_restart_rebuilds_definitions_from_the_start(sealed: Path) -> None:
    """The channels are defined in the first chunks only: a follower restarted past them
    still decodes every later message (no orphans)."""
    starts = chunk_starts(sealed)
    follower = SegmentFollower(sealed, starts[10])
    got = follow(follower, [sealed.stat().st_size])
    assert got == keys(sealed)[-len(got):] and len(got) > 50
    assert follower.bad_messages == 0 and {k[0] for k in got} == set(TOPICS)


# -- bytes past the limit ------------------------------------------------------------------------


class _SpyFile:
    """A file that records the furthest byte any read asked for, and the bytes read."""

    furthest = 0
    total = 0

    def __init__(self, f: IO[Any]) -> None:
        self._f = f

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        _SpyFile.furthest = max(_SpyFile.furthest, self._f.tell() if n < 0 else
                                self._f.tell() - len(data) + n)
        _SpyFile.total += len(data)
        return data

    def seek(self, pos: int, whence: int = 0) -> int:
        return self._f.seek(pos, whence)

    def tell(self) -> int:
        return self._f.tell()

    def fileno(self) -> int:
        return self._f.fileno()

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> _SpyFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self._f.close()


@pytest.fixture
def spy(monkeypatch: pytest.MonkeyPatch) -> type[_SpyFile]:
    """Every file the reader opens is watched."""
    real = open

    def spy_open(path: Any, mode: str = "r", *args: Any, **kw: Any) -> _SpyFile:
        return _SpyFile(real(path, mode, *args, **kw))

    monkeypatch.setattr(log_reader, "open", spy_open, raising=False)
    _SpyFile.furthest = _SpyFile.total = 0
    return _SpyFile


def test_no_read_asks_past_the_limit_and_none_rereads_the_file(sealed: Path,
                                                              spy: type[_SpyFile]) -> None:
    size = sealed.stat().st_size
    whole = keys(sealed)
    follower = SegmentFollower(sealed)
    limits = limits_from(random.Random(7).sample(range(size), 300), size)
    got: list[Key] = []
    spy.total = 0
    for limit in limits:
        spy.furthest = 0
        got += [key(m) for m in follower.read(limit)]
        assert spy.furthest <= limit, limit
    assert got == whole
    # each byte once, plus a record head per call: never a re-read from the start
    assert spy.total <= size + 32 * len(limits)


@pytest.mark.parametrize("garbage", [b"\xff" * 300, b"\x00" * 300, bytes(range(256)),
                                     b"\x89MCAP0\r\n" * 20])
def test_garbage_past_the_limit_is_never_looked_at(segments: dict[str, bytes], tmp_path: Path,
                                                   garbage: bytes) -> None:
    """An in-flight write: the limit lands on a record end or mid-record, what follows is
    junk; then the real bytes arrive."""
    data = segments["zstd"]
    path = tmp_path / "seg.mcap"
    path.write_bytes(data)
    starts = chunk_starts(path)
    whole = keys(path)
    for cut in (4, 8, 20, starts[0], starts[4] + 1, starts[4] + 70, starts[-1] - 3,
                len(data) - 30, len(data) - 5):
        path.write_bytes(data[:cut])
        expected = keys(path)
        path.write_bytes(data[:cut] + garbage)
        follower = SegmentFollower(path)
        first = follow(follower, [cut])
        assert first == expected, cut
        assert follower.error is None and follower.skipped == [] and not follower.done
        assert follower.offset <= cut
        path.write_bytes(data)  # the write completes
        assert first + follow(follower, [len(data)]) == whole, cut
        assert follower.done


def test_a_missing_file_is_waited_for(tmp_path: Path, segments: dict[str, bytes]) -> None:
    path = tmp_path / "later.mcap"
    follower = SegmentFollower(path)
    assert follower.read(1000) == [] and follower.error is None and follower.offset == 0
    path.write_bytes(segments["zstd"])
    assert follow(follower, [len(segments["zstd"])]) == keys(path) and follower.done


def test_a_directory_is_a_log_error(tmp_path: Path) -> None:
    with pytest.raises(LogError, match="is a directory"):
        SegmentFollower(tmp_path).read(100)


@pytest.mark.parametrize("content", [b"hello, not an MCAP file", b"\x89MCAQ", b"PK\x03\x04"])
def test_bad_magic_is_an_error_for_good(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    follower = SegmentFollower(path)
    assert follower.read(100) == [] and follower.error and "magic" in follower.error
    assert follower.read(100) == [] and follower.offset == 0


def test_garbled_framing_is_an_error_not_a_wait(sealed: Path, tmp_path: Path) -> None:
    data = sealed.read_bytes()
    starts = chunk_starts(sealed)
    for junk in (b"\x06" + (2**63).to_bytes(8, "little"), b"\x00" * 9):
        path = tmp_path / "junk.mcap"
        path.write_bytes(data[: starts[3]] + junk + data[starts[3]:])
        follower = SegmentFollower(path)
        got = follow(follower, [len(data), len(data) + len(junk)])
        path.write_bytes(data[: starts[3]])
        assert got == keys(path)
        assert follower.error and follower.offset == starts[3]
    path.write_bytes(b"\x89MCAP0\r\n" + data[starts[0]:])  # no Header first
    follower = SegmentFollower(path)
    assert follower.read(len(data)) == [] and "Header" in (follower.error or "")


# -- corrupt chunks, odd messages ----------------------------------------------------------------


def test_a_corrupt_chunk_is_skipped_and_the_later_ones_read(sealed: Path, tmp_path: Path) -> None:
    data = bytearray(sealed.read_bytes())
    starts = chunk_starts(sealed)
    bad_start = starts[5]  # chunks 0-2 define the channels; chunk 5 only holds messages
    data[bad_start + 60] ^= 0xFF  # inside the compressed records
    path = tmp_path / "bad.mcap"
    path.write_bytes(bytes(data))
    follower = SegmentFollower(path)
    got = follow(follower, range(0, len(data) + 500, 500))
    assert [t.offset for t in follower.skipped] == [bad_start]
    assert "bad chunk" in follower.skipped[0].reason
    assert got == keys(path)  # the linear reader skips it too
    whole = keys(sealed)
    lost = [k for k in whole if k not in got]
    assert 0 < len(lost) < 10 and got[-1] == whole[-1]
    assert follower.done and follower.error is None
    # a restart past it rebuilds the definitions without reporting it again
    again = SegmentFollower(path, starts[8])
    assert follow(SegmentFollower(path), [starts[8]]) + follow(again, [len(data)]) == got
    assert again.skipped == [] and again.done and again.bad_messages == 0


def _foreign(path: Path, payloads: list[bytes], *, encoding: str = "json",
             chunking: bool = False) -> None:
    """A segment from mcap's own writer: loose messages (no chunks) by default."""
    with open(path, "wb") as f:
        w = Writer(f, use_chunking=chunking)
        w.start()
        cid = w.register_channel("/x", encoding, 0)
        for i, data in enumerate(payloads):
            w.add_message(cid, log_time=i, data=data, publish_time=i, sequence=i)
        w.finish()


def test_loose_messages_at_every_cut(tmp_path: Path) -> None:
    path = tmp_path / "loose.mcap"
    _foreign(path, [json.dumps({"i": i}).encode() for i in range(12)])
    size = path.stat().st_size
    follower = SegmentFollower(path)
    got = follow(follower, range(size + 1))
    assert [json.loads(k[3])["i"] for k in got] == list(range(12)) and got == keys(path)
    assert follower.done


def test_undecodable_messages_are_counted(tmp_path: Path) -> None:
    path = tmp_path / "odd.mcap"
    _foreign(path, [b'{"a": 1}', b"[1, 2]", b"{nope", b'{"b": 2}'])
    follower = SegmentFollower(path)
    assert [m.data for m in follower.read(path.stat().st_size)] == [{"a": 1}, {"b": 2}]
    assert follower.bad_messages == 2 and follower.done
    proto = tmp_path / "proto.mcap"
    _foreign(proto, [b"\x08\x01"] * 3, encoding="protobuf", chunking=True)
    follower = SegmentFollower(proto)
    assert follower.read(proto.stat().st_size) == [] and follower.bad_messages == 3
    assert follower.error is None and follower.done


# -- fuzz --------------------------------------------------------------------------------------


_MUTATION = st.one_of(
    st.tuples(st.just("flip"), st.lists(st.tuples(st.integers(min_value=0),
                                                  st.integers(min_value=0, max_value=7)),
                                        min_size=1, max_size=4)),
    st.tuples(st.just("truncate"), st.integers(min_value=0)),
    st.tuples(st.just("splice"), st.tuples(st.integers(min_value=0), st.binary(max_size=40))),
    st.tuples(st.just("random"), st.binary(max_size=400)),
    st.tuples(st.just("after magic"), st.binary(max_size=400)),
)


def _mutate(data: bytes, mutation: tuple[str, Any]) -> bytes:
    kind, arg = mutation
    out = bytearray(data)
    if kind == "flip":
        for pos, bit in arg:
            out[pos % len(out)] ^= 1 << bit
    elif kind == "truncate":
        del out[arg % (len(out) + 1):]
    elif kind == "splice":
        pos, junk = arg
        out[pos % len(out):pos % len(out)] = junk
    elif kind == "random":
        return bytes(arg)
    else:
        return data[:8] + bytes(arg)
    return bytes(out)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from(["zstd", "lz4", "none", "unsealed"]), mutation=_MUTATION,
       cuts=st.lists(st.integers(min_value=0, max_value=2**20), max_size=12),
       restart=st.integers(min_value=0, max_value=12))
def test_fuzzed_segments_never_raise_and_yield_a_subsequence(
        segments: dict[str, bytes], kind: str, mutation: tuple[str, Any], cuts: list[int],
        restart: int) -> None:
    original = segments[kind]
    data = _mutate(original, mutation)
    with tempfile.TemporaryDirectory() as d:
        whole = keys(_file(d, original, "original.mcap"))
        path = _file(d, data)
        follower = SegmentFollower(path)
        got: list[Key] = []
        for i, limit in enumerate(limits_from(cuts, len(data))):
            if i == restart:
                follower = SegmentFollower(path, follower.offset)
            got += [key(m) for m in follower.read(limit)]
            assert 0 <= follower.offset <= max(limit, 0)
        assert is_subsequence(got, whole)
        if mutation[0] == "truncate":
            assert got == keys(path)


# -- a real capture ----------------------------------------------------------------------------


def test_a_real_capture_followed_at_random_limits(shared_data: Path) -> None:
    captures = sorted(shared_data.rglob("*.mcap"))
    if not captures:
        pytest.skip(f"no .mcap capture under {shared_data}")
    rng = random.Random(2024)
    path = rng.choice(captures)
    size = path.stat().st_size
    try:
        expected = keys(path)
    except LogError:  # e.g. non-json channels: the follower counts them instead
        expected = follow(SegmentFollower(path), [size])
    follower = SegmentFollower(path)
    limits = limits_from(rng.sample(range(size), min(size, 200)), size)
    assert follow(follower, limits) == expected, path
    assert follower.error is None
