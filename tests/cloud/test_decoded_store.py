"""The decoded store's contract, run on every backend in ``BACKENDS`` (SQLite and
PostgreSQL: the same tests; PostgreSQL's own layout is in test_pg_decoded.py)."""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cloud.alerts import AlertEvent
from cloud.decoded_sqlite import SqliteStore
from cloud.decoded_store import Decoded, DecodedStore, NotFound, Progress, numeric_fields
from tests.pg_server import new_database, shared_postgres

SEG = "s1/seg-000001.mcap"


@pytest.fixture
def pg_url(request: pytest.FixtureRequest) -> str:
    return shared_postgres(request)  # one server for every module that asks


def _sqlite(request: pytest.FixtureRequest, tmp_path: Path) -> DecodedStore:
    return SqliteStore(tmp_path)


def _postgres(request: pytest.FixtureRequest, tmp_path: Path) -> DecodedStore:
    from cloud.decoded_pg import PostgresStore

    url = request.getfixturevalue("pg_url")
    name = "t_" + re.sub(r"[^a-z0-9]", "_", request.node.name.lower())[:50]
    return PostgresStore(new_database(url, name))


BACKENDS: dict[str, Callable[[pytest.FixtureRequest, Path], DecodedStore]] = {
    "sqlite": _sqlite, "postgres": _postgres}


@pytest.fixture(params=sorted(BACKENDS))
def store(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[DecodedStore]:
    s = BACKENDS[request.param](request, tmp_path)
    yield s
    s.close()


def bus(t: int, p: float) -> Decoded:
    return Decoded("/power/bus", t, {"power_w": p, "voltage_v": 100, "ok": True,
                                     "label": "x", "volts": [1, 2]})


def test_numeric_fields_flatten_numbers_only():
    data = {"a": 1, "b": 2.5, "c": True, "d": "s", "e": [1], "f": {"g": 3, "h": {"i": 4,
            "j": {"k": 5}}}, "n": float("nan"), "z": None}
    assert dict(numeric_fields(data)) == {"a": 1.0, "b": 2.5, "c": 1.0, "f.g": 3.0,
                                          "f.h.i": 4.0}


def test_commit_stores_records_progress_and_latest(store):
    recs = [bus(i * 100, float(i)) for i in range(10)]
    store.commit("car1", SEG, Progress(500, 10), recs)
    assert store.progress("car1", SEG) == Progress(500, 10)
    assert store.progress("car1", "s1/seg-000002.mcap") == Progress()
    assert store.all_progress() == {("car1", SEG): Progress(500, 10)}
    assert store.latest("car1")["/power/bus"] == {"t_ns": 900, "data": recs[-1].data}
    assert store.fields("car1") == {"/power/bus": ["ok", "power_w", "voltage_v"]}
    assert store.record_counts() == {"car1": 10}
    assert store.vehicles() == ["car1"]
    s = store.series("car1", "/power/bus", "power_w")
    assert (s.t_ns, s.values, s.bucketed) == ([i * 100 for i in range(10)],
                                              [float(i) for i in range(10)], False)
    store.commit("car1", "s1/seg-000002.mcap", Progress(50, 1), [bus(5000, 1.0)])
    store.commit("car1", "s2/seg-000001.mcap", Progress(50, 1), [bus(9000, 1.0)])
    assert store.sessions("car1") == [
        {"session": "s1", "from_ns": 0, "to_ns": 5000, "segments": 2, "records": 11},
        {"session": "s2", "from_ns": 9000, "to_ns": 9000, "segments": 1, "records": 1}]
    assert store.sessions("ghost") == []


def test_an_older_record_does_not_replace_the_latest(store):
    store.commit("car1", SEG, Progress(10, 1), [bus(1000, 1.0)])
    store.commit("car1", "s1/seg-000002.mcap", Progress(10, 1), [bus(500, 2.0)])
    assert store.latest("car1")["/power/bus"]["t_ns"] == 1000


def test_raw_topics_are_not_stored_can_raw_has_latest_but_no_series(store):
    store.commit("car1", SEG, Progress(10, 2), [
        Decoded("/raw/daq", 1, {"n": 1}), Decoded("/can/raw", 2, {"id": 1026, "dlc": 8})])
    assert list(store.latest("car1")) == ["/can/raw"]
    assert store.fields("car1") == {}


def test_a_failed_commit_stores_nothing(store):
    store.commit("car1", SEG, Progress(10, 1), [bus(1, 1.0)])

    class Boom(dict):
        def items(self):
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        store.commit("car1", SEG, Progress(20, 3), [bus(2, 2.0), Decoded("/x", 3, Boom())])
    assert store.progress("car1", SEG) == Progress(10, 1)
    assert store.series("car1", "/power/bus", "power_w").t_ns == [1]
    store.commit("car1", SEG, Progress(20, 2), [bus(2, 2.0)])  # and it goes on
    assert store.series("car1", "/power/bus", "power_w").t_ns == [1, 2]


def test_not_found_names_what(store):
    with pytest.raises(NotFound, match="vehicle"):
        store.series("ghost", "/power/bus", "power_w")
    store.commit("car1", SEG, Progress(1, 1), [bus(1, 1.0)])
    with pytest.raises(NotFound, match="topic"):
        store.series("car1", "/nope", "power_w")
    with pytest.raises(NotFound, match="field"):
        store.series("car1", "/power/bus", "label")


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow,
          HealthCheck.function_scoped_fixture])
@given(ts=st.lists(st.integers(-10**6, 10**6), min_size=1, max_size=300, unique=True),
       n=st.integers(1, 50), lo=st.none() | st.integers(-10**6, 10**6),
       span=st.none() | st.integers(0, 2 * 10**6))
def test_series_matches_brute_force(store, ts, n, lo, span):
    store.clear()  # one store for every example
    pts = {t: float(t % 97) for t in ts}
    store.commit("car1", SEG, Progress(1, len(ts)), [bus(t, v) for t, v in pts.items()])
    hi = None if lo is None or span is None else lo + span
    inside = sorted((t, v) for t, v in pts.items()
                    if (lo is None or t >= lo) and (hi is None or t <= hi))
    if not inside:
        s = store.series("car1", "/power/bus", "power_w", lo, hi, n)
        assert s.t_ns == [] and s.values == []
        return
    s = store.series("car1", "/power/bus", "power_w", lo, hi, n)
    if len(inside) <= n:
        assert not s.bucketed and list(zip(s.t_ns, s.values, strict=True)) == inside
        return
    assert s.bucketed and len(s.t_ns) <= n and sum(s.count) == len(inside)
    start = inside[0][0] if lo is None else lo
    end = inside[-1][0] if hi is None else hi
    assert s.bucket_ns * n >= end - start + 1
    for t, mean, mn, mx, c in zip(s.t_ns, s.values, s.min, s.max, s.count, strict=True):
        vals = [v for tt, v in inside if t <= tt < t + s.bucket_ns]
        assert (len(vals), min(vals), max(vals)) == (c, mn, mx)
        assert mean == pytest.approx(sum(vals) / c)


def test_alert_events_and_the_active_ones(store):
    def ev(rule: str, state: str, t: int, vehicle: str = "car1") -> AlertEvent:
        return AlertEvent(vehicle, rule, "warning", state, t, 1.0, f"{rule} {state}")

    store.commit("car1", SEG, Progress(1, 0), [], [ev("a", "raised", 1), ev("b", "raised", 2)])
    store.add_events([ev("a", "cleared", 3), ev("c", "raised", 4, "car2")])
    assert [a.event.rule for a in store.active_alerts()] == ["b", "c"]
    recent = store.alerts()
    assert [(a.event.rule, a.event.state) for a in recent] == [
        ("a", "raised"), ("b", "raised"), ("a", "cleared"), ("c", "raised")]
    assert [a.id for a in recent] == sorted(a.id for a in recent)
    assert [a.event.vehicle for a in store.alerts("car2")] == ["car2"]
    assert len(store.alerts(limit=2)) == 2 and store.alerts(limit=2)[-1].event.rule == "c"
    assert recent[0].to_obj()["message"] == "a raised"


def test_prune_drops_old_points_only(store):
    store.commit("car1", SEG, Progress(1, 10), [bus(t, 1.0) for t in range(10)])
    assert store.prune(5) == 5 * 3  # three numeric fields per record
    assert store.series("car1", "/power/bus", "power_w").t_ns == [5, 6, 7, 8, 9]


def test_clear_forgets_everything(store):
    store.commit("car1", SEG, Progress(1, 1), [bus(1, 1.0)],
                 [AlertEvent("car1", "a", "info", "raised", 1, None, "m")])
    store.clear()
    assert store.all_progress() == {} and store.latest("car1") == {}
    assert store.alerts() == [] and store.fields("car1") == {}
    store.commit("car1", SEG, Progress(1, 1), [bus(1, 1.0)])  # usable after
    assert store.series("car1", "/power/bus", "power_w").values == [1.0]
