"""The catalog in PostgreSQL: vehicles, sessions, segments and the command queue that the
receivers of a fleet share.

The twin of the SQLite :class:`cloud.catalog.Catalog`: the same tables and columns
(integers 0/1 where SQLite has them, so one upsert serves both), the same methods
(:class:`cloud.catalog.CatalogStore`) and the same contract tests. Text is ordered
bytewise (``COLLATE "C"``) as SQLite orders it. The receivers' frequent notes (lengths,
last seen) commit without waiting for the WAL flush (``synchronous_commit = off``, the
twin of SQLite's NORMAL: a crash of the server may undo the last ones, re-derived from
the segment store and the car); a queued command and an answer are always durable.
Schema: versioned migrations (:mod:`cloud.pg_migrations`), component ``catalog``; calls
raise :class:`~cloud.decoded_store.StoreUnavailable` while the server is away and
reconnect by themselves.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from typing import Any

import psycopg
from psycopg.rows import dict_row

from cloud.catalog import (
    VEHICLE_SEEN_SQL,
    QueuedCommand,
    command_from_row,
    segment_from_row,
    vehicle_from_row,
)
from cloud.pg_migrations import DEFAULT_TIMEOUT_S, Migration, PgLink

_BASELINE = """
CREATE TABLE IF NOT EXISTS vehicles (
    id TEXT PRIMARY KEY, first_seen_ns BIGINT, last_seen_ns BIGINT,
    online INTEGER NOT NULL DEFAULT 0, peer TEXT, software TEXT, boot_id TEXT,
    receiver TEXT NOT NULL DEFAULT '');
CREATE INDEX IF NOT EXISTS vehicles_receiver ON vehicles (receiver) WHERE online = 1;
CREATE TABLE IF NOT EXISTS sessions (
    vehicle TEXT NOT NULL, session TEXT NOT NULL, first_seen_ns BIGINT,
    PRIMARY KEY (vehicle, session));
CREATE TABLE IF NOT EXISTS segments (
    vehicle TEXT NOT NULL, segment TEXT NOT NULL, session TEXT NOT NULL,
    length BIGINT NOT NULL DEFAULT 0, offered BIGINT NOT NULL DEFAULT 0,
    sha256 TEXT, complete INTEGER NOT NULL DEFAULT 0, last_seen_ns BIGINT,
    PRIMARY KEY (vehicle, segment));
CREATE TABLE IF NOT EXISTS commands (
    id TEXT PRIMARY KEY, vehicle TEXT NOT NULL, kind TEXT NOT NULL, args TEXT NOT NULL,
    created_ns BIGINT NOT NULL, expires_ns BIGINT NOT NULL DEFAULT 0,
    sent_count INTEGER NOT NULL DEFAULT 0, last_sent_ns BIGINT,
    answered_ns BIGINT, ok INTEGER, result TEXT);
CREATE INDEX IF NOT EXISTS commands_pending ON commands (vehicle, answered_ns);
"""

MIGRATIONS = (
    Migration(1, "baseline: vehicles (with receiver), sessions, segments, commands",
              _BASELINE),
)

_SEGMENT_UPDATE = (
    "INSERT INTO segments (vehicle, segment, session, length, offered, last_seen_ns) "
    "VALUES (%s, %s, %s, %s, %s, %s) ON CONFLICT (vehicle, segment) DO UPDATE SET "
    "complete = CASE WHEN excluded.length = segments.length THEN segments.complete ELSE 0 "
    "END, "  # a copy that lost bytes (power loss) is complete no more
    "length = excluded.length, last_seen_ns = excluded.last_seen_ns, "
    "offered = GREATEST(segments.offered, excluded.offered)")


class PgCatalog:
    """The catalog in PostgreSQL at ``url``; thread-safe (one connection, one lock)."""

    def __init__(self, url: str, *, timeout_s: float = DEFAULT_TIMEOUT_S,
                 retry_s: float = 1.0) -> None:
        self._link = PgLink(url, "the catalog", "catalog", MIGRATIONS, adopt_if="vehicles",
                            on_connect=self._connected, timeout_s=timeout_s,
                            retry_s=retry_s)
        self._link.open()

    @staticmethod
    def _connected(db: psycopg.Connection[Any]) -> None:
        db.execute("SET synchronous_commit = off")

    def close(self) -> None:
        """Close the connection."""
        self._link.close()

    def _exec(self, query: str, params: Sequence[Any] = ()) -> list[dict[str, Any]]:
        with self._link.session() as db, db.cursor(row_factory=dict_row) as cur:
            cur.execute(query, params)
            return cur.fetchall() if cur.description else []

    def _durable(self, query: str, params: Sequence[Any]) -> int:
        """Run one statement and wait for its WAL flush; the rows it changed."""
        with self._link.session() as db, db.transaction(), db.cursor() as cur:
            cur.execute("SET LOCAL synchronous_commit = on")
            cur.execute(query, params)
            return cur.rowcount

    # -- vehicles and segments ---------------------------------------------------------

    def vehicle_seen(self, vehicle: str, *, online: bool, peer: str = "", software: str = "",
                     boot_id: str = "", receiver: str = "") -> None:
        """Record a connection (or its end) of ``vehicle`` at ``receiver``; an end noted by
        a receiver that no longer holds the car changes nothing but the last seen time."""
        now = time.time_ns()
        self._exec(VEHICLE_SEEN_SQL,
                   (vehicle, now, now, int(online), peer, software, boot_id, receiver))

    def vehicle_touched(self, vehicle: str) -> None:
        """``vehicle`` sent data now (its last seen time)."""
        self._exec("UPDATE vehicles SET last_seen_ns = %s WHERE id = %s",
                   (time.time_ns(), vehicle))

    def all_offline(self, receiver: str | None = None) -> None:
        """Every vehicle offline (None: the single receiver starts), or only those
        ``receiver`` held (a fleet receiver restarting leaves the others' cars alone)."""
        if receiver is None:
            self._exec("UPDATE vehicles SET online = 0 WHERE online <> 0")
        else:
            self._exec("UPDATE vehicles SET online = 0 WHERE online <> 0 AND receiver = %s",
                       (receiver,))

    def _segment_update(self, cur: psycopg.Cursor[Any], vehicle: str, segment: str,
                        length: int, offered: int | None) -> None:
        now = time.time_ns()
        cur.execute("INSERT INTO sessions VALUES (%s, %s, %s) ON CONFLICT DO NOTHING",
                    (vehicle, segment.split("/")[0], now))
        cur.execute(_SEGMENT_UPDATE,
                    (vehicle, segment, segment.split("/")[0], length, offered or 0, now))

    def segment_update(self, vehicle: str, segment: str, length: int, *,
                       offered: int | None = None) -> None:
        """The cloud's length of ``segment`` (and what the car offered, when known)."""
        with self._link.session() as db, db.transaction(), db.cursor() as cur:
            self._segment_update(cur, vehicle, segment, length, offered)

    def note_lengths(self, lengths: Mapping[str, Mapping[str, int]]) -> None:
        """Many cars' new lengths (vehicle -> key -> length) and last seen times, in one
        transaction: the receiver's once-a-second note, not one round trip per car."""
        now = time.time_ns()
        with self._link.session() as db, db.transaction(), db.cursor() as cur:
            for vehicle, keys in lengths.items():
                for key, n in keys.items():
                    self._segment_update(cur, vehicle, key, n, None)
                cur.execute("UPDATE vehicles SET last_seen_ns = %s WHERE id = %s",
                            (now, vehicle))

    def segment_complete(self, vehicle: str, segment: str, length: int, sha256: str) -> None:
        """``segment`` is sealed and verified in the cloud (one transaction)."""
        with self._link.session() as db, db.transaction(), db.cursor() as cur:
            self._segment_update(cur, vehicle, segment, length, length)
            cur.execute("UPDATE segments SET complete = 1, sha256 = %s WHERE vehicle = %s "
                        "AND segment = %s", (sha256, vehicle, segment))

    def complete_segments(self, vehicle: str) -> set[str]:
        """Keys of ``vehicle`` sealed and verified in the cloud."""
        return {r["segment"] for r in self._exec(
            "SELECT segment FROM segments WHERE vehicle = %s AND complete = 1", (vehicle,))}

    def complete_lengths(self, vehicle: str) -> dict[str, int]:
        """Sealed-and-verified keys of ``vehicle`` with the length they were verified at."""
        return {r["segment"]: r["length"] for r in self._exec(
            "SELECT segment, length FROM segments WHERE vehicle = %s AND complete = 1",
            (vehicle,))}

    def vehicle_known(self, vehicle: str) -> bool:
        """Has ``vehicle`` ever connected?"""
        return bool(self._exec("SELECT 1 FROM vehicles WHERE id = %s", (vehicle,)))

    def vehicles(self) -> list[dict[str, Any]]:
        """Every vehicle with its online state, receiver and totals."""
        return [vehicle_from_row(r) for r in self._exec(
            "SELECT v.*, COUNT(s.segment) AS segments, COALESCE(SUM(s.length), 0) AS bytes, "
            "COALESCE(SUM(s.complete), 0) AS complete FROM vehicles v LEFT JOIN segments s "
            'ON s.vehicle = v.id GROUP BY v.id ORDER BY v.id COLLATE "C"')]

    def segments(self, vehicle: str) -> list[dict[str, Any]]:
        """Every segment of ``vehicle`` and how far it is shipped."""
        return [segment_from_row(r) for r in self._exec(
            'SELECT * FROM segments WHERE vehicle = %s ORDER BY segment COLLATE "C"',
            (vehicle,))]

    # -- commands ----------------------------------------------------------------------

    def queue_command(self, command_id: str, vehicle: str, kind: str, args: dict[str, Any],
                      expires_ns: int = 0) -> QueuedCommand:
        """Add a command for ``vehicle`` (durably); sent when the vehicle is (next) online."""
        now = time.time_ns()
        self._durable("INSERT INTO commands (id, vehicle, kind, args, created_ns, expires_ns) "
                      "VALUES (%s, %s, %s, %s, %s, %s)",
                      (command_id, vehicle, kind, json.dumps(args), now, expires_ns))
        return QueuedCommand(command_id, vehicle, kind, args, now, expires_ns)

    def pending_commands(self, vehicle: str, now_ns: int | None = None) -> list[QueuedCommand]:
        """Unanswered, unexpired commands of ``vehicle``, oldest first."""
        now = time.time_ns() if now_ns is None else now_ns
        return [command_from_row(r) for r in self._exec(
            "SELECT * FROM commands WHERE vehicle = %s AND answered_ns IS NULL AND "
            '(expires_ns = 0 OR expires_ns > %s) ORDER BY created_ns, id COLLATE "C"',
            (vehicle, now))]

    def pending_for(self, vehicles: Sequence[str], now_ns: int | None = None
                    ) -> dict[str, list[QueuedCommand]]:
        """:meth:`pending_commands` of many vehicles in one query (those with none are
        left out)."""
        now = time.time_ns() if now_ns is None else now_ns
        out: dict[str, list[QueuedCommand]] = {}
        for r in self._exec(
                "SELECT * FROM commands WHERE vehicle = ANY(%s) AND answered_ns IS NULL AND "
                '(expires_ns = 0 OR expires_ns > %s) ORDER BY created_ns, id COLLATE "C"',
                (list(vehicles), now)):
            cmd = command_from_row(r)
            out.setdefault(cmd.vehicle, []).append(cmd)
        return out

    def command_sent(self, command_id: str) -> None:
        """Count one delivery attempt."""
        self._exec("UPDATE commands SET sent_count = sent_count + 1, last_sent_ns = %s "
                   "WHERE id = %s", (time.time_ns(), command_id))

    def command_answered(self, vehicle: str, command_id: str, ok: bool,
                         result: dict[str, Any]) -> bool:
        """Store the first answer to ``command_id`` (durably); False when unknown, already
        answered or not its vehicle."""
        return self._durable(
            "UPDATE commands SET answered_ns = %s, ok = %s, result = %s WHERE id = %s AND "
            "vehicle = %s AND answered_ns IS NULL",
            (time.time_ns(), int(ok), json.dumps(result), command_id, vehicle)) == 1

    def command(self, command_id: str) -> QueuedCommand | None:
        """One command by id."""
        rows = self._exec("SELECT * FROM commands WHERE id = %s", (command_id,))
        return command_from_row(rows[0]) if rows else None

    def commands(self, vehicle: str) -> list[QueuedCommand]:
        """Every command of ``vehicle``, oldest first."""
        return [command_from_row(r) for r in self._exec(
            'SELECT * FROM commands WHERE vehicle = %s ORDER BY created_ns, id COLLATE "C"',
            (vehicle,))]
