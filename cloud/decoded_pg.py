"""The decoded store in PostgreSQL (psycopg 3): what several receivers of a fleet share.

The same tables as the SQLite backend (:mod:`cloud.decoded_sqlite`), the same interface
(:class:`cloud.decoded_store.DecodedStore`) and the same contract tests. A commit is one
transaction holding the points, ``latest``, the alert events and the segment's progress,
so decoding stays exactly once with several writers; a commit whose progress is already
stored (one replayed after a COMMIT whose answer was lost) changes nothing. Points go in
by binary COPY straight into ``points``; when one of them is stored already (a log sent
twice) the COPY's savepoint is rolled back and the batch goes through a per-connection
staging table and ``INSERT ... ON CONFLICT DO NOTHING``: stored points are never doubled
or changed, and the first of two values at one time stays (docs/PERFORMANCE.md).

Layout: ``points(series, t_ns, value)``, primary key (series, t_ns), is range-partitioned
on ``t_ns`` by UTC day (``points_pYYYYMMDD``, [day, day + 1)), created when the first
point of a day arrives, with the next day made ahead; ``points_default`` (the DEFAULT
partition) takes what no day partition covers (times before 2000 or after 2100, a car
clock without its fix, a day whose partition could not be made in time), so no point is
ever refused. Creating a day moves its rows out of the default partition first.
Retention (``prune``) drops whole expired day partitions (no vacuum debt) and deletes the
rows older than the cut from the partial day and the default partition.

TimescaleDB: ``create_hypertable`` refuses a table that is already declaratively
partitioned, so it adopts this layout, not this table: a plain table with the same
columns and primary key becomes the hypertable (``SELECT create_hypertable('points_ht',
't_ns', chunk_time_interval => 86400000000000)``, ``INSERT INTO points_ht SELECT * FROM
points``, then the names swapped), and every query here runs on it unchanged. Its chunks
are these day partitions; ``drop_chunks('points', older_than => CUT_NS)`` (integer time:
with ``set_integer_now_func``) is what ``prune`` does with whole partitions, and the
partial day is the same DELETE.

Resilience: every call is bounded (connect and statement timeout, TCP keepalives); when
the server is away a call raises :class:`~cloud.decoded_store.StoreUnavailable` and the
next one reconnects (:class:`cloud.pg_migrations.PgLink`). Schema: versioned migrations
(:mod:`cloud.pg_migrations`), component ``decoded``.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Sequence
from datetime import UTC, datetime
from typing import Any

import orjson
import psycopg
from psycopg import sql

from cloud.alerts import AlertEvent
from cloud.decoded_store import (
    ALL_TIME,
    DEFAULT_MAX_POINTS,
    Decoded,
    NotFound,
    Progress,
    Series,
    StoredAlert,
    bucket_width,
    bucketed,
    not_found,
    numeric_fields,
    skipped_topic,
)
from cloud.pg_migrations import DEFAULT_TIMEOUT_S, Migration, PgLink

log = logging.getLogger(__name__)

DAY_NS = 86_400 * 10**9
FIRST_DAY = 10_957  # 2000-01-01: days before it stay in the default partition
END_DAY = 47_482  # 2100-01-01
PARTITION_LOCK = 7400212  # one receiver changes the partitions at a time
DDL_LOCK_TIMEOUT = "2s"  # a partition not made now is made by a later commit
UPKEEP_TIMEOUT = "300s"
BULK_MODES = ("copy", "stage", "insert")  # retention runs off the ACK path and may delete much

# Version 1 is the unversioned schema of before (IF NOT EXISTS: adopting it is a no-op).
_BASELINE = """
CREATE TABLE IF NOT EXISTS series (
    id BIGSERIAL PRIMARY KEY, vehicle TEXT NOT NULL, topic TEXT NOT NULL, field TEXT NOT NULL,
    UNIQUE (vehicle, topic, field));
CREATE TABLE IF NOT EXISTS points (
    series BIGINT NOT NULL, t_ns BIGINT NOT NULL, value DOUBLE PRECISION NOT NULL,
    PRIMARY KEY (series, t_ns));
CREATE TABLE IF NOT EXISTS latest (
    vehicle TEXT NOT NULL, topic TEXT NOT NULL, t_ns BIGINT NOT NULL, data BYTEA NOT NULL,
    PRIMARY KEY (vehicle, topic));
CREATE TABLE IF NOT EXISTS progress (
    vehicle TEXT NOT NULL, segment TEXT NOT NULL, "offset" BIGINT NOT NULL,
    records BIGINT NOT NULL, done BOOLEAN NOT NULL, error TEXT, t_min BIGINT, t_max BIGINT,
    PRIMARY KEY (vehicle, segment));
CREATE TABLE IF NOT EXISTS alert_events (
    id BIGSERIAL PRIMARY KEY, vehicle TEXT NOT NULL, rule TEXT NOT NULL,
    severity TEXT NOT NULL, state TEXT NOT NULL, t_ns BIGINT NOT NULL,
    value DOUBLE PRECISION, message TEXT NOT NULL);
CREATE INDEX IF NOT EXISTS alert_events_vehicle ON alert_events (vehicle, id);
"""


def partition_name(day: int) -> str:
    """The table of UTC day ``day`` (days since 1970-01-01): ``points_p20261221``."""
    return "points_p" + datetime.fromtimestamp(day * 86_400, UTC).strftime("%Y%m%d")


def partition_day(name: str) -> int | None:
    """The day of a partition's table name, None for the default partition."""
    if not name.startswith("points_p"):
        return None
    when = datetime.strptime(name[len("points_p"):], "%Y%m%d").replace(tzinfo=UTC)
    return int(when.timestamp()) // 86_400


def day_partitions(db: psycopg.Connection[Any]) -> dict[int, str]:
    """The day partitions of ``points``: {day: table}."""
    rows = db.execute("SELECT c.relname FROM pg_inherits i JOIN pg_class c ON c.oid = "
                      "i.inhrelid WHERE i.inhparent = 'points'::regclass").fetchall()
    out = {}
    for (name,) in rows:
        day = partition_day(name)
        if day is not None:
            out[day] = name
    return out


def create_day_partition(db: psycopg.Connection[Any], day: int) -> bool:
    """Make the partition of ``day`` (inside the caller's transaction, under the partition
    lock), moving its rows out of the default partition; False when it already exists."""
    db.execute("SELECT pg_advisory_xact_lock(%s)", (PARTITION_LOCK,))
    name = partition_name(day)
    if day in day_partitions(db):
        return False
    lo, hi = day * DAY_NS, (day + 1) * DAY_NS
    ident = sql.Identifier(name)
    db.execute(sql.SQL("CREATE TABLE {} (LIKE points INCLUDING DEFAULTS INCLUDING "
                       "CONSTRAINTS)").format(ident))
    # the default partition may hold rows of this day: they move, or ATTACH refuses
    db.execute("LOCK TABLE points_default IN ACCESS EXCLUSIVE MODE")
    db.execute(sql.SQL("WITH moved AS (DELETE FROM points_default WHERE t_ns >= {lo} AND "
                       "t_ns < {hi} RETURNING series, t_ns, value) INSERT INTO {t} SELECT "
                       "* FROM moved").format(lo=sql.Literal(lo), hi=sql.Literal(hi), t=ident))
    db.execute(sql.SQL("ALTER TABLE points ATTACH PARTITION {} FOR VALUES FROM ({}) TO ({})")
               .format(ident, sql.Literal(lo), sql.Literal(hi)))
    return True


def _partition_points(db: psycopg.Connection[Any]) -> None:
    """Migration 2: ``points`` becomes range-partitioned by day; existing rows are copied
    into their day partitions (a one-time rewrite under the migration lock)."""
    db.execute("ALTER TABLE points RENAME TO points_unpartitioned")
    db.execute("ALTER INDEX points_pkey RENAME TO points_unpartitioned_pkey")
    db.execute("CREATE TABLE points (series BIGINT NOT NULL, t_ns BIGINT NOT NULL, value "
               "DOUBLE PRECISION NOT NULL, PRIMARY KEY (series, t_ns)) PARTITION BY RANGE "
               "(t_ns)")
    db.execute("CREATE TABLE points_default PARTITION OF points DEFAULT")
    days = db.execute("SELECT DISTINCT t_ns / %s FROM points_unpartitioned WHERE t_ns >= %s "
                      "AND t_ns < %s", (DAY_NS, FIRST_DAY * DAY_NS, END_DAY * DAY_NS))
    for (day,) in days.fetchall():
        create_day_partition(db, int(day))
    db.execute("INSERT INTO points SELECT series, t_ns, value FROM points_unpartitioned")
    db.execute("DROP TABLE points_unpartitioned")


MIGRATIONS = (
    Migration(1, "baseline: series, points, latest, progress, alert_events", _BASELINE),
    Migration(2, "points range-partitioned by UTC day on t_ns", _partition_points),
)


_COPY_ROW = struct.Struct("!hiqiqid")  # 3 fields, each length-prefixed: int8 int8 float8
_COPY_HEADER = b"PGCOPY\n\xff\r\n\x00" + bytes(8)  # signature, flags, no extension
_COPY_TRAILER = b"\xff\xff"


def _copy(cur: psycopg.Cursor[Any], table: str, points: list[tuple[int, int, float]]) -> None:
    """COPY (series, t_ns, value) rows into ``table`` in PostgreSQL's binary format."""
    pack = _COPY_ROW.pack
    buf = bytearray(_COPY_HEADER)
    for s, t, v in points:
        buf += pack(3, 8, s, 8, t, 8, v)
    buf += _COPY_TRAILER
    with cur.copy(sql.SQL("COPY {} (series, t_ns, value) FROM STDIN (FORMAT BINARY)")
                  .format(sql.Identifier(table))) as copy:
        copy.write(buf)


def _event(r: tuple[Any, ...]) -> StoredAlert:
    return StoredAlert(r[0], AlertEvent(r[1], r[2], r[3], r[4], r[5], r[6], r[7]))


_EVENT_COLUMNS = "id, vehicle, rule, severity, state, t_ns, value, message"


class PostgresStore:
    """The PostgreSQL backend of :class:`cloud.decoded_store.DecodedStore`; thread-safe
    (one connection, one lock: the receiver's queries are short).

    ``bulk``: how points go in. ``copy``: COPY straight into ``points``; when a point is
    stored already (a unique violation) the batch goes the ``stage`` way instead.
    ``stage``: COPY into the session's staging table, then INSERT ... ON CONFLICT DO
    NOTHING. ``insert``: executemany of INSERT ... ON CONFLICT DO NOTHING (no temp
    table: for a pooler that does not keep sessions)."""

    def __init__(self, url: str, *, timeout_s: float = DEFAULT_TIMEOUT_S,
                 retry_s: float = 1.0, bulk: str = "copy") -> None:
        if bulk not in BULK_MODES:
            raise ValueError(f"bulk {bulk!r}: one of {', '.join(BULK_MODES)}")
        self.bulk = bulk
        self._series: dict[tuple[str, str, str], int] = {}
        self._days: set[int] = set()  # day partitions known to exist
        self._link = PgLink(url, "the decoded store", "decoded", MIGRATIONS,
                            adopt_if="points", on_connect=self._connected,
                            timeout_s=timeout_s, retry_s=retry_s)
        self._link.open()

    def _connected(self, db: psycopg.Connection[Any]) -> None:
        # a new connection may be a new server (a restore): ids and partitions re-read
        self._series.clear()
        self._days = set(day_partitions(db))
        db.execute("CREATE TEMP TABLE IF NOT EXISTS points_stage (series BIGINT, t_ns "
                   "BIGINT, value DOUBLE PRECISION) ON COMMIT DELETE ROWS")

    def close(self) -> None:
        """Close the connection."""
        self._link.close()

    def _rows(self, query: str, params: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        with self._link.session() as db:
            return db.execute(query, params).fetchall()

    # -- decoding ------------------------------------------------------------------------

    @staticmethod
    def _progress(r: Sequence[Any]) -> Progress:
        return Progress(r[0], r[1], bool(r[2]), r[3])

    def progress(self, vehicle: str, segment: str) -> Progress:
        """How far ``segment`` is decoded."""
        rows = self._rows('SELECT "offset", records, done, error FROM progress WHERE '
                          "vehicle = %s AND segment = %s", (vehicle, segment))
        return self._progress(rows[0]) if rows else Progress()

    def all_progress(self) -> dict[tuple[str, str], Progress]:
        """Every segment's progress."""
        return {(r[0], r[1]): self._progress(r[2:]) for r in self._rows(
            'SELECT vehicle, segment, "offset", records, done, error FROM progress')}

    def _series_id(self, cur: psycopg.Cursor[Any], vehicle: str, topic: str,
                   field: str) -> int:
        key = (vehicle, topic, field)
        sid = self._series.get(key)
        if sid is None:
            row = cur.execute("INSERT INTO series (vehicle, topic, field) VALUES (%s, %s, %s) "
                              "ON CONFLICT DO NOTHING RETURNING id", key).fetchone()
            if row is None:  # another receiver made it first
                row = cur.execute("SELECT id FROM series WHERE vehicle = %s AND topic = %s "
                                  "AND field = %s", key).fetchone()
            assert row is not None
            sid = self._series[key] = int(row[0])
        return sid

    def _ensure_days(self, db: psycopg.Connection[Any], records: Sequence[Decoded]) -> None:
        """Day partitions for the records' days (and the day after each), made before the
        commit's transaction; one not made now leaves its rows in the default partition."""
        days = {r.t_ns // DAY_NS for r in records}
        missing = sorted({d + k for d in days - self._days if FIRST_DAY <= d < END_DAY
                          for k in (0, 1)} - self._days)
        for day in missing:
            try:
                with db.transaction():
                    db.execute(f"SET LOCAL lock_timeout = '{DDL_LOCK_TIMEOUT}'")
                    if create_day_partition(db, day):
                        log.info("points: partition %s made", partition_name(day))
            except (psycopg.errors.LockNotAvailable, psycopg.errors.DeadlockDetected,
                    psycopg.errors.QueryCanceled) as exc:
                log.warning("points: partition %s not made now (%s); its rows go to the "
                            "default partition", partition_name(day), exc)
                continue
            self._days.add(day)

    def commit(self, vehicle: str, segment: str, progress: Progress,
               records: Sequence[Decoded], events: Sequence[AlertEvent] = ()) -> None:
        """Records, events and progress in one transaction."""
        newest: dict[str, Decoded] = {}
        with self._link.session() as db:
            known = dict(self._series)
            try:
                if records:
                    self._ensure_days(db, records)
                with db.transaction(), db.cursor() as cur:
                    stored = cur.execute(
                        'SELECT "offset", records, done, error FROM progress WHERE vehicle '
                        "= %s AND segment = %s FOR UPDATE", (vehicle, segment)).fetchone()
                    if stored is not None and self._progress(stored) == progress:
                        return  # a replay of a commit already stored
                    points: list[tuple[int, int, float]] = []
                    add = points.append
                    ids = self._series
                    times_seen: set[tuple[str, int]] = set()
                    repeated = False  # a topic with two records at one time
                    for rec in records:
                        topic, t = rec.topic, rec.t_ns
                        if topic.startswith("/raw/"):
                            continue
                        if not skipped_topic(topic):
                            if (topic, t) in times_seen:
                                repeated = True
                            times_seen.add((topic, t))
                            for name, value in numeric_fields(rec.data):
                                sid = ids.get((vehicle, topic, name))
                                if sid is None:
                                    sid = self._series_id(cur, vehicle, topic, name)
                                add((sid, t, value))
                        old = newest.get(topic)
                        if old is None or t >= old.t_ns:
                            newest[topic] = rec
                    if repeated:  # the first of two equal timestamps in a series stays
                        first: dict[tuple[int, int], float] = {}
                        for s, t, v in points:
                            first.setdefault((s, t), v)
                        points = [(s, t, v) for (s, t), v in first.items()]
                    if points:
                        self._insert_points(db, cur, points)
                    if newest:
                        cur.executemany(
                            "INSERT INTO latest VALUES (%s, %s, %s, %s) ON CONFLICT (vehicle, "
                            "topic) DO UPDATE SET t_ns = excluded.t_ns, data = excluded.data "
                            "WHERE excluded.t_ns >= latest.t_ns",
                            [(vehicle, r.topic, r.t_ns, orjson.dumps(
                                r.data, option=orjson.OPT_NON_STR_KEYS))
                             for r in newest.values()])
                    self._insert_events(cur, events)
                    times = [r.t_ns for r in records]
                    cur.execute(
                        'INSERT INTO progress VALUES (%s, %s, %s, %s, %s, %s, %s, %s) ON '
                        'CONFLICT (vehicle, segment) DO UPDATE SET "offset" = '
                        'excluded."offset", records = excluded.records, done = excluded.done, '
                        "error = excluded.error, t_min = LEAST(progress.t_min, "
                        "excluded.t_min), t_max = GREATEST(progress.t_max, excluded.t_max)",
                        (vehicle, segment, progress.offset, progress.records, progress.done,
                         progress.error, min(times, default=None), max(times, default=None)))
            except BaseException:
                self._series = known  # ids of a rolled-back transaction are not real
                raise

    def _insert_points(self, db: psycopg.Connection[Any], cur: psycopg.Cursor[Any],
                       points: list[tuple[int, int, float]]) -> None:
        if self.bulk == "insert":
            cur.executemany("INSERT INTO points VALUES (%s, %s, %s) ON CONFLICT DO NOTHING",
                            points)
            return
        if self.bulk == "copy":
            try:
                with db.transaction():  # a savepoint: a point stored already is no error
                    _copy(cur, "points", points)
                return
            except psycopg.errors.UniqueViolation:
                log.debug("points: %d points overlap stored ones; staged", len(points))
        _copy(cur, "points_stage", points)
        cur.execute("INSERT INTO points SELECT series, t_ns, value FROM points_stage "
                    "ON CONFLICT DO NOTHING")

    @staticmethod
    def _insert_events(cur: psycopg.Cursor[Any], events: Sequence[AlertEvent]) -> None:
        if events:
            cur.executemany(
                "INSERT INTO alert_events (vehicle, rule, severity, state, t_ns, value, "
                "message) VALUES (%s, %s, %s, %s, %s, %s, %s)",
                [(e.vehicle, e.rule, e.severity, e.state, e.t_ns, e.value, e.message)
                 for e in events])

    def add_events(self, events: Sequence[AlertEvent]) -> None:
        """Alert events from outside decoding."""
        if events:
            with self._link.session() as db, db.transaction(), db.cursor() as cur:
                self._insert_events(cur, events)

    # -- queries -------------------------------------------------------------------------

    def vehicles(self) -> list[str]:
        """Vehicles with decoded records."""
        return [r[0] for r in self._rows(
            'SELECT DISTINCT vehicle COLLATE "C" FROM latest ORDER BY 1')]

    def sessions(self, vehicle: str) -> list[dict[str, Any]]:
        """The vehicle's sessions with the time range and count of their records."""
        rows = self._rows(
            "SELECT split_part(segment, '/', 1) COLLATE \"C\" AS session, MIN(t_min), "
            "MAX(t_max), COUNT(*), SUM(records) FROM progress WHERE vehicle = %s GROUP BY "
            "session ORDER BY session", (vehicle,))
        return [{"session": r[0], "from_ns": r[1], "to_ns": r[2], "segments": r[3],
                 "records": int(r[4])} for r in rows]

    def record_counts(self) -> dict[str, int]:
        """Records stored per vehicle."""
        return {r[0]: int(r[1]) for r in self._rows(
            "SELECT vehicle, SUM(records) FROM progress GROUP BY vehicle")}

    def latest(self, vehicle: str) -> dict[str, dict[str, Any]]:
        """The newest record of every topic."""
        return {r[0]: {"t_ns": r[1], "data": orjson.loads(r[2])} for r in self._rows(
            'SELECT topic, t_ns, data FROM latest WHERE vehicle = %s ORDER BY topic COLLATE "C"',
            (vehicle,))}

    def fields(self, vehicle: str) -> dict[str, list[str]]:
        """Topics with series, and their fields."""
        out: dict[str, list[str]] = {}
        for topic, field in self._rows('SELECT topic, field FROM series WHERE vehicle = %s '
                                       'ORDER BY topic COLLATE "C", field COLLATE "C"',
                                       (vehicle,)):
            out.setdefault(topic, []).append(field)
        return out

    def series(self, vehicle: str, topic: str, field: str, from_ns: int | None = None,
               to_ns: int | None = None, max_points: int = DEFAULT_MAX_POINTS) -> Series:
        """Exact values when at most ``max_points``, else ``max_points`` time buckets."""
        rows = self._rows("SELECT id FROM series WHERE vehicle = %s AND topic = %s AND "
                          "field = %s", (vehicle, topic, field))
        if not rows:
            raise self._not_found(vehicle, topic, field)
        sid = rows[0][0]
        lo = ALL_TIME[0] if from_ns is None else from_ns
        hi = ALL_TIME[1] if to_ns is None else to_ns
        with self._link.session() as db, db.transaction():  # one snapshot: count and rows
            row = db.execute("SELECT COUNT(*), MIN(t_ns), MAX(t_ns) FROM points WHERE "
                             "series = %s AND t_ns BETWEEN %s AND %s", (sid, lo, hi)).fetchone()
            assert row is not None
            n, first, last = row
            if n <= max_points:
                pts = db.execute("SELECT t_ns, value FROM points WHERE series = %s AND t_ns "
                                 "BETWEEN %s AND %s ORDER BY t_ns", (sid, lo, hi)).fetchall()
                return Series(topic, field, [r[0] for r in pts], [r[1] for r in pts], False)
            start = first if from_ns is None else from_ns
            end = last if to_ns is None else to_ns
            width = bucket_width(start, end, max_points)
            buckets = db.execute(
                "SELECT (t_ns - %s::bigint) / %s::bigint AS b, AVG(value), MIN(value), "
                "MAX(value), COUNT(*) FROM points WHERE series = %s AND t_ns BETWEEN %s AND "
                "%s GROUP BY b ORDER BY b", (start, width, sid, lo, hi)).fetchall()
        return bucketed(topic, field, start, width, buckets)

    def _not_found(self, vehicle: str, topic: str, field: str) -> NotFound:
        return not_found(vehicle, topic, field, bool(self._rows(
            "SELECT 1 FROM series WHERE vehicle = %s LIMIT 1", (vehicle,))), bool(self._rows(
                "SELECT 1 FROM series WHERE vehicle = %s AND topic = %s LIMIT 1",
                (vehicle, topic))))

    def alerts(self, vehicle: str | None = None, limit: int = 200) -> list[StoredAlert]:
        """The newest events, oldest first."""
        if vehicle is None:
            rows = self._rows(f"SELECT {_EVENT_COLUMNS} FROM alert_events ORDER BY id DESC "
                              "LIMIT %s", (limit,))
        else:
            rows = self._rows(f"SELECT {_EVENT_COLUMNS} FROM alert_events WHERE vehicle = %s "
                              "ORDER BY id DESC LIMIT %s", (vehicle, limit))
        return [_event(r) for r in reversed(rows)]

    def active_alerts(self) -> list[StoredAlert]:
        """Raise events whose (vehicle, rule) has not been cleared since."""
        rows = self._rows(
            f"SELECT {', '.join('e.' + c for c in _EVENT_COLUMNS.split(', '))} FROM "
            "alert_events e JOIN (SELECT vehicle, rule, MAX(id) AS id FROM alert_events "
            "GROUP BY vehicle, rule) last ON e.id = last.id WHERE e.state = 'raised' "
            "ORDER BY e.id")
        return [_event(r) for r in rows]

    # -- upkeep --------------------------------------------------------------------------

    def partitions(self) -> list[str]:
        """The day partitions of ``points``, oldest first (the default one is not listed)."""
        with self._link.session() as db:
            return [name for _, name in sorted(day_partitions(db).items())]

    def prune(self, before_ns: int) -> int:
        """Drop points older than ``before_ns``: whole day partitions ending at or before
        it, then a DELETE of the rest (the partial day, the default partition)."""
        dropped = 0
        with self._link.session() as db:
            for day, name in sorted(day_partitions(db).items()):
                if (day + 1) * DAY_NS > before_ns:
                    break
                ident = sql.Identifier(name)
                try:
                    with db.transaction():
                        # short: queries queue behind a DROP waiting for its lock
                        db.execute(f"SET LOCAL lock_timeout = '{DDL_LOCK_TIMEOUT}'")
                        db.execute(f"SET LOCAL statement_timeout = '{UPKEEP_TIMEOUT}'")
                        db.execute("SELECT pg_advisory_xact_lock(%s)", (PARTITION_LOCK,))
                        db.execute(sql.SQL("LOCK TABLE {} IN ACCESS EXCLUSIVE MODE")
                                   .format(ident))  # the count is what goes
                        row = db.execute(sql.SQL("SELECT COUNT(*) FROM {}").format(ident)
                                         ).fetchone()
                        db.execute(sql.SQL("DROP TABLE IF EXISTS {}").format(ident))
                except psycopg.errors.LockNotAvailable:
                    log.info("points: %s busy; its expired rows are deleted instead", name)
                    break
                dropped += int(row[0]) if row else 0
                self._days.discard(day)
            with db.transaction():
                db.execute(f"SET LOCAL statement_timeout = '{UPKEEP_TIMEOUT}'")
                cur = db.execute("DELETE FROM points WHERE t_ns < %s", (before_ns,))
                dropped += cur.rowcount
        return dropped

    def clear(self) -> None:
        """Forget every decoded record, progress and event (the partitions stay, empty)."""
        with self._link.session() as db:
            db.execute("TRUNCATE points, series, latest, progress, alert_events")
            self._series.clear()
