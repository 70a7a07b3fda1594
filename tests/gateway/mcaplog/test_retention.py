"""Disk budget: only confirmed segments are deleted; below the floor new data is refused."""

from __future__ import annotations

from pathlib import Path

from gateway.core.record import Record
from gateway.mcaplog.retention import (
    Retention,
    SegmentFile,
    is_confirmed,
    list_segments,
    mark_confirmed,
    plan_deletions,
)
from gateway.mcaplog.sink import McapSink
from tests.fake_time import FakeTime


def _seg(tmp: Path, session: str, n: int, size: int) -> Path:
    p = tmp / "car1" / session / f"seg-{n:06d}.mcap"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(b"x" * size)
    return p


def test_plan_deletes_confirmed_oldest_first_only():
    segs = [SegmentFile(Path(f"s{i}"), 100, confirmed=i in (1, 2, 4)) for i in range(6)]
    assert plan_deletions(segs, 450) == [Path("s1"), Path("s2")]
    assert plan_deletions(segs, 600) == []
    assert plan_deletions(segs, 0) == [Path("s1"), Path("s2"), Path("s4")]  # never unconfirmed
    assert plan_deletions(segs, 0, keep=frozenset({Path("s1")})) == [Path("s2"), Path("s4")]


def test_enforce_over_budget_and_under_floor(tmp_path):
    a = _seg(tmp_path, "s1", 1, 1000)
    b = _seg(tmp_path, "s1", 2, 1000)
    c = _seg(tmp_path, "s2", 1, 1000)
    mark_confirmed(a, "00" * 32)
    assert is_confirmed(a) and not is_confirmed(b)
    assert [s.path for s in list_segments(tmp_path / "car1")] == [a, b, c]
    free = {"bytes": 10_000}
    r = Retention(tmp_path / "car1", budget_bytes=2500, floor_free_bytes=500,
                  free=lambda _p: free["bytes"])
    deleted, refuse, note = r.enforce()
    assert deleted == [a] and not refuse and note == "" and not a.exists()
    assert not (a.with_name(a.name + ".confirmed")).exists()
    r.budget_bytes = 1000
    deleted, refuse, note = r.enforce()
    assert deleted == [] and not refuse and "over budget" in note and b.exists() and c.exists()
    free["bytes"] = 100
    deleted, refuse, note = r.enforce()
    assert refuse and "refusing new data" in note and b.exists() and c.exists()


def test_sink_refuses_below_floor_and_resumes(tmp_path):
    ft = FakeTime()
    clock = ft.clock()
    free = {"bytes": 10**9}
    retention = Retention(tmp_path / "car1", budget_bytes=10**9, floor_free_bytes=10**6,
                          free=lambda _p: free["bytes"])
    sink = McapSink(tmp_path, "car1", "s1", clock=clock, retention=retention,
                    retention_check_s=1.0)
    sink.start()

    def write(n: int) -> None:
        for i in range(n):
            ft.advance(0.01)
            t = clock.now_ns()
            sink.handle(Record("/env/wind", t, {"speed_m_s": float(i)}, t))

    write(150)
    free["bytes"] = 10  # the disk fills up (someone else's files)
    write(300)
    status = sink.status()
    assert status["refusing"] and status["refused_records"] > 0
    assert "refusing new data" in status["retention"]
    free["bytes"] = 10**9
    write(200)
    status = sink.status()
    assert not status["refusing"]
    sink.stop()
    from gateway.mcaplog.reader import iter_messages

    got = sum(1 for p in sink.segments for _ in iter_messages(p))
    assert got == 650 - status["refused_records"] and got > 300


def test_sink_deletes_confirmed_segments_beyond_budget(tmp_path):
    ft = FakeTime()
    clock = ft.clock()
    old = _seg(tmp_path, "s0", 1, 50_000)
    keep = _seg(tmp_path, "s0", 2, 50_000)
    mark_confirmed(old, "ab" * 32)
    retention = Retention(tmp_path / "car1", budget_bytes=60_000, floor_free_bytes=0)
    sink = McapSink(tmp_path, "car1", "s1", clock=clock, retention=retention,
                    retention_check_s=1.0)
    sink.start()
    for i in range(300):
        ft.advance(0.01)
        t = clock.now_ns()
        sink.handle(Record("/env/wind", t, {"speed_m_s": float(i)}, t))
    sink.stop()
    assert not old.exists() and keep.exists()  # unconfirmed data is never deleted
    assert sink.status()["retention_deleted"] == 1
    assert "over budget" in sink.status()["retention"]
