"""The receiver's SQLite catalog: vehicles, sessions, segments, and the command queue.

The segment files are the truth about bytes; the catalog records what is known about
them (length, sha256, complete, last seen) and the commands queued per vehicle. It is
shared with ``sungate cloud send`` (another process), hence WAL mode and short
transactions. The file is ``<data>/.catalog.sqlite3``: no vehicle id can start with a dot.
:class:`CatalogStore` is the interface; a fleet keeps the same catalog in PostgreSQL
(:class:`cloud.catalog_pg.PgCatalog`, the same contract tests).
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

CATALOG_NAME = ".catalog.sqlite3"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS vehicles (
    id TEXT PRIMARY KEY, first_seen_ns INTEGER, last_seen_ns INTEGER,
    online INTEGER NOT NULL DEFAULT 0, peer TEXT, software TEXT, boot_id TEXT,
    receiver TEXT NOT NULL DEFAULT '');
CREATE TABLE IF NOT EXISTS sessions (
    vehicle TEXT NOT NULL, session TEXT NOT NULL, first_seen_ns INTEGER,
    PRIMARY KEY (vehicle, session));
CREATE TABLE IF NOT EXISTS segments (
    vehicle TEXT NOT NULL, segment TEXT NOT NULL, session TEXT NOT NULL,
    length INTEGER NOT NULL DEFAULT 0, offered INTEGER NOT NULL DEFAULT 0,
    sha256 TEXT, complete INTEGER NOT NULL DEFAULT 0, last_seen_ns INTEGER,
    PRIMARY KEY (vehicle, segment));
CREATE TABLE IF NOT EXISTS commands (
    id TEXT PRIMARY KEY, vehicle TEXT NOT NULL, kind TEXT NOT NULL, args TEXT NOT NULL,
    created_ns INTEGER NOT NULL, expires_ns INTEGER NOT NULL DEFAULT 0,
    sent_count INTEGER NOT NULL DEFAULT 0, last_sent_ns INTEGER,
    answered_ns INTEGER, ok INTEGER, result TEXT);
CREATE INDEX IF NOT EXISTS commands_pending ON commands (vehicle, answered_ns);
"""

# One statement for SQLite (``?``) and PostgreSQL (``%s``): online/offline (SQL integers),
# and an offline note only counts from the receiver holding the car (or from "": one
# receiver, no fleet). ``receiver`` keeps the last holder while the car is offline.
VEHICLE_SEEN_SQL = (
    "INSERT INTO vehicles (id, first_seen_ns, last_seen_ns, online, peer, software, boot_id, "
    "receiver) VALUES (%s, %s, %s, %s, %s, %s, %s, %s) ON CONFLICT(id) DO UPDATE SET "
    "last_seen_ns = excluded.last_seen_ns, "
    "online = CASE WHEN excluded.online = 0 AND excluded.receiver <> '' AND "
    "vehicles.receiver <> excluded.receiver THEN vehicles.online ELSE excluded.online END, "
    "receiver = CASE WHEN excluded.online = 1 THEN excluded.receiver ELSE vehicles.receiver "
    "END, "
    "peer = COALESCE(NULLIF(excluded.peer, ''), vehicles.peer), "
    "software = COALESCE(NULLIF(excluded.software, ''), vehicles.software), "
    "boot_id = COALESCE(NULLIF(excluded.boot_id, ''), vehicles.boot_id)")


@dataclass(frozen=True, slots=True)
class QueuedCommand:
    """A command waiting for (or holding) its answer."""

    id: str
    vehicle: str
    kind: str
    args: dict[str, Any]
    created_ns: int
    expires_ns: int
    sent_count: int = 0
    answered_ns: int | None = None
    ok: bool | None = None
    result: dict[str, Any] | None = None

    def to_obj(self) -> dict[str, Any]:
        """JSON form for the HTTP API and ``cloud send``."""
        return {"id": self.id, "vehicle": self.vehicle, "kind": self.kind, "args": self.args,
                "created_ns": self.created_ns, "expires_ns": self.expires_ns,
                "sent_count": self.sent_count, "answered_ns": self.answered_ns,
                "ok": self.ok, "result": self.result}


def command_from_row(row: Any) -> QueuedCommand:
    """A command from its ``commands`` row (sqlite3.Row or a dict: both backends)."""
    return QueuedCommand(row["id"], row["vehicle"], row["kind"], json.loads(row["args"]),
                         row["created_ns"], row["expires_ns"], row["sent_count"],
                         row["answered_ns"], None if row["ok"] is None else bool(row["ok"]),
                         None if row["result"] is None else json.loads(row["result"]))


def vehicle_from_row(r: Any) -> dict[str, Any]:
    """The ``vehicles()`` entry of a vehicles row joined with its segment totals."""
    return {"id": r["id"], "online": bool(r["online"]), "first_seen_ns": r["first_seen_ns"],
            "last_seen_ns": r["last_seen_ns"], "peer": r["peer"], "software": r["software"],
            "boot_id": r["boot_id"], "receiver": r["receiver"], "segments": int(r["segments"]),
            "bytes": int(r["bytes"]), "complete_segments": int(r["complete"])}


def segment_from_row(r: Any) -> dict[str, Any]:
    """The ``segments()`` entry of a segments row, with its shipping state."""
    state = "complete" if r["complete"] else (
        "shipping" if r["length"] < r["offered"] or not r["offered"] else "caught_up")
    return {"segment": r["segment"], "session": r["session"], "length": r["length"],
            "offered": r["offered"], "sha256": r["sha256"], "complete": bool(r["complete"]),
            "state": state, "last_seen_ns": r["last_seen_ns"]}


class CatalogStore(Protocol):
    """What the receiver, the API and ``cloud send`` need of a catalog: the SQLite
    :class:`Catalog` (one receiver) or :class:`cloud.catalog_pg.PgCatalog` (a fleet)."""

    def vehicle_seen(self, vehicle: str, *, online: bool, peer: str = "", software: str = "",
                     boot_id: str = "", receiver: str = "") -> None:
        """A connection of ``vehicle`` at ``receiver`` began (online) or ended."""
        ...

    def vehicle_touched(self, vehicle: str) -> None:
        """``vehicle`` sent data now."""
        ...

    def all_offline(self, receiver: str | None = None) -> None:
        """Every vehicle offline (None), or those ``receiver`` held."""
        ...

    def segment_update(self, vehicle: str, segment: str, length: int, *,
                       offered: int | None = None) -> None:
        """The cloud's length of ``segment`` (and what the car offered, when known)."""
        ...

    def note_lengths(self, lengths: Mapping[str, Mapping[str, int]]) -> None:
        """Many cars' new lengths (vehicle -> key -> length) and last seen, at once."""
        ...

    def segment_complete(self, vehicle: str, segment: str, length: int, sha256: str) -> None:
        """``segment`` is sealed and verified in the cloud."""
        ...

    def complete_segments(self, vehicle: str) -> set[str]:
        """Keys of ``vehicle`` sealed and verified in the cloud."""
        ...

    def complete_lengths(self, vehicle: str) -> dict[str, int]:
        """Sealed-and-verified keys of ``vehicle`` with their verified length."""
        ...

    def vehicle_known(self, vehicle: str) -> bool:
        """Has ``vehicle`` ever connected?"""
        ...

    def vehicles(self) -> list[dict[str, Any]]:
        """Every vehicle with its online state, receiver and totals, by id."""
        ...

    def segments(self, vehicle: str) -> list[dict[str, Any]]:
        """Every segment of ``vehicle`` and how far it is shipped, by key."""
        ...

    def queue_command(self, command_id: str, vehicle: str, kind: str, args: dict[str, Any],
                      expires_ns: int = 0) -> QueuedCommand:
        """Add a command for ``vehicle``; sent when it is (next) online."""
        ...

    def pending_commands(self, vehicle: str, now_ns: int | None = None) -> list[QueuedCommand]:
        """Unanswered, unexpired commands of ``vehicle``, oldest first."""
        ...

    def pending_for(self, vehicles: Sequence[str], now_ns: int | None = None
                    ) -> dict[str, list[QueuedCommand]]:
        """Pending commands of many vehicles in one query (those with none left out)."""
        ...

    def command_sent(self, command_id: str) -> None:
        """Count one delivery attempt."""
        ...

    def command_answered(self, vehicle: str, command_id: str, ok: bool,
                         result: dict[str, Any]) -> bool:
        """Store the first answer; False when unknown, answered or not its vehicle."""
        ...

    def command(self, command_id: str) -> QueuedCommand | None:
        """One command by id."""
        ...

    def commands(self, vehicle: str) -> list[QueuedCommand]:
        """Every command of ``vehicle``, oldest first."""
        ...

    def close(self) -> None:
        """Release the catalog."""
        ...


class Catalog:
    """Thread-safe access to the catalog file (one connection, one lock)."""

    def __init__(self, data_dir: Path, *, durable_commits: bool = False) -> None:
        self.path = Path(data_dir) / CATALOG_NAME
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, timeout=10.0,
                                   isolation_level=None)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        # NORMAL: a power loss may undo the last commits; the receiver's are re-derived
        # from the files (lengths) and the car (SEAL again). A queued command is not:
        # ``cloud send`` commits with FULL (the WAL is fsynced before it says "queued").
        self._db.execute(f"PRAGMA synchronous={'FULL' if durable_commits else 'NORMAL'}")
        with self._lock:
            self._db.executescript(_SCHEMA)
            self._add_receiver_column()

    def _add_receiver_column(self) -> None:
        """A catalog file of before the fleet lacks ``vehicles.receiver``: add it (once,
        under the write lock: ``cloud send`` may open the file at the same moment)."""
        if "receiver" in self._columns("vehicles"):
            return
        self._db.execute("BEGIN IMMEDIATE")
        try:
            if "receiver" not in self._columns("vehicles"):
                self._db.execute("ALTER TABLE vehicles ADD COLUMN receiver TEXT NOT NULL "
                                 "DEFAULT ''")
            self._db.execute("COMMIT")
        except BaseException:
            self._db.execute("ROLLBACK")
            raise

    def _columns(self, table: str) -> set[str]:
        return {r["name"] for r in self._db.execute(f"PRAGMA table_info({table})")}

    def close(self) -> None:
        """Close the connection."""
        with self._lock:
            self._db.close()

    def _exec(self, sql: str, params: tuple[Any, ...] = ()) -> list[sqlite3.Row]:
        with self._lock:
            return self._db.execute(sql, params).fetchall()

    # -- vehicles and segments ---------------------------------------------------------

    def vehicle_seen(self, vehicle: str, *, online: bool, peer: str = "", software: str = "",
                     boot_id: str = "", receiver: str = "") -> None:
        """Record a connection (or its end) of ``vehicle`` at ``receiver`` (its name in a
        fleet). An end noted by a receiver that no longer holds the car changes nothing
        but the last seen time (the car moved on to another receiver)."""
        now = time.time_ns()
        self._exec(VEHICLE_SEEN_SQL.replace("%s", "?"),
                   (vehicle, now, now, int(online), peer, software, boot_id, receiver))

    def vehicle_touched(self, vehicle: str) -> None:
        """``vehicle`` sent data now (its last seen time)."""
        self._exec("UPDATE vehicles SET last_seen_ns = ? WHERE id = ?", (time.time_ns(), vehicle))

    def all_offline(self, receiver: str | None = None) -> None:
        """At receiver start nobody is connected: every vehicle offline (None), or only
        those ``receiver`` held (a fleet receiver restarting)."""
        if receiver is None:
            self._exec("UPDATE vehicles SET online = 0")
        else:
            self._exec("UPDATE vehicles SET online = 0 WHERE receiver = ?", (receiver,))

    def segment_update(self, vehicle: str, segment: str, length: int, *,
                       offered: int | None = None) -> None:
        """The cloud's length of ``segment`` (and what the car offered, when known)."""
        with self._lock:
            self._segment_update(vehicle, segment, length, offered)

    def note_lengths(self, lengths: Mapping[str, Mapping[str, int]]) -> None:
        """Many cars' new lengths (vehicle -> key -> length) and last seen times, in one
        transaction (the receiver's once-a-second note)."""
        now = time.time_ns()
        with self._lock:
            self._db.execute("BEGIN")
            try:
                for vehicle, keys in lengths.items():
                    for key, n in keys.items():
                        self._segment_update(vehicle, key, n, None)
                    self._db.execute("UPDATE vehicles SET last_seen_ns = ? WHERE id = ?",
                                     (now, vehicle))
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    def _segment_update(self, vehicle: str, segment: str, length: int,
                        offered: int | None) -> None:
        """One segment's row (under the lock)."""
        now = time.time_ns()
        session = segment.split("/")[0]
        self._db.execute("INSERT OR IGNORE INTO sessions VALUES (?, ?, ?)",
                         (vehicle, session, now))
        self._db.execute(
            "INSERT INTO segments (vehicle, segment, session, length, offered, "
            "last_seen_ns) VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT(vehicle, segment) DO "
            "UPDATE SET complete = CASE WHEN excluded.length = length THEN complete "
            "ELSE 0 END, "  # a copy that lost bytes (power loss) is complete no more
            "length = excluded.length, last_seen_ns = excluded.last_seen_ns, "
            "offered = MAX(offered, excluded.offered)",
            (vehicle, segment, session, length, offered or 0, now))

    def segment_complete(self, vehicle: str, segment: str, length: int, sha256: str) -> None:
        """``segment`` is sealed and verified in the cloud."""
        self.segment_update(vehicle, segment, length, offered=length)
        self._exec("UPDATE segments SET complete = 1, sha256 = ? WHERE vehicle = ? AND "
                   "segment = ?", (sha256, vehicle, segment))

    def complete_segments(self, vehicle: str) -> set[str]:
        """Keys of ``vehicle`` sealed and verified in the cloud."""
        return {r["segment"] for r in self._exec(
            "SELECT segment FROM segments WHERE vehicle = ? AND complete = 1", (vehicle,))}

    def complete_lengths(self, vehicle: str) -> dict[str, int]:
        """Sealed-and-verified keys of ``vehicle`` with the length they were verified at."""
        return {r["segment"]: r["length"] for r in self._exec(
            "SELECT segment, length FROM segments WHERE vehicle = ? AND complete = 1",
            (vehicle,))}

    def vehicle_known(self, vehicle: str) -> bool:
        """Has ``vehicle`` ever connected?"""
        return bool(self._exec("SELECT 1 FROM vehicles WHERE id = ?", (vehicle,)))

    def vehicles(self) -> list[dict[str, Any]]:
        """Every vehicle with its online state and totals."""
        rows = self._exec(
            "SELECT v.*, COUNT(s.segment) AS segments, COALESCE(SUM(s.length), 0) AS bytes, "
            "COALESCE(SUM(s.complete), 0) AS complete FROM vehicles v LEFT JOIN segments s "
            "ON s.vehicle = v.id GROUP BY v.id ORDER BY v.id")
        return [vehicle_from_row(r) for r in rows]

    def segments(self, vehicle: str) -> list[dict[str, Any]]:
        """Every segment of ``vehicle`` and how far it is shipped."""
        rows = self._exec("SELECT * FROM segments WHERE vehicle = ? ORDER BY segment",
                          (vehicle,))
        return [segment_from_row(r) for r in rows]

    # -- commands ----------------------------------------------------------------------

    def queue_command(self, command_id: str, vehicle: str, kind: str, args: dict[str, Any],
                      expires_ns: int = 0) -> QueuedCommand:
        """Add a command for ``vehicle``; it is sent when the vehicle is (next) online."""
        now = time.time_ns()
        self._exec("INSERT INTO commands (id, vehicle, kind, args, created_ns, expires_ns) "
                   "VALUES (?, ?, ?, ?, ?, ?)",
                   (command_id, vehicle, kind, json.dumps(args), now, expires_ns))
        return QueuedCommand(command_id, vehicle, kind, args, now, expires_ns)

    def pending_commands(self, vehicle: str, now_ns: int | None = None) -> list[QueuedCommand]:
        """Unanswered, unexpired commands of ``vehicle``, oldest first."""
        now = time.time_ns() if now_ns is None else now_ns
        rows = self._exec(
            "SELECT * FROM commands WHERE vehicle = ? AND answered_ns IS NULL AND "
            "(expires_ns = 0 OR expires_ns > ?) ORDER BY created_ns, id", (vehicle, now))
        return [command_from_row(r) for r in rows]

    def pending_for(self, vehicles: Sequence[str], now_ns: int | None = None
                    ) -> dict[str, list[QueuedCommand]]:
        """:meth:`pending_commands` of many vehicles in one query per 500 (those with none
        are left out)."""
        now = time.time_ns() if now_ns is None else now_ns
        out: dict[str, list[QueuedCommand]] = {}
        ids = list(vehicles)
        for i in range(0, len(ids), 500):
            part = ids[i:i + 500]
            rows = self._exec(
                f"SELECT * FROM commands WHERE vehicle IN ({','.join('?' * len(part))}) AND "
                "answered_ns IS NULL AND (expires_ns = 0 OR expires_ns > ?) ORDER BY "
                "created_ns, id", (*part, now))
            for r in rows:
                cmd = command_from_row(r)
                out.setdefault(cmd.vehicle, []).append(cmd)
        return out

    def command_sent(self, command_id: str) -> None:
        """Count one delivery attempt."""
        self._exec("UPDATE commands SET sent_count = sent_count + 1, last_sent_ns = ? "
                   "WHERE id = ?", (time.time_ns(), command_id))

    def command_answered(self, vehicle: str, command_id: str, ok: bool,
                         result: dict[str, Any]) -> bool:
        """Store the first answer to ``command_id``; False when unknown or not its vehicle."""
        with self._lock:
            cur = self._db.execute(
                "UPDATE commands SET answered_ns = ?, ok = ?, result = ? WHERE id = ? AND "
                "vehicle = ? AND answered_ns IS NULL",
                (time.time_ns(), int(ok), json.dumps(result), command_id, vehicle))
            return cur.rowcount == 1

    def command(self, command_id: str) -> QueuedCommand | None:
        """One command by id."""
        rows = self._exec("SELECT * FROM commands WHERE id = ?", (command_id,))
        return command_from_row(rows[0]) if rows else None

    def commands(self, vehicle: str) -> list[QueuedCommand]:
        """Every command of ``vehicle``, oldest first."""
        return [command_from_row(r) for r in self._exec(
            "SELECT * FROM commands WHERE vehicle = ? ORDER BY created_ns, id", (vehicle,))]
