"""The decoded store in SQLite: ``<data>/.decoded.sqlite3``, zero set-up, WAL.

Numbers are extracted once at decode time into a ``points`` table keyed by
(series, t_ns) WITHOUT ROWID: one B-tree, so a range of one field is a contiguous index
scan and a bucketed hour of a 10 Hz field is one GROUP BY over 36 000 rows. A series is
a (vehicle, topic, field) triple interned in ``series``. ``latest`` keeps the newest
record of every topic as JSON; ``progress`` the byte offset decoding reached in each
segment, committed in the same transaction as the points it covers (exactly once).
Two identical timestamps in one series keep the first value.
"""

from __future__ import annotations

import sqlite3
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import orjson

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

STORE_NAME = ".decoded.sqlite3"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS series (
    id INTEGER PRIMARY KEY, vehicle TEXT NOT NULL, topic TEXT NOT NULL, field TEXT NOT NULL,
    UNIQUE (vehicle, topic, field));
CREATE TABLE IF NOT EXISTS points (
    series INTEGER NOT NULL, t_ns INTEGER NOT NULL, value REAL NOT NULL,
    PRIMARY KEY (series, t_ns)) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS latest (
    vehicle TEXT NOT NULL, topic TEXT NOT NULL, t_ns INTEGER NOT NULL, data BLOB NOT NULL,
    PRIMARY KEY (vehicle, topic));
CREATE TABLE IF NOT EXISTS progress (
    vehicle TEXT NOT NULL, segment TEXT NOT NULL, offset INTEGER NOT NULL,
    records INTEGER NOT NULL, done INTEGER NOT NULL, error TEXT,
    t_min INTEGER, t_max INTEGER, PRIMARY KEY (vehicle, segment));
CREATE TABLE IF NOT EXISTS alert_events (
    id INTEGER PRIMARY KEY AUTOINCREMENT, vehicle TEXT NOT NULL, rule TEXT NOT NULL,
    severity TEXT NOT NULL, state TEXT NOT NULL, t_ns INTEGER NOT NULL, value REAL,
    message TEXT NOT NULL);
CREATE INDEX IF NOT EXISTS alert_events_vehicle ON alert_events (vehicle, id);
"""


def _event(row: sqlite3.Row) -> StoredAlert:
    return StoredAlert(row["id"], AlertEvent(row["vehicle"], row["rule"], row["severity"],
                                             row["state"], row["t_ns"], row["value"],
                                             row["message"]))


class SqliteStore:
    """The SQLite backend of :class:`cloud.decoded_store.DecodedStore`; thread-safe."""

    def __init__(self, data_dir: Path) -> None:
        self.path = Path(data_dir) / STORE_NAME
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, timeout=30.0,
                                   isolation_level=None)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        # NORMAL: a power cut may undo the last commits, progress with them: they are
        # decoded again from the (fsynced) MCAP copy, still exactly once.
        self._db.execute("PRAGMA synchronous=NORMAL")
        with self._lock:
            self._db.executescript(_SCHEMA)
        self._series: dict[tuple[str, str, str], int] = {}

    def close(self) -> None:
        """Close the connection."""
        with self._lock:
            self._db.close()

    def _rows(self, sql: str, params: Sequence[Any] = ()) -> list[sqlite3.Row]:
        with self._lock:
            return self._db.execute(sql, params).fetchall()

    # -- decoding ------------------------------------------------------------------------

    def progress(self, vehicle: str, segment: str) -> Progress:
        """How far ``segment`` is decoded."""
        rows = self._rows("SELECT * FROM progress WHERE vehicle = ? AND segment = ?",
                          (vehicle, segment))
        if not rows:
            return Progress()
        r = rows[0]
        return Progress(r["offset"], r["records"], bool(r["done"]), r["error"])

    def all_progress(self) -> dict[tuple[str, str], Progress]:
        """Every segment's progress."""
        return {(r["vehicle"], r["segment"]): Progress(r["offset"], r["records"],
                                                      bool(r["done"]), r["error"])
                for r in self._rows("SELECT * FROM progress")}

    def _series_id(self, vehicle: str, topic: str, field: str) -> int:
        key = (vehicle, topic, field)
        sid = self._series.get(key)
        if sid is None:
            self._db.execute("INSERT OR IGNORE INTO series (vehicle, topic, field) VALUES "
                             "(?, ?, ?)", key)
            sid = self._db.execute("SELECT id FROM series WHERE vehicle = ? AND topic = ? "
                                   "AND field = ?", key).fetchone()[0]
            self._series[key] = sid
        return sid

    def commit(self, vehicle: str, segment: str, progress: Progress,
               records: Sequence[Decoded], events: Sequence[AlertEvent] = ()) -> None:
        """Records, events and progress in one transaction."""
        points: list[tuple[int, int, float]] = []
        newest: dict[str, Decoded] = {}
        with self._lock:
            db = self._db
            db.execute("BEGIN IMMEDIATE")
            try:
                known = dict(self._series)  # to forget ids of a rolled-back transaction
                for rec in records:
                    if rec.topic.startswith("/raw/"):
                        continue
                    if not skipped_topic(rec.topic):
                        for name, value in numeric_fields(rec.data):
                            points.append((self._series_id(vehicle, rec.topic, name),
                                           rec.t_ns, value))
                    old = newest.get(rec.topic)
                    if old is None or rec.t_ns >= old.t_ns:
                        newest[rec.topic] = rec
                db.executemany("INSERT OR IGNORE INTO points VALUES (?, ?, ?)", points)
                db.executemany(
                    "INSERT INTO latest VALUES (?, ?, ?, ?) ON CONFLICT (vehicle, topic) DO "
                    "UPDATE SET t_ns = excluded.t_ns, data = excluded.data "
                    "WHERE excluded.t_ns >= latest.t_ns",
                    [(vehicle, r.topic, r.t_ns, orjson.dumps(r.data, option=orjson.
                                                             OPT_NON_STR_KEYS))
                     for r in newest.values()])
                self._insert_events(events)
                times = [r.t_ns for r in records]
                db.execute(
                    "INSERT INTO progress VALUES (?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT "
                    "(vehicle, segment) DO UPDATE SET offset = excluded.offset, records = "
                    "excluded.records, done = excluded.done, error = excluded.error, "
                    "t_min = MIN(COALESCE(t_min, excluded.t_min), "
                    "COALESCE(excluded.t_min, t_min)), "
                    "t_max = MAX(COALESCE(t_max, excluded.t_max), "
                    "COALESCE(excluded.t_max, t_max))",
                    (vehicle, segment, progress.offset, progress.records,
                     int(progress.done), progress.error, min(times, default=None),
                     max(times, default=None)))
                db.execute("COMMIT")
            except BaseException:
                db.execute("ROLLBACK")
                self._series = known
                raise

    def _insert_events(self, events: Sequence[AlertEvent]) -> None:
        self._db.executemany(
            "INSERT INTO alert_events (vehicle, rule, severity, state, t_ns, value, message) "
            "VALUES (?, ?, ?, ?, ?, ?, ?)",
            [(e.vehicle, e.rule, e.severity, e.state, e.t_ns, e.value, e.message)
             for e in events])

    def add_events(self, events: Sequence[AlertEvent]) -> None:
        """Alert events from outside decoding."""
        if events:
            with self._lock:
                self._insert_events(events)

    # -- queries -------------------------------------------------------------------------

    def vehicles(self) -> list[str]:
        """Vehicles with decoded records."""
        return [r[0] for r in self._rows("SELECT DISTINCT vehicle FROM latest ORDER BY 1")]

    def sessions(self, vehicle: str) -> list[dict[str, Any]]:
        """The vehicle's sessions with the time range and count of their records."""
        rows = self._rows(
            "SELECT substr(segment, 1, instr(segment, '/') - 1) AS session, MIN(t_min), "
            "MAX(t_max), COUNT(*), SUM(records) FROM progress WHERE vehicle = ? "
            "GROUP BY session ORDER BY session", (vehicle,))
        return [{"session": r[0], "from_ns": r[1], "to_ns": r[2], "segments": r[3],
                 "records": r[4]} for r in rows]

    def record_counts(self) -> dict[str, int]:
        """Records stored per vehicle (the progress rows count them)."""
        return {r[0]: r[1] for r in self._rows("SELECT vehicle, SUM(records) FROM progress "
                                               "GROUP BY vehicle")}

    def latest(self, vehicle: str) -> dict[str, dict[str, Any]]:
        """The newest record of every topic."""
        return {r["topic"]: {"t_ns": r["t_ns"], "data": orjson.loads(r["data"])}
                for r in self._rows("SELECT topic, t_ns, data FROM latest WHERE vehicle = ? "
                                    "ORDER BY topic", (vehicle,))}

    def fields(self, vehicle: str) -> dict[str, list[str]]:
        """Topics with series, and their fields."""
        out: dict[str, list[str]] = {}
        for r in self._rows("SELECT topic, field FROM series WHERE vehicle = ? ORDER BY "
                            "topic, field", (vehicle,)):
            out.setdefault(r["topic"], []).append(r["field"])
        return out

    def series(self, vehicle: str, topic: str, field: str, from_ns: int | None = None,
               to_ns: int | None = None, max_points: int = DEFAULT_MAX_POINTS) -> Series:
        """Exact values when at most ``max_points``, else ``max_points`` time buckets."""
        rows = self._rows("SELECT id FROM series WHERE vehicle = ? AND topic = ? AND "
                          "field = ?", (vehicle, topic, field))
        if not rows:
            raise self._not_found(vehicle, topic, field)
        sid = rows[0][0]
        lo = ALL_TIME[0] if from_ns is None else from_ns
        hi = ALL_TIME[1] if to_ns is None else to_ns
        with self._lock:
            db = self._db
            n, first, last = db.execute(
                "SELECT COUNT(*), MIN(t_ns), MAX(t_ns) FROM points WHERE series = ? AND "
                "t_ns BETWEEN ? AND ?", (sid, lo, hi)).fetchone()
            if n <= max_points:
                pts = db.execute("SELECT t_ns, value FROM points WHERE series = ? AND t_ns "
                                 "BETWEEN ? AND ? ORDER BY t_ns", (sid, lo, hi)).fetchall()
                return Series(topic, field, [r[0] for r in pts], [r[1] for r in pts], False)
            start = first if from_ns is None else from_ns
            end = last if to_ns is None else to_ns
            width = bucket_width(start, end, max_points)
            rows = db.execute(
                "SELECT (t_ns - ?) / ? AS b, AVG(value), MIN(value), MAX(value), COUNT(*) "
                "FROM points WHERE series = ? AND t_ns BETWEEN ? AND ? GROUP BY b ORDER BY b",
                (start, width, sid, lo, hi)).fetchall()
        return bucketed(topic, field, start, width, rows)

    def _not_found(self, vehicle: str, topic: str, field: str) -> NotFound:
        return not_found(vehicle, topic, field, bool(self._rows(
            "SELECT 1 FROM series WHERE vehicle = ? LIMIT 1", (vehicle,))), bool(self._rows(
                "SELECT 1 FROM series WHERE vehicle = ? AND topic = ? LIMIT 1",
                (vehicle, topic))))

    def alerts(self, vehicle: str | None = None, limit: int = 200) -> list[StoredAlert]:
        """The newest events, oldest first."""
        if vehicle is None:
            rows = self._rows("SELECT * FROM alert_events ORDER BY id DESC LIMIT ?", (limit,))
        else:
            rows = self._rows("SELECT * FROM alert_events WHERE vehicle = ? ORDER BY id DESC "
                              "LIMIT ?", (vehicle, limit))
        return [_event(r) for r in reversed(rows)]

    def active_alerts(self) -> list[StoredAlert]:
        """Raise events whose (vehicle, rule) has not been cleared since."""
        rows = self._rows(
            "SELECT e.* FROM alert_events e JOIN (SELECT vehicle, rule, MAX(id) AS id FROM "
            "alert_events GROUP BY vehicle, rule) last ON e.id = last.id "
            "WHERE e.state = 'raised' ORDER BY e.id")
        return [_event(r) for r in rows]

    # -- upkeep --------------------------------------------------------------------------

    def prune(self, before_ns: int) -> int:
        """Drop points older than ``before_ns``, series by series (each an index range)."""
        gone = 0
        for (sid,) in self._rows("SELECT id FROM series"):
            with self._lock:
                gone += self._db.execute("DELETE FROM points WHERE series = ? AND t_ns < ?",
                                         (sid, before_ns)).rowcount
        return gone

    def clear(self) -> None:
        """Forget every decoded record, progress and event."""
        with self._lock:
            self._db.executescript("DELETE FROM points; DELETE FROM series; DELETE FROM latest;"
                                   " DELETE FROM progress; DELETE FROM alert_events;")
            self._series.clear()
