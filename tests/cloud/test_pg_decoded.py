"""PostgreSQL's own side of the decoded store (the contract is test_decoded_store.py): day
partitions, the default partition, retention by whole partitions, COPY, replayed commits."""

from __future__ import annotations

import re
from collections.abc import Iterator

import psycopg
import pytest

from cloud.alerts import AlertEvent
from cloud.decoded_pg import DAY_NS, PostgresStore, partition_day, partition_name
from cloud.decoded_store import Decoded, Progress
from tests.pg_server import new_database, shared_postgres

DAY = 20_443  # 2025-12-21
T0 = DAY * DAY_NS
SEG = "s1/seg-000001.mcap"


@pytest.fixture
def db_url(request: pytest.FixtureRequest) -> str:
    name = "p_" + re.sub(r"[^a-z0-9]", "_", request.node.name.lower())[:50]
    return new_database(shared_postgres(request), name)


@pytest.fixture
def store(db_url: str) -> Iterator[PostgresStore]:
    s = PostgresStore(db_url)
    yield s
    s.close()


def bus(t: int, p: float = 1.0) -> Decoded:
    return Decoded("/power/bus", t, {"power_w": p, "voltage_v": 100.0})


def rows_in(url: str, table: str) -> int:
    with psycopg.connect(url) as db:
        row = db.execute(f"SELECT COUNT(*) FROM {table}").fetchone()
        return int(row[0]) if row else 0


def test_partition_names_are_utc_days():
    assert partition_name(DAY) == "points_p20251221"
    assert partition_day("points_p20251221") == DAY and partition_day("points_default") is None


def test_a_day_gets_its_partition_and_the_next_one_ahead(store, db_url):
    store.commit("car1", SEG, Progress(10, 3), [bus(T0 + 1), bus(T0 + 2), bus(T0 + 3)])
    assert store.partitions() == ["points_p20251221", "points_p20251222"]
    assert rows_in(db_url, "points_p20251221") == 6 and rows_in(db_url, "points_default") == 0
    store.commit("car1", SEG, Progress(20, 4), [bus(T0 + 2 * DAY_NS)])
    assert store.partitions()[-2:] == ["points_p20251223", "points_p20251224"]


def test_times_outside_the_calendar_go_to_the_default_partition(store, db_url):
    store.commit("car1", SEG, Progress(10, 3), [bus(-5), bus(12), bus(2**62)])
    assert store.partitions() == [] and rows_in(db_url, "points_default") == 6
    assert store.series("car1", "/power/bus", "power_w").t_ns == [-5, 12, 2**62]


def test_rows_of_a_day_in_the_default_partition_move_into_its_new_partition(store, db_url):
    with psycopg.connect(db_url, autocommit=True) as db:  # e.g. its partition was busy
        db.execute("INSERT INTO series (vehicle, topic, field) VALUES ('car1', '/x', 'v')")
        db.execute("INSERT INTO points_default VALUES (1, %s, 1.0), (1, %s, 2.0)",
                   (T0 + 5, T0 + DAY_NS + 5))
    store.commit("car1", SEG, Progress(10, 1), [Decoded("/x", T0 + 9, {"v": 3.0})])
    assert rows_in(db_url, "points_default") == 0
    assert rows_in(db_url, "points_p20251221") == 2 and rows_in(db_url, "points_p20251222") == 1
    assert store.series("car1", "/x", "v").values == [1.0, 3.0, 2.0]


def test_prune_drops_whole_days_and_deletes_in_the_partial_one(store, db_url):
    recs = [bus(T0 + d * DAY_NS + h * 3600 * 10**9) for d in range(3) for h in (1, 13)]
    store.commit("car1", SEG, Progress(10, len(recs)), [*recs, bus(7)])  # 7: the default one
    assert store.partitions() == ["points_p20251221", "points_p20251222", "points_p20251223",
                                  "points_p20251224"]
    cut = T0 + DAY_NS + 12 * 3600 * 10**9  # noon of the second day
    assert store.prune(cut) == (2 + 1 + 1) * 2  # day 1 whole, day 2's 01:00, the 1970 one
    assert store.partitions() == ["points_p20251222", "points_p20251223", "points_p20251224"]
    left = store.series("car1", "/power/bus", "power_w").t_ns
    assert left == [r.t_ns for r in recs[3:]]
    assert store.prune(cut) == 0


@pytest.mark.parametrize("bulk", ["copy", "stage", "insert"])
def test_every_bulk_mode_stores_the_same(db_url, bulk):
    s = PostgresStore(db_url, bulk=bulk)
    recs = [bus(T0 + i, float(i)) for i in range(500)]
    recs.insert(10, bus(T0 + 3, 99.0))  # a second value at one time: the first one stays
    s.commit("car1", SEG, Progress(10, len(recs)), recs)
    # another segment with points stored already (a log sent twice): no error, no change
    s.commit("car1", "s1/seg-000002.mcap", Progress(10, 3),
             [bus(T0 + 1, 50.0), bus(T0 + 600, 6.0), bus(T0 + 2, 51.0)])
    got = s.series("car1", "/power/bus", "power_w", max_points=10_000)
    assert got.t_ns == [T0 + i for i in range(500)] + [T0 + 600]
    assert got.values == [float(i) for i in range(500)] + [6.0]
    assert s.latest("car1")["/power/bus"]["t_ns"] == T0 + 600
    s.close()
    with pytest.raises(ValueError, match="bulk 'fast'"):
        PostgresStore(db_url, bulk="fast")


def test_a_replayed_commit_is_stored_once(store):
    ev = AlertEvent("car1", "low_soc", "warning", "raised", T0, 0.1, "low")
    store.commit("car1", SEG, Progress(10, 2), [bus(T0), bus(T0 + 1)], [ev])
    # the COMMIT's answer was lost with the connection: the decoder sends it again
    store.commit("car1", SEG, Progress(10, 2), [bus(T0), bus(T0 + 1)], [ev])
    assert len(store.alerts("car1")) == 1
    assert store.series("car1", "/power/bus", "power_w").t_ns == [T0, T0 + 1]
    store.commit("car1", SEG, Progress(20, 3), [bus(T0 + 2)], [ev])  # the next one counts
    assert len(store.alerts("car1")) == 2 and store.progress("car1", SEG) == Progress(20, 3)
