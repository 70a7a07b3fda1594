"""Confirmations per destination: retention waits for every required one, never for others."""

from __future__ import annotations

from pathlib import Path

from gateway.mcaplog.retention import (
    Retention,
    confirmation_markers,
    confirmation_path,
    confirmations,
    is_confirmed,
    list_segments,
    mark_confirmed,
)

SHA = "ab" * 32


def _seg(tmp: Path, session: str, n: int, size: int) -> Path:
    p = tmp / "car1" / session / f"seg-{n:06d}.mcap"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(b"x" * size)
    return p


def test_each_destination_has_its_own_marker_and_cloud_keeps_the_old_one(tmp_path):
    seg = _seg(tmp_path, "s1", 1, 10)
    assert confirmation_path(seg) == seg.with_name("seg-000001.mcap.confirmed")
    assert confirmation_path(seg, "cloud") == confirmation_path(seg)
    assert confirmation_path(seg, "chase") == seg.with_name("seg-000001.mcap.confirmed.chase")
    mark_confirmed(seg, SHA, "chase")
    assert is_confirmed(seg, "chase") and not is_confirmed(seg)
    assert confirmations(seg) == {"chase"}
    mark_confirmed(seg, SHA)
    assert confirmations(seg) == {"chase", "cloud"}
    assert confirmation_path(seg).read_text() == SHA + "\n"  # the single-destination form


def test_an_old_single_destination_marker_counts_for_cloud(tmp_path):
    seg = _seg(tmp_path, "s1", 1, 10)
    seg.with_name(seg.name + ".confirmed").write_text(SHA + "\n")  # a car's existing log
    [sf] = list_segments(tmp_path / "car1")
    assert sf.confirmed and sf.confirmed_by == {"cloud"}
    [sf] = list_segments(tmp_path / "car1", ("cloud", "chase"))
    assert not sf.confirmed


def test_leftover_temporary_markers_confirm_nothing(tmp_path):
    seg = _seg(tmp_path, "s1", 1, 10)
    for name in ("seg-000001.mcap.confirmed.tmp", "seg-000001.mcap.confirmed.chase.tmp",
                 "seg-000001.mcap.confirmedX", "seg-000002.mcap.confirmed.chase"):
        seg.with_name(name).write_text(SHA)
    assert confirmations(seg) == frozenset()
    [sf] = list_segments(tmp_path / "car1", ("cloud", "chase"))
    assert not sf.confirmed and sf.confirmed_by == frozenset()


def test_no_required_destination_confirms_nothing(tmp_path):
    seg = _seg(tmp_path, "s1", 1, 10)
    mark_confirmed(seg, SHA)
    assert not list_segments(tmp_path / "car1", ())[0].confirmed


def test_retention_keeps_a_segment_one_required_destination_has_not_confirmed(tmp_path):
    a = _seg(tmp_path, "s1", 1, 1000)
    b = _seg(tmp_path, "s1", 2, 1000)
    c = _seg(tmp_path, "s1", 3, 1000)
    for seg in (a, b, c):
        mark_confirmed(seg, SHA, "cloud")
    mark_confirmed(b, SHA, "chase")  # chase has only b
    r = Retention(tmp_path / "car1", budget_bytes=0, floor_free_bytes=0,
                  free=lambda _p: 10**9, required=("cloud", "chase"))
    deleted, refuse, note = r.enforce()
    assert deleted == [b] and not refuse
    assert a.exists() and c.exists() and not b.exists()
    assert confirmation_markers(b) == []  # every destination's marker went with it
    assert "over budget" in note and "chase" in note
    # the floor does not override it either: unconfirmed by chase is never deleted
    r.floor_free_bytes, r.free = 10**6, lambda _p: 0
    deleted, refuse, _ = r.enforce()
    assert deleted == [] and refuse and a.exists() and c.exists()


def test_a_destination_that_is_not_required_never_holds_retention_back(tmp_path):
    a = _seg(tmp_path, "s1", 1, 1000)
    b = _seg(tmp_path, "s1", 2, 1000)
    mark_confirmed(a, SHA, "cloud")
    mark_confirmed(b, SHA, "cloud")  # chase (not required) has neither
    r = Retention(tmp_path / "car1", budget_bytes=1000, floor_free_bytes=0,
                  free=lambda _p: 10**9, required=("cloud",))
    deleted, refuse, note = r.enforce()
    assert deleted == [a] and not refuse and note == "" and b.exists()


def test_retention_with_a_renamed_required_destination_deletes_nothing_old(tmp_path):
    """Markers of a destination no longer configured do not stand in for a required one."""
    a = _seg(tmp_path, "s1", 1, 1000)
    mark_confirmed(a, SHA, "pit")
    r = Retention(tmp_path / "car1", budget_bytes=0, floor_free_bytes=0,
                  free=lambda _p: 10**9, required=("cloud",))
    assert r.enforce()[0] == [] and a.exists()
