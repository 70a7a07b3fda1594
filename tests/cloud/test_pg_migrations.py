"""Versioned migrations of the PostgreSQL stores: order, adoption of an unversioned
database, refusal of a newer one, receivers starting at once."""

from __future__ import annotations

import re
import threading

import psycopg
import pytest

from cloud import catalog_pg, decoded_pg
from cloud.catalog_pg import PgCatalog
from cloud.decoded_pg import DAY_NS, PostgresStore
from cloud.decoded_store import Decoded, Progress
from cloud.pg_migrations import Migration, SchemaTooNew, applied, migrate
from tests.pg_server import new_database, shared_postgres

DAY = 20_443  # 2025-12-21


@pytest.fixture
def db_url(request: pytest.FixtureRequest) -> str:
    name = "m_" + re.sub(r"[^a-z0-9]", "_", request.node.name.lower())[:50]
    return new_database(shared_postgres(request), name)


def test_steps_run_once_in_order(db_url):
    ran: list[int] = []

    def step(n: int) -> Migration:
        def apply(db: psycopg.Connection) -> None:
            ran.append(n)
            db.execute(f"CREATE TABLE t{n} (x INT)")
        return Migration(n, f"table t{n}", apply)

    with psycopg.connect(db_url, autocommit=True) as db:
        assert migrate(db, "toy", [step(1), step(2)]) == 2
        assert migrate(db, "toy", [step(1), step(2)]) == 2  # nothing left to do
        assert migrate(db, "toy", [step(1), step(2), step(3)]) == 3
        assert ran == [1, 2, 3]
        assert applied(db, "toy") == [(1, "table t1"), (2, "table t2"), (3, "table t3")]
        assert applied(db, "other") == []
        with pytest.raises(ValueError, match=r"1\.\.2"):
            migrate(db, "toy", [step(2), step(1)])


def test_a_failed_step_leaves_the_version_before(db_url):
    steps = [Migration(1, "ok", "CREATE TABLE a (x INT)"),
             Migration(2, "broken", "CREATE TABLE b (x INT); SELECT no_such_function()")]
    with psycopg.connect(db_url, autocommit=True) as db:
        with pytest.raises(psycopg.errors.UndefinedFunction):
            migrate(db, "toy", steps)
        assert applied(db, "toy") == [(1, "ok")]
        assert db.execute("SELECT to_regclass('b')").fetchone() == (None,)


def test_fresh_databases_get_every_version(db_url):
    store, catalog = PostgresStore(db_url), PgCatalog(db_url)  # one database, two components
    store.close()
    catalog.close()
    with psycopg.connect(db_url) as db:
        assert [v for v, _ in applied(db, "decoded")] == [m.version for m in
                                                         decoded_pg.MIGRATIONS]
        assert [v for v, _ in applied(db, "catalog")] == [m.version for m in
                                                         catalog_pg.MIGRATIONS]
        kind = db.execute("SELECT relkind FROM pg_class WHERE relname = 'points'").fetchone()
        assert kind == ("p",)  # partitioned


def test_an_unversioned_database_is_adopted_and_partitioned(db_url):
    with psycopg.connect(db_url, autocommit=True) as db:  # what the code before made
        db.execute(decoded_pg._BASELINE)
        db.execute("INSERT INTO series (vehicle, topic, field) VALUES ('car1', '/p', 'w')")
        db.execute("INSERT INTO points SELECT 1, t, t FROM unnest(%s::bigint[]) t",
                   ([DAY * DAY_NS + 5, (DAY + 1) * DAY_NS + 7, 42],))
        db.execute("INSERT INTO latest VALUES ('car1', '/p', 42, '{}')")
    store = PostgresStore(db_url)
    try:
        with psycopg.connect(db_url) as db:
            steps = applied(db, "decoded")
        assert steps[0] == (1, decoded_pg.MIGRATIONS[0].name +
                            " (adopted an unversioned database)")
        assert [v for v, _ in steps] == [1, 2]
        assert store.series("car1", "/p", "w").t_ns == [42, DAY * DAY_NS + 5,
                                                        (DAY + 1) * DAY_NS + 7]
        assert store.partitions() == ["points_p20251221", "points_p20251222"]
        assert store.latest("car1") == {"/p": {"t_ns": 42, "data": {}}}
        store.commit("car1", "s1/seg-000001.mcap", Progress(1, 1),
                     [Decoded("/p", DAY * DAY_NS + 9, {"w": 1.0})])
        assert len(store.series("car1", "/p", "w").t_ns) == 4
    finally:
        store.close()


def test_a_newer_database_is_refused(db_url):
    PostgresStore(db_url).close()
    with psycopg.connect(db_url, autocommit=True) as db:
        db.execute("INSERT INTO schema_migrations VALUES ('decoded', 99, 0, 'from the future')")
    with pytest.raises(SchemaTooNew, match=r"decoded schema is at version 99 \('from the "
                       r"future'\); this sungate knows versions up to 2: upgrade"):
        PostgresStore(db_url)
    PgCatalog(db_url).close()  # the other component is not concerned


def test_receivers_starting_at_once_migrate_once(db_url):
    opened: list[PostgresStore | PgCatalog] = []
    errors: list[BaseException] = []
    barrier = threading.Barrier(6)

    def start(kind: type[PostgresStore] | type[PgCatalog]) -> None:
        barrier.wait()
        try:
            opened.append(kind(db_url))
        except BaseException as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=start, args=(k,))
               for k in (PostgresStore, PgCatalog) * 3]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for s in opened:
        s.close()
    assert errors == [] and len(opened) == 6
    with psycopg.connect(db_url) as db:
        rows = db.execute("SELECT component, version FROM schema_migrations ORDER BY 1, 2")
        assert rows.fetchall() == [("catalog", 1), ("decoded", 1), ("decoded", 2)]
