"""The decoded store in PostgreSQL (psycopg 3): what several receivers of a fleet share.

The same tables as the SQLite backend (:mod:`cloud.decoded_sqlite`), the same interface
(:class:`cloud.decoded_store.DecodedStore`) and the same contract tests. Points are keyed
(series, t_ns) so a range of one field is an index range scan; a commit is one
transaction holding the points, ``latest``, the alert events and the segment's progress,
so decoding stays exactly once with several writers.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import Any

import orjson
import psycopg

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

_SCHEMA = """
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


def _event(r: tuple[Any, ...]) -> StoredAlert:
    return StoredAlert(r[0], AlertEvent(r[1], r[2], r[3], r[4], r[5], r[6], r[7]))


_EVENT_COLUMNS = "id, vehicle, rule, severity, state, t_ns, value, message"


class PostgresStore:
    """The PostgreSQL backend of :class:`cloud.decoded_store.DecodedStore`; thread-safe
    (one connection, one lock: the receiver's queries are short)."""

    def __init__(self, url: str) -> None:
        try:
            self._db = psycopg.connect(url, autocommit=True, connect_timeout=10)
        except psycopg.Error as exc:
            raise ConnectionError(f"cannot connect to the decoded store: {exc}") from None
        self._lock = threading.Lock()
        with self._lock, self._db.transaction():
            self._db.execute("SELECT pg_advisory_xact_lock(7400211)")  # one schema creator
            self._db.execute(_SCHEMA)
        self._series: dict[tuple[str, str, str], int] = {}

    def close(self) -> None:
        """Close the connection."""
        with self._lock:
            self._db.close()

    def _rows(self, sql: str, params: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        with self._lock:
            return self._db.execute(sql, params).fetchall()

    # -- decoding ------------------------------------------------------------------------

    @staticmethod
    def _progress(r: tuple[Any, ...]) -> Progress:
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

    def commit(self, vehicle: str, segment: str, progress: Progress,
               records: Sequence[Decoded], events: Sequence[AlertEvent] = ()) -> None:
        """Records, events and progress in one transaction."""
        newest: dict[str, Decoded] = {}
        with self._lock:
            known = dict(self._series)
            try:
                with self._db.transaction(), self._db.cursor() as cur:
                    points: list[tuple[int, int, float]] = []
                    for rec in records:
                        if rec.topic.startswith("/raw/"):
                            continue
                        if not skipped_topic(rec.topic):
                            for name, value in numeric_fields(rec.data):
                                points.append((self._series_id(cur, vehicle, rec.topic, name),
                                               rec.t_ns, value))
                        old = newest.get(rec.topic)
                        if old is None or rec.t_ns >= old.t_ns:
                            newest[rec.topic] = rec
                    if points:
                        cur.executemany("INSERT INTO points VALUES (%s, %s, %s) "
                                        "ON CONFLICT DO NOTHING", points)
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
            with self._lock, self._db.transaction(), self._db.cursor() as cur:
                self._insert_events(cur, events)

    # -- queries -------------------------------------------------------------------------

    def vehicles(self) -> list[str]:
        """Vehicles with decoded records."""
        return [r[0] for r in self._rows("SELECT DISTINCT vehicle FROM latest ORDER BY 1")]

    def sessions(self, vehicle: str) -> list[dict[str, Any]]:
        """The vehicle's sessions with the time range and count of their records."""
        rows = self._rows(
            "SELECT split_part(segment, '/', 1) AS session, MIN(t_min), MAX(t_max), "
            "COUNT(*), SUM(records) FROM progress WHERE vehicle = %s GROUP BY session "
            "ORDER BY session", (vehicle,))
        return [{"session": r[0], "from_ns": r[1], "to_ns": r[2], "segments": r[3],
                 "records": int(r[4])} for r in rows]

    def record_counts(self) -> dict[str, int]:
        """Records stored per vehicle."""
        return {r[0]: int(r[1]) for r in self._rows(
            "SELECT vehicle, SUM(records) FROM progress GROUP BY vehicle")}

    def latest(self, vehicle: str) -> dict[str, dict[str, Any]]:
        """The newest record of every topic."""
        return {r[0]: {"t_ns": r[1], "data": orjson.loads(r[2])} for r in self._rows(
            "SELECT topic, t_ns, data FROM latest WHERE vehicle = %s ORDER BY topic",
            (vehicle,))}

    def fields(self, vehicle: str) -> dict[str, list[str]]:
        """Topics with series, and their fields."""
        out: dict[str, list[str]] = {}
        for topic, field in self._rows("SELECT topic, field FROM series WHERE vehicle = %s "
                                       "ORDER BY topic, field", (vehicle,)):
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
        with self._lock, self._db.transaction():  # one snapshot for the count and the rows
            db = self._db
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

    def prune(self, before_ns: int) -> int:
        """Drop points older than ``before_ns``."""
        with self._lock:
            cur = self._db.execute("DELETE FROM points WHERE t_ns < %s", (before_ns,))
            return cur.rowcount

    def clear(self) -> None:
        """Forget every decoded record, progress and event."""
        with self._lock:
            self._db.execute("TRUNCATE points, series, latest, progress, alert_events")
            self._series.clear()
